//! The live loop on the (simulated) arm as the README gives it: a camera process streaming
//! JPEG over RTP, `graphs/live-franka.toml` (gst-source -> decode -> policy-infer ->
//! action-guard with the arm's poses joined to every frame -> shm-sink) and `dmdflow franka`
//! against the franky-sim FR3. The policy drives the arm with no limit violation; killing the
//! camera process makes the guard hold the arm within its deadline, and the arm stays still. Skipped (with a SKIPPED
//! line) where franky-sim or GStreamer's RTP elements are missing; a failure in CI.

use crate::support;

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use dmdflow::frame::HoldReason;
use dmdflow::transport::shm::{
    ShmEncoding, ShmSubscriber, decode_action, hold_code, pose_from_wire,
};
use support::KillOnDrop;
use support::pace::live_pace;

/// The extrinsics the other Franka tests use: 6 cm ahead, 4 cm off-axis, turned 90 degrees.
const EE_FROM_CAMERA_ARG: &str = "0.04,0,0.06,0,0,0.7071067811865476,0.7071067811865476";

/// A loopback UDP port nobody holds now.
fn free_udp_port() -> u16 {
    let socket = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    socket.local_addr().unwrap().port()
}

/// The wrist camera as its own process: a live test source, JPEG over RTP to `port`.
fn camera_process(port: u16, rate_hz: u32) -> KillOnDrop {
    KillOnDrop(
        Command::new("gst-launch-1.0")
            .arg("-q")
            .args(["videotestsrc", "is-live=true", "pattern=ball", "!"])
            .arg(format!(
                "video/x-raw,format=I420,width=160,height=120,framerate={rate_hz}/1"
            ))
            .args(["!", "jpegenc", "!", "rtpjpegpay", "!", "udpsink"])
            .args(["host=127.0.0.1", &format!("port={port}")])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    )
}

#[test]
#[allow(
    clippy::too_many_lines,
    reason = "one end-to-end scenario, read top to bottom"
)]
fn a_policy_on_a_gstreamer_camera_drives_the_fr3_and_a_killed_camera_holds_it() {
    let test = "franka_live::gst";
    let _one = support::one_realtime_loop();
    let python = support::python();
    let elements = [
        "videotestsrc",
        "jpegenc",
        "rtpjpegpay",
        "rtpjpegdepay",
        "udpsrc",
        "udpsink",
        "appsink",
    ];
    if !support::gstreamer_or_skip(test, &elements) {
        return;
    }
    let Some(sim) = support::franka_sim::start_or_skip(test, &python) else {
        return;
    };
    let pace = live_pace();
    let deadline = Duration::from_secs_f64(pace.deadline_ms / 1e3);
    let dir = tempfile::tempdir().unwrap();
    let id = std::process::id();
    let actions_service = format!("dmdflow/test/franka-live-actions/{id}");
    let poses_service = format!("dmdflow/test/franka-live-poses/{id}");
    let report_path = dir.path().join("bridge.json");
    let exe = env!("CARGO_BIN_EXE_dmdflow");

    // Subscribed before anyone publishes: iceoryx2 keeps no history for late subscribers.
    let actions = ShmSubscriber::open(&actions_service).unwrap();
    let poses = ShmSubscriber::open(&poses_service).unwrap();
    // The bridge's own silence timeout is far beyond the guard's deadline: the holds this test
    // sees after the kill are the guard's, not the bridge's.
    let bridge = Command::new(exe)
        .args(["franka", "--robot", &sim.address])
        .args(["--actions", &actions_service, "--poses", &poses_service])
        .args([
            "--ee-from-camera",
            EE_FROM_CAMERA_ARG,
            "--mode",
            "direction",
        ])
        .args(["--realtime", "ignore", "--engine-timeout-secs", "10"])
        .args(["--idle-exit-secs", "3", "--max-secs", "120"])
        .arg("--report")
        .arg(&report_path)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let waited = Instant::now();
    while poses.receive().unwrap().is_none() {
        assert!(waited.elapsed() < Duration::from_secs(60), "no poses came");
        std::thread::sleep(Duration::from_millis(5));
    }

    let port = free_udp_port();
    let rate_hz = (pace.rate_hz.floor() as u32).max(1);
    let mut camera = camera_process(port, rate_hz);
    let model = support::models_dir().join("policy_resnet18.onnx");
    let graph = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("graphs/live-franka.toml");
    // The camera's silence ends the run: long after the guard's holds have begun.
    let idle_secs = f64::max(3.0, 10.0 * deadline.as_secs_f64());
    let mut engine = KillOnDrop(
        Command::new(exe)
            .args(["--quiet", "run"])
            .arg(&graph)
            .args(["--set", &format!(
                "camera.pipeline=udpsrc port={port} ! application/x-rtp,media=video,clock-rate=90000,encoding-name=JPEG,payload=26 ! rtpjpegdepay ! appsink"
            )])
            .args(["--set", &format!("camera.idle_secs={idle_secs}")])
            .args(["--set", &format!("arm.service={poses_service}")])
            .args(["--set", "join.intrinsics={ fx = 130.0, fy = 130.0, cx = 80.0, cy = 60.0 }"])
            .args(["--set", &format!("policy.model={}", model.display())])
            .args(["--set", &format!("guard.deadline_ms={}", pace.deadline_ms)])
            .args(["--set", &format!("robot.service={actions_service}")])
            .arg("--metrics")
            .arg(dir.path().join("engine.json"))
            .stderr(std::fs::File::create(dir.path().join("engine.stderr")).unwrap())
            .spawn()
            .unwrap(),
    );

    // The policy drives the arm: count its moves beside the bridge.
    let mut moves = 0;
    let mut holds = std::collections::BTreeMap::<u32, u32>::new();
    let mut last_move = Instant::now();
    let limit = Instant::now() + Duration::from_secs(120);
    while moves < 12 {
        assert!(
            Instant::now() < limit,
            "only {moves} moves from the engine in 120 s; holds by code {holds:?}; engine: {}",
            std::fs::read_to_string(dir.path().join("engine.stderr")).unwrap_or_default()
        );
        match actions.receive().unwrap() {
            Some((header, payload)) => {
                assert_eq!(header.encoding, ShmEncoding::Action);
                let record = decode_action(&payload).unwrap();
                if record.is_hold() {
                    *holds.entry(record.hold).or_default() += 1;
                } else {
                    moves += 1;
                    last_move = Instant::now();
                }
            }
            None => std::thread::sleep(Duration::from_millis(2)),
        }
    }

    // Kill the camera: the guard's watchdog holds the arm a deadline after the last action.
    camera.kill().unwrap();
    let killed = Instant::now();
    camera.wait().unwrap();
    let missing_frame = hold_code(Some(HoldReason::MissingFrame));
    let mut first_hold = None;
    let listen_until = killed + (deadline * 8).max(Duration::from_secs(3));
    while first_hold.is_none() && Instant::now() < listen_until {
        match actions.receive().unwrap() {
            Some((_, payload)) => {
                let record = decode_action(&payload).unwrap();
                if record.hold == missing_frame {
                    first_hold = Some(Instant::now());
                } else if !record.is_hold() {
                    // A frame taken just before the kill may still be on its way.
                    last_move = Instant::now();
                }
            }
            None => std::thread::sleep(Duration::from_micros(200)),
        }
    }
    let first_hold = first_hold.expect("no missing-frame hold after the camera was killed");
    // Stated bound: the deadline after the last action, plus a watchdog tick (a quarter of
    // the deadline) and 300 ms for a loaded machine's scheduling.
    let after_last_move = first_hold - last_move.max(killed);
    assert!(
        after_last_move < deadline + deadline / 4 + Duration::from_millis(300),
        "first hold {after_last_move:?} after the last move (deadline {deadline:?})"
    );

    // The arm is still once the hold is in: its camera pose moves under 0.5 mm over a second.
    std::thread::sleep(Duration::from_millis(700));
    while poses.receive().unwrap().is_some() {}
    let mut still = Vec::new();
    let window = Instant::now() + Duration::from_secs(1);
    while Instant::now() < window {
        match poses.receive().unwrap() {
            Some((header, _)) => {
                still.push(pose_from_wire(&header.world_from_camera.unwrap()).unwrap());
            }
            None => std::thread::sleep(Duration::from_millis(2)),
        }
    }
    assert!(still.len() >= 10, "only {} poses in a second", still.len());
    let drift = (still.last().unwrap().translation.vector - still[0].translation.vector).norm();
    assert!(drift < 0.0005, "the arm moved {drift} m while held");

    // The arm's poses keep the engine's pose source alive and the guard's holds keep the
    // bridge's engine alive, so the run is ended as a person ends it: Ctrl-C to the engine.
    // The bridge then falls silent on its own (--idle-exit-secs).
    let interrupted = Command::new("kill")
        .args(["-INT", &engine.0.id().to_string()])
        .status()
        .unwrap();
    assert!(interrupted.success());
    let engine_status = engine.0.wait().unwrap();
    let bridge = bridge.wait_with_output().unwrap();
    drop(sim);
    let stderr = String::from_utf8_lossy(&bridge.stderr);
    assert!(bridge.status.success(), "the bridge failed: {stderr}");
    // Interrupted (130); a late frame's hold on a loaded machine counts as a frame lost (3),
    // and would show as such; anything else is a failure.
    let engine_stderr = std::fs::read_to_string(dir.path().join("engine.stderr")).unwrap();
    assert!(
        matches!(engine_status.code(), Some(0 | 3 | 130)),
        "the engine exited with {engine_status}: {engine_stderr}"
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report_path).unwrap()).unwrap();
    let report = &json["bridge"];
    assert!(
        report["actions"].as_u64().unwrap() >= 12,
        "too few actions reached the bridge: {report}"
    );
    assert!(
        !report["targets"].as_array().unwrap().is_empty(),
        "{report}"
    );
    assert_eq!(
        report["limits"]["violating_commands"], 0,
        "{}",
        report["limits"]
    );
    assert!(
        report["holds"]["missing-frame"].as_u64().unwrap_or(0) >= 1,
        "the bridge saw no guard hold: {}",
        report["holds"]
    );
    assert_eq!(report["end"]["settled"], true, "{}", report["end"]);
}
