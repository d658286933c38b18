//! Model benchmarks, in one run: the policy's per-frame latency (p50, p99) through the engine
//! (test-pattern at 10 Hz -> policy-infer -> frame-log, wall clock to wall clock) against
//! calling ONNX Runtime directly on the same input; and the diffusion synthesizer with a
//! network of the reference score network's size: time in the networks versus the node's
//! total, and samples per second for each sampler.
//!
//! Then the paper's own network at full size (the reference architecture from
//! `$DMD_REFERENCE`, default ../shared/third_party/dmd_diffusion, with seeded random weights,
//! exported by tools/export_reference.py): views per second through the engine against the
//! same views synthesized by calling the models directly, and the engine's share of the wall
//! time.
//!
//! Run: `cargo bench --bench models` (makes the benchmark models with the test venv's Python;
//! the full-size export needs tests/requirements-torch.txt and takes minutes the first time).
//!
//! Options after `--` (tools/gpu_check.sh passes them on a machine with CUDA):
//! `--device cpu|cuda|tensorrt` runs the policy and the full-size network on that execution
//! provider (the GPU build of ONNX Runtime through `ORT_DYLIB_PATH`; the small-network
//! sampler comparison then is left out, it is a CPU figure), `--reference-steps N` sets the
//! full-size sampler's steps (default 2; the reference samples with 500), `--reference-batch B`
//! (repeatable) the views per batch it is timed at (default 1), `--policy FILE` times that
//! policy instead of the bench's random ResNet-18.

#[path = "support/policy_latency.rs"]
mod policy_latency;

use std::path::{Path, PathBuf};
use std::time::Instant;

use dmdflow::graph;

use dmdflow::models::runtime::Device;
use dmdflow::runtime::{RunOptions, run};
use policy_latency::{Latencies, Setup, percentile};

const FRAMES: usize = 60;

/// What the command line after `--` asks for.
struct Options {
    device: Device,
    reference_steps: usize,
    reference_batches: Vec<usize>,
    policy: Option<PathBuf>,
}

impl Options {
    /// Reads the options; a wrong one ends the bench with a message naming it.
    fn from_args() -> Options {
        let mut options = Options {
            device: Device::Cpu,
            reference_steps: 2,
            reference_batches: Vec::new(),
            policy: None,
        };
        // cargo bench passes `--bench` to every bench binary: not ours to read.
        let mut args = std::env::args().skip(1).filter(|a| a != "--bench");
        while let Some(flag) = args.next() {
            let mut value = || {
                args.next()
                    .unwrap_or_else(|| fail(&format!("{flag} needs a value")))
            };
            match flag.as_str() {
                "--device" => {
                    let name = value();
                    options.device = serde_json::from_value(serde_json::json!(name))
                        .unwrap_or_else(|_| {
                            fail(&format!("--device {name}: expected cpu, cuda or tensorrt"))
                        });
                }
                "--reference-steps" => options.reference_steps = count(&flag, &value()),
                "--reference-batch" => options.reference_batches.push(count(&flag, &value())),
                "--policy" => options.policy = Some(PathBuf::from(value())),
                other => fail(&format!(
                    "unknown option {other} (expected --device, --reference-steps, --reference-batch, --policy)"
                )),
            }
        }
        if options.reference_batches.is_empty() {
            options.reference_batches.push(1);
        }
        options
    }
}

fn count(flag: &str, text: &str) -> usize {
    match text.parse::<usize>() {
        Ok(n) if n > 0 => n,
        _ => fail(&format!("{flag} {text}: expected a whole number above 0")),
    }
}

fn fail(message: &str) -> ! {
    eprintln!("benches/models.rs: {message}");
    std::process::exit(2)
}

fn device_name(device: Device) -> String {
    serde_json::to_value(device)
        .ok()
        .and_then(|v| v.as_str().map(str::to_owned))
        .unwrap_or_else(|| format!("{device:?}"))
}

fn models() -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = root.join("target/bench-models");
    if !out.join("eps_unet_bench.onnx").is_file() {
        let status = std::process::Command::new(root.join(".venv/bin/python"))
            .arg(root.join("fixtures/models/make_models.py"))
            .arg(&out)
            .arg("--bench")
            .status()
            .expect("run make_models.py with the test venv (see README)");
        assert!(status.success(), "make_models.py --bench failed");
    }
    out
}

fn policy_latency(model: &Path, dir: &Path, device: Device) {
    let setup = Setup {
        width: 224,
        height: 224,
        rate_hz: 10.0,
        threads: 2,
        frames: FRAMES,
        warmup: 5,
        device,
    };
    let Latencies {
        engine_ms: engine,
        direct_ms: direct,
        report,
    } = policy_latency::measure(model, dir, &setup);
    let node = report
        .nodes
        .iter()
        .find(|n| n.node == "policy")
        .expect("policy node");
    println!(
        "policy ({}, 224x224 frames, {}, 2 threads), {} frames at 10 Hz:",
        model.display(),
        device_name(device),
        engine.len()
    );
    println!(
        "  through the engine (frame emitted -> action logged): p50 {:6.2} ms  p99 {:6.2} ms  max {:6.2} ms",
        percentile(&engine, 0.5),
        percentile(&engine, 0.99),
        engine[engine.len() - 1]
    );
    println!(
        "  ONNX Runtime called directly (preprocess + run):     p50 {:6.2} ms  p99 {:6.2} ms",
        percentile(&direct, 0.5),
        percentile(&direct, 0.99)
    );
    println!(
        "  engine / direct at p50: {:.3}; network share of the node's busy time: {:.1}%",
        percentile(&engine, 0.5) / percentile(&direct, 0.5),
        100.0 * node.timings_secs["network"] / node.busy_secs
    );
}

fn diffusion(models: &Path, dir: &Path, sampler: &str, steps: usize) {
    let network = if sampler == "ddim" {
        "eps_unet_bench.onnx"
    } else {
        "score_unet_bench.onnx"
    };
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/push_demo.mcap");
    let text = format!(
        "[nodes.log]\nop = \"mcap-source\"\npaths = [\"{}\"]\ntopics = [\"/camera/image\", \"/camera/pose\", \"/camera/calibration\"]\n\
         [nodes.decode]\nop = \"decode\"\ncrop_square = true\nresize = [256, 256]\ninputs.compressed = \"log.images\"\n\
         [nodes.join]\nop = \"pose-join\"\ninputs.images = \"decode.image\"\ninputs.poses = \"log.poses\"\ninputs.calibration = \"log.calibration\"\n\
         [nodes.perturb]\nop = \"perturb-sample\"\nevery_n = 50\nsamples = 2\ninclude_real = false\ninputs.posed = \"join.posed\"\n\
         [nodes.synth]\nop = \"synthesize\"\nsynthesizer = \"diffuse\"\nencoder = \"{m}/latent_encoder.onnx\"\nscore = \"{m}/{network}\"\ndecoder = \"{m}/latent_decoder.onnx\"\nsampler = \"{sampler}\"\nsteps = {steps}\nbatch = 2\nthreads = 2\ninputs.views = \"perturb.views\"\n\
         [nodes.sink]\nop = \"discard\"\ninputs.frames = \"synth.images\"\n",
        fixture.display(),
        m = models.display()
    );
    let g =
        graph::validate("bench.toml", &text, &dir.join("bench.toml"), &[]).expect("bench graph");
    let started = Instant::now();
    let report = run(&g, RunOptions::default()).expect("run");
    let elapsed = started.elapsed().as_secs_f64();
    let node = report
        .nodes
        .iter()
        .find(|n| n.node == "synth")
        .expect("synth node");
    let views = node.items_out;
    let calls = if sampler.contains("predictor") {
        2 * steps
    } else {
        steps
    };
    println!(
        "  {sampler:>19}, {steps} steps ({calls} score calls per view): {views} views in {elapsed:.1} s = {:.3} samples/s; network {:.2} s of {:.2} s busy ({:.1}% engine)",
        views as f64 / elapsed,
        node.timings_secs["network"],
        node.busy_secs,
        100.0 * (1.0 - node.timings_secs["network"] / node.busy_secs)
    );
}

/// The full-size reference network, exported once into target/bench-models/reference-full.
fn reference_models() -> Option<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let reference = std::env::var_os("DMD_REFERENCE")
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join("../shared/third_party/dmd_diffusion"));
    if !reference
        .join("src/models/score_sde/ncsnpp_dual.py")
        .is_file()
    {
        println!(
            "reference network: NOT RUN (no reference checkout at {}; set DMD_REFERENCE)",
            reference.display()
        );
        return None;
    }
    let out = root.join("target/bench-models/reference-full");
    if !out.join("models.json").is_file() {
        let status = std::process::Command::new(root.join(".venv/bin/python"))
            .arg(root.join("tools/export_reference.py"))
            .args([
                "export",
                "--size",
                "full",
                "--random-weights",
                "3",
                "--check-steps",
                "2",
            ])
            .arg("--reference")
            .arg(&reference)
            .arg("--out")
            .arg(&out)
            .status()
            .expect("run tools/export_reference.py with the test venv");
        assert!(status.success(), "export_reference.py (full size) failed");
    }
    Some(out)
}

/// Views through the engine against the same views synthesized by calling the models.
fn reference_diffusion(models: &Path, dir: &Path, steps: usize, batch: usize, device: Device) {
    use dmdflow::models::diffusion::{
        Diffusion, DiffusionOptions, DiffusionPaths, Request, SamplerKind,
    };
    use dmdflow::models::sampler::CorrectorNorm;
    use dmdflow::models::source_view::SourceResize;
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/push_demo.mcap");
    let m = models.display();
    let text = format!(
        "[nodes.log]\nop = \"mcap-source\"\npaths = [\"{}\"]\ntopics = [\"/camera/image\", \"/camera/pose\", \"/camera/calibration\"]\n\
         [nodes.decode]\nop = \"decode\"\ncrop_square = true\nresize = [256, 256]\ninputs.compressed = \"log.images\"\n\
         [nodes.join]\nop = \"pose-join\"\ninputs.images = \"decode.image\"\ninputs.poses = \"log.poses\"\ninputs.calibration = \"log.calibration\"\n\
         [nodes.perturb]\nop = \"perturb-sample\"\npreset = \"stack\"\nevery_n = 1000000\nsamples = {views}\ninclude_real = false\ninputs.posed = \"join.posed\"\n\
         [nodes.synth]\nop = \"synthesize\"\nsynthesizer = \"diffuse\"\nencoder = \"{m}/encoder.onnx\"\nscore = \"{m}/score.onnx\"\ndecoder = \"{m}/decoder.onnx\"\nsteps = {steps}\nbatch = {batch}\nthreads = 2\ndevice = \"{device}\"\ninputs.views = \"perturb.views\"\n\
         [nodes.sink]\nop = \"discard\"\ninputs.frames = \"synth.images\"\n",
        fixture.display(),
        device = device_name(device),
        // One source frame (the log's first), two batches of views of it.
        views = 2 * batch,
    );
    let g = graph::validate("bench.toml", &text, &dir.join("bench.toml"), &[])
        .expect("reference bench graph");
    let started = Instant::now();
    let report = run(&g, RunOptions::default()).expect("run");
    let engine_secs = started.elapsed().as_secs_f64();
    let node = report
        .nodes
        .iter()
        .find(|n| n.node == "synth")
        .expect("synth node");
    let views = node.items_out as usize;
    let paths = DiffusionPaths {
        encoder: models.join("encoder.onnx"),
        score: models.join("score.onnx"),
        decoder: models.join("decoder.onnx"),
    };
    let options = DiffusionOptions {
        sampler: SamplerKind::PredictorCorrector,
        steps,
        snr: 0.075,
        corrector_norm: CorrectorNorm::default(),
        resize: SourceResize::default(),
        device,
        threads: 2,
    };
    let mut diffusion = Diffusion::open(&paths, &options).expect("open the exported models");
    let source = dmdflow::ops::test_pattern::pattern(256, 256, 1);
    let k = dmdflow::frame::Intrinsics {
        fx: 186.0,
        fy: 186.0,
        cx: 128.0,
        cy: 128.0,
        width: 256,
        height: 256,
    };
    let started = Instant::now();
    let mut done = 0;
    while done < views {
        let take = batch.min(views - done);
        let requests = (done..done + take)
            .map(|view| Request {
                source_rgb: &source,
                intrinsics: k,
                source_from_target: nalgebra::Isometry3::translation(0.02, -0.01, 0.015),
                length_unit: 1.0,
                rng: dmdflow::rng::SplitMix64::new(view as u64),
            })
            .collect();
        diffusion.synthesize(requests).expect("synthesize");
        done += take;
    }
    let direct_secs = started.elapsed().as_secs_f64();
    println!(
        "reference network (full size, seeded random weights, {}, 2 threads, batch {batch}), predictor-corrector {steps} steps ({} score calls per view):",
        device_name(device),
        2 * steps
    );
    println!(
        "  through the engine: {views} views in {engine_secs:.1} s = {:.4} views/s; network {:.2} s of the node's {:.2} s busy",
        views as f64 / engine_secs,
        node.timings_secs["network"],
        node.busy_secs
    );
    println!(
        "  models called directly: {views} views in {direct_secs:.1} s = {:.4} views/s",
        views as f64 / direct_secs
    );
    println!(
        "  engine / direct wall time: {:.3}; engine's share of the wall time (not in network calls): {:.1}%",
        engine_secs / direct_secs,
        100.0 * (1.0 - node.timings_secs["network"] / engine_secs)
    );
    println!(
        "  per view: {:.2} s; per batch of {batch}: {:.2} s; at the reference's 500 steps about {:.1} s per view here",
        engine_secs / views as f64,
        engine_secs / views.div_ceil(batch) as f64,
        engine_secs / views as f64 * 500.0 / steps as f64
    );
}

fn main() {
    let options = Options::from_args();
    let models = models();
    let dir = std::env::temp_dir().join(format!("dmdflow-models-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let policy = options
        .policy
        .clone()
        .unwrap_or_else(|| models.join("policy_resnet18.onnx"));
    policy_latency(&policy, &dir, options.device);
    if options.device == Device::Cpu {
        println!(
            "diffusion synthesizer (score network 67.8 M parameters at 4x32x32, CPU, batch 2):"
        );
        diffusion(&models, &dir, "euler", 4);
        diffusion(&models, &dir, "predictor-corrector", 2);
        diffusion(&models, &dir, "ddim", 4);
    }
    if let Some(reference) = reference_models() {
        for &batch in &options.reference_batches {
            reference_diffusion(
                &reference,
                &dir,
                options.reference_steps,
                batch,
                options.device,
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
