//! Sampling perturbations `t_from_tilde` around a source camera t: a direction uniform on
//! the sphere, a magnitude uniform in a range, and an optional rotation from per-axis Euler
//! ranges (extrinsic xyz about camera t's axes), with the reference's task presets.
//!
//! Every draw is a pure function of (seed, log, frame, sample index), so a sample does not
//! depend on thread count, batch size or which other logs are in the run.

use nalgebra::{Isometry3, Translation3, Vector3};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::geometry::rotation_from_extrinsic_xyz;
use crate::rng::{SplitMix64, mix64};

/// The reference's tasks, each with its perturbation ranges.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum TaskPreset {
    /// Non-prehensile pushing: translation only.
    Push,
    /// Cup stacking: rotation x, y in [-10, 10] deg, z in [-10, 15] deg.
    Stack,
    /// Pouring: rotation about z only, [-10, 10] deg.
    Pour,
    /// Shirt hanging: rotation about z only, [-10, 10] deg.
    Hang,
}

/// Metric magnitude range of every preset (metres).
pub const METRIC_MAGNITUDE_M: [f64; 2] = [0.02, 0.04];
/// Relative magnitude range, in units of the trajectory's largest adjacent-frame step `s`.
pub const RELATIVE_MAGNITUDE: [f64; 2] = [0.2, 1.0];

impl TaskPreset {
    /// The magnitude range and whether it is relative to the trajectory's step size s, as
    /// the released code samples them: push (COLMAP, no scale) [0.2 s, s], the GoPro tasks
    /// (metric ORB-SLAM3) [0.02, 0.04] m.
    pub fn magnitude(self) -> ([f64; 2], bool) {
        match self {
            TaskPreset::Push => (RELATIVE_MAGNITUDE, true),
            TaskPreset::Stack | TaskPreset::Pour | TaskPreset::Hang => (METRIC_MAGNITUDE_M, false),
        }
    }

    /// Per-axis rotation ranges in degrees (x, y, z), None for translation only.
    pub fn rotation_deg(self) -> Option<[[f64; 2]; 3]> {
        match self {
            TaskPreset::Push => None,
            TaskPreset::Stack => Some([[-10.0, 10.0], [-10.0, 10.0], [-10.0, 15.0]]),
            TaskPreset::Pour | TaskPreset::Hang => Some([[0.0, 0.0], [0.0, 0.0], [-10.0, 10.0]]),
        }
    }
}

/// What to draw a perturbation from.
#[derive(Debug, Clone, PartialEq)]
pub struct PerturbationRanges {
    /// Magnitude of the translation, in metres or in trajectory steps (see `relative`).
    pub magnitude: [f64; 2],
    /// The magnitude is in units of the trajectory's largest adjacent-frame step.
    pub relative: bool,
    pub rotation_deg: Option<[[f64; 2]; 3]>,
}

/// A stable 64-bit hash of a log name (FNV-1a), so seeds do not depend on the process.
pub fn log_hash(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// The generator for one sample.
pub fn sample_rng(seed: u64, log: &str, frame: u64, sample_index: u32) -> SplitMix64 {
    let stream =
        mix64(log_hash(log) ^ mix64(frame.wrapping_add(mix64(u64::from(sample_index) + 1))));
    SplitMix64::derive(seed, stream)
}

/// Draws `t_from_tilde` for one sample. `max_step` is the trajectory's `s` (used when the
/// magnitude is relative).
pub fn sample(ranges: &PerturbationRanges, max_step: f64, rng: &mut SplitMix64) -> Isometry3<f64> {
    // Direction: a normalised standard normal 3-vector is uniform on the sphere. A draw of
    // (almost) zero length is redrawn; it happens with probability ~0.
    let direction = loop {
        let v = Vector3::new(rng.normal(), rng.normal(), rng.normal());
        let n = v.norm();
        if n > 1e-9 {
            break v / n;
        }
    };
    let scale = if ranges.relative { max_step } else { 1.0 };
    let magnitude = rng.uniform(ranges.magnitude[0], ranges.magnitude[1]) * scale;
    let rotation = match ranges.rotation_deg {
        Some([x, y, z]) => {
            let a = |r: [f64; 2], rng: &mut SplitMix64| rng.uniform(r[0], r[1]).to_radians();
            let (ax, ay, az) = (a(x, rng), a(y, rng), a(z, rng));
            rotation_from_extrinsic_xyz(ax, ay, az)
        }
        None => nalgebra::UnitQuaternion::identity(),
    };
    Isometry3::from_parts(Translation3::from(direction * magnitude), rotation)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn push() -> PerturbationRanges {
        PerturbationRanges {
            magnitude: METRIC_MAGNITUDE_M,
            relative: false,
            rotation_deg: None,
        }
    }

    #[test]
    fn magnitudes_and_rotations_stay_in_their_ranges() {
        let stack = PerturbationRanges {
            rotation_deg: TaskPreset::Stack.rotation_deg(),
            ..push()
        };
        for frame in 0..500 {
            let p = sample(&stack, 0.0, &mut sample_rng(7, "log", frame, 0));
            let m = p.translation.vector.norm();
            assert!((0.02..=0.04).contains(&m), "{m}");
            let (rx, ry, rz) = p.rotation.euler_angles();
            // nalgebra's euler_angles are roll-pitch-yaw for R = Rz Ry Rx: the same convention.
            assert!(rx.to_degrees().abs() <= 10.0 + 1e-9 && ry.to_degrees().abs() <= 10.0 + 1e-9);
            assert!((-10.0 - 1e-9..=15.0 + 1e-9).contains(&rz.to_degrees()));
        }
    }

    #[test]
    fn directions_are_uniform_on_the_sphere() {
        // The mean of uniform unit vectors is near 0 and each axis' mean square near 1/3.
        let n = 4000;
        let mut mean = Vector3::zeros();
        let mut square = Vector3::zeros();
        for frame in 0..n {
            let d = sample(&push(), 0.0, &mut sample_rng(1, "log", frame, 0))
                .translation
                .vector
                .normalize();
            mean += d;
            square += d.component_mul(&d);
        }
        mean /= n as f64;
        square /= n as f64;
        assert!(mean.norm() < 0.05, "{mean:?}");
        for v in square.iter() {
            assert!((v - 1.0 / 3.0).abs() < 0.03, "{square:?}");
        }
    }

    #[test]
    fn a_sample_depends_only_on_seed_log_frame_and_index() {
        let a = sample(&push(), 0.0, &mut sample_rng(3, "a.mcap", 10, 2));
        let b = sample(&push(), 0.0, &mut sample_rng(3, "a.mcap", 10, 2));
        assert_eq!(a, b);
        for other in [
            sample_rng(4, "a.mcap", 10, 2),
            sample_rng(3, "b.mcap", 10, 2),
            sample_rng(3, "a.mcap", 11, 2),
            sample_rng(3, "a.mcap", 10, 1),
        ] {
            assert_ne!(sample(&push(), 0.0, &mut other.clone()), a);
        }
    }

    #[test]
    fn relative_magnitudes_scale_with_the_trajectory_step() {
        let relative = PerturbationRanges {
            magnitude: RELATIVE_MAGNITUDE,
            relative: true,
            rotation_deg: None,
        };
        for frame in 0..200 {
            let m = sample(&relative, 0.5, &mut sample_rng(0, "l", frame, 0))
                .translation
                .vector
                .norm();
            assert!((0.1..=0.5).contains(&m), "{m}");
        }
    }
}
