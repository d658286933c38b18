//! `label`: the action for every view toward frame t+k of its trajectory, 3-DoF or 6-DoF, in
//! metric, unit or scaled translation units. Horizons count frames of the original recording
//! (lost frames leave gaps) or seconds, with real views on their own horizon; presets set
//! them as the reference does. Views of frames with no t+k, and synthesized views of
//! near-static frames, are filtered and counted. [`LabelRule::target`] is the one rule for
//! which views `label` keeps: `perturb-sample` asks it too, so it never emits a view `label`
//! would drop.

use std::sync::Arc;

use nalgebra::Isometry3;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::augment::label::{
    GOPRO_FPS, Horizon, relative, rotation_vector, translation_label, view_from_target,
};
use crate::augment::perturb::TaskPreset;
use crate::frame::{Frame, FrameKind, LabeledSample, Perturbation, TranslationUnits};
use crate::operator::{
    BoxError, Built, FilterReason, NodeContext, OperatorKind, ParamProblem, PerFrame, PerFrameNode, PortSpec,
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
    /// Divided by the trajectory's step size s (its largest per-frame step). The released
    /// code does not do this: it keeps raw trajectory units (`metric` here) and only scales
    /// its perturbations by s.
    TrajectoryScale,
    /// Divided by `scale_factor`.
    FixedScale,
}

/// Parameters of `label`.
#[derive(Debug, Clone, PartialEq, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct LabelConfig {
    /// Task preset (push, stack, pour, hang): the reference's horizons, degrees of freedom
    /// and translation units for the task; any parameter given overrides it.
    #[serde(default)]
    pub preset: Option<TaskPreset>,
    /// Horizon of synthesized views in policy steps of `stride` frames: the target is frame
    /// t + k * stride of the original recording (default 3, the paper's k).
    #[serde(default)]
    pub k: Option<u64>,
    /// Horizon of synthesized views as a time instead of `k`: rounded to whole frames at the
    /// log's own frame rate.
    #[serde(default)]
    pub horizon_secs: Option<f64>,
    /// Frames per policy step, for `k` and `k_real`.
    #[serde(default = "default_stride")]
    pub stride: u64,
    /// Horizon of real views in policy steps (default: the synthesized views' horizon).
    #[serde(default)]
    pub k_real: Option<u64>,
    /// Horizon of real views as a time instead of `k_real`.
    #[serde(default)]
    pub horizon_real_secs: Option<f64>,
    #[serde(default)]
    pub dof: Option<Dof>,
    #[serde(default)]
    pub units: Option<Units>,
    /// The divisor for units = "fixed-scale".
    #[serde(default)]
    pub scale_factor: Option<f64>,
    /// Skip synthesized views whose source frame moves less than both this translation
    /// (trajectory units) and `min_motion_deg` toward its target (the reference's filter;
    /// real views are never skipped for it).
    #[serde(default = "default_min_motion")]
    pub min_motion: f64,
    #[serde(default = "default_min_motion_deg")]
    pub min_motion_deg: f64,
}

fn default_stride() -> u64 {
    1
}
fn default_min_motion() -> f64 {
    0.01
}
fn default_min_motion_deg() -> f64 {
    1.0
}

/// The reference's label settings for a task.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LabelPreset {
    pub horizon: Horizon,
    pub real_horizon: Horizon,
    pub dof: Dof,
    pub units: Units,
}

/// Push is the paper's: synthesized views k = 3 frames ahead, real views the next frame
/// (`t_T_(t+1)`), unit-length translations (COLMAP has no scale; the policy regresses a
/// direction). Stack, pour and hang are the released code's
/// GoPro settings: synthesized views 30 raw frames ahead and real views 10 at 59.94 fps,
/// given as times so a log at another rate keeps them; stack regresses the normalised
/// translation, pour and hang the metric 6-DoF motion.
pub fn label_preset(preset: TaskPreset) -> LabelPreset {
    let gopro = |frames: f64| Horizon::Secs(frames / GOPRO_FPS);
    match preset {
        TaskPreset::Push => LabelPreset {
            horizon: Horizon::Frames(3),
            real_horizon: Horizon::Frames(1),
            dof: Dof::Translation,
            units: Units::Unit,
        },
        TaskPreset::Stack => LabelPreset {
            horizon: gopro(30.0),
            real_horizon: gopro(10.0),
            dof: Dof::Translation,
            units: Units::Unit,
        },
        TaskPreset::Pour | TaskPreset::Hang => LabelPreset {
            horizon: gopro(30.0),
            real_horizon: gopro(10.0),
            dof: Dof::Full,
            units: Units::Metric,
        },
    }
}

impl LabelConfig {
    /// The settings after the preset and the parameters that override it.
    pub fn resolved(&self) -> LabelPreset {
        let base = self.preset.map(label_preset).unwrap_or(LabelPreset {
            horizon: Horizon::Frames(3),
            real_horizon: Horizon::Frames(3),
            dof: Dof::Translation,
            units: Units::Metric,
        });
        let steps = |k: u64| Horizon::Frames(k * self.stride);
        let horizon = match (self.k, self.horizon_secs) {
            (Some(k), _) => steps(k),
            (None, Some(secs)) => Horizon::Secs(secs),
            (None, None) if self.stride != 1 => steps(3),
            (None, None) => base.horizon,
        };
        let real_horizon = match (self.k_real, self.horizon_real_secs) {
            (Some(k), _) => steps(k),
            (None, Some(secs)) => Horizon::Secs(secs),
            // A synthesized horizon given here, and none for real views: both the same.
            (None, None) if self.k.is_some() || self.horizon_secs.is_some() => horizon,
            (None, None) => base.real_horizon,
        };
        LabelPreset {
            horizon,
            real_horizon,
            dof: self.dof.unwrap_or(base.dof),
            units: self.units.unwrap_or(base.units),
        }
    }
}

/// Why `label` leaves views out, with what to change; `perturb-sample` counts the views it
/// leaves out for label under the same reasons.
pub const FILTERS: &[FilterReason] = &[
    FilterReason {
        reason: "static-frame",
        hint: "the synthesized views' source frames move less than min_motion (trajectory units) and min_motion_deg toward their target frame: the horizon is short for this log's frame rate and speed; give it in seconds (label.horizon_secs) or more frames (label.k), set a task preset (label.preset), or lower label.min_motion",
    },
    FilterReason {
        reason: "no-target-frame",
        hint: "the target frame t + k lies past the end of the trajectory or on a lost frame: the horizon is long for these logs; shorten label.k or label.horizon_secs (and k_real / horizon_real_secs)",
    },
];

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

    const FILTERS: &'static [FilterReason] = FILTERS;

    fn check(config: &Self::Config, _ctx: &NodeContext) -> Vec<ParamProblem> {
        let mut problems = Vec::new();
        for (name, k, secs) in [
            ("k", config.k, config.horizon_secs),
            ("k_real", config.k_real, config.horizon_real_secs),
        ] {
            if k == Some(0) {
                problems.push(ParamProblem::new(name, "must be at least 1"));
            }
            if k.is_some() && secs.is_some() {
                problems.push(ParamProblem::new(
                    name,
                    format!("give the horizon in steps ({name}) or in seconds, not both"),
                ));
            }
            if let Some(s) = secs
                && !(s.is_finite() && s > 0.0)
            {
                problems.push(ParamProblem::new(
                    name,
                    format!("the horizon in seconds must be a finite number > 0, found {s}"),
                ));
            }
        }
        if config.stride == 0 {
            problems.push(ParamProblem::new("stride", "must be at least 1"));
        }
        let units = config.resolved().units;
        match (units, config.scale_factor) {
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
        Ok(Built::PerFrame(PerFrameNode::new(LabelNode {
            rule: LabelRule::new(config),
        })))
    }
}

#[derive(Debug, thiserror::Error)]
pub enum LabelError {
    #[error(
        "{log}: the horizon is {horizon}, but the log's frame rate is unknown (fewer than two frames with distinct stamps): give it in frames (label.k)"
    )]
    NoFrameRate { log: String, horizon: Horizon },
}

struct LabelNode {
    rule: LabelRule,
}

/// A `label` node's parameters, resolved: what [`LabelRule::target`] decides by.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelRule {
    pub config: LabelConfig,
    pub settings: LabelPreset,
}

/// Why `label` leaves a view out (counted under this name in the run report).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dropped {
    /// The trajectory has no frame t+k (past its end, or a lost frame).
    NoTargetFrame,
    /// A synthesized view whose source camera moves less than both thresholds to t+k.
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

/// A kept view's target: frames ahead, the target frame, and the source camera to it.
#[derive(Debug, Clone, Copy)]
pub struct Target {
    pub k: u64,
    pub sequence: u64,
    pub t_from_target: Isometry3<f64>,
}

impl LabelRule {
    pub fn new(config: LabelConfig) -> LabelRule {
        LabelRule {
            settings: config.resolved(),
            config,
        }
    }

    /// The rule for which views `label` keeps: a kept view's target, or why it is left out;
    /// an error where the horizon cannot be resolved. The one place this is decided: `label`
    /// labels by it and `perturb-sample` asks it before emitting a view, so no view is
    /// synthesized only to be dropped.
    pub fn target(&self, p: &Perturbation) -> Result<Result<Target, Dropped>, LabelError> {
        let horizon = if p.t_from_tilde.is_some() {
            self.settings.horizon
        } else {
            self.settings.real_horizon
        };
        let Some(k) = horizon.frames(p.trajectory.clock.period_secs) else {
            return Err(LabelError::NoFrameRate {
                log: p.trajectory.log.to_string(),
                horizon,
            });
        };
        let t = p.source.image.origin.sequence;
        let Some((sequence, world_from_target)) = p
            .trajectory
            .clock
            .ahead(t, k)
            .and_then(|target| Some((target, p.trajectory.world_from_camera.get(&target)?)))
        else {
            return Ok(Err(Dropped::NoTargetFrame));
        };
        let t_from_target = relative(&p.source.world_from_camera, world_from_target);
        let moved = t_from_target.translation.vector.norm();
        let turned = t_from_target.rotation.angle().to_degrees();
        // The reference filters only the views it synthesizes: a real frame is a real frame.
        if p.t_from_tilde.is_some()
            && moved < self.config.min_motion
            && turned < self.config.min_motion_deg
        {
            return Ok(Err(Dropped::StaticFrame));
        }
        Ok(Ok(Target {
            k,
            sequence,
            t_from_target,
        }))
    }
}

/// Per-frame: a view's label needs only the view and the trajectory it carries.
impl PerFrame for LabelNode {
    type Prepared = ();

    fn process(&self, _port: usize, frame: Frame, out: &mut Emitter) -> Result<(), BoxError> {
        let view = frame.into_synthesized_view()?;
        let Target {
            k,
            sequence: target,
            t_from_target,
        } = match self.rule.target(&view.perturbation)? {
            Ok(found) => found,
            Err(dropped) => {
                out.filter(dropped.reason());
                return Ok(());
            }
        };
        let p = &view.perturbation;
        let t = p.source.image.origin.sequence;
        let label = view_from_target(&t_from_target, p.t_from_tilde.as_ref());
        let (units, scale) = match self.rule.settings.units {
            Units::Metric => (TranslationUnits::Metric, 1.0),
            Units::Unit => (TranslationUnits::Unit, 1.0),
            Units::TrajectoryScale => (TranslationUnits::TrajectoryScale, p.trajectory.max_step),
            Units::FixedScale => (
                TranslationUnits::FixedScale,
                self.rule.config.scale_factor.unwrap_or(1.0),
            ),
        };
        let sample = LabeledSample {
            k,
            target_sequence: target,
            translation: translation_label(&label, units, scale),
            units,
            rotation: (self.rule.settings.dof == Dof::Full).then(|| rotation_vector(&label)),
            gripper: p.trajectory.gripper.get(&t).copied(),
            view_from_target: label,
            view,
        };
        out.emit(0, Frame::LabeledSample(Arc::new(sample)))?;
        Ok(())
    }
}
