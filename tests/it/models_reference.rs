//! The paper's own view-synthesis network: its architecture built from the reference code
//! (a checkout named by `DMD_REFERENCE`; CI sets it to ../shared/third_party/dmd_diffusion),
//! at reduced width with seeded random weights (none are published), exported by
//! `tools/export_reference.py`. Checked: the exporter's self-check, the three models against
//! dmdflow's contracts, `diffuse` against the reference's own sampler step by step on the same
//! source image, pose and noise, the reference's own scripts (`generate_inference_json.py`,
//! `sample-imgs-multi.py`, through tests/python/run_reference_scripts.py) against `diffuse` on
//! a batch of 320x240 views, and `graphs/augment-diffuse.toml` running on the exports.
//!
//! Needs PyTorch in the test venv (tests/requirements-torch.txt). Without `DMD_REFERENCE` the
//! tests say so loudly and do nothing, except under CI, where they fail.

use crate::support;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use dmdflow::frame::Intrinsics;
use dmdflow::graph::{self, Override};
use dmdflow::models::diffusion::{
    self, Diffusion, DiffusionOptions, DiffusionPaths, Request, SamplerKind,
};
use dmdflow::models::runtime::Device;
use dmdflow::models::sampler::{CorrectorNorm, PcStep};
use dmdflow::models::source_view::SourceResize;
use dmdflow::operator::Outcome;
use dmdflow::rng::SplitMix64;
use dmdflow::runtime::{RunOptions, run};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde_json::Value;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn tool() -> PathBuf {
    root().join("tools/export_reference.py")
}

fn python_tool(reference: &Path, args: &[&str]) -> std::process::Output {
    let out = Command::new(support::python())
        .arg(tool())
        .args(args)
        .env("DMD_REFERENCE", reference)
        .output()
        .expect("run tools/export_reference.py");
    assert!(
        out.status.success(),
        "tools/export_reference.py {} failed (is tests/requirements-torch.txt installed in .venv?):\n{}\n{}",
        args.join(" "),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// The reduced reference exported once per build tree, keyed by the exporter's contents.
fn exported(reference: &Path) -> PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let text = std::fs::read(tool()).expect("read the exporter");
        let key = text.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
            (h ^ u64::from(*b)).wrapping_mul(0x0000_0100_0000_01b3)
        });
        let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
            .join(format!("reference-reduced-{key:016x}"));
        if !out.join("models.json").is_file() {
            let staging = out.with_extension("staging");
            let _ = std::fs::remove_dir_all(&staging);
            let staging_text = staging.to_str().expect("utf-8 temp path");
            let run = python_tool(
                reference,
                &[
                    "export",
                    "--out",
                    staging_text,
                    "--random-weights",
                    "7",
                    "--size",
                    "reduced",
                ],
            );
            eprintln!("{}", String::from_utf8_lossy(&run.stdout));
            std::fs::rename(&staging, &out).expect("move the exported models into place");
        }
        out
    })
    .clone()
}

fn models_json(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("models.json")).unwrap()).unwrap()
}

fn paths(dir: &Path) -> DiffusionPaths {
    DiffusionPaths {
        encoder: dir.join("encoder.onnx"),
        score: dir.join("score.onnx"),
        decoder: dir.join("decoder.onnx"),
    }
}

#[test]
fn the_exporter_checks_itself_and_its_models_meet_contract_v2() {
    let Some(reference) =
        support::reference_checkout("models_reference", "the reference parity tests")
    else {
        return;
    };
    let dir = exported(&reference);
    let record = models_json(&dir);
    assert_eq!(record["contract_version"], 2);
    let checks = record["self_check"].as_object().unwrap();
    for name in ["encoder", "ray_encoding", "score", "decoder", "end_to_end"] {
        assert_eq!(checks[name]["ok"], true, "{name}: {}", checks[name]);
    }
    // Opening checks each model against its contract.
    let options = DiffusionOptions {
        sampler: SamplerKind::PredictorCorrector,
        steps: 2,
        snr: 0.075,
        corrector_norm: CorrectorNorm::default(),
        resize: SourceResize::default(),
        device: Device::Cpu,
        threads: 2,
    };
    Diffusion::open(&paths(&dir), &options).unwrap_or_else(|e| panic!("{e}"));
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

/// max |ours - theirs| over max |theirs|.
fn relative_error(ours: &[f64], theirs: &[f64]) -> f64 {
    assert_eq!(ours.len(), theirs.len());
    let scale = theirs.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1e-12);
    ours.iter()
        .zip(theirs)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max)
        / scale
}

/// Relative float32 arithmetic (the reference runs in float32, dmdflow's sampler in float64
/// around a float32 network): measured about 3e-7 of the largest value at every step here.
const STEP_TOLERANCE: f64 = 1e-5;
/// The decoded views may differ by a level where a value sits on a truncation boundary
/// (measured: 1), more where the VQ-GAN's nearest code flips between two near-equal ones.
const IMAGE_LEVELS: u8 = 2;

#[test]
#[allow(clippy::too_many_lines)] // One parity walk: export, sample both ways, compare each step.
fn diffuse_equals_the_reference_sampler_step_by_step() {
    let Some(reference) =
        support::reference_checkout("models_reference", "the reference parity tests")
    else {
        return;
    };
    let dir = exported(&reference);
    let steps = 4;
    let options = DiffusionOptions {
        sampler: SamplerKind::PredictorCorrector,
        steps,
        snr: 0.075,
        corrector_norm: CorrectorNorm::default(),
        resize: SourceResize::default(),
        device: Device::Cpu,
        threads: 2,
    };
    let mut diffusion = Diffusion::open(&paths(&dir), &options).unwrap();
    let source = dmdflow::ops::test_pattern::pattern(256, 256, 3);
    let k = Intrinsics {
        fx: 186.0,
        fy: 186.0,
        cx: 128.0,
        cy: 128.0,
        width: 256,
        height: 256,
    };
    // A relative perturbation in raw units of a trajectory whose scale s is 0.5.
    let source_from_target = Isometry3::from_parts(
        Translation3::new(0.2, -0.1, 0.3),
        UnitQuaternion::from_scaled_axis(Vector3::new(0.05, -0.1, 0.08)),
    );
    let length_unit = 0.5;
    let seed = 11;
    let mut trace: Vec<PcStep> = Vec::new();
    let (images, _) = diffusion
        .synthesize_traced(
            vec![Request {
                source_rgb: &source,
                intrinsics: k,
                source_from_target,
                length_unit,
                rng: SplitMix64::new(seed),
            }],
            Some(&mut trace),
        )
        .unwrap();

    let work = tempfile::tempdir().unwrap();
    let image_path = work.path().join("source.rgb");
    std::fs::write(&image_path, &source).unwrap();
    let trace_path = work.path().join("trace.json");
    let pose: Vec<String> = source_from_target
        .to_homogeneous()
        .transpose() // nalgebra is column-major; the tool takes rows
        .iter()
        .map(|v| format!("{v:.17e}"))
        .collect();
    let pose = pose.join(",");
    let args = vec![
        "sample".to_owned(),
        "--models".to_owned(),
        dir.display().to_string(),
        "--image".to_owned(),
        image_path.display().to_string(),
        "--length-unit".to_owned(),
        length_unit.to_string(),
        "--focal-y".to_owned(),
        (k.fy / f64::from(k.height)).to_string(),
        "--steps".to_owned(),
        steps.to_string(),
        "--seed".to_owned(),
        seed.to_string(),
        "--out".to_owned(),
        trace_path.display().to_string(),
        format!("--pose={pose}"),
    ];
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    python_tool(&reference, &args);
    let theirs: Value =
        serde_json::from_str(&std::fs::read_to_string(&trace_path).unwrap()).unwrap();

    // The pose input: the reference's P T P with the translation over s.
    let ours_pose = diffusion::model_pose(&source_from_target, length_unit);
    let their_pose: Vec<f64> = theirs["model_pose"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(floats)
        .collect();
    for (a, b) in ours_pose.iter().zip(&their_pose) {
        assert!(
            (f64::from(*a) - b).abs() < 1e-6,
            "pose {ours_pose:?} vs {their_pose:?}"
        );
    }

    let steps_theirs = theirs["steps"].as_array().unwrap();
    assert_eq!(steps_theirs.len(), steps);
    let mut report = Vec::new();
    for (i, (ours, theirs)) in trace.iter().zip(steps_theirs).enumerate() {
        assert!(
            (ours.sigma - theirs["sigma"].as_f64().unwrap()).abs() <= 1e-6 * ours.sigma,
            "step {}: sigma",
            i + 1
        );
        for (name, ours) in [
            ("predictor_mean", &ours.predictor_mean),
            ("predictor_x", &ours.predictor_x),
            ("corrector_mean", &ours.corrector_mean),
            ("corrector_x", &ours.corrector_x),
        ] {
            let error = relative_error(ours, &floats(&theirs[name]));
            report.push(format!("step {} {name}: {error:.2e}", i + 1));
            assert!(
                error <= STEP_TOLERANCE,
                "step {} {name}: relative error {error:.3e} > {STEP_TOLERANCE:e}\n{}",
                i + 1,
                report.join("\n")
            );
        }
    }
    let their_image: Vec<u8> = theirs["image"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as u8)
        .collect();
    let worst = images[0]
        .iter()
        .zip(&their_image)
        .map(|(a, b)| a.abs_diff(*b))
        .max()
        .unwrap();
    eprintln!("{}\ndecoded view: max {worst} levels", report.join("\n"));
    assert!(worst <= IMAGE_LEVELS, "decoded view off by {worst} levels");
}

#[test]
fn the_shipped_diffusion_graph_runs_on_the_exported_reference() {
    let Some(reference) =
        support::reference_checkout("models_reference", "the reference parity tests")
    else {
        return;
    };
    let dir = exported(&reference);
    let out = tempfile::tempdir().unwrap();
    let mut sets: Vec<String> = ["encoder", "score", "decoder"]
        .iter()
        .map(|m| format!("synth.{m}={}", dir.join(format!("{m}.onnx")).display()))
        .collect();
    // A short stretch of the fixture log and two sampler steps keep the test small.
    sets.push("log.end_nanos=1600000000".to_owned());
    sets.push("synth.steps=2".to_owned());
    sets.push("perturb.samples=1".to_owned());
    sets.push("label.min_motion=0.0".to_owned());
    sets.push("label.min_motion_deg=0.0".to_owned());
    sets.push(format!(
        "shards.path={}",
        out.path().join("shards").display()
    ));
    let overrides: Vec<Override> = sets.iter().map(|s| Override::parse(s).unwrap()).collect();
    let g = graph::load(&root().join("graphs/augment-diffuse.toml"), &overrides)
        .unwrap_or_else(|r| panic!("{}", r.render_plain()));
    let report = run(&g, RunOptions::default()).unwrap();
    assert_eq!(report.outcome, Outcome::Complete, "{:?}", report.failure);
    let synth = report.nodes.iter().find(|n| n.node == "synth").unwrap();
    assert!(synth.timings_secs["network"] > 0.0);
    let manifest: Value = serde_json::from_str(
        &std::fs::read_to_string(out.path().join("shards/manifest.json")).unwrap(),
    )
    .unwrap();
    // Frames 0 and 10 of the first 16 (10 per second), one view each: the graph's stack
    // labels look 30 frames at 59.94 fps ahead, 5 here, and frame 10 has its t+5.
    assert_eq!(manifest["extra"]["counts"]["synthesized"], 2, "{manifest}");
    assert_eq!(manifest["extra"]["counts"]["real"], 14, "{manifest}");
}

/// A 320x240 scene that differs per view: gradients, a checker and a disc, so both of the
/// reference's resizes (up to height 360, down to 256) have edges and slopes to work on.
fn scene(width: u32, height: u32, index: u32) -> image::RgbImage {
    image::RgbImage::from_fn(width, height, |x, y| {
        let (fx, fy) = (f64::from(x), f64::from(y));
        let checker = ((x / (12 + 4 * index)) + (y / 16)).is_multiple_of(2);
        let (cx, cy) = (f64::from(90 + 70 * index), 120.0);
        let disc = (fx - cx).powi(2) + (fy - cy).powi(2) < 45.0f64.powi(2);
        let r = (fx * 0.7 + f64::from(index) * 50.0) % 256.0;
        let g = if disc {
            230.0
        } else {
            (fy * 0.9 + fx * 0.2) % 256.0
        };
        let b = if checker {
            40.0 + 60.0 * f64::from(index)
        } else {
            210.0
        };
        image::Rgb([r as u8, g as u8, b as u8])
    })
}

fn max_and_mean(a: &[u8], b: &[u8]) -> (u8, f64) {
    assert_eq!(a.len(), b.len());
    let max = a
        .iter()
        .zip(b)
        .map(|(x, y)| x.abs_diff(*y))
        .max()
        .unwrap_or(0);
    let sum: u64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| u64::from(x.abs_diff(*y)))
        .sum();
    (max, sum as f64 / a.len().max(1) as f64)
}

/// Sampler steps of the script parity: enough that the corrector's batch-averaged step moves
/// the views (per-view steps decode several levels away at this count), few enough for a
/// 2-core CPU (the reference's scripts and dmdflow's two runs take about a second a step).
const SCRIPT_STEPS: usize = 10;

/// Views in the scripts' one batch: two are the fewest whose batch-averaged step differs
/// from each view's own.
const SCRIPT_VIEWS: u32 = 2;

#[test]
#[allow(clippy::too_many_lines)] // One parity walk: the scripts, then the same views here.
fn diffuse_equals_the_reference_scripts_on_a_batch_of_320x240_views() {
    let Some(reference) =
        support::reference_checkout("models_reference", "the reference parity tests")
    else {
        return;
    };
    let dir = exported(&reference);
    let work = tempfile::tempdir().unwrap();
    let (width, height, focal_length) = (320u32, 240u32, 210.0);
    let mut images = Vec::new();
    for index in 0..SCRIPT_VIEWS {
        let path = work.path().join(format!("source{index}.png"));
        scene(width, height, index).save(&path).unwrap();
        images.push(path.display().to_string());
    }
    let scripts = work.path().join("scripts");
    let started = std::time::Instant::now();
    let mut command = Command::new(support::python());
    command
        .arg(root().join("tests/python/run_reference_scripts.py"))
        .args(["--reference", reference.to_str().unwrap()])
        .args(["--work", scripts.to_str().unwrap()])
        .arg("--images")
        .args(&images)
        .args(["--focal-length", &focal_length.to_string()])
        .args(["--mult", "1", "--pose-seed", "3", "--noise-seed", "500"])
        .args(["--weights-seed", "7", "--steps", &SCRIPT_STEPS.to_string()]);
    let out = command
        .output()
        .expect("run tests/python/run_reference_scripts.py");
    assert!(
        out.status.success(),
        "run_reference_scripts.py failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let scripts_secs = started.elapsed().as_secs_f64();
    let manifest: Value =
        serde_json::from_str(&std::fs::read_to_string(scripts.join("manifest.json")).unwrap())
            .unwrap();
    // The scripts' checkpoint and the shared export are the same seeded weights.
    assert_eq!(
        manifest["weights_seed"],
        models_json(&dir)["weights"]["random_seed"]
    );
    let views = manifest["views"].as_array().unwrap();
    assert_eq!(
        views.len(),
        SCRIPT_VIEWS as usize,
        "one perturbation per image"
    );

    let k = Intrinsics {
        fx: focal_length,
        fy: focal_length,
        cx: f64::from(width) / 2.0,
        cy: f64::from(height) / 2.0,
        width,
        height,
    };
    let p = nalgebra::Matrix4::from_diagonal(&nalgebra::Vector4::new(1.0, -1.0, -1.0, 1.0));
    let mut sources = Vec::new();
    let mut poses = Vec::new();
    for view in views {
        let source = image::open(view["image"].as_str().unwrap())
            .unwrap()
            .into_rgb8();
        assert_eq!(source.dimensions(), (width, height));
        // The reference's `crop_like_dataset`, against the copy its script wrote.
        let theirs = image::open(view["cropped"].as_str().unwrap())
            .unwrap()
            .into_rgb8();
        let ours = SourceResize::ReferenceBicubic
            .apply(source.as_raw(), width, height)
            .unwrap();
        let (worst, mean) = max_and_mean(&ours.rgb, theirs.as_raw());
        eprintln!("crop_like_dataset: max {worst} levels, mean {mean:.4}");
        assert_eq!(
            worst, 0,
            "our crop_like_dataset differs from the reference's"
        );
        assert!(
            (f64::from(diffusion::focal_y(&k)) - view["focal_y"].as_f64().unwrap()).abs() < 1e-7
        );
        // data.json's pose is P T P in the model's axes; dmdflow takes T (OpenCV axes).
        let m: Vec<f64> = view["transformation"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(floats)
            .collect();
        let opencv = p * nalgebra::Matrix4::from_row_slice(&m) * p;
        let rotation = nalgebra::Rotation3::from_matrix_unchecked(
            opencv.fixed_view::<3, 3>(0, 0).into_owned(),
        );
        poses.push(Isometry3::from_parts(
            Translation3::from(opencv.fixed_view::<3, 1>(0, 3).into_owned()),
            UnitQuaternion::from_rotation_matrix(&rotation),
        ));
        sources.push(source);
    }
    let distinct = poses
        .windows(2)
        .all(|w| (w[0].translation.vector - w[1].translation.vector).norm() > 1e-3);
    assert!(distinct, "the views' poses should differ: {poses:?}");

    let run = |corrector_norm| {
        let options = DiffusionOptions {
            sampler: SamplerKind::PredictorCorrector,
            steps: SCRIPT_STEPS,
            snr: 0.075,
            corrector_norm,
            resize: SourceResize::default(),
            device: Device::Cpu,
            threads: 2,
        };
        let mut diffusion = Diffusion::open(&paths(&dir), &options).unwrap();
        let requests = views
            .iter()
            .zip(&sources)
            .zip(&poses)
            .map(|((view, source), pose)| Request {
                source_rgb: source.as_raw(),
                intrinsics: k,
                source_from_target: *pose,
                length_unit: 1.0,
                rng: SplitMix64::new(view["seed"].as_u64().unwrap()),
            })
            .collect();
        diffusion.synthesize(requests).unwrap().0
    };
    let started = std::time::Instant::now();
    let ours = run(CorrectorNorm::default());
    let ours_secs = started.elapsed().as_secs_f64();
    // (Byte-identical repeats under the batch step: models_diffusion, on the graph.)
    let per_view = run(CorrectorNorm::PerView);
    let mut report = vec![format!(
        "{SCRIPT_STEPS} steps, batch {}: the reference's scripts {scripts_secs:.0} s, dmdflow {ours_secs:.0} s",
        views.len()
    )];
    let mut per_view_worst = 0;
    for (i, view) in views.iter().enumerate() {
        let theirs = image::open(view["output"].as_str().unwrap())
            .unwrap()
            .into_rgb8();
        let (worst, mean) = max_and_mean(&ours[i], theirs.as_raw());
        let (pv_worst, pv_mean) = max_and_mean(&per_view[i], theirs.as_raw());
        per_view_worst = per_view_worst.max(pv_worst);
        report.push(format!(
            "view {i}: max {worst} levels, mean {mean:.4}; with corrector_norm = per-view: max {pv_worst}, mean {pv_mean:.3}"
        ));
        assert!(
            worst <= 1,
            "view {i} off by {worst} levels\n{}",
            report.join("\n")
        );
    }
    eprintln!("{}", report.join("\n"));
    // The parity above would also pass if the batch step did not matter.
    assert!(
        per_view_worst > 1,
        "per-view steps decode within a level too: the test no longer sees the batch step\n{}",
        report.join("\n")
    );
}
