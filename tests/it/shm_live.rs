//! Frames from a separate camera process over iceoryx2 shared memory into a graph.

use crate::support;

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use dmdflow::graph;
use dmdflow::operator::Outcome;
use dmdflow::runtime::{RunOptions, run};

#[test]
fn a_camera_process_streams_frames_into_the_engine_over_shared_memory() {
    let dir = tempfile::tempdir().unwrap();
    let service = format!("dmdflow/test/camera/{}", std::process::id());
    let text = format!(
        "[graph]\nmode = \"online\"\n\
         [nodes.camera]\nop = \"shm-source\"\nservice = \"{service}\"\nidle_secs = 3.0\nmax_frames = 40\n\
         [nodes.decode]\nop = \"decode\"\ninputs.raw = \"camera.raw\"\n\
         [nodes.log]\nop = \"frame-log\"\npath = \"{}\"\ninputs.frames = \"decode.image\"\n",
        dir.path().join("frames.jsonl").display()
    );
    let g = graph::validate("live.toml", &text, Path::new("live.toml"), &[])
        .unwrap_or_else(|r| panic!("{r}"));
    // The camera starts once the engine is subscribed: iceoryx2 keeps no history here.
    let camera = std::thread::Builder::new()
        .name("camera".into())
        .spawn(move || {
            std::thread::sleep(Duration::from_millis(500));
            Command::new(env!("CARGO_BIN_EXE_dmdflow"))
                .args([
                    "sim",
                    "camera",
                    "--service",
                    &service,
                    "--frames",
                    "40",
                    "--rate-hz",
                    "30",
                    "--width",
                    "64",
                    "--height",
                    "48",
                ])
                .output()
                .unwrap()
        })
        .expect("spawn the camera thread");
    let report = run(&g, RunOptions::default()).unwrap();
    let camera = camera.join().unwrap();
    assert!(
        camera.status.success(),
        "{}",
        String::from_utf8_lossy(&camera.stderr)
    );
    assert_eq!(report.outcome, Outcome::Complete, "{:?}", report.failure);
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(dir.path().join("frames.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    // At 30 Hz a free engine keeps up: every frame, in order (drops would be counted).
    let dropped = report.dropped_total();
    assert!(
        lines.len() as u64 + dropped >= 38,
        "{} frames, {dropped} dropped",
        lines.len()
    );
    assert!(
        lines
            .windows(2)
            .all(|w| w[0]["sequence"].as_u64() < w[1]["sequence"].as_u64())
    );
    assert!(
        lines
            .iter()
            .all(|l| l["width"] == 64 && l["height"] == 48 && l["bytes"] == 64 * 48 * 3)
    );
}

#[test]
#[allow(
    clippy::too_many_lines,
    reason = "one scenario across three processes, read top to bottom"
)]
fn camera_to_policy_to_robot_over_shared_memory() {
    use dmdflow::transport::shm::{ShmEncoding, ShmSubscriber, decode_action};
    let models = support::models_dir();
    let dir = tempfile::tempdir().unwrap();
    let camera_service = format!("dmdflow/test/loop-camera/{}", std::process::id());
    let action_service = format!("dmdflow/test/loop-actions/{}", std::process::id());
    // The robot side subscribes first and reads while the engine runs, as a robot process does.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let robot = {
        let stop = stop.clone();
        let service = action_service.clone();
        let robot = ShmSubscriber::open(&service).unwrap();
        std::thread::Builder::new()
            .name("helper".into())
            .spawn(move || {
                let mut received = Vec::new();
                loop {
                    // Stopped only once the engine has sent everything: what is waiting is
                    // still read.
                    let stopping = stop.load(std::sync::atomic::Ordering::SeqCst);
                    match robot.receive().unwrap() {
                        Some((header, payload)) => {
                            assert_eq!(header.encoding, ShmEncoding::Action);
                            received.push((header, decode_action(&payload).unwrap()));
                        }
                        None if stopping => break,
                        None => robot.wait_for_frame(Duration::from_millis(10)).unwrap(),
                    }
                }
                received
            })
            .expect("spawn the helper thread")
    };
    let text = format!(
        "[graph]\nmode = \"online\"\n\
         [nodes.camera]\nop = \"shm-source\"\nservice = \"{camera_service}\"\nidle_secs = 3.0\nmax_frames = 20\n\
         [nodes.decode]\nop = \"decode\"\ninputs.raw = \"camera.raw\"\n\
         [nodes.policy]\nop = \"policy-infer\"\nmodel = \"{}\"\nthreads = 1\ninputs.images = \"decode.image\"\n\
         [nodes.robot]\nop = \"shm-sink\"\nservice = \"{action_service}\"\ninputs.actions = \"policy.actions\"\n\
         [nodes.log]\nop = \"frame-log\"\npath = \"{}\"\ninputs.frames = \"policy.actions\"\n",
        models.join("policy_resnet18.onnx").display(),
        dir.path().join("actions.jsonl").display()
    );
    let g = graph::validate("loop.toml", &text, Path::new("loop.toml"), &[])
        .unwrap_or_else(|r| panic!("{r}"));
    let camera = std::thread::Builder::new()
        .name("camera".into())
        .spawn(move || {
            std::thread::sleep(Duration::from_millis(500));
            Command::new(env!("CARGO_BIN_EXE_dmdflow"))
                .args([
                    "sim",
                    "camera",
                    "--service",
                    &camera_service,
                    "--frames",
                    "20",
                    "--rate-hz",
                    "10",
                    "--width",
                    "224",
                    "--height",
                    "224",
                ])
                .output()
                .unwrap()
        })
        .expect("spawn the camera thread");
    let report = run(&g, RunOptions::default()).unwrap();
    assert!(camera.join().unwrap().status.success());
    assert_eq!(report.outcome, Outcome::Complete, "{:?}", report.failure);
    // Zero-copy: every frame reached decode and the policy's input still in the camera
    // process's shared memory (decode passes RGB8 through; only preprocessing makes new data).
    // Every frame is accounted for whatever the machine's speed: taken in, or dropped by the
    // live edge (newest wins) and counted; on a busy machine the policy takes fewer.
    let node = |name: &str| report.nodes.iter().find(|n| n.node == name).unwrap();
    // The camera's 20 frames (its poses go nowhere here), then what decode made of them.
    for (name, sent) in [("decode", 20), ("policy", node("decode").items_out)] {
        let n = node(name);
        let dropped: u64 = n.inputs.iter().map(|e| e.dropped).sum();
        assert_eq!(
            n.items_in + dropped,
            sent,
            "{name}: {} taken + {dropped} dropped of {sent} sent",
            n.items_in,
        );
        assert!(n.items_in >= 1, "{name} took no frame");
        assert_eq!(
            n.items_in_shared_memory, n.items_in,
            "{name}: frames copied on the way"
        );
    }
    // The action sink's input is engine-made: not shared memory.
    let sink = report.nodes.iter().find(|n| n.node == "robot").unwrap();
    assert_eq!(sink.items_in_shared_memory, 0);
    let logged: Vec<serde_json::Value> = std::fs::read_to_string(dir.path().join("actions.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    stop.store(true, std::sync::atomic::Ordering::SeqCst);
    let received = robot.join().unwrap();
    // The robot reads every action the engine sends: one per frame the policy took.
    assert_eq!(logged.len() as u64, node("policy").items_in);
    assert_eq!(
        received.len(),
        logged.len(),
        "{} received, {} logged",
        received.len(),
        logged.len()
    );
    for (header, action) in &received {
        let line = logged
            .iter()
            .find(|l| l["sequence"] == header.sequence)
            .expect("a logged action for every sent one");
        assert_eq!(
            line["stamp_nanos"], header.stamp_nanos,
            "the action carries its frame's stamp"
        );
        for i in 0..3 {
            assert!(
                (line["translation"][i].as_f64().unwrap() - action.translation[i]).abs() < 1e-12
            );
        }
        assert_eq!(action.hold, 0);
        assert!(header.sent_nanos >= header.stamp_nanos);
    }
}
