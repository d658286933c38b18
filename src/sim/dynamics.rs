//! Quasi-static push dynamics between the gripper fingertip and the puck, and the success test.
//!
//! The gripper is reduced to a fingertip sphere of radius [`TIP_RADIUS_M`] rigidly attached to
//! the wrist camera at `camera_from_tip` (translation [`TIP_IN_CAMERA_M`] in OpenCV camera axes:
//! 0.12 m ahead along the optical axis and 0.03 m down in the image, no rotation), so
//! `world_from_tip = world_from_camera * camera_from_tip`. With the default intrinsics the tip
//! would appear at pixel (160, 185), below the image centre; it is not rendered.
//!
//! Contact model: the tip moves along the commanded segment in substeps of at most
//! [`MAX_SUBSTEP_M`]. At each substep, if the sphere reaches below the puck top
//! (`tip.z - TIP_RADIUS_M < puck.height`) and its centre is closer than
//! `puck.radius + TIP_RADIUS_M` to the puck axis, the puck is translated out along the contact
//! normal (tip centre to puck axis, horizontal) until it just touches. No rotation, friction or
//! inertia: pushing through the centre moves the puck exactly along the push direction.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion};

use super::scene::Scene;

/// Radius of the fingertip sphere (m).
pub const TIP_RADIUS_M: f64 = 0.01;
/// Fingertip centre in camera coordinates (OpenCV axes, m).
pub const TIP_IN_CAMERA_M: [f64; 3] = [0.0, 0.03, 0.12];
/// Task success: puck centre within this distance of the target centre (m).
pub const SUCCESS_RADIUS_M: f64 = 0.02;
/// Longest substep of the contact integration (m): a tenth of the tip radius, so a tip cannot
/// skip over the puck and penetrations stay small.
pub const MAX_SUBSTEP_M: f64 = 0.001;

/// The rigid fingertip mount, see the module doc.
pub fn camera_from_tip() -> Isometry3<f64> {
    let [x, y, z] = TIP_IN_CAMERA_M;
    Isometry3::from_parts(Translation3::new(x, y, z), UnitQuaternion::identity())
}

/// Fingertip centre in the world for a camera pose.
pub fn world_from_tip(world_from_camera: &Isometry3<f64>) -> Point3<f64> {
    let [x, y, z] = TIP_IN_CAMERA_M;
    world_from_camera * Point3::new(x, y, z)
}

/// Moves the fingertip from `tip_from` to `tip_to` (world, m), pushing the puck out of the way.
/// Returns whether the tip touched the puck.
pub fn step(scene: &mut Scene, tip_from: Point3<f64>, tip_to: Point3<f64>) -> bool {
    let delta = tip_to - tip_from;
    let len = delta.norm();
    let n = ((len / MAX_SUBSTEP_M).ceil() as usize).max(1);
    // Horizontal push direction, used only when the tip lands exactly on the puck axis.
    let hx = delta.x;
    let hy = delta.y;
    let h = (hx * hx + hy * hy).sqrt();
    let fallback = if h > 0.0 {
        [hx / h, hy / h]
    } else {
        [1.0, 0.0]
    };
    let mut touched = false;
    for k in 1..=n {
        let p = tip_from + delta * (k as f64 / n as f64);
        touched |= resolve_contact(scene, &p, fallback);
    }
    touched
}

/// Pushes the puck out of the tip sphere centred at `p`; returns whether they overlapped.
fn resolve_contact(scene: &mut Scene, p: &Point3<f64>, fallback: [f64; 2]) -> bool {
    let puck = &mut scene.puck;
    // Entirely above the puck top or entirely below the table: no contact.
    if p.z - TIP_RADIUS_M >= puck.height || p.z + TIP_RADIUS_M <= 0.0 {
        return false;
    }
    let reach = puck.radius + TIP_RADIUS_M;
    let dx = puck.center_xy[0] - p.x;
    let dy = puck.center_xy[1] - p.y;
    let dist = (dx * dx + dy * dy).sqrt();
    if dist >= reach {
        return false;
    }
    let (nx, ny) = if dist > 1e-12 {
        (dx / dist, dy / dist)
    } else {
        (fallback[0], fallback[1])
    };
    puck.center_xy = [p.x + nx * reach, p.y + ny * reach];
    true
}

/// Whether the puck centre is within [`SUCCESS_RADIUS_M`] of the target centre.
pub fn success(scene: &Scene) -> bool {
    scene.puck_to_target_m() < SUCCESS_RADIUS_M
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::scene::camera_pose;

    fn scene_at_origin() -> Scene {
        let mut s = Scene::new_push(0);
        s.puck.center_xy = [0.0, 0.0];
        s.target_xy = [0.2, 0.0];
        s
    }

    #[test]
    fn push_through_centre_moves_along_push_direction() {
        let mut s = scene_at_origin();
        let z = s.puck.height / 2.0;
        let touched = step(&mut s, Point3::new(-0.1, 0.0, z), Point3::new(0.05, 0.0, z));
        assert!(touched);
        // Ends just touching ahead of the tip, exactly on the push line.
        assert!((s.puck.center_xy[0] - (0.05 + 0.04)).abs() < 1e-12);
        assert_eq!(s.puck.center_xy[1], 0.0);
        // Diagonal push.
        let mut s = scene_at_origin();
        let d = std::f64::consts::FRAC_1_SQRT_2;
        step(
            &mut s,
            Point3::new(-0.06 * d, -0.06 * d, z),
            Point3::new(0.04 * d, 0.04 * d, z),
        );
        let c = s.puck.center_xy;
        assert!((c[0] - c[1]).abs() < 1e-9);
        assert!((c[0] - 0.08 * d).abs() < 1e-9);
    }

    #[test]
    fn tip_above_puck_does_not_move_it() {
        let mut s = scene_at_origin();
        let z = s.puck.height + TIP_RADIUS_M + 0.001;
        let touched = step(&mut s, Point3::new(-0.1, 0.0, z), Point3::new(0.1, 0.0, z));
        assert!(!touched);
        assert_eq!(s.puck.center_xy, [0.0, 0.0]);
    }

    #[test]
    fn off_centre_push_deflects_sideways_and_miss_does_nothing() {
        let mut s = scene_at_origin();
        let z = 0.01;
        step(
            &mut s,
            Point3::new(-0.1, 0.02, z),
            Point3::new(0.0, 0.02, z),
        );
        assert!(s.puck.center_xy[0] > 0.0 && s.puck.center_xy[1] < 0.0);
        let mut s = scene_at_origin();
        assert!(!step(
            &mut s,
            Point3::new(-0.1, 0.05, z),
            Point3::new(0.1, 0.05, z)
        ));
        assert_eq!(s.puck.center_xy, [0.0, 0.0]);
    }

    #[test]
    fn success_radius() {
        let mut s = scene_at_origin();
        assert!(!success(&s));
        s.puck.center_xy = [0.185, 0.0];
        assert!(success(&s));
    }

    #[test]
    fn tip_mount_is_ahead_and_below_in_image() {
        let pose = camera_pose(
            &Point3::new(0.0, 0.0, 0.2),
            0.0,
            std::f64::consts::FRAC_PI_2,
        );
        let tip = world_from_tip(&pose);
        // Looking straight down with image-up = +x: the tip is 0.12 m below and 0.03 m toward
        // the image bottom (-x).
        assert!((tip - Point3::new(-0.03, 0.0, 0.08)).norm() < 1e-12);
        assert!(((pose * camera_from_tip()).translation.vector - tip.coords).norm() < 1e-12);
    }
}
