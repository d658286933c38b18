//! `label`: the action for every view toward frame t+k of its trajectory, 3-DoF or 6-DoF, in
//! metric, unit or scaled translation units. Views of frames with no t+k, and of near-static
//! frames, are filtered and counted. [`target`] is the one rule for which views `label`
//! keeps: `perturb-sample` asks it too, so it never emits a view `label` would drop.

use std::sync::Arc;

use nalgebra::Isometry3;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::augment::label::{relative, rotation_vector, translation_label, view_from_target};
use crate::frame::{Frame, FrameKind, LabeledSample, Perturbation, TranslationUnits};
use crate::operator::{
    BoxError, Built, NodeContext, OperatorKind, ParamProblem, PerFrame, PerFrameNode, PortSpec,
    Prepared,
};
use crate::transport::Emitter;

pub struct Label;

/// Degrees of freedom of the action.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Dof {
    /// Translation only (pushing, stacking).
    #[default]
    Translation,
    /// Translation and rotation (pouring, hanging).
    Full,
}

/// How translation labels are scaled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Units {
    /// As the poses give it (metres for metric trajectories).
    #[default]
    Metric,
    /// Normalised to unit length: a direction (the paper, for unknown scale).
    Unit,
    /// Divided by the trajectory's largest adjacent-frame step (the released code).
    TrajectoryScale,
    /// Divided by `scale_factor`.
    FixedScale,
}

/// Parameters of `label`.
#[derive(Debug, Clone, PartialEq, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct LabelConfig {
    /// Label toward frame t+k.
    #[serde(default = "default_k")]
    pub k: u64,
    #[serde(default)]
    pub dof: Dof,
    #[serde(default)]
    pub units: Units,
    /// The divisor for units = "fixed-scale".
    #[serde(default)]
    pub scale_factor: Option<f64>,
    /// Skip source frames whose motion to t+k is below both this translation (trajectory
    /// units) and `min_motion_deg`.
    #[serde(default = "default_min_motion")]
    pub min_motion: f64,
    #[serde(default = "default_min_motion_deg")]
    pub min_motion_deg: f64,
}

fn default_k() -> u64 {
    3
}
fn default_min_motion() -> f64 {
    0.01
}
fn default_min_motion_deg() -> f64 {
    1.0
}

impl OperatorKind for Label {
    type Config = LabelConfig;
    const NAME: &'static str = "label";
    const SUMMARY: &'static str = "Labels every view with the action toward frame t+k: tilde_from_(t+k) = inv(t_from_tilde) * t_from_(t+k).";
    const INPUTS: &'static [PortSpec] = &[PortSpec::input(
        "views",
        FrameKind::SynthesizedView,
        "view images",
    )];
    const OUTPUTS: &'static [PortSpec] = &[PortSpec::output(
        "samples",
        FrameKind::LabeledSample,
        "labeled samples, in input order",
    )];

    fn check(config: &Self::Config, _ctx: &NodeContext) -> Vec<ParamProblem> {
        let mut problems = Vec::new();
        if config.k == 0 {
            problems.push(ParamProblem::new("k", "must be at least 1"));
        }
        match (config.units, config.scale_factor) {
            (Units::FixedScale, None) => problems.push(ParamProblem::new(
                "scale_factor",
                "units = \"fixed-scale\" needs scale_factor",
            )),
            (Units::FixedScale, Some(s)) if !(s.is_finite() && s > 0.0) => problems.push(
                ParamProblem::new("scale_factor", "must be a finite number > 0"),
            ),
            (units, Some(_)) if units != Units::FixedScale => problems.push(ParamProblem::new(
                "scale_factor",
                "is used only with units = \"fixed-scale\"",
            )),
            _ => {}
        }
        if !(config.min_motion >= 0.0 && config.min_motion_deg >= 0.0) {
            problems.push(ParamProblem::new("min_motion", "thresholds must be >= 0"));
        }
        problems
    }

    fn build(config: Self::Config, _ctx: &NodeContext) -> Result<Built, BoxError> {
        Ok(Built::PerFrame(PerFrameNode::new(LabelNode { config })))
    }
}

struct LabelNode {
    config: LabelConfig,
}

/// Why `label` leaves a view out (counted under this name in the run report).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dropped {
    /// The trajectory has no frame t+k.
    NoTargetFrame,
    /// The camera moves less than both thresholds from t to t+k.
    StaticFrame,
}

impl Dropped {
    pub fn reason(self) -> &'static str {
        match self {
            Dropped::NoTargetFrame => "no-target-frame",
            Dropped::StaticFrame => "static-frame",
        }
    }
}

/// The rule for which views `label` keeps: a kept view's source camera to its target t+k
/// (`t_from_target`), or why it is left out. The one place this is decided: `label` labels
/// by it and `perturb-sample` asks it before emitting a view, so no view is synthesized only
/// to be dropped.
pub fn target(config: &LabelConfig, view: &Perturbation) -> Result<Isometry3<f64>, Dropped> {
    let t = view.source.image.origin.sequence;
    let world_from_target = view
        .trajectory
        .world_from_camera
        .get(&(t + config.k))
        .ok_or(Dropped::NoTargetFrame)?;
    let t_from_target = relative(&view.source.world_from_camera, world_from_target);
    let moved = t_from_target.translation.vector.norm();
    let turned = t_from_target.rotation.angle().to_degrees();
    if moved < config.min_motion && turned < config.min_motion_deg {
        return Err(Dropped::StaticFrame);
    }
    Ok(t_from_target)
}

/// Per-frame: a view's label needs only the view and the trajectory it carries.
impl PerFrame for LabelNode {
    fn process(&self, _port: usize, frame: Frame, out: &mut Emitter) -> Result<Prepared, BoxError> {
        let view = frame.into_synthesized_view()?;
        let p = &view.perturbation;
        let t = p.source.image.origin.sequence;
        let t_from_target = match target(&self.config, p) {
            Ok(t_from_target) => t_from_target,
            Err(dropped) => {
                out.filter(dropped.reason());
                return Ok(None);
            }
        };
        let label = view_from_target(&t_from_target, p.t_from_tilde.as_ref());
        let (units, scale) = match self.config.units {
            Units::Metric => (TranslationUnits::Metric, 1.0),
            Units::Unit => (TranslationUnits::Unit, 1.0),
            Units::TrajectoryScale => (TranslationUnits::TrajectoryScale, p.trajectory.max_step),
            Units::FixedScale => (
                TranslationUnits::FixedScale,
                self.config.scale_factor.unwrap_or(1.0),
            ),
        };
        let sample = LabeledSample {
            k: self.config.k,
            translation: translation_label(&label, units, scale),
            units,
            rotation: (self.config.dof == Dof::Full).then(|| rotation_vector(&label)),
            gripper: p.trajectory.gripper.get(&t).copied(),
            view_from_target: label,
            view,
        };
        out.emit(0, Frame::LabeledSample(Arc::new(sample)))?;
        Ok(None)
    }
}
