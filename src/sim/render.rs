//! Ray-cast renderer for the push scenes (table texture, target mark, puck or box, static
//! objects), with the z-depth of every pixel on request, and a JPEG helper.
//!
//! One ray per pixel centre (see the pixel convention in `scene`), nearest hit among the puck
//! (an upright cylinder, or in push-3d an axis-aligned box), the static objects (boxes and
//! cylinders) and the table plane z = 0, so occlusion is exact; rays that hit nothing get
//! [`SKY_COLOUR`] (and depth 0.0, no reading). Faces are lit by a fixed directional light, so a
//! face has the same colour from every view. The table texture is a pure function of world (x, y), so a point on the
//! table has the same colour in every view, which is what makes plane-homography warps of one
//! rendered view agree with a fresh render from another pose. The arithmetic is IEEE basic
//! operations, `sqrt` and `floor` only, so frames are byte-identical on every machine.
//! The gripper fingertip is not drawn (it would be a camera-fixed blob that breaks the
//! plane-warp property the later stages rely on).

use crate::frame::ImageFormat;
use nalgebra::Isometry3;

use super::SimError;
use super::scene::{Footprint, Intrinsics, OCTAVES, PuckShape, Scene, StaticObject, TARGET_COLOUR};
use crate::rng::mix64;

/// Colour of rays that hit nothing (pointing above the horizon).
pub const SKY_COLOUR: [u8; 3] = [150, 190, 235];
/// Width of the painted target ring (m).
pub const TARGET_RING_WIDTH_M: f64 = 0.01;
/// Radius of the dot marking the target centre (m).
pub const TARGET_DOT_RADIUS_M: f64 = 0.008;
/// Edge ramp of the painted mark (m), a couple of pixels at working distance, so the mark's
/// edges resample smoothly under warps instead of aliasing.
const MARK_EDGE_M: f64 = 0.0015;
/// Steepness of the soft checker: transitions span `checker_m / CHECKER_SHARPNESS`.
const CHECKER_SHARPNESS: f64 = 6.0;
/// Fixed rotations (cos, sin) of the noise lattices of octaves 1 to 3, so the octaves' grid
/// lines are not aligned with each other (or with the checker). Literals keep it libm-free.
const OCTAVE_ROT: [(f64, f64); OCTAVES] = [
    (1.0, 0.0),
    (0.877_582_561_890_372_8, 0.479_425_538_604_203),
    (0.453_596_121_425_577_4, 0.891_207_360_061_435_4),
    (-0.416_146_836_547_142_4, 0.909_297_426_825_681_7),
];
/// Directional light for the puck side, horizontal part, unit length.
const LIGHT_XY: [f64; 2] = [0.6, 0.8];

/// Quintic fade 6t^5 - 15t^4 + 10t^3: C2-continuous interpolation, so the texture has no
/// gradient kinks at lattice lines that resampling would smear differently from rendering.
#[inline(always)]
fn fade(t: f64) -> f64 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

/// Floor as an integer, exact for |x| < 2^63. `f64::floor` is a libm call on baseline x86-64
/// (no SSE4.1 `roundsd`), and the texture needs eight of them per pixel.
#[inline(always)]
fn floor_i64(x: f64) -> i64 {
    let i = x as i64;
    if (i as f64) > x { i - 1 } else { i }
}

/// Lattice hash multipliers for x and y (odd 64-bit constants with well-spread bits).
const HASH_KX: u64 = 0x9E37_79B9_7F4A_7C15;
const HASH_KY: u64 = 0xC2B2_AE3D_27D4_EB4F;
const HASH_KM: u64 = 0xD6E8_FEB8_6659_FD93;

/// Two independent values in [0, 1] for one lattice corner from a single hash. `hx` and
/// `hy` are the corner coordinates already multiplied by their keys. One multiply-xorshift
/// round is plenty for a texture and keeps the 12 corner hashes per pixel cheap.
#[inline(always)]
fn corner(hx: u64, hy: u64, seed: u64) -> [f64; 2] {
    let mut h = seed ^ hx ^ hy.rotate_left(31);
    h = (h ^ (h >> 32)).wrapping_mul(HASH_KM);
    h ^= h >> 29;
    const INV: f64 = 1.0 / 65535.0;
    // Through i32: a signed 32-bit to f64 conversion is one instruction, u64 is not.
    [
        ((h & 0xffff) as i32) as f64 * INV,
        (((h >> 32) & 0xffff) as i32) as f64 * INV,
    ]
}

/// The four corner values of the lattice cell a pixel fell in last time. Neighbouring pixels
/// nearly always share a cell (cells are many pixels wide), so caching skips most hashes.
#[derive(Clone, Copy)]
struct CellCache {
    ix: i64,
    iy: i64,
    corners: [[f64; 2]; 4],
}

impl CellCache {
    fn new() -> Self {
        // i64::MIN is never produced by `floor_i64` on the finite coordinates we pass.
        Self {
            ix: i64::MIN,
            iy: i64::MIN,
            corners: [[0.0; 2]; 4],
        }
    }
}

/// Value noise with two channels (luminance detail and tint) at lattice coordinates (x, y).
/// The result does not depend on the cache's prior contents, only its cost does.
#[inline(always)]
fn value_noise2(x: f64, y: f64, seed: u64, cache: &mut CellCache) -> [f64; 2] {
    let ix = floor_i64(x);
    let iy = floor_i64(y);
    let sx = fade(x - ix as f64);
    let sy = fade(y - iy as f64);
    if ix != cache.ix || iy != cache.iy {
        let hx0 = (ix as u64).wrapping_mul(HASH_KX);
        let hy0 = (iy as u64).wrapping_mul(HASH_KY);
        let hx1 = hx0.wrapping_add(HASH_KX);
        let hy1 = hy0.wrapping_add(HASH_KY);
        cache.ix = ix;
        cache.iy = iy;
        cache.corners = [
            corner(hx0, hy0, seed),
            corner(hx1, hy0, seed),
            corner(hx0, hy1, seed),
            corner(hx1, hy1, seed),
        ];
    }
    let [c00, c10, c01, c11] = cache.corners;
    let mut out = [0.0; 2];
    for c in 0..2 {
        let a = c00[c] + (c10[c] - c00[c]) * sx;
        let b = c01[c] + (c11[c] - c01[c]) * sx;
        out[c] = a + (b - a) * sy;
    }
    out
}

/// Soft square wave in [-1, 1] with period `2 * square` (one dark and one light square).
#[inline(always)]
fn soft_square(x: f64, inv_period: f64) -> f64 {
    let s = x * inv_period;
    let tri = 4.0 * (s - floor_i64(s) as f64 - 0.5).abs() - 1.0;
    (tri * CHECKER_SHARPNESS).clamp(-1.0, 1.0)
}

/// Per-scene constants of the table shading, hoisted out of the pixel loop.
struct TableShader {
    inv_cells: [f64; OCTAVES],
    seeds: [u64; OCTAVES],
    inv_checker_period: f64,
    target: [f64; 2],
    ring_outer: f64,
    ring_inner: f64,
    target_rgb: [f64; 3],
}

impl TableShader {
    fn new(scene: &Scene) -> Self {
        let t = &scene.table;
        let ring_outer = scene.target_radius;
        Self {
            inv_cells: t.cells_m.map(|c| 1.0 / c),
            seeds: std::array::from_fn(|o| mix64(t.seed ^ (o as u64 + 1))),
            inv_checker_period: 0.5 / t.checker_m,
            target: scene.target_xy,
            ring_outer,
            ring_inner: (ring_outer - TARGET_RING_WIDTH_M).max(0.0),
            target_rgb: TARGET_COLOUR.map(|c| c as f64 / 255.0),
        }
    }

    /// Linear colour in [0, 1]^3 of the table at world (x, y).
    #[inline(always)]
    fn colour(&self, x: f64, y: f64, cache: &mut [CellCache; OCTAVES]) -> [f64; 3] {
        let mut n = [[0.0; 2]; OCTAVES];
        for (o, n_o) in n.iter_mut().enumerate() {
            let (c, s) = OCTAVE_ROT[o];
            let u = (c * x - s * y) * self.inv_cells[o];
            let v = (s * x + c * y) * self.inv_cells[o];
            *n_o = value_noise2(u, v, self.seeds[o], &mut cache[o]);
        }
        let checker =
            soft_square(x, self.inv_checker_period) * soft_square(y, self.inv_checker_period);
        // Luminance carries most of the detail (what grey-level feature trackers see); the
        // other noise channels add a weak, warm-grey tint that never approaches the saturated
        // puck red or target green.
        let lum = 0.47
            + 0.10 * checker
            + 0.17 * (n[0][0] - 0.5)
            + 0.21 * (n[1][0] - 0.5)
            + 0.21 * (n[2][0] - 0.5)
            + 0.13 * (n[3][0] - 0.5);
        let mut rgb = [
            lum + 0.03 + 0.08 * (n[1][1] - 0.5),
            lum * 0.94 + 0.06 * (n[2][1] - 0.5),
            lum * 0.82 + 0.08 * (n[0][1] - 0.5),
        ];
        let dx = x - self.target[0];
        let dy = y - self.target[1];
        let reach = self.ring_outer + MARK_EDGE_M;
        if dx.abs() < reach && dy.abs() < reach {
            let rho = (dx * dx + dy * dy).sqrt();
            let dot = (TARGET_DOT_RADIUS_M - rho) / MARK_EDGE_M + 0.5;
            let ring = (rho - self.ring_inner).min(self.ring_outer - rho) / MARK_EDGE_M + 0.5;
            let alpha = dot.max(ring).clamp(0.0, 1.0);
            if alpha > 0.0 {
                for (v, t) in rgb.iter_mut().zip(self.target_rgb) {
                    *v += (t - *v) * alpha;
                }
            }
        }
        rgb
    }
}

#[inline(always)]
fn to_u8(v: f64) -> u8 {
    // Round half up; clamp first so NaN-free out-of-range values saturate.
    (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8
}

/// The colour the renderer draws for the table (texture plus target mark) at world (x, y).
pub fn table_colour(scene: &Scene, x: f64, y: f64) -> [u8; 3] {
    TableShader::new(scene)
        .colour(x, y, &mut [CellCache::new(); OCTAVES])
        .map(to_u8)
}

/// Renders the scene seen from `world_from_camera` (OpenCV axes) as RGB8, row-major,
/// `width * height * 3` bytes.
pub fn render(
    scene: &Scene,
    world_from_camera: &Isometry3<f64>,
    intrinsics: &Intrinsics,
) -> Vec<u8> {
    render_pinhole(scene, world_from_camera, intrinsics, None)
}

/// Renders colour as [`render`] does and, in the same pass, the depth of every pixel's hit:
/// z along the optical axis in the camera frame (m, OpenCV z, not the ray's length), 0.0
/// where the ray hits nothing (sky: no reading), row-major, one value per pixel.
pub fn render_with_depth(
    scene: &Scene,
    world_from_camera: &Isometry3<f64>,
    intrinsics: &Intrinsics,
) -> (Vec<u8>, Vec<f32>) {
    let mut depth = vec![0.0f32; intrinsics.width as usize * intrinsics.height as usize];
    let rgb = render_pinhole(scene, world_from_camera, intrinsics, Some(&mut depth));
    (rgb, depth)
}

fn render_pinhole(
    scene: &Scene,
    world_from_camera: &Isometry3<f64>,
    intrinsics: &Intrinsics,
    depth: Option<&mut [f32]>,
) -> Vec<u8> {
    let inv_fx = 1.0 / intrinsics.fx;
    let inv_fy = 1.0 / intrinsics.fy;
    render_rays(
        scene,
        world_from_camera,
        (intrinsics.width, intrinsics.height),
        |i, j| {
            Some([
                (f64::from(i) + 0.5 - intrinsics.cx) * inv_fx,
                (f64::from(j) + 0.5 - intrinsics.cy) * inv_fy,
            ])
        },
        depth,
    )
}

/// Renders the scene through a fisheye lens (Kannala-Brandt): ground truth for the
/// rectification in `decode`. Pixels whose ray is 90 degrees or more off axis are sky.
pub fn render_fisheye(
    scene: &Scene,
    world_from_camera: &Isometry3<f64>,
    fisheye: &crate::geometry::fisheye::KannalaBrandt,
    (width, height): (u32, u32),
) -> Vec<u8> {
    render_rays(
        scene,
        world_from_camera,
        (width, height),
        |i, j| {
            let ray = fisheye.unproject(f64::from(i) + 0.5, f64::from(j) + 0.5)?;
            Some([ray.x, ray.y])
        },
        None,
    )
}

/// Shade of an upright side face with horizontal unit normal (nx, ny) under the fixed light:
/// a pure function of the face, so a face has one colour from every view.
#[inline(always)]
fn side_shade(nx: f64, ny: f64) -> f64 {
    let lambert = (nx * LIGHT_XY[0] + ny * LIGHT_XY[1]).max(0.0);
    0.55 + 0.45 * lambert
}

/// Nearest hit (ray parameter t > 0 and the face's shade, 1 for the top) of the ray
/// `o + t d` with an upright cylinder standing on the table. The camera is above the table;
/// from inside the cylinder nothing of it is drawn.
#[inline(always)]
fn hit_cylinder(
    o: &[f64; 3],
    d: &[f64; 3],
    center: [f64; 2],
    radius: f64,
    height: f64,
) -> Option<(f64, f64)> {
    let r2 = radius * radius;
    let (ox, oy) = (o[0] - center[0], o[1] - center[1]);
    // Top disc (z = height), seen from above.
    if d[2] < 0.0 && o[2] > height {
        let t = (height - o[2]) / d[2];
        let x = ox + t * d[0];
        let y = oy + t * d[1];
        if x * x + y * y <= r2 {
            return Some((t, 1.0));
        }
    }
    // Side, entering intersection only (the camera is outside the cylinder).
    if ox * ox + oy * oy > r2 {
        let qa = d[0] * d[0] + d[1] * d[1];
        let qb = ox * d[0] + oy * d[1];
        let qc = ox * ox + oy * oy - r2;
        let disc = qb * qb - qa * qc;
        if qa > 0.0 && qb < 0.0 && disc >= 0.0 {
            let t = (-qb - disc.sqrt()) / qa;
            let z = o[2] + t * d[2];
            if t > 0.0 && (0.0..=height).contains(&z) {
                let nx = (ox + t * d[0]) / radius;
                let ny = (oy + t * d[1]) / radius;
                return Some((t, side_shade(nx, ny)));
            }
        }
    }
    None
}

/// Nearest hit of the ray `o + t d` with a box standing on the table, faces along the world
/// axes (slabs: the ray is inside the box between its latest entry and earliest exit). The
/// shade is the entered face's: 1 for the top, [`side_shade`] for a side.
#[inline(always)]
fn hit_box(
    o: &[f64; 3],
    d: &[f64; 3],
    center: [f64; 2],
    half_xy: [f64; 2],
    height: f64,
) -> Option<(f64, f64)> {
    let lo = [center[0] - half_xy[0], center[1] - half_xy[1], 0.0];
    let hi = [center[0] + half_xy[0], center[1] + half_xy[1], height];
    let mut enter = f64::NEG_INFINITY;
    let mut exit = f64::INFINITY;
    let mut face = 2;
    for axis in 0..3 {
        if d[axis] == 0.0 {
            if o[axis] < lo[axis] || o[axis] > hi[axis] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / d[axis];
        let t1 = (lo[axis] - o[axis]) * inv;
        let t2 = (hi[axis] - o[axis]) * inv;
        let (near, far) = if t1 < t2 { (t1, t2) } else { (t2, t1) };
        if near > enter {
            enter = near;
            face = axis;
        }
        exit = exit.min(far);
    }
    if !(enter <= exit && enter > 0.0) {
        return None;
    }
    let shade = match face {
        // The ray enters the face whose outward normal points back along it.
        0 => side_shade(if d[0] > 0.0 { -1.0 } else { 1.0 }, 0.0),
        1 => side_shade(0.0, if d[1] > 0.0 { -1.0 } else { 1.0 }),
        _ => 1.0,
    };
    Some((enter, shade))
}

/// Renders with a camera given by the ray through each pixel: `ray(i, j)` is the
/// camera-frame direction `(a, b, 1)` of pixel (i, j), or none for a pixel that sees nothing.
/// With `depth`, also writes each pixel's hit z (the ray parameter of `(a, b, 1)` is z) or
/// 0.0 for none.
fn render_rays(
    scene: &Scene,
    world_from_camera: &Isometry3<f64>,
    (width, height): (u32, u32),
    ray: impl Fn(u32, u32) -> Option<[f64; 2]>,
    mut depth: Option<&mut [f32]>,
) -> Vec<u8> {
    let w = width as usize;
    let h = height as usize;
    let mut out = vec![0u8; w * h * 3];
    let shader = TableShader::new(scene);
    let rot = world_from_camera.rotation.to_rotation_matrix().into_inner();
    let col = |i: usize| [rot[(0, i)], rot[(1, i)], rot[(2, i)]];
    let (c0, c1, c2) = (col(0), col(1), col(2));
    let o = world_from_camera.translation.vector;
    let origin = [o.x, o.y, o.z];
    let puck = &scene.puck;
    let puck_rgb = puck.colour.map(|c| c as f64 / 255.0);
    let obstacles: Vec<(&StaticObject, [f64; 3])> = scene
        .obstacles
        .iter()
        .map(|s| (s, s.colour.map(|c| c as f64 / 255.0)))
        .collect();

    let mut cache = [CellCache::new(); OCTAVES];
    for (j, row) in out.chunks_exact_mut(w * 3).enumerate() {
        for (i, px) in row.chunks_exact_mut(3).enumerate() {
            let Some([a, b]) = ray(i as u32, j as u32) else {
                px.copy_from_slice(&SKY_COLOUR);
                continue;
            };
            // World ray direction R * (a, b, 1), not normalised: every hit below is found as
            // a ray parameter t of this same direction, so the scale cancels, and t is the
            // hit's z in the camera frame.
            let d = [
                c2[0] + b * c1[0] + a * c0[0],
                c2[1] + b * c1[1] + a * c0[1],
                c2[2] + b * c1[2] + a * c0[2],
            ];
            let mut best_t = f64::INFINITY;
            let mut rgb = None;

            let puck_hit = match puck.shape {
                PuckShape::Cylinder => {
                    hit_cylinder(&origin, &d, puck.center_xy, puck.radius, puck.height)
                }
                PuckShape::Box => hit_box(
                    &origin,
                    &d,
                    puck.center_xy,
                    [puck.radius, puck.radius],
                    puck.height,
                ),
            };
            if let Some((t, shade)) = puck_hit {
                best_t = t;
                rgb = Some(puck_rgb.map(|c| c * shade));
            }
            for (object, colour) in &obstacles {
                let hit = match object.footprint {
                    Footprint::Box { half_xy } => {
                        hit_box(&origin, &d, object.center_xy, half_xy, object.height)
                    }
                    Footprint::Cylinder { radius } => {
                        hit_cylinder(&origin, &d, object.center_xy, radius, object.height)
                    }
                };
                if let Some((t, shade)) = hit
                    && t < best_t
                {
                    best_t = t;
                    rgb = Some(colour.map(|c| c * shade));
                }
            }
            // Table plane z = 0.
            if d[2] < 0.0 && o.z > 0.0 {
                let t = -o.z / d[2];
                if t < best_t {
                    best_t = t;
                    rgb = Some(shader.colour(o.x + t * d[0], o.y + t * d[1], &mut cache));
                }
            }
            if let Some(depth) = depth.as_deref_mut() {
                depth[j * w + i] = if rgb.is_some() { best_t as f32 } else { 0.0 };
            }
            match rgb {
                Some(c) => {
                    px[0] = to_u8(c[0]);
                    px[1] = to_u8(c[1]);
                    px[2] = to_u8(c[2]);
                }
                None => px.copy_from_slice(&SKY_COLOUR),
            }
        }
    }
    out
}

/// Encodes an RGB8 row-major image as baseline JPEG; `quality` in 1..=100.
pub fn encode_jpeg(rgb: &[u8], width: u32, height: u32, quality: u8) -> Result<Vec<u8>, SimError> {
    let expected = width as usize * height as usize * 3;
    if rgb.len() != expected {
        return Err(SimError::BufferSize {
            width,
            height,
            expected,
            actual: rgb.len(),
        });
    }
    if !(1..=100).contains(&quality) {
        return Err(SimError::JpegQuality { quality });
    }
    crate::codecs::image_data::encode(rgb, width, height, ImageFormat::Jpeg, quality, false)
        .map_err(|e| SimError::Jpeg {
            width,
            height,
            message: e.to_string(),
        })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::scene::{PUCK_COLOUR, camera_pose, table_homography_b_from_a};
    use nalgebra::{Point3, Vector3};

    fn pixel(img: &[u8], k: &Intrinsics, i: usize, j: usize) -> [u8; 3] {
        let o = (j * k.width as usize + i) * 3;
        [img[o], img[o + 1], img[o + 2]]
    }

    /// Scene with the puck parked far off the table, so only the plane is visible.
    fn plane_only_scene(seed: u64) -> Scene {
        let mut s = Scene::new_push(seed);
        s.puck.center_xy = [50.0, 50.0];
        s
    }

    #[test]
    fn target_centre_projects_onto_target_colour() {
        let k = Intrinsics::default();
        for seed in 0..5 {
            let s = Scene::new_push(seed);
            let t = s.target_xy;
            // Camera 0.1 m behind the target along -x, looking down at it from 0.25 m up.
            let eye = Point3::new(t[0] - 0.1, t[1] + 0.02, 0.25);
            let pose = camera_pose(&eye, 0.1, 1.2);
            let img = render(&s, &pose, &k);
            let p_cam = pose.inverse() * Point3::new(t[0], t[1], 0.0);
            let [u, v] = k.project(&p_cam).expect("target in front");
            assert!(u > 0.0 && v > 0.0 && u < k.width as f64 && v < k.height as f64);
            // The pixel containing the projection has its centre within half a pixel of it,
            // well inside the 8 mm dot.
            let got = pixel(&img, &k, u.floor() as usize, v.floor() as usize);
            assert_eq!(got, TARGET_COLOUR, "seed {seed} at ({u}, {v})");
        }
    }

    #[test]
    fn puck_top_projects_onto_puck_colour() {
        let k = Intrinsics::default();
        let s = Scene::new_push(3);
        let c = s.puck.center_xy;
        let pose = camera_pose(&Point3::new(c[0] - 0.08, c[1], 0.2), 0.0, 1.1);
        let img = render(&s, &pose, &k);
        let [u, v] = k
            .project(&(pose.inverse() * Point3::new(c[0], c[1], s.puck.height)))
            .expect("in front");
        assert_eq!(pixel(&img, &k, u as usize, v as usize), PUCK_COLOUR);
    }

    #[test]
    fn back_projected_table_point_has_rendered_texture() {
        let k = Intrinsics::default();
        let s = plane_only_scene(9);
        let pose = camera_pose(&Point3::new(0.01, -0.02, 0.22), 0.7, 1.0);
        let img = render(&s, &pose, &k);
        let rot = pose.rotation;
        let mut worst = 0i32;
        for &(i, j) in &[
            (0, 239),
            (17, 200),
            (160, 120),
            (300, 130),
            (319, 239),
            (80, 40),
        ] {
            // Independent back-projection through nalgebra's pose algebra.
            let ray_w = rot * k.ray(i as f64 + 0.5, j as f64 + 0.5);
            let o = pose.translation.vector;
            let t = -o.z / ray_w.z;
            assert!(t > 0.0);
            let p = o + ray_w * t;
            let want = table_colour(&s, p.x, p.y);
            let got = pixel(&img, &k, i, j);
            for c in 0..3 {
                worst = worst.max((want[c] as i32 - got[c] as i32).abs());
            }
        }
        // Different but equivalent float paths may round a channel across a .5 boundary.
        assert!(worst <= 1, "max channel difference {worst}");
    }

    #[test]
    fn sky_above_horizon_and_table_below() {
        let k = Intrinsics::default();
        let s = Scene::new_push(1);
        let pose = camera_pose(&Point3::new(0.0, 0.0, 0.2), 0.0, 0.0);
        let img = render(&s, &pose, &k);
        assert_eq!(pixel(&img, &k, 160, 10), SKY_COLOUR);
        assert_ne!(pixel(&img, &k, 160, 230), SKY_COLOUR);
    }

    /// Bilinear sample at continuous pixel coordinates (pixel centres at +0.5).
    fn bilinear(img: &[u8], k: &Intrinsics, u: f64, v: f64, c: usize) -> f64 {
        let x = u - 0.5;
        let y = v - 0.5;
        let x0 = x.floor() as usize;
        let y0 = y.floor() as usize;
        let fx = x - x0 as f64;
        let fy = y - y0 as f64;
        let at = |i: usize, j: usize| img[(j * k.width as usize + i) * 3 + c] as f64;
        let a = at(x0, y0) * (1.0 - fx) + at(x0 + 1, y0) * fx;
        let b = at(x0, y0 + 1) * (1.0 - fx) + at(x0 + 1, y0 + 1) * fx;
        a * (1.0 - fy) + b * fy
    }

    /// Mean absolute error (grey levels, all channels) between the render from B and the
    /// render from A warped into B by the table homography, over B pixels whose source lies
    /// at least 2 px inside A. Returns (mae, pixels compared).
    fn warp_error(s: &Scene, a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, usize) {
        let k = Intrinsics::default();
        let img_a = render(s, a, &k);
        let img_b = render(s, b, &k);
        let h_a_from_b = table_homography_b_from_a(b, a, &k).expect("b above table");
        let (w, hgt) = (k.width as f64, k.height as f64);
        let mut sum = 0.0;
        let mut n = 0usize;
        for j in 2..k.height as usize - 2 {
            for i in 2..k.width as usize - 2 {
                let q = h_a_from_b * Vector3::new(i as f64 + 0.5, j as f64 + 0.5, 1.0);
                if q.z <= 0.0 {
                    continue;
                }
                let (u, v) = (q.x / q.z, q.y / q.z);
                if u < 2.0 || v < 2.0 || u > w - 2.0 || v > hgt - 2.0 {
                    continue;
                }
                for c in 0..3 {
                    let want = pixel(&img_b, &k, i, j)[c] as f64;
                    sum += (bilinear(&img_a, &k, u, v, c) - want).abs();
                }
                n += 1;
            }
        }
        (sum / (3 * n) as f64, n)
    }

    #[test]
    fn homography_warp_reproduces_other_view() {
        let s = plane_only_scene(4);
        let cases = [
            (
                camera_pose(&Point3::new(0.0, 0.0, 0.25), 0.0, 1.4),
                camera_pose(&Point3::new(0.03, -0.02, 0.22), 0.15, 1.25),
            ),
            (
                camera_pose(&Point3::new(0.1, 0.05, 0.2), 1.0, 1.0),
                camera_pose(&Point3::new(0.12, 0.02, 0.18), 0.8, 0.9),
            ),
            (
                camera_pose(&Point3::new(-0.05, 0.0, 0.13), 2.5, 0.9),
                camera_pose(&Point3::new(-0.06, 0.015, 0.14), 2.6, 0.95),
            ),
        ];
        for (idx, (a, b)) in cases.iter().enumerate() {
            let (mae, n) = warp_error(&s, a, b);
            println!("homography case {idx}: mean abs error {mae:.3} grey levels over {n} px");
            assert!(n > 20_000, "too little overlap: {n}");
            assert!(mae < 2.0, "case {idx}: mae {mae}");
        }
    }

    #[test]
    fn render_is_deterministic_and_seed_dependent() {
        let k = Intrinsics::default();
        let pose = camera_pose(&Point3::new(0.0, 0.0, 0.25), 0.3, 1.2);
        let a = render(&Scene::new_push(12), &pose, &k);
        let b = render(&Scene::new_push(12), &pose, &k);
        let c = render(&Scene::new_push(13), &pose, &k);
        assert_eq!(a.len(), 320 * 240 * 3);
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn texture_has_detail() {
        // Local contrast at several scales: a feature tracker needs it everywhere.
        let s = Scene::new_push(2);
        let mut lo = 255u8;
        let mut hi = 0u8;
        let mut steps = 0.0;
        let n = 400;
        let mut prev = table_colour(&s, -0.2, 0.1)[0];
        for i in 0..n {
            let x = -0.2 + 0.001 * i as f64;
            let c = table_colour(&s, x, 0.1)[0];
            lo = lo.min(c);
            hi = hi.max(c);
            steps += (c as f64 - prev as f64).abs();
            prev = c;
        }
        assert!(hi - lo > 60, "range {lo}..{hi}");
        // Total variation per mm: texture varies at the 1 cm scale, but is smooth per pixel.
        let per_mm = steps / n as f64;
        assert!(per_mm > 1.0 && per_mm < 12.0, "variation {per_mm} per mm");
    }

    #[test]
    fn jpeg_round_trip_and_errors() {
        let k = Intrinsics::default();
        let img = render(
            &Scene::new_push(1),
            &camera_pose(&Point3::new(0.0, 0.0, 0.25), 0.0, 1.2),
            &k,
        );
        let jpg = encode_jpeg(&img, k.width, k.height, 90).expect("encodes");
        assert_eq!(&jpg[..2], &[0xFF, 0xD8]);
        assert!(matches!(
            encode_jpeg(&img[..10], k.width, k.height, 90),
            Err(SimError::BufferSize { actual: 10, .. })
        ));
        assert!(matches!(
            encode_jpeg(&img, k.width, k.height, 0),
            Err(SimError::JpegQuality { quality: 0 })
        ));
    }

    #[test]
    fn depth_is_z_along_the_optical_axis_of_the_nearest_hit() {
        let k = Intrinsics::default();
        let s = plane_only_scene(2);
        let pose = camera_pose(&Point3::new(0.01, -0.02, 0.3), 0.4, 1.0);
        let (rgb, depth) = render_with_depth(&s, &pose, &k);
        assert_eq!(rgb, render(&s, &pose, &k), "colour is the plain render's");
        let camera_from_world = pose.inverse();
        let mut sky = 0;
        for j in (0..k.height).step_by(7) {
            for i in (0..k.width).step_by(7) {
                let z = depth[(j * k.width + i) as usize];
                // The table point on this pixel's ray, by plane intersection in the world.
                let ray = pose.rotation * k.ray(f64::from(i) + 0.5, f64::from(j) + 0.5);
                if ray.z >= 0.0 {
                    assert_eq!(z, 0.0, "sky has no reading");
                    sky += 1;
                    continue;
                }
                let hit = pose.translation.vector + ray * (-pose.translation.vector.z / ray.z);
                let expected = (camera_from_world * Point3::from(hit)).z;
                assert!(
                    (f64::from(z) - expected).abs() < 1e-6 * expected,
                    "({i}, {j})"
                );
            }
        }
        assert_eq!(sky, 0, "this camera sees only table");
    }

    #[test]
    fn push_3d_objects_occlude_by_nearest_hit() {
        use crate::sim::scene::{Footprint, PuckShape, StaticObject};
        let k = Intrinsics::default();
        let mut s = Scene::new_push(0);
        s.puck.center_xy = [0.2, 0.0];
        s.puck.shape = PuckShape::Box;
        s.puck.height = 0.05;
        // Camera on the x axis looking along +x, slightly down: the box straight ahead.
        let pose = camera_pose(&Point3::new(0.0, 0.0, 0.1), 0.0, 0.3);
        let puck_px = k
            .project(&(pose.inverse() * Point3::new(0.2 - 0.03, 0.0, 0.025)))
            .expect("in front");
        let (i, j) = (puck_px[0] as usize, puck_px[1] as usize);
        let (rgb, depth) = render_with_depth(&s, &pose, &k);
        let seen = pixel(&rgb, &k, i, j);
        // The box's near face is -x, which the light (0.6, 0.8) leaves unlit: 0.55 x red.
        assert_eq!(
            seen,
            PUCK_COLOUR.map(|c| (c as f64 / 255.0 * 0.55 * 255.0 + 0.5) as u8)
        );
        let z_face = f64::from(depth[j * k.width as usize + i]);
        // The near face is the plane x = 0.17; the pixel's ray meets it at camera z below.
        assert!(z_face > 0.16 && z_face < 0.2, "{z_face}");
        // A tall cylinder between camera and box hides it, and is nearer.
        s.obstacles.push(StaticObject {
            footprint: Footprint::Cylinder { radius: 0.03 },
            center_xy: [0.1, 0.0],
            height: 0.15,
            colour: [45, 90, 200],
        });
        let (rgb, depth) = render_with_depth(&s, &pose, &k);
        let hidden = pixel(&rgb, &k, i, j);
        assert!(hidden[2] > hidden[0], "blue cylinder in front: {hidden:?}");
        assert!(f64::from(depth[j * k.width as usize + i]) < 0.1);
    }

    #[test]
    fn render_timing_320x240() {
        let k = Intrinsics::default();
        let s = Scene::new_push(5);
        let c = s.puck.center_xy;
        let pose = camera_pose(&Point3::new(c[0] - 0.1, c[1], 0.2), 0.0, 1.0);
        let _ = render(&s, &pose, &k);
        let n = 30;
        let t0 = std::time::Instant::now();
        let mut check = 0u64;
        for _ in 0..n {
            check += render(&s, &pose, &k)[1000] as u64;
        }
        let per = t0.elapsed().as_secs_f64() * 1e3 / n as f64;
        println!("render 320x240: {per:.3} ms/frame (checksum {check})");
    }
}
