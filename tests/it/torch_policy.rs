//! The paper's ResNet-18 policy trained in PyTorch (`tools/train_policy.py`) on the fixture's
//! shards and on a LeRobot dataset dmdflow wrote, exported into the policy contract: the split
//! is `dmdflow train`'s, the export equals PyTorch in ONNX Runtime, `dmdflow check` accepts it
//! in both live graphs, `policy-infer`'s actions on the fixture's frames equal PyTorch's on
//! the same prepared inputs, and `sim eval` runs an episode with it. Also a LeRobot ACT
//! policy that reads one image, exported the same way and checked against LeRobot's own
//! inference pipeline.
//!
//! Needs PyTorch and torchvision in the test venv (tests/requirements-torch.txt); without them
//! these tests print a SKIPPED line, and fail when `CI` is set. The ACT test also needs
//! LeRobot's policy code (tests/requirements-lerobot.txt), the same way.

use crate::support;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use dmdflow::codecs::Message;
use dmdflow::mcapio::{LogReader, ReadOptions};
use dmdflow::models::policy::Policy;
use dmdflow::models::runtime::{Device, IdleThreads};
use serde_json::Value;

/// |policy-infer - PyTorch| on identical prepared inputs: the two run the same float32 network
/// on different kernels (ONNX Runtime's and PyTorch's), so they agree to float32 rounding of
/// a ResNet-18's sums: measured 3.5e-8 to 4e-8 here, against outputs of order 1e-2.
const ENGINE_PARITY: f64 = 1e-5;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn fresh(name: &str) -> support::scratch::Scratch {
    let dir = support::scratch::scratch(&format!("torch-{name}"));
    std::fs::create_dir_all(&*dir).unwrap();
    dir
}

fn ok(output: Output, what: &str) -> Output {
    assert!(
        output.status.success(),
        "{what}: exit {:?}\nstdout:\n{}\nstderr:\n{}",
        output.status.code(),
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

fn dmdflow(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_dmdflow"))
        .args(args)
        .current_dir(root())
        .output()
        .expect("run dmdflow")
}

fn tool(python: &Path, args: &[&str]) -> Output {
    let output = Command::new(python)
        .arg(root().join("tools/train_policy.py"))
        .args(args)
        .current_dir(root())
        .output()
        .expect("run tools/train_policy.py");
    ok(output, &format!("train_policy.py {args:?}"))
}

/// The fixture augmented once (graphs/augment.toml: real and warped views toward t+3).
fn shards() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = support::scratch::per_process("torch-fixture-shards");
        let set = format!("shards.path={}", dir.display());
        ok(
            dmdflow(&["--quiet", "run", "graphs/augment.toml", "--set", &set]),
            "augment",
        );
        dir
    })
}

/// The same augmentation as a LeRobot dataset (graphs/dmd-lerobot.toml, PNG images).
fn lerobot_samples() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = support::scratch::per_process("torch-fixture-lerobot");
        let set = format!("dataset.path={}", dir.display());
        ok(
            dmdflow(&["--quiet", "run", "graphs/dmd-lerobot.toml", "--set", &set]),
            "dmd-lerobot",
        );
        dir
    })
}

const SEED: &str = "7";

/// Trains the paper's network a few steps at 32 px; returns the report.
fn train_torch(python: &Path, data: &Path, out: &Path, extra: &[&str]) -> Value {
    let (data, out_arg) = (data.to_str().unwrap(), out.to_str().unwrap());
    let mut args = vec![
        "train",
        data,
        "--out",
        out_arg,
        "--input-size",
        "32",
        "--batch",
        "8",
        "--threads",
        "2",
        "--seed",
        SEED,
        "--device",
        "cpu",
        "--quiet",
    ];
    args.extend_from_slice(extra);
    tool(python, &args);
    serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap()
}

/// `dmdflow train`'s validation counts for the fixture's shards with the same seed and the
/// default fraction (one step at 16 px: only the split is wanted).
fn dmdflow_split() -> Value {
    let out = fresh("dmdflow-split");
    let (shards, out) = (shards().to_str().unwrap(), out.to_str().unwrap());
    ok(
        dmdflow(&[
            "--quiet",
            "train",
            shards,
            "--out",
            out,
            "--steps",
            "1",
            "--input-size",
            "16",
            "--seed",
            SEED,
            "--threads",
            "1",
        ]),
        "dmdflow train",
    );
    let report: Value =
        serde_json::from_slice(&std::fs::read(Path::new(out).join("report.json")).unwrap())
            .unwrap();
    serde_json::json!({"train": report["train_samples"], "validation": report["validation_samples"]})
}

fn check_in_live_graphs(model: &Path) {
    let set = format!("policy.model={}", model.display());
    for graph in ["graphs/live.toml", "graphs/sim-eval.toml"] {
        ok(dmdflow(&["check", graph, "--set", &set]), graph);
    }
}

/// The fixture's first six frames (to 0.55 s) decoded to RGB8.
fn fixture_frames() -> Vec<image::RgbImage> {
    let options = ReadOptions {
        topics: vec!["/camera/image".into()],
        end_nanos: Some(550_000_000),
        ..ReadOptions::default()
    };
    LogReader::open(root().join("fixtures/push_demo.mcap"), &options)
        .unwrap()
        .map(|m| match m.unwrap().message.unwrap() {
            Message::CompressedImage(c) => image::load_from_memory(&c.data).unwrap().into_rgb8(),
            other => panic!("{other:?}"),
        })
        .collect()
}

/// policy-infer's actions on the fixture's first frames, through `dmdflow run` (decode as in
/// graphs/live.toml: the full 320x240 frame, which policy-infer crops and resizes).
fn engine_actions(model: &Path, dir: &Path) -> Vec<Value> {
    let actions = dir.join("actions.jsonl");
    let graph = format!(
        "[nodes.log]\nop = \"mcap-source\"\npaths = [\"{}\"]\ntopics = [\"/camera/image\"]\nend_nanos = 550000000\n\
         [nodes.decode]\nop = \"decode\"\ninputs.compressed = \"log.images\"\n\
         [nodes.policy]\nop = \"policy-infer\"\nmodel = \"{}\"\nthreads = 1\ninputs.images = \"decode.image\"\n\
         [nodes.actions]\nop = \"frame-log\"\npath = \"{}\"\ninputs.frames = \"policy.actions\"\n",
        root().join("fixtures/push_demo.mcap").display(),
        model.display(),
        actions.display()
    );
    let path = dir.join("policy.toml");
    std::fs::write(&path, graph).unwrap();
    ok(
        dmdflow(&["--quiet", "run", path.to_str().unwrap()]),
        "dmdflow run",
    );
    std::fs::read_to_string(&actions)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn write_f32(path: &Path, values: &[f32]) {
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(path, bytes).unwrap();
}

fn read_f32(path: &Path) -> Vec<f32> {
    std::fs::read(path)
        .unwrap()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

/// The largest |a - b| over the heads both carry, frame by frame.
fn worst_difference(engine: &[Value], torch: &Value, heads: &[&str]) -> f64 {
    let mut worst = 0.0f64;
    for (i, action) in engine.iter().enumerate() {
        for head in heads {
            let theirs = torch[head][i].as_array().unwrap();
            let ours: Vec<f64> = match &action[head] {
                Value::Array(v) => v.iter().map(|x| x.as_f64().unwrap()).collect(),
                x => vec![x.as_f64().unwrap()],
            };
            assert_eq!(ours.len(), theirs.len(), "{head}");
            for (a, b) in ours.iter().zip(theirs) {
                worst = worst.max((a - b.as_f64().unwrap()).abs());
            }
        }
    }
    worst
}

/// policy-infer against PyTorch on the fixture's frames: on the engine's own prepared inputs
/// (the parity bound), and with the tool preparing the frames itself (crop, torchvision's
/// resize), which shows how far the two preprocessings are apart. Returns (identical-input
/// difference, grey levels apart, output difference with the tool's own preprocessing).
fn engine_against_torch(python: &Path, trained: &Path, dir: &Path) -> (f64, f32, f64) {
    let model = trained.join("policy.onnx");
    let preprocess = Policy::open(&model, Device::Cpu, 1, IdleThreads::Spin)
        .unwrap()
        .preprocessing()
        .clone();
    let frames = fixture_frames();
    assert_eq!(frames.len(), 6);
    let (w, h) = frames[0].dimensions();
    let mut inputs = Vec::new();
    let mut rgb = Vec::new();
    for f in &frames {
        preprocess.apply(f.as_raw(), w, h, &mut inputs).unwrap();
        rgb.extend_from_slice(f.as_raw());
    }
    let (inputs_path, rgb_path, dumped) = (
        dir.join("inputs.f32"),
        dir.join("frames.u8"),
        dir.join("torch-inputs.f32"),
    );
    write_f32(&inputs_path, &inputs);
    std::fs::write(&rgb_path, &rgb).unwrap();
    let count = frames.len().to_string();
    let trained = trained.to_str().unwrap();
    let same_inputs: Value = serde_json::from_slice(
        &tool(
            python,
            &[
                "predict",
                trained,
                "--inputs",
                inputs_path.to_str().unwrap(),
                "--count",
                &count,
            ],
        )
        .stdout,
    )
    .unwrap();
    let own_inputs: Value = serde_json::from_slice(
        &tool(
            python,
            &[
                "predict",
                trained,
                "--rgb",
                rgb_path.to_str().unwrap(),
                "--width",
                &w.to_string(),
                "--height",
                &h.to_string(),
                "--count",
                &count,
                "--dump-inputs",
                dumped.to_str().unwrap(),
            ],
        )
        .stdout,
    )
    .unwrap();
    let engine = engine_actions(&model, dir);
    assert_eq!(engine.len(), frames.len());
    let heads: Vec<&str> = ["translation", "rotation", "gripper"]
        .into_iter()
        .filter(|h| same_inputs.get(h).is_some())
        .collect();
    // Grey levels: the normalised difference times std, times 255.
    let plane = inputs.len() / (3 * frames.len());
    let grey = inputs
        .iter()
        .zip(read_f32(&dumped))
        .enumerate()
        .map(|(i, (a, b))| (a - b).abs() * preprocess.std[(i / plane) % 3] * 255.0)
        .fold(0.0f32, f32::max);
    (
        worst_difference(&engine, &same_inputs, &heads),
        grey,
        worst_difference(&engine, &own_inputs, &heads),
    )
}

/// One short lockstep episode of `sim eval` with the policy in graphs/sim-eval.toml.
fn sim_eval_one_episode(model: &Path, dir: &Path) -> Value {
    let service = format!("dmdflow/test/torch/{}", std::process::id());
    let report = dir.join("eval.json");
    ok(
        Command::new(env!("CARGO_BIN_EXE_dmdflow"))
            .current_dir(root())
            .args(["sim", "eval", "--graph", "graphs/sim-eval.toml"])
            .arg("--set")
            .arg(format!("policy.model={}", model.display()))
            .arg("--set")
            .arg(format!("camera.service={service}/camera"))
            .arg("--set")
            .arg(format!("robot.service={service}/actions"))
            .arg("--camera-service")
            .arg(format!("{service}/camera"))
            .arg("--action-service")
            .arg(format!("{service}/actions"))
            .args(["--lockstep", "--episodes", "1", "--max-steps", "4"])
            .args(["--seed", "1000000"])
            .arg("--out")
            .arg(dir.join("eval"))
            .arg("--report")
            .arg(&report)
            .output()
            .unwrap(),
        "sim eval",
    );
    serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap()
}

#[test]
fn resnet18_on_the_fixtures_shards_runs_in_policy_infer_as_in_pytorch() {
    let Some(python) =
        support::torch_python("resnet18_on_the_fixtures_shards_runs_in_policy_infer_as_in_pytorch")
    else {
        return;
    };
    let out = fresh("shards");
    let report = train_torch(
        &python,
        shards(),
        &out,
        &["--steps", "3", "--augment-images"],
    );
    assert_eq!(report["steps"], 3);
    assert_eq!(report["step_loss"].as_array().unwrap().len(), 3);
    assert_eq!(report["preprocess"]["side"], 32);
    assert_eq!(report["heads"]["rotation"], false);
    // dmdflow train's split, to the sample: same seed, same fraction, by source frame.
    let split = dmdflow_split();
    assert_eq!(report["train_samples"], split["train"], "{split}");
    assert_eq!(report["validation_samples"], split["validation"], "{split}");
    assert!(report["validation_samples"]["real"].as_u64().unwrap() > 0);
    let export_diff = report["model"]["onnx_max_abs_diff"].as_f64().unwrap();
    assert!(export_diff < 1e-4, "{}", report["model"]);
    let curve = std::fs::read_to_string(out.join("loss.csv")).unwrap();
    assert_eq!(curve.lines().count(), 4, "{curve}");

    let model = out.join("policy.onnx");
    check_in_live_graphs(&model);
    let (same, grey, own) = engine_against_torch(&python, &out, &fresh("shards-parity"));
    eprintln!(
        "torch_policy (shards): export {export_diff:.2e}; policy-infer vs PyTorch on identical inputs \
         {same:.2e} (bound {ENGINE_PARITY:e}); torchvision's resize {grey:.2} grey levels from \
         resize_rgb8, outputs then {own:.2e} apart"
    );
    assert!(same <= ENGINE_PARITY, "policy-infer vs PyTorch: {same}");
    // torchvision's antialiased bilinear and resize_rgb8 are both PIL's convolution filter in
    // fixed point: a grey level apart at most (schemas/models.md).
    assert!(
        grey <= 1.01,
        "torchvision's resize vs resize_rgb8: {grey} grey levels"
    );

    let eval = sim_eval_one_episode(&model, &fresh("shards-eval"));
    assert_eq!(eval["episodes_run"], 1, "{eval}");
    assert_eq!(eval["episodes"][0]["frames"], 4, "{eval}");
}

#[test]
fn resnet18_trains_on_a_lerobot_dataset_dmdflow_wrote() {
    let Some(python) = support::torch_python("resnet18_trains_on_a_lerobot_dataset_dmdflow_wrote")
    else {
        return;
    };
    let out = fresh("lerobot");
    let report = train_torch(&python, lerobot_samples(), &out, &["--steps", "2"]);
    assert_eq!(report["steps"], 2);
    // The same frames as the shards, so the same split by source frame: `dmd.source_frame`
    // and the log named in meta/dmdflow.json stand for the shards' record.
    let split = dmdflow_split();
    assert_eq!(report["train_samples"], split["train"], "{split}");
    assert_eq!(report["validation_samples"], split["validation"], "{split}");
    assert_eq!(report["translation_units"], "metric");
    assert!(report["model"]["onnx_max_abs_diff"].as_f64().unwrap() < 1e-4);
    let model = out.join("policy.onnx");
    check_in_live_graphs(&model);
    let (same, _, _) = engine_against_torch(&python, &out, &fresh("lerobot-parity"));
    eprintln!("torch_policy (LeRobot): policy-infer vs PyTorch on identical inputs {same:.2e}");
    assert!(same <= ENGINE_PARITY, "policy-infer vs PyTorch: {same}");
}

#[test]
fn a_lerobot_act_policy_on_one_image_exports_and_matches_lerobots_pipeline() {
    let test = "a_lerobot_act_policy_on_one_image_exports_and_matches_lerobots_pipeline";
    if support::torch_python(test).is_none() {
        return;
    }
    let Some(python) = support::python_with(
        test,
        &["lerobot.policies.act.modeling_act"],
        "run .venv/bin/pip install --no-deps -r tests/requirements-lerobot.txt",
    ) else {
        return;
    };
    let dir = fresh("act");
    let policy = dir.join("act");
    ok(
        Command::new(&python)
            .arg(root().join("tests/python/make_act_policy.py"))
            .arg(lerobot_samples())
            .arg(&policy)
            .arg("2")
            .output()
            .unwrap(),
        "make_act_policy.py",
    );
    let model = dir.join("act.onnx");
    let dataset = lerobot_samples().to_str().unwrap();
    let summary: Value = serde_json::from_slice(
        &tool(
            &python,
            &[
                "export-lerobot",
                policy.to_str().unwrap(),
                "--dataset",
                dataset,
                "--out",
                model.to_str().unwrap(),
            ],
        )
        .stdout,
    )
    .unwrap();
    eprintln!("torch_policy (ACT): {summary}");
    assert_eq!(summary["side"], 256);
    assert!(
        summary["lerobot_pipeline_max_abs_diff"].as_f64().unwrap() < 1e-4,
        "{summary}"
    );
    check_in_live_graphs(&model);
    let policy = Policy::open(&model, Device::Cpu, 1, IdleThreads::Spin).unwrap();
    assert_eq!(
        (policy.preprocessing().mean, policy.preprocessing().std),
        ([0.0; 3], [1.0; 3]),
        "LeRobot's normaliser is inside the graph: the input is the image in [0, 1]"
    );
}
