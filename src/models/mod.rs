//! The learned models, run on the real ONNX Runtime: finding and loading the runtime,
//! model contracts checked when a session opens, and the samplers of the diffusion
//! synthesizer.

pub mod contract;
pub mod diffusion;
pub mod pillow;
pub mod policy;
pub mod runtime;
pub mod sampler;
pub mod source_view;

use std::path::PathBuf;

use contract::ContractError;
use runtime::RuntimeError;

/// What can go wrong opening or running a model (the policy or the synthesizer's three).
#[derive(Debug, Clone, thiserror::Error)]
pub enum ModelError {
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    #[error(transparent)]
    Contract(#[from] ContractError),
    #[error("{}: inference failed: {detail}", path.display())]
    Run { path: PathBuf, detail: String },
    #[error("{}: output `{name}` has {found} values for a batch of {batch}, expected {expected}", path.display())]
    OutputSize {
        path: PathBuf,
        name: &'static str,
        found: usize,
        batch: usize,
        expected: usize,
    },
    #[error("image of {width}x{height} has {found} bytes, expected {expected} (RGB8)")]
    ImageSize {
        width: u32,
        height: u32,
        found: usize,
        expected: usize,
    },
    #[error(
        "resizing a {width}x{height} image to the policy's {side}x{side} input failed: {detail}"
    )]
    Resize {
        width: u32,
        height: u32,
        side: u32,
        detail: String,
    },
    #[error("view {index} of the batch: {source}")]
    SourceView {
        index: usize,
        #[source]
        source: source_view::SourceViewError,
    },
    #[error("{}: metadata `{}` is not a preprocessing record: {detail}", path.display(), policy::PREPROCESS_KEY)]
    Metadata { path: PathBuf, detail: String },
    #[error("{}: input `image` is {height}x{width}; the policy's input must be square", path.display())]
    NotSquare {
        path: PathBuf,
        height: i64,
        width: i64,
    },
    #[error("{}: metadata `{}` says {what} {declared}, but {found}", path.display(), policy::PREPROCESS_KEY)]
    Disagrees {
        path: PathBuf,
        what: &'static str,
        declared: String,
        found: String,
    },
    #[error(
        "{}: metadata `{}` is {found:?}, expected \"metric\" or \"trajectory-scale\" (the pose units the score model was trained with)",
        path.display(),
        diffusion::POSE_UNITS_KEY
    )]
    PoseUnitsMetadata { path: PathBuf, found: String },
    #[error(
        "the model's length unit must be a finite number > 0, found {unit} (a trajectory with no motion has no scale)"
    )]
    LengthUnit { unit: f64 },
}
