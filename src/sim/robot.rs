//! `dmdflow sim robot`: the recorder's push scene as a live robot process. At a set rate it
//! renders the wrist camera, publishes the frame (JPEG, with the camera pose in the header)
//! over iceoryx2, applies the actions the engine sends back (the push dynamics included),
//! records the episode to MCAP (the published frames, poses and received actions), and reports
//! success, deadline misses and frame-to-action latency. Conventions: schemas/live.md; the
//! simulation's honesty settings (start states, execution noise, seeds): schemas/sim.md.
//!
//! Two pacings with the same semantics (the action for frame i moves the robot before frame
//! i + 1 is rendered, if it came in time): live rate, where frame i + 1 is due one period
//! after frame i whether or not its action came; and lockstep, where the robot waits for each
//! frame's action, so an evaluation runs at the speed of inference.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use serde::Serialize;

use super::record::{
    CALIBRATION_TOPIC, IMAGE_TOPIC, POSE_TOPIC, calibration_msg, intrinsics, pose_msg,
};
use super::scene::SceneKind;
use super::{
    ExpertOptions, LiveSimError, Scene, SplitMix64, StartSpread, encode_jpeg, render, start_pose,
};
use crate::clock::wall_clock_nanos;
use crate::codecs::action_json::{self, LoggedAction};
use crate::codecs::{CompressedImageMsg, Message, RawImageMsg};
use crate::mcapio::LogWriter;
use crate::transport::shm::{
    ActionRecord, ShmEncoding, ShmHeader, ShmPublisher, ShmSubscriber, decode_action, hold_name,
    pose_to_wire,
};

#[derive(Debug, Clone)]
pub struct RobotOptions {
    pub camera_service: String,
    pub action_service: String,
    /// Episode i starts from the scene and start pose of seed `seed + i`.
    pub seed: u64,
    pub episodes: u64,
    pub width: u32,
    pub height: u32,
    pub jpeg_quality: u8,
    /// Send frames as raw RGB8, as a camera driver delivers them (and record them so), instead
    /// of JPEG at `jpeg_quality`, as a logged camera stream holds them.
    pub raw_frames: bool,
    pub rate_hz: f64,
    /// Frames per episode at most; the episode ends early on success.
    pub max_steps: u64,
    /// Where to write episode i's log: `{out}/episode-{i:03}.mcap`; None records nothing.
    pub out: Option<PathBuf>,
    /// How long to wait for the engine to subscribe before giving up.
    pub wait_secs: f64,
    /// End an episode when the puck reaches the target (off for benchmarks, which want a
    /// fixed number of frames).
    pub stop_on_success: bool,
    /// Wait for each frame's action before the next step instead of keeping the rate.
    pub lockstep: bool,
    /// Lockstep: how long to wait for one frame's action before giving up.
    pub action_timeout_secs: f64,
    /// How episode starts are drawn (see `ExpertOptions::start`).
    pub start: StartSpread,
    /// Execution noise: every move lands off its commanded camera position by a Gaussian
    /// of this standard deviation per axis (m), drawn from the episode's seed.
    pub noise_m: f64,
    /// The world every episode runs in.
    pub scene: SceneKind,
}

impl RobotOptions {
    /// The defaults of `dmdflow sim robot`: live rate, observable starts at twice the demos'
    /// spread, 2 mm execution noise.
    pub fn new(camera_service: &str, action_service: &str) -> RobotOptions {
        RobotOptions {
            camera_service: camera_service.to_owned(),
            action_service: action_service.to_owned(),
            seed: 0,
            episodes: 1,
            width: 320,
            height: 240,
            jpeg_quality: 90,
            raw_frames: false,
            rate_hz: 30.0,
            max_steps: 300,
            out: None,
            wait_secs: 30.0,
            stop_on_success: true,
            lockstep: false,
            action_timeout_secs: 30.0,
            start: StartSpread::Observable {
                scale: EVAL_START_SCALE,
            },
            noise_m: EXECUTION_NOISE_M,
            scene: SceneKind::PushFlat,
        }
    }

    /// Ok where every option is in its range; the first that is not, named.
    fn check(&self) -> Result<(), LiveSimError> {
        super::camera::check_rate_and_size(self.rate_hz, self.width, self.height)?;
        let option = |option, expected, found: String| {
            Err(LiveSimError::Option {
                option,
                expected,
                found,
            })
        };
        if self.episodes == 0 {
            return option("--episodes", "at least 1", "0".into());
        }
        if self.max_steps == 0 {
            return option("--max-steps", "at least 1", "0".into());
        }
        if !(self.noise_m >= 0.0 && self.noise_m.is_finite()) {
            return option(
                "--noise-m",
                "a finite number >= 0",
                self.noise_m.to_string(),
            );
        }
        if self.action_timeout_secs.is_nan() || self.action_timeout_secs <= 0.0 {
            return option(
                "the action timeout",
                "> 0 s",
                self.action_timeout_secs.to_string(),
            );
        }
        Ok(())
    }
}

/// Evaluation starts spread twice as wide as the demonstrations' (scale 1).
pub const EVAL_START_SCALE: f64 = 2.0;
/// Default execution noise per axis and move (m): a fifth of the 1 cm step.
pub const EXECUTION_NOISE_M: f64 = 0.002;
/// RNG stream of the execution noise, apart from the scene's and the start's.
const NOISE_STREAM: u64 = 30;

/// What one episode came to.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeReport {
    pub seed: u64,
    pub frames: u64,
    /// Actions received for this episode's frames (moves and holds), and watchdog holds.
    pub actions: u64,
    pub moves: u64,
    pub holds: BTreeMap<String, u64>,
    /// Frames whose action had not arrived when the next frame was due.
    pub deadline_misses: u64,
    pub success: bool,
    pub puck_to_target_m: f64,
    /// How far the puck ended from where it started (m): 0 when the policy never touched it.
    pub puck_moved_m: f64,
    /// Frame publish to action receive, over the frames that got an action (ms).
    pub latency_ms_p50: f64,
    pub latency_ms_p99: f64,
    pub latency_ms_max: f64,
    /// Runs of consecutive frames answered by a hold instead of a move (the policy's action
    /// did not come in time, came late, or was refused), in order: where an episode went on
    /// without its policy, a dead policy process for one.
    pub gaps: Vec<Gap>,
    pub log: Option<PathBuf>,
    /// Per frame, in sequence order: when it was published and its first action sent and
    /// received, on the wall clock, for `bench live`'s stage breakdown (not in the JSON).
    #[serde(skip)]
    pub frame_times: Vec<FrameTimes>,
}

/// Consecutive frames whose first answer was a hold.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Gap {
    pub first_sequence: u64,
    pub last_sequence: u64,
    pub frames: u64,
    /// Hold reason -> frames.
    pub reasons: BTreeMap<String, u64>,
    /// The longest wait of a frame of the gap for its hold, publish to receive (ms).
    pub answer_ms_max: f64,
}

/// One frame's publish and its first action's send and receive (wall clock, ns).
#[derive(Debug, Clone, Copy)]
pub struct FrameTimes {
    pub sequence: u64,
    pub published_nanos: u64,
    /// The engine's `sent_nanos` on the action, and when the robot took it in.
    pub action_sent_nanos: Option<u64>,
    pub received_nanos: Option<u64>,
}

/// All episodes.
#[derive(Debug, Clone, Serialize)]
pub struct RobotReport {
    /// "lockstep" or "live-rate".
    pub pacing: &'static str,
    pub episodes_run: u64,
    pub successes: u64,
    pub success_rate: f64,
    /// Wilson score interval of the success rate at 95%.
    pub success_rate_95: [f64; 2],
    /// Mean over episodes of the puck's final distance to the target (m).
    pub mean_final_distance_m: f64,
    pub deadline_misses: u64,
    pub frames: u64,
    pub first_seed: u64,
    pub start: StartSpread,
    pub noise_m: f64,
    /// Left out for the flat scene, so reports read as before it had a choice.
    #[serde(skip_serializing_if = "SceneKind::is_flat")]
    pub scene: SceneKind,
    pub episodes: Vec<EpisodeReport>,
}

/// The Wilson score interval for `successes` of `n` at z = 1.96 (95%); [0, 1] for n = 0.
/// Unlike the normal approximation it stays inside [0, 1] and is not empty at 0 or n.
pub fn wilson_95(successes: u64, n: u64) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let z = 1.959_963_984_540_054;
    let n = n as f64;
    let p = successes as f64 / n;
    let z2 = z * z;
    let denominator = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / denominator;
    let half = z * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / denominator;
    // At 0 (or n) successes the bound is exactly 0 (or 1); rounding would leave ~1e-17,
    // an interval that no longer contains its own rate.
    let lo = if successes == 0 {
        0.0
    } else {
        (centre - half).max(0.0)
    };
    let hi = if p >= 1.0 {
        1.0
    } else {
        (centre + half).min(1.0)
    };
    [lo, hi]
}

/// Milliseconds at quantile `q` of sorted values (nearest rank); 0 for none.
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1]
}

struct Published {
    world_from_camera: Isometry3<f64>,
    sent: Instant,
    /// When its action (the first, move or hold) arrived.
    answered_after: Option<Duration>,
    /// The first action's hold reason, if it was a hold.
    held: Option<String>,
    /// The same on the wall clock, and the engine's send time of that action.
    times: FrameTimes,
}

/// Runs the episodes; the engine must be running (or start within `wait_secs`).
pub fn run(options: &RobotOptions) -> Result<RobotReport, LiveSimError> {
    options.check()?;
    // JPEG frames are far below this; the bound is declared up front, as the transport needs.
    let max_frame = options.width as usize * options.height as usize * 3;
    let camera = ShmPublisher::open(&options.camera_service, max_frame)?;
    let actions = ShmSubscriber::open(&options.action_service)?;
    let waited = Instant::now();
    while camera.subscribers() == 0 {
        if waited.elapsed().as_secs_f64() >= options.wait_secs {
            return Err(LiveSimError::NoEngine {
                service: options.camera_service.clone(),
                wait_secs: options.wait_secs,
            });
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    if let Some(dir) = &options.out {
        std::fs::create_dir_all(dir).map_err(|source| LiveSimError::Folder {
            dir: dir.clone(),
            source,
        })?;
    }
    let mut reports = Vec::new();
    // Sequence numbers run on across episodes so a late action for an earlier episode's
    // frame is recognised and ignored.
    let mut sequence = 0u64;
    for i in 0..options.episodes {
        reports.push(episode(options, i, &camera, &actions, &mut sequence)?);
    }
    Ok(summarize(options, reports))
}

/// The report over all episodes.
fn summarize(options: &RobotOptions, episodes: Vec<EpisodeReport>) -> RobotReport {
    let n = episodes.len() as u64;
    let successes = episodes.iter().filter(|r| r.success).count() as u64;
    let distance: f64 = episodes.iter().map(|r| r.puck_to_target_m).sum();
    RobotReport {
        pacing: if options.lockstep {
            "lockstep"
        } else {
            "live-rate"
        },
        episodes_run: n,
        successes,
        success_rate: successes as f64 / n.max(1) as f64,
        success_rate_95: wilson_95(successes, n),
        mean_final_distance_m: distance / n.max(1) as f64,
        deadline_misses: episodes.iter().map(|r| r.deadline_misses).sum(),
        frames: episodes.iter().map(|r| r.frames).sum(),
        first_seed: options.seed,
        start: options.start,
        noise_m: options.noise_m,
        scene: options.scene,
        episodes,
    }
}

/// The state of one running episode.
struct Episode {
    world: Scene,
    pose: Isometry3<f64>,
    published: HashMap<u64, Published>,
    first_sequence: u64,
    report: EpisodeReport,
    log: Option<LogWriter>,
    /// Execution noise: per move, the landing point's offset from the commanded one.
    noise: SplitMix64,
    noise_m: f64,
}

impl Episode {
    /// Takes in every waiting action and applies the moves.
    fn receive(&mut self, actions: &ShmSubscriber, service: &str) -> Result<(), LiveSimError> {
        while let Some((header, payload)) = actions.receive()? {
            if header.encoding != ShmEncoding::Action {
                return Err(LiveSimError::NotActions {
                    service: service.to_owned(),
                    found: header.encoding,
                });
            }
            let record = decode_action(&payload).map_err(|source| LiveSimError::Action {
                service: service.to_owned(),
                source,
            })?;
            let Some(frame) = self.published.get_mut(&header.sequence) else {
                // A hold the engine raised on its own (no frame came, a dead camera) names
                // the latest frame it saw, possibly of this episode's first moments.
                if record.is_hold() && header.sequence + 1 >= self.first_sequence {
                    self.report.actions += 1;
                    *self.report.holds.entry(hold_name(record.hold)).or_default() += 1;
                }
                continue;
            };
            if frame.answered_after.is_none() {
                frame.answered_after = Some(frame.sent.elapsed());
                frame.held = record.is_hold().then(|| hold_name(record.hold));
                frame.times.received_nanos = Some(wall_clock_nanos());
                frame.times.action_sent_nanos = Some(header.sent_nanos);
            }
            let frame_pose = frame.world_from_camera;
            self.report.actions += 1;
            if let Some(log) = self.log.as_mut() {
                let logged = LoggedAction::new(header.stamp_nanos, header.sequence, &record);
                log.write_json(
                    action_json::TOPIC,
                    action_json::SCHEMA_NAME,
                    action_json::SCHEMA.as_bytes(),
                    &logged.to_json(),
                    header.stamp_nanos,
                )?;
            }
            if record.is_hold() {
                *self.report.holds.entry(hold_name(record.hold)).or_default() += 1;
                continue;
            }
            self.report.moves += 1;
            self.apply(&frame_pose, &record);
        }
        Ok(())
    }

    /// Moves the camera (and the fingertip, pushing the puck) to where the action says: the
    /// engine's world target where it sent one, else the step from the frame's camera.
    fn apply(&mut self, frame_pose: &Isometry3<f64>, record: &ActionRecord) {
        let commanded = record.target.map(Vector3::from).unwrap_or_else(|| {
            (frame_pose * Point3::from(Vector3::from(record.translation))).coords
        });
        let noise = Vector3::new(
            self.noise.normal(),
            self.noise.normal(),
            self.noise.normal(),
        ) * self.noise_m;
        let mut target = commanded + noise;
        // The fingertip cannot go through the table: a noisy landing below it stops on it.
        let tip_low = super::world_from_tip(&Isometry3::from_parts(
            Translation3::from(target),
            self.pose.rotation,
        ))
        .z - super::TIP_RADIUS_M;
        if tip_low < 0.0 {
            target.z -= tip_low;
        }
        let rotation = match record.rotation {
            Some(r) => frame_pose.rotation * UnitQuaternion::from_scaled_axis(Vector3::from(r)),
            None => self.pose.rotation,
        };
        let next = Isometry3::from_parts(Translation3::from(target), rotation);
        super::step(
            &mut self.world,
            super::world_from_tip(&self.pose),
            super::world_from_tip(&next),
        );
        self.pose = next;
    }

    /// Lockstep: takes in actions until frame `sequence` has its answer (a move or a hold).
    fn await_answer(
        &mut self,
        options: &RobotOptions,
        actions: &ShmSubscriber,
        sequence: u64,
    ) -> Result<(), LiveSimError> {
        let waited = Instant::now();
        let limit = Duration::from_secs_f64(options.action_timeout_secs);
        loop {
            self.receive(actions, &options.action_service)?;
            if self
                .published
                .get(&sequence)
                .is_none_or(|f| f.answered_after.is_some())
            {
                return Ok(());
            }
            if waited.elapsed() >= limit {
                return Err(LiveSimError::NoAnswer {
                    sequence,
                    service: options.action_service.clone(),
                    timeout_secs: options.action_timeout_secs,
                });
            }
            actions.wait_for_frame(Duration::from_millis(10))?;
        }
    }

    fn publish(
        &mut self,
        options: &RobotOptions,
        camera: &ShmPublisher,
        k: &super::Intrinsics,
        sequence: u64,
    ) -> Result<(), LiveSimError> {
        let rgb = render(&self.world, &self.pose, k);
        let (encoding, payload) = if options.raw_frames {
            (ShmEncoding::Rgb8, rgb)
        } else {
            let jpeg = encode_jpeg(&rgb, options.width, options.height, options.jpeg_quality)?;
            (ShmEncoding::Jpeg, jpeg)
        };
        // Latency counts from before the publish: the engine, woken by it, may answer before
        // the publish call has returned here.
        let sent = Instant::now();
        let stamp = wall_clock_nanos();
        let header = ShmHeader {
            stamp_nanos: stamp,
            sent_nanos: stamp,
            sequence,
            width: options.width,
            height: options.height,
            encoding,
            payload_len: payload.len() as u64,
            world_from_camera: Some(pose_to_wire(&self.pose)),
        };
        camera.publish(&header, &payload)?;
        self.published.insert(
            sequence,
            Published {
                world_from_camera: self.pose,
                sent,
                answered_after: None,
                held: None,
                times: FrameTimes {
                    sequence,
                    published_nanos: stamp,
                    action_sent_nanos: None,
                    received_nanos: None,
                },
            },
        );
        if let Some(log) = self.log.as_mut() {
            if self.report.frames == 0 {
                log.write(CALIBRATION_TOPIC, &calibration_msg(stamp, k), stamp, stamp)?;
            }
            // The frame as it was sent, so the offline twin replays the same pixels.
            let image = if options.raw_frames {
                Message::RawImage(RawImageMsg {
                    stamp_nanos: stamp,
                    frame_id: "camera".into(),
                    width: options.width,
                    height: options.height,
                    encoding: "rgb8".into(),
                    step: options.width * 3,
                    data: payload,
                })
            } else {
                Message::CompressedImage(CompressedImageMsg {
                    stamp_nanos: stamp,
                    frame_id: "camera".into(),
                    format: "jpeg".into(),
                    data: payload,
                })
            };
            log.write(IMAGE_TOPIC, &image, stamp, stamp)?;
            log.write(POSE_TOPIC, &pose_msg(stamp, &self.pose), stamp, stamp)?;
        }
        self.report.frames += 1;
        Ok(())
    }
}

fn episode(
    options: &RobotOptions,
    index: u64,
    camera: &ShmPublisher,
    actions: &ShmSubscriber,
    sequence: &mut u64,
) -> Result<EpisodeReport, LiveSimError> {
    let seed = options.seed + index;
    let world = Scene::new(options.scene, seed);
    let puck_start = world.puck.center_xy;
    // The first pose the expert would start from for this seed, drawn as `options.start` says.
    let expert = ExpertOptions {
        start: options.start,
        ..ExpertOptions::default()
    };
    let start = start_pose(&world, &expert, seed)?;
    let k = intrinsics(options.width, options.height);
    let log_path = options
        .out
        .as_ref()
        .map(|dir| dir.join(format!("episode-{index:03}.mcap")));
    let log = match &log_path {
        Some(path) => Some(LogWriter::create(path)?),
        None => None,
    };
    let mut ep = Episode {
        report: EpisodeReport {
            seed,
            frames: 0,
            actions: 0,
            moves: 0,
            holds: BTreeMap::new(),
            deadline_misses: 0,
            success: false,
            puck_to_target_m: world.puck_to_target_m(),
            puck_moved_m: 0.0,
            latency_ms_p50: 0.0,
            latency_ms_p99: 0.0,
            latency_ms_max: 0.0,
            gaps: Vec::new(),
            log: log_path,
            frame_times: Vec::new(),
        },
        world,
        pose: start,
        published: HashMap::new(),
        first_sequence: *sequence,
        log,
        noise: SplitMix64::derive(seed, NOISE_STREAM),
        noise_m: options.noise_m,
    };
    let period = Duration::from_secs_f64(1.0 / options.rate_hz);
    let started = Instant::now();
    for step in 0..=options.max_steps {
        if options.lockstep {
            if step > 0 {
                ep.await_answer(options, actions, *sequence - 1)?;
            }
        } else {
            let due = started + period.mul_f64(step as f64);
            // Until the next frame is due, take in and apply actions.
            loop {
                ep.receive(actions, &options.action_service)?;
                let now = Instant::now();
                if now >= due {
                    break;
                }
                // The engine's wake-up ends the wait as an action comes, so it is applied (and
                // its arrival timed) at once.
                actions.wait_for_frame(due - now)?;
            }
        }
        if (options.stop_on_success && super::success(&ep.world)) || step == options.max_steps {
            break;
        }
        ep.publish(options, camera, &k, *sequence)?;
        *sequence += 1;
    }
    let mut report = ep.report;
    // A frame's action is due one period after the frame was sent.
    report.deadline_misses = ep
        .published
        .values()
        .filter(|f| f.answered_after.is_none_or(|after| after > period))
        .count() as u64;
    report.success = super::success(&ep.world);
    report.puck_to_target_m = ep.world.puck_to_target_m();
    let [x, y] = ep.world.puck.center_xy;
    report.puck_moved_m = ((x - puck_start[0]).powi(2) + (y - puck_start[1]).powi(2)).sqrt();
    let mut latencies: Vec<f64> = ep
        .published
        .values()
        .filter_map(|f| f.answered_after)
        .map(|after| after.as_secs_f64() * 1e3)
        .collect();
    latencies.sort_by(f64::total_cmp);
    report.latency_ms_p50 = quantile(&latencies, 0.5);
    report.latency_ms_p99 = quantile(&latencies, 0.99);
    report.latency_ms_max = latencies.last().copied().unwrap_or(0.0);
    report.gaps = gaps(&ep.published);
    report.frame_times = ep.published.values().map(|f| f.times).collect();
    report.frame_times.sort_by_key(|t| t.sequence);
    if let Some(log) = ep.log {
        log.commit()?;
    }
    Ok(report)
}

/// The runs of consecutive frames whose first answer was a hold.
fn gaps(published: &HashMap<u64, Published>) -> Vec<Gap> {
    let mut sequences: Vec<u64> = published.keys().copied().collect();
    sequences.sort_unstable();
    let mut gaps: Vec<Gap> = Vec::new();
    let mut open = false;
    for sequence in sequences {
        let frame = &published[&sequence];
        let Some(reason) = frame.held.as_deref() else {
            open = false;
            continue;
        };
        let answer_ms = frame.answered_after.unwrap_or_default().as_secs_f64() * 1e3;
        match gaps.last_mut() {
            Some(gap) if open => {
                gap.last_sequence = sequence;
                gap.frames += 1;
                *gap.reasons.entry(reason.to_owned()).or_default() += 1;
                gap.answer_ms_max = gap.answer_ms_max.max(answer_ms);
            }
            _ => gaps.push(Gap {
                first_sequence: sequence,
                last_sequence: sequence,
                frames: 1,
                reasons: BTreeMap::from([(reason.to_owned(), 1)]),
                answer_ms_max: answer_ms,
            }),
        }
        open = true;
    }
    gaps
}
