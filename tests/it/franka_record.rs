//! Recording a demonstration on the franky-sim FR3 with `graphs/record-franka.toml`: the
//! bridge moves the arm along a known path (three 2 cm steps) while a live GStreamer test
//! camera plays; Ctrl-C ends the recording and commits the log; every frame has the arm's
//! camera pose and the gripper's width and state, the poses at rest match the simulator's
//! through the extrinsics within 1 mm and 0.005 rad, the extrinsics are in the log, the
//! official Python reader opens it, and `graphs/augment.toml` and `graphs/to-lerobot.toml`
//! run on it. Skipped (with a SKIPPED line) where franky-sim or GStreamer is missing; a failure in CI.

use crate::support;

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use dmdflow::codecs::Message;
use dmdflow::codecs::action_record::{ACTION_BYTES, ActionRecord, encode_action};
use dmdflow::transport::shm::{ShmEncoding, ShmHeader, ShmPublisher, ShmSubscriber};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The extrinsics `tests/franka_sim.rs` uses: 6 cm ahead, 4 cm off-axis, turned 90 degrees.
fn ee_from_camera() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.04, 0.0, 0.06),
        UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, std::f64::consts::FRAC_PI_2)),
    )
}

const EE_FROM_CAMERA_ARG: &str = "0.04,0,0.06,0,0,0.7071067811865476,0.7071067811865476";

fn xyz_quat(values: &serde_json::Value) -> Isometry3<f64> {
    let v: Vec<f64> = values
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    dmdflow::geometry::isometry_from_xyz_quat_xyzw([v[0], v[1], v[2]], [v[3], v[4], v[5], v[6]])
        .unwrap()
}

fn distance(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    let e = a.inverse() * b;
    (e.translation.vector.norm(), e.rotation.angle())
}

/// Waits until the subscriber sees `n` poses: the bridge is publishing.
fn wait_for_poses(service: &str, n: usize) {
    let subscriber = ShmSubscriber::open(service).unwrap();
    let (mut seen, waited) = (0, Instant::now());
    while seen < n {
        assert!(waited.elapsed() < Duration::from_secs(60), "no poses came");
        match subscriber.receive().unwrap() {
            Some(_) => seen += 1,
            None => std::thread::sleep(Duration::from_millis(1)),
        }
    }
}

/// One 2 cm step of the camera along `direction` (camera axes), as shm-sink sends it.
fn send_step(publisher: &ShmPublisher, sequence: u64, direction: [f64; 3]) {
    let record = ActionRecord {
        translation: direction,
        ..Default::default()
    };
    let mut bytes = [0u8; ACTION_BYTES];
    encode_action(&record, &mut bytes);
    let header = ShmHeader {
        stamp_nanos: 0,
        sent_nanos: 0,
        sequence,
        width: 0,
        height: 0,
        encoding: ShmEncoding::Action,
        payload_len: ACTION_BYTES as u64,
        world_from_camera: None,
    };
    publisher.publish(&header, &bytes).unwrap();
}

fn interrupt(child: &std::process::Child) {
    // SAFETY: kill(2) on our own child's pid, with SIGINT: no memory is touched.
    let rc = unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
    assert_eq!(rc, 0, "SIGINT to the recorder");
}

/// `graphs/record-franka.toml` recording the arm's poses from `poses` into `log`.
fn start_recorder(poses: &str, log: &std::path::Path) -> support::KillOnDrop {
    support::KillOnDrop(
        Command::new(env!("CARGO_BIN_EXE_dmdflow"))
            .args(["--quiet", "run"])
            .arg(repo().join("graphs/record-franka.toml"))
            .args(["--set", &format!("arm.service={poses}")])
            .args(["--set", &format!("log.path={}", log.display())])
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    )
}

/// Ctrl-C to the recorder, which must commit the log and exit 0: frames captured before the
/// arm's first pose are filtered (`before-first-pose`), not lost, since the recording begins
/// at the first pose.
fn stop_recorder(recorder: &mut support::KillOnDrop) {
    interrupt(&recorder.0);
    let status = recorder.0.wait().unwrap();
    let mut stderr = String::new();
    if let Some(mut pipe) = recorder.0.stderr.take() {
        use std::io::Read;
        let _ = pipe.read_to_string(&mut stderr);
    }
    assert!(
        status.success(),
        "the recorder failed: {status:?}\n{stderr}"
    );
}

/// What a recorded log holds: image stamps, the poses and how many calibrations.
struct Recorded {
    images: Vec<u64>,
    poses: Vec<(u64, Isometry3<f64>)>,
    calibrations: usize,
}

/// Reads a recording and checks what every one must have: at least `min_frames` frames, a
/// pose and a gripper state (franky-sim's Franka Hand, at rest and open, with its width) at
/// every frame's stamp, the calibration, and the extrinsics the poses were made with, once.
fn read_recording(log: &std::path::Path, min_frames: usize) -> Recorded {
    let (mut images, mut poses, mut calibrations) = (Vec::new(), Vec::new(), 0);
    for m in dmdflow::mcapio::LogReader::open(log, &Default::default()).unwrap() {
        let m = m.unwrap();
        match m.message.unwrap() {
            Message::CompressedImage(_) => images.push(m.log_time_nanos),
            Message::Pose(p) => poses.push((
                m.log_time_nanos,
                dmdflow::geometry::isometry_from_xyz_quat_xyzw(p.translation, p.rotation_xyzw)
                    .unwrap(),
            )),
            Message::Calibration(_) => calibrations += 1,
            _ => {}
        }
    }
    assert!(
        images.len() >= min_frames,
        "only {} frames recorded",
        images.len()
    );
    assert_eq!(
        images,
        poses.iter().map(|(t, _)| *t).collect::<Vec<_>>(),
        "every frame has a pose at its stamp"
    );
    assert!(calibrations >= 1);
    let gripper = dmdflow::mcapio::read_raw_topic(log, "/gripper").unwrap();
    assert_eq!(
        gripper.iter().map(|(t, _)| *t).collect::<Vec<_>>(),
        images,
        "a gripper state per frame"
    );
    for (_, data) in &gripper {
        let m = dmdflow::codecs::gripper::GripperStateMsg::decode(data).unwrap();
        let width = m.width_m.expect("the measured width");
        assert!(m.state == 0 && width > 0.01, "{m:?}");
    }
    let extrinsics = dmdflow::mcapio::read_raw_topic(log, "/camera/extrinsics").unwrap();
    assert_eq!(extrinsics.len(), 1);
    let logged = dmdflow::codecs::extrinsics::ExtrinsicsMsg::decode(&extrinsics[0].1).unwrap();
    let (m, r) = distance(&logged, &ee_from_camera());
    assert!(m < 1e-12 && r < 1e-9, "extrinsics off by {m} m, {r} rad");
    Recorded {
        images,
        poses,
        calibrations,
    }
}

#[test]
#[allow(
    clippy::too_many_lines,
    reason = "one end-to-end scenario, read top to bottom"
)]
fn a_demonstration_recorded_on_the_arm_has_its_poses_and_goes_straight_into_augment() {
    let test = "franka_record::demonstration";
    let python = support::python();
    if !support::gstreamer_or_skip(test, &["videotestsrc", "timeoverlay", "jpegenc", "appsink"]) {
        return;
    }
    let Some(sim) = support::franka_sim::start_or_skip(test, &python) else {
        return;
    };
    let exe = env!("CARGO_BIN_EXE_dmdflow");
    let dir = tempfile::tempdir().unwrap();
    let id = std::process::id();
    let poses = format!("dmdflow/test/record-poses/{id}");
    let actions = format!("dmdflow/test/record-actions/{id}");
    let report_path = dir.path().join("bridge.json");
    let log = dir.path().join("demo-001.mcap");
    let bridge = support::KillOnDrop(
        Command::new(exe)
            .args(["franka", "--robot", &sim.address, "--actions", &actions])
            .args(["--poses", &poses, "--pose-rate-hz", "100"])
            .args([
                "--ee-from-camera",
                EE_FROM_CAMERA_ARG,
                "--mode",
                "direction",
            ])
            .args([
                "--step-m",
                "0.02",
                "--realtime",
                "ignore",
                "--max-secs",
                "30",
            ])
            .args(["--idle-exit-secs", "4"])
            .arg("--report")
            .arg(&report_path)
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    wait_for_poses(&poses, 10);
    let mut recorder = start_recorder(&poses, &log);
    // The arm at rest for a second, three steps a second apart, at rest again.
    std::thread::sleep(Duration::from_millis(1500));
    let publisher = ShmPublisher::open(&actions, ACTION_BYTES).unwrap();
    for (i, direction) in [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
        .into_iter()
        .enumerate()
    {
        send_step(&publisher, i as u64, direction);
        std::thread::sleep(Duration::from_millis(1200));
    }
    std::thread::sleep(Duration::from_millis(800));
    stop_recorder(&mut recorder);
    let bridge_status = { bridge }.0.wait().unwrap();
    drop(sim);
    assert!(bridge_status.success(), "the bridge failed");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report_path).unwrap()).unwrap();
    let report = &json["bridge"];
    assert_eq!(report["limits"]["violating_commands"], 0);
    let targets = report["targets"].as_array().unwrap();
    assert_eq!(targets.len(), 3, "{report}");

    let Recorded {
        images,
        poses,
        calibrations,
    } = read_recording(&log, 30);
    // At rest before the first step: the simulator's start pose through the extrinsics; at
    // rest after the last: its last target (which the arm reached, per the report).
    let start = xyz_quat(&report["start"]) * ee_from_camera();
    let (m, r) = distance(&poses[0].1, &start);
    assert!(m < 0.001 && r < 0.005, "first frame: {m} m, {r} rad");
    let last_target = &targets[2];
    assert!(last_target["final_error_m"].as_f64().unwrap() < 0.0005);
    let end = xyz_quat(&last_target["target"]) * ee_from_camera();
    let (m, r) = distance(&poses.last().unwrap().1, &end);
    assert!(m < 0.001 && r < 0.005, "last frame: {m} m, {r} rad");
    // The path between: three 2 cm steps, so the camera moved about 6 cm in all.
    let travelled: f64 = poses.windows(2).map(|w| distance(&w[0].1, &w[1].1).0).sum();
    assert!(
        (0.055..0.07).contains(&travelled),
        "travelled {travelled} m"
    );

    // The official Python reader opens it.
    let listed = Command::new(&python)
        .arg(repo().join("tests/python/list_messages.py"))
        .arg(&log)
        .output()
        .unwrap();
    assert!(
        listed.status.success(),
        "{}",
        String::from_utf8_lossy(&listed.stderr)
    );
    assert_eq!(
        String::from_utf8_lossy(&listed.stdout).lines().count(),
        images.len() * 3 + calibrations + 1,
        "an image, a pose and a gripper state per frame, the calibration and the extrinsics"
    );

    // And augment runs on it as it is.
    let shards = dir.path().join("shards");
    let augment = Command::new(exe)
        .args(["--quiet", "run"])
        .arg(repo().join("graphs/augment.toml"))
        .args(["--set", &format!("log.paths=[\"{}\"]", log.display())])
        .args(["--set", &format!("shards.path={}", shards.display())])
        .output()
        .unwrap();
    assert!(
        augment.status.success(),
        "augment failed: {}",
        String::from_utf8_lossy(&augment.stderr)
    );
    let written = std::fs::read_dir(&shards).map_or(0, |d| d.count());
    assert!(written > 0, "augment wrote nothing to {}", shards.display());

    // And so does the LeRobot exporter (PNG frames: no ffmpeg needed), one episode with every
    // posed frame on the camera's 10 fps grid.
    let dataset = dir.path().join("lerobot");
    let export = Command::new(exe)
        .args(["--quiet", "run"])
        .arg(repo().join("graphs/to-lerobot.toml"))
        .args(["--set", &format!("log.paths=[\"{}\"]", log.display())])
        .args(["--set", &format!("dataset.path={}", dataset.display())])
        .args(["--set", "dataset.images=image"])
        .output()
        .unwrap();
    assert!(
        export.status.success(),
        "to-lerobot failed: {}",
        String::from_utf8_lossy(&export.stderr)
    );
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dataset.join("meta/info.json")).unwrap())
            .unwrap();
    assert_eq!(info["total_episodes"], 1, "{info}");
    assert_eq!(
        info["total_frames"].as_u64().unwrap(),
        images.len() as u64,
        "{info}"
    );
}

/// Guiding, as a lab records: `dmdflow franka --guiding` (the simulator answering
/// SetGuidingMode as the FR3 does; no hand moves the arm, so it rests) publishes the camera
/// pose with the gripper, and a demonstration recorded from it has a pose, the gripper and the
/// extrinsics at every frame, all at the arm's resting pose; Ctrl-C ends the bridge (exit 130).
#[test]
fn a_demonstration_recorded_in_guiding_mode_has_the_arms_pose_and_gripper_at_every_frame() {
    let test = "franka_record::guiding";
    let python = support::python();
    if !support::gstreamer_or_skip(test, &["videotestsrc", "timeoverlay", "jpegenc", "appsink"]) {
        return;
    }
    let Some(sim) = support::franka_sim::start_or_skip_with(test, &python, &["--accept-guiding"])
    else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let poses = format!("dmdflow/test/record-guiding/{}", std::process::id());
    let report_path = dir.path().join("guide.json");
    let log = dir.path().join("demo-001.mcap");
    let mut bridge = support::KillOnDrop(
        Command::new(env!("CARGO_BIN_EXE_dmdflow"))
            .args(["franka", "--robot", &sim.address, "--guiding"])
            .args(["--poses", &poses, "--pose-rate-hz", "100"])
            .args(["--ee-from-camera", EE_FROM_CAMERA_ARG])
            .args(["--realtime", "ignore", "--max-secs", "60"])
            .arg("--report")
            .arg(&report_path)
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    wait_for_poses(&poses, 10);
    let mut recorder = start_recorder(&poses, &log);
    std::thread::sleep(Duration::from_millis(2500));
    stop_recorder(&mut recorder);
    interrupt(&bridge.0);
    let bridge_status = bridge.0.wait().unwrap();
    drop(sim);
    assert_eq!(bridge_status.code(), Some(130), "Ctrl-C ends guiding");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report_path).unwrap()).unwrap();
    assert!(json["guide"]["states"].as_u64().unwrap() > 1000, "{json}");
    assert_eq!(json["guide"]["bad_states"], 0);
    assert!(json["poses"]["published"].as_u64().unwrap() > 100, "{json}");
    let gripper = &json["gripper"];
    assert!(gripper["readings"].as_u64().unwrap() > 0, "{json}");
    assert_eq!(gripper["readings"], gripper["open"], "{json}");
    assert!(gripper["error"].is_null(), "{json}");

    let recorded = read_recording(&log, 10);
    let rest = recorded.poses[0].1;
    for (t, pose) in &recorded.poses {
        let (m, r) = distance(pose, &rest);
        assert!(
            m < 1e-4 && r < 1e-3,
            "at {t} ns the resting arm moved {m} m, {r} rad"
        );
    }
}
