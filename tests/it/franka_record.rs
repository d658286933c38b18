//! Recording a demonstration on the franky-sim FR3 with `graphs/record-franka.toml`: the
//! bridge moves the arm along a known path (three 2 cm steps) while a live GStreamer test
//! camera plays; Ctrl-C ends the recording and commits the log; every frame has the arm's
//! camera pose, the poses at rest match the simulator's through the extrinsics within 1 mm
//! and 0.005 rad, the official Python reader opens the log, and `graphs/augment.toml` runs on
//! it. Skipped (with a SKIPPED line) where franky-sim or GStreamer is missing; a failure in CI.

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
    let mut recorder = support::KillOnDrop(
        Command::new(exe)
            .args(["--quiet", "run"])
            .arg(repo().join("graphs/record-franka.toml"))
            .args(["--set", &format!("arm.service={poses}")])
            .args(["--set", &format!("log.path={}", log.display())])
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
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
    interrupt(&recorder);
    let status = recorder.wait().unwrap();
    let mut stderr = String::new();
    if let Some(mut pipe) = recorder.stderr.take() {
        use std::io::Read;
        let _ = pipe.read_to_string(&mut stderr);
    }
    // Exit 3 is a camera frame captured before the first pose reached the engine, refused
    // and counted (`no-pose`); every frame written has its pose (checked below).
    assert!(
        matches!(status.code(), Some(0 | 3)),
        "the recorder failed: {status:?}\n{stderr}"
    );
    let bridge_status = { bridge }.0.wait().unwrap();
    drop(sim);
    assert!(bridge_status.success(), "the bridge failed");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report_path).unwrap()).unwrap();
    let report = &json["bridge"];
    assert_eq!(report["limits"]["violating_commands"], 0);
    let targets = report["targets"].as_array().unwrap();
    assert_eq!(targets.len(), 3, "{report}");

    // Every frame has its pose, and the calibration is in the log.
    let (mut images, mut poses, mut calibrations) = (Vec::new(), Vec::new(), 0);
    for m in dmdflow::mcapio::LogReader::open(&log, &Default::default()).unwrap() {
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
    assert!(images.len() >= 30, "only {} frames recorded", images.len());
    assert_eq!(
        images,
        poses.iter().map(|(t, _)| *t).collect::<Vec<_>>(),
        "every frame has a pose at its stamp"
    );
    assert!(calibrations >= 1);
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
        images.len() * 2 + calibrations,
        "an image and a pose per frame, and the calibration"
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
