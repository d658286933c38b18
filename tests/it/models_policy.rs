//! policy-infer on the real ONNX Runtime: its actions equal ONNX Runtime's own output (Python
//! onnxruntime) for the same model and input, and a wrong or missing model fails at graph
//! start.

use crate::support;

use std::path::{Path, PathBuf};
use std::process::Command;

use dmdflow::codecs::Message;
use dmdflow::graph;
use dmdflow::mcapio::{LogReader, ReadOptions};
use dmdflow::models::policy;
use dmdflow::operator::Outcome;
use dmdflow::runtime::{RunOptions, run};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/push_demo.mcap")
}

/// The fixture's first frames (up to 0.55 s: six frames) through policy-infer.
fn policy_graph(dir: &Path, model: &Path, batch: usize) -> String {
    format!(
        "[nodes.log]\nop = \"mcap-source\"\npaths = [\"{}\"]\ntopics = [\"/camera/image\"]\nend_nanos = 550000000\n\
         [nodes.decode]\nop = \"decode\"\ninputs.compressed = \"log.images\"\n\
         [nodes.policy]\nop = \"policy-infer\"\nmodel = \"{}\"\nthreads = 1\nbatch = {batch}\ninputs.images = \"decode.image\"\n\
         [nodes.actions]\nop = \"frame-log\"\npath = \"{}\"\ninputs.frames = \"policy.actions\"\n",
        fixture().display(),
        model.display(),
        dir.join(format!("actions{batch}.jsonl")).display()
    )
}

#[test]
fn policy_infer_equals_onnx_runtime_own_output() {
    let models = support::models_dir();
    let model = models.join("policy_resnet18.onnx");
    let dir = tempfile::tempdir().unwrap();
    // The input the engine gives the network, built independently of the graph run.
    let mut input = Vec::new();
    let options = ReadOptions {
        topics: vec!["/camera/image".into()],
        end_nanos: Some(550_000_000),
        ..ReadOptions::default()
    };
    let mut frames = 0;
    for m in LogReader::open(fixture(), &options).unwrap() {
        let Message::CompressedImage(c) = m.unwrap().message.unwrap() else {
            panic!()
        };
        let rgb = image::load_from_memory(&c.data).unwrap().into_rgb8();
        policy::preprocess(rgb.as_raw(), rgb.width(), rgb.height(), &mut input).unwrap();
        frames += 1;
    }
    assert_eq!(frames, 6);
    let raw = dir.path().join("input.f32");
    std::fs::write(
        &raw,
        input
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect::<Vec<u8>>(),
    )
    .unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/run_policy.py");
    let out = Command::new(support::python())
        .arg(&script)
        .arg(&model)
        .arg(&raw)
        .arg(frames.to_string())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let theirs: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();

    for batch in [1, 4] {
        let text = policy_graph(dir.path(), &model, batch);
        let g = graph::validate("p.toml", &text, &dir.path().join("p.toml"), &[])
            .unwrap_or_else(|r| panic!("{r}"));
        let report = run(&g, RunOptions::default()).unwrap();
        assert_eq!(report.outcome, Outcome::Complete, "{:?}", report.failure);
        let node = report.nodes.iter().find(|n| n.node == "policy").unwrap();
        assert!(
            node.timings_secs["network"] > 0.0 && node.timings_secs["network"] <= node.busy_secs
        );
        let actions: Vec<serde_json::Value> =
            std::fs::read_to_string(dir.path().join(format!("actions{batch}.jsonl")))
                .unwrap()
                .lines()
                .map(|l| serde_json::from_str(l).unwrap())
                .collect();
        assert_eq!(actions.len(), frames);
        for (i, action) in actions.iter().enumerate() {
            assert_eq!(
                action["sequence"], i as u64,
                "actions keep frame order and carry the frame's origin"
            );
            assert_eq!(action["stamp_nanos"], i as u64 * 100_000_000);
            for (field, width) in [("translation", 3), ("rotation", 3), ("gripper", 1)] {
                let reference = &theirs[field][i];
                for j in 0..width {
                    let want = reference[j].as_f64().unwrap();
                    let got = if width == 1 {
                        action[field].as_f64().unwrap()
                    } else {
                        action[field][j].as_f64().unwrap()
                    };
                    // Same runtime, same input: equal up to float32 rounding of a batched kernel.
                    assert!(
                        (got - want).abs() <= 1e-5 * want.abs().max(1e-3),
                        "batch {batch} frame {i} {field}[{j}]: {got} vs {want}"
                    );
                }
            }
        }
    }
}

#[test]
fn a_wrong_or_missing_model_fails_at_graph_start_with_what_was_expected() {
    let models = support::models_dir();
    let dir = tempfile::tempdir().unwrap();
    let wrong = graph::validate(
        "p.toml",
        &policy_graph(dir.path(), &models.join("exact_score_ve.onnx"), 1),
        &dir.path().join("p.toml"),
        &[],
    )
    .unwrap_err();
    let message = &wrong.problems[0].message;
    assert_eq!(wrong.problems[0].code, "param-invalid");
    assert!(message.contains("exact_score_ve.onnx: not a policy model: no input `image` (expected float32 [batch, 3, side>=16, side>=16]; the model has inputs x, sigma, target)"), "{message}");
    assert!(
        message.contains("no output `translation` (expected float32 [batch, 3]"),
        "{message}"
    );
    let missing = graph::validate(
        "p.toml",
        &policy_graph(dir.path(), &dir.path().join("nope.onnx"), 1),
        &dir.path().join("p.toml"),
        &[],
    )
    .unwrap_err();
    assert!(
        missing.problems[0]
            .message
            .contains("nope.onnx: no such file"),
        "{}",
        missing.problems[0].message
    );
    let garbage = dir.path().join("garbage.onnx");
    std::fs::write(&garbage, b"not a model").unwrap();
    let bad = graph::validate(
        "p.toml",
        &policy_graph(dir.path(), &garbage, 1),
        &dir.path().join("p.toml"),
        &[],
    )
    .unwrap_err();
    assert!(
        bad.problems[0].message.contains("cannot open model"),
        "{}",
        bad.problems[0].message
    );
}

#[test]
fn a_gpu_device_without_the_gpu_runtime_says_what_to_install() {
    let models = support::models_dir();
    let dir = tempfile::tempdir().unwrap();
    let text = policy_graph(dir.path(), &models.join("policy_resnet18.onnx"), 1)
        .replace("threads = 1", "threads = 1\ndevice = \"cuda\"");
    match graph::validate("p.toml", &text, &dir.path().join("p.toml"), &[]) {
        // A machine with the GPU runtime and a GPU accepts the graph.
        Ok(_) => eprintln!("CUDA execution provider available here: the GPU path was accepted"),
        Err(report) => {
            let message = &report.problems[0].message;
            assert!(
                message.contains("execution provider CUDA is not available")
                    && message.contains("onnxruntime-gpu"),
                "{message}"
            );
        }
    }
}
