//! Capture-to-decoded latency of `gst-source`: a live 30 Hz test camera (320x240, JPEG),
//! frames stamped at capture on the wall clock. Two figures in the same run, p50 and p99:
//! the appsink alone (capture to the sample pulled, no engine), and the online graph
//! `gst-source -> decode -> frame-log` (capture to the decoded frame logged).
//!
//! `cargo bench --bench gst_camera` (GST_BENCH_FRAMES, default 150 per figure).

use std::path::Path;

use dmdflow::clock::wall_clock_nanos;
use dmdflow::graph::validate;
use dmdflow::runtime::{RunOptions, run};
use gstreamer as gst;
use gstreamer::prelude::*;
use gstreamer_app as gst_app;

const CAMERA: &str = "videotestsrc is-live=true pattern=ball ! \
                      video/x-raw,width=320,height=240,framerate=30/1 ! timeoverlay ! jpegenc";

fn percentiles(mut ms: Vec<f64>) -> (f64, f64) {
    ms.sort_by(f64::total_cmp);
    let at = |q: f64| ms[((ms.len() as f64 * q).ceil() as usize).clamp(1, ms.len()) - 1];
    (at(0.50), at(0.99))
}

/// Capture to pull at a bare appsink, milliseconds per frame.
fn appsink_alone(frames: usize) -> Vec<f64> {
    let pipeline = gst::parse::launch(&format!("{CAMERA} ! appsink name=sink sync=false"))
        .expect("the bench pipeline parses")
        .downcast::<gst::Pipeline>()
        .expect("a pipeline");
    let sink = pipeline
        .by_name("sink")
        .and_then(|e| e.downcast::<gst_app::AppSink>().ok())
        .expect("the appsink");
    pipeline.set_state(gst::State::Playing).expect("play");
    let mut latencies = Vec::with_capacity(frames);
    while latencies.len() < frames {
        let Ok(sample) = sink.pull_sample() else {
            break;
        };
        let pulled = wall_clock_nanos();
        let (Some(clock), Some(base)) = (pipeline.clock(), pipeline.base_time()) else {
            continue;
        };
        let offset = i128::from(wall_clock_nanos()) - i128::from(clock.time().nseconds());
        let running = sample.buffer().and_then(|b| b.pts()).and_then(|pts| {
            sample
                .segment()?
                .downcast_ref::<gst::ClockTime>()?
                .to_running_time(pts)
        });
        if let Some(running) = running {
            let captured = i128::from((base + running).nseconds()) + offset;
            latencies.push((i128::from(pulled) - captured) as f64 / 1e6);
        }
    }
    let _ = pipeline.set_state(gst::State::Null);
    latencies
}

/// Capture to the decoded frame logged by the engine, milliseconds per frame.
fn through_the_graph(frames: usize, dir: &Path) -> (Vec<f64>, u64) {
    let log = dir.join("frames.jsonl");
    let text = format!(
        "[graph]\nmode = \"online\"\n\
         [nodes.camera]\nop = \"gst-source\"\nmax_frames = {frames}\npipeline = {}\n\
         [nodes.decode]\nop = \"decode\"\ninputs.compressed = \"camera.compressed\"\n\
         [nodes.log]\nop = \"frame-log\"\nwall_clock = true\npath = {}\n\
         inputs.frames = \"decode.image\"\n",
        toml::Value::String(format!("{CAMERA} ! appsink")),
        toml::Value::String(log.display().to_string()),
    );
    let graph = validate("bench.toml", &text, Path::new("bench.toml"), &[])
        .unwrap_or_else(|r| panic!("{r}"));
    let report = run(&graph, RunOptions::default()).expect("the bench graph runs");
    let superseded = report
        .nodes
        .iter()
        .find(|n| n.node == "camera")
        .and_then(|n| n.filtered.get("superseded").copied())
        .unwrap_or(0);
    let latencies = std::fs::read_to_string(&log)
        .expect("the frame log")
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|l| {
            let stamp = l["stamp_nanos"].as_u64()?;
            let logged = l["logged_at_nanos"].as_u64()?;
            Some((logged as i128 - stamp as i128) as f64 / 1e6)
        })
        .collect();
    (latencies, superseded)
}

fn main() {
    let frames: usize = std::env::var("GST_BENCH_FRAMES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(150);
    gst::init().expect("GStreamer initialises (see docs/building.md)");
    let dir = tempfile::tempdir().expect("a temporary folder");
    let alone = appsink_alone(frames);
    let (graph, superseded) = through_the_graph(frames, dir.path());
    println!("gst_camera: 320x240 JPEG at 30 Hz, {frames} frames per figure");
    for (name, ms) in [
        ("appsink alone (capture -> pulled)", alone),
        ("gst-source -> decode (capture -> decoded, logged)", graph),
    ] {
        let n = ms.len();
        let (p50, p99) = percentiles(ms);
        println!("  {name}: p50 {p50:.2} ms, p99 {p99:.2} ms ({n} frames)");
    }
    println!("  frames superseded before the graph took them: {superseded}");
}
