//! Action labels: for a view of frame t (real, or a perturbed camera tilde), the motion that
//! leads to frame t+k of the trajectory: `tilde_from_(t+k) = inv(t_from_tilde) * t_from_(t+k)`,
//! with `t_from_(t+k) = inv(world_from_t) * world_from_(t+k)`. And the rule for which views
//! are labelled ([`LabelRule`]): the `label` operator's parameters, resolved against the
//! task presets, deciding each view's target frame or why it is left out.

use nalgebra::Isometry3;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::augment::perturb::TaskPreset;
use crate::frame::{Perturbation, TranslationUnits};

/// How far ahead a label's target frame lies: a count of frames of the original recording,
/// or a time, turned into frames by the trajectory's own frame rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Horizon {
    Frames(u64),
    Secs(f64),
}

/// The reference's GoPro logs run at 59.94 fps; its horizons of 30 (synthesized views) and
/// 10 (real views) raw frames are these times.
pub const GOPRO_FPS: f64 = 60_000.0 / 1001.0;

impl Horizon {
    /// Frames ahead on a trajectory with `period_secs` between frames: a time is rounded to
    /// the nearest whole frame, at least one. `None` when a time is asked of a trajectory
    /// whose frame rate is unknown (fewer than two frames with distinct stamps).
    pub fn frames(self, period_secs: f64) -> Option<u64> {
        match self {
            Horizon::Frames(k) => Some(k),
            Horizon::Secs(secs) if period_secs > 0.0 => {
                Some(((secs / period_secs).round() as u64).max(1))
            }
            Horizon::Secs(_) => None,
        }
    }
}

impl std::fmt::Display for Horizon {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Horizon::Frames(k) => write!(f, "{k} frames"),
            Horizon::Secs(s) => write!(f, "{s:.3} s"),
        }
    }
}

/// `t_from_(t+k)`: the pose of camera t+k in camera t.
pub fn relative(
    world_from_t: &Isometry3<f64>,
    world_from_target: &Isometry3<f64>,
) -> Isometry3<f64> {
    world_from_t.inverse() * world_from_target
}

/// The label of a view: `view_from_target` for the real view (`t_from_tilde` None) or
/// `inv(t_from_tilde) * t_from_target` for a perturbed one.
pub fn view_from_target(
    t_from_target: &Isometry3<f64>,
    t_from_tilde: Option<&Isometry3<f64>>,
) -> Isometry3<f64> {
    match t_from_tilde {
        None => *t_from_target,
        Some(t_from_tilde) => t_from_tilde.inverse() * t_from_target,
    }
}

/// The translation label in the chosen units; `scale` is the divisor for the scaled units
/// (the trajectory's step for `TrajectoryScale`, the parameter for `FixedScale`).
pub fn translation_label(
    view_from_target: &Isometry3<f64>,
    units: TranslationUnits,
    scale: f64,
) -> [f64; 3] {
    let t = view_from_target.translation.vector;
    let scaled = match units {
        TranslationUnits::Metric => t,
        TranslationUnits::Unit => {
            let n = t.norm();
            if n > 0.0 { t / n } else { t }
        }
        TranslationUnits::TrajectoryScale | TranslationUnits::FixedScale => {
            if scale > 0.0 {
                t / scale
            } else {
                t
            }
        }
    };
    [scaled.x, scaled.y, scaled.z]
}

/// A rotation as a rotation vector: axis times angle in radians.
pub fn rotation_vector(pose: &Isometry3<f64>) -> [f64; 3] {
    let v = pose.rotation.scaled_axis();
    [v.x, v.y, v.z]
}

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
    pub units: Option<TranslationUnits>,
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
    pub units: TranslationUnits,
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
            units: TranslationUnits::Unit,
        },
        TaskPreset::Stack => LabelPreset {
            horizon: gopro(30.0),
            real_horizon: gopro(10.0),
            dof: Dof::Translation,
            units: TranslationUnits::Unit,
        },
        TaskPreset::Pour | TaskPreset::Hang => LabelPreset {
            horizon: gopro(30.0),
            real_horizon: gopro(10.0),
            dof: Dof::Full,
            units: TranslationUnits::Metric,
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
            units: TranslationUnits::Metric,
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

#[derive(Debug, thiserror::Error)]
pub enum LabelError {
    #[error(
        "{log}: the horizon is {horizon}, but the log's frame rate is unknown (fewer than two frames with distinct stamps): give it in frames (label.k)"
    )]
    NoFrameRate { log: String, horizon: Horizon },
}

/// A `label` node's parameters, resolved: what [`LabelRule::target`] decides by.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelRule {
    pub config: LabelConfig,
    pub settings: LabelPreset,
}

/// Why `label` leaves views out (the name counted in the run report) and what to change,
/// in [`Dropped`] order: `label` and `perturb-sample` report them as their filters.
pub const DROPPED: [(&str, &str); 2] = [
    (
        "static-frame",
        "the synthesized views' source frames move less than min_motion (trajectory units) and min_motion_deg toward their target frame: the horizon is short for this log's frame rate and speed; give it in seconds (label.horizon_secs) or more frames (label.k), set a task preset (label.preset), or lower label.min_motion",
    ),
    (
        "no-target-frame",
        "the target frame t + k lies past the end of the trajectory or on a lost frame: the horizon is long for these logs; shorten label.k or label.horizon_secs (and k_real / horizon_real_secs)",
    ),
];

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
            Dropped::StaticFrame => DROPPED[0].0,
            Dropped::NoTargetFrame => DROPPED[1].0,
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

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};

    #[test]
    fn the_label_moves_the_view_camera_onto_the_target_camera() {
        let world_from_t = Isometry3::from_parts(
            Translation3::new(1.0, 2.0, 0.5),
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.3),
        );
        let world_from_target = Isometry3::from_parts(
            Translation3::new(1.05, 2.0, 0.45),
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.35),
        );
        let t_from_tilde = Isometry3::from_parts(
            Translation3::new(0.0, 0.03, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.1),
        );
        let t_from_target = relative(&world_from_t, &world_from_target);
        let label = view_from_target(&t_from_target, Some(&t_from_tilde));
        // Composing the perturbed camera's pose with the label gives the target camera.
        let world_from_tilde = world_from_t * t_from_tilde;
        let reached = world_from_tilde * label;
        assert!((reached.to_homogeneous() - world_from_target.to_homogeneous()).norm() < 1e-12);
        // The target camera's centre, seen from the perturbed camera, is the label translation.
        let centre_in_tilde = world_from_tilde.inverse() * (world_from_target * Point3::origin());
        assert!((centre_in_tilde.coords - label.translation.vector).norm() < 1e-12);
    }

    #[test]
    fn units() {
        let p = Isometry3::translation(0.03, 0.0, 0.04);
        assert_eq!(
            translation_label(&p, TranslationUnits::Metric, 0.0),
            [0.03, 0.0, 0.04]
        );
        let u = translation_label(&p, TranslationUnits::Unit, 0.0);
        assert!((u[0] - 0.6).abs() < 1e-12 && (u[2] - 0.8).abs() < 1e-12);
        let s = translation_label(&p, TranslationUnits::TrajectoryScale, 0.01);
        assert!((s[0] - 3.0).abs() < 1e-12 && (s[2] - 4.0).abs() < 1e-12);
    }
}
