//! The closed loop across real processes: `dmdflow sim robot` publishes camera frames over
//! iceoryx2 and applies actions, the engine runs graphs/live.toml between them. Also the live
//! graph against its offline twin, and what happens when a process dies.

use crate::support;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use dmdflow::codecs::action_json::LoggedAction;
use dmdflow::transport::shm::{ShmEncoding, ShmSubscriber, decode_action, hold_code};
use support::KillOnDrop;
use support::pace::live_pace;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

struct Services {
    camera: String,
    actions: String,
}

fn services(test: &str) -> Services {
    let id = std::process::id();
    Services {
        camera: format!("dmdflow/test/{test}/camera/{id}"),
        actions: format!("dmdflow/test/{test}/actions/{id}"),
    }
}

/// `dmdflow run graphs/live.toml` on the test's services and the test policy, with the
/// guard's deadline at this machine's pace.
fn engine(services: &Services, metrics: &Path, extra: &[&str]) -> KillOnDrop {
    let model = support::models_dir().join("policy_resnet18.onnx");
    let mut command = Command::new(env!("CARGO_BIN_EXE_dmdflow"));
    command
        .arg("--quiet")
        .arg("run")
        .arg(repo().join("graphs/live.toml"))
        .args(["--set", &format!("camera.service={}", services.camera)])
        .args(["--set", &format!("robot.service={}", services.actions)])
        .args(["--set", &format!("policy.model={}", model.display())])
        .args([
            "--set",
            &format!("guard.deadline_ms={}", live_pace().deadline_ms),
        ])
        .arg("--metrics")
        .arg(metrics);
    if !extra.iter().any(|e| e.starts_with("camera.idle_secs=")) {
        // The engine ends when the camera falls silent; at a slow pace a period must not
        // count as silence.
        let idle_secs = f64::max(1.0, 6.0 / live_pace().rate_hz);
        command.args(["--set", &format!("camera.idle_secs={idle_secs}")]);
    }
    for e in extra {
        command.args(["--set", e]);
    }
    KillOnDrop(
        command
            .stdin(Stdio::null())
            .spawn()
            .expect("start the engine"),
    )
}

fn robot(services: &Services, args: &[&str]) -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_dmdflow"));
    command
        // Small frames keep rendering cheap in the test build; the policy resizes anyway.
        .args([
            "sim", "robot", "--json", "--width", "160", "--height", "120",
        ])
        .args(["--camera-service", &services.camera])
        .args(["--action-service", &services.actions])
        .args(args);
    command
}

/// The actions logged on /actions in an MCAP file.
fn logged_actions(path: &Path) -> Vec<LoggedAction> {
    let bytes = std::fs::read(path).unwrap();
    mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| m.unwrap())
        .filter(|m| m.channel.topic == "/actions")
        .map(|m| serde_json::from_slice(&m.data).unwrap())
        .collect()
}

/// One episode of the robot at the machine's pace against a running engine, recorded to `dir`;
/// its report.
fn record_episode(services: &Services, dir: &Path, args: &[&str]) -> serde_json::Value {
    let rate = live_pace().rate_hz.to_string();
    let out = robot(
        services,
        &["--rate-hz", &rate, "--out", dir.to_str().unwrap()],
    )
    .args(args)
    .output()
    .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Runs the offline twin (graphs/replay.toml) on a recorded episode and checks that it gives
/// one action per recorded frame and, for every move the robot received live, the same
/// action bit for bit (the same frame bytes, decode, model and guard).
fn replay_gives_the_live_moves(episode_log: &Path, dir: &Path, frames: usize) {
    let replayed = dir.join("replayed.mcap");
    let model = support::models_dir().join("policy_resnet18.onnx");
    let replay = Command::new(env!("CARGO_BIN_EXE_dmdflow"))
        .arg("--quiet")
        .arg("run")
        .arg(repo().join("graphs/replay.toml"))
        .args([
            "--set",
            &format!("camera.paths=[\"{}\"]", episode_log.display()),
        ])
        .args(["--set", &format!("robot.path={}", replayed.display())])
        .args(["--set", &format!("policy.model={}", model.display())])
        .output()
        .unwrap();
    assert!(
        replay.status.success(),
        "{}",
        String::from_utf8_lossy(&replay.stderr)
    );
    let live = logged_actions(episode_log);
    let offline = logged_actions(&replayed);
    assert_eq!(offline.len(), frames, "one action per recorded frame");
    let mut compared = 0;
    for a in live.iter().filter(|a| a.record.hold == 0) {
        let b = offline
            .iter()
            .find(|b| b.stamp_nanos == a.stamp_nanos)
            .unwrap_or_else(|| panic!("no offline action for frame {}", a.sequence));
        let fields = |r: &LoggedAction| {
            (
                r.record.translation,
                r.record.target,
                r.record.step_clipped,
                r.record.workspace_clipped,
            )
        };
        assert_eq!(fields(a), fields(b), "frame {}", a.sequence);
        compared += 1;
    }
    assert!(compared >= 5, "only {compared} live moves to compare");
}

fn wait_with_limit(child: &mut Child, limit: Duration) -> std::process::ExitStatus {
    let until = Instant::now() + limit;
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        if Instant::now() > until {
            let _ = child.kill();
            panic!("process did not end within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
#[allow(
    clippy::too_many_lines,
    reason = "one end-to-end scenario, read top to bottom"
)]
fn closed_loop_at_the_machines_pace_then_the_offline_twin_gives_the_same_actions() {
    let _one = support::one_realtime_loop();
    let dir = tempfile::tempdir().unwrap();
    let s = services("loop");
    let metrics = dir.path().join("metrics.json");
    let mut engine = engine(&s, &metrics, &[]);
    let report = record_episode(&s, dir.path(), &["--max-steps", "60", "--seed", "3"]);
    let episode = &report["episodes"][0];
    // A full episode (the untrained policy does not reach the target).
    assert_eq!(episode["frames"], 60, "{report:#}");
    assert!(episode["deadline_misses"].is_u64(), "{report:#}");
    // Moves arrive (how many depends on the machine's load: late frames hold, counted).
    assert!(episode["moves"].as_u64().unwrap() >= 5, "{report:#}");
    assert_eq!(
        episode["actions"].as_u64().unwrap(),
        episode["moves"].as_u64().unwrap()
            + episode["holds"]
                .as_object()
                .unwrap()
                .values()
                .map(|v| v.as_u64().unwrap())
                .sum::<u64>()
    );
    assert!(episode["latency_ms_p50"].as_f64().unwrap() > 0.0);
    let status = wait_with_limit(&mut engine, Duration::from_secs(30));
    // The exit code follows the engine's own report: 3 exactly when it counted skips (a
    // loaded machine makes frames late or malformed), else 0.
    let engine_metrics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&metrics).unwrap()).unwrap();
    let skipped: u64 = engine_metrics["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|n| n["skipped"].as_object().unwrap().values())
        .map(|s| s["count"].as_u64().unwrap())
        .sum();
    let expected = if skipped > 0 { 3 } else { 0 };
    assert_eq!(
        status.code(),
        Some(expected),
        "engine: {status}, {skipped} skipped"
    );

    // The same frames through the offline twin.
    let episode_log = dir.path().join("episode-000.mcap");
    replay_gives_the_live_moves(&episode_log, dir.path(), 60);
    // Reading "every topic" of the episode reads its frames and leaves the /actions records
    // (dmdflow's own JSON) to those who want them.
    let every = format!(
        "[nodes.log]\nop = \"mcap-source\"\npaths = [\"{}\"]\n\
         [nodes.out]\nop = \"discard\"\ninputs.frames = \"log.images\"\n",
        episode_log.display()
    );
    if let Err(report) =
        dmdflow::graph::validate("every.toml", &every, &dir.path().join("every.toml"), &[])
    {
        panic!("{}", report.render_plain());
    }
}

/// A camera driver's raw RGB8 frames go through the same live graph (decode's raw input, no
/// JPEG to decode), are recorded as raw images, and the offline twin replays them to the same
/// actions bit for bit.
#[test]
fn raw_frames_run_the_same_graph_and_the_offline_twin_replays_them_bit_for_bit() {
    let _one = support::one_realtime_loop();
    let dir = tempfile::tempdir().unwrap();
    let s = services("raw");
    let mut engine = engine(&s, &dir.path().join("metrics.json"), &[]);
    let report = record_episode(
        &s,
        dir.path(),
        &["--raw-frames", "--max-steps", "30", "--seed", "5"],
    );
    assert_eq!(report["episodes"][0]["frames"], 30, "{report:#}");
    wait_with_limit(&mut engine, Duration::from_secs(30));

    let episode_log = dir.path().join("episode-000.mcap");
    let bytes = std::fs::read(&episode_log).unwrap();
    let image_schemas: Vec<String> = mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| m.unwrap())
        .filter(|m| m.channel.topic == "/camera/image")
        .filter_map(|m| m.channel.schema.as_ref().map(|s| s.name.clone()))
        .collect();
    assert_eq!(image_schemas.len(), 30);
    assert!(
        image_schemas.iter().all(|n| n == "foxglove.RawImage"),
        "{:?}",
        image_schemas.first()
    );
    replay_gives_the_live_moves(&episode_log, dir.path(), 30);
}

#[test]
fn killing_the_robot_gives_holds_within_the_bound_and_an_engine_restart_needs_no_clean_up() {
    let _one = support::one_realtime_loop();
    let dir = tempfile::tempdir().unwrap();
    let s = services("crash");
    // The test listens to the actions too, beside the robot.
    let listener = ShmSubscriber::open(&s.actions).unwrap();
    let pace = live_pace();
    let rate = pace.rate_hz.to_string();
    let deadline = Duration::from_secs_f64(pace.deadline_ms / 1e3);
    // The camera's silence ends the engine's run: long enough here for the guard to send a
    // hold every deadline several times over after the camera is killed.
    let idle_secs = f64::max(3.0, 10.0 * deadline.as_secs_f64());
    let idle = format!("camera.idle_secs={idle_secs}");
    let mut engine_a = engine(&s, &dir.path().join("a.json"), &[&idle]);
    let mut robot_a = KillOnDrop(
        robot(&s, &["--max-steps", "100000", "--rate-hz", &rate])
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let listen = |until: Instant, stop_on_hold: bool| {
        let mut got = Vec::new();
        while Instant::now() < until {
            match listener.receive().unwrap() {
                Some((header, payload)) => {
                    assert_eq!(header.encoding, ShmEncoding::Action);
                    let record = decode_action(&payload).unwrap();
                    got.push((Instant::now(), record));
                    if stop_on_hold && record.is_hold() {
                        break;
                    }
                }
                None => std::thread::sleep(Duration::from_micros(200)),
            }
        }
        got
    };
    // Moves flow once the loop runs.
    let flow = pace.window(24, Duration::from_secs(4));
    let before = listen(Instant::now() + flow, false);
    assert!(
        before.iter().filter(|(_, r)| !r.is_hold()).count() >= 5,
        "{} actions before the kill",
        before.len()
    );

    // Kill the engine mid-run and start another: it must come up on the same services with
    // no clean-up by hand (the dead engine's ports are reclaimed) and drive the robot again.
    engine_a.kill().unwrap();
    engine_a.wait().unwrap();
    let mut engine_b = engine(&s, &dir.path().join("b.json"), &[&idle]);
    let after_restart = listen(Instant::now() + flow, false);
    assert!(
        after_restart.iter().filter(|(_, r)| !r.is_hold()).count() >= 5,
        "{} actions after the restart",
        after_restart.len()
    );

    // Kill the robot (the camera): the engine holds within the bound.
    while listener.receive().unwrap().is_some() {}
    robot_a.kill().unwrap();
    let killed = Instant::now();
    robot_a.wait().unwrap();
    // A hold every deadline while the camera is silent: eight deadlines hold several.
    let holds = listen(killed + (deadline * 8).max(Duration::from_secs(2)), false);
    let first_hold = holds
        .iter()
        .find(|(_, r)| r.is_hold())
        .expect("a hold after the camera died");
    // Stated bound: the guard's deadline plus a watchdog tick (25 ms); the test allows 300 ms
    // for a loaded machine's scheduling on top.
    let waited = first_hold.0 - killed;
    assert!(
        waited < deadline + Duration::from_millis(300),
        "first hold after {waited:?} (deadline {deadline:?})"
    );
    assert!(
        holds
            .iter()
            .all(|(_, r)| r.is_hold() || r.translation.iter().all(|v| v.is_finite())),
    );
    let codes: Vec<u32> = holds.iter().map(|(_, r)| r.hold).collect();
    let peer_lost = hold_code(Some(dmdflow::frame::HoldReason::PeerLost));
    assert!(codes.contains(&peer_lost), "no peer-lost hold in {codes:?}");
    // Holds keep coming while the camera is gone, and nothing moves once the last frame taken
    // before the kill is past its deadline.
    assert!(holds.iter().filter(|(_, r)| r.is_hold()).count() >= 5);
    assert!(
        holds
            .iter()
            .all(|(t, r)| *t < killed + deadline || r.is_hold())
    );
    let status = wait_with_limit(
        &mut engine_b,
        Duration::from_secs(30) + Duration::from_secs_f64(idle_secs),
    );
    // The dead camera was lost data: exit code 3.
    assert_eq!(status.code(), Some(3));
}

/// The shipped live graph placed in its three processes misses no more deadlines than in one
/// process, both run by `dmdflow bench live` in one run with the same policy, robot and pace:
/// half the live tests' (this machine's, measured first), so the one-process graph holds it
/// with room while other tests share the cores. The allowance is one frame in ten, at least
/// two: the suite runs tests beside this one, so each run is one sample of a loaded 2-core
/// machine's scheduling; the placed loop before its hops waited on events missed 86 of 155
/// frames at 10 Hz, far past it.
#[test]
fn the_placed_live_graph_misses_no_more_deadlines_than_one_process() {
    let s = services("placement");
    let pace = live_pace();
    let model = support::models_dir().join("policy_resnet18.onnx");
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("bench.json");
    let frames = 60u64;
    let rate_hz = pace.rate_hz / 2.0;
    let idle_secs = f64::max(1.0, 6.0 / rate_hz);
    let out = Command::new(env!("CARGO_BIN_EXE_dmdflow"))
        .args(["bench", "live"])
        .arg("--graph")
        .arg(repo().join("graphs/live.toml"))
        .args(["--set", &format!("camera.service={}", s.camera)])
        .args(["--set", &format!("robot.service={}", s.actions)])
        .args(["--set", &format!("policy.model={}", model.display())])
        .args(["--set", &format!("guard.deadline_ms={}", pace.deadline_ms)])
        .args(["--set", &format!("camera.idle_secs={idle_secs}")])
        .args([
            "--camera-service",
            &s.camera,
            "--action-service",
            &s.actions,
        ])
        .arg("--model")
        .arg(&model)
        .args(["--frames", &frames.to_string()])
        .args(["--rate-hz", &rate_hz.to_string()])
        .args(["--transport-frames", "5", "--inference-calls", "5"])
        .arg("--json")
        .arg(&json)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let text = support::output_text(&out);
    assert_eq!(out.status.code(), Some(0), "{text}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let loops = report["loops"]
        .as_array()
        .expect("loops in the bench's JSON");
    let by = |placement: &str| {
        loops
            .iter()
            .find(|l| l["placement"] == placement)
            .unwrap_or_else(|| panic!("no {placement} loop in {report}"))
    };
    let (one, placed) = (by("one-process"), by("placed"));
    for run in [one, placed] {
        // Every frame went out and the loop answered (a frame the policy had not taken when
        // a newer one came is superseded on the live edge, and the newer one answered).
        assert_eq!(run["loop"]["frames"], frames, "{text}");
        assert!(
            run["loop"]["actions"].as_u64().unwrap() >= frames / 2,
            "{}: {text}",
            run["placement"]
        );
    }
    let misses = |run: &serde_json::Value| run["loop"]["deadline_misses"].as_u64().unwrap();
    let allowance = (frames / 10).max(2);
    assert!(
        misses(placed) <= misses(one) + allowance,
        "placed: {} deadline misses, one process: {} (allowance {allowance}); {text}",
        misses(placed),
        misses(one)
    );
}
