//! The bridge's 1 kHz loop: each robot state is answered with the interpolator's next pose;
//! engine actions become targets between cycles; hold actions, a silent engine and a stop make
//! the arm hold; every command passes through the robot's own limit check (counted) and the
//! loop's period is measured. What ends the loop is reported, robot errors by their names.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

use crossbeam_channel::{Receiver, TryRecvError};
use nalgebra::Isometry3;
use serde::Serialize;

use super::history::PoseHistory;
use super::interpolate::{Interpolator, InterpolatorOptions};
use super::limits::{FR3_LIMITS, LimitChecker, LimitReport};
use super::link::{ArmLink, ArmState, LinkError};
use super::target::{TargetOptions, target_from_action};
use crate::clock::wall_clock_nanos;
use crate::transport::shm::ActionRecord;

/// What arrives from the engine side (the shared-memory reader, or a test).
#[derive(Debug, Clone)]
pub enum BridgeInput {
    Action {
        record: ActionRecord,
        /// The stamp of the frame the action was computed from (nanoseconds).
        stamp_nanos: u64,
    },
    /// A sample that could not be read as an action: the arm holds.
    Malformed { detail: String },
    /// Stop: hold, settle, finish the motion.
    Stop,
}

/// How the loop behaves; the limits and frames are in the nested options.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct BridgeOptions {
    pub interpolator: InterpolatorOptions,
    pub target: TargetOptions,
    /// After a move action, silence from the engine this long makes the arm hold (s).
    pub engine_timeout_secs: f64,
    /// With no action for this long after the last one, stop and finish (s). Before the first
    /// action only `max_secs` ends the loop: an engine may take a while to start.
    pub idle_exit_secs: Option<f64>,
    /// Stop after this long in any case (s).
    pub max_secs: Option<f64>,
    /// A stop waits at most this long for the arm to settle before it finishes the motion (s).
    pub settle_secs: f64,
    /// Where the loop publishes its robot time and whether the arm has settled, every cycle,
    /// for a caller that paces itself on the robot's time rather than the wall clock (a
    /// simulator may run slower than 1 kHz). A `'static` reference keeps the options `Copy`.
    #[serde(skip)]
    pub progress: Option<&'static BridgeProgress>,
}

/// The loop's robot time and settled state, readable while it runs.
#[derive(Debug, Default)]
pub struct BridgeProgress {
    robot_micros: AtomicU64,
    settled: AtomicBool,
    cycles: AtomicU64,
}

impl BridgeProgress {
    pub const fn new() -> BridgeProgress {
        BridgeProgress {
            robot_micros: AtomicU64::new(0),
            settled: AtomicBool::new(false),
            cycles: AtomicU64::new(0),
        }
    }

    /// Robot time since the loop started (s).
    pub fn robot_secs(&self) -> f64 {
        self.robot_micros.load(Ordering::Acquire) as f64 * 1e-6
    }

    /// Whether the commanded pose stands still at the current target (0.1 mm, 1 mrad).
    pub fn settled(&self) -> bool {
        self.settled.load(Ordering::Acquire)
    }

    /// Cycles run so far.
    pub fn cycles(&self) -> u64 {
        self.cycles.load(Ordering::Acquire)
    }

    fn publish(&self, robot_secs: f64, settled: bool, cycles: u64) {
        // Robot time is non-negative and far below 2^64 us: the cast cannot wrap.
        self.robot_micros
            .store((robot_secs * 1e6) as u64, Ordering::Release);
        self.settled.store(settled, Ordering::Release);
        self.cycles.store(cycles, Ordering::Release);
    }
}

impl BridgeOptions {
    pub fn new(target: TargetOptions) -> BridgeOptions {
        BridgeOptions {
            interpolator: InterpolatorOptions::default(),
            target,
            engine_timeout_secs: 0.3,
            idle_exit_secs: None,
            max_secs: None,
            settle_secs: 3.0,
            progress: None,
        }
    }
}

/// Why the loop stopped of its own accord.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum StopReason {
    /// A stop input or the stop flag (Ctrl-C).
    Requested,
    /// No action for `idle_exit_secs`.
    EngineIdle,
    /// `max_secs` passed.
    MaxTime,
    /// The input channel closed (the reader thread ended).
    InputClosed,
}

/// How the loop ended.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum BridgeEnd {
    /// Held, settled and finished the motion.
    Stopped {
        reason: StopReason,
        /// Whether the arm had settled before the motion was finished.
        settled: bool,
    },
    /// The robot or the link failed: no command could be sent after this.
    Failed { error: LinkError },
}

/// One accepted target and how close the arm came.
#[derive(Debug, Clone, Serialize)]
pub struct TargetRecord {
    /// Robot time the action arrived (s since the loop started).
    pub at_secs: f64,
    pub stamp_nanos: u64,
    /// The target pose `[x, y, z, qx, qy, qz, qw]` in the base frame.
    pub target: [f64; 7],
    /// Measured end effector to target when the target was replaced or the loop ended.
    pub final_error_m: f64,
    pub final_error_rad: f64,
}

/// The loop's period as measured on our side, wall clock between robot states (µs).
#[derive(Debug, Clone, Default, Serialize)]
pub struct TimingReport {
    pub cycles: u64,
    pub period_p50_us: f64,
    pub period_max_us: f64,
    /// |period - 1 ms|.
    pub jitter_p99_us: f64,
    pub jitter_max_us: f64,
    /// Our work per cycle: from a state in hand to the command sent.
    pub compute_p99_us: f64,
    pub compute_max_us: f64,
}

/// Everything the loop saw.
#[derive(Debug, Clone, Serialize)]
pub struct BridgeReport {
    pub end: BridgeEnd,
    pub cycles: u64,
    pub robot_secs: f64,
    /// The first command: the robot's last commanded pose.
    pub start: [f64; 7],
    pub actions: u64,
    pub targets: Vec<TargetRecord>,
    /// Refused actions by kind (`step-too-large`, `outside-workspace`, ...).
    pub refused: BTreeMap<String, u64>,
    /// The first refusal in words, for the log.
    pub first_refusal: Option<String>,
    /// Holds by cause: the engine's hold reasons, `engine-lost`, `refused`, `malformed`.
    pub holds: BTreeMap<String, u64>,
    /// Robot states more than 1.5 ms after the one before (robot time).
    pub late_cycles: u64,
    /// The longest gap between robot states, robot time (s).
    pub longest_robot_period_secs: f64,
    /// Actions whose frame stamp was outside the last 2 s of poses: applied from the newest.
    pub stamps_outside_history: u64,
    /// Robot times the engine was found silent mid-motion and the arm made to hold.
    pub engine_lost_at_secs: Vec<f64>,
    /// Robot time of the last command that moved (more than 1 µm or 10 µrad per cycle).
    pub last_motion_secs: f64,
    /// The robot's check of our commands (FR3 limits).
    pub limits: LimitReport,
    pub timing: TimingReport,
}

impl BridgeReport {
    pub fn failed(&self) -> Option<&LinkError> {
        match &self.end {
            BridgeEnd::Failed { error } => Some(error),
            BridgeEnd::Stopped { .. } => None,
        }
    }
}

pub use crate::transport::shm::hold_name;

/// A histogram of microseconds: cheap enough for every cycle, exact enough for a p99.
struct Histogram {
    counts: Vec<u64>,
    max_us: f64,
    total: u64,
}

impl Histogram {
    const BINS: usize = 50_000;

    fn new() -> Histogram {
        Histogram {
            counts: vec![0; Self::BINS],
            max_us: 0.0,
            total: 0,
        }
    }

    fn add(&mut self, us: f64) {
        self.max_us = self.max_us.max(us);
        self.total += 1;
        let bin = (us.max(0.0) as usize).min(Self::BINS - 1);
        self.counts[bin] += 1;
    }

    fn quantile(&self, q: f64) -> f64 {
        if self.total == 0 {
            return 0.0;
        }
        let rank = ((self.total as f64) * q).ceil().max(1.0) as u64;
        let mut seen = 0;
        for (bin, n) in self.counts.iter().enumerate() {
            seen += n;
            if seen >= rank {
                return bin as f64 + 1.0;
            }
        }
        self.max_us
    }
}

fn xyz_quat(pose: &Isometry3<f64>) -> [f64; 7] {
    let t = pose.translation.vector;
    let q = pose.rotation.coords;
    [t.x, t.y, t.z, q.x, q.y, q.z, q.w]
}

/// Runs the loop on a started motion until a stop, a silence or a failure; never panics on
/// what the robot or the engine send.
pub fn run_loop(
    link: &mut dyn ArmLink,
    inputs: &Receiver<BridgeInput>,
    options: &BridgeOptions,
    stop_flag: &Arc<AtomicBool>,
) -> BridgeReport {
    let first = match link.read() {
        Ok(state) => state,
        Err(error) => return BridgeReport::failed_at_start(error),
    };
    // The first command must equal the robot's last commanded pose; a robot that reports none
    // (not moving yet) is commanded where it is.
    let start = first.commanded.unwrap_or(first.base_from_ee);
    let mut state = first;
    let mut cycle = Loop::new(start, options);
    let mut last_state_at = Instant::now();
    let end = loop {
        let in_hand = Instant::now();
        cycle.take_state(&state);
        if cycle.stopping.is_none() {
            cycle.take_inputs(inputs, &state);
        }
        if cycle.stopping.is_none() {
            cycle.watchdogs(stop_flag);
        }
        let (command, finish) = cycle.command();
        let sent = link.send(&command, finish.is_some());
        cycle.compute.add(in_hand.elapsed().as_secs_f64() * 1e6);
        cycle.cycles += 1;
        if let Some(progress) = options.progress {
            let settled = cycle.interpolator.settled(1e-4, 1e-3);
            progress.publish(cycle.robot_secs, settled, cycle.cycles);
        }
        if let Err(error) = sent {
            break BridgeEnd::Failed { error };
        }
        if let Some((reason, settled)) = finish {
            break BridgeEnd::Stopped { reason, settled };
        }
        state = match link.read() {
            Ok(s) => s,
            Err(error) => break BridgeEnd::Failed { error },
        };
        let now = Instant::now();
        let period_us = (now - last_state_at).as_secs_f64() * 1e6;
        last_state_at = now;
        cycle.periods.add(period_us);
        cycle.jitter.add((period_us - 1000.0).abs());
    };
    if let Some(last) = cycle.targets.last_mut() {
        close(last, &state.base_from_ee);
    }
    cycle.report(end)
}

impl BridgeReport {
    /// The report of a loop whose first robot state never came.
    fn failed_at_start(error: LinkError) -> BridgeReport {
        let start = Isometry3::identity();
        BridgeReport {
            end: BridgeEnd::Failed { error },
            cycles: 0,
            robot_secs: 0.0,
            start: xyz_quat(&start),
            actions: 0,
            targets: Vec::new(),
            refused: BTreeMap::new(),
            first_refusal: None,
            holds: BTreeMap::new(),
            late_cycles: 0,
            longest_robot_period_secs: 0.0,
            stamps_outside_history: 0,
            engine_lost_at_secs: Vec::new(),
            last_motion_secs: 0.0,
            limits: LimitChecker::new(FR3_LIMITS, &start).report(),
            timing: TimingReport::default(),
        }
    }
}

/// The loop's state between cycles: what it commands, what it has seen and counted.
struct Loop<'a> {
    options: &'a BridgeOptions,
    start: Isometry3<f64>,
    interpolator: Interpolator,
    checker: LimitChecker,
    robot_secs: f64,
    cycles: u64,
    last_action_secs: Option<f64>,
    engine_lost: bool,
    stopping: Option<(StopReason, f64)>,
    engine_lost_at_secs: Vec<f64>,
    last_motion_secs: f64,
    longest_robot_period_secs: f64,
    /// 2 s of states: more than any frame's trip through a live graph.
    history: PoseHistory,
    stamps_outside_history: u64,
    previous: Isometry3<f64>,
    refused: BTreeMap<String, u64>,
    holds: BTreeMap<String, u64>,
    first_refusal: Option<String>,
    targets: Vec<TargetRecord>,
    actions: u64,
    late_cycles: u64,
    periods: Histogram,
    jitter: Histogram,
    compute: Histogram,
}

impl<'a> Loop<'a> {
    fn new(start: Isometry3<f64>, options: &'a BridgeOptions) -> Loop<'a> {
        Loop {
            options,
            start,
            interpolator: Interpolator::new(options.interpolator, start),
            checker: LimitChecker::new(FR3_LIMITS, &start),
            robot_secs: 0.0,
            cycles: 0,
            last_action_secs: None,
            engine_lost: false,
            stopping: None,
            engine_lost_at_secs: Vec::new(),
            last_motion_secs: 0.0,
            longest_robot_period_secs: 0.0,
            history: PoseHistory::new(2000),
            stamps_outside_history: 0,
            previous: start,
            refused: BTreeMap::new(),
            holds: BTreeMap::new(),
            first_refusal: None,
            targets: Vec::new(),
            actions: 0,
            late_cycles: 0,
            periods: Histogram::new(),
            jitter: Histogram::new(),
            compute: Histogram::new(),
        }
    }

    /// Robot side: the state just read, on robot time.
    fn take_state(&mut self, state: &ArmState) {
        self.history.push(wall_clock_nanos(), state.base_from_ee);
        self.robot_secs += state.period_secs;
        if state.period_secs > 0.0015 {
            self.late_cycles += 1;
        }
        self.longest_robot_period_secs =
            f64::max(self.longest_robot_period_secs, state.period_secs);
    }

    /// Engine side: everything that arrived since the last cycle, in order.
    fn take_inputs(&mut self, inputs: &Receiver<BridgeInput>, state: &ArmState) {
        loop {
            let input = match inputs.try_recv() {
                Ok(input) => input,
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => {
                    self.interpolator.hold();
                    self.stopping = Some((StopReason::InputClosed, self.robot_secs));
                    break;
                }
            };
            match input {
                BridgeInput::Action {
                    record,
                    stamp_nanos,
                } => self.take_action(&record, stamp_nanos, state),
                BridgeInput::Malformed { detail } => {
                    *self.holds.entry("malformed".into()).or_default() += 1;
                    self.first_refusal.get_or_insert(detail);
                    self.interpolator.hold();
                }
                BridgeInput::Stop => {
                    self.interpolator.hold();
                    self.stopping = Some((StopReason::Requested, self.robot_secs));
                    break;
                }
            }
        }
    }

    /// A hold holds; a move becomes the interpolator's target, or a counted refusal.
    fn take_action(&mut self, record: &ActionRecord, stamp_nanos: u64, state: &ArmState) {
        self.actions += 1;
        self.last_action_secs = Some(self.robot_secs);
        self.engine_lost = false;
        if record.hold != 0 {
            *self.holds.entry(hold_name(record.hold)).or_default() += 1;
            self.interpolator.hold();
            return;
        }
        // From where the camera was when the frame was taken; the newest pose when the stamp
        // is not in the history (counted unless it is 0, "none").
        let from = match self.history.at(stamp_nanos) {
            Some(pose) => *pose,
            None => {
                if stamp_nanos != 0 {
                    self.stamps_outside_history += 1;
                }
                state.base_from_ee
            }
        };
        match target_from_action(&from, record, &self.options.target) {
            Ok(target) => {
                if let Some(last) = self.targets.last_mut() {
                    close(last, &state.base_from_ee);
                }
                self.targets.push(TargetRecord {
                    at_secs: self.robot_secs,
                    stamp_nanos,
                    target: xyz_quat(&target),
                    final_error_m: f64::NAN,
                    final_error_rad: f64::NAN,
                });
                self.interpolator.set_target(target);
            }
            Err(e) => {
                *self.refused.entry(e.kind().to_owned()).or_default() += 1;
                self.first_refusal.get_or_insert_with(|| e.to_string());
                *self.holds.entry("refused".into()).or_default() += 1;
                self.interpolator.hold();
            }
        }
    }

    /// Watchdogs, on robot time: the stop flag, the time limit, an idle or a silent engine.
    fn watchdogs(&mut self, stop_flag: &AtomicBool) {
        let options = self.options;
        let silent_secs = self.robot_secs - self.last_action_secs.unwrap_or(0.0);
        if stop_flag.load(Ordering::SeqCst) {
            self.stopping = Some((StopReason::Requested, self.robot_secs));
            self.interpolator.hold();
        } else if options.max_secs.is_some_and(|m| self.robot_secs >= m) {
            self.stopping = Some((StopReason::MaxTime, self.robot_secs));
            self.interpolator.hold();
        } else if self.last_action_secs.is_some()
            && options.idle_exit_secs.is_some_and(|m| silent_secs >= m)
        {
            self.stopping = Some((StopReason::EngineIdle, self.robot_secs));
            self.interpolator.hold();
        } else if self.last_action_secs.is_some()
            && !self.engine_lost
            && silent_secs >= options.engine_timeout_secs
        {
            self.engine_lost = true;
            self.engine_lost_at_secs.push(self.robot_secs);
            *self.holds.entry("engine-lost".into()).or_default() += 1;
            self.interpolator.hold();
        }
    }

    /// This cycle's command, checked against the limits, and whether it finishes the motion
    /// (a stop that has settled or waited long enough).
    fn command(&mut self) -> (Isometry3<f64>, Option<(StopReason, bool)>) {
        // The first command is the robot's last commanded pose itself, whatever arrived.
        let command = if self.cycles == 0 {
            self.start
        } else {
            self.interpolator.step()
        };
        self.checker.check(&command);
        let (moved_m, turned_rad) = crate::geometry::pose_distance(&self.previous, &command);
        if moved_m > 1e-6 || turned_rad > 1e-5 {
            self.last_motion_secs = self.robot_secs;
        }
        self.previous = command;
        let finish = self.stopping.and_then(|(reason, since)| {
            let settled = self.interpolator.settled(1e-4, 1e-3);
            (settled || self.robot_secs - since >= self.options.settle_secs)
                .then_some((reason, settled))
        });
        (command, finish)
    }

    fn report(self, end: BridgeEnd) -> BridgeReport {
        BridgeReport {
            end,
            cycles: self.cycles,
            robot_secs: self.robot_secs,
            start: xyz_quat(&self.start),
            actions: self.actions,
            targets: self.targets,
            refused: self.refused,
            first_refusal: self.first_refusal,
            holds: self.holds,
            late_cycles: self.late_cycles,
            longest_robot_period_secs: self.longest_robot_period_secs,
            stamps_outside_history: self.stamps_outside_history,
            engine_lost_at_secs: self.engine_lost_at_secs,
            last_motion_secs: self.last_motion_secs,
            limits: self.checker.report(),
            timing: TimingReport {
                cycles: self.periods.total,
                period_p50_us: self.periods.quantile(0.5),
                period_max_us: self.periods.max_us,
                jitter_p99_us: self.jitter.quantile(0.99),
                jitter_max_us: self.jitter.max_us,
                compute_p99_us: self.compute.quantile(0.99),
                compute_max_us: self.compute.max_us,
            },
        }
    }
}

/// Records how far the measured end effector was from a target when it was left.
fn close(record: &mut TargetRecord, measured: &Isometry3<f64>) {
    let [x, y, z, qx, qy, qz, qw] = record.target;
    if let Some(target) = crate::geometry::isometry_from_xyz_quat_xyzw([x, y, z], [qx, qy, qz, qw])
    {
        let (m, rad) = crate::geometry::pose_distance(measured, &target);
        record.final_error_m = m;
        record.final_error_rad = rad;
    }
}

/// Connects to the robot at `address`, starts a Cartesian pose motion and runs the loop.
/// Errors before the motion starts (connecting, starting) come back as `Err`; everything after
/// is in the report's `end`.
pub fn run(
    address: &str,
    realtime: franka::RealtimeConfig,
    inputs: &Receiver<BridgeInput>,
    options: &BridgeOptions,
    stop_flag: &Arc<AtomicBool>,
) -> Result<BridgeReport, BridgeError> {
    run_publishing(address, realtime, inputs, options, stop_flag, None).map(|(report, _)| report)
}

/// Where the loop hands the arm's states for the engine's poses, and how often.
pub struct PoseOutput {
    pub to_publisher: crossbeam_channel::Sender<super::poses::ArmPose>,
    /// Every this many robot states (1 ms each): 10 gives 100 Hz.
    pub every_cycles: u64,
}

/// [`run`], handing robot states to a pose publisher as it goes; also returns how many
/// states the publisher had no room for.
pub fn run_publishing(
    address: &str,
    realtime: franka::RealtimeConfig,
    inputs: &Receiver<BridgeInput>,
    options: &BridgeOptions,
    stop_flag: &Arc<AtomicBool>,
    poses: Option<PoseOutput>,
) -> Result<(BridgeReport, u64), BridgeError> {
    let robot =
        franka::Robot::with_options(address, franka::RobotOptions::new(realtime)).map_err(|e| {
            BridgeError::Connect {
                address: address.to_owned(),
                detail: e.to_string(),
            }
        })?;
    let mut link = super::link::FciLink::start(&robot).map_err(|error| BridgeError::Start {
        address: address.to_owned(),
        error,
    })?;
    Ok(match poses {
        None => (run_loop(&mut link, inputs, options, stop_flag), 0),
        Some(poses) => {
            let mut tap =
                super::poses::PoseTap::new(&mut link, poses.to_publisher, poses.every_cycles);
            let report = run_loop(&mut tap, inputs, options, stop_flag);
            (report, tap.dropped)
        }
    })
}

/// Failures before the loop runs.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    #[error("cannot connect to the robot at {address}: {detail}")]
    Connect { address: String, detail: String },
    #[error("the robot at {address} did not start a Cartesian pose motion: {error}")]
    Start { address: String, error: LinkError },
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::franka::link::ArmState;
    use crate::franka::target::{ActionMode, WorkspaceBox};
    use crossbeam_channel::{Sender, bounded};
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn home() -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(0.3, 0.0, 0.5),
            UnitQuaternion::from_scaled_axis(Vector3::new(std::f64::consts::PI, 0.0, 0.0)),
        )
    }

    fn options() -> BridgeOptions {
        BridgeOptions::new(TargetOptions {
            mode: ActionMode::Direction { step_m: 0.01 },
            ee_from_camera: Isometry3::identity(),
            workspace: WorkspaceBox {
                min: [0.1, -0.5, 0.05],
                max: [0.8, 0.5, 0.9],
            },
            max_step_m: 0.05,
            max_step_rad: 0.35,
        })
    }

    /// An arm that follows every command exactly, one state per millisecond of robot time, and
    /// feeds scripted inputs to the loop at given cycles; it can fail at a given cycle.
    struct FakeArm {
        pose: Isometry3<f64>,
        cycle: u64,
        script: Vec<(u64, BridgeInput)>,
        to_loop: Sender<BridgeInput>,
        fail_at: Option<(u64, LinkError)>,
        sent: Vec<Isometry3<f64>>,
        finished: bool,
    }

    impl ArmLink for FakeArm {
        fn read(&mut self) -> Result<ArmState, LinkError> {
            if let Some((at, e)) = &self.fail_at
                && self.cycle >= *at
            {
                return Err(e.clone());
            }
            for (_, input) in self.script.extract_if(.., |(at, _)| *at <= self.cycle) {
                self.to_loop.send(input).unwrap();
            }
            let period_secs = if self.cycle == 0 { 0.0 } else { 0.001 };
            self.cycle += 1;
            Ok(ArmState {
                base_from_ee: self.pose,
                commanded: Some(self.pose),
                period_secs,
            })
        }

        fn send(&mut self, pose: &Isometry3<f64>, finished: bool) -> Result<(), LinkError> {
            assert!(!self.finished, "a command after the motion finished");
            self.pose = *pose;
            self.sent.push(*pose);
            self.finished = finished;
            Ok(())
        }
    }

    fn fake(script: Vec<(u64, BridgeInput)>) -> (FakeArm, Receiver<BridgeInput>) {
        let (tx, rx) = bounded(64);
        (
            FakeArm {
                pose: home(),
                cycle: 0,
                script,
                to_loop: tx,
                fail_at: None,
                sent: Vec::new(),
                finished: false,
            },
            rx,
        )
    }

    fn step(t: [f64; 3]) -> BridgeInput {
        BridgeInput::Action {
            record: ActionRecord {
                translation: t,
                rotation: None,
                gripper: None,
                hold: 0,
                ..Default::default()
            },
            stamp_nanos: 0,
        }
    }

    #[test]
    fn steps_are_followed_and_a_stop_finishes_the_motion_still() {
        let mut script: Vec<_> = (0..5)
            .map(|k| (k * 200, step([0.0, 0.0, 1.0])))
            .chain([(1500, BridgeInput::Stop)])
            .collect();
        // A stamp from long ago: applied from the newest pose, and counted.
        if let BridgeInput::Action { stamp_nanos, .. } = &mut script[0].1 {
            *stamp_nanos = 1;
        }
        let (mut arm, rx) = fake(script);
        let report = run_loop(&mut arm, &rx, &options(), &Arc::new(AtomicBool::new(false)));
        assert_eq!(
            report.end,
            BridgeEnd::Stopped {
                reason: StopReason::Requested,
                settled: true
            }
        );
        assert!(arm.finished);
        assert_eq!(
            arm.sent[0],
            home(),
            "the first command is the last commanded pose"
        );
        assert_eq!(report.targets.len(), 5);
        assert_eq!(report.stamps_outside_history, 1);
        // Five 1 cm steps along the optical axis: 5 cm down, each from where the arm was.
        let z = arm.pose.translation.z;
        assert!(z < 0.5 - 0.04 && z > 0.5 - 0.051, "{z}");
        assert_eq!(report.limits.violating_commands, 0);
    }

    #[test]
    fn a_silent_engine_makes_the_arm_hold_mid_motion() {
        // One 4 cm pose step, then nothing: the watchdog holds before the step completes.
        let mut o = options();
        o.target.mode = ActionMode::Pose;
        o.engine_timeout_secs = 0.1;
        o.idle_exit_secs = Some(2.0);
        let (mut arm, rx) = fake(vec![(0, step([0.0, 0.0, 0.04]))]);
        let report = run_loop(&mut arm, &rx, &o, &Arc::new(AtomicBool::new(false)));
        assert_eq!(report.holds.get("engine-lost"), Some(&1));
        assert!(matches!(
            report.end,
            BridgeEnd::Stopped {
                reason: StopReason::EngineIdle,
                ..
            }
        ));
        let moved = 0.5 - arm.pose.translation.z;
        assert!(moved > 0.005 && moved < 0.035, "moved {moved}");
        // Held: the last 500 commands stand still.
        let tail = &arm.sent[arm.sent.len() - 500..];
        assert!(
            tail.windows(2)
                .all(|w| (w[1].translation.vector - w[0].translation.vector).norm() < 1e-6)
        );
        assert_eq!(report.limits.violating_commands, 0);
    }

    #[test]
    fn hold_actions_and_refusals_hold_and_are_counted() {
        let mut hold = step([0.0, 0.0, 1.0]);
        if let BridgeInput::Action { record, .. } = &mut hold {
            record.hold = 5;
        }
        let mut o = options();
        o.target.mode = ActionMode::Pose;
        o.max_secs = Some(1.0);
        let script = vec![
            (0, step([0.0, 0.0, 0.5])),
            (10, step([0.0, 0.0, 0.02])),
            (40, hold),
        ];
        let (mut arm, rx) = fake(script);
        let report = run_loop(&mut arm, &rx, &o, &Arc::new(AtomicBool::new(false)));
        assert_eq!(report.refused.get("step-too-large"), Some(&1));
        assert_eq!(report.holds.get("peer-lost"), Some(&1));
        assert_eq!(report.holds.get("refused"), Some(&1));
        assert!(report.first_refusal.unwrap().contains("largest step"));
        assert!(matches!(
            report.end,
            BridgeEnd::Stopped {
                reason: StopReason::MaxTime,
                ..
            }
        ));
        // Stopped short of the 2 cm target because of the hold after 30 ms of motion.
        let moved = 0.5 - arm.pose.translation.z;
        assert!(moved > 0.001 && moved < 0.012, "{moved}");
    }

    #[test]
    fn a_robot_error_ends_the_loop_with_its_names() {
        let (mut arm, rx) = fake(vec![(0, step([0.0, 0.0, 1.0]))]);
        arm.fail_at = Some((
            50,
            LinkError::Robot {
                message: "libfranka: Move command aborted: motion aborted by reflex!".into(),
                move_status: Some("ReflexAborted".into()),
                errors: vec!["cartesian_motion_generator_joint_acceleration_discontinuity".into()],
            },
        ));
        let report = run_loop(&mut arm, &rx, &options(), &Arc::new(AtomicBool::new(false)));
        let error = report.failed().unwrap();
        assert!(
            error
                .to_string()
                .contains("joint_acceleration_discontinuity"),
            "{error}"
        );
        assert_eq!(report.cycles, 50);
    }
}
