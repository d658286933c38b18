//! A policy's latency through the engine (test-pattern -> policy-infer -> frame-log, online,
//! frame emitted to action logged) and the same model called directly (its own preprocessing
//! then ONNX Runtime), for the benchmarks that compare the two in one run.

use std::path::Path;
use std::time::Instant;

use dmdflow::graph;
use dmdflow::models::policy::Policy;
use dmdflow::models::runtime::{Device, IdleThreads};
use dmdflow::runtime::{RunOptions, RunReport, run};

/// What is measured: camera frames of `width` x `height` at `rate_hz`, `frames` of them, the
/// first `warmup` left out, the policy on `threads` ONNX Runtime threads of `device`.
pub struct Setup {
    pub width: u32,
    pub height: u32,
    pub rate_hz: f64,
    pub threads: usize,
    pub frames: usize,
    pub warmup: usize,
    pub device: Device,
}

/// Milliseconds per frame, sorted, and the engine run's report.
pub struct Latencies {
    pub engine_ms: Vec<f64>,
    pub direct_ms: Vec<f64>,
    // Each bench compiles this file on its own; only benches/models.rs reads the report.
    #[allow(dead_code)]
    pub report: RunReport,
}

pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

pub fn measure(model: &Path, dir: &Path, setup: &Setup) -> Latencies {
    let Setup {
        width,
        height,
        rate_hz,
        threads,
        frames,
        warmup,
        device,
    } = *setup;
    let device_name = serde_json::to_value(device).expect("a device has a name");
    let log = dir.join("actions.jsonl");
    let text = format!(
        "[graph]\nmode = \"online\"\n\
         [nodes.camera]\nop = \"test-pattern\"\ncount = {frames}\nwidth = {width}\nheight = {height}\nrate_hz = {rate_hz:?}\nwall_clock = true\n\
         [nodes.policy]\nop = \"policy-infer\"\nmodel = \"{}\"\nthreads = {threads}\ndevice = {device_name}\ninputs.images = \"camera.image\"\n\
         [nodes.log]\nop = \"frame-log\"\npath = \"{}\"\nwall_clock = true\ninputs.frames = \"policy.actions\"\n",
        model.display(),
        log.display()
    );
    let g =
        graph::validate("bench.toml", &text, &dir.join("bench.toml"), &[]).expect("bench graph");
    let report = run(&g, RunOptions::default()).expect("run");
    let mut engine_ms: Vec<f64> = std::fs::read_to_string(&log)
        .expect("actions")
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).expect("json");
            (v["logged_at_nanos"].as_u64().unwrap_or(0) as f64
                - v["stamp_nanos"].as_u64().unwrap_or(0) as f64)
                / 1e6
        })
        .skip(warmup)
        .collect();
    engine_ms.sort_by(f64::total_cmp);

    let mut policy = Policy::open(model, device, threads, IdleThreads::Spin).expect("policy");
    let preprocess = policy.preprocessing().clone();
    let rgb = dmdflow::ops::test_pattern::pattern(width, height, 3);
    let mut direct_ms = Vec::new();
    for i in 0..frames {
        let started = Instant::now();
        let mut input = Vec::new();
        preprocess
            .apply(&rgb, width, height, &mut input)
            .expect("preprocess");
        policy.run(&input, 1).expect("run");
        if i >= warmup {
            direct_ms.push(started.elapsed().as_secs_f64() * 1e3);
        }
    }
    direct_ms.sort_by(f64::total_cmp);
    Latencies {
        engine_ms,
        direct_ms,
        report,
    }
}
