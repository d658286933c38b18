//! The Franka Hand beside the arm: a thread reads its state over the gripper's own FCI port
//! (`franka-rs`'s `Gripper`, port 1338 on the robot's host), turns each width into the
//! `/gripper` topic's discrete state (0 open, 1 closed, -1 closing, -2 opening) and keeps the
//! latest reading for the pose publisher, which sends it with every camera pose. The 1 kHz
//! loop never touches it.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use serde::Serialize;

use crate::frame::GripperReading;

/// How widths become states.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct GripperClassifier {
    /// Fingers moving faster than this (m/s) are closing or opening.
    pub moving_m_per_s: f64,
    /// Over this window (s): the gripper reports every few ms, so single readings are noisy.
    pub window_secs: f64,
    /// At rest at or below this width (m), or holding an object, the gripper is closed.
    pub closed_width_m: f64,
}

impl Default for GripperClassifier {
    fn default() -> Self {
        // The Franka Hand moves its fingers at up to 0.1 m/s; 5 mm/s over 50 ms is a
        // 0.25 mm change, above its reading noise and well below a deliberate motion.
        GripperClassifier {
            moving_m_per_s: 0.005,
            window_secs: 0.05,
            closed_width_m: 0.01,
        }
    }
}

/// The state of a gripper from its recent widths.
#[derive(Debug, Clone)]
pub struct GripperTracker {
    classifier: GripperClassifier,
    /// (gripper time in s, width in m), the last `window_secs` of them.
    recent: VecDeque<(f64, f64)>,
}

impl GripperTracker {
    pub fn new(classifier: GripperClassifier) -> Self {
        GripperTracker {
            classifier,
            recent: VecDeque::new(),
        }
    }

    /// Adds a reading at gripper time `secs` and says the state now.
    pub fn update(&mut self, secs: f64, width_m: f64, is_grasped: bool) -> GripperReading {
        self.recent.push_back((secs, width_m));
        while self.recent.len() > 2
            && self
                .recent
                .get(1)
                .is_some_and(|(t, _)| secs - t >= self.classifier.window_secs)
        {
            self.recent.pop_front();
        }
        let (t0, w0) = self.recent.front().copied().unwrap_or((secs, width_m));
        let speed = if secs - t0 >= self.classifier.window_secs {
            (width_m - w0) / (secs - t0)
        } else {
            0.0
        };
        let state = if speed <= -self.classifier.moving_m_per_s {
            -1
        } else if speed >= self.classifier.moving_m_per_s {
            -2
        } else if is_grasped || width_m <= self.classifier.closed_width_m {
            1
        } else {
            0
        };
        GripperReading { width_m, state }
    }
}

/// The latest reading, shared between the gripper thread and the pose publisher.
#[derive(Debug, Default)]
pub struct LatestGripper(Mutex<Option<GripperReading>>);

impl LatestGripper {
    pub fn get(&self) -> Option<GripperReading> {
        *self.0.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn set(&self, reading: Option<GripperReading>) {
        *self.0.lock().unwrap_or_else(|e| e.into_inner()) = reading;
    }
}

/// What the gripper thread saw.
#[derive(Debug, Clone, Default, Serialize)]
pub struct GripperReport {
    pub readings: u64,
    /// How many readings fell in each state (open, closed, closing, opening).
    pub open: u64,
    pub closed: u64,
    pub closing: u64,
    pub opening: u64,
    /// The failure that ended the readings; from then on poses go out without a gripper.
    pub error: Option<String>,
}

/// The gripper could not be reached at all.
#[derive(Debug, thiserror::Error)]
#[error(
    "cannot connect to the gripper of the robot at {address} (its port 1338): {detail}; \
     --gripper none records without one"
)]
pub struct GripperConnectError {
    pub address: String,
    pub detail: String,
}

/// Connects to the gripper now (so a missing one fails before anything starts) and reads it
/// on a thread until `stop` is set.
pub fn spawn_reader(
    address: &str,
    classifier: GripperClassifier,
    latest: Arc<LatestGripper>,
    stop: Arc<AtomicBool>,
) -> Result<JoinHandle<GripperReport>, GripperConnectError> {
    let connect_error = |detail: String| GripperConnectError {
        address: address.to_owned(),
        detail,
    };
    let gripper = franka::Gripper::new(address).map_err(|e| connect_error(e.to_string()))?;
    std::thread::Builder::new()
        .name("franka-gripper".into())
        .spawn(move || read(&gripper, classifier, &latest, &stop))
        .map_err(|e| connect_error(format!("cannot start the gripper thread: {e}")))
}

fn read(
    gripper: &franka::Gripper,
    classifier: GripperClassifier,
    latest: &LatestGripper,
    stop: &AtomicBool,
) -> GripperReport {
    let mut report = GripperReport::default();
    let mut tracker = GripperTracker::new(classifier);
    while !stop.load(Ordering::SeqCst) {
        let state = match gripper.read_once() {
            Ok(state) => state,
            Err(e) => {
                // A stale width would be recorded as the truth: none is better.
                latest.set(None);
                report.error = Some(e.to_string());
                break;
            }
        };
        let secs = state.time.as_millis() as f64 / 1000.0;
        let reading = tracker.update(secs, state.width, state.is_grasped);
        latest.set(Some(reading));
        report.readings += 1;
        match reading.state {
            0 => report.open += 1,
            1 => report.closed += 1,
            -1 => report.closing += 1,
            _ => report.opening += 1,
        }
    }
    report
}

#[cfg(test)]
mod tests {
    use super::*;

    fn states(widths: &[(f64, f64)]) -> Vec<i8> {
        let mut tracker = GripperTracker::new(GripperClassifier::default());
        widths
            .iter()
            .map(|&(t, w)| tracker.update(t, w, false).state)
            .collect()
    }

    #[test]
    fn a_gripper_at_rest_is_open_or_closed_by_its_width() {
        let open: Vec<(f64, f64)> = (0..20).map(|i| (i as f64 * 0.01, 0.08)).collect();
        assert!(states(&open).iter().all(|&s| s == 0));
        let shut: Vec<(f64, f64)> = (0..20).map(|i| (i as f64 * 0.01, 0.002)).collect();
        assert!(states(&shut).iter().all(|&s| s == 1));
        let mut tracker = GripperTracker::new(GripperClassifier::default());
        // Holding a 4 cm object: wide, but grasped.
        assert_eq!(tracker.update(0.0, 0.04, true).state, 1);
    }

    #[test]
    fn fingers_moving_are_closing_or_opening_once_the_window_has_passed() {
        // Closing at 5 cm/s from 8 cm, then at rest, then opening.
        let mut widths = Vec::new();
        for i in 0..=100 {
            let t = i as f64 * 0.01;
            let w = if t < 0.8 { 0.08 - 0.05 * t } else { 0.04 };
            widths.push((t, w));
        }
        for i in 1..=40 {
            widths.push((1.0 + i as f64 * 0.01, 0.04 + 0.05 * i as f64 * 0.01));
        }
        let s = states(&widths);
        // The first 50 ms have no speed yet.
        assert!(s[..5].iter().all(|&x| x == 0), "{:?}", &s[..5]);
        assert!(s[10..80].iter().all(|&x| x == -1), "{:?}", &s[10..80]);
        // At rest 50 ms after stopping: open (4 cm, nothing grasped).
        assert!(s[86..101].iter().all(|&x| x == 0), "{:?}", &s[86..101]);
        assert!(s[106..].iter().all(|&x| x == -2), "{:?}", &s[106..]);
    }
}
