//! The synthetic push world: table, puck, target mark, camera model and the plane homography;
//! in the push-3d scene also a box as the pushed object and static boxes and cylinders beside
//! the push path (schemas/sim.md, "The push-3d scene").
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

/// Which push world an episode runs in. Serialized as `push-flat` / `push-3d`; a scene
/// recorded before push-3d existed has no `kind` and reads as flat.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
pub enum SceneKind {
    /// The puck (a 2 cm cylinder) on the textured table, nothing else.
    #[default]
    #[serde(rename = "push-flat")]
    #[value(name = "push-flat")]
    PushFlat,
    /// A 4-6 cm box as the pushed object and 2-4 static objects 5-15 cm tall off its path.
    #[serde(rename = "push-3d")]
    #[value(name = "push-3d")]
    Push3d,
}

impl SceneKind {
    pub fn is_flat(&self) -> bool {
        *self == SceneKind::PushFlat
    }

    /// The name the CLI and the logs use.
    pub fn name(&self) -> &'static str {
        match self {
            SceneKind::PushFlat => "push-flat",
            SceneKind::Push3d => "push-3d",
        }
    }
}

/// Outline of the pushed object. The contact model (`dynamics`) treats both as the disc of
/// `Puck::radius`: for the box that is its inscribed circle, exact for a push square on a
/// face and up to 1.2 cm inside a corner. The fingertip is never drawn, so only the box's
/// track, not the contact point, is seen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PuckShape {
    /// An upright cylinder of `radius`.
    #[default]
    Cylinder,
    /// A box with a square footprint of half-side `radius`, its faces along the world axes
    /// (the quasi-static contact never rotates it).
    Box,
}

impl PuckShape {
    pub fn is_cylinder(&self) -> bool {
        *self == PuckShape::Cylinder
    }
}

/// The pushed object, standing on the table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Puck {
    pub center_xy: [f64; 2],
    pub radius: f64,
    pub height: f64,
    /// sRGB colour of the top face; the sides are this colour shaded.
    pub colour: [u8; 3],
    /// Left out of flat scenes, so their logs stay the bytes they were.
    #[serde(default, skip_serializing_if = "PuckShape::is_cylinder")]
    pub shape: PuckShape,
}

/// Footprint of a static object.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Footprint {
    /// A box with faces along the world axes, half-sides in x and y (m).
    Box { half_xy: [f64; 2] },
    /// An upright cylinder (m).
    Cylinder { radius: f64 },
}

impl Footprint {
    /// Radius of the smallest circle about the centre that holds the footprint (m).
    pub fn bounding_radius(&self) -> f64 {
        match *self {
            Footprint::Box { half_xy: [a, b] } => (a * a + b * b).sqrt(),
            Footprint::Cylinder { radius } => radius,
        }
    }
}

/// A static object standing on the table: drawn (and occluding), never moved.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StaticObject {
    pub footprint: Footprint,
    pub center_xy: [f64; 2],
    pub height: f64,
    /// sRGB colour of the top face; the sides are this colour shaded.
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
    /// Left out of flat scenes (and absent from logs recorded before push-3d), as is
    /// `obstacles`.
    #[serde(default, skip_serializing_if = "SceneKind::is_flat")]
    pub kind: SceneKind,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub obstacles: Vec<StaticObject>,
}

/// RNG stream of the push-3d additions (box height, static objects), apart from the layout's
/// (1) and the texture's (2), so a push-3d scene has the flat scene's puck, target and table.
pub const PUSH_3D_STREAM: u64 = 3;
/// Height range of the pushed box in push-3d (m).
pub const BOX_HEIGHT_RANGE_M: (f64, f64) = (0.04, 0.06);
/// Height range of the static objects (m).
pub const OBSTACLE_HEIGHT_RANGE_M: (f64, f64) = (0.05, 0.15);
/// Range of a static object's half-side or radius (m).
pub const OBSTACLE_HALF_RANGE_M: (f64, f64) = (0.015, 0.04);
/// No static object comes within this distance of the push corridor (the segment from the
/// expert's pre-push pose behind the puck to past the target, see [`Scene::push_corridor`]):
/// the box's half-width, the teleoperator's sideways aim error and the camera's sideways
/// reach, with room to spare (m).
pub const CORRIDOR_CLEARANCE_M: f64 = 0.07;
/// Static objects in view are what push-3d is for: each is placed within this distance
/// beyond the clearance, beside the corridor (m).
pub const OBSTACLE_SPREAD_M: f64 = 0.10;
/// Colours of the static objects: blue, yellow, purple, cyan, off-white; none is the box's
/// red, the target's green or the table's warm grey.
pub const OBSTACLE_COLOURS: [[u8; 3]; 5] = [
    [45, 90, 200],
    [225, 190, 40],
    [130, 60, 170],
    [40, 170, 190],
    [225, 222, 210],
];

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
                shape: PuckShape::Cylinder,
            },
            target_xy,
            target_radius: TARGET_RADIUS_M,
            kind: SceneKind::PushFlat,
            obstacles: Vec::new(),
        }
    }

    /// The task of `seed` in the world `kind` names: [`Scene::new_push`] for flat;
    /// [`Scene::new_push_3d`] for push-3d.
    pub fn new(kind: SceneKind, seed: u64) -> Scene {
        match kind {
            SceneKind::PushFlat => Scene::new_push(seed),
            SceneKind::Push3d => Scene::new_push_3d(seed),
        }
    }

    /// The push-3d task of `seed`: the flat task's puck position and target (rounded, see
    /// below) and table, the puck
    /// a box of half-side [`PUCK_RADIUS_M`] and height in [`BOX_HEIGHT_RANGE_M`], and 2 to 4
    /// static boxes or cylinders beside the push corridor, clear of it by
    /// [`CORRIDOR_CLEARANCE_M`], of each other by 1 cm, inside the table square.
    ///
    /// Every length of the scene that reaches the renderer from the log's JSON (the puck's
    /// start and the target, the box height, the static objects) is rounded to [`ROUND_TRIP_M`], so it reads back
    /// as the same f64 and the `render` synthesizer redraws the recorded frames exactly.
    pub fn new_push_3d(seed: u64) -> Scene {
        let mut scene = Scene::new_push(seed);
        let mut rng = SplitMix64::derive(seed, PUSH_3D_STREAM);
        scene.kind = SceneKind::Push3d;
        scene.target_xy = scene.target_xy.map(round_trip);
        scene.puck.center_xy = scene.puck.center_xy.map(round_trip);
        scene.puck.shape = PuckShape::Box;
        scene.puck.height = round_trip(rng.uniform(BOX_HEIGHT_RANGE_M.0, BOX_HEIGHT_RANGE_M.1));
        let count = 2 + (rng.next_u64() % 3) as usize;
        let (a, b) = scene.push_corridor();
        let (ux, uy) = {
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let len = (dx * dx + dy * dy).sqrt().max(1e-12);
            (dx / len, dy / len)
        };
        let (lo, hi) = OBSTACLE_HALF_RANGE_M;
        // Rejection sampling with a cap keeps it total; the table has room for four objects
        // beside any corridor, so the cap is never what ends it in practice (tested below).
        for _ in 0..2000 {
            if scene.obstacles.len() == count {
                break;
            }
            let footprint = if rng.next_u64().is_multiple_of(2) {
                Footprint::Box {
                    half_xy: [
                        round_trip(rng.uniform(lo, hi)),
                        round_trip(rng.uniform(lo, hi)),
                    ],
                }
            } else {
                Footprint::Cylinder {
                    radius: round_trip(rng.uniform(lo, hi)),
                }
            };
            let height =
                round_trip(rng.uniform(OBSTACLE_HEIGHT_RANGE_M.0, OBSTACLE_HEIGHT_RANGE_M.1));
            let colour =
                OBSTACLE_COLOURS[(rng.next_u64() % OBSTACLE_COLOURS.len() as u64) as usize];
            // A point along the corridor (a little past either end), then out to one side.
            let along = rng.uniform(-0.1, 1.1);
            let side = if rng.next_u64().is_multiple_of(2) {
                1.0
            } else {
                -1.0
            };
            let rho = footprint.bounding_radius();
            let out = CORRIDOR_CLEARANCE_M + rho + rng.uniform(0.0, OBSTACLE_SPREAD_M);
            let c = [
                round_trip(a[0] + along * (b[0] - a[0]) - side * uy * out),
                round_trip(a[1] + along * (b[1] - a[1]) + side * ux * out),
            ];
            let candidate = StaticObject {
                footprint,
                center_xy: c,
                height,
                colour,
            };
            if scene.obstacle_fits(&candidate) {
                scene.obstacles.push(candidate);
            }
        }
        scene
    }

    /// The segment the push sweeps (world x, y, m): from behind the puck, where the expert's
    /// camera comes down (0.15 m back along the push line: the fingertip's stand-off plus the
    /// camera's 5 cm behind it, with margin), to 5 cm past the target centre.
    pub fn push_corridor(&self) -> ([f64; 2], [f64; 2]) {
        let p = self.puck.center_xy;
        let t = self.target_xy;
        let (dx, dy) = (t[0] - p[0], t[1] - p[1]);
        let len = (dx * dx + dy * dy).sqrt();
        let (ux, uy) = if len > 1e-12 {
            (dx / len, dy / len)
        } else {
            (1.0, 0.0)
        };
        (
            [p[0] - 0.15 * ux, p[1] - 0.15 * uy],
            [t[0] + 0.05 * ux, t[1] + 0.05 * uy],
        )
    }

    /// Whether a static object clears the corridor, the other static objects and the table's
    /// edge.
    pub fn obstacle_fits(&self, o: &StaticObject) -> bool {
        let rho = o.footprint.bounding_radius();
        let c = o.center_xy;
        let inside =
            c[0].abs() + rho <= TABLE_HALF_EXTENT_M && c[1].abs() + rho <= TABLE_HALF_EXTENT_M;
        let (a, b) = self.push_corridor();
        let clear = distance_to_segment(c, a, b) >= CORRIDOR_CLEARANCE_M + rho;
        let apart = self.obstacles.iter().all(|other| {
            let (dx, dy) = (other.center_xy[0] - c[0], other.center_xy[1] - c[1]);
            (dx * dx + dy * dy).sqrt() >= rho + other.footprint.bounding_radius() + 0.01
        });
        inside && clear && apart
    }

    /// Distance from the puck centre to the target centre (m).
    pub fn puck_to_target_m(&self) -> f64 {
        let dx = self.target_xy[0] - self.puck.center_xy[0];
        let dy = self.target_xy[1] - self.puck.center_xy[1];
        (dx * dx + dy * dy).sqrt()
    }
}

/// The grid push-3d's lengths are rounded to (m): 0.01 mm, far below a pixel.
pub const ROUND_TRIP_M: f64 = 1e-5;

/// `x` rounded to [`ROUND_TRIP_M`]. Such a value prints in a few digits and JSON parsing
/// (`serde_json` builds a short decimal as one correctly rounded division) gives back the
/// same f64, which a 17-digit value does not promise without `float_roundtrip`.
fn round_trip(x: f64) -> f64 {
    (x * 1e5).round() / 1e5
}

/// Distance from point `p` to the segment from `a` to `b` (2D, m).
pub fn distance_to_segment(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (abx, aby) = (b[0] - a[0], b[1] - a[1]);
    let (apx, apy) = (p[0] - a[0], p[1] - a[1]);
    let len2 = abx * abx + aby * aby;
    let s = if len2 > 0.0 {
        ((apx * abx + apy * aby) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let (dx, dy) = (apx - s * abx, apy - s * aby);
    (dx * dx + dy * dy).sqrt()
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
    fn push_3d_scenes_keep_their_objects_off_the_push_path() {
        for seed in 0..300 {
            let s = Scene::new_push_3d(seed);
            let flat = Scene::new_push(seed);
            assert!((s.puck.center_xy[0] - flat.puck.center_xy[0]).abs() <= ROUND_TRIP_M);
            assert!((s.puck.center_xy[1] - flat.puck.center_xy[1]).abs() <= ROUND_TRIP_M);
            assert!((s.target_xy[0] - flat.target_xy[0]).abs() <= ROUND_TRIP_M);
            assert!((s.target_xy[1] - flat.target_xy[1]).abs() <= ROUND_TRIP_M);
            assert_eq!(s.table, flat.table);
            assert_eq!(s.puck.shape, PuckShape::Box);
            assert!((0.04..=0.06).contains(&s.puck.height), "seed {seed}");
            assert!(
                (2..=4).contains(&s.obstacles.len()),
                "seed {seed}: {}",
                s.obstacles.len()
            );
            let (a, b) = s.push_corridor();
            for (n, o) in s.obstacles.iter().enumerate() {
                assert!((0.05..=0.15).contains(&o.height));
                let rho = o.footprint.bounding_radius();
                assert!(distance_to_segment(o.center_xy, a, b) >= CORRIDOR_CLEARANCE_M + rho);
                assert!(o.center_xy[0].abs() + rho <= TABLE_HALF_EXTENT_M);
                assert!(o.center_xy[1].abs() + rho <= TABLE_HALF_EXTENT_M);
                for other in &s.obstacles[..n] {
                    let d = ((o.center_xy[0] - other.center_xy[0]).powi(2)
                        + (o.center_xy[1] - other.center_xy[1]).powi(2))
                    .sqrt();
                    assert!(d >= rho + other.footprint.bounding_radius(), "seed {seed}");
                }
            }
        }
        assert_eq!(Scene::new_push_3d(7), Scene::new_push_3d(7));
        assert_eq!(Scene::new(SceneKind::PushFlat, 7), Scene::new_push(7));
    }

    #[test]
    fn flat_scenes_serialize_as_before_and_old_scenes_read_as_flat() {
        let flat = serde_json::to_string(&Scene::new_push(3)).expect("serializes");
        assert!(!flat.contains("kind") && !flat.contains("obstacles") && !flat.contains("shape"));
        let back: Scene = serde_json::from_str(&flat).expect("reads");
        assert_eq!((back.kind, back.obstacles.len()), (SceneKind::PushFlat, 0));
        assert_eq!(back.puck.shape, PuckShape::Cylinder);
        let three = Scene::new_push_3d(3);
        let json = serde_json::to_string(&three).expect("serializes");
        assert!(json.contains("\"kind\":\"push-3d\""), "{json}");
        // Byte-exact redraws need the scene back bit for bit.
        for seed in 0..50 {
            let three = Scene::new_push_3d(seed);
            let json = serde_json::to_string(&three).expect("serializes");
            assert_eq!(serde_json::from_str::<Scene>(&json).expect("reads"), three);
        }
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
