//! Model contracts: the input and output names, dtypes and shapes each kind of model must
//! have (written out in `schemas/models.md`), checked when a session opens so a wrong model
//! fails at graph start with what was expected and what was found.

use std::fmt;
use std::path::{Path, PathBuf};

use ort::session::Session;
use ort::value::TensorElementType;

/// One dimension of a declared tensor shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dim {
    /// The batch dimension: dynamic in the model.
    Batch,
    Fixed(i64),
    /// An image side the model fixes itself (static, at least [`MIN_IMAGE_SIDE`]): the
    /// policy's input size follows the model.
    Side,
}

/// The smallest image side a model may declare for a [`Dim::Side`] dimension.
pub const MIN_IMAGE_SIDE: i64 = 16;

/// One declared input or output.
#[derive(Debug, Clone, Copy)]
pub struct TensorSpec {
    pub name: &'static str,
    pub shape: &'static [Dim],
    /// Outputs only: the model may leave it out.
    pub optional: bool,
}

/// What a kind of model must look like. Every tensor is float32.
#[derive(Debug, Clone, Copy)]
pub struct Contract {
    pub kind: &'static str,
    pub inputs: &'static [TensorSpec],
    pub outputs: &'static [TensorSpec],
}

const fn t(name: &'static str, shape: &'static [Dim]) -> TensorSpec {
    TensorSpec {
        name,
        shape,
        optional: false,
    }
}

const fn optional(name: &'static str, shape: &'static [Dim]) -> TensorSpec {
    TensorSpec {
        name,
        shape,
        optional: true,
    }
}

use Dim::{Batch, Fixed, Side};

/// The policy: a normalised square RGB image in, of the side the model declares (see
/// `schemas/models.md` for the preprocessing), a translation out, optional rotation and
/// gripper heads.
pub const POLICY: Contract = Contract {
    kind: "policy",
    inputs: &[t("image", &[Batch, Fixed(3), Side, Side])],
    outputs: &[
        t("translation", &[Batch, Fixed(3)]),
        optional("rotation", &[Batch, Fixed(3)]),
        optional("gripper", &[Batch, Fixed(1)]),
    ],
};

/// A score network for the variance-exploding SDE, conditioned on an image (the test
/// models' exact denoiser takes the image it must end at).
pub const VE_SCORE: Contract = Contract {
    kind: "ve-score",
    inputs: &[
        t("x", &[Batch, Fixed(3), Fixed(32), Fixed(32)]),
        t("sigma", &[Batch]),
        t("target", &[Batch, Fixed(3), Fixed(32), Fixed(32)]),
    ],
    outputs: &[t("score", &[Batch, Fixed(3), Fixed(32), Fixed(32)])],
};

/// An epsilon-prediction network for a variance-preserving model.
pub const VP_EPS: Contract = Contract {
    kind: "vp-eps",
    inputs: &[
        t("x", &[Batch, Fixed(3), Fixed(32), Fixed(32)]),
        t("alpha_bar", &[Batch]),
        t("target", &[Batch, Fixed(3), Fixed(32), Fixed(32)]),
    ],
    outputs: &[t("eps", &[Batch, Fixed(3), Fixed(32), Fixed(32)])],
};

/// A model that does not meet its contract.
#[derive(Debug, Clone, thiserror::Error)]
#[error("{}: not a {kind} model: {}", path.display(), problems.join("; "))]
pub struct ContractError {
    pub path: PathBuf,
    pub kind: &'static str,
    pub problems: Vec<String>,
}

struct ShapeText<'a>(&'a [Dim]);

impl fmt::Display for ShapeText<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let dims: Vec<String> = self
            .0
            .iter()
            .map(|d| match d {
                Dim::Batch => "batch".to_owned(),
                Dim::Fixed(n) => n.to_string(),
                Dim::Side => format!("side>={MIN_IMAGE_SIDE}"),
            })
            .collect();
        write!(f, "[{}]", dims.join(", "))
    }
}

fn shape_matches(want: &[Dim], found: &[i64]) -> bool {
    want.len() == found.len()
        && want.iter().zip(found).all(|(w, f)| match w {
            // A dynamic dimension reads as -1; a model fixed to batch 1 is fine too.
            Dim::Batch => *f == -1 || *f >= 1,
            Dim::Fixed(n) => f == n || *f == -1,
            Dim::Side => *f >= MIN_IMAGE_SIDE,
        })
}

/// Checks a session against a contract; every mismatch is listed at once.
pub fn check(session: &Session, contract: &Contract, path: &Path) -> Result<(), ContractError> {
    let mut problems = Vec::new();
    let mut compare = |what: &str, specs: &[TensorSpec], outlets: &[ort::value::Outlet]| {
        for spec in specs {
            let Some(outlet) = outlets.iter().find(|o| o.name() == spec.name) else {
                if !spec.optional {
                    let found: Vec<&str> = outlets.iter().map(|o| o.name()).collect();
                    problems.push(format!(
                        "no {what} `{}` (expected float32 {}; the model has {what}s {})",
                        spec.name,
                        ShapeText(spec.shape),
                        found.join(", ")
                    ));
                }
                continue;
            };
            let dtype = outlet.dtype();
            match (dtype.tensor_type(), dtype.tensor_shape()) {
                (Some(TensorElementType::Float32), Some(shape))
                    if shape_matches(spec.shape, shape) => {}
                (ty, shape) => problems.push(format!(
                    "{what} `{}`: expected float32 {}, found {} {:?}",
                    spec.name,
                    ShapeText(spec.shape),
                    ty.map_or("non-tensor".to_owned(), |t| format!("{t:?}").to_lowercase()),
                    shape.map(|s| s.to_vec()).unwrap_or_default()
                )),
            }
        }
        for outlet in outlets {
            if what == "input" && !specs.iter().any(|s| s.name == outlet.name()) {
                problems.push(format!(
                    "unexpected input `{}` (the contract has {})",
                    outlet.name(),
                    specs.iter().map(|s| s.name).collect::<Vec<_>>().join(", ")
                ));
            }
        }
    };
    compare("input", contract.inputs, session.inputs());
    compare("output", contract.outputs, session.outputs());
    if problems.is_empty() {
        Ok(())
    } else {
        Err(ContractError {
            path: path.to_path_buf(),
            kind: contract.kind,
            problems,
        })
    }
}
