//! Frames from a separate camera process over iceoryx2 shared memory into a graph.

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
    let camera = std::thread::spawn(move || {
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
    });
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
