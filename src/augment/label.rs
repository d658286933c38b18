//! Action labels: for a view of frame t (real, or a perturbed camera tilde), the motion that
//! leads to frame t+k of the trajectory: `tilde_from_(t+k) = inv(t_from_tilde) * t_from_(t+k)`,
//! with `t_from_(t+k) = inv(world_from_t) * world_from_(t+k)`.

use nalgebra::Isometry3;

use crate::frame::TranslationUnits;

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
