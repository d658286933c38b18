//! Training and the trained policy, in one run:
//! - training samples/s of `dmdflow train` (shards read and prepared, batches built, steps,
//!   validation, checkpoints, export) against the bare optimiser steps on one batch held in
//!   memory (the same network, batch and threads): the trainer's own share of the time;
//! - the trained policy's per-frame latency at its input size through the engine
//!   (test-pattern -> policy-infer -> frame-log, wall clock to wall clock) against calling
//!   ONNX Runtime directly on the same frames.
//!
//! Run: `cargo bench --bench train` (needs the test venv's ONNX Runtime, see README).

#[path = "support/policy_latency.rs"]
mod policy_latency;

use std::path::{Path, PathBuf};
use std::time::Instant;

use dmdflow::graph;
use dmdflow::runtime::{RunOptions, run};
use dmdflow::train::network::{self, Heads, Layout};
use dmdflow::train::{self, TrainOptions};
use policy_latency::{Latencies, Setup, percentile};

const SIDE: u32 = 64;
const BATCH: usize = 32;
const STEPS: u64 = 60;
const THREADS: usize = 2;
const FRAMES: usize = 200;

fn shards(dir: &Path) -> PathBuf {
    let out = dir.join("shards");
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let set = graph::Override::parse(&format!("shards.path={}", out.display())).expect("override");
    let g = graph::load(&root.join("graphs/augment.toml"), &[set]).expect("augment graph");
    run(&g, RunOptions::default()).expect("augment");
    out
}

/// The network's own forward + backward + Adam-free gradient sum on one in-memory chunk of
/// 8 samples (the trainer's chunk), repeated, on one thread: the arithmetic alone, per core.
fn bare_gradients(samples: usize) -> f64 {
    const CHUNK: usize = 8;
    let heads = Heads {
        rotation: false,
        gripper: false,
    };
    let layout = Layout::new(SIDE as usize, heads);
    let params = layout.init(0);
    let side = SIDE as usize;
    let images: Vec<f32> = (0..CHUNK * 3 * side * side)
        .map(|i| ((i % 255) as f32) / 127.0 - 1.0)
        .collect();
    let targets = vec![vec![vec![0.1f32, -0.2, 0.3]]; CHUNK];
    let mut grad = vec![0.0f32; layout.parameters];
    let mut workspace = network::Workspace::default();
    let chunks = samples.div_ceil(CHUNK);
    let started = Instant::now();
    for _ in 0..chunks {
        network::chunk_gradient(
            &layout,
            &params,
            &images,
            &targets,
            BATCH,
            &mut workspace,
            &mut grad,
        );
    }
    (chunks * CHUNK) as f64 / started.elapsed().as_secs_f64()
}

fn latency(model: &Path, dir: &Path) {
    let setup = Setup {
        width: 320,
        height: 240,
        rate_hz: 30.0,
        threads: 1,
        frames: FRAMES,
        warmup: 10,
        device: dmdflow::models::runtime::Device::Cpu,
    };
    let Latencies {
        engine_ms: engine,
        direct_ms: direct,
        ..
    } = policy_latency::measure(model, dir, &setup);
    println!(
        "trained policy ({SIDE}x{SIDE} convnet, 1 ONNX Runtime thread), 320x240 frames at 30 Hz:"
    );
    println!(
        "  through the engine (frame emitted -> action logged): p50 {:.3} ms  p99 {:.3} ms",
        percentile(&engine, 0.5),
        percentile(&engine, 0.99)
    );
    println!(
        "  ONNX Runtime directly (preprocess + run):            p50 {:.3} ms  p99 {:.3} ms",
        percentile(&direct, 0.5),
        percentile(&direct, 0.99)
    );
    println!(
        "  engine / direct: p50 {:.2}x  p99 {:.2}x",
        percentile(&engine, 0.5) / percentile(&direct, 0.5),
        percentile(&engine, 0.99) / percentile(&direct, 0.99)
    );
}

fn main() {
    let dir = tempfile::tempdir().expect("tempdir");
    let shards = shards(dir.path());
    let out = dir.path().join("policy");
    let options = TrainOptions {
        inputs: vec![shards],
        out: out.clone(),
        real_only: false,
        epochs: 1,
        steps: Some(STEPS),
        batch: BATCH,
        input_size: SIDE,
        seed: 0,
        learning_rate: 1e-4,
        val_fraction: 0.1,
        augment_images: false,
        threads: THREADS,
        resume: false,
        progress: false,
    };
    let started = Instant::now();
    let report = train::train(&options, vec!["bench".into()]).expect("train");
    let wall = started.elapsed().as_secs_f64();
    let whole = (STEPS as usize * BATCH) as f64 / wall;
    let bare_one_core = bare_gradients(200);
    println!(
        "training ({SIDE}x{SIDE} convnet, batch {BATCH}, {THREADS} threads, {STEPS} steps on the fixture's {} samples):",
        report.train_samples.real + report.train_samples.synthesized
    );
    println!(
        "  dmdflow train, whole run (load, steps, validation, checkpoints, export): {whole:.0} samples/s"
    );
    println!(
        "  dmdflow train, its training loop alone:                                   {:.0} samples/s",
        report.samples_per_second
    );
    println!(
        "  the network's gradient alone, a chunk of 8 held in memory, one core:    {bare_one_core:.0} samples/s"
    );
    println!(
        "  loop / ({THREADS} x one-core gradient): {:.2}; whole run / that: {:.2}",
        report.samples_per_second / (THREADS as f64 * bare_one_core),
        whole / (THREADS as f64 * bare_one_core)
    );
    latency(&out.join(train::MODEL_FILE), dir.path());
}
