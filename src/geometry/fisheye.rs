//! The fisheye camera of UMI-style GoPro logs: the Kannala-Brandt model as OpenCV's
//! `cv::fisheye` calibrates it (four radial coefficients on the angle from the optical
//! axis). `augment::rectify` makes pinhole views of it. Pixel coordinates follow
//! `schemas/conventions.md`: pixel (i, j) has its centre at (i + 0.5, j + 0.5).

use nalgebra::Vector3;

/// A Kannala-Brandt (OpenCV fisheye, ROS `equidistant`) camera: a camera-frame direction at
/// angle theta from the optical axis lands at radius `theta_d = theta (1 + k1 theta^2 +
/// k2 theta^4 + k3 theta^6 + k4 theta^8)` on the normalised image plane, then `u = fx x_d +
/// cx`, `v = fy y_d + cy`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KannalaBrandt {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub k: [f64; 4],
}

/// Distortion model names that mean this camera, as calibration messages write them.
pub const FISHEYE_MODELS: [&str; 4] =
    ["equidistant", "kannala_brandt", "kannala-brandt", "fisheye"];

impl KannalaBrandt {
    /// The camera of an OpenCV fisheye calibration, `k = [fx, fy, cx, cy]` and `d = [k1, k2,
    /// k3, k4]`: OpenCV puts pixel centres at integers, so the principal point moves into
    /// ours (`geometry::principal_point_from_integer_centred`). Where `cv::fisheye` would
    /// rectify with `cx` as calibrated, taking it as ours shifts a GoPro view rectified to
    /// the reference's 262 px focal length by a third of a pixel.
    pub fn from_integer_centred(k: [f64; 4], d: [f64; 4]) -> KannalaBrandt {
        let [fx, fy, cx, cy] = k;
        let [cx, cy] = super::principal_point_from_integer_centred([cx, cy]);
        KannalaBrandt {
            fx,
            fy,
            cx,
            cy,
            k: d,
        }
    }

    fn distort_angle(&self, theta: f64) -> f64 {
        let t2 = theta * theta;
        let [k1, k2, k3, k4] = self.k;
        theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
    }

    /// The pixel a camera-frame direction lands on; `None` on the optical axis' far side
    /// (more than 90 degrees from it) or where the model stops being monotonic.
    pub fn project(&self, p: &Vector3<f64>) -> Option<[f64; 2]> {
        let r = (p.x * p.x + p.y * p.y).sqrt();
        let theta = r.atan2(p.z);
        if !(0.0..std::f64::consts::FRAC_PI_2).contains(&theta) {
            return None;
        }
        let theta_d = self.distort_angle(theta);
        let (xd, yd) = if r > 0.0 {
            (theta_d * p.x / r, theta_d * p.y / r)
        } else {
            (0.0, 0.0)
        };
        Some([self.fx * xd + self.cx, self.fy * yd + self.cy])
    }

    /// The camera-frame direction (z = 1) through continuous pixel (u, v): theta solved from
    /// theta_d by Newton's method. `None` where no angle below 90 degrees maps there.
    pub fn unproject(&self, u: f64, v: f64) -> Option<Vector3<f64>> {
        let (xd, yd) = ((u - self.cx) / self.fx, (v - self.cy) / self.fy);
        let theta_d = (xd * xd + yd * yd).sqrt();
        if theta_d == 0.0 {
            return Some(Vector3::new(0.0, 0.0, 1.0));
        }
        let mut theta = theta_d.min(1.5);
        for _ in 0..20 {
            let t2 = theta * theta;
            let [k1, k2, k3, k4] = self.k;
            let f = self.distort_angle(theta) - theta_d;
            let df = 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)));
            if df <= 0.0 {
                return None;
            }
            let step = f / df;
            theta -= step;
            if step.abs() < 1e-14 {
                break;
            }
        }
        if !(0.0..std::f64::consts::FRAC_PI_2 - 1e-9).contains(&theta)
            || (self.distort_angle(theta) - theta_d).abs() > 1e-9
        {
            return None;
        }
        let scale = theta.tan() / theta_d;
        Some(Vector3::new(xd * scale, yd * scale, 1.0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The reference's GoPro calibration (2704 x 2028), from its label script.
    fn gopro() -> KannalaBrandt {
        KannalaBrandt {
            fx: 796.854_462_522_634_2,
            fy: 796.854_462_522_634_2 * 1.002_978_895_849_125_7,
            cx: 1_354.426_524_597_735_6,
            cy: 1_011.484_731_001_168_7,
            k: [
                -0.021_961_179_644_053_94,
                -0.018_959_717_016_668_237,
                0.001_693_880_829_392_453,
                -0.000_168_072_286_080_002_85,
            ],
        }
    }

    #[test]
    fn unproject_inverts_project() {
        let cam = gopro();
        for (x, y) in [(0.0, 0.0), (0.3, -0.2), (-1.2, 0.9), (2.5, 1.0)] {
            let p = Vector3::new(x, y, 1.0);
            let [u, v] = cam.project(&p).unwrap();
            let back = cam.unproject(u, v).unwrap();
            assert!((back - p).norm() < 1e-9 * p.norm(), "{p:?} -> {back:?}");
        }
    }

    #[test]
    fn an_opencv_calibration_moves_the_principal_point_by_half_a_pixel() {
        // OpenCV puts the axis of this camera at (1354.43, 1011.48) with pixel 0's centre at 0:
        // 0.5 further from the top-left corner, where our pixel coordinates start.
        let cv = gopro();
        let ours = KannalaBrandt::from_integer_centred([cv.fx, cv.fy, cv.cx, cv.cy], cv.k);
        let [u, v] = ours.project(&Vector3::new(0.0, 0.0, 1.0)).unwrap();
        assert_eq!([u, v], [cv.cx + 0.5, cv.cy + 0.5]);
        assert_eq!((ours.fx, ours.fy, ours.k), (cv.fx, cv.fy, cv.k));
    }

    #[test]
    fn with_zero_coefficients_theta_is_the_image_radius() {
        let cam = KannalaBrandt {
            fx: 100.0,
            fy: 100.0,
            cx: 50.0,
            cy: 50.0,
            k: [0.0; 4],
        };
        // 45 degrees off axis lands pi/4 focal lengths from the centre (equidistant).
        let [u, v] = cam.project(&Vector3::new(1.0, 0.0, 1.0)).unwrap();
        assert!((u - (50.0 + 100.0 * std::f64::consts::FRAC_PI_4)).abs() < 1e-12);
        assert!((v - 50.0).abs() < 1e-12);
        assert!(cam.project(&Vector3::new(1.0, 0.0, -0.1)).is_none());
    }
}
