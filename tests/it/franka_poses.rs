//! The arm's camera pose for the engine, against the franky-sim FR3: `dmdflow franka`
//! publishes `O_T_EE * ee_from_camera` at the stated rate with the robot's time beside each,
//! and a live graph (a GStreamer test camera, the poses through `shm-source`, `pose-join`)
//! gives every camera frame captured after the first pose that pose. Skipped (with a SKIPPED
//! line) where franky-sim or GStreamer is missing; a failure in CI.

use crate::support;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use dmdflow::codecs::Message;
use dmdflow::graph::validate;
use dmdflow::operator::Outcome;
use dmdflow::runtime::{RunOptions, run};
use dmdflow::transport::shm::{ShmEncoding, ShmSubscriber, decode_pose_payload, pose_from_wire};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// The extrinsics `tests/franka_sim.rs` uses: 6 cm ahead, 4 cm off-axis, turned 90 degrees.
fn ee_from_camera() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.04, 0.0, 0.06),
        UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, std::f64::consts::FRAC_PI_2)),
    )
}

const EE_FROM_CAMERA_ARG: &str = "0.04,0,0.06,0,0,0.7071067811865476,0.7071067811865476";

/// The pose of the arm at rest, from the bridge's report: `start` as x, y, z, qx, qy, qz, qw.
fn start_pose(report: &serde_json::Value) -> Isometry3<f64> {
    let v: Vec<f64> = report["bridge"]["start"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    dmdflow::geometry::isometry_from_xyz_quat_xyzw([v[0], v[1], v[2]], [v[3], v[4], v[5], v[6]])
        .unwrap()
}

fn assert_near(what: &str, got: &Isometry3<f64>, want: &Isometry3<f64>) {
    let error = got.inverse() * want;
    let (metres, radians) = (error.translation.vector.norm(), error.rotation.angle());
    assert!(
        metres < 0.001 && radians < 0.005,
        "{what}: {metres} m, {radians} rad from the arm's camera pose"
    );
}

#[test]
#[allow(
    clippy::too_many_lines,
    reason = "one end-to-end scenario, read top to bottom"
)]
fn the_bridge_publishes_the_camera_pose_and_pose_join_gives_it_to_every_frame() {
    let test = "franka_poses::published";
    let python = support::python();
    if !support::gstreamer_or_skip(test, &["videotestsrc", "appsink"]) {
        return;
    }
    let Some(sim) = support::franka_sim::start_or_skip(test, &python) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let id = std::process::id();
    let poses_service = format!("dmdflow/test/franka-poses/{id}");
    let report_path = dir.path().join("bridge.json");
    // Subscribed before the bridge publishes: iceoryx2 keeps no history for late subscribers.
    let subscriber = ShmSubscriber::open(&poses_service).unwrap();
    let bridge = support::KillOnDrop(
        Command::new(env!("CARGO_BIN_EXE_dmdflow"))
            .args(["franka", "--robot", &sim.address])
            .args([
                "--actions",
                &format!("dmdflow/test/franka-poses-actions/{id}"),
            ])
            .args(["--poses", &poses_service, "--pose-rate-hz", "100"])
            .args(["--ee-from-camera", EE_FROM_CAMERA_ARG])
            .args(["--realtime", "ignore", "--max-secs", "6"])
            .arg("--report")
            .arg(&report_path)
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    // The first poses: the bridge is up and the arm is at rest.
    let mut samples = Vec::new();
    let waited = Instant::now();
    while samples.len() < 20 {
        assert!(waited.elapsed() < Duration::from_secs(60), "no poses came");
        match subscriber.receive().unwrap() {
            // Copied out: the subscriber lends only a few samples at a time.
            Some((header, payload)) => samples.push((header, payload.to_vec())),
            None => std::thread::sleep(Duration::from_millis(1)),
        }
    }
    drop(subscriber);
    let graph = format!(
        "[graph]\nmode = \"online\"\n\
         [nodes.camera]\nop = \"gst-source\"\nmax_frames = 15\npipeline = {}\n\
         [nodes.arm]\nop = \"shm-source\"\nservice = {}\nidle_secs = 1.0\n\
         [nodes.decode]\nop = \"decode\"\ninputs.raw = \"camera.raw\"\n\
         [nodes.join]\nop = \"pose-join\"\nmax_gap_secs = 0.5\nintrinsics = {{ fx = 40.0, fy = 40.0, cx = 32.0, cy = 24.0 }}\n\
         inputs.images = {{ from = \"decode.image\", policy = \"block\", capacity = 64 }}\n\
         inputs.poses = {{ from = \"arm.poses\", policy = \"block\", capacity = 1024 }}\n\
         [nodes.log]\nop = \"mcap-sink\"\npath = {}\nimage_encoding = \"raw\"\n\
         inputs.posed = {{ from = \"join.posed\", policy = \"block\", capacity = 64 }}\n",
        toml::Value::String(
            "videotestsrc is-live=true ! video/x-raw,format=RGB,width=64,height=48,framerate=10/1 ! appsink"
                .into()
        ),
        toml::Value::String(poses_service.clone()),
        toml::Value::String(dir.path().join("posed.mcap").display().to_string()),
    );
    let graph = validate("test.toml", &graph, Path::new("test.toml"), &[])
        .unwrap_or_else(|r| panic!("{r}"));
    let report = run(&graph, RunOptions::default()).unwrap();
    let bridge_status = { bridge }.0.wait().unwrap();
    drop(sim);
    assert!(bridge_status.success(), "the bridge failed");
    assert_eq!(report.outcome, Outcome::Complete, "{:?}", report.failure);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report_path).unwrap()).unwrap();
    let camera_at_rest = start_pose(&json) * ee_from_camera();

    // The samples themselves: pose samples, 10 robot states apart, stamped in order.
    for pair in samples.windows(2) {
        let ((h0, p0), (h1, p1)) = (&pair[0], &pair[1]);
        assert_eq!(h1.encoding, ShmEncoding::Pose);
        assert!(h1.stamp_nanos > h0.stamp_nanos);
        let (a, b) = (
            decode_pose_payload(p0).unwrap(),
            decode_pose_payload(p1).unwrap(),
        );
        let step = b.robot_nanos - a.robot_nanos;
        // The extrinsics the poses were made with travel with them, and the simulator's
        // Franka Hand is read (open: franky-sim starts it at its full width).
        assert_near("extrinsics", &b.ee_from_camera, &ee_from_camera());
        let gripper = b.gripper.expect("a gripper reading");
        assert!(gripper.width_m > 0.01 && gripper.state == 0, "{gripper:?}");
        // Every 10th state; a state the simulator was late with is longer than 1 ms.
        assert!(step >= 9_000_000, "robot time step {step} ns");
    }
    for (header, _) in &samples {
        let pose = pose_from_wire(&header.world_from_camera.unwrap()).unwrap();
        assert_near("published", &pose, &camera_at_rest);
    }
    assert!(
        json["poses"]["published"].as_u64().unwrap() >= 20,
        "{}",
        json["poses"]
    );

    // Every frame after the first pose got the arm's pose; the ones before it are filtered
    // (the stream had not begun), and none was refused.
    let join = report.nodes.iter().find(|n| n.node == "join").unwrap();
    assert!(join.skipped.is_empty(), "refused: {:?}", join.skipped);
    let mut posed = 0;
    let log = dir.path().join("posed.mcap");
    for m in dmdflow::mcapio::LogReader::open(&log, &Default::default()).unwrap() {
        if let Message::Pose(p) = m.unwrap().message.unwrap() {
            posed += 1;
            let pose =
                dmdflow::geometry::isometry_from_xyz_quat_xyzw(p.translation, p.rotation_xyzw)
                    .unwrap();
            assert_near("joined", &pose, &camera_at_rest);
        }
    }
    let before = join.filtered.get("before-first-pose").copied().unwrap_or(0);
    assert_eq!(
        posed + before,
        15,
        "every frame is posed or before the first pose"
    );
    assert!(posed >= 10, "only {posed} of 15 frames posed");
}
