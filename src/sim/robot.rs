//! `dmdflow sim robot`: the recorder's push scene as a live robot process. At a set rate it
//! renders the wrist camera, publishes the frame (JPEG, with the camera pose in the header)
//! over iceoryx2, applies the actions the engine sends back (the push dynamics included),
//! records the episode to MCAP (the published frames, poses and received actions), and reports
//! success, deadline misses and frame-to-action latency. Conventions: schemas/live.md.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use serde::Serialize;

use super::record::{
    CALIBRATION_TOPIC, IMAGE_TOPIC, POSE_TOPIC, calibration_msg, intrinsics, pose_msg,
};
use super::{ExpertOptions, Scene, encode_jpeg, push_demo, render};
use crate::clock::wall_clock_nanos;
use crate::codecs::action_json::{self, LoggedAction};
use crate::codecs::{CompressedImageMsg, Message};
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
}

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
    /// Frame publish to action receive, over the frames that got an action (ms).
    pub latency_ms_p50: f64,
    pub latency_ms_p99: f64,
    pub latency_ms_max: f64,
    pub log: Option<PathBuf>,
}

/// All episodes.
#[derive(Debug, Clone, Serialize)]
pub struct RobotReport {
    pub episodes: Vec<EpisodeReport>,
    pub success_rate: f64,
    pub deadline_misses: u64,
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
}

/// Runs the episodes; the engine must be running (or start within `wait_secs`).
pub fn run(options: &RobotOptions) -> anyhow::Result<RobotReport> {
    anyhow::ensure!(
        options.rate_hz > 0.0 && options.rate_hz.is_finite(),
        "--rate-hz must be > 0, found {}",
        options.rate_hz
    );
    anyhow::ensure!(
        (16..=4096).contains(&options.width) && (16..=4096).contains(&options.height),
        "image sides must be 16 to 4096, found {}x{}",
        options.width,
        options.height
    );
    anyhow::ensure!(options.episodes > 0, "--episodes must be at least 1");
    anyhow::ensure!(options.max_steps > 0, "--max-steps must be at least 1");
    // JPEG frames are far below this; the bound is declared up front, as the transport needs.
    let max_frame = options.width as usize * options.height as usize * 3;
    let camera = ShmPublisher::open(&options.camera_service, max_frame)?;
    let actions = ShmSubscriber::open(&options.action_service)?;
    let waited = Instant::now();
    while camera.subscribers() == 0 {
        anyhow::ensure!(
            waited.elapsed().as_secs_f64() < options.wait_secs,
            "no engine subscribed to `{}` within {} s (start `dmdflow run` with a live graph)",
            options.camera_service,
            options.wait_secs
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    if let Some(dir) = &options.out {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create the folder {}", dir.display()))?;
    }
    let mut reports = Vec::new();
    // Sequence numbers run on across episodes so a late action for an earlier episode's
    // frame is recognised and ignored.
    let mut sequence = 0u64;
    for i in 0..options.episodes {
        reports.push(episode(options, i, &camera, &actions, &mut sequence)?);
    }
    let successes = reports.iter().filter(|r| r.success).count();
    Ok(RobotReport {
        success_rate: successes as f64 / reports.len() as f64,
        deadline_misses: reports.iter().map(|r| r.deadline_misses).sum(),
        episodes: reports,
    })
}

/// The state of one running episode.
struct Episode {
    world: Scene,
    pose: Isometry3<f64>,
    published: HashMap<u64, Published>,
    first_sequence: u64,
    report: EpisodeReport,
    log: Option<LogWriter>,
}

impl Episode {
    /// Takes in every waiting action and applies the moves.
    fn receive(&mut self, actions: &ShmSubscriber, service: &str) -> anyhow::Result<()> {
        while let Some((header, payload)) = actions.receive()? {
            anyhow::ensure!(
                header.encoding == ShmEncoding::Action,
                "service `{service}`: expected action records, found {:?}",
                header.encoding
            );
            let record = decode_action(&payload)
                .map_err(|detail| anyhow::anyhow!("service `{service}`: {detail}"))?;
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
        let target = record.target.map(Vector3::from).unwrap_or_else(|| {
            (frame_pose * Point3::from(Vector3::from(record.translation))).coords
        });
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

    fn publish(
        &mut self,
        options: &RobotOptions,
        camera: &ShmPublisher,
        k: &super::Intrinsics,
        sequence: u64,
    ) -> anyhow::Result<()> {
        let rgb = render(&self.world, &self.pose, k);
        let jpeg = encode_jpeg(&rgb, options.width, options.height, options.jpeg_quality)?;
        let stamp = wall_clock_nanos();
        let header = ShmHeader {
            stamp_nanos: stamp,
            sent_nanos: stamp,
            sequence,
            width: options.width,
            height: options.height,
            encoding: ShmEncoding::Jpeg,
            payload_len: jpeg.len() as u64,
            world_from_camera: Some(pose_to_wire(&self.pose)),
        };
        camera.publish(&header, &jpeg)?;
        self.published.insert(
            sequence,
            Published {
                world_from_camera: self.pose,
                sent: Instant::now(),
                answered_after: None,
            },
        );
        if let Some(log) = self.log.as_mut() {
            if self.report.frames == 0 {
                log.write(CALIBRATION_TOPIC, &calibration_msg(stamp, k), stamp, stamp)?;
            }
            let image = Message::CompressedImage(CompressedImageMsg {
                stamp_nanos: stamp,
                frame_id: "camera".into(),
                format: "jpeg".into(),
                data: jpeg,
            });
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
) -> anyhow::Result<EpisodeReport> {
    let seed = options.seed + index;
    let world = Scene::new_push(seed);
    // The expert's first pose: a randomized start above the table, looking at the puck.
    let demo = push_demo(&world, &ExpertOptions::default(), seed)?;
    let start = demo
        .frames
        .first()
        .context("the expert's episode has no frames")?
        .world_from_camera;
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
            latency_ms_p50: 0.0,
            latency_ms_p99: 0.0,
            latency_ms_max: 0.0,
            log: log_path,
        },
        world,
        pose: start,
        published: HashMap::new(),
        first_sequence: *sequence,
        log,
    };
    let period = Duration::from_secs_f64(1.0 / options.rate_hz);
    let started = Instant::now();
    for step in 0..=options.max_steps {
        let due = started + period.mul_f64(step as f64);
        // Until the next frame is due, take in and apply actions.
        loop {
            ep.receive(actions, &options.action_service)?;
            let now = Instant::now();
            if now >= due {
                break;
            }
            std::thread::sleep((due - now).min(Duration::from_micros(500)));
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
    if let Some(log) = ep.log {
        log.commit()?;
    }
    Ok(report)
}
