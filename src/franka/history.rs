//! Recent measured end-effector poses by wall-clock time, so an action is applied from where
//! the camera was when its frame was captured (the frame's stamp), not from where the arm has
//! moved on to since.

use std::collections::VecDeque;

use nalgebra::Isometry3;

/// Poses of the last `capacity` robot states, oldest first.
#[derive(Debug, Clone)]
pub struct PoseHistory {
    poses: VecDeque<(u64, Isometry3<f64>)>,
    capacity: usize,
}

/// Stamps this far after the newest pose still count as "now" (a frame captured between two
/// robot states, or clocks a little apart).
const FUTURE_SLACK_NANOS: u64 = 5_000_000;

impl PoseHistory {
    pub fn new(capacity: usize) -> PoseHistory {
        PoseHistory {
            poses: VecDeque::with_capacity(capacity),
            capacity: capacity.max(1),
        }
    }

    /// Records the pose measured at `wall_nanos` (non-decreasing).
    pub fn push(&mut self, wall_nanos: u64, pose: Isometry3<f64>) {
        if self.poses.len() == self.capacity {
            self.poses.pop_front();
        }
        self.poses.push_back((wall_nanos, pose));
    }

    /// The recorded pose nearest in time to `stamp_nanos`, or None when the stamp is older
    /// than the history or later than its newest pose (plus a little slack).
    pub fn at(&self, stamp_nanos: u64) -> Option<&Isometry3<f64>> {
        let (oldest, _) = self.poses.front()?;
        let (newest, newest_pose) = self.poses.back()?;
        if stamp_nanos < *oldest || stamp_nanos > newest.saturating_add(FUTURE_SLACK_NANOS) {
            return None;
        }
        if stamp_nanos >= *newest {
            return Some(newest_pose);
        }
        // The first pose at or after the stamp, or the one before it, whichever is nearer.
        let after = self.poses.partition_point(|(t, _)| *t < stamp_nanos);
        let (t_after, pose_after) = &self.poses[after];
        if after == 0 {
            return Some(pose_after);
        }
        let (t_before, pose_before) = &self.poses[after - 1];
        Some(if stamp_nanos - t_before <= t_after - stamp_nanos {
            pose_before
        } else {
            pose_after
        })
    }

    /// The newest pose.
    pub fn latest(&self) -> Option<&Isometry3<f64>> {
        self.poses.back().map(|(_, p)| p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at_x(x: f64) -> Isometry3<f64> {
        Isometry3::translation(x, 0.0, 0.0)
    }

    #[test]
    fn the_nearest_pose_in_time_within_the_history() {
        let mut h = PoseHistory::new(3);
        assert!(h.at(5).is_none());
        for k in 0..5u64 {
            // States 1 ms apart at 10, 11, ... ms.
            h.push((10 + k) * 1_000_000, at_x(k as f64));
        }
        // Only the last three (12, 13, 14 ms) are kept.
        assert!(h.at(11_000_000).is_none());
        assert_eq!(h.at(12_000_000), Some(&at_x(2.0)));
        assert_eq!(h.at(12_400_000), Some(&at_x(2.0)));
        assert_eq!(h.at(12_600_000), Some(&at_x(3.0)));
        assert_eq!(h.at(16_000_000), Some(&at_x(4.0)));
        assert!(h.at(20_000_000).is_none());
        assert_eq!(h.latest(), Some(&at_x(4.0)));
    }
}
