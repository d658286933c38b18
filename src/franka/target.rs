//! From a relative end-effector action (in the camera frame of the frame it was computed from)
//! to a target pose in the robot's base frame, through the current end-effector pose and the
//! hand-camera extrinsics `ee_from_camera`; the workspace box and the largest step are checked
//! again here, whatever the engine checked.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::Serialize;

use crate::transport::shm::ActionRecord;

/// How an action's numbers are read.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActionMode {
    /// The translation is a direction: the camera moves `step_m` along it (DMD's 1 cm step);
    /// a rotation, if present, is ignored.
    Direction { step_m: f64 },
    /// The translation (m) and rotation vector (rad) are the relative pose
    /// `camera_from_camera_target`; no rotation means none.
    Pose,
}

/// An axis-aligned box in the base frame the end effector must stay in (m).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct WorkspaceBox {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

impl WorkspaceBox {
    pub fn contains(&self, p: &Vector3<f64>) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] && p[i] <= self.max[i])
    }
}

/// Everything that turns actions into targets.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TargetOptions {
    pub mode: ActionMode,
    /// The camera's pose on the hand (camera in OpenCV axes, EE as the robot reports `O_T_EE`).
    #[serde(serialize_with = "serialize_pose")]
    pub ee_from_camera: Isometry3<f64>,
    pub workspace: WorkspaceBox,
    /// The largest end-effector displacement one action may ask for (m).
    pub max_step_m: f64,
    /// The largest end-effector rotation one action may ask for (rad).
    pub max_step_rad: f64,
}

fn serialize_pose<S: serde::Serializer>(pose: &Isometry3<f64>, s: S) -> Result<S::Ok, S::Error> {
    let t = pose.translation.vector;
    let q = pose.rotation.coords; // (x, y, z, w)
    serde::Serialize::serialize(&[t.x, t.y, t.z, q.x, q.y, q.z, q.w], s)
}

/// Why an action was refused (the arm holds instead).
#[derive(Debug, Clone, PartialEq, thiserror::Error, Serialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum TargetError {
    #[error("the action has a non-finite value: {values:?}")]
    NonFinite { values: [f64; 6] },
    #[error("a direction action with no direction (translation norm {norm:e})")]
    NoDirection { norm: f64 },
    #[error(
        "the action moves the end effector {step_m:.4} m, more than the largest step {max_m} m"
    )]
    StepTooLarge { step_m: f64, max_m: f64 },
    #[error(
        "the action turns the end effector {step_rad:.4} rad, more than the largest step {max_rad} rad"
    )]
    TurnTooLarge { step_rad: f64, max_rad: f64 },
    #[error("the target {target:?} is outside the workspace box {min:?} to {max:?}")]
    OutsideWorkspace {
        target: [f64; 3],
        min: [f64; 3],
        max: [f64; 3],
    },
}

impl TargetError {
    /// A short name for counting refusals by kind.
    pub fn kind(&self) -> &'static str {
        match self {
            TargetError::NonFinite { .. } => "non-finite",
            TargetError::NoDirection { .. } => "no-direction",
            TargetError::StepTooLarge { .. } => "step-too-large",
            TargetError::TurnTooLarge { .. } => "turn-too-large",
            TargetError::OutsideWorkspace { .. } => "outside-workspace",
        }
    }
}

/// `camera_from_camera_target` for an action under a mode.
fn camera_motion(action: &ActionRecord, mode: ActionMode) -> Result<Isometry3<f64>, TargetError> {
    let t = Vector3::from(action.translation);
    let r = Vector3::from(action.rotation.unwrap_or_default());
    if !(t.iter().chain(r.iter()).all(|v| v.is_finite())) {
        return Err(TargetError::NonFinite {
            values: [t.x, t.y, t.z, r.x, r.y, r.z],
        });
    }
    Ok(match mode {
        ActionMode::Direction { step_m } => {
            let norm = t.norm();
            if norm < 1e-9 {
                return Err(TargetError::NoDirection { norm });
            }
            Isometry3::translation(
                t.x / norm * step_m,
                t.y / norm * step_m,
                t.z / norm * step_m,
            )
        }
        ActionMode::Pose => {
            Isometry3::from_parts(Translation3::from(t), UnitQuaternion::from_scaled_axis(r))
        }
    })
}

/// The base-frame target of `action` taken from the end-effector pose `base_from_ee`:
/// `base_from_ee * ee_from_camera * camera_from_camera_target * camera_from_ee`.
pub fn target_from_action(
    base_from_ee: &Isometry3<f64>,
    action: &ActionRecord,
    options: &TargetOptions,
) -> Result<Isometry3<f64>, TargetError> {
    let motion = camera_motion(action, options.mode)?;
    let ee_from_camera = options.ee_from_camera;
    let target = base_from_ee * ee_from_camera * motion * ee_from_camera.inverse();
    let (step_m, step_rad) = crate::geometry::pose_distance(base_from_ee, &target);
    if step_m.is_nan() || step_m > options.max_step_m {
        return Err(TargetError::StepTooLarge {
            step_m,
            max_m: options.max_step_m,
        });
    }
    if step_rad.is_nan() || step_rad > options.max_step_rad {
        return Err(TargetError::TurnTooLarge {
            step_rad,
            max_rad: options.max_step_rad,
        });
    }
    let p = target.translation.vector;
    if !options.workspace.contains(&p) {
        return Err(TargetError::OutsideWorkspace {
            target: [p.x, p.y, p.z],
            min: options.workspace.min,
            max: options.workspace.max,
        });
    }
    Ok(target)
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use std::f64::consts::FRAC_PI_2;

    /// The hand pointing down (EE z along base -z), as the FR3 stands at its ready pose.
    fn base_from_ee() -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(0.3, 0.0, 0.5),
            UnitQuaternion::from_scaled_axis(Vector3::new(std::f64::consts::PI, 0.0, 0.0)),
        )
    }

    fn options(mode: ActionMode, ee_from_camera: Isometry3<f64>) -> TargetOptions {
        TargetOptions {
            mode,
            ee_from_camera,
            workspace: WorkspaceBox {
                min: [0.1, -0.5, 0.05],
                max: [0.8, 0.5, 0.9],
            },
            max_step_m: 0.05,
            max_step_rad: 0.35,
        }
    }

    fn action(t: [f64; 3], r: Option<[f64; 3]>) -> ActionRecord {
        ActionRecord {
            translation: t,
            rotation: r,
            gripper: None,
            hold: 0,
            ..Default::default()
        }
    }

    #[test]
    fn a_step_forward_along_the_optical_axis_moves_down_for_a_downward_camera() {
        // Camera axes equal to EE axes: camera z (forward) is EE z, which points down.
        let o = options(
            ActionMode::Direction { step_m: 0.01 },
            Isometry3::identity(),
        );
        let t = target_from_action(&base_from_ee(), &action([0.0, 0.0, 5.0], None), &o).unwrap();
        assert_relative_eq!(
            t.translation.vector,
            Vector3::new(0.3, 0.0, 0.49),
            epsilon = 1e-12
        );
        assert_relative_eq!(
            t.rotation.angle_to(&base_from_ee().rotation),
            0.0,
            epsilon = 1e-12
        );
    }

    #[test]
    fn the_extrinsics_rotate_the_step_into_the_hand() {
        // The camera turned 90 degrees about EE z: camera x is EE y, which at the ready pose
        // (EE rotated pi about base x) is base -y.
        let ee_from_camera = Isometry3::from_parts(
            Translation3::new(0.05, 0.0, 0.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, FRAC_PI_2)),
        );
        let o = options(ActionMode::Direction { step_m: 0.01 }, ee_from_camera);
        let t = target_from_action(&base_from_ee(), &action([1.0, 0.0, 0.0], None), &o).unwrap();
        assert_relative_eq!(
            t.translation.vector,
            Vector3::new(0.3, -0.01, 0.5),
            epsilon = 1e-12
        );
    }

    #[test]
    fn a_camera_turn_is_a_turn_about_the_camera_not_the_flange() {
        // The camera 10 cm ahead of the EE along EE z; turning the camera about its own y axis
        // swings the EE around the camera centre, so the EE moves as well as turns.
        let ee_from_camera = Isometry3::translation(0.0, 0.0, 0.1);
        let o = options(ActionMode::Pose, ee_from_camera);
        let turn = 0.2;
        let t = target_from_action(
            &base_from_ee(),
            &action([0.0; 3], Some([0.0, turn, 0.0])),
            &o,
        )
        .unwrap();
        let camera_before = base_from_ee() * ee_from_camera;
        let camera_after = t * ee_from_camera;
        assert_relative_eq!(
            camera_before.translation.vector,
            camera_after.translation.vector,
            epsilon = 1e-12
        );
        assert_relative_eq!(
            camera_before.rotation.angle_to(&camera_after.rotation),
            turn,
            epsilon = 1e-12
        );
        let (moved, _) = crate::geometry::pose_distance(&base_from_ee(), &t);
        assert!(moved > 0.015, "{moved}");
    }

    #[test]
    fn large_steps_turns_escapes_and_garbage_are_refused() {
        let o = options(ActionMode::Pose, Isometry3::identity());
        let from = base_from_ee();
        let e = target_from_action(&from, &action([0.0, 0.0, 0.2], None), &o).unwrap_err();
        assert!(matches!(e, TargetError::StepTooLarge { .. }), "{e}");
        let e =
            target_from_action(&from, &action([0.0; 3], Some([0.0, 0.0, 1.0])), &o).unwrap_err();
        assert!(matches!(e, TargetError::TurnTooLarge { .. }), "{e}");
        // 4 cm down from 0.5 m is fine; from 0.08 m it leaves the box at 0.05 m.
        let low = Isometry3::from_parts(Translation3::new(0.3, 0.0, 0.08), from.rotation);
        assert!(target_from_action(&from, &action([0.0, 0.0, 0.04], None), &o).is_ok());
        let e = target_from_action(&low, &action([0.0, 0.0, 0.04], None), &o).unwrap_err();
        assert!(matches!(e, TargetError::OutsideWorkspace { .. }), "{e}");
        assert_eq!(e.kind(), "outside-workspace");
        let e = target_from_action(&from, &action([f64::NAN, 0.0, 0.0], None), &o).unwrap_err();
        assert!(matches!(e, TargetError::NonFinite { .. }));
        let d = options(
            ActionMode::Direction { step_m: 0.01 },
            Isometry3::identity(),
        );
        let e = target_from_action(&from, &action([0.0; 3], None), &d).unwrap_err();
        assert!(matches!(e, TargetError::NoDirection { .. }));
    }
}
