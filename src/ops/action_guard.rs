//! `action-guard`: the last node before the robot. Keeps every action inside its bounds (step
//! length, rotation, workspace box), turns anything it cannot trust into a hold (non-finite
//! numbers, a late frame, a missing pose), and sends holds on its own when actions stop coming.
//! The same node runs offline and online, so a log replayed offline gives the actions the robot
//! got live; only the clock-based checks (deadline, watchdog) are online-only.
//! Conventions: schemas/live.md.

use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Point3, Vector3};
use schemars::JsonSchema;
use serde::Deserialize;

use crate::clock::wall_clock_nanos;
use crate::frame::{Action, Frame, FrameKind, FrameOrigin, HoldReason, Limited};
use crate::operator::{
    BoxError, Built, Mode, NodeContext, Operator, OperatorKind, ParamProblem, PortSpec, UnknownPort,
};
use crate::transport::Emitter;

pub struct ActionGuard;

/// Parameters of `action-guard`.
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ActionGuardConfig {
    /// Longest step of the camera centre (m); a longer step is shortened along its direction.
    #[serde(default = "default_max_step")]
    pub max_step_m: f64,
    /// Scale every step to this length (m), for policies that output a direction (labels in
    /// `unit` translation units). Unset: the policy's translation is metric.
    #[serde(default)]
    pub step_m: Option<f64>,
    /// Largest rotation per step (radians) for 6-DoF policies.
    #[serde(default = "default_max_rotation")]
    pub max_rotation_rad: f64,
    /// Workspace box for the camera centre, world frame (m): the low corner. Needs `poses`.
    #[serde(default)]
    pub workspace_min: Option<[f64; 3]>,
    /// Workspace box: the high corner.
    #[serde(default)]
    pub workspace_max: Option<[f64; 3]>,
    /// Online only: an action whose frame was captured longer ago than this holds instead
    /// (late-frame); with no action for this long the guard sends a hold (missing-frame), and
    /// again every `deadline_ms` while the silence lasts. The hold names the newest frame whose
    /// pose came but whose action did not (so a robot waiting for that frame's answer gets
    /// one), else the frame of the last action sent.
    #[serde(default = "default_deadline")]
    pub deadline_ms: f64,
}

fn default_max_step() -> f64 {
    0.02
}
fn default_max_rotation() -> f64 {
    0.1
}
fn default_deadline() -> f64 {
    100.0
}

const ACTIONS: usize = 0;
const HOLDS: usize = 1;
const POSES: usize = 2;

/// The bounds every action leaves the guard within.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bounds {
    pub max_step_m: f64,
    pub step_m: Option<f64>,
    pub max_rotation_rad: f64,
    /// (low corner, high corner), world frame.
    pub workspace: Option<([f64; 3], [f64; 3])>,
}

impl Bounds {
    pub fn of(config: &ActionGuardConfig) -> Bounds {
        Bounds {
            max_step_m: config.max_step_m,
            step_m: config.step_m,
            max_rotation_rad: config.max_rotation_rad,
            workspace: config.workspace_min.zip(config.workspace_max),
        }
    }
}

fn shorten(v: Vector3<f64>, max: f64) -> (Vector3<f64>, bool) {
    let n = v.norm();
    if n > max {
        (v * (max / n), true)
    } else {
        (v, false)
    }
}

/// The action that leaves the guard for `action`, given the camera pose of its frame where
/// known. Pure, so the bounds can be tested against any input.
///
/// Guarantees: any non-finite number gives a hold; a hold never moves; the step is at most
/// `max_step_m` and the rotation at most `max_rotation_rad`; the gripper lies in [0, 1]; with a
/// workspace, the target is inside the box whenever the camera is, and a camera outside the box
/// only moves toward it; a workspace with no pose gives a hold (missing-pose).
pub fn limit(
    action: &Action,
    world_from_camera: Option<&Isometry3<f64>>,
    bounds: &Bounds,
) -> Action {
    if let Some(reason) = action.hold {
        return Action::hold(action.origin.clone(), reason);
    }
    let finite = action
        .translation
        .iter()
        .chain(action.rotation.iter().flatten())
        .chain(action.gripper.iter())
        .all(|v| v.is_finite());
    if !finite {
        return Action::hold(action.origin.clone(), HoldReason::NonFiniteOutput);
    }
    let mut limited = Limited::default();
    let mut step = Vector3::from(action.translation);
    if let Some(length) = bounds.step_m {
        // A direction too short to normalise is no direction: stay.
        step = if step.norm() > 1e-9 {
            step.normalize() * length
        } else {
            Vector3::zeros()
        };
    }
    let (s, clipped) = shorten(step, bounds.max_step_m);
    step = s;
    limited.step_clipped = clipped;
    let rotation = action.rotation.map(|r| {
        let (r, clipped) = shorten(Vector3::from(r), bounds.max_rotation_rad);
        limited.step_clipped |= clipped;
        [r.x, r.y, r.z]
    });
    let gripper = action.gripper.map(|g| g.clamp(0.0, 1.0));
    let mut target = None;
    match (world_from_camera, bounds.workspace) {
        (None, Some(_)) => {
            return Action::hold(action.origin.clone(), HoldReason::MissingPose);
        }
        (None, None) => {}
        (Some(pose), workspace) => {
            let here = pose.translation.vector;
            let mut there = pose * Point3::from(step);
            if let Some((lo, hi)) = workspace {
                let inside = Point3::from(Vector3::from_fn(|i, _| there[i].clamp(lo[i], hi[i])));
                if inside != there {
                    limited.workspace_clipped = true;
                    // Outside the box the camera heads for its nearest point, a step at a time.
                    let (toward, _) = shorten(inside.coords - here, bounds.max_step_m);
                    there = Point3::from(here + toward);
                    step = pose.rotation.inverse() * toward;
                }
            }
            target = Some([there.x, there.y, there.z]);
        }
    }
    Action {
        origin: action.origin.clone(),
        translation: [step.x, step.y, step.z],
        rotation,
        gripper,
        hold: None,
        target,
        limited,
    }
}

impl OperatorKind for ActionGuard {
    type Config = ActionGuardConfig;
    const NAME: &'static str = "action-guard";
    const SUMMARY: &'static str = "Keeps actions inside step and workspace bounds and turns late, missing or bad ones into holds.";
    const INPUTS: &'static [PortSpec] = &[
        PortSpec::input("actions", FrameKind::Action, "the policy's actions"),
        PortSpec::optional_input(
            "holds",
            FrameKind::Action,
            "holds raised upstream (malformed frames, a dead camera), passed on in order",
        ),
        PortSpec::optional_input(
            "poses",
            FrameKind::Pose,
            "the camera pose of each frame (same stamp), for targets and the workspace box",
        ),
    ];
    const OUTPUTS: &'static [PortSpec] = &[PortSpec::output(
        "actions",
        FrameKind::Action,
        "bounded actions and holds, in order",
    )];

    fn check(config: &Self::Config, ctx: &NodeContext) -> Vec<ParamProblem> {
        let mut problems = Vec::new();
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !positive(config.max_step_m) {
            problems.push(ParamProblem::new("max_step_m", "must be a number > 0"));
        }
        if let Some(step) = config.step_m
            && !(positive(step) && step <= config.max_step_m)
        {
            problems.push(ParamProblem::new(
                "step_m",
                format!("must be > 0 and at most max_step_m ({})", config.max_step_m),
            ));
        }
        if !positive(config.max_rotation_rad) {
            problems.push(ParamProblem::new(
                "max_rotation_rad",
                "must be a number > 0",
            ));
        }
        if !positive(config.deadline_ms) {
            problems.push(ParamProblem::new("deadline_ms", "must be a number > 0"));
        }
        match (config.workspace_min, config.workspace_max) {
            (Some(lo), Some(hi)) => {
                if !(0..3).all(|i| lo[i].is_finite() && hi[i].is_finite() && lo[i] < hi[i]) {
                    problems.push(ParamProblem::new(
                        "workspace_max",
                        format!("must exceed workspace_min on every axis: {lo:?} .. {hi:?}"),
                    ));
                }
                // No wiring known (nothing connected, not even `actions`): nothing to say.
                if !ctx.connected_inputs.is_empty() && !ctx.is_connected("poses") {
                    problems.push(ParamProblem::new(
                        "workspace_min",
                        "a workspace box needs the camera pose of each frame: connect `poses`",
                    ));
                }
            }
            (None, None) => {}
            _ => problems.push(ParamProblem::new(
                "workspace_min",
                "give both workspace_min and workspace_max, or neither",
            )),
        }
        problems
    }

    fn build(config: Self::Config, ctx: &NodeContext) -> Result<Built, BoxError> {
        Ok(Built::Operator(Box::new(ActionGuardNode::new(
            Bounds::of(&config),
            Duration::from_secs_f64(config.deadline_ms / 1000.0),
            ctx.mode == Mode::Online,
            ctx.is_connected("poses"),
        ))))
    }
}

struct ActionGuardNode {
    bounds: Bounds,
    deadline: Duration,
    online: bool,
    wait_for_poses: bool,
    /// Camera poses by frame stamp, kept until the action of that frame has gone.
    poses: BTreeMap<u64, Isometry3<f64>>,
    /// The frame of the newest pose (poses arrive in stamp order): a frame older than it will
    /// get no pose; the watchdog names it when its action does not come.
    newest_frame: Option<FrameOrigin>,
    /// The stamp of the newest frame that got an answer (an action, a hold, or the watchdog's).
    answered_through: Option<u64>,
    /// The stamp of the newest frame the watchdog held because its action did not come (and
    /// counted as lost): a late action for it is still held, but not counted twice.
    held_by_watchdog: Option<u64>,
    poses_ended: bool,
    /// Actions and holds in arrival order, waiting for their frame's pose.
    waiting: VecDeque<(usize, Arc<Action>)>,
    last_sent: Instant,
    last_origin: Option<FrameOrigin>,
}

impl ActionGuardNode {
    fn new(bounds: Bounds, deadline: Duration, online: bool, wait_for_poses: bool) -> Self {
        ActionGuardNode {
            bounds,
            deadline,
            online,
            wait_for_poses,
            poses: BTreeMap::new(),
            newest_frame: None,
            answered_through: None,
            held_by_watchdog: None,
            poses_ended: false,
            waiting: VecDeque::new(),
            last_sent: Instant::now(),
            last_origin: None,
        }
    }

    /// Sends the answer to the frame its origin names.
    fn send(&mut self, action: Action, out: &mut Emitter) -> Result<(), BoxError> {
        let frame_stamp = action.origin.stamp_nanos;
        self.answer(action, frame_stamp, out)
    }

    /// Sends an answer to the frame captured at `frame_stamp` (a watchdog hold carries its
    /// own send time as its stamp, so the frame's is passed apart).
    fn answer(
        &mut self,
        action: Action,
        frame_stamp: u64,
        out: &mut Emitter,
    ) -> Result<(), BoxError> {
        self.last_sent = Instant::now();
        self.answered_through = self.answered_through.max(Some(frame_stamp));
        // The frame's own origin, so a later watchdog hold names it with its capture stamp.
        self.last_origin = Some(FrameOrigin {
            stamp_nanos: frame_stamp,
            ..action.origin.clone()
        });
        out.emit(0, Frame::Action(Arc::new(action)))?;
        Ok(())
    }

    /// Sends every waiting action whose pose is known or will never come, in order.
    fn drain(&mut self, out: &mut Emitter) -> Result<(), BoxError> {
        while let Some((port, front)) = self.waiting.front().cloned() {
            let stamp = front.origin.stamp_nanos;
            let pose = self.poses.get(&stamp).copied();
            // Poses arrive in stamp order: a newer one means this frame's never will.
            let pose_settled = !self.wait_for_poses
                || pose.is_some()
                || self.poses_ended
                || self
                    .newest_frame
                    .as_ref()
                    .is_some_and(|newest| newest.stamp_nanos > stamp);
            if port == ACTIONS && !pose_settled {
                break;
            }
            self.waiting.pop_front();
            let mut action = if port == HOLDS {
                Action::hold(
                    front.origin.clone(),
                    front.hold.unwrap_or(HoldReason::PeerLost),
                )
            } else {
                limit(&front, pose.as_ref(), &self.bounds)
            };
            if port == ACTIONS {
                self.poses = self.poses.split_off(&stamp);
                let age_nanos = wall_clock_nanos().saturating_sub(stamp);
                if self.online && age_nanos > self.deadline.as_nanos() as u64 {
                    action = Action::hold(front.origin.clone(), HoldReason::LateFrame);
                }
                // Holds made upstream (policy-infer's non-finite outputs) were counted there;
                // a frame the watchdog held was counted then.
                let counted = self.held_by_watchdog.is_some_and(|held| held >= stamp);
                if let (Some(reason), None, false) = (action.hold, front.hold, counted) {
                    let (log, sequence) = (front.origin.log.clone(), front.origin.sequence);
                    out.skip(reason.name(), || {
                        format!("{log} frame {sequence}: held ({})", reason.name())
                    });
                }
            }
            self.send(action, out)?;
        }
        Ok(())
    }
}

impl Operator for ActionGuardNode {
    fn process(&mut self, port: usize, frame: Frame, out: &mut Emitter) -> Result<(), BoxError> {
        match port {
            ACTIONS | HOLDS => self.waiting.push_back((port, frame.into_action()?)),
            POSES => {
                let pose = frame.into_pose()?;
                let stamp = pose.origin.stamp_nanos;
                self.poses.insert(stamp, pose.world_from_camera);
                if self
                    .newest_frame
                    .as_ref()
                    .is_none_or(|newest| stamp > newest.stamp_nanos)
                {
                    self.newest_frame = Some(pose.origin.clone());
                }
            }
            other => return Err(UnknownPort::of::<ActionGuard>(other).into()),
        }
        self.drain(out)
    }

    fn input_ended(&mut self, port: usize, out: &mut Emitter) -> Result<(), BoxError> {
        if port == POSES {
            self.poses_ended = true;
        }
        self.drain(out)
    }

    fn flush(&mut self, out: &mut Emitter) -> Result<(), BoxError> {
        self.poses_ended = true;
        self.drain(out)
    }

    fn tick_interval(&self) -> Option<Duration> {
        // A quarter of the deadline: a silence is noticed at most 25% late.
        self.online
            .then(|| (self.deadline / 4).max(Duration::from_millis(1)))
    }

    fn tick(&mut self, out: &mut Emitter) -> Result<(), BoxError> {
        let now = wall_clock_nanos();
        // The newest frame whose pose came and that has no answer yet: once it is older than
        // the deadline its action can only be a late-frame hold, so hold now, naming it (a
        // robot waiting for that frame's answer gets one: a policy that died, a lost frame).
        let unanswered = self
            .newest_frame
            .as_ref()
            .filter(|f| self.answered_through.is_none_or(|s| f.stamp_nanos > s));
        let mut origin = match unanswered {
            Some(frame) => {
                if now.saturating_sub(frame.stamp_nanos) <= self.deadline.as_nanos() as u64 {
                    return Ok(());
                }
                // The frame's action is lost (or will be late): data lost, as a late one is.
                let (log, sequence) = (frame.log.clone(), frame.sequence);
                out.skip(HoldReason::MissingFrame.name(), || {
                    format!("{log} frame {sequence}: no action within the deadline; held")
                });
                self.held_by_watchdog = Some(frame.stamp_nanos);
                frame.clone()
            }
            // No frame waits: a silence of a deadline since the last answer repeats it.
            None => {
                if self.last_sent.elapsed() < self.deadline {
                    return Ok(());
                }
                // Counted, but not as data loss: there was no frame to lose.
                out.filter("hold-no-frame");
                self.last_origin.clone().unwrap_or_else(|| FrameOrigin {
                    log: Arc::from("action-guard"),
                    topic: Arc::from("watchdog"),
                    sequence: 0,
                    stamp_nanos: 0,
                })
            }
        };
        let frame_stamp = origin.stamp_nanos;
        origin.stamp_nanos = now;
        self.answer(
            Action::hold(origin, HoldReason::MissingFrame),
            frame_stamp,
            out,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;
    use nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn port_indices_name_the_declared_ports() {
        crate::operator::assert_port_indices(
            ActionGuard::INPUTS,
            &[(ACTIONS, "actions"), (HOLDS, "holds"), (POSES, "poses")],
        );
    }

    fn action(t: [f64; 3], r: Option<[f64; 3]>, g: Option<f64>) -> Action {
        Action {
            origin: FrameOrigin {
                log: Arc::from("test"),
                topic: Arc::from("/camera"),
                sequence: 7,
                stamp_nanos: 1,
            },
            translation: t,
            rotation: r,
            gripper: g,
            hold: None,
            target: None,
            limited: Limited::default(),
        }
    }

    /// Numbers a broken model might emit, ordinary ones among them.
    fn wild(rng: &mut SplitMix64) -> f64 {
        match rng.next_u64() % 10 {
            0 => f64::NAN,
            1 => f64::INFINITY,
            2 => f64::NEG_INFINITY,
            3 => rng.uniform(-1e12, 1e12),
            4 => 0.0,
            5 => f64::MIN_POSITIVE,
            _ => rng.uniform(-0.1, 0.1),
        }
    }

    fn origin(sequence: u64, stamp_nanos: u64) -> FrameOrigin {
        FrameOrigin {
            log: Arc::from("live"),
            topic: Arc::from("/camera"),
            sequence,
            stamp_nanos,
        }
    }

    fn pose(sequence: u64, stamp_nanos: u64) -> Frame {
        Frame::Pose(Arc::new(crate::frame::Pose {
            origin: origin(sequence, stamp_nanos),
            world_from_camera: Isometry3::identity(),
            arm: None,
        }))
    }

    /// The sequences and reasons of what the guard sent, in order.
    fn sent(rx: &crossbeam_channel::Receiver<Frame>) -> Vec<(u64, Option<HoldReason>)> {
        rx.try_iter()
            .map(|f| {
                let a = f.into_action().unwrap();
                (a.origin.sequence, a.hold)
            })
            .collect()
    }

    #[test]
    fn the_watchdog_answers_the_newest_frame_whose_action_did_not_come() {
        let bounds = Bounds {
            max_step_m: 0.01,
            step_m: None,
            max_rotation_rad: 0.1,
            workspace: None,
        };
        let mut node = ActionGuardNode::new(bounds, Duration::from_millis(50), true, true);
        let (mut out, outputs, counters) = Emitter::capture(1);
        let rx = &outputs[0];
        // Long silent, then a frame: its action has its deadline to come.
        std::thread::sleep(Duration::from_millis(60));
        node.process(POSES, pose(0, wall_clock_nanos()), &mut out)
            .unwrap();
        node.tick(&mut out).unwrap();
        assert_eq!(sent(rx), []);
        let now = wall_clock_nanos();
        // Frame 1 gets its action; frame 2's pose comes, its action never does (a policy
        // process that died): the watchdog's holds name frame 2, which a lockstep robot waits for.
        node.process(POSES, pose(1, now), &mut out).unwrap();
        let mut a = action([0.001, 0.0, 0.0], None, None);
        a.origin = origin(1, now);
        node.process(ACTIONS, Frame::Action(Arc::new(a)), &mut out)
            .unwrap();
        node.process(POSES, pose(2, now + 1), &mut out).unwrap();
        assert_eq!(sent(rx), [(1, None)]);
        std::thread::sleep(Duration::from_millis(60));
        node.tick(&mut out).unwrap();
        std::thread::sleep(Duration::from_millis(60));
        node.tick(&mut out).unwrap();
        let missing = Some(HoldReason::MissingFrame);
        assert_eq!(sent(rx), [(2, missing), (2, missing)]);
        // Frame 3 came after those holds, though its capture stamp is older than their send
        // times: the next hold names it.
        node.process(POSES, pose(3, now + 2), &mut out).unwrap();
        std::thread::sleep(Duration::from_millis(60));
        node.tick(&mut out).unwrap();
        assert_eq!(sent(rx), [(3, missing)]);
        // Frame 3's action, late: still a hold, and not counted a second time.
        let mut late = action([0.001, 0.0, 0.0], None, None);
        late.origin = origin(3, now + 2);
        node.process(ACTIONS, Frame::Action(Arc::new(late)), &mut out)
            .unwrap();
        assert_eq!(sent(rx), [(3, Some(HoldReason::LateFrame))]);
        // Frames 2 and 3 lost their actions (data lost); frame 2's repeated hold lost nothing.
        let skipped = counters.skipped.lock().unwrap();
        assert_eq!(skipped.keys().collect::<Vec<_>>(), ["missing-frame"]);
        assert_eq!(skipped["missing-frame"].count, 2);
        assert_eq!(counters.filtered.lock().unwrap()["hold-no-frame"], 1);
    }

    #[test]
    fn no_action_ever_leaves_its_bounds() {
        let mut rng = SplitMix64::new(42);
        let lo = [-0.3, -0.3, 0.05];
        let hi = [0.3, 0.3, 0.5];
        for case in 0..20_000 {
            let bounds = Bounds {
                max_step_m: rng.uniform(0.001, 0.05),
                step_m: (case % 3 == 0).then_some(0.001),
                max_rotation_rad: 0.1,
                workspace: (case % 2 == 0).then_some((lo, hi)),
            };
            let a = action(
                [wild(&mut rng), wild(&mut rng), wild(&mut rng)],
                (case % 5 == 0).then(|| [wild(&mut rng), wild(&mut rng), wild(&mut rng)]),
                (case % 7 == 0).then(|| wild(&mut rng)),
            );
            // Cameras inside the box mostly, some outside it.
            let here = Vector3::new(
                rng.uniform(-0.5, 0.5),
                rng.uniform(-0.5, 0.5),
                rng.uniform(-0.1, 0.7),
            );
            let rotation = UnitQuaternion::from_euler_angles(
                rng.uniform(-3.0, 3.0),
                rng.uniform(-3.0, 3.0),
                rng.uniform(-3.0, 3.0),
            );
            let pose = Isometry3::from_parts(Translation3::from(here), rotation);
            let with_pose = case % 11 != 0;
            let got = limit(&a, with_pose.then_some(&pose), &bounds);
            let all = got
                .translation
                .iter()
                .chain(got.rotation.iter().flatten())
                .chain(got.gripper.iter())
                .chain(got.target.iter().flatten());
            assert!(all.clone().all(|v| v.is_finite()), "case {case}: {got:?}");
            let step = Vector3::from(got.translation);
            assert!(
                step.norm() <= bounds.max_step_m * (1.0 + 1e-12),
                "case {case}: {got:?}"
            );
            if let Some(r) = got.rotation {
                assert!(Vector3::from(r).norm() <= 0.1 * (1.0 + 1e-12));
            }
            if let Some(g) = got.gripper {
                assert!((0.0..=1.0).contains(&g));
            }
            if got.hold.is_some() {
                assert_eq!(got.translation, [0.0; 3]);
                assert!(got.rotation.is_none() && got.target.is_none());
                continue;
            }
            let Some((lo, hi)) = bounds.workspace else {
                continue;
            };
            let target = Vector3::from(got.target.expect("a pose gives a target"));
            // The target is where the step takes the camera.
            assert!((pose * Point3::from(step) - Point3::from(target)).norm() < 1e-9);
            let inside =
                |p: &Vector3<f64>| (0..3).all(|i| p[i] >= lo[i] - 1e-9 && p[i] <= hi[i] + 1e-9);
            if inside(&here) {
                assert!(
                    inside(&target),
                    "case {case}: target {target:?} left the box"
                );
            } else {
                let distance = |p: &Vector3<f64>| {
                    Vector3::from_fn(|i, _| p[i] - p[i].clamp(lo[i], hi[i])).norm()
                };
                assert!(distance(&target) <= distance(&here) + 1e-12, "case {case}");
            }
        }
    }

    #[test]
    fn non_finite_numbers_hold_and_holds_stay_holds() {
        let bounds = Bounds {
            max_step_m: 0.01,
            step_m: None,
            max_rotation_rad: 0.1,
            workspace: None,
        };
        let got = limit(&action([f64::NAN, 0.0, 0.0], None, None), None, &bounds);
        assert_eq!(got.hold, Some(HoldReason::NonFiniteOutput));
        let got = limit(&action([0.0; 3], None, Some(f64::INFINITY)), None, &bounds);
        assert_eq!(got.hold, Some(HoldReason::NonFiniteOutput));
        let mut held = action([0.5, 0.5, 0.5], None, None);
        held.hold = Some(HoldReason::LateFrame);
        let got = limit(&held, None, &bounds);
        assert_eq!(got.hold, Some(HoldReason::LateFrame));
        assert_eq!(got.translation, [0.0; 3]);
    }

    #[test]
    fn steps_are_shortened_along_their_direction_and_flagged() {
        let bounds = Bounds {
            max_step_m: 0.01,
            step_m: None,
            max_rotation_rad: 0.1,
            workspace: None,
        };
        let got = limit(&action([0.03, 0.0, 0.04], None, None), None, &bounds);
        assert!((got.translation[0] - 0.006).abs() < 1e-15);
        assert!((got.translation[2] - 0.008).abs() < 1e-15);
        assert!(got.limited.step_clipped && !got.limited.workspace_clipped);
        let short = limit(&action([0.003, 0.0, 0.004], None, None), None, &bounds);
        assert_eq!(short.translation, [0.003, 0.0, 0.004]);
        assert!(!short.limited.step_clipped);
        // Direction-only policies move a fixed step.
        let unit = Bounds {
            step_m: Some(0.01),
            ..bounds
        };
        let got = limit(&action([3.0, 0.0, 4.0], None, None), None, &unit);
        assert!((Vector3::from(got.translation).norm() - 0.01).abs() < 1e-15);
    }

    #[test]
    fn workspace_needs_a_pose_and_clips_the_target_onto_the_box() {
        let bounds = Bounds {
            max_step_m: 0.05,
            step_m: None,
            max_rotation_rad: 0.1,
            workspace: Some(([-1.0, -1.0, 0.1], [1.0, 1.0, 1.0])),
        };
        let a = action([0.0, 0.0, 0.04], None, None);
        assert_eq!(limit(&a, None, &bounds).hold, Some(HoldReason::MissingPose));
        // Camera at z = 0.12 looking straight down (camera z = world -z): a 4 cm step forward
        // would reach z = 0.08, below the box; it stops at z = 0.1.
        let down = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        let pose = Isometry3::from_parts(Translation3::new(0.0, 0.0, 0.12), down);
        let got = limit(&a, Some(&pose), &bounds);
        assert!(got.limited.workspace_clipped);
        let target = got.target.unwrap();
        assert!((target[2] - 0.1).abs() < 1e-12, "{target:?}");
        assert!(
            (got.translation[2] - 0.02).abs() < 1e-12,
            "{:?}",
            got.translation
        );
    }
}
