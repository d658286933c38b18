//! The Franka bridge against the franky-sim FR3 (MuJoCo, speaking FCI on loopback): a sequence
//! of relative actions reached within tolerance with no command the robot would reject, and a
//! live engine whose loss makes the arm hold. Skipped (with a SKIPPED line) where franky-sim
//! is not installed; a failure in CI.

use crate::support;

use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use dmdflow::franka::bridge::{
    self, BridgeEnd, BridgeInput, BridgeOptions, BridgeProgress, StopReason,
};
use dmdflow::franka::target::{ActionMode, TargetOptions, WorkspaceBox};
use dmdflow::transport::shm::ActionRecord;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// How close the measured end effector must come to each target.
const REACH_TOLERANCE_M: f64 = 0.001;
const REACH_TOLERANCE_RAD: f64 = 0.005;

/// A wrist camera 6 cm ahead of the flange's EE frame and 4 cm off-axis, turned 90 degrees
/// about the EE z axis (camera x along EE y): exercises every part of `ee_from_camera`.
fn ee_from_camera() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.04, 0.0, 0.06),
        UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, std::f64::consts::FRAC_PI_2)),
    )
}

const EE_FROM_CAMERA_ARG: &str = "0.04,0,0.06,0,0,0.7071067811865476,0.7071067811865476";

fn options(mode: ActionMode) -> BridgeOptions {
    BridgeOptions::new(TargetOptions {
        mode,
        ee_from_camera: ee_from_camera(),
        workspace: WorkspaceBox {
            min: [0.15, -0.6, 0.05],
            max: [0.85, 0.6, 0.9],
        },
        max_step_m: 0.05,
        max_step_rad: 0.35,
    })
}

fn pose_action(t: [f64; 3], r: [f64; 3]) -> BridgeInput {
    BridgeInput::Action {
        record: ActionRecord {
            translation: t,
            rotation: Some(r),
            gripper: None,
            hold: 0,
            ..Default::default()
        },
        stamp_nanos: 0,
    }
}

/// Waits until the running bridge's progress satisfies `done`, or the bridge has ended (its
/// report then says why). The wall-clock limit is a safety net far beyond what any machine
/// needs.
fn wait_for_robot<T>(
    bridge: &std::thread::JoinHandle<T>,
    progress: &BridgeProgress,
    what: &str,
    done: impl Fn(&BridgeProgress) -> bool,
) {
    let limit = std::time::Instant::now() + Duration::from_secs(300);
    while !done(progress) && !bridge.is_finished() {
        assert!(
            std::time::Instant::now() < limit,
            "waited 300 s for {what}: robot time {:.3} s, {} cycles, settled {}",
            progress.robot_secs(),
            progress.cycles(),
            progress.settled()
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn pose_of(v: &[f64; 7]) -> Isometry3<f64> {
    dmdflow::geometry::isometry_from_xyz_quat_xyzw([v[0], v[1], v[2]], [v[3], v[4], v[5], v[6]])
        .unwrap()
}

#[test]
fn the_bridge_drives_the_simulated_fr3_through_a_sequence_of_actions() {
    let _one = support::one_realtime_loop();
    let python = support::python();
    let Some(sim) = support::franka_sim::start_or_skip("franka_sim::sequence", &python) else {
        return;
    };
    let (tx, rx) = crossbeam_channel::bounded(64);
    let stop = Arc::new(AtomicBool::new(false));
    let address = sim.address.clone();
    // The test paces itself on the robot's own time and waits for the arm to settle at each
    // target: a loaded machine runs the simulator below 1 kHz (3.7 ms periods seen), so a
    // wall-clock spacing would leave targets before the arm reached them.
    static PROGRESS: BridgeProgress = BridgeProgress::new();
    let mut options = options(ActionMode::Pose);
    // Actions come seconds apart here: no engine watchdog between them (the live test has it).
    options.engine_timeout_secs = 1e6;
    options.progress = Some(&PROGRESS);
    let bridge = std::thread::Builder::new()
        .name("bridge".into())
        .spawn(move || {
            bridge::run(
                &address,
                franka::RealtimeConfig::Ignore,
                &rx,
                &options,
                &stop,
            )
        })
        .expect("spawn the bridge thread");
    // Camera-frame moves: forward, right, up with a turn about the optical axis, a tilt.
    let actions = [
        pose_action([0.0, 0.0, 0.03], [0.0; 3]),
        pose_action([0.02, 0.0, 0.0], [0.0; 3]),
        pose_action([0.0, -0.015, 0.0], [0.0, 0.0, 0.15]),
        pose_action([0.0, 0.0, 0.0], [0.1, 0.0, 0.0]),
        pose_action([-0.01, 0.01, -0.02], [0.0, -0.05, 0.0]),
    ];
    wait_for_robot(&bridge, &PROGRESS, "the loop to start", |p| {
        p.cycles() > 100
    });
    let mut gone = false;
    for (i, action) in actions.into_iter().enumerate() {
        // A send fails only when the bridge has ended: its result says why.
        if tx.send(action).is_err() {
            gone = true;
            break;
        }
        // The target is taken on the next cycle; then the interpolator runs to it and stops,
        // and the measured pose is given a quarter second of robot time to follow.
        let sent_at = PROGRESS.robot_secs();
        wait_for_robot(
            &bridge,
            &PROGRESS,
            &format!("the arm to settle at target {i}"),
            |p| p.robot_secs() > sent_at + 0.05 && p.settled(),
        );
        let settled_at = PROGRESS.robot_secs();
        wait_for_robot(&bridge, &PROGRESS, "a quarter second of robot time", |p| {
            p.robot_secs() > settled_at + 0.25
        });
    }
    gone |= tx.send(BridgeInput::Stop).is_err();
    let report = bridge
        .join()
        .unwrap()
        .expect("the bridge connects to the simulator");
    assert!(!gone, "the bridge ended early: {:?}", report.end);
    drop(sim);
    eprintln!("{}", serde_json::to_string_pretty(&report).unwrap());

    assert_eq!(
        report.end,
        BridgeEnd::Stopped {
            reason: StopReason::Requested,
            settled: true
        }
    );
    assert_eq!(
        report.limits.violating_commands, 0,
        "commands the FR3 would reject: {:?}",
        report.limits.first_violation
    );
    assert_eq!(
        report.targets.len(),
        5,
        "refused: {:?}",
        report.first_refusal
    );
    assert!(report.holds.is_empty(), "{:?}", report.holds);
    // The first target, recomputed here from the start pose and the extrinsics.
    let start = pose_of(&report.start);
    let expected = start
        * ee_from_camera()
        * Isometry3::translation(0.0, 0.0, 0.03)
        * ee_from_camera().inverse();
    let (off_m, _) =
        dmdflow::geometry::pose_distance(&expected, &pose_of(&report.targets[0].target));
    assert!(
        off_m < 1e-3,
        "first target {off_m} m from where the extrinsics put it"
    );
    for (i, t) in report.targets.iter().enumerate() {
        assert!(
            t.final_error_m < REACH_TOLERANCE_M && t.final_error_rad < REACH_TOLERANCE_RAD,
            "target {i}: {:.5} m, {:.5} rad from it",
            t.final_error_m,
            t.final_error_rad
        );
    }
}

#[test]
#[allow(
    clippy::too_many_lines,
    reason = "one end-to-end scenario, read top to bottom"
)]
fn a_live_policy_drives_the_bridge_and_losing_the_engine_holds_the_arm() {
    let _one = support::one_realtime_loop();
    let python = support::python();
    let Some(sim) = support::franka_sim::start_or_skip("franka_sim::live", &python) else {
        return;
    };
    let models = support::models_dir();
    let dir = tempfile::tempdir().unwrap();
    let id = std::process::id();
    let camera_service = format!("dmdflow/test/franka-camera/{id}");
    let action_service = format!("dmdflow/test/franka-actions/{id}");
    let report_path = dir.path().join("bridge.json");
    let exe = env!("CARGO_BIN_EXE_dmdflow");

    // The bridge subscribes first: iceoryx2 keeps no history for late subscribers.
    let bridge = Command::new(exe)
        .args([
            "franka",
            "--robot",
            &sim.address,
            "--actions",
            &action_service,
        ])
        .args([
            "--ee-from-camera",
            EE_FROM_CAMERA_ARG,
            "--mode",
            "direction",
        ])
        .args([
            "--realtime",
            "ignore",
            "--idle-exit-secs",
            "3",
            // A slow machine's policy (200 ms a call on one thread seen) leaves gaps between
            // actions that the default 0.3 s would take for a lost engine before the kill.
            "--engine-timeout-secs",
            "1.0",
            "--max-secs",
            "60",
        ])
        .arg("--report")
        .arg(&report_path)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The test listens to the engine's actions too.
    let listener = dmdflow::transport::shm::ShmSubscriber::open(&action_service).unwrap();
    std::thread::sleep(Duration::from_millis(1000));
    let graph = dir.path().join("live.toml");
    std::fs::write(
        &graph,
        format!(
            "[graph]\nmode = \"online\"\n\
             [nodes.camera]\nop = \"shm-source\"\nservice = \"{camera_service}\"\nidle_secs = 30.0\n\
             [nodes.decode]\nop = \"decode\"\ninputs.raw = \"camera.raw\"\n\
             [nodes.policy]\nop = \"policy-infer\"\nmodel = \"{}\"\nthreads = 1\ninputs.images = \"decode.image\"\n\
             [nodes.robot]\nop = \"shm-sink\"\nservice = \"{action_service}\"\ninputs.actions = \"policy.actions\"\n",
            models.join("policy_resnet18.onnx").display()
        ),
    )
    .unwrap();
    let mut engine = support::KillOnDrop(
        Command::new(exe)
            .args(["run", "--quiet"])
            .arg(&graph)
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    std::thread::sleep(Duration::from_millis(1500));
    let mut camera = support::KillOnDrop(
        Command::new(exe)
            .args([
                "sim",
                "camera",
                "--service",
                &camera_service,
                "--rate-hz",
                "10",
            ])
            .args(["--width", "160", "--height", "120"])
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    // Let the policy move the arm (the test counts the moves it publishes, beside the bridge),
    // then lose the engine mid-motion. Waiting for moves, not for a time, keeps the test true
    // on a machine where the engine starts or infers slowly.
    let mut moves = 0;
    let limit = std::time::Instant::now() + Duration::from_secs(120);
    while moves < 8 {
        assert!(
            std::time::Instant::now() < limit,
            "only {moves} moves from the engine in 120 s"
        );
        match listener.receive().unwrap() {
            Some((_, payload)) => {
                let record = dmdflow::transport::shm::decode_action(&payload).unwrap();
                moves += usize::from(!record.is_hold());
            }
            None => std::thread::sleep(Duration::from_millis(2)),
        }
    }
    engine.kill().unwrap();
    engine.wait().unwrap();
    let bridge = bridge.wait_with_output().unwrap();
    camera.kill().unwrap();
    camera.wait().unwrap();
    drop(sim);
    let stderr = String::from_utf8_lossy(&bridge.stderr);
    eprintln!("{stderr}");
    assert!(bridge.status.success(), "the bridge failed: {stderr}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report_path).unwrap()).unwrap();
    let report = &json["bridge"];
    assert!(
        report["actions"].as_u64().unwrap() >= 5,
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
    // Every action was applied from the pose at its frame's capture (stamps in the history).
    assert_eq!(report["stamps_outside_history"], 0, "{report}");
    // The engine's death made the arm hold: once, and the arm was still soon after.
    let lost = report["engine_lost_at_secs"].as_array().unwrap();
    assert_eq!(lost.len(), 1, "{report}");
    let lost_at = lost[0].as_f64().unwrap();
    let last_motion = report["last_motion_secs"].as_f64().unwrap();
    assert!(
        last_motion < lost_at + 1.0,
        "still moving {:.2} s after the hold",
        last_motion - lost_at
    );
    assert_eq!(report["end"]["reason"], "engine-idle", "{}", report["end"]);
    assert_eq!(report["end"]["settled"], true);
}

#[test]
fn losing_the_robot_mid_motion_ends_the_loop_and_says_so() {
    let _one = support::one_realtime_loop();
    let python = support::python();
    let Some(mut sim) = support::franka_sim::start_or_skip("franka_sim::robot-lost", &python)
    else {
        return;
    };
    let (tx, rx) = crossbeam_channel::bounded(64);
    let stop = Arc::new(AtomicBool::new(false));
    let address = sim.address.clone();
    let mut options = options(ActionMode::Pose);
    options.engine_timeout_secs = 10.0;
    let bridge = std::thread::Builder::new()
        .name("bridge".into())
        .spawn(move || {
            bridge::run(
                &address,
                franka::RealtimeConfig::Ignore,
                &rx,
                &options,
                &stop,
            )
        })
        .expect("spawn the bridge thread");
    std::thread::sleep(Duration::from_millis(500));
    tx.send(pose_action([0.0, 0.0, 0.04], [0.0; 3])).unwrap();
    std::thread::sleep(Duration::from_millis(100));
    sim.kill();
    let started = std::time::Instant::now();
    let report = bridge
        .join()
        .unwrap()
        .expect("the bridge connects to the simulator");
    let error = report.failed().expect("the loop ends in a failure");
    assert!(
        matches!(
            error,
            dmdflow::franka::link::LinkError::ConnectionLost { .. }
        ),
        "{error}"
    );
    assert!(
        error.to_string().contains("connection to the robot lost"),
        "{error}"
    );
    // franka-rs gives up on the UDP stream after 1 s of silence (the rest is a loaded
    // machine's scheduling, generously).
    assert!(started.elapsed() < Duration::from_secs(15));
    assert_eq!(report.limits.violating_commands, 0);
}

#[test]
fn bad_bridge_flags_are_a_usage_error_naming_the_flag() {
    let exe = env!("CARGO_BIN_EXE_dmdflow");
    for (flags, expected) in [
        (vec!["--ee-from-camera", "0,0,0,0,0,1"], "--ee-from-camera"),
        (
            vec![
                "--ee-from-camera",
                "0,0,0,0,0,0,1",
                "--translation-limits",
                "2.9,2,200",
            ],
            "velocity limit 2.9",
        ),
        (
            vec![
                "--ee-from-camera",
                "0,0,0,0,0,0,1",
                "--workspace",
                "1,0,0,0,1,1",
            ],
            "--workspace",
        ),
    ] {
        let out = Command::new(exe)
            .args(["franka", "--robot", "127.0.0.1"])
            .args(&flags)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{flags:?}: {stderr}");
        assert!(stderr.contains(expected), "{flags:?}: {stderr}");
    }
}

/// franky-sim 1.0.4 has no guiding mode: it closes the connection on the command. The
/// bridge's `--guiding` says so by name and exits 1 instead of publishing poses of an arm
/// nobody can move. (On a real FR3 the command is the robot's own; it is not run here.)
#[test]
fn guiding_mode_refused_by_the_simulator_is_a_clear_error() {
    let _one = support::one_realtime_loop();
    let python = support::python();
    let Some(sim) = support::franka_sim::start_or_skip("franka_sim::guiding", &python) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let output = Command::new(env!("CARGO_BIN_EXE_dmdflow"))
        .args(["franka", "--robot", &sim.address, "--guiding"])
        .args([
            "--poses",
            &format!("dmdflow/test/franka-guiding/{}", std::process::id()),
        ])
        .args(["--ee-from-camera", EE_FROM_CAMERA_ARG])
        .args(["--realtime", "ignore", "--max-secs", "3"])
        .arg("--report")
        .arg(dir.path().join("bridge.json"))
        .output()
        .unwrap();
    let address = sim.address.clone();
    drop(sim);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains(&format!("the robot at {address} refused guiding mode")),
        "{stderr}"
    );
}
