//! The arm as the bridge loop sees it: a state each cycle, a pose command back. `FciLink` is the
//! real one over `franka-rs` (a Cartesian pose motion); tests drive the loop through fakes.

use nalgebra::{Isometry3, Matrix3};
use serde::Serialize;

/// What the loop needs from one robot state.
#[derive(Debug, Clone, Copy)]
pub struct ArmState {
    /// The measured end-effector pose `O_T_EE`.
    pub base_from_ee: Isometry3<f64>,
    /// The robot's last commanded pose `O_T_EE_c`, when it reports a valid one.
    pub commanded: Option<Isometry3<f64>>,
    /// Robot time since the previous state (0 for the first), seconds.
    pub period_secs: f64,
}

/// Why the link to the arm ended.
#[derive(Debug, Clone, PartialEq, thiserror::Error, Serialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum LinkError {
    #[error("connection to the robot lost: {detail}")]
    ConnectionLost { detail: String },
    #[error("the robot stopped the motion: {message}{}", names_suffix(errors))]
    Robot {
        message: String,
        move_status: Option<String>,
        /// libfranka's names of the error flags the robot set (`cartesian_reflex`, ...).
        errors: Vec<String>,
    },
    #[error("the robot refused the command: {detail}")]
    Refused { detail: String },
}

fn names_suffix(errors: &[String]) -> String {
    if errors.is_empty() {
        String::new()
    } else {
        format!(" (errors: {})", errors.join(", "))
    }
}

/// One robot, one motion.
pub trait ArmLink {
    /// Waits for the next state.
    fn read(&mut self) -> Result<ArmState, LinkError>;
    /// Answers the last state with a pose; `finished` ends the motion there.
    fn send(&mut self, base_from_ee: &Isometry3<f64>, finished: bool) -> Result<(), LinkError>;
}

/// A column-major homogeneous matrix (libfranka's layout) as a pose; None unless it is a
/// finite rigid transform.
pub fn pose_from_column_major(m: &[f64; 16]) -> Option<Isometry3<f64>> {
    let r = Matrix3::new(m[0], m[4], m[8], m[1], m[5], m[9], m[2], m[6], m[10]);
    crate::geometry::isometry_from_rotation_matrix(&r, [m[12], m[13], m[14]]).ok()
}

pub fn column_major_from_pose(pose: &Isometry3<f64>) -> [f64; 16] {
    let mut out = [0.0; 16];
    out.copy_from_slice(pose.to_homogeneous().as_slice());
    out
}

/// The error names and the message of a `franka-rs` error.
pub fn link_error(e: franka::FrankaError) -> LinkError {
    match e {
        franka::FrankaError::Network(detail) => LinkError::ConnectionLost { detail },
        franka::FrankaError::Control(c) => LinkError::Robot {
            message: c.message,
            move_status: c.move_status.map(|s| format!("{s:?}")),
            errors: c
                .last_motion_errors
                .names()
                .into_iter()
                .map(String::from)
                .collect(),
        },
        other => LinkError::Refused {
            detail: other.to_string(),
        },
    }
}

/// A Cartesian pose motion on a real (or simulated) Franka over FCI.
pub struct FciLink<'a> {
    motion: franka::ActiveMotionGenerator<'a, franka::CartesianPose>,
}

impl<'a> FciLink<'a> {
    /// Starts a Cartesian pose motion tracked by the robot's Cartesian impedance controller.
    pub fn start(robot: &'a franka::Robot) -> Result<FciLink<'a>, LinkError> {
        let motion = robot
            .start_cartesian_pose_control(franka::MoveControllerMode::CartesianImpedance)
            .map_err(link_error)?;
        Ok(FciLink { motion })
    }
}

impl ArmLink for FciLink<'_> {
    fn read(&mut self) -> Result<ArmState, LinkError> {
        let (state, period) = self.motion.read_once().map_err(link_error)?;
        let base_from_ee =
            pose_from_column_major(&state.O_T_EE).ok_or_else(|| LinkError::Refused {
                detail: format!("the robot reported an invalid O_T_EE {:?}", state.O_T_EE),
            })?;
        Ok(ArmState {
            base_from_ee,
            commanded: pose_from_column_major(&state.O_T_EE_c),
            period_secs: period.as_secs_f64(),
        })
    }

    fn send(&mut self, base_from_ee: &Isometry3<f64>, finished: bool) -> Result<(), LinkError> {
        let mut command = franka::CartesianPose::new(column_major_from_pose(base_from_ee));
        command.motion_finished = finished;
        self.motion.write_once(&command, None).map_err(link_error)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    #[test]
    fn poses_round_trip_through_libfranka_layout() {
        let pose = Isometry3::from_parts(
            Translation3::new(0.3, -0.1, 0.5),
            UnitQuaternion::from_scaled_axis(Vector3::new(3.0, 0.2, -0.1)),
        );
        let m = column_major_from_pose(&pose);
        // Column major: the translation is the last column.
        assert_eq!([m[12], m[13], m[14], m[15]], [0.3, -0.1, 0.5, 1.0]);
        let back = pose_from_column_major(&m).unwrap();
        assert!(crate::geometry::pose_distance(&pose, &back).0 < 1e-12);
        assert!(back.rotation.angle_to(&pose.rotation) < 1e-12);
        assert!(pose_from_column_major(&[0.0; 16]).is_none());
    }

    #[test]
    fn robot_errors_keep_their_names() {
        let mut errors = franka::Errors::default();
        let i = franka::Errors::index_of("cartesian_reflex").unwrap();
        errors.0[i] = true;
        let mut c = franka::ControlException::new("libfranka: Move command aborted");
        c.last_motion_errors = errors;
        let e = link_error(franka::FrankaError::Control(c));
        assert_eq!(
            e.to_string(),
            "the robot stopped the motion: libfranka: Move command aborted (errors: cartesian_reflex)"
        );
    }
}
