//! What a trajectory's timing says about its motion: the step size `s` counted per frame
//! of gap in original frame numbers (`frame::clock`), so lost frames do not inflate it.

use std::collections::BTreeMap;

use nalgebra::Isometry3;

pub use crate::frame::clock::FrameClock;

/// The trajectory's step size `s`: the largest camera displacement between adjacent frames,
/// each divided by its gap in frame numbers, so a lost frame does not double a step (as the
/// reference divides each COLMAP step by the frames between its two images).
pub fn max_step_per_frame(
    clock: &FrameClock,
    world_from_camera: &BTreeMap<u64, Isometry3<f64>>,
) -> f64 {
    let mut largest = 0.0f64;
    let mut previous: Option<(u64, &Isometry3<f64>)> = None;
    for (sequence, pose) in world_from_camera {
        let Some(&number) = clock.number_of.get(sequence) else {
            continue;
        };
        if let Some((last_number, last_pose)) = previous {
            let gap = number.saturating_sub(last_number).max(1) as f64;
            let step = (pose.translation.vector - last_pose.translation.vector).norm();
            largest = largest.max(step / gap);
        }
        previous = Some((number, pose));
    }
    largest
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn a_step_across_a_lost_frame_counts_per_frame() {
        let frames = [(0, 0), (1, 100 * MS), (2, 300 * MS)];
        let clock = FrameClock::from_stamps(&frames);
        let poses: BTreeMap<u64, Isometry3<f64>> = [
            (0, Isometry3::translation(0.0, 0.0, 0.0)),
            (1, Isometry3::translation(0.01, 0.0, 0.0)),
            // 2 cm over two frame periods: 1 cm per frame, not 2.
            (2, Isometry3::translation(0.03, 0.0, 0.0)),
        ]
        .into_iter()
        .collect();
        assert!((max_step_per_frame(&clock, &poses) - 0.01).abs() < 1e-12);
    }
}
