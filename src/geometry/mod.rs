//! Rigid transforms and the project's frame conventions (written out in
//! `schemas/conventions.md`): `a_from_b` maps points in frame b into frame a; cameras use
//! OpenCV axes (x right, y down, z forward). `trajectory` and `raw_labels` read the pose files
//! written beside image folders.

pub mod fisheye;
pub mod raw_labels;
pub mod trajectory;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};

/// A rigid transform from a translation and a unit quaternion given as (x, y, z, w).
/// The quaternion is normalised; a zero quaternion is rejected.
pub fn isometry_from_xyz_quat_xyzw(t: [f64; 3], q: [f64; 4]) -> Option<Isometry3<f64>> {
    let quat = Quaternion::new(q[3], q[0], q[1], q[2]);
    let norm = quat.norm();
    if !(norm.is_finite() && norm > 1e-9 && t.iter().all(|v| v.is_finite())) {
        return None;
    }
    Some(Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_quaternion(quat),
    ))
}

/// How far a matrix may be from a rotation (`|R^T R - I|`, Frobenius, and `|det R - 1|`) and
/// still be taken for one: float32 poses written with 7 digits are off by about 1e-7.
pub const ROTATION_TOLERANCE: f64 = 1e-6;

/// Why a matrix is not a rigid transform.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NotRigid {
    /// `|R^T R - I|` (Frobenius); NaN where an entry is not finite.
    pub orthonormality: f64,
    pub determinant: f64,
}

impl std::fmt::Display for NotRigid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if !(self.orthonormality.is_finite() && self.determinant.is_finite()) {
            return f.write_str("not a rigid transform: an entry is not finite");
        }
        write!(
            f,
            "not a rigid transform: the rotation part is off a rotation by |R^T R - I| = {:.3e} with det R = {:.6} (at most {ROTATION_TOLERANCE:e} and 1 +- {ROTATION_TOLERANCE:e})",
            self.orthonormality, self.determinant
        )
    }
}

/// A rigid transform from a rotation matrix and a translation, where the matrix is a rotation
/// within [`ROTATION_TOLERANCE`] and every entry is finite. The one check of a pose given as
/// a matrix (robot states, pose files).
pub fn isometry_from_rotation_matrix(
    r: &nalgebra::Matrix3<f64>,
    t: [f64; 3],
) -> Result<Isometry3<f64>, NotRigid> {
    let finite = r.iter().chain(&t).all(|v| v.is_finite());
    let orthonormality = (r.transpose() * r - nalgebra::Matrix3::identity()).norm();
    let determinant = r.determinant();
    if !finite
        || orthonormality > ROTATION_TOLERANCE
        || (determinant - 1.0).abs() > ROTATION_TOLERANCE
    {
        return Err(NotRigid {
            orthonormality: if finite { orthonormality } else { f64::NAN },
            determinant: if finite { determinant } else { f64::NAN },
        });
    }
    // Shepperd's method assumes an exact rotation: renormalise what a nearly exact one gives.
    let q = UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(*r));
    Ok(Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::new_normalize(q.into_inner()),
    ))
}

/// The pose a fraction `s` of the way from `a` to `b` (0 gives `a`, 1 gives `b`): linear in
/// translation, spherical-linear (shortest arc) in rotation.
pub fn interpolate(a: &Isometry3<f64>, b: &Isometry3<f64>, s: f64) -> Isometry3<f64> {
    let translation = a.translation.vector.lerp(&b.translation.vector, s);
    // Slerp with the shortest arc; `try_slerp` fails only for opposite rotations, where
    // either arc is as short.
    let rotation = a
        .rotation
        .try_slerp(&b.rotation, s, 1e-12)
        .unwrap_or(if s < 0.5 { a.rotation } else { b.rotation });
    Isometry3::from_parts(Translation3::from(translation), rotation)
}

/// The rotation angle of a transform, radians in [0, pi].
pub fn rotation_angle(t: &Isometry3<f64>) -> f64 {
    t.rotation.angle()
}

/// Translation distance and rotation angle between two poses.
pub fn pose_distance(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    let relative = a.inverse() * b;
    (
        relative.translation.vector.norm(),
        relative.rotation.angle(),
    )
}

/// A rotation from extrinsic x-y-z Euler angles in radians about fixed axes: R = Rz Ry Rx.
pub fn rotation_from_extrinsic_xyz(x: f64, y: f64, z: f64) -> UnitQuaternion<f64> {
    let rx = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), x);
    let ry = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), y);
    let rz = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), z);
    rz * ry * rx
}

/// A transform between OpenCV-axis cameras (x right, y down, z forward) rewritten for
/// OpenGL/Blender-axis cameras (x right, y up, z backward), as the view-synthesis model wants:
/// `P * T * P` with `P = diag(1, -1, -1, 1)`. Its own inverse. The one place this conversion
/// is made.
pub fn opencv_to_opengl(t: &Isometry3<f64>) -> Isometry3<f64> {
    let p = nalgebra::Matrix4::from_diagonal(&nalgebra::Vector4::new(1.0, -1.0, -1.0, 1.0));
    let m = p * t.to_homogeneous() * p;
    let rotation =
        nalgebra::Rotation3::from_matrix_unchecked(m.fixed_view::<3, 3>(0, 0).into_owned());
    Isometry3::from_parts(
        Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        UnitQuaternion::from_rotation_matrix(&rotation),
    )
}

/// A principal point `[cx, cy]` as OpenCV, ROS `CameraInfo`, Foxglove `CameraCalibration` and
/// every calibration tool write it, moved into dmdflow's pixel coordinates. Those put pixel
/// (i, j)'s centre at (i, j); dmdflow at (i + 0.5, j + 0.5), the image's top-left corner at
/// the origin, so crops and resizes scale coordinates without an offset
/// (`schemas/conventions.md`, "Pixels"). The same camera's principal point therefore lies
/// half a pixel further from the origin in ours; focal lengths are the same in both. The one
/// place this shift is written: every calibration that enters converts here (and leaves
/// through [`principal_point_to_integer_centred`]), exactly once.
pub fn principal_point_from_integer_centred([cx, cy]: [f64; 2]) -> [f64; 2] {
    [cx + PIXEL_CENTRE_OFFSET, cy + PIXEL_CENTRE_OFFSET]
}

/// A principal point in dmdflow's pixel coordinates as integer-centred calibrations (OpenCV,
/// ROS, Foxglove) write it: the inverse of [`principal_point_from_integer_centred`].
pub fn principal_point_to_integer_centred([cx, cy]: [f64; 2]) -> [f64; 2] {
    [cx - PIXEL_CENTRE_OFFSET, cy - PIXEL_CENTRE_OFFSET]
}

/// Where dmdflow puts a pixel's centre from its top-left corner, in pixels.
const PIXEL_CENTRE_OFFSET: f64 = 0.5;

#[cfg(test)]
mod tests {
    #[test]
    fn principal_points_move_half_a_pixel_and_back_exactly() {
        use super::{principal_point_from_integer_centred, principal_point_to_integer_centred};
        assert_eq!(
            principal_point_from_integer_centred([159.5, 119.5]),
            [160.0, 120.0]
        );
        // Realistic principal points come back bit for bit: adding and taking away 0.5 is
        // exact unless the sum crosses a power of two.
        for c in [
            [1_354.426_524_597_735_6, 1_011.484_731_001_168_7],
            [311.25, 0.5],
        ] {
            let ours = principal_point_from_integer_centred(c);
            assert_eq!(principal_point_to_integer_centred(ours), c);
        }
    }

    #[test]
    fn the_opengl_conversion_flips_y_and_z_on_both_sides_and_is_its_own_inverse() {
        let t = Isometry3::from_parts(
            Translation3::new(0.1, 0.2, 0.3),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 0.4),
        );
        let gl = opencv_to_opengl(&t);
        assert_relative_eq!(
            gl.translation.vector,
            Vector3::new(0.1, -0.2, -0.3),
            epsilon = 1e-12
        );
        // A rotation about x is the same rotation about x in the flipped axes.
        assert_relative_eq!(gl.rotation.angle(), 0.4, epsilon = 1e-12);
        assert_relative_eq!(
            opencv_to_opengl(&gl).to_homogeneous(),
            t.to_homogeneous(),
            epsilon = 1e-12
        );
        // A point ahead of an OpenCV camera (z > 0) is behind-negative-z for OpenGL.
        let p_gl = gl * nalgebra::Point3::new(0.0, 0.0, -1.0);
        let p_cv = t * nalgebra::Point3::new(0.0, 0.0, 1.0);
        assert_relative_eq!(
            p_gl.coords,
            Vector3::new(p_cv.x, -p_cv.y, -p_cv.z),
            epsilon = 1e-12
        );
    }

    use super::*;
    use approx::assert_relative_eq;
    use nalgebra::Point3;

    #[test]
    fn a_from_b_maps_points_of_b_into_a() {
        // Camera 1 m above the world origin: the camera centre maps to (0, 0, 1) in the world.
        let world_from_camera =
            isometry_from_xyz_quat_xyzw([0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]).unwrap();
        let p = world_from_camera * Point3::origin();
        assert_relative_eq!(p, Point3::new(0.0, 0.0, 1.0));
    }

    #[test]
    fn interpolation_is_linear_in_translation_and_slerp_in_rotation() {
        let a = Isometry3::identity();
        let b = Isometry3::from_parts(
            Translation3::new(2.0, 0.0, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 1.0),
        );
        let mid = interpolate(&a, &b, 0.25);
        assert_relative_eq!(
            mid.translation.vector,
            Vector3::new(0.5, 0.0, 0.0),
            epsilon = 1e-12
        );
        assert_relative_eq!(mid.rotation.angle(), 0.25, epsilon = 1e-12);
        assert_relative_eq!(
            interpolate(&a, &b, 1.0).to_homogeneous(),
            b.to_homogeneous(),
            epsilon = 1e-12
        );
    }

    #[test]
    fn extrinsic_xyz_is_rz_ry_rx() {
        let r = rotation_from_extrinsic_xyz(0.1, 0.2, 0.3);
        let (x, y, z) = (0.1f64, 0.2f64, 0.3f64);
        let rx =
            nalgebra::Matrix3::new(1.0, 0.0, 0.0, 0.0, x.cos(), -x.sin(), 0.0, x.sin(), x.cos());
        let ry =
            nalgebra::Matrix3::new(y.cos(), 0.0, y.sin(), 0.0, 1.0, 0.0, -y.sin(), 0.0, y.cos());
        let rz =
            nalgebra::Matrix3::new(z.cos(), -z.sin(), 0.0, z.sin(), z.cos(), 0.0, 0.0, 0.0, 1.0);
        assert_relative_eq!(
            r.to_rotation_matrix().into_inner(),
            rz * ry * rx,
            epsilon = 1e-12
        );
    }

    #[test]
    fn a_rotation_matrix_within_tolerance_is_a_pose_and_anything_else_says_how_far_off() {
        let q = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.3);
        let r = q.to_rotation_matrix().into_inner();
        let pose = isometry_from_rotation_matrix(&r, [1.0, 2.0, 3.0]).unwrap();
        assert_relative_eq!(pose.rotation.angle(), 0.3, epsilon = 1e-12);
        assert_relative_eq!(pose.translation.vector, Vector3::new(1.0, 2.0, 3.0));
        let scaled = isometry_from_rotation_matrix(&(r * 1.01), [0.0; 3]).unwrap_err();
        assert!(scaled.orthonormality > 0.01, "{scaled:?}");
        assert!(scaled.to_string().contains("|R^T R - I|"), "{scaled}");
        let mirrored = r * nalgebra::Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
        let e = isometry_from_rotation_matrix(&mirrored, [0.0; 3]).unwrap_err();
        assert_relative_eq!(e.determinant, -1.0, epsilon = 1e-12);
        let e = isometry_from_rotation_matrix(&r, [f64::INFINITY, 0.0, 0.0]).unwrap_err();
        assert!(e.to_string().contains("not finite"), "{e}");
    }

    #[test]
    fn rejects_degenerate_quaternions() {
        assert!(isometry_from_xyz_quat_xyzw([0.0; 3], [0.0; 4]).is_none());
        assert!(isometry_from_xyz_quat_xyzw([f64::NAN, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]).is_none());
    }
}
