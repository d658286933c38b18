//! The 1 kHz Cartesian interpolator: from the commanded pose toward the latest target, one
//! command per robot cycle, with velocity, acceleration and jerk bounded (translation and
//! rotation separately); with no new target it settles on the last one and holds there.
//!
//! The law is a cascade, the same for translation (m) and rotation (a rotation vector in the
//! base frame, rad). Toward the target error `e` the wanted velocity is
//! `min(V, sqrt(2 (A/2) |e|), kp |e|)` along `e`; toward the wanted velocity the wanted
//! acceleration is `min(A, sqrt(2 (J/2) |dv|), 4 kp |dv|)`; the acceleration moves toward it
//! by at most `J dt` per cycle and stays within `A`. The square-root terms brake in time
//! (a deceleration of `A/2`, an acceleration falling at `J/2`), the linear terms make the last
//! millimetres a critically damped approach instead of a chatter. Jerk and acceleration are
//! bounded by construction; velocity overshoots `V` by at most about `A^2 / J`, so the limits
//! given must leave that much room below the robot's (`InterpolatorOptions::check`).

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::Serialize;

use super::limits::{CYCLE_SECS, CartesianLimits, DerivativeLimits, FR3_LIMITS, rotation_vector};

/// Limits and gain of the interpolator.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct InterpolatorOptions {
    /// The interpolator's own limits: well inside the robot's by default.
    pub limits: CartesianLimits,
    /// The approach rate near the target (1/s): the error falls about e-fold in `1 / kp`.
    pub kp_per_sec: f64,
}

impl Default for InterpolatorOptions {
    fn default() -> Self {
        InterpolatorOptions {
            limits: CartesianLimits {
                // 10%, 22% and 4% of the FR3's.
                translation: DerivativeLimits {
                    velocity: 0.3,
                    acceleration: 2.0,
                    jerk: 200.0,
                },
                // 20%, 18% and 4% of the FR3's.
                rotation: DerivativeLimits {
                    velocity: 0.5,
                    acceleration: 3.0,
                    jerk: 300.0,
                },
            },
            kp_per_sec: 10.0,
        }
    }
}

/// Interpolator options the robot could not follow.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OptionsError {
    #[error(
        "{motion} {quantity} limit {value} must be positive and at most {max} (the FR3's is {robot})"
    )]
    Limit {
        motion: &'static str,
        quantity: &'static str,
        value: f64,
        max: f64,
        robot: f64,
    },
    #[error("kp_per_sec {0} must be positive and at most 100 (a 10 ms time constant)")]
    Gain(f64),
}

impl InterpolatorOptions {
    /// Checks the limits leave room below the FR3's: acceleration and jerk at most 90% of the
    /// robot's, and velocity plus the law's overshoot (`A^2 / J`) at most 90%.
    pub fn check(&self) -> Result<(), OptionsError> {
        for (motion, ours, robot) in [
            (
                "translation",
                self.limits.translation,
                FR3_LIMITS.translation,
            ),
            ("rotation", self.limits.rotation, FR3_LIMITS.rotation),
        ] {
            let checks = [
                ("jerk", ours.jerk, 0.9 * robot.jerk, robot.jerk),
                (
                    "acceleration",
                    ours.acceleration,
                    0.9 * robot.acceleration,
                    robot.acceleration,
                ),
                (
                    "velocity",
                    ours.velocity,
                    0.9 * robot.velocity - overshoot(&ours),
                    robot.velocity,
                ),
            ];
            for (quantity, value, max, robot) in checks {
                if !(value > 0.0 && value <= max) {
                    return Err(OptionsError::Limit {
                        motion,
                        quantity,
                        value,
                        max,
                        robot,
                    });
                }
            }
        }
        if !(self.kp_per_sec > 0.0 && self.kp_per_sec <= 100.0) {
            return Err(OptionsError::Gain(self.kp_per_sec));
        }
        Ok(())
    }
}

/// How far the law's velocity may pass its limit while the acceleration winds down.
fn overshoot(limits: &DerivativeLimits) -> f64 {
    limits.acceleration * limits.acceleration / limits.jerk
}

/// One 3-vector motion (translation or rotation vector): velocity and acceleration.
#[derive(Debug, Clone, Copy, Default)]
struct Motion {
    velocity: Vector3<f64>,
    acceleration: Vector3<f64>,
}

/// `v` scaled to length `len` (zero stays zero).
fn along(v: &Vector3<f64>, len: f64) -> Vector3<f64> {
    let n = v.norm();
    if n > 0.0 { v * (len / n) } else { *v }
}

impl Motion {
    /// Advances one cycle toward the remaining `error`; returns this cycle's displacement.
    fn step(&mut self, error: &Vector3<f64>, limits: &DerivativeLimits, kp: f64) -> Vector3<f64> {
        let dt = CYCLE_SECS;
        let e = error.norm();
        let speed = limits
            .velocity
            .min((limits.acceleration * e).sqrt())
            .min(kp * e);
        let wanted_velocity = along(error, speed);
        let dv = wanted_velocity - self.velocity;
        let dv_norm = dv.norm();
        let accel = limits
            .acceleration
            .min((limits.jerk * dv_norm).sqrt())
            .min(4.0 * kp * dv_norm);
        let wanted_acceleration = along(&dv, accel);
        let change = wanted_acceleration - self.acceleration;
        let max_change = limits.jerk * dt;
        let change = if change.norm() > max_change {
            along(&change, max_change)
        } else {
            change
        };
        let mut acceleration = self.acceleration + change;
        // Projecting onto the ball |a| <= A moves no farther from the previous acceleration
        // (which was inside it), so the jerk bound still holds.
        if acceleration.norm() > limits.acceleration {
            acceleration = along(&acceleration, limits.acceleration);
        }
        self.acceleration = acceleration;
        self.velocity += acceleration * dt;
        self.velocity * dt
    }

    /// The distance the law covers from the current speed before it stands still: where
    /// its wanted speed equals the current one.
    fn stopping_distance(&self, limits: &DerivativeLimits, kp: f64) -> f64 {
        let s = self.velocity.norm();
        (s / kp).max(s * s / limits.acceleration)
    }
}

/// The commanded pose, cycle by cycle.
#[derive(Debug, Clone)]
pub struct Interpolator {
    options: InterpolatorOptions,
    pose: Isometry3<f64>,
    target: Isometry3<f64>,
    translation: Motion,
    rotation: Motion,
}

impl Interpolator {
    /// Starts at rest at `pose` (the robot's last commanded pose), holding it.
    pub fn new(options: InterpolatorOptions, pose: Isometry3<f64>) -> Interpolator {
        Interpolator {
            options,
            pose,
            target: pose,
            translation: Motion::default(),
            rotation: Motion::default(),
        }
    }

    /// Moves toward `target` from wherever the motion is now, without a jump.
    pub fn set_target(&mut self, target: Isometry3<f64>) {
        self.target = target;
    }

    /// Stops as soon as the limits allow: the target becomes the point the current motion
    /// comes to rest at, or stays the current target where that is nearer (a hold never
    /// carries the arm past where it was going).
    pub fn hold(&mut self) {
        let limits = &self.options.limits;
        let kp = self.options.kp_per_sec;
        let to_target = self.target.translation.vector - self.pose.translation.vector;
        let stop = self.translation.stopping_distance(&limits.translation, kp);
        let translation = if to_target.norm() <= stop {
            self.target.translation.vector
        } else {
            self.pose.translation.vector + along(&self.translation.velocity, stop)
        };
        let to_turn = rotation_vector(&(self.target.rotation * self.pose.rotation.inverse()));
        let stop_turn = self.rotation.stopping_distance(&limits.rotation, kp);
        let rotation = if to_turn.norm() <= stop_turn {
            self.target.rotation
        } else {
            UnitQuaternion::from_scaled_axis(along(&self.rotation.velocity, stop_turn))
                * self.pose.rotation
        };
        self.target = Isometry3::from_parts(Translation3::from(translation), rotation);
    }

    /// The next command, one cycle on.
    pub fn step(&mut self) -> Isometry3<f64> {
        let limits = &self.options.limits;
        let kp = self.options.kp_per_sec;
        let error = self.target.translation.vector - self.pose.translation.vector;
        let moved = self.translation.step(&error, &limits.translation, kp);
        let turn_error = rotation_vector(&(self.target.rotation * self.pose.rotation.inverse()));
        let turned = self.rotation.step(&turn_error, &limits.rotation, kp);
        self.pose = Isometry3::from_parts(
            Translation3::from(self.pose.translation.vector + moved),
            UnitQuaternion::from_scaled_axis(turned) * self.pose.rotation,
        );
        self.pose
    }

    /// The last command.
    pub fn pose(&self) -> &Isometry3<f64> {
        &self.pose
    }

    pub fn target(&self) -> &Isometry3<f64> {
        &self.target
    }

    /// Whether the command is within the given distance and angle of the target and all but
    /// standing still (below 1 mm/s and 0.01 rad/s).
    pub fn settled(&self, tolerance_m: f64, tolerance_rad: f64) -> bool {
        let (distance, angle) = crate::geometry::pose_distance(&self.pose, &self.target);
        distance <= tolerance_m
            && angle <= tolerance_rad
            && self.translation.velocity.norm() < 1e-3
            && self.rotation.velocity.norm() < 1e-2
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::franka::limits::LimitChecker;
    use crate::geometry::pose_distance;

    fn home() -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(0.307, 0.0, 0.487),
            UnitQuaternion::from_scaled_axis(Vector3::new(std::f64::consts::PI, 0.0, 0.0)),
        )
    }

    fn offset(pose: &Isometry3<f64>, t: [f64; 3], r: [f64; 3]) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(pose.translation.vector + Vector3::from(t)),
            UnitQuaternion::from_scaled_axis(Vector3::from(r)) * pose.rotation,
        )
    }

    /// Runs `cycles` commands through the robot's check; panics on the first violation.
    fn run(
        interpolator: &mut Interpolator,
        checker: &mut LimitChecker,
        cycles: usize,
    ) -> Isometry3<f64> {
        for _ in 0..cycles {
            let pose = interpolator.step();
            if let Some(v) = checker.check(&pose) {
                panic!("{v}");
            }
        }
        *interpolator.pose()
    }

    /// The FR3's limits shrunk to the interpolator's own: the law must respect what it was
    /// given, not just the robot's far larger bounds.
    fn own_limits(options: &InterpolatorOptions) -> CartesianLimits {
        let grow = |l: DerivativeLimits| DerivativeLimits {
            velocity: l.velocity + overshoot(&l),
            // Third differences of poses amplify rounding by ~1e10: allow 1e-6 of it.
            acceleration: l.acceleration * (1.0 + 1e-6),
            jerk: l.jerk * (1.0 + 1e-6),
        };
        CartesianLimits {
            translation: grow(options.limits.translation),
            rotation: grow(options.limits.rotation),
        }
    }

    #[test]
    fn the_defaults_pass_their_own_check() {
        InterpolatorOptions::default().check().unwrap();
        let mut bad = InterpolatorOptions::default();
        bad.limits.translation.jerk = 5000.0;
        assert!(matches!(
            bad.check(),
            Err(OptionsError::Limit {
                quantity: "jerk",
                ..
            })
        ));
    }

    #[test]
    fn with_no_target_the_first_command_is_the_start_and_it_holds() {
        let options = InterpolatorOptions::default();
        let mut i = Interpolator::new(options, home());
        let mut checker = LimitChecker::new(own_limits(&options), &home());
        assert_eq!(i.step(), home());
        let end = run(&mut i, &mut checker, 500);
        assert_eq!(end, home());
    }

    #[test]
    fn a_one_centimetre_step_is_spread_over_many_cycles_and_reached() {
        let options = InterpolatorOptions::default();
        let mut i = Interpolator::new(options, home());
        let mut checker = LimitChecker::new(own_limits(&options), &home());
        let target = offset(&home(), [0.01, 0.0, 0.0], [0.0; 3]);
        i.set_target(target);
        let first = i.step();
        checker.check(&first);
        assert!(pose_distance(&first, &home()).0 < 1e-5);
        // Within a millimetre in 0.3 s, within 0.05 mm and standing still by 0.6 s, and no
        // overshoot past the target along the step.
        let mut farthest: f64 = 0.0;
        for k in 1..600 {
            let p = run(&mut i, &mut checker, 1);
            farthest = farthest.max(p.translation.x - home().translation.x);
            if k == 300 {
                assert!(pose_distance(&p, &target).0 < 1e-3, "at 0.3 s: {p}");
            }
        }
        assert!(i.settled(5e-5, 1e-4), "{}", i.pose());
        assert!(farthest < 0.01 + 2e-4, "overshoot to {farthest}");
    }

    #[test]
    fn a_huge_step_and_a_half_turn_stay_within_the_limits() {
        let options = InterpolatorOptions::default();
        let mut i = Interpolator::new(options, home());
        let mut checker = LimitChecker::new(own_limits(&options), &home());
        let target = offset(&home(), [0.8, -0.5, 0.3], [0.0, 0.0, 3.0]);
        i.set_target(target);
        run(&mut i, &mut checker, 10_000);
        assert!(i.settled(1e-4, 1e-3), "{} vs {target}", i.pose());
        let report = checker.report();
        let peak_v = report.quantities[0].peak;
        assert!(
            peak_v > 0.9 * options.limits.translation.velocity,
            "{peak_v}"
        );
    }

    /// A small deterministic generator, so the property test needs no crate.
    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((self.0 >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        }
        fn vec(&mut self, scale: f64) -> [f64; 3] {
            [
                self.next() * scale,
                self.next() * scale,
                self.next() * scale,
            ]
        }
    }

    #[test]
    fn random_targets_at_random_times_never_break_the_limits() {
        // Targets from 1 mm to 2 m and up to 3 rad away, replaced every 1 to 300 cycles, with
        // holds in between: the command must stay within the interpolator's own limits (and
        // hence far within the robot's) whatever the motion was doing when a target came.
        for seed in 0..20 {
            let options = InterpolatorOptions::default();
            let mut rng = Lcg(seed);
            let mut i = Interpolator::new(options, home());
            let mut checker = LimitChecker::new(own_limits(&options), &home());
            for _ in 0..60 {
                let scale = [0.001, 0.01, 0.1, 2.0][(rng.next().abs() * 3.99) as usize];
                if rng.next() > 0.8 {
                    i.hold();
                } else {
                    let r = rng.vec(1.7);
                    i.set_target(offset(i.pose(), rng.vec(scale), r));
                }
                let cycles = 1 + (rng.next().abs() * 300.0) as usize;
                run(&mut i, &mut checker, cycles);
            }
            assert_eq!(checker.report().violating_commands, 0);
        }
    }

    #[test]
    fn hold_mid_motion_stops_smoothly_near_where_it_was() {
        let options = InterpolatorOptions::default();
        let mut i = Interpolator::new(options, home());
        let mut checker = LimitChecker::new(own_limits(&options), &home());
        i.set_target(offset(&home(), [0.5, 0.0, 0.0], [0.0, 0.0, 1.0]));
        let moving = run(&mut i, &mut checker, 1000);
        i.hold();
        let held = *i.target();
        run(&mut i, &mut checker, 3000);
        assert!(i.settled(1e-4, 1e-3));
        // At 0.3 m/s the law stops within a few centimetres.
        let (distance, _) = pose_distance(&moving, &held);
        assert!(distance < 0.05, "{distance}");
        assert!(pose_distance(i.pose(), &held).0 < 1e-4);
    }
}
