//! The live commands: `sim robot` (the simulated robot process), `sim eval` (episodes against
//! an engine it starts), and `bench live` (frame-to-action latency and the transport alone).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;

use super::exit;
use crate::clock::wall_clock_nanos;
use crate::models::policy::Policy;
use crate::models::runtime::Device;
use crate::ops::action_guard;
use crate::sim::SceneKind;
use crate::sim::StartSpread;
use crate::sim::robot::{self, RobotOptions, RobotReport, quantile};
use crate::transport::shm::{ShmEncoding, ShmHeader, ShmPublisher, ShmSubscriber};

/// Options of the simulated robot process.
#[derive(Debug, Clone, Args)]
pub struct RobotArgs {
    /// The service camera frames are published on (the live graph's shm-source).
    #[arg(long, default_value = "dmdflow/camera")]
    pub camera_service: String,
    /// The service actions arrive on (the live graph's shm-sink).
    #[arg(long, default_value = "dmdflow/actions")]
    pub action_service: String,
    /// Episode i starts from the randomized scene of seed SEED + i.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 1)]
    pub episodes: u64,
    #[arg(long, default_value_t = 320)]
    pub width: u32,
    #[arg(long, default_value_t = 240)]
    pub height: u32,
    #[arg(long, default_value_t = 90)]
    pub jpeg_quality: u8,
    /// Send (and record) raw RGB8 frames, as a camera driver delivers them, instead of JPEG.
    #[arg(long)]
    pub raw_frames: bool,
    /// Camera and control rate.
    #[arg(long, default_value_t = 30.0)]
    pub rate_hz: f64,
    /// Frames per episode at most (it ends early on success).
    #[arg(long, default_value_t = 300)]
    pub max_steps: u64,
    /// Record each episode to DIR/episode-NNN.mcap (frames, poses, received actions).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Seconds to wait for the engine to subscribe.
    #[arg(long, default_value_t = 30.0)]
    pub wait_secs: f64,
    /// Wait for each frame's action before stepping (same semantics as the live rate, at the
    /// speed of inference); deadline misses are still counted against one period.
    #[arg(long)]
    pub lockstep: bool,
    /// With --lockstep: seconds to wait for one frame's action before failing.
    #[arg(long, default_value_t = 30.0)]
    pub action_timeout_secs: f64,
    /// Execution noise: each move lands off its commanded position by a Gaussian of this
    /// standard deviation per axis (m), seeded by the episode; 0 for exact execution.
    #[arg(long, default_value_t = robot::EXECUTION_NOISE_M)]
    pub noise_m: f64,
    /// Observable starts (puck and target in view) with offsets up to SCALE times the
    /// demonstrations' (`sim record --start-scale 1`).
    #[arg(long, default_value_t = robot::EVAL_START_SCALE, value_name = "SCALE")]
    pub start_scale: f64,
    /// Start anywhere over the table instead (the puck often out of view).
    #[arg(long, conflicts_with = "start_scale")]
    pub start_anywhere: bool,
    /// Run every episode its --max-steps frames instead of ending it at the first success
    /// (the judge): `success` is then the puck within the radius at the end, and each
    /// episode's `min_puck_to_target_m` still gives the judge's verdict at any radius.
    #[arg(long)]
    pub no_stop: bool,
    /// The world: push-flat (the 2 cm puck on the table) or push-3d (a 4-6 cm box to push
    /// and 2-4 static objects 5-15 cm tall beside its path; schemas/sim.md).
    #[arg(long, value_enum, default_value_t = SceneKind::PushFlat)]
    pub scene: SceneKind,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
    /// Write the report as JSON to FILE: success rate with its 95% Wilson interval,
    /// episodes, mean final distance to the target, deadline misses, and every episode.
    #[arg(long, value_name = "FILE")]
    pub report: Option<PathBuf>,
}

impl RobotArgs {
    fn options(&self) -> RobotOptions {
        RobotOptions {
            seed: self.seed,
            episodes: self.episodes,
            width: self.width,
            height: self.height,
            jpeg_quality: self.jpeg_quality,
            raw_frames: self.raw_frames,
            rate_hz: self.rate_hz,
            max_steps: self.max_steps,
            out: self.out.clone(),
            wait_secs: self.wait_secs,
            lockstep: self.lockstep,
            stop_on_success: !self.no_stop,
            action_timeout_secs: self.action_timeout_secs,
            noise_m: self.noise_m,
            scene: self.scene,
            start: if self.start_anywhere {
                StartSpread::Anywhere
            } else {
                StartSpread::Observable {
                    scale: self.start_scale,
                }
            },
            ..RobotOptions::new(&self.camera_service, &self.action_service)
        }
    }

    /// Prints the report and writes it to `--report` when given.
    fn finish(&self, report: &RobotReport) -> anyhow::Result<()> {
        print_robot_report(report, self.json)?;
        if let Some(path) = &self.report {
            if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir)
                    .with_context(|| format!("cannot create the folder {}", dir.display()))?;
            }
            let text = serde_json::to_string_pretty(report)? + "\n";
            crate::output::write_atomic(path, text.as_bytes())
                .with_context(|| format!("writing the report {}", path.display()))?;
        }
        Ok(())
    }
}

fn print_robot_report(report: &RobotReport, json: bool) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(report)?);
        return Ok(());
    }
    for e in &report.episodes {
        let holds: Vec<String> = e.holds.iter().map(|(k, v)| format!("{k} {v}")).collect();
        println!(
            "episode seed {}: {} after {} frames, puck {:.3} m from target; {} actions ({} moves, holds: {}); {} deadline misses; latency p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms",
            e.seed,
            if e.success { "success" } else { "failure" },
            e.frames,
            e.puck_to_target_m,
            e.actions,
            e.moves,
            if holds.is_empty() {
                "none".to_owned()
            } else {
                holds.join(", ")
            },
            e.deadline_misses,
            e.latency_ms_p50,
            e.latency_ms_p99,
            e.latency_ms_max
        );
    }
    println!(
        "success rate {:.2} (95% interval {:.2} to {:.2}; {} of {} episodes, {}), mean final distance {:.3} m, {} deadline misses in all",
        report.success_rate,
        report.success_rate_95[0],
        report.success_rate_95[1],
        report.successes,
        report.episodes_run,
        report.pacing,
        report.mean_final_distance_m,
        report.deadline_misses
    );
    Ok(())
}

pub fn sim_robot(args: &RobotArgs) -> anyhow::Result<u8> {
    let report = robot::run(&args.options())?;
    args.finish(&report)?;
    Ok(exit::OK)
}

/// Options of `sim eval`.
#[derive(Debug, Clone, Args)]
pub struct EvalArgs {
    /// The live graph to run (its services must match the robot's).
    #[arg(long, default_value = "graphs/live.toml")]
    pub graph: PathBuf,
    /// Override a parameter of the graph: NODE.PARAM=VALUE.
    #[arg(long = "set", value_name = "NODE.PARAM=VALUE")]
    pub set: Vec<String>,
    /// Evaluate a policy that needs no training instead of the graph's, a floor for the
    /// trained ones: `constant-push` (always forward along the camera's optical axis) or
    /// `random` (a uniform direction per frame, from the episode's seed). No engine runs and
    /// nothing is rendered; the graph's `action-guard` node (with --set) bounds the floor's
    /// actions as it bounds a policy's, and the episodes, noise and judge are the robot's.
    #[arg(long, value_enum)]
    pub floor: Option<FloorArg>,
    #[command(flatten)]
    pub robot: RobotArgs,
}

/// `sim eval --floor`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum FloorArg {
    ConstantPush,
    Random,
}

/// The bounds of `graph`'s one `action-guard` node, with the `--set`s aimed at it. Read from
/// the file rather than by loading the graph, which would open its policy's model.
fn guard_bounds(graph: &Path, set: &[String]) -> anyhow::Result<action_guard::Bounds> {
    let text = std::fs::read_to_string(graph)
        .with_context(|| format!("reading the graph {}", graph.display()))?;
    let table: toml::Table =
        toml::from_str(&text).with_context(|| format!("{} is not TOML", graph.display()))?;
    let nodes = table.get("nodes").and_then(toml::Value::as_table);
    let guards: Vec<(&String, &toml::Value)> = nodes
        .into_iter()
        .flatten()
        .filter(|(_, node)| node.get("op").and_then(toml::Value::as_str) == Some("action-guard"))
        .collect();
    let [(name, node)] = guards.as_slice() else {
        anyhow::bail!(
            "--floor: {} has {} action-guard nodes, and the floor's actions need exactly one to bound them",
            graph.display(),
            guards.len()
        );
    };
    let mut params = node.as_table().cloned().unwrap_or_default();
    for key in ["op", "inputs", "process", "workers"] {
        params.remove(key);
    }
    for text in set {
        let o = crate::graph::Override::parse(text)?;
        if &o.target == *name {
            params.insert(o.key, o.value);
        }
    }
    let config: action_guard::ActionGuardConfig = toml::Value::Table(params)
        .try_into()
        .with_context(|| format!("{}: node {name} (action-guard)", graph.display()))?;
    Ok(action_guard::Bounds::of(&config))
}

/// `sim eval --floor`: the floor's episodes through the graph's guard, no engine.
fn eval_floor(args: &EvalArgs, floor: FloorArg) -> anyhow::Result<u8> {
    let bounds = guard_bounds(&args.graph, &args.set)?;
    let floor = match floor {
        FloorArg::ConstantPush => robot::Floor::ConstantPush,
        FloorArg::Random => robot::Floor::Random,
    };
    let guard = |action: &crate::frame::Action, pose: &nalgebra::Isometry3<f64>| {
        action_guard::limit(action, Some(pose), &bounds)
    };
    let report = robot::run_floor(&args.robot.options(), floor, &guard)?;
    args.robot.finish(&report)?;
    Ok(exit::OK)
}

/// The engine as a child process running `graph`: `dmdflow run GRAPH`, or `dmdflow up GRAPH`
/// for a graph placed in several processes (each supervised, restarted by its policy);
/// killed if still running when dropped (a supervisor's processes die with it).
struct Engine {
    child: Child,
    /// The processes `dmdflow up` runs; empty for one `dmdflow run`.
    processes: Vec<String>,
}

/// The processes of `graph` (after `set`) when it is placed in more than one; empty when it
/// is not, or does not load (then `dmdflow run` says why).
fn placement(graph: &Path, set: &[String]) -> Vec<String> {
    let overrides: Result<Vec<_>, _> = set
        .iter()
        .map(|s| crate::graph::Override::parse(s))
        .collect();
    let Ok(overrides) = overrides else {
        return Vec::new();
    };
    match crate::graph::load(graph, &overrides) {
        Ok(g) if g.is_placed() => g.processes.iter().map(|p| p.name.clone()).collect(),
        _ => Vec::new(),
    }
}

/// How a placed graph is run: as its processes say (`dmdflow up`), or all in one process
/// (`dmdflow run`). A graph without processes runs in one either way.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Placement {
    Placed,
    OneProcess,
}

impl Engine {
    fn start(graph: &Path, set: &[String]) -> anyhow::Result<Engine> {
        Engine::start_with(graph, set, &[], None, Placement::Placed)
    }

    /// `dmdflow up GRAPH` for a placed graph (`run` for one not placed, or for
    /// `Placement::OneProcess`) with `run_args` after the graph, under `taskset -c CPUS` if
    /// given.
    fn start_with(
        graph: &Path,
        set: &[String],
        run_args: &[&std::ffi::OsStr],
        cpus: Option<&str>,
        placement_wanted: Placement,
    ) -> anyhow::Result<Engine> {
        let exe = std::env::current_exe().context("finding the dmdflow executable")?;
        let mut command = match cpus {
            Some(cpus) => {
                let mut c = Command::new("taskset");
                c.arg("-c").arg(cpus).arg(exe);
                c
            }
            None => Command::new(exe),
        };
        let processes = match placement_wanted {
            Placement::Placed => placement(graph, set),
            Placement::OneProcess => Vec::new(),
        };
        let how = if processes.is_empty() { "run" } else { "up" };
        command.arg(how).arg(graph).args(run_args);
        for s in set {
            command.arg("--set").arg(s);
        }
        let child = command
            .stdin(Stdio::null())
            .spawn()
            .with_context(|| format!("starting the engine on {}", graph.display()))?;
        Ok(Engine { child, processes })
    }

    /// Where the engine's metrics are, given `--metrics FILE`: one file, or one per process.
    fn metrics_files(&self, file: &Path) -> Vec<PathBuf> {
        if self.processes.is_empty() {
            return vec![file.to_owned()];
        }
        self.processes
            .iter()
            .map(|p| super::up::process_metrics_path(file, p))
            .collect()
    }

    /// Waits for the engine to end by itself (its source's idle timeout); its exit code.
    fn wait(mut self, limit: Duration) -> anyhow::Result<Option<i32>> {
        let until = Instant::now() + limit;
        while Instant::now() < until {
            if let Some(status) = self.child.try_wait()? {
                return Ok(status.code());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        anyhow::bail!(
            "the engine did not stop within {} s of the last frame",
            limit.as_secs()
        )
    }
}

impl Drop for Engine {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

pub fn sim_eval(args: &EvalArgs) -> anyhow::Result<u8> {
    if let Some(floor) = args.floor {
        return eval_floor(args, floor);
    }
    let engine = Engine::start(&args.graph, &args.set)?;
    let report = robot::run(&args.robot.options())?;
    args.robot.finish(&report)?;
    match engine.wait(Duration::from_secs(30))? {
        Some(0) => Ok(exit::OK),
        Some(code) => {
            eprintln!("the engine exited with code {code} (see its report above)");
            Ok(u8::try_from(code).unwrap_or(exit::ERROR))
        }
        None => Ok(exit::ERROR),
    }
}

/// Options of `bench live`.
#[derive(Debug, Clone, Args)]
pub struct BenchLiveArgs {
    /// The live graph (camera shm-source ... shm-sink).
    #[arg(long, default_value = "graphs/live.toml")]
    pub graph: PathBuf,
    #[arg(long = "set", value_name = "NODE.PARAM=VALUE")]
    pub set: Vec<String>,
    /// The policy model, timed on its own beside the loop (the graph's policy-infer model).
    #[arg(long, default_value = "out/models/policy_resnet18.onnx")]
    pub model: PathBuf,
    /// ONNX Runtime threads, for the policy in the graph (`policy.threads`) and alone.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Camera frame size the simulated robot renders and sends.
    #[arg(long, default_value_t = 320)]
    pub width: u32,
    #[arg(long, default_value_t = 240)]
    pub height: u32,
    /// The camera sends raw RGB8 frames (a camera driver's) instead of JPEG (a log's): the
    /// engine then has no JPEG to decode.
    #[arg(long)]
    pub raw_frames: bool,
    /// Frames through the whole loop.
    #[arg(long, default_value_t = 3000)]
    pub frames: u64,
    #[arg(long, default_value_t = 30.0)]
    pub rate_hz: f64,
    /// Frames per size for the transport-alone measurement.
    #[arg(long, default_value_t = 500)]
    pub transport_frames: u64,
    /// Calls of the policy timed alone.
    #[arg(long, default_value_t = 200)]
    pub inference_calls: usize,
    /// The service the simulated camera publishes on (the graph's shm-source `service`).
    #[arg(long, default_value = "dmdflow/camera")]
    pub camera_service: String,
    /// The service actions come back on (the graph's shm-sink `service`).
    #[arg(long, default_value = "dmdflow/actions")]
    pub action_service: String,
    /// Write the results as JSON here.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Run a placed graph only this way; by default a placed graph runs both ways, one
    /// process first, and the cost of placement is printed.
    #[arg(long, value_enum)]
    pub placement: Option<Placement>,
    /// Run the engine (and so the policy) under `taskset -c CPUS`; start the bench itself
    /// under `taskset` on other cores to keep the camera apart: `taskset -c 1 dmdflow bench
    /// live --engine-cpus 0 --threads 1`.
    #[arg(long, value_name = "CPUS")]
    pub engine_cpus: Option<String>,
}

#[derive(Debug, Clone, serde::Serialize)]
struct Latency {
    samples: usize,
    p50_ms: f64,
    p99_ms: f64,
    max_ms: f64,
}

impl Latency {
    fn of(mut ms: Vec<f64>) -> Latency {
        ms.sort_by(f64::total_cmp);
        Latency {
            samples: ms.len(),
            p50_ms: quantile(&ms, 0.5),
            p99_ms: quantile(&ms, 0.99),
            max_ms: ms.last().copied().unwrap_or(0.0),
        }
    }
}

/// Send to receive for frames of `bytes` bytes, `frames` of them at 200 Hz, one process, two
/// threads: the subscriber reads the first and last byte in place (nothing is copied). Also
/// the publisher's one write of the frame into shared memory, which grows with the size.
fn transport_latency(bytes: usize, frames: u64) -> anyhow::Result<(Latency, Latency)> {
    let service = format!("dmdflow/bench/transport/{}/{bytes}", std::process::id());
    let publisher = ShmPublisher::open(&service, bytes)?;
    let subscriber = ShmSubscriber::open(&service)?;
    let done = Arc::new(AtomicBool::new(false));
    let reader = {
        let done = done.clone();
        std::thread::Builder::new()
            .name("bench-subscriber".into())
            .spawn(move || -> anyhow::Result<Vec<f64>> {
                let mut ms = Vec::new();
                let mut touched = 0u64;
                while !done.load(Ordering::SeqCst) {
                    match subscriber.receive()? {
                        Some((header, payload)) => {
                            let now = wall_clock_nanos();
                            touched +=
                                u64::from(payload[0]) + u64::from(payload[payload.len() - 1]);
                            ms.push(now.saturating_sub(header.sent_nanos) as f64 / 1e6);
                        }
                        // As the engine's hops do: woken by the publisher's notification.
                        None => subscriber.wait_for_frame(Duration::from_millis(10))?,
                    }
                }
                std::hint::black_box(touched);
                Ok(ms)
            })?
    };
    let period = Duration::from_millis(5);
    // The camera's own frame buffer, written once into shared memory per frame.
    let mut frame = vec![1u8; bytes];
    let mut write_ms = Vec::new();
    for sequence in 0..frames {
        let header = ShmHeader {
            stamp_nanos: wall_clock_nanos(),
            sent_nanos: 0,
            sequence,
            width: 0,
            height: 0,
            encoding: ShmEncoding::Mono8,
            payload_len: bytes as u64,
            world_from_camera: None,
        };
        frame[0] = sequence as u8;
        let t = Instant::now();
        let written = publisher.write(&header, &frame)?;
        write_ms.push(t.elapsed().as_secs_f64() * 1e3);
        // Let the write's memory traffic settle, the same for every size, so the figure is
        // the transport's alone (the write is reported beside it).
        std::thread::sleep(Duration::from_millis(1));
        written.send()?;
        std::thread::sleep(period);
    }
    std::thread::sleep(Duration::from_millis(50));
    done.store(true, Ordering::SeqCst);
    let ms = reader
        .join()
        .map_err(|_| anyhow::anyhow!("the subscriber thread panicked"))??;
    Ok((Latency::of(ms), Latency::of(write_ms)))
}

/// The policy's own inference time on one camera frame, called directly.
fn inference_latency(model: &Path, threads: usize, frames: usize) -> anyhow::Result<Latency> {
    let mut policy = Policy::open(
        model,
        Device::Cpu,
        threads,
        crate::models::runtime::IdleThreads::Sleep,
    )
    .with_context(|| {
        format!(
            "opening {} (make it with fixtures/models/make_models.py)",
            model.display()
        )
    })?;
    let scene = crate::sim::Scene::new_push(0);
    let k = crate::sim::record::intrinsics(320, 240);
    let pose = crate::sim::camera_pose(&nalgebra::Point3::new(-0.1, 0.0, 0.2), 0.0, 1.0);
    let rgb = crate::sim::render(&scene, &pose, &k);
    // The model's own preprocessing (its input size and statistics), as policy-infer uses it.
    let mut input = Vec::new();
    policy.preprocessing().apply(&rgb, 320, 240, &mut input)?;
    let mut ms = Vec::new();
    for i in 0..frames + 5 {
        let t = Instant::now();
        let (out, _) = policy.run(&input, 1)?;
        std::hint::black_box(out);
        if i >= 5 {
            ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(Latency::of(ms))
}

pub fn bench_live(args: &BenchLiveArgs) -> anyhow::Result<u8> {
    eprintln!(
        "transport alone: {} frames each of 64 KiB and 6 MiB",
        args.transport_frames
    );
    let (small, small_write) = transport_latency(64 << 10, args.transport_frames)?;
    let (large, large_write) = transport_latency(6 << 20, args.transport_frames)?;
    let ratio = large.p50_ms / small.p50_ms.max(1e-9);
    println!(
        "transport 64 KiB: p50 {:.4} ms, p99 {:.4} ms, max {:.4} ms",
        small.p50_ms, small.p99_ms, small.max_ms
    );
    println!(
        "transport 6 MiB:  p50 {:.4} ms, p99 {:.4} ms, max {:.4} ms  (6 MiB / 64 KiB p50: {ratio:.2}x)",
        large.p50_ms, large.p99_ms, large.max_ms
    );
    println!(
        "the publisher's one write into shared memory: p50 {:.3} ms (64 KiB), {:.3} ms (6 MiB)",
        small_write.p50_ms, large_write.p50_ms
    );
    let inference = inference_latency(&args.model, args.threads, args.inference_calls)?;
    println!(
        "policy inference alone (ONNX Runtime, 1 frame, {} threads): p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
        args.threads, inference.p50_ms, inference.p99_ms, inference.max_ms
    );
    let placed = !placement(&args.graph, &args.set).is_empty();
    let ways: Vec<Placement> = match (args.placement, placed) {
        (Some(only), _) => vec![only],
        (None, true) => vec![Placement::OneProcess, Placement::Placed],
        (None, false) => vec![Placement::OneProcess],
    };
    let mut loops = Vec::new();
    for way in ways {
        let run = closed_loop(args, way)?;
        println!(
            "loop / inference p50: {:.2}x",
            run.episode.latency_ms_p50 / inference.p50_ms.max(1e-9)
        );
        loops.push(run);
    }
    if let [one, placed] = loops.as_slice() {
        print_placement_cost(one, placed);
    }
    if let Some(path) = &args.json {
        let json = serde_json::json!({
            "transport_64k": small,
            "transport_6m": large,
            "transport_ratio_p50": ratio,
            "write_64k": small_write,
            "write_6m": large_write,
            "inference": inference,
            "rate_hz": args.rate_hz,
            "loops": loops,
            "engine_cpus": args.engine_cpus,
        });
        crate::output::write_atomic(path, serde_json::to_string_pretty(&json)?.as_bytes())
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(exit::OK)
}

/// One closed loop of `bench live`: the graph run one way against the simulated robot.
#[derive(Debug, serde::Serialize)]
struct LoopRun {
    placement: Placement,
    #[serde(rename = "loop")]
    episode: robot::EpisodeReport,
    /// The engine's CPU time (user + system, every process of it) per frame sent.
    cpu_ms_per_frame: f64,
    stages: Stages,
}

/// The engine started on `args.graph` as `placement` says, the robot's frames through it,
/// and where the time went.
fn closed_loop(args: &BenchLiveArgs, placement: Placement) -> anyhow::Result<LoopRun> {
    eprintln!(
        "closed loop ({}): {} frames at {} Hz through {}",
        placement_name(placement),
        args.frames,
        args.rate_hz,
        args.graph.display()
    );
    let mut set = vec![format!("policy.threads={}", args.threads)];
    set.extend(args.set.iter().cloned());
    let metrics =
        std::env::temp_dir().join(format!("dmdflow-bench-live-{}.json", std::process::id()));
    let run_args = [
        std::ffi::OsStr::new("--metrics"),
        metrics.as_os_str(),
        std::ffi::OsStr::new("--stamp-frames"),
    ];
    let cpu_before = children_cpu_ms();
    let engine = Engine::start_with(
        &args.graph,
        &set,
        &run_args,
        args.engine_cpus.as_deref(),
        placement,
    )?;
    let options = RobotOptions {
        width: args.width,
        height: args.height,
        rate_hz: args.rate_hz,
        max_steps: args.frames,
        wait_secs: 60.0,
        stop_on_success: false,
        raw_frames: args.raw_frames,
        ..RobotOptions::new(&args.camera_service, &args.action_service)
    };
    let report = robot::run(&options)?;
    let Some(episode) = report.episodes.into_iter().next() else {
        anyhow::bail!("the simulated robot ran no episode");
    };
    println!(
        "frame publish to action receive ({}): p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms over {} frames; {} deadline misses; holds {:?}",
        placement_name(placement),
        episode.latency_ms_p50,
        episode.latency_ms_p99,
        episode.latency_ms_max,
        episode.frames,
        episode.deadline_misses,
        episode.holds
    );
    let metrics_files = engine.metrics_files(&metrics);
    engine.wait(Duration::from_secs(30))?;
    // The engine and all of its processes have been waited for: their CPU time is counted.
    let cpu_ms_per_frame = (children_cpu_ms() - cpu_before) / episode.frames.max(1) as f64;
    let stages = stage_breakdown(&metrics_files, &episode.frame_times);
    for file in &metrics_files {
        let _ = std::fs::remove_file(file);
    }
    let stages = stages?;
    print_stages(&stages, args.engine_cpus.as_deref());
    println!("engine CPU per frame: {cpu_ms_per_frame:.2} ms");
    Ok(LoopRun {
        placement,
        episode,
        cpu_ms_per_frame,
        stages,
    })
}

fn placement_name(placement: Placement) -> &'static str {
    match placement {
        Placement::Placed => "placed in its processes",
        Placement::OneProcess => "one process",
    }
}

/// User and system CPU time of this process's children that have ended and been waited for.
fn children_cpu_ms() -> f64 {
    // SAFETY: getrusage writes one rusage into the zeroed struct it is handed.
    let usage = unsafe {
        let mut usage: libc::rusage = std::mem::zeroed();
        libc::getrusage(libc::RUSAGE_CHILDREN, &mut usage);
        usage
    };
    let ms = |t: libc::timeval| t.tv_sec as f64 * 1e3 + t.tv_usec as f64 / 1e3;
    ms(usage.ru_utime) + ms(usage.ru_stime)
}

/// What placing the graph in its processes costs against one process, same robot and rate.
fn print_placement_cost(one: &LoopRun, placed: &LoopRun) {
    let (a, b) = (&one.episode, &placed.episode);
    println!("placed against one process:");
    println!(
        "  latency p50 {:.2} vs {:.2} ms ({:+.2} ms, {:.2}x), p99 {:.2} vs {:.2} ms ({:+.2} ms, {:.2}x), max {:.2} vs {:.2} ms",
        b.latency_ms_p50,
        a.latency_ms_p50,
        b.latency_ms_p50 - a.latency_ms_p50,
        b.latency_ms_p50 / a.latency_ms_p50.max(1e-9),
        b.latency_ms_p99,
        a.latency_ms_p99,
        b.latency_ms_p99 - a.latency_ms_p99,
        b.latency_ms_p99 / a.latency_ms_p99.max(1e-9),
        b.latency_ms_max,
        a.latency_ms_max,
    );
    println!(
        "  deadline misses {} vs {}; engine CPU per frame {:.2} vs {:.2} ms ({:.2}x)",
        b.deadline_misses,
        a.deadline_misses,
        placed.cpu_ms_per_frame,
        one.cpu_ms_per_frame,
        placed.cpu_ms_per_frame / one.cpu_ms_per_frame.max(1e-9),
    );
}

/// Where each frame's time went, per stage, over the frames that got an action.
#[derive(Debug, Clone, serde::Serialize)]
struct Stages {
    frames: usize,
    /// (stage, latency) in the order a frame passes them.
    stages: Vec<(&'static str, Latency)>,
    /// Publish to the engine sending the action, less the policy node's own time: what the
    /// engine itself adds (the camera-to-engine transport, a few microseconds, included).
    engine: Latency,
}

/// The engine's stamps (per node, from its metrics: one file, or one per process of a placed
/// graph, all on the wall clock) joined with the robot's per frame.
fn stage_breakdown(metrics: &[PathBuf], frames: &[robot::FrameTimes]) -> anyhow::Result<Stages> {
    use std::collections::BTreeMap;
    let mut nodes = Vec::new();
    for file in metrics {
        let text = std::fs::read_to_string(file)
            .with_context(|| format!("reading the engine's metrics {}", file.display()))?;
        let report: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("parsing the engine's metrics {}", file.display()))?;
        nodes.extend(report["nodes"].as_array().into_iter().flatten().cloned());
    }
    // Per operator: sequence -> (taken, done) of its first frame of that sequence (a proxy
    // of another process's node has its own operator name, so each stage is its own node's).
    let mut by_op: BTreeMap<String, BTreeMap<u64, (Option<u64>, u64)>> = BTreeMap::new();
    for node in &nodes {
        let op = node["op"].as_str().unwrap_or_default().to_owned();
        let stamps: Vec<crate::transport::Stamp> =
            serde_json::from_value(node["stamps"].clone()).unwrap_or_default();
        let entry = by_op.entry(op).or_default();
        for s in stamps {
            entry
                .entry(s.sequence)
                .or_insert((s.taken_nanos, s.done_nanos));
        }
    }
    let at = |op: &str, seq: u64| by_op.get(op).and_then(|m| m.get(&seq)).copied();
    let ms = |from: u64, to: u64| to.saturating_sub(from) as f64 / 1e6;
    let names = [
        "camera -> engine (shm-source: transport + poll)",
        "decode",
        "hand-off to the policy",
        "policy-infer (preprocessing + network)",
        "action-guard (with its hand-off)",
        "shm-sink (with its hand-off)",
        "engine -> robot (transport)",
        "whole loop",
    ];
    let mut columns: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
    let mut engine = Vec::new();
    for f in frames {
        let (Some(received), Some(sent)) = (f.received_nanos, f.action_sent_nanos) else {
            continue;
        };
        let seq = f.sequence;
        let (
            Some((_, camera)),
            Some((_, decoded)),
            Some((Some(policy_taken), inferred)),
            Some((_, guarded)),
            Some((_, sunk)),
        ) = (
            at("shm-source", seq),
            at("decode", seq),
            at("policy-infer", seq),
            at("action-guard", seq),
            at("shm-sink", seq),
        )
        else {
            continue;
        };
        let row = [
            ms(f.published_nanos, camera),
            ms(camera, decoded),
            ms(decoded, policy_taken),
            ms(policy_taken, inferred),
            ms(inferred, guarded),
            ms(guarded, sunk),
            ms(sent, received),
            ms(f.published_nanos, received),
        ];
        for (column, v) in columns.iter_mut().zip(row) {
            column.push(v);
        }
        engine.push(ms(f.published_nanos, sent) - ms(policy_taken, inferred));
    }
    anyhow::ensure!(
        !engine.is_empty(),
        "no frame of the loop has a stamp at every stage in {}",
        metrics
            .iter()
            .map(|m| m.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(Stages {
        frames: engine.len(),
        stages: names
            .into_iter()
            .zip(columns.into_iter().map(Latency::of))
            .collect(),
        engine: Latency::of(engine),
    })
}

fn print_stages(stages: &Stages, engine_cpus: Option<&str>) {
    let where_ = engine_cpus.map_or_else(
        || "engine and camera sharing the cores".to_owned(),
        |c| format!("engine on cpus {c}, the camera apart"),
    );
    println!(
        "per stage, over {} frames with an action ({where_}):",
        stages.frames
    );
    for (name, l) in &stages.stages {
        println!(
            "  {name:48} p50 {:7.3} ms  p99 {:7.3} ms  max {:7.3} ms",
            l.p50_ms, l.p99_ms, l.max_ms
        );
    }
    let e = &stages.engine;
    println!(
        "  {:48} p50 {:7.3} ms  p99 {:7.3} ms  max {:7.3} ms",
        "engine's own share (loop - policy - transport)", e.p50_ms, e.p99_ms, e.max_ms
    );
}
