//! The geometric synthesizer: reprojects a source image to a perturbed camera assuming the
//! scene is a plane (the plane-induced homography, computed per pixel by ray-plane
//! intersection), marking pixels with no source as invalid.

use nalgebra::{Isometry3, Point3, Vector3};

use crate::frame::Intrinsics;

/// A plane `normal . X + offset = 0` (normal of unit length).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    pub normal: Vector3<f64>,
    pub offset: f64,
}

impl Plane {
    /// The plane `z = depth` in front of a camera, in that camera's frame (fronto-parallel).
    pub fn fronto_parallel(depth: f64) -> Plane {
        Plane {
            normal: Vector3::z(),
            offset: -depth,
        }
    }

    /// A world plane `(a, b, c, d)`: `a x + b y + c z + d = 0`, normalised; None if degenerate.
    pub fn from_coefficients(abcd: [f64; 4]) -> Option<Plane> {
        let n = Vector3::new(abcd[0], abcd[1], abcd[2]);
        let norm = n.norm();
        (norm > 1e-12 && abcd.iter().all(|v| v.is_finite())).then(|| Plane {
            normal: n / norm,
            offset: abcd[3] / norm,
        })
    }

    /// This plane (given in frame w) expressed in frame c, where `w_from_c` maps c into w.
    pub fn in_frame(&self, w_from_c: &Isometry3<f64>) -> Plane {
        // n . (R X_c + t) + d = 0  =>  (R^T n) . X_c + (n . t + d) = 0
        Plane {
            normal: w_from_c.rotation.inverse() * self.normal,
            offset: self.normal.dot(&w_from_c.translation.vector) + self.offset,
        }
    }
}

/// A reprojected image: RGB8 pixels and a validity mask (1 valid, 0 no source).
#[derive(Debug, Clone, PartialEq)]
pub struct Warped {
    pub rgb: Vec<u8>,
    pub valid: Vec<u8>,
    pub valid_count: usize,
}

/// Renders what camera tilde would see, with the same intrinsics as the source, if the scene
/// were the plane `plane_in_t` (in source camera t's frame). `t_from_tilde` is the pose of the
/// perturbed camera in camera t. Bilinear sampling; pixel (i, j) samples at its centre
/// (i + 0.5, j + 0.5), as in `schemas/conventions.md`.
pub fn warp(
    source_rgb: &[u8],
    k: &Intrinsics,
    t_from_tilde: &Isometry3<f64>,
    plane_in_t: &Plane,
) -> Warped {
    let (w, h) = (k.width as usize, k.height as usize);
    let mut rgb = vec![0u8; w * h * 3];
    let mut valid = vec![0u8; w * h];
    let mut valid_count = 0;
    let origin = Point3::from(t_from_tilde.translation.vector);
    let rotation = t_from_tilde.rotation.to_rotation_matrix();
    let n = plane_in_t.normal;
    let origin_side = n.dot(&origin.coords) + plane_in_t.offset;
    for j in 0..h {
        for i in 0..w {
            let ray_tilde = Vector3::new(
                (i as f64 + 0.5 - k.cx) / k.fx,
                (j as f64 + 0.5 - k.cy) / k.fy,
                1.0,
            );
            let ray = rotation * ray_tilde;
            let denom = n.dot(&ray);
            if denom.abs() < 1e-12 {
                continue;
            }
            let lambda = -origin_side / denom;
            if lambda <= 0.0 {
                continue; // the plane is behind the perturbed camera along this ray
            }
            let x = origin + ray * lambda;
            if x.z <= 1e-9 {
                continue; // behind the source camera
            }
            // Continuous source coordinates, then to sample space where pixel centres are integers.
            let su = k.fx * x.x / x.z + k.cx - 0.5;
            let sv = k.fy * x.y / x.z + k.cy - 0.5;
            if !(su >= 0.0 && sv >= 0.0 && su <= (w - 1) as f64 && sv <= (h - 1) as f64) {
                continue;
            }
            let (u0, v0) = (su.floor() as usize, sv.floor() as usize);
            let (u1, v1) = ((u0 + 1).min(w - 1), (v0 + 1).min(h - 1));
            let (fu, fv) = (su - u0 as f64, sv - v0 as f64);
            let at = |u: usize, v: usize, c: usize| f64::from(source_rgb[(v * w + u) * 3 + c]);
            let out = (j * w + i) * 3;
            for c in 0..3 {
                let top = at(u0, v0, c) * (1.0 - fu) + at(u1, v0, c) * fu;
                let bottom = at(u0, v1, c) * (1.0 - fu) + at(u1, v1, c) * fu;
                rgb[out + c] = (top * (1.0 - fv) + bottom * fv).round().clamp(0.0, 255.0) as u8;
            }
            valid[j * w + i] = 1;
            valid_count += 1;
        }
    }
    Warped {
        rgb,
        valid,
        valid_count,
    }
}

/// Peak signal-to-noise ratio in dB between two RGB8 images over the pixels `mask` selects.
pub fn psnr(a: &[u8], b: &[u8], mask: &[bool]) -> f64 {
    let mut sum = 0.0;
    let mut count = 0usize;
    for (p, keep) in mask.iter().enumerate() {
        if *keep {
            for c in 0..3 {
                let d = f64::from(a[p * 3 + c]) - f64::from(b[p * 3 + c]);
                sum += d * d;
            }
            count += 3;
        }
    }
    if count == 0 {
        return f64::NAN;
    }
    let mse = sum / count as f64;
    if mse == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (255.0 * 255.0 / mse).log10()
    }
}

/// A small camera and a source image with detail everywhere, for the synthesizers' tests.
#[cfg(test)]
pub(crate) mod test_view {
    use crate::frame::Intrinsics;

    /// 32x24 pixels, principal point in the middle.
    pub(crate) fn k() -> Intrinsics {
        Intrinsics {
            fx: 50.0,
            fy: 50.0,
            cx: 16.0,
            cy: 12.0,
            width: 32,
            height: 24,
        }
    }

    /// RGB8 of [`k`]'s size: red along u, green along v.
    pub(crate) fn gradient() -> Vec<u8> {
        (0..24)
            .flat_map(|v| (0..32).flat_map(move |u| [u as u8 * 8, v as u8 * 10, 100]))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::test_view::{gradient, k};
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn the_identity_perturbation_reproduces_the_source() {
        let src = gradient();
        let out = warp(
            &src,
            &k(),
            &Isometry3::identity(),
            &Plane::fronto_parallel(1.0),
        );
        assert_eq!(out.rgb, src);
        assert_eq!(out.valid_count, 32 * 24);
    }

    #[test]
    fn moving_along_a_fronto_parallel_plane_shifts_the_image() {
        // Camera moves +0.02 m in x at depth 1 m: the scene shifts left by fx * 0.02 = 1 px.
        let src = gradient();
        let t_from_tilde = Isometry3::from_parts(
            Translation3::new(0.02, 0.0, 0.0),
            UnitQuaternion::identity(),
        );
        let out = warp(&src, &k(), &t_from_tilde, &Plane::fronto_parallel(1.0));
        for v in 0..24 {
            for u in 0..31 {
                assert_eq!(out.rgb[(v * 32 + u) * 3], src[(v * 32 + u + 1) * 3]);
            }
            assert_eq!(out.valid[v * 32 + 31], 0, "no source right of the image");
        }
    }

    #[test]
    fn planes_move_between_frames_consistently() {
        let world_from_c = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 1.0),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
        );
        let table = Plane::from_coefficients([0.0, 0.0, 2.0, 0.0])
            .unwrap()
            .in_frame(&world_from_c);
        // A camera 1 m above z = 0 looking down sees the table at depth 1.
        assert!((table.normal - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-12);
        assert!((table.offset - 1.0).abs() < 1e-12);
        let p = Point3::new(0.3, -0.2, 1.0);
        assert!((table.normal.dot(&p.coords) + table.offset).abs() < 1e-12);
    }
}
