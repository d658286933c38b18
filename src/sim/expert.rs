//! Scripted eye-in-hand expert that pushes the puck onto the target, and random "play" motion.
//!
//! The arm state is the camera pose, parameterised as an eye position plus the roll-free
//! `yaw` / `pitch_down` of [`camera_rotation`]; the fingertip rides along at
//! `world_from_tip = world_from_camera * camera_from_tip`. Each control step moves the eye by at
//! most `step_m` and rotates by at most `max_rotation_step_rad` (yaw and pitch each get half, and
//! the geodesic angle of the composed change is bounded by their sum), then applies the push
//! dynamics to the segment the fingertip swept. Frame `i` is stamped `i / rate_hz` seconds and
//! records the pose and puck position after step `i` (frame 0 is the start state). The gripper
//! is held closed throughout, as a pusher.

use nalgebra::{Isometry3, Point3, Vector3};

use super::SimError;
use super::dynamics::{self, TIP_IN_CAMERA_M, TIP_RADIUS_M};
use super::scene::{Scene, camera_pose, camera_rotation};
use crate::rng::{SplitMix64, det_atan2};

/// Settings of the scripted expert and of play motion.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ExpertOptions {
    /// Control / frame rate (Hz).
    pub rate_hz: f64,
    /// Largest camera translation per control step (m).
    pub step_m: f64,
    /// Camera height above the table while travelling to the pre-push pose (m).
    pub camera_height_m: f64,
    /// Control steps after which the demo stops even without success.
    pub max_steps: usize,
    /// Nominal dip of the optical axis below the horizontal (rad); about 52 degrees, so the
    /// camera looks ahead over the fingertip at the puck and toward the target.
    pub pitch_down_rad: f64,
    /// Largest camera rotation per control step (rad).
    pub max_rotation_step_rad: f64,
    /// How the episode's first camera pose is drawn. Left out of the recorded options when
    /// it is the default, so logs recorded before it existed stay byte-identical.
    #[serde(default, skip_serializing_if = "StartSpread::is_anywhere")]
    pub start: StartSpread,
    /// How a teleoperator's imperfection enters the demonstration; None executes the script
    /// exactly. Left out of the recorded options when None, as `start` is.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub teleop: Option<Teleop>,
}

/// A teleoperator's imperfection (schemas/sim.md, "Demonstrations"): each demo runs at its
/// own speed, its moves land off the commanded pose, and its aim carries slowly varying
/// sideways and heading errors that it corrects as they fade (an Ornstein-Uhlenbeck process
/// around the scripted aim, so the expert's closed loop on the true state pulls it back).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Teleop {
    /// Standard deviation per world axis of each move's landing error (m), as evaluation's.
    pub noise_m: f64,
    /// Standard deviation of the sideways aim error, across the push line (m).
    pub lateral_m: f64,
    /// Standard deviation of the heading aim error (rad).
    pub heading_rad: f64,
    /// Steps over which an aim error fades to 1/e of itself.
    pub correlation_steps: f64,
    /// Range of the demo's speed, as a factor on `step_m` and `max_rotation_step_rad`.
    pub speed: [f64; 2],
}

/// The teleoperator of the experiment's demonstrations, fixed before any result was seen:
/// 2 mm landing error (evaluation's `robot::EXECUTION_NOISE_M`), 6 mm and 0.06 rad aim errors
/// fading over 8 steps, speed 60-100% of the script's.
pub const TELEOP: Teleop = Teleop {
    noise_m: 0.002,
    lateral_m: 0.006,
    heading_rad: 0.06,
    correlation_steps: 8.0,
    speed: [0.6, 1.0],
};

/// RNG stream of the teleoperator's draws, apart from the start's (10).
const TELEOP_STREAM: u64 = 40;

/// The teleoperator's state through one demo.
struct Operator {
    teleop: Teleop,
    rng: SplitMix64,
    lateral_m: f64,
    heading_rad: f64,
}

impl Operator {
    /// The demo's operator and its options at the demo's speed.
    fn new(teleop: Teleop, seed: u64, options: &ExpertOptions) -> (Operator, ExpertOptions) {
        let mut rng = SplitMix64::derive(seed, TELEOP_STREAM);
        let speed = rng.uniform(teleop.speed[0], teleop.speed[1]);
        let paced = ExpertOptions {
            step_m: options.step_m * speed,
            max_rotation_step_rad: options.max_rotation_step_rad * speed,
            ..options.clone()
        };
        let mut operator = Operator {
            teleop,
            rng,
            lateral_m: 0.0,
            heading_rad: 0.0,
        };
        // Start from the errors' stationary spread, not from a perfect aim.
        operator.lateral_m = operator.rng.normal() * teleop.lateral_m;
        operator.heading_rad = operator.rng.normal() * teleop.heading_rad;
        (operator, paced)
    }

    /// The demo's operator where the options have one, and the options at its speed.
    fn for_demo(options: &ExpertOptions, seed: u64) -> (Option<Operator>, ExpertOptions) {
        match options.teleop {
            Some(t) => {
                let (operator, paced) = Operator::new(t, seed, options);
                (Some(operator), paced)
            }
            None => (None, options.clone()),
        }
    }

    /// The aim `operator` holds for the scripted one (the script's own without an operator).
    fn aim_of(operator: Option<&Operator>, yaw: f64, eye: Point3<f64>) -> (f64, Point3<f64>) {
        match operator {
            Some(o) => o.aim(yaw, eye),
            None => (yaw, eye),
        }
    }

    /// The step from `arm` to `next` as made: landed by the operator, if any. A noisy landing
    /// rarely reaches a goal exactly, so a phase whose goal lay within half a step counts as
    /// reached, or the operator would never leave it.
    fn landed(
        operator: Option<&mut Operator>,
        arm: &Arm,
        next: Arm,
        reached: bool,
        options: &ExpertOptions,
    ) -> (Arm, bool) {
        match operator {
            Some(o) => {
                let close = reached || (next.eye - arm.eye).norm() < 0.5 * options.step_m;
                (o.land(next), close)
            }
            None => (next, reached),
        }
    }

    /// One step of the aim errors: each decays by 1/correlation_steps toward 0 and takes a
    /// fresh draw that keeps its stationary standard deviation.
    fn advance(&mut self) {
        let decay = (1.0 - 1.0 / self.teleop.correlation_steps.max(1.0)).max(0.0);
        let fresh = (1.0 - decay * decay).sqrt();
        self.lateral_m = decay * self.lateral_m + fresh * self.teleop.lateral_m * self.rng.normal();
        self.heading_rad =
            decay * self.heading_rad + fresh * self.teleop.heading_rad * self.rng.normal();
    }

    /// The aim as the operator holds it: `yaw` turned by the heading error and `eye` moved
    /// sideways (across heading `yaw`) by the lateral error.
    fn aim(&self, yaw: f64, eye: Point3<f64>) -> (f64, Point3<f64>) {
        let left = Vector3::new(-yaw.sin(), yaw.cos(), 0.0);
        (yaw + self.heading_rad, eye + left * self.lateral_m)
    }

    /// Where a move lands: off the commanded eye by the landing error, the fingertip kept on
    /// or above the table (as the evaluation's robot does).
    fn land(&mut self, arm: Arm) -> Arm {
        let n = self.teleop.noise_m;
        let noise = Vector3::new(self.rng.normal(), self.rng.normal(), self.rng.normal()) * n;
        let mut landed = Arm {
            eye: arm.eye + noise,
            ..arm
        };
        let tip_low = landed.tip().z - TIP_RADIUS_M;
        if tip_low < 0.0 {
            landed.eye.z -= tip_low;
        }
        landed
    }
}

/// How an episode's first camera pose is drawn from its seed.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum StartSpread {
    /// Anywhere over the central 0.5 m square near travel height, any heading: most starts
    /// see only table texture, and the expert's approach finds the puck from its true position.
    #[default]
    Anywhere,
    /// Near the hover pose above the pre-push point (behind the puck on the puck-to-target
    /// line, at travel height, facing the target), each offset drawn uniformly within
    /// `scale` times [`OBSERVABLE_START_OFFSETS`], and redrawn until the puck and the target
    /// both lie inside the image's centre square (what a policy sees after its square crop).
    Observable { scale: f64 },
}

impl StartSpread {
    pub fn is_anywhere(&self) -> bool {
        *self == StartSpread::Anywhere
    }
}

/// Half-ranges of the observable start's offsets at scale 1: back along the push line and
/// sideways (m), height (m), heading and pitch (rad).
pub const OBSERVABLE_START_OFFSETS: ObservableOffsets = ObservableOffsets {
    back_m: 0.03,
    side_m: 0.03,
    height_m: 0.02,
    yaw_rad: 0.08,
    pitch_rad: 0.05,
};

/// See [`OBSERVABLE_START_OFFSETS`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObservableOffsets {
    pub back_m: f64,
    pub side_m: f64,
    pub height_m: f64,
    pub yaw_rad: f64,
    pub pitch_rad: f64,
}

/// Margin (in pixels of a 320x240 image) that the puck and target centres keep from the
/// edges of the centre square for an observable start.
const OBSERVABLE_MARGIN_PX: f64 = 12.0;
/// Draws of an observable start before falling back to the nominal hover pose.
const OBSERVABLE_TRIES: usize = 200;

impl Default for ExpertOptions {
    fn default() -> Self {
        Self {
            rate_hz: 10.0,
            step_m: 0.01,
            camera_height_m: 0.25,
            max_steps: 300,
            pitch_down_rad: 0.9,
            max_rotation_step_rad: 0.05,
            start: StartSpread::Anywhere,
            teleop: None,
        }
    }
}

/// Random start pitch is the nominal pitch plus up to this much (rad).
const START_PITCH_JITTER_RAD: f64 = 0.15;
/// Pitch range of play waypoints (rad).
const PLAY_PITCH_RANGE_RAD: (f64, f64) = (0.75, 1.15);
/// Gap between the fingertip sphere and the puck at the pre-push pose (m).
const PRE_PUSH_GAP_M: f64 = 0.02;

impl ExpertOptions {
    /// Checks the fields are finite and in the ranges the expert's geometry assumes.
    pub fn validate(&self) -> Result<(), SimError> {
        let check = |name, value: f64, ok: bool, requirement| {
            if ok && value.is_finite() {
                Ok(())
            } else {
                Err(SimError::InvalidOption {
                    name,
                    value,
                    requirement,
                })
            }
        };
        check("rate_hz", self.rate_hz, self.rate_hz > 0.0, "must be > 0")?;
        check("step_m", self.step_m, self.step_m > 0.0, "must be > 0")?;
        check(
            "max_rotation_step_rad",
            self.max_rotation_step_rad,
            self.max_rotation_step_rad > 0.0,
            "must be > 0",
        )?;
        check(
            "pitch_down_rad",
            self.pitch_down_rad,
            (0.5..=1.3).contains(&self.pitch_down_rad),
            "must be in [0.5, 1.3] so the camera looks down past the fingertip",
        )?;
        // At travel height the fingertip (about 0.125 m below the camera at most) must clear
        // the puck top with margin, or travelling would sweep the puck.
        if let StartSpread::Observable { scale } = self.start {
            check(
                "start.scale",
                scale,
                (0.0..=4.0).contains(&scale),
                "must be in [0, 4] (4 times the demos' offsets keeps the camera above the puck)",
            )?;
        }
        check(
            "camera_height_m",
            self.camera_height_m,
            (0.18..=1.0).contains(&self.camera_height_m),
            "must be in [0.18, 1.0] m so the fingertip clears the puck while travelling",
        )?;
        Ok(())
    }
}

/// One recorded control step.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoFrame {
    pub stamp_nanos: u64,
    pub world_from_camera: Isometry3<f64>,
    /// Puck centre after this step (m).
    pub puck_xy: [f64; 2],
    pub gripper_closed: bool,
}

/// A recorded episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Demo {
    pub frames: Vec<DemoFrame>,
    /// Whether the puck ended within the success radius of the target.
    pub success: bool,
}

/// Camera state: eye position and roll-free orientation.
#[derive(Debug, Clone, Copy)]
struct Arm {
    eye: Point3<f64>,
    yaw: f64,
    pitch: f64,
}

/// Fingertip offset from the eye in world coordinates for an orientation.
fn tip_offset(yaw: f64, pitch: f64) -> Vector3<f64> {
    let [x, y, z] = TIP_IN_CAMERA_M;
    camera_rotation(yaw, pitch) * Vector3::new(x, y, z)
}

impl Arm {
    fn pose(&self) -> Isometry3<f64> {
        camera_pose(&self.eye, self.yaw, self.pitch)
    }

    fn tip(&self) -> Point3<f64> {
        self.eye + tip_offset(self.yaw, self.pitch)
    }

    /// One rate-limited step toward orientation (`yaw_goal`, `pitch_goal`) and the eye position
    /// `eye_goal(yaw, pitch)` computes for the orientation actually reached this step (so a
    /// fingertip goal stays consistent while the camera is still turning). Returns the new arm
    /// and whether both goals were reached exactly.
    fn toward(
        &self,
        yaw_goal: f64,
        pitch_goal: f64,
        eye_goal: impl Fn(f64, f64) -> Point3<f64>,
        options: &ExpertOptions,
    ) -> (Arm, bool) {
        let half = 0.5 * options.max_rotation_step_rad;
        let dyaw = wrap_angle(yaw_goal - self.yaw);
        let dpitch = pitch_goal - self.pitch;
        let (yaw, yaw_done) = if dyaw.abs() <= half {
            (yaw_goal, true)
        } else {
            (self.yaw + half * dyaw.signum(), false)
        };
        let (pitch, pitch_done) = if dpitch.abs() <= half {
            (pitch_goal, true)
        } else {
            (self.pitch + half * dpitch.signum(), false)
        };
        let goal = eye_goal(yaw, pitch);
        let delta = goal - self.eye;
        let dist = delta.norm();
        let (eye, eye_done) = if dist <= options.step_m {
            (goal, true)
        } else {
            (self.eye + delta * (options.step_m / dist), false)
        };
        (Arm { eye, yaw, pitch }, yaw_done && pitch_done && eye_done)
    }
}

/// Wraps an angle to [-pi, pi).
fn wrap_angle(a: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    (a + PI).rem_euclid(TAU) - PI
}

fn stamp_nanos(index: usize, rate_hz: f64) -> u64 {
    (index as f64 * 1e9 / rate_hz).round() as u64
}

fn record(index: usize, arm: &Arm, world: &Scene, options: &ExpertOptions) -> DemoFrame {
    DemoFrame {
        stamp_nanos: stamp_nanos(index, options.rate_hz),
        world_from_camera: arm.pose(),
        puck_xy: world.puck.center_xy,
        gripper_closed: true,
    }
}

/// The episode's first arm state, as `options.start` says.
fn start_arm(rng: &mut SplitMix64, world: &Scene, options: &ExpertOptions) -> Arm {
    match options.start {
        StartSpread::Anywhere => random_start(rng, options),
        StartSpread::Observable { scale } => observable_start(rng, world, options, scale),
    }
}

/// The first camera pose of an episode of `scene` drawn from `seed`, as `options.start`
/// says: the same pose `push_demo` starts from.
pub fn start_pose(
    scene: &Scene,
    options: &ExpertOptions,
    seed: u64,
) -> Result<Isometry3<f64>, SimError> {
    options.validate()?;
    let mut rng = SplitMix64::derive(seed, 10);
    Ok(start_arm(&mut rng, scene, options).pose())
}

/// Whether a world point projects inside the centre square of the 320x240 image with the
/// margin, in front of the camera.
fn in_centre_square(pose: &Isometry3<f64>, point: Point3<f64>) -> bool {
    let k = crate::frame::Intrinsics::default_320x240();
    let side = f64::from(k.width.min(k.height));
    let x0 = (f64::from(k.width) - side) / 2.0;
    let y0 = (f64::from(k.height) - side) / 2.0;
    let m = OBSERVABLE_MARGIN_PX;
    k.project(&(pose.inverse() * point)).is_some_and(|[u, v]| {
        u >= x0 + m && u <= x0 + side - m && v >= y0 + m && v <= y0 + side - m
    })
}

/// See [`StartSpread::Observable`]. Falls back to the nominal hover pose (which sees both)
/// if no draw does, so the function is total.
fn observable_start(
    rng: &mut SplitMix64,
    world: &Scene,
    options: &ExpertOptions,
    scale: f64,
) -> Arm {
    let Some(p) = plan(world, options) else {
        // Puck on the target: any pose will do, the episode is already a success.
        return random_start(rng, options);
    };
    let nominal = Arm {
        eye: p.eye_hover,
        yaw: p.yaw,
        pitch: options.pitch_down_rad,
    };
    let o = OBSERVABLE_START_OFFSETS;
    let (forward, left) = (
        Vector3::new(p.yaw.cos(), p.yaw.sin(), 0.0),
        Vector3::new(-p.yaw.sin(), p.yaw.cos(), 0.0),
    );
    let c = world.puck.center_xy;
    let puck = Point3::new(c[0], c[1], world.puck.height);
    let target = Point3::new(world.target_xy[0], world.target_xy[1], 0.0);
    for _ in 0..OBSERVABLE_TRIES {
        let back = rng.uniform(-o.back_m, o.back_m) * scale;
        let side = rng.uniform(-o.side_m, o.side_m) * scale;
        let up = rng.uniform(-o.height_m, o.height_m) * scale;
        let yaw = p.yaw + rng.uniform(-o.yaw_rad, o.yaw_rad) * scale;
        let pitch = options.pitch_down_rad + rng.uniform(-o.pitch_rad, o.pitch_rad) * scale;
        let eye = nominal.eye - forward * back + left * side + Vector3::new(0.0, 0.0, up);
        let arm = Arm { eye, yaw, pitch };
        let pose = arm.pose();
        if in_centre_square(&pose, puck) && in_centre_square(&pose, target) {
            return arm;
        }
    }
    nominal
}

/// Random start: anywhere over the 0.5 m central square near travel height, any heading.
fn random_start(rng: &mut SplitMix64, options: &ExpertOptions) -> Arm {
    let x = rng.uniform(-0.25, 0.25);
    let y = rng.uniform(-0.25, 0.25);
    let z = options.camera_height_m + rng.uniform(-0.03, 0.03);
    let yaw = rng.uniform(-std::f64::consts::PI, std::f64::consts::PI);
    let pitch =
        options.pitch_down_rad + rng.uniform(-START_PITCH_JITTER_RAD, START_PITCH_JITTER_RAD);
    Arm {
        eye: Point3::new(x, y, z),
        yaw,
        pitch,
    }
}

/// Unit vector from the puck to the target and the distance; `None` when they coincide.
fn push_direction(world: &Scene) -> Option<[f64; 2]> {
    let dx = world.target_xy[0] - world.puck.center_xy[0];
    let dy = world.target_xy[1] - world.puck.center_xy[1];
    let d = (dx * dx + dy * dy).sqrt();
    (d > 1e-9).then(|| [dx / d, dy / d])
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    /// Rise vertically to travel height (after a failed push).
    Lift,
    /// Travel at height to above the pre-push pose while turning to the push heading.
    Approach,
    /// Descend vertically until the fingertip is at puck mid-height behind the puck.
    Descend,
    /// Push along the puck-to-target line.
    Push,
}

/// The pre-push geometry for the current puck position.
struct Plan {
    yaw: f64,
    eye_pre: Point3<f64>,
    eye_hover: Point3<f64>,
}

fn plan(world: &Scene, options: &ExpertOptions) -> Option<Plan> {
    let u = push_direction(world)?;
    let yaw = det_atan2(u[1], u[0]);
    let standoff = world.puck.radius + TIP_RADIUS_M + PRE_PUSH_GAP_M;
    let c = world.puck.center_xy;
    let tip_pre = Point3::new(
        c[0] - standoff * u[0],
        c[1] - standoff * u[1],
        0.5 * world.puck.height,
    );
    let eye_pre = tip_pre - tip_offset(yaw, options.pitch_down_rad);
    let mut eye_hover = eye_pre;
    eye_hover.z = options.camera_height_m.max(eye_pre.z);
    Some(Plan {
        yaw,
        eye_pre,
        eye_hover,
    })
}

/// Scripted push: travel above the point behind the puck on the target-puck line, descend so
/// the fingertip is at puck mid-height, push toward the target (closed loop on the true puck
/// position) until success or `max_steps`. If the fingertip slips off the puck's centre line it
/// lifts and re-plans. The start pose is drawn from `seed`; `scene` is not modified.
pub fn push_demo(scene: &Scene, options: &ExpertOptions, seed: u64) -> Result<Demo, SimError> {
    options.validate()?;
    let mut world = scene.clone();
    let mut rng = SplitMix64::derive(seed, 10);
    let mut arm = start_arm(&mut rng, &world, options);
    // With a teleoperator the demo runs at its own speed; the start is drawn as without one.
    let (mut operator, paced) = Operator::for_demo(options, seed);
    let options = &paced;
    let mut frames = vec![record(0, &arm, &world, options)];
    let mut phase = Phase::Approach;
    let mut current = plan(&world, options);
    let lateral_limit = 0.5 * world.puck.radius;
    let push_z = 0.5 * world.puck.height;

    for index in 1..=options.max_steps {
        if dynamics::success(&world) {
            break;
        }
        let Some(p) = current.as_ref() else {
            // Puck exactly on the target centre is a success, handled above.
            break;
        };
        let tip_before = arm.tip();
        let pitch0 = options.pitch_down_rad;
        if let Some(o) = operator.as_mut() {
            o.advance();
        }
        // The scripted aim (heading, eye goal), as the operator holds it.
        let aim = |yaw: f64, eye: Point3<f64>| Operator::aim_of(operator.as_ref(), yaw, eye);
        let (next, reached) = match phase {
            Phase::Lift => {
                let mut goal = arm.eye;
                goal.z = options.camera_height_m;
                arm.toward(arm.yaw, arm.pitch, |_, _| goal, options)
            }
            Phase::Approach => {
                let (yaw, eye) = aim(p.yaw, p.eye_hover);
                arm.toward(yaw, pitch0, |_, _| eye, options)
            }
            Phase::Descend => {
                let (yaw, eye) = aim(p.yaw, p.eye_pre);
                arm.toward(yaw, pitch0, |_, _| eye, options)
            }
            Phase::Push => {
                let u = push_direction(&world).unwrap_or([p.yaw.cos(), p.yaw.sin()]);
                let c = world.puck.center_xy;
                let rel = [tip_before.x - c[0], tip_before.y - c[1]];
                let along = rel[0] * u[0] + rel[1] * u[1];
                // Aim one step further along the centre line than the fingertip is now: moves
                // forward and pulls any lateral offset back onto the line.
                let s = along + options.step_m;
                let (yaw, tip_goal) = aim(
                    det_atan2(u[1], u[0]),
                    Point3::new(c[0] + s * u[0], c[1] + s * u[1], push_z),
                );
                arm.toward(
                    yaw,
                    pitch0,
                    |yaw, pitch| tip_goal - tip_offset(yaw, pitch),
                    options,
                )
            }
        };
        let (next, reached) = Operator::landed(operator.as_mut(), &arm, next, reached, options);
        arm = next;
        dynamics::step(&mut world, tip_before, arm.tip());
        frames.push(record(index, &arm, &world, options));

        phase = match phase {
            Phase::Lift if reached => {
                current = plan(&world, options);
                Phase::Approach
            }
            Phase::Approach if reached => Phase::Descend,
            Phase::Descend if reached => Phase::Push,
            Phase::Push => {
                // Re-plan when the tip is no longer behind the puck's centre line.
                let tip = arm.tip();
                let c = world.puck.center_xy;
                let rel = [tip.x - c[0], tip.y - c[1]];
                match push_direction(&world) {
                    Some(u) => {
                        let along = rel[0] * u[0] + rel[1] * u[1];
                        let lateral = (rel[0] * u[1] - rel[1] * u[0]).abs();
                        if lateral > lateral_limit || along > 0.0 {
                            Phase::Lift
                        } else {
                            Phase::Push
                        }
                    }
                    None => Phase::Push,
                }
            }
            other => other,
        };
    }
    Ok(Demo {
        success: dynamics::success(&world),
        frames,
    })
}

/// Play data: `steps` control steps of rate-limited motion between random waypoints around the
/// puck (fingertip within 0.15 m of it, 0.01 to 0.10 m above the table, camera turned roughly
/// toward the puck), with the push dynamics applied, so some episodes bump the puck. The
/// fingertip is kept above the table by raising the eye when a rotation would lower it, which
/// can add up to about 3 mm to that step's translation.
pub fn play_demo(
    scene: &Scene,
    options: &ExpertOptions,
    seed: u64,
    steps: usize,
) -> Result<Demo, SimError> {
    options.validate()?;
    let mut world = scene.clone();
    let mut rng = SplitMix64::derive(seed, 20);
    let mut arm = start_arm(&mut rng, &world, options);
    let mut frames = vec![record(0, &arm, &world, options)];
    let mut waypoint = play_waypoint(&mut rng, &world);
    for index in 1..=steps {
        let tip_before = arm.tip();
        let (yaw_g, pitch_g, tip_g) = waypoint;
        let (mut next, reached) = arm.toward(
            yaw_g,
            pitch_g,
            |yaw, pitch| tip_g - tip_offset(yaw, pitch),
            options,
        );
        let tip_z = next.tip().z;
        if tip_z < TIP_RADIUS_M {
            next.eye.z += TIP_RADIUS_M - tip_z;
        }
        arm = next;
        dynamics::step(&mut world, tip_before, arm.tip());
        frames.push(record(index, &arm, &world, options));
        if reached {
            waypoint = play_waypoint(&mut rng, &world);
        }
    }
    Ok(Demo {
        success: dynamics::success(&world),
        frames,
    })
}

/// (yaw, pitch, fingertip position) of the next play waypoint.
fn play_waypoint(rng: &mut SplitMix64, world: &Scene) -> (f64, f64, Point3<f64>) {
    use std::f64::consts::PI;
    let theta = rng.uniform(-PI, PI);
    let radius = rng.uniform(0.0, 0.15);
    let z = rng.uniform(TIP_RADIUS_M, 0.10);
    let c = world.puck.center_xy;
    let tip = Point3::new(c[0] + radius * theta.cos(), c[1] + radius * theta.sin(), z);
    // The tip is ahead of the camera, so facing back across the tip (theta + pi) looks at the
    // puck.
    let yaw = wrap_angle(theta + PI + rng.uniform(-0.5, 0.5));
    let pitch = rng.uniform(PLAY_PITCH_RANGE_RAD.0, PLAY_PITCH_RANGE_RAD.1);
    (yaw, pitch, tip)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::render::render;
    use crate::sim::scene::Intrinsics;

    #[test]
    fn a_teleoperated_demo_is_reproducible_starts_where_the_script_does_and_mostly_succeeds() {
        let exact = ExpertOptions {
            start: StartSpread::Observable { scale: 1.0 },
            ..ExpertOptions::default()
        };
        let teleop = ExpertOptions {
            teleop: Some(TELEOP),
            ..exact.clone()
        };
        let mut successes = 0;
        for seed in 1..=12 {
            let scene = Scene::new_push(seed);
            let a = push_demo(&scene, &teleop, seed).unwrap();
            assert_eq!(a, push_demo(&scene, &teleop, seed).unwrap(), "seed {seed}");
            let b = push_demo(&scene, &exact, seed).unwrap();
            assert_eq!(a.frames[0], b.frames[0], "the start is the script's");
            assert_ne!(
                a.frames, b.frames,
                "seed {seed}: the operator changes the path"
            );
            // No step is longer than the script's step plus the landing error's tail.
            for w in a.frames.windows(2) {
                let d = (w[1].world_from_camera.translation.vector
                    - w[0].world_from_camera.translation.vector)
                    .norm();
                assert!(d < exact.step_m + 8.0 * TELEOP.noise_m, "seed {seed}: {d}");
            }
            successes += usize::from(a.success);
        }
        assert!(
            successes >= 9,
            "{successes} of 12 teleoperated demos succeeded"
        );
    }

    fn rotation_angle(a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
        a.rotation.angle_to(&b.rotation)
    }

    fn check_smooth(demo: &Demo, options: &ExpertOptions, extra_translation: f64) {
        for w in demo.frames.windows(2) {
            let dt = (w[1].world_from_camera.translation.vector
                - w[0].world_from_camera.translation.vector)
                .norm();
            assert!(
                dt <= options.step_m + extra_translation + 1e-12,
                "step {dt}"
            );
            let dr = rotation_angle(&w[0].world_from_camera, &w[1].world_from_camera);
            assert!(dr <= options.max_rotation_step_rad + 1e-9, "rotation {dr}");
            assert_eq!(
                w[1].stamp_nanos - w[0].stamp_nanos,
                (1e9 / options.rate_hz) as u64
            );
        }
    }

    #[test]
    fn expert_succeeds_smoothly_on_many_seeds() {
        let options = ExpertOptions::default();
        let mut successes = 0;
        let mut max_len = 0;
        let n = 40;
        for seed in 0..n {
            let scene = Scene::new_push(seed);
            let demo = push_demo(&scene, &options, seed + 1000).expect("valid options");
            check_smooth(&demo, &options, 0.0);
            let last = demo.frames.last().expect("frame 0 always present");
            let d = ((last.puck_xy[0] - scene.target_xy[0]).powi(2)
                + (last.puck_xy[1] - scene.target_xy[1]).powi(2))
            .sqrt();
            assert_eq!(demo.success, d < dynamics::SUCCESS_RADIUS_M);
            successes += demo.success as usize;
            max_len = max_len.max(demo.frames.len());
            // The fingertip never goes below the table.
            for f in &demo.frames {
                assert!(dynamics::world_from_tip(&f.world_from_camera).z >= TIP_RADIUS_M - 1e-9);
            }
        }
        println!("expert success {successes}/{n}, longest demo {max_len} frames");
        assert_eq!(successes, n as usize);
    }

    #[test]
    fn puck_and_tip_area_visible_during_push() {
        let k = Intrinsics::default();
        let scene = Scene::new_push(3);
        let demo = push_demo(&scene, &ExpertOptions::default(), 7).expect("valid");
        let last = demo.frames.last().expect("non-empty");
        let p_cam = last.world_from_camera.inverse()
            * Point3::new(last.puck_xy[0], last.puck_xy[1], scene.puck.height);
        let [u, v] = k.project(&p_cam).expect("in front");
        assert!(
            (0.0..320.0).contains(&u) && (0.0..240.0).contains(&v),
            "({u}, {v})"
        );
        // And the renderer draws the puck there.
        let mut end = scene.clone();
        end.puck.center_xy = last.puck_xy;
        let img = render(&end, &last.world_from_camera, &k);
        let o = ((v as usize) * 320 + u as usize) * 3;
        assert_eq!([img[o], img[o + 1], img[o + 2]], end.puck.colour);
    }

    #[test]
    fn demos_are_deterministic_and_seed_dependent() {
        let options = ExpertOptions::default();
        let scene = Scene::new_push(21);
        let a = push_demo(&scene, &options, 5).expect("valid");
        let b = push_demo(&scene, &options, 5).expect("valid");
        let c = push_demo(&scene, &options, 6).expect("valid");
        assert_eq!(a, b);
        assert_ne!(a.frames[0], c.frames[0]);
        let pa = play_demo(&scene, &options, 5, 100).expect("valid");
        let pb = play_demo(&scene, &options, 5, 100).expect("valid");
        let pc = play_demo(&scene, &options, 6, 100).expect("valid");
        assert_eq!(pa, pb);
        assert_ne!(pa, pc);
        assert_eq!(pa.frames.len(), 101);
    }

    #[test]
    fn play_is_smooth_and_interacts() {
        let options = ExpertOptions::default();
        let mut moved = 0;
        for seed in 0..10 {
            let scene = Scene::new_push(seed);
            let demo = play_demo(&scene, &options, seed, 200).expect("valid");
            check_smooth(&demo, &options, 0.004);
            for f in &demo.frames {
                assert!(dynamics::world_from_tip(&f.world_from_camera).z >= TIP_RADIUS_M - 1e-9);
            }
            let last = demo.frames.last().expect("non-empty");
            moved += (last.puck_xy != scene.puck.center_xy) as usize;
        }
        println!("play: puck moved in {moved}/10 episodes");
        assert!(moved > 0);
    }

    #[test]
    fn invalid_options_are_reported() {
        let scene = Scene::new_push(0);
        let bad = ExpertOptions {
            step_m: 0.0,
            ..ExpertOptions::default()
        };
        assert!(matches!(
            push_demo(&scene, &bad, 0),
            Err(SimError::InvalidOption { name: "step_m", .. })
        ));
        let bad = ExpertOptions {
            camera_height_m: 0.1,
            ..ExpertOptions::default()
        };
        assert!(matches!(
            play_demo(&scene, &bad, 0, 3),
            Err(SimError::InvalidOption {
                name: "camera_height_m",
                ..
            })
        ));
    }

    #[test]
    fn wrap_angle_range() {
        use std::f64::consts::{PI, TAU};
        for &a in &[0.0, PI, -PI, 3.0 * PI, -7.5, 100.0] {
            let w = wrap_angle(a);
            assert!((-PI..PI).contains(&w));
            // Same angle: the difference is a whole number of turns.
            let turns = (a - w) / TAU;
            assert!((turns - turns.round()).abs() < 1e-9);
        }
    }
}
