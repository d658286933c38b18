//! Guiding, for recording demonstrations (`dmdflow franka --guiding`): the FR3 is put in
//! guiding mode with all six axes free, so a person moves it by hand (the pilot's enabling
//! button), and the bridge only reads its states, handing every n-th to the pose publisher
//! (`franka::poses`). No motion is commanded, so there is nothing to hold.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use crossbeam_channel::{Sender, TrySendError};
use serde::Serialize;

use super::link::pose_from_column_major;
use super::poses::ArmPose;
use crate::clock::wall_clock_nanos;

/// What a guiding session saw.
#[derive(Debug, Clone, Default, Serialize)]
pub struct GuideReport {
    pub states: u64,
    /// Robot time from the first state to the last (s).
    pub robot_secs: f64,
    /// States whose `O_T_EE` was not a rigid transform (not published).
    pub bad_states: u64,
    /// States the publisher had no room for.
    pub dropped: u64,
}

/// Failures of guiding.
#[derive(Debug, thiserror::Error)]
pub enum GuideError {
    #[error("cannot connect to the robot at {address}: {detail}")]
    Connect { address: String, detail: String },
    #[error("the robot at {address} refused guiding mode: {detail}")]
    GuidingMode { address: String, detail: String },
    #[error("reading the robot at {address} failed after {states} states: {detail}")]
    Read {
        address: String,
        states: u64,
        detail: String,
    },
}

/// Connects, frees all six axes for guiding and reads states until `stop` is set or
/// `max_secs` pass.
pub fn guide(
    address: &str,
    realtime: franka::RealtimeConfig,
    to_publisher: &Sender<ArmPose>,
    every_cycles: u64,
    stop: &AtomicBool,
    max_secs: Option<f64>,
) -> Result<GuideReport, GuideError> {
    let robot =
        franka::Robot::with_options(address, franka::RobotOptions::new(realtime)).map_err(|e| {
            GuideError::Connect {
                address: address.to_owned(),
                detail: e.to_string(),
            }
        })?;
    robot
        .set_guiding_mode([true; 6], false)
        .map_err(|e| GuideError::GuidingMode {
            address: address.to_owned(),
            detail: e.to_string(),
        })?;
    let mut report = GuideReport::default();
    let started = Instant::now();
    let mut first_millis = None;
    let every = every_cycles.max(1);
    let result = robot.read(|state| {
        let millis = state.time.as_millis();
        let first = *first_millis.get_or_insert(millis);
        report.robot_secs = millis.saturating_sub(first) as f64 / 1000.0;
        if report.states.is_multiple_of(every) {
            match pose_from_column_major(&state.O_T_EE) {
                Some(base_from_ee) => {
                    let pose = ArmPose {
                        wall_nanos: wall_clock_nanos(),
                        robot_nanos: millis.saturating_sub(first) * 1_000_000,
                        base_from_ee,
                    };
                    if let Err(TrySendError::Full(_)) = to_publisher.try_send(pose) {
                        report.dropped += 1;
                    }
                }
                None => report.bad_states += 1,
            }
        }
        report.states += 1;
        let timed_out = max_secs.is_some_and(|m| started.elapsed().as_secs_f64() >= m);
        !(stop.load(Ordering::SeqCst) || timed_out)
    });
    result.map_err(|e| GuideError::Read {
        address: address.to_owned(),
        states: report.states,
        detail: e.to_string(),
    })?;
    Ok(report)
}
