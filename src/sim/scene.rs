//! The synthetic push world: table, puck, target mark, camera model and the plane homography.
//!
//! # Conventions
//!
//! * **World frame**: metres, z up, the table top is the plane z = 0 (it is treated as
//!   infinite; objects and targets are only drawn inside the square
//!   `|x|, |y| <= TABLE_HALF_EXTENT_M` centred on the origin).
//! * **Camera frame**: OpenCV axes, x right, y down, z forward along the optical axis. Poses are
//!   `world_from_camera: Isometry3<f64>` so that `p_world = world_from_camera * p_camera`.
//! * **Pixels**: a continuous image coordinate (u, v) has its origin at the top-left *corner* of
//!   the image; the centre of pixel (column i, row j) is at (i + 0.5, j + 0.5). A camera point
//!   projects to `u = fx * x / z + cx`, `v = fy * y / z + cy`, so `cx = width / 2` puts the
//!   principal point exactly in the middle of the image.
//! * **Images**: RGB8, row-major, `width * height * 3` bytes, row 0 at the top.
//! * **Camera orientation helper**: [`camera_rotation`] builds the rotation of a camera whose
//!   optical axis has horizontal heading `yaw` (radians from world +x toward +y) and dips
//!   `pitch_down` radians below the horizontal, with no roll (image x stays horizontal).

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::rng::SplitMix64;

/// Objects and targets are drawn inside this half-width around the origin (a 0.6 m square).
pub const TABLE_HALF_EXTENT_M: f64 = 0.3;
/// Default puck radius (m).
pub const PUCK_RADIUS_M: f64 = 0.03;
/// Default puck height (m).
pub const PUCK_HEIGHT_M: f64 = 0.02;
/// Default outer radius of the painted target ring (m).
pub const TARGET_RADIUS_M: f64 = 0.035;
/// Puck centre to target centre distance range drawn by [`Scene::new_push`] (m).
pub const PUSH_DISTANCE_RANGE_M: (f64, f64) = (0.10, 0.25);

pub use crate::frame::Intrinsics;

/// Number of value-noise octaves in the table texture.
pub const OCTAVES: usize = 4;

/// Parameters of the procedural table texture (see `render::table_colour`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TableTexture {
    /// Seeds the hashed value-noise lattices.
    pub seed: u64,
    /// Side of one square of the coarse soft checker (m).
    pub checker_m: f64,
    /// Lattice spacing of the value-noise octaves, coarse to fine (m). The finest one should
    /// stay several pixels wide at working distance so bilinear resampling is accurate.
    pub cells_m: [f64; OCTAVES],
}

impl TableTexture {
    pub fn new(seed: u64) -> Self {
        Self {
            seed,
            checker_m: 0.05,
            cells_m: [0.08, 0.03, 0.011, 0.005],
        }
    }
}

/// The pushed object: an upright cylinder standing on the table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Puck {
    pub center_xy: [f64; 2],
    pub radius: f64,
    pub height: f64,
    /// sRGB colour of the top face; the side is this colour shaded.
    pub colour: [u8; 3],
}

/// Puck colour used by [`Scene::new_push`]: saturated red, absent from the table palette.
pub const PUCK_COLOUR: [u8; 3] = [215, 35, 35];
/// Target mark colour: saturated green, absent from the table palette.
pub const TARGET_COLOUR: [u8; 3] = [30, 200, 70];

/// The whole world state the renderer and the dynamics act on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    pub seed: u64,
    pub table: TableTexture,
    pub puck: Puck,
    /// Centre of the target mark on the table (m).
    pub target_xy: [f64; 2],
    /// Outer radius of the target ring (m); the ring is 0.01 m wide and a 0.008 m dot marks the
    /// centre.
    pub target_radius: f64,
}

impl Scene {
    /// A push task drawn from `seed`: the puck centre uniform in the inner 0.4 m square, the
    /// target 0.10 to 0.25 m away in a uniform direction, both inside the 0.6 m table square
    /// with a margin for the target ring.
    pub fn new_push(seed: u64) -> Scene {
        let mut rng = SplitMix64::derive(seed, 1);
        let margin = TARGET_RADIUS_M + 0.015;
        let lim_puck = TABLE_HALF_EXTENT_M - 0.1;
        let lim_target = TABLE_HALF_EXTENT_M - margin;
        let (lo, hi) = PUSH_DISTANCE_RANGE_M;
        let mut puck_xy = [0.0, 0.0];
        let mut target_xy = [lo, 0.0];
        // Rejection sampling: with the puck in the inner square a valid target exists in most
        // directions, so this finishes in a few tries; the cap keeps it total, and the fallback
        // (puck at the origin, target `lo` along +x) is itself valid.
        for _ in 0..1000 {
            let p = [
                rng.uniform(-lim_puck, lim_puck),
                rng.uniform(-lim_puck, lim_puck),
            ];
            let d = rng.uniform(lo, hi);
            let a = rng.uniform(-std::f64::consts::PI, std::f64::consts::PI);
            let t = [p[0] + d * a.cos(), p[1] + d * a.sin()];
            if t[0].abs() <= lim_target && t[1].abs() <= lim_target {
                puck_xy = p;
                target_xy = t;
                break;
            }
        }
        Scene {
            seed,
            table: TableTexture::new(SplitMix64::derive(seed, 2).next_u64()),
            puck: Puck {
                center_xy: puck_xy,
                radius: PUCK_RADIUS_M,
                height: PUCK_HEIGHT_M,
                colour: PUCK_COLOUR,
            },
            target_xy,
            target_radius: TARGET_RADIUS_M,
        }
    }

    /// Distance from the puck centre to the target centre (m).
    pub fn puck_to_target_m(&self) -> f64 {
        let dx = self.target_xy[0] - self.puck.center_xy[0];
        let dy = self.target_xy[1] - self.puck.center_xy[1];
        (dx * dx + dy * dy).sqrt()
    }
}

/// Rotation `world_from_camera` of a roll-free camera: optical axis (camera z) with heading
/// `yaw` and dipping `pitch_down` below the horizontal, camera x horizontal to the right.
/// Valid for `pitch_down` in [-pi/2, pi/2] (at exactly pi/2 the camera looks straight down and
/// `yaw` still fixes which way image-up points).
pub fn camera_rotation(yaw: f64, pitch_down: f64) -> UnitQuaternion<f64> {
    let (sy, cy) = yaw.sin_cos();
    let (sp, cp) = pitch_down.sin_cos();
    let forward = Vector3::new(cp * cy, cp * sy, -sp);
    // forward x world-up, normalised analytically: stays defined when looking straight down.
    let right = Vector3::new(sy, -cy, 0.0);
    // Right-handed camera: y = z x x.
    let down = forward.cross(&right);
    let m = Matrix3::from_columns(&[right, down, forward]);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

/// `world_from_camera` for a camera at `eye` with the orientation of [`camera_rotation`].
pub fn camera_pose(eye: &Point3<f64>, yaw: f64, pitch_down: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(eye.coords),
        camera_rotation(yaw, pitch_down),
    )
}

/// The homography induced by the table plane z = 0 that maps continuous pixel coordinates of
/// camera A to those of camera B: `[u_b, v_b, 1] ~ H * [u_a, v_a, 1]`.
///
/// With `b_from_a = (R, t)` (so `X_b = R X_a + t`) and the plane written in A's frame as
/// `n_a . X_a + d = 0`, where `n_a = R_world_from_a^T e_z` and `d` is A's height above the table,
/// `H = K (R - t n_a^T / d) K^-1`. Both cameras share `intrinsics`. Returns `None` when camera A
/// is on or below the plane (d <= 0), where the plane is not seen.
pub fn table_homography_b_from_a(
    world_from_a: &Isometry3<f64>,
    world_from_b: &Isometry3<f64>,
    intrinsics: &Intrinsics,
) -> Option<Matrix3<f64>> {
    let d = world_from_a.translation.vector.z;
    if d <= 0.0 {
        return None;
    }
    let b_from_a = world_from_b.inverse() * world_from_a;
    let r = b_from_a.rotation.to_rotation_matrix().into_inner();
    let t = b_from_a.translation.vector;
    let n_a = world_from_a.rotation.inverse() * Vector3::z();
    let k = intrinsics.k();
    // K is invertible by construction whenever fx and fy are non-zero.
    let k_inv = k.try_inverse()?;
    Some(k * (r - t * n_a.transpose() / d) * k_inv)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn push_scene_respects_ranges() {
        for seed in 0..200 {
            let s = Scene::new_push(seed);
            let d = s.puck_to_target_m();
            assert!((0.10..=0.25).contains(&d), "seed {seed}: distance {d}");
            for v in s.puck.center_xy.iter().chain(s.target_xy.iter()) {
                assert!(v.abs() <= TABLE_HALF_EXTENT_M);
            }
        }
        assert_eq!(Scene::new_push(5), Scene::new_push(5));
        assert_ne!(Scene::new_push(5), Scene::new_push(6));
    }

    #[test]
    fn camera_rotation_axes() {
        // Looking along +x, level: camera z = +x, camera x = -y (right), camera y = -z (down).
        let r = camera_rotation(0.0, 0.0);
        assert!((r * Vector3::z() - Vector3::x()).norm() < 1e-12);
        assert!((r * Vector3::x() + Vector3::y()).norm() < 1e-12);
        assert!((r * Vector3::y() + Vector3::z()).norm() < 1e-12);
        // Straight down with yaw 0: optical axis -z, image up (-y camera) is world +x.
        let r = camera_rotation(0.3, std::f64::consts::FRAC_PI_2);
        assert!((r * Vector3::z() + Vector3::z()).norm() < 1e-12);
        let m = r.to_rotation_matrix().into_inner();
        assert!((m.determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn projection_round_trip() {
        let k = Intrinsics::default();
        let p = Point3::new(0.02, -0.01, 0.3);
        let [u, v] = k.project(&p).expect("in front");
        let ray = k.ray(u, v) * p.z;
        assert!((ray - p.coords).norm() < 1e-12);
        // The principal point is the centre of the image area (between the middle pixels).
        let [u0, v0] = k.project(&Point3::new(0.0, 0.0, 1.0)).expect("in front");
        assert_eq!([u0, v0], [160.0, 120.0]);
        assert!(k.project(&Point3::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn homography_maps_table_points() {
        let k = Intrinsics::default();
        let a = camera_pose(&Point3::new(0.0, 0.0, 0.25), 0.2, 1.3);
        let b = camera_pose(&Point3::new(0.04, -0.03, 0.2), -0.1, 1.1);
        let h = table_homography_b_from_a(&a, &b, &k).expect("a above table");
        for &(x, y) in &[(0.05, 0.0), (0.1, 0.02), (0.07, -0.04)] {
            let pw = Point3::new(x, y, 0.0);
            let pa = k.project(&(a.inverse() * pw)).expect("in front of a");
            let pb = k.project(&(b.inverse() * pw)).expect("in front of b");
            let q = h * Vector3::new(pa[0], pa[1], 1.0);
            assert!((q.x / q.z - pb[0]).abs() < 1e-9);
            assert!((q.y / q.z - pb[1]).abs() < 1e-9);
        }
    }
}
