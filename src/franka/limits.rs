//! The robot's own check, run on our command stream: backward differences of the commanded
//! end-effector pose at 1 ms (velocity, acceleration, jerk; translation and rotation) against
//! Cartesian limits, counting every command that exceeds one.

use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use serde::Serialize;

/// Bounds on one motion's first three derivatives (m or rad, per s, s^2, s^3).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DerivativeLimits {
    pub velocity: f64,
    pub acceleration: f64,
    pub jerk: f64,
}

/// Bounds on the end effector's translation (m) and rotation (rad).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CartesianLimits {
    pub translation: DerivativeLimits,
    pub rotation: DerivativeLimits,
}

/// The Franka Research 3's Cartesian limits, as its controller checks them.
pub const FR3_LIMITS: CartesianLimits = CartesianLimits {
    translation: DerivativeLimits {
        velocity: 3.0,
        acceleration: 9.0,
        jerk: 4500.0,
    },
    rotation: DerivativeLimits {
        velocity: 2.5,
        acceleration: 17.0,
        jerk: 8500.0,
    },
};

/// The robot's control period: commands are differenced at this step.
pub const CYCLE_SECS: f64 = 0.001;

/// What a backward difference measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Quantity {
    TranslationVelocity,
    TranslationAcceleration,
    TranslationJerk,
    RotationVelocity,
    RotationAcceleration,
    RotationJerk,
}

impl Quantity {
    pub const ALL: [Quantity; 6] = [
        Quantity::TranslationVelocity,
        Quantity::TranslationAcceleration,
        Quantity::TranslationJerk,
        Quantity::RotationVelocity,
        Quantity::RotationAcceleration,
        Quantity::RotationJerk,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Quantity::TranslationVelocity => "translation velocity",
            Quantity::TranslationAcceleration => "translation acceleration",
            Quantity::TranslationJerk => "translation jerk",
            Quantity::RotationVelocity => "rotation velocity",
            Quantity::RotationAcceleration => "rotation acceleration",
            Quantity::RotationJerk => "rotation jerk",
        }
    }

    fn limit(self, limits: &CartesianLimits) -> f64 {
        match self {
            Quantity::TranslationVelocity => limits.translation.velocity,
            Quantity::TranslationAcceleration => limits.translation.acceleration,
            Quantity::TranslationJerk => limits.translation.jerk,
            Quantity::RotationVelocity => limits.rotation.velocity,
            Quantity::RotationAcceleration => limits.rotation.acceleration,
            Quantity::RotationJerk => limits.rotation.jerk,
        }
    }
}

/// The first command that exceeded a limit, with what it measured.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Violation {
    /// 0 for the first command checked.
    pub command_index: u64,
    pub quantity: Quantity,
    pub value: f64,
    pub limit: f64,
}

impl std::fmt::Display for Violation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "command {}: {} {:.4} exceeds the limit {}",
            self.command_index,
            self.quantity.name(),
            self.value,
            self.limit
        )
    }
}

/// The largest value seen and the violations counted for one quantity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct QuantityReport {
    pub quantity: Quantity,
    pub peak: f64,
    pub limit: f64,
    pub violations: u64,
}

/// What the checker saw over a whole command stream.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LimitReport {
    pub commands: u64,
    /// Commands that exceeded at least one limit.
    pub violating_commands: u64,
    pub first_violation: Option<Violation>,
    pub quantities: Vec<QuantityReport>,
}

/// Finite differences of one 3-vector signal: the last velocity and acceleration.
#[derive(Debug, Clone, Copy, Default)]
struct Differences {
    velocity: Vector3<f64>,
    acceleration: Vector3<f64>,
}

impl Differences {
    /// Takes the new velocity (already a difference over one cycle) and returns the norms of
    /// velocity, acceleration and jerk.
    fn push(&mut self, velocity: Vector3<f64>, dt: f64) -> [f64; 3] {
        let acceleration = (velocity - self.velocity) / dt;
        let jerk = (acceleration - self.acceleration) / dt;
        self.velocity = velocity;
        self.acceleration = acceleration;
        [velocity.norm(), acceleration.norm(), jerk.norm()]
    }
}

/// Checks each commanded pose against the one before, as the robot does.
#[derive(Debug, Clone)]
pub struct LimitChecker {
    limits: CartesianLimits,
    dt_secs: f64,
    last: Isometry3<f64>,
    translation: Differences,
    rotation: Differences,
    commands: u64,
    violating_commands: u64,
    first_violation: Option<Violation>,
    peaks: [f64; 6],
    violations: [u64; 6],
}

impl LimitChecker {
    /// A checker for a robot at rest at `start` (its last commanded pose), so the first command
    /// is differenced against standing still there.
    pub fn new(limits: CartesianLimits, start: &Isometry3<f64>) -> LimitChecker {
        LimitChecker {
            limits,
            dt_secs: CYCLE_SECS,
            last: *start,
            translation: Differences::default(),
            rotation: Differences::default(),
            commands: 0,
            violating_commands: 0,
            first_violation: None,
            peaks: [0.0; 6],
            violations: [0; 6],
        }
    }

    /// Checks the next command; returns the first limit it exceeds, if any.
    pub fn check(&mut self, pose: &Isometry3<f64>) -> Option<Violation> {
        let dt = self.dt_secs;
        let linear = (pose.translation.vector - self.last.translation.vector) / dt;
        let angular = rotation_vector(&(pose.rotation * self.last.rotation.inverse())) / dt;
        let [v, a, j] = self.translation.push(linear, dt);
        let [w, alpha, jr] = self.rotation.push(angular, dt);
        self.last = *pose;
        let index = self.commands;
        self.commands += 1;
        let mut first = None;
        for (i, (quantity, value)) in Quantity::ALL
            .into_iter()
            .zip([v, a, j, w, alpha, jr])
            .enumerate()
        {
            self.peaks[i] = self.peaks[i].max(value);
            let limit = quantity.limit(&self.limits);
            // A non-finite command is as much a violation as a fast one.
            if value.is_nan() || value > limit {
                self.violations[i] += 1;
                first.get_or_insert(Violation {
                    command_index: index,
                    quantity,
                    value,
                    limit,
                });
            }
        }
        if first.is_some() {
            self.violating_commands += 1;
            if self.first_violation.is_none() {
                self.first_violation = first;
            }
        }
        first
    }

    pub fn commands(&self) -> u64 {
        self.commands
    }

    pub fn violating_commands(&self) -> u64 {
        self.violating_commands
    }

    pub fn report(&self) -> LimitReport {
        LimitReport {
            commands: self.commands,
            violating_commands: self.violating_commands,
            first_violation: self.first_violation,
            quantities: Quantity::ALL
                .into_iter()
                .enumerate()
                .map(|(i, quantity)| QuantityReport {
                    quantity,
                    peak: self.peaks[i],
                    limit: quantity.limit(&self.limits),
                    violations: self.violations[i],
                })
                .collect(),
        }
    }
}

/// The rotation as axis times angle (radians), the shortest way round.
pub fn rotation_vector(rotation: &UnitQuaternion<f64>) -> Vector3<f64> {
    rotation.scaled_axis()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, Vector3};

    fn at(x: f64) -> Isometry3<f64> {
        Isometry3::translation(x, 0.0, 0.0)
    }

    #[test]
    fn standing_still_and_a_gentle_ramp_pass() {
        let start = at(0.3);
        let mut checker = LimitChecker::new(FR3_LIMITS, &start);
        for _ in 0..100 {
            assert_eq!(checker.check(&start), None);
        }
        // A cubic ramp in velocity: jerk 1000 m/s^3 for 3 ms, well inside every limit.
        let (mut x, mut v, mut a) = (0.3, 0.0, 0.0);
        for k in 0..200 {
            let j = if k < 3 { 1000.0 } else { 0.0 };
            a += j * CYCLE_SECS;
            v += a * CYCLE_SECS;
            x += v * CYCLE_SECS;
            assert_eq!(checker.check(&at(x)), None, "step {k}");
        }
        let report = checker.report();
        assert_eq!(report.commands, 300);
        assert_eq!(report.violating_commands, 0);
        let jerk = &report.quantities[2];
        assert!((jerk.peak - 1000.0).abs() < 1e-3, "{jerk:?}");
    }

    #[test]
    fn a_one_centimetre_jump_is_rejected_as_the_robot_would() {
        let mut checker = LimitChecker::new(FR3_LIMITS, &at(0.3));
        let v = checker.check(&at(0.31)).unwrap();
        // 1 cm in 1 ms is 10 m/s.
        assert_eq!(v.quantity, Quantity::TranslationVelocity);
        assert!((v.value - 10.0).abs() < 1e-9);
        assert_eq!(v.command_index, 0);
        let report = checker.report();
        assert_eq!(report.violating_commands, 1);
        // Velocity, acceleration and jerk all break on that one command.
        assert_eq!(
            report
                .quantities
                .iter()
                .filter(|q| q.violations > 0)
                .count(),
            3
        );
    }

    #[test]
    fn acceleration_within_velocity_limit_still_breaks_jerk() {
        // 0.5 m/s reached in one cycle: velocity fine, acceleration 500 m/s^2 is not.
        let mut checker = LimitChecker::new(FR3_LIMITS, &at(0.0));
        let v = checker.check(&at(0.0005)).unwrap();
        assert_eq!(v.quantity, Quantity::TranslationAcceleration);
    }

    #[test]
    fn rotations_are_checked_too_and_nan_counts() {
        let start = Isometry3::identity();
        let mut checker = LimitChecker::new(FR3_LIMITS, &start);
        // 0.01 rad in one cycle: 10 rad/s.
        let turned = Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, 0.01)),
        );
        assert_eq!(
            checker.check(&turned).unwrap().quantity,
            Quantity::RotationVelocity
        );
        let mut checker = LimitChecker::new(FR3_LIMITS, &start);
        assert!(checker.check(&at(f64::NAN)).is_some());
    }
}
