//! The depth synthesizer's core: reprojects a source image to a perturbed camera through a
//! per-pixel depth map, with a z-buffer so the nearest surface wins, marking pixels that no
//! source pixel reaches (disocclusions, image edges, missing depth) as invalid.
//!
//! Two ways to move the pixels were built and measured against exact renders of the sim's
//! push scenes (`dmdflow bench depth-warp`, docs/benchmarks.md): a depth mesh (triangles
//! between neighbouring pixel centres, cut where depth jumps, rasterised with a z-test and
//! barycentric colour) and a forward splat (each pixel spread over its 2 x 2 nearest target
//! pixels with bilinear weights, a soft z-buffer keeping only the front surface). The mesh is
//! what [`reproject`] runs; [`reproject_splat`] stays for the comparison (the numbers are in
//! [`Method`]'s doc).

use nalgebra::Isometry3;

use crate::augment::warp::Warped;
use crate::frame::Intrinsics;

/// Depths above this median (m) are taken for a wrong scale (millimetres read as metres): a
/// wrist camera sees its scene within a few metres, and a depth camera reads little past 10.
pub const MAX_MEDIAN_DEPTH_M: f32 = 20.0;

/// Neighbouring source pixels whose depths differ by more than this fraction of the nearer
/// one are on different surfaces: the mesh is cut between them, so a foreground edge does not
/// smear a skin over what it hid. A plane seen at 65 degrees from its normal through a 260 px
/// focal length changes depth by about 0.8% a pixel; a 1 cm step at 0.2 m is 5%.
pub const DEPTH_JUMP_FRACTION: f64 = 0.03;

/// Splat contributions within this fraction behind the nearest depth at a target pixel are
/// blended with it (the same surface); farther ones are hidden.
const SPLAT_DEPTH_TOLERANCE: f64 = 0.03;

/// Why a reprojection could not run: the inputs do not describe one image and its depth.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DepthWarpError {
    #[error(
        "depth has {found} values, expected {expected} (width {width} x height {height}, one z in metres per pixel)"
    )]
    DepthLength {
        width: u32,
        height: u32,
        expected: usize,
        found: usize,
    },
    #[error(
        "colour image has {found} bytes, expected {expected} (width {width} x height {height} x 3, RGB8)"
    )]
    RgbLength {
        width: u32,
        height: u32,
        expected: usize,
        found: usize,
    },
    #[error("depth has no reading at any of its {pixels} pixels (all 0 or not finite)")]
    NoValidDepth { pixels: usize },
    #[error(
        "depth at pixel ({column}, {row}) is {depth_m} m: depth is z along the optical axis, never negative"
    )]
    NegativeDepth { column: u32, row: u32, depth_m: f32 },
    #[error(
        "median depth is {median_m} m, above {MAX_MEDIAN_DEPTH_M} m: the depth is likely in another unit (millimetres read as metres?)"
    )]
    ImplausibleScale { median_m: f32 },
}

/// How source pixels are moved into the perturbed camera.
///
/// Measured against the sim's exact renders at the experiment's push perturbations (seeds
/// 0-19, 320x240, exact depth; docs/benchmarks.md, "Depth reprojection"): median PSNR over
/// valid pixels 38.6 dB mesh against 34.7 dB splat on push-3d, 42.6 against 37.1 on
/// push-flat (the plane warp: 30.8 and 37.4), the pushed object's centroid off by 0.18
/// against 0.39 px; the splat keeps 1-2 points more valid pixels and is 5-15% faster (the
/// mesh 1.2-1.3x the warp's time). So [`reproject`] runs the mesh.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// Triangles between neighbouring pixel centres, cut at depth jumps; what [`reproject`]
    /// uses.
    Mesh,
    /// Each pixel splatted bilinearly over its four nearest target pixels.
    Splat,
}

/// Renders what the perturbed camera tilde would see of the source image lifted through its
/// depth: `source_depth_m` is z along the source camera's optical axis in metres per pixel
/// (row-major, `0.0` or non-finite for no reading), `t_from_tilde` the perturbed camera's pose
/// in the source camera t (as in `warp::warp`). The output has the source's size and
/// intrinsics; `valid` is 1 where a source surface landed and 0 where none did.
pub fn reproject(
    source_rgb: &[u8],
    source_depth_m: &[f32],
    k: &Intrinsics,
    t_from_tilde: &Isometry3<f64>,
) -> Result<Warped, DepthWarpError> {
    reproject_with(Method::Mesh, source_rgb, source_depth_m, k, t_from_tilde)
}

/// [`reproject`] by the forward splat, kept to compare against the mesh.
pub fn reproject_splat(
    source_rgb: &[u8],
    source_depth_m: &[f32],
    k: &Intrinsics,
    t_from_tilde: &Isometry3<f64>,
) -> Result<Warped, DepthWarpError> {
    reproject_with(Method::Splat, source_rgb, source_depth_m, k, t_from_tilde)
}

/// [`reproject`] by the method named.
pub fn reproject_with(
    method: Method,
    source_rgb: &[u8],
    source_depth_m: &[f32],
    k: &Intrinsics,
    t_from_tilde: &Isometry3<f64>,
) -> Result<Warped, DepthWarpError> {
    check(source_rgb, source_depth_m, k)?;
    let lifted = lift(source_depth_m, k, t_from_tilde);
    Ok(match method {
        Method::Mesh => rasterise_mesh(source_rgb, &lifted, k),
        Method::Splat => splat(source_rgb, &lifted, k),
    })
}

/// Whether a depth value is a reading.
#[inline(always)]
fn is_reading(z: f32) -> bool {
    z > 0.0 && z.is_finite()
}

fn check(rgb: &[u8], depth: &[f32], k: &Intrinsics) -> Result<(), DepthWarpError> {
    let (width, height) = (k.width, k.height);
    let pixels = width as usize * height as usize;
    if depth.len() != pixels {
        return Err(DepthWarpError::DepthLength {
            width,
            height,
            expected: pixels,
            found: depth.len(),
        });
    }
    if rgb.len() != pixels * 3 {
        return Err(DepthWarpError::RgbLength {
            width,
            height,
            expected: pixels * 3,
            found: rgb.len(),
        });
    }
    if let Some(p) = depth.iter().position(|&z| z < 0.0) {
        return Err(DepthWarpError::NegativeDepth {
            column: (p % width as usize) as u32,
            row: (p / width as usize) as u32,
            depth_m: depth[p],
        });
    }
    // The median of every 7th reading: the scale check needs no exact median, and a full
    // selection would cost a noticeable share of the reprojection itself.
    let mut sample: Vec<f32> = depth
        .iter()
        .step_by(7)
        .copied()
        .filter(|&z| is_reading(z))
        .collect();
    if sample.is_empty() {
        // The stride may have skipped the few readings there are; look at them all.
        sample = depth.iter().copied().filter(|&z| is_reading(z)).collect();
    }
    if sample.is_empty() {
        return Err(DepthWarpError::NoValidDepth { pixels });
    }
    let mid = sample.len() / 2;
    let (_, median, _) = sample.select_nth_unstable_by(mid, f32::total_cmp);
    if *median > MAX_MEDIAN_DEPTH_M {
        return Err(DepthWarpError::ImplausibleScale { median_m: *median });
    }
    Ok(())
}

/// Every source pixel seen from the perturbed camera: its continuous position in sample
/// space (pixel centres at integers) and its depth there, or none without a reading or when
/// it falls behind the perturbed camera.
struct Lifted {
    /// x, y in target sample space and z in the target camera (m), per source pixel.
    points: Vec<[f64; 3]>,
    /// Whether `points[p]` is usable.
    ok: Vec<bool>,
    /// The source depths as f64, for the mesh's jump test.
    source_z: Vec<f64>,
}

/// Nearest depth (m) in front of the perturbed camera a point may have and still be drawn.
const NEAR_M: f64 = 1e-6;

fn lift(depth: &[f32], k: &Intrinsics, t_from_tilde: &Isometry3<f64>) -> Lifted {
    let (w, h) = (k.width as usize, k.height as usize);
    let tilde_from_t = t_from_tilde.inverse();
    // Plain arrays in the per-pixel loop: the same products nalgebra would form, without
    // its generic indexing in builds that leave dependencies unoptimised.
    let m = tilde_from_t.rotation.to_rotation_matrix().into_inner();
    let r = [
        [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
        [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
        [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
    ];
    let tv = tilde_from_t.translation.vector;
    let tr = [tv.x, tv.y, tv.z];
    let (inv_fx, inv_fy) = (1.0 / k.fx, 1.0 / k.fy);
    let mut points = vec![[0.0; 3]; w * h];
    let mut ok = vec![false; w * h];
    let mut source_z = vec![0.0; w * h];
    for j in 0..h {
        let b = (j as f64 + 0.5 - k.cy) * inv_fy;
        for i in 0..w {
            let p = j * w + i;
            let z32 = depth[p];
            if !is_reading(z32) {
                continue;
            }
            let z = f64::from(z32);
            source_z[p] = z;
            let a = (i as f64 + 0.5 - k.cx) * inv_fx;
            // X_t = z (a, b, 1); X_tilde = R X_t + t.
            let x = [a * z, b * z, z];
            let xt = [
                r[0][0] * x[0] + r[0][1] * x[1] + r[0][2] * x[2] + tr[0],
                r[1][0] * x[0] + r[1][1] * x[1] + r[1][2] * x[2] + tr[1],
                r[2][0] * x[0] + r[2][1] * x[1] + r[2][2] * x[2] + tr[2],
            ];
            if xt[2] <= NEAR_M {
                continue;
            }
            let inv_z = 1.0 / xt[2];
            points[p] = [
                k.fx * xt[0] * inv_z + k.cx - 0.5,
                k.fy * xt[1] * inv_z + k.cy - 0.5,
                xt[2],
            ];
            ok[p] = true;
        }
    }
    Lifted {
        points,
        ok,
        source_z,
    }
}

/// Whether three source depths lie on one surface (no jump between any two).
#[inline(always)]
fn continuous(z: [f64; 3]) -> bool {
    let lo = z[0].min(z[1]).min(z[2]);
    let hi = z[0].max(z[1]).max(z[2]);
    hi - lo <= DEPTH_JUMP_FRACTION * lo
}

/// Ceiling as an integer for the small finite coordinates of a raster (libm-free, as the
/// renderer's floor).
#[inline(always)]
fn ceil_i64(x: f64) -> i64 {
    let i = x as i64;
    if (i as f64) < x { i + 1 } else { i }
}

#[inline(always)]
fn floor_i64(x: f64) -> i64 {
    let i = x as i64;
    if (i as f64) > x { i - 1 } else { i }
}

/// The mesh: each 2 x 2 block of source pixel centres is two triangles, drawn where all three
/// corners have readings on one surface. A target pixel centre inside a triangle (edges
/// included, so neighbouring triangles leave no crack) takes the barycentric blend of the
/// corners' colours and depth, if nearer than what is there. Blocks are visited as a whole:
/// at the small perturbations DMD makes, a block's bounding box holds about one target pixel
/// centre, so one box for both triangles halves the set-up.
fn rasterise_mesh(rgb: &[u8], lifted: &Lifted, k: &Intrinsics) -> Warped {
    let (w, h) = (k.width as usize, k.height as usize);
    let mut out = vec![0u8; w * h * 3];
    let mut zbuf = vec![f64::INFINITY; w * h];
    let (max_x, max_y) = (w as i64 - 1, h as i64 - 1);
    for j in 0..h.saturating_sub(1) {
        for i in 0..w.saturating_sub(1) {
            let p00 = j * w + i;
            let p10 = p00 + 1;
            let p01 = p00 + w;
            let p11 = p01 + 1;
            let drawable = |tri: [usize; 3]| {
                lifted.ok[tri[0]]
                    && lifted.ok[tri[1]]
                    && lifted.ok[tri[2]]
                    && continuous(tri.map(|p| lifted.source_z[p]))
            };
            let upper = [p00, p10, p01];
            let lower = [p10, p11, p01];
            let tris = [drawable(upper), drawable(lower)];
            if !tris[0] && !tris[1] {
                continue;
            }
            // The box of the corners the drawable triangles use.
            let (mut lo_x, mut hi_x, mut lo_y, mut hi_y) = (
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
            );
            for (tri, draw) in [upper, lower].iter().zip(tris) {
                if draw {
                    for &p in tri {
                        let [x, y, _] = lifted.points[p];
                        lo_x = lo_x.min(x);
                        hi_x = hi_x.max(x);
                        lo_y = lo_y.min(y);
                        hi_y = hi_y.max(y);
                    }
                }
            }
            let x0 = ceil_i64(lo_x).max(0);
            let x1 = floor_i64(hi_x).min(max_x);
            let y0 = ceil_i64(lo_y).max(0);
            let y1 = floor_i64(hi_y).min(max_y);
            if x0 > x1 || y0 > y1 {
                continue;
            }
            for y in y0..=y1 {
                for x in x0..=x1 {
                    let q = y as usize * w + x as usize;
                    for (tri, draw) in [upper, lower].iter().zip(tris) {
                        if draw
                            && shade(
                                rgb, lifted, *tri, x as f64, y as f64, q, &mut out, &mut zbuf,
                            )
                        {
                            break;
                        }
                    }
                }
            }
        }
    }
    finish(out, &zbuf)
}

/// Draws target pixel `q` (centre at sample-space (px, py)) from triangle `tri` if its centre
/// is inside (edges included) and nearer than what is there; whether it was inside.
#[inline(always)]
#[expect(
    clippy::too_many_arguments,
    reason = "the hot loop's state, kept in registers"
)]
fn shade(
    rgb: &[u8],
    lifted: &Lifted,
    tri: [usize; 3],
    px: f64,
    py: f64,
    q: usize,
    out: &mut [u8],
    zbuf: &mut [f64],
) -> bool {
    let [a, b, c] = tri.map(|p| lifted.points[p]);
    // Twice the signed area; the orientation flips only if the view mirrors, which a rigid
    // move of a camera in front of the surface cannot do, but either sign is handled.
    let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
    if area.abs() < 1e-12 {
        return false;
    }
    let inv_area = 1.0 / area;
    // Barycentric weights of a and b (c gets the rest).
    let wa = ((b[0] - px) * (c[1] - py) - (b[1] - py) * (c[0] - px)) * inv_area;
    let wb = ((c[0] - px) * (a[1] - py) - (c[1] - py) * (a[0] - px)) * inv_area;
    let wc = 1.0 - wa - wb;
    // A hair of slack so a centre on a shared edge is not lost to rounding.
    const EDGE: f64 = -1e-9;
    if wa < EDGE || wb < EDGE || wc < EDGE {
        return false;
    }
    let z = wa * a[2] + wb * b[2] + wc * c[2];
    if z < zbuf[q] {
        zbuf[q] = z;
        for ch in 0..3 {
            let v = wa * f64::from(rgb[tri[0] * 3 + ch])
                + wb * f64::from(rgb[tri[1] * 3 + ch])
                + wc * f64::from(rgb[tri[2] * 3 + ch]);
            out[q * 3 + ch] = (v + 0.5).clamp(0.0, 255.0) as u8;
        }
    }
    true
}

/// Validity from a z-buffer: covered where something was drawn.
fn finish(rgb: Vec<u8>, zbuf: &[f64]) -> Warped {
    let valid: Vec<u8> = zbuf.iter().map(|z| u8::from(z.is_finite())).collect();
    let valid_count = valid.iter().filter(|&&v| v == 1).count();
    Warped {
        rgb,
        valid,
        valid_count,
    }
}

/// The splat: two passes over the source, the first finding each target pixel's nearest
/// depth among the splats that reach it, the second blending the colours of the splats
/// within [`SPLAT_DEPTH_TOLERANCE`] of it by their bilinear weights.
fn splat(rgb: &[u8], lifted: &Lifted, k: &Intrinsics) -> Warped {
    let (w, h) = (k.width as usize, k.height as usize);
    let mut zbuf = vec![f64::INFINITY; w * h];
    // The 2 x 2 target pixels around a point and their bilinear weights.
    let footprint = |pt: &[f64; 3]| -> [(Option<usize>, f64); 4] {
        let (u0, v0) = (floor_i64(pt[0]), floor_i64(pt[1]));
        let (fu, fv) = (pt[0] - u0 as f64, pt[1] - v0 as f64);
        let at = |u: i64, v: i64| {
            (u >= 0 && v >= 0 && u < w as i64 && v < h as i64).then(|| v as usize * w + u as usize)
        };
        [
            (at(u0, v0), (1.0 - fu) * (1.0 - fv)),
            (at(u0 + 1, v0), fu * (1.0 - fv)),
            (at(u0, v0 + 1), (1.0 - fu) * fv),
            (at(u0 + 1, v0 + 1), fu * fv),
        ]
    };
    for (pt, _) in lifted.points.iter().zip(&lifted.ok).filter(|(_, ok)| **ok) {
        for (q, _) in footprint(pt) {
            if let Some(q) = q
                && pt[2] < zbuf[q]
            {
                zbuf[q] = pt[2];
            }
        }
    }
    let mut acc = vec![[0.0f64; 4]; w * h];
    for (p, pt) in lifted.points.iter().enumerate() {
        if !lifted.ok[p] {
            continue;
        }
        for (q, weight) in footprint(pt) {
            let Some(q) = q else { continue };
            if weight <= 0.0 || pt[2] > zbuf[q] * (1.0 + SPLAT_DEPTH_TOLERANCE) {
                continue;
            }
            let a = &mut acc[q];
            for ch in 0..3 {
                a[ch] += weight * f64::from(rgb[p * 3 + ch]);
            }
            a[3] += weight;
        }
    }
    let mut out = vec![0u8; w * h * 3];
    let mut valid = vec![0u8; w * h];
    let mut valid_count = 0;
    for (q, a) in acc.iter().enumerate() {
        // A pixel only grazed by a far corner of a footprint is a guess, not a sample.
        if a[3] < 0.05 {
            continue;
        }
        for ch in 0..3 {
            out[q * 3 + ch] = (a[ch] / a[3] + 0.5).clamp(0.0, 255.0) as u8;
        }
        valid[q] = 1;
        valid_count += 1;
    }
    Warped {
        rgb: out,
        valid,
        valid_count,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::augment::warp::test_view::{gradient, k};
    use crate::augment::warp::{Plane, psnr, warp};
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn moved(x: f64, y: f64, z: f64) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::new(x, y, z), UnitQuaternion::identity())
    }

    #[test]
    fn the_identity_reproduces_the_source_by_both_methods() {
        let src = gradient();
        let depth = vec![1.0f32; 32 * 24];
        for method in [Method::Mesh, Method::Splat] {
            let out = reproject_with(method, &src, &depth, &k(), &Isometry3::identity())
                .expect("valid inputs");
            assert_eq!(out.rgb, src, "{method:?}");
            assert_eq!(out.valid_count, 32 * 24, "{method:?}");
        }
    }

    #[test]
    fn a_sideways_move_over_a_plane_shifts_by_the_parallax() {
        // Camera moves +0.02 m in x at depth 1 m: the scene shifts left by fx * 0.02 = 1 px,
        // the right column has no source.
        let src = gradient();
        let depth = vec![1.0f32; 32 * 24];
        let out = reproject(&src, &depth, &k(), &moved(0.02, 0.0, 0.0)).expect("valid");
        for v in 0..24 {
            for u in 0..31 {
                let q = (v * 32 + u) * 3;
                assert_eq!(out.rgb[q..q + 3], src[q + 3..q + 6], "pixel ({u}, {v})");
            }
            assert_eq!(out.valid[v * 32 + 31], 0, "no source right of the image");
        }
    }

    #[test]
    fn on_a_plane_it_agrees_with_the_homography_warp() {
        // A tilted plane and a small rotation plus translation: the two synthesizers see the
        // same geometry, so they agree up to their interpolation (bilinear in the source for
        // the warp, barycentric between lifted pixel centres for the mesh).
        let kk = k();
        let plane = Plane::from_coefficients([0.2, -0.1, 1.0, -1.0]).expect("plane");
        let depth: Vec<f32> = (0..24)
            .flat_map(|j| {
                (0..32).map(move |i| {
                    let ray = kk.ray(i as f64 + 0.5, j as f64 + 0.5);
                    let lambda = -plane.offset / plane.normal.dot(&ray);
                    (lambda * ray.z) as f32
                })
            })
            .collect();
        let src = gradient();
        let t_from_tilde = Isometry3::from_parts(
            Translation3::new(0.03, -0.02, 0.05),
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.02),
        );
        let by_plane = warp(&src, &kk, &t_from_tilde, &plane);
        let by_depth = reproject(&src, &depth, &kk, &t_from_tilde).expect("valid");
        let both: Vec<bool> = by_plane
            .valid
            .iter()
            .zip(&by_depth.valid)
            .map(|(a, b)| *a == 1 && *b == 1)
            .collect();
        let shared = both.iter().filter(|&&b| b).count();
        assert!(shared > 32 * 24 / 2, "{shared} pixels valid in both");
        let db = psnr(&by_plane.rgb, &by_depth.rgb, &both);
        assert!(db > 35.0, "{db} dB");
    }

    #[test]
    fn the_nearer_surface_hides_the_farther_and_its_edge_leaves_a_hole() {
        // A square at 0.5 m in front of a wall at 1 m. Moving the camera right, the square
        // shifts left by more than the wall: it covers what the wall had there, and on its
        // right side the wall it used to hide is uncovered (no source, invalid).
        let (w, h) = (32usize, 24usize);
        let mut src = vec![0u8; w * h * 3];
        let mut depth = vec![1.0f32; w * h];
        for j in 0..h {
            for i in 0..w {
                let near = (12..20).contains(&i) && (8..16).contains(&j);
                let c: [u8; 3] = if near { [250, 0, 0] } else { [0, 0, 250] };
                src[(j * w + i) * 3..(j * w + i) * 3 + 3].copy_from_slice(&c);
                if near {
                    depth[j * w + i] = 0.5;
                }
            }
        }
        // 0.04 m: the wall moves 2 px, the square 4 px.
        let out = reproject(&src, &depth, &k(), &moved(0.04, 0.0, 0.0)).expect("valid");
        let at = |i: usize, j: usize| &out.rgb[(j * w + i) * 3..(j * w + i) * 3 + 3];
        // The square now spans columns 8..16 (rows 8..16): red, in front of the wall.
        for i in 8..16 {
            assert_eq!(at(i, 12), [250, 0, 0], "column {i}");
            assert_eq!(out.valid[12 * w + i], 1);
        }
        // Right of it, the wall from columns 20..22 of the source moved to 18..20; the
        // columns between the square's new right edge and there were hidden: no source.
        assert_eq!(at(19, 12), [0, 0, 250]);
        for i in 16..18 {
            assert_eq!(
                out.valid[12 * w + i],
                0,
                "column {i} was hidden in the source"
            );
        }
        // Above the square the wall is whole.
        assert_eq!(at(14, 4), [0, 0, 250]);
        assert_eq!(out.valid[4 * w + 14], 1);
    }

    #[test]
    fn missing_depth_leaves_no_source_there() {
        let src = gradient();
        let mut depth = vec![1.0f32; 32 * 24];
        for i in 0..32 {
            depth[10 * 32 + i] = 0.0;
            depth[11 * 32 + i] = f32::NAN;
        }
        let out = reproject(&src, &depth, &k(), &Isometry3::identity()).expect("valid");
        for i in 0..32 {
            assert_eq!(out.valid[10 * 32 + i], 0);
            assert_eq!(out.valid[11 * 32 + i], 0);
            assert_eq!(out.valid[5 * 32 + i], 1);
        }
    }

    #[test]
    fn the_same_inputs_give_the_same_bytes() {
        let src = gradient();
        let depth: Vec<f32> = (0..32 * 24).map(|p| 0.8 + (p % 7) as f32 * 0.001).collect();
        let t = moved(0.01, 0.02, -0.03);
        for method in [Method::Mesh, Method::Splat] {
            let a = reproject_with(method, &src, &depth, &k(), &t).expect("valid");
            let b = reproject_with(method, &src, &depth, &k(), &t).expect("valid");
            assert_eq!(a, b);
        }
    }

    #[test]
    fn bad_inputs_are_refused_with_their_facts() {
        let src = gradient();
        let kk = k();
        let id = Isometry3::identity();
        assert_eq!(
            reproject(&src, &[1.0; 10], &kk, &id),
            Err(DepthWarpError::DepthLength {
                width: 32,
                height: 24,
                expected: 768,
                found: 10
            })
        );
        assert_eq!(
            reproject(&src[..30], &[1.0; 768], &kk, &id),
            Err(DepthWarpError::RgbLength {
                width: 32,
                height: 24,
                expected: 2304,
                found: 30
            })
        );
        let mut none = vec![0.0f32; 768];
        none[3] = f32::NAN;
        none[4] = f32::INFINITY;
        assert_eq!(
            reproject(&src, &none, &kk, &id),
            Err(DepthWarpError::NoValidDepth { pixels: 768 })
        );
        let mut negative = vec![1.0f32; 768];
        negative[2 * 32 + 5] = -0.5;
        assert_eq!(
            reproject(&src, &negative, &kk, &id),
            Err(DepthWarpError::NegativeDepth {
                column: 5,
                row: 2,
                depth_m: -0.5
            })
        );
        // Millimetres read as metres: a 0.25 m scene reads 250.
        assert!(matches!(
            reproject(&src, &[250.0; 768], &kk, &id),
            Err(DepthWarpError::ImplausibleScale { median_m }) if median_m == 250.0
        ));
        // A single reading the median's stride skips is still found.
        let mut one = vec![0.0f32; 768];
        one[1] = 0.3;
        assert!(reproject(&src, &one, &kk, &id).is_ok());
    }
}
