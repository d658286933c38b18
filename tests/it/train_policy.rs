//! `dmdflow train` on the shipped fixture's shards: the loss falls, the ONNX model equals the
//! trainer's own forward pass through the real ONNX Runtime, the same run gives the same
//! bytes, resuming gives what an uninterrupted run gives, `--real-only` leaves the
//! synthesized views out, and the model passes `dmdflow check` in the live graph.

use crate::support;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use dmdflow::models::policy::Policy;
use dmdflow::models::runtime::{Device, IdleThreads};
use dmdflow::train::{TrainReport, Trained};

fn dmdflow(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_dmdflow"))
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("run dmdflow")
}

fn ok(output: &Output) {
    assert!(
        output.status.success(),
        "exit {:?}\nstdout:\n{}\nstderr:\n{}",
        output.status.code(),
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
}

/// The fixture augmented once (real and warped views with metric labels toward t+3).
fn shards() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = support::scratch::per_process("train-shards");
        let set = format!("shards.path={}", dir.display());
        ok(&dmdflow(&[
            "run",
            "graphs/augment.toml",
            "--set",
            &set,
            "--quiet",
        ]));
        dir
    })
}

fn train(out: &Path, extra: &[&str]) -> TrainReport {
    train_on_threads(out, "1", extra)
}

fn train_on_threads(out: &Path, threads: &str, extra: &[&str]) -> TrainReport {
    let shards = shards().to_str().unwrap().to_owned();
    let out_arg = out.to_str().unwrap().to_owned();
    let mut args = vec![
        "train",
        &shards,
        "--out",
        &out_arg,
        "--input-size",
        "32",
        "--batch",
        "16",
        "--lr",
        "1e-3",
        "--threads",
        threads,
        "--seed",
        "7",
        "--quiet",
    ];
    args.extend_from_slice(extra);
    ok(&dmdflow(&args));
    let report = std::fs::read(out.join("report.json")).unwrap();
    serde_json::from_slice(&report).unwrap()
}

fn fresh(name: &str) -> support::scratch::Scratch {
    support::scratch::scratch(&format!("train-{name}"))
}

#[test]
fn training_lowers_the_loss_and_the_onnx_model_is_the_trained_network() {
    let out = fresh("parity");
    let report = train(&out, &["--epochs", "4"]);
    assert!(report.train_samples.real > 0 && report.train_samples.synthesized > 0);
    assert!(
        report.validation_samples.real > 0,
        "a validation split was held out"
    );
    let first = &report.step_loss[..4];
    let last = &report.step_loss[report.step_loss.len() - 4..];
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    assert!(
        mean(last) < 0.8 * mean(first),
        "the training loss fell: first steps {first:?}, last steps {last:?}"
    );
    assert_eq!(report.epochs.len(), 4);
    assert!(report.epochs.iter().all(|e| e.val_loss.is_some()));
    assert!(report.model.onnx_max_abs_diff < 1e-4, "{:?}", report.model);
    assert!(out.join("loss.png").is_file());

    // Independently of the trainer's own check: the network loaded from its checkpoint and
    // the ONNX model in ONNX Runtime, on frames of the fixture log they were not fed as such.
    let trained = Trained::load(&out).unwrap();
    let mut policy =
        Policy::open(&out.join("policy.onnx"), Device::Cpu, 1, IdleThreads::Spin).unwrap();
    assert_eq!(
        policy.preprocessing().side,
        32,
        "the model carries its input size"
    );
    let mut worst = 0.0f32;
    for seed in 0..4u8 {
        let (w, h) = (320u32, 240u32);
        let rgb: Vec<u8> = (0..w * h * 3)
            .map(|i| {
                (i as u8)
                    .wrapping_mul(31)
                    .wrapping_add(seed.wrapping_mul(77))
            })
            .collect();
        let ours = trained.predict(&rgb, w, h).unwrap();
        let mut input = Vec::new();
        policy
            .preprocessing()
            .clone()
            .apply(&rgb, w, h, &mut input)
            .unwrap();
        let (onnx, _) = policy.run(&input, 1).unwrap();
        for (a, b) in ours.translation.iter().zip(onnx[0].translation) {
            worst = worst.max((a - b).abs());
        }
    }
    assert!(
        worst < 1e-4,
        "ONNX Runtime vs the trainer's forward pass: {worst}"
    );

    // The live graph accepts it.
    let model = format!("policy.model={}", out.join("policy.onnx").display());
    ok(&dmdflow(&["check", "graphs/live.toml", "--set", &model]));
}

#[test]
fn same_shards_seed_and_threads_give_the_same_model_bytes_and_resume_continues_exactly() {
    let a = fresh("det-a");
    let b = fresh("det-b");
    train(&a, &["--epochs", "2"]);
    train(&b, &["--epochs", "2"]);
    let bytes = |d: &Path| std::fs::read(d.join("policy.onnx")).unwrap();
    assert!(
        bytes(&a) == bytes(&b),
        "two identical runs gave different models"
    );

    // Two more epochs on top of the first two equal four from the start.
    let resumed = train(&a, &["--epochs", "4", "--resume"]);
    assert_eq!(resumed.resumed_after_epoch, Some(1));
    let straight = fresh("det-straight");
    train(&straight, &["--epochs", "4"]);
    assert!(
        bytes(&a) == bytes(&straight),
        "resumed training differs from uninterrupted training"
    );
}

/// The hard property of the trainer: 1, 2 and 3 worker threads write the same bytes (model,
/// checkpoint, every loss in the report). A batch of 16 is two chunks of 8: one thread takes
/// both, two take one each, three leave one idle; an epoch's last batch is smaller.
/// Augmentation and the validation pass run too. (The unit test in `train::fit` holds a
/// batch of chunks 8, 8 and 5 to the same for 1 to 5 threads.)
#[test]
fn the_thread_count_changes_no_byte_of_the_model_the_checkpoint_or_the_losses() {
    let extra = ["--epochs", "2", "--augment-images"];
    let runs: Vec<(support::scratch::Scratch, TrainReport)> = ["1", "2", "3"]
        .into_iter()
        .map(|threads| {
            let out = fresh(&format!("threads-{threads}"));
            let report = train_on_threads(&out, threads, &extra);
            (out, report)
        })
        .collect();
    let files = [
        "policy.onnx",
        "checkpoint/params.f32",
        "checkpoint/adam_m.f32",
        "checkpoint/adam_v.f32",
    ];
    let (first, first_report) = &runs[0];
    assert!(first_report.epochs.iter().all(|e| e.val_loss.is_some()));
    for (out, report) in &runs[1..] {
        assert_eq!(report.threads, report.options.threads);
        for file in files {
            let (a, b) = (
                std::fs::read(first.join(file)).unwrap(),
                std::fs::read(out.join(file)).unwrap(),
            );
            assert!(
                a == b,
                "{file}: 1 thread and {} threads differ",
                report.threads
            );
        }
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(
            bits(&first_report.step_loss),
            bits(&report.step_loss),
            "step losses, {} threads",
            report.threads
        );
        for (a, b) in first_report.epochs.iter().zip(&report.epochs) {
            assert_eq!(a.train_loss.to_bits(), b.train_loss.to_bits());
            assert_eq!(a.val_loss.map(f64::to_bits), b.val_loss.map(f64::to_bits));
        }
        assert_eq!(first_report.model.sha256, report.model.sha256);
    }
}

#[test]
fn real_only_trains_on_real_views_and_counts_the_rest() {
    let out = fresh("bc");
    let report = train(&out, &["--steps", "3", "--real-only"]);
    assert_eq!(report.train_samples.synthesized, 0);
    assert_eq!(report.validation_samples.synthesized, 0);
    assert!(report.left_out_synthesized > 0);
    assert_eq!(report.steps, 3);
}

#[test]
fn bad_input_and_options_fail_loudly() {
    let empty = fresh("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let out = fresh("bad-out");
    let o = out.to_str().unwrap();
    let e = empty.to_str().unwrap();
    let no_shards = dmdflow(&["train", e, "--out", o, "--quiet"]);
    assert_eq!(no_shards.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&no_shards.stderr);
    assert!(
        stderr.contains("no shard folder") && stderr.contains(e),
        "{stderr}"
    );

    let shard_dir = shards().to_str().unwrap().to_owned();
    let bad_size = dmdflow(&[
        "train",
        &shard_dir,
        "--out",
        o,
        "--input-size",
        "8",
        "--quiet",
    ]);
    assert_eq!(bad_size.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad_size.stderr).contains("--input-size"));

    let no_checkpoint = dmdflow(&["train", &shard_dir, "--out", o, "--resume", "--quiet"]);
    assert_eq!(no_checkpoint.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&no_checkpoint.stderr).contains("no checkpoint"));

    // A shard changed after it was written is named, not trained on.
    let copy = fresh("tampered");
    std::fs::create_dir_all(&copy).unwrap();
    for entry in std::fs::read_dir(shards()).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), copy.join(entry.file_name())).unwrap();
    }
    let shard = copy.join("shard-000000.tar");
    let mut bytes = std::fs::read(&shard).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0xff;
    std::fs::write(&shard, bytes).unwrap();
    let tampered = dmdflow(&["train", copy.to_str().unwrap(), "--out", o, "--quiet"]);
    assert_eq!(tampered.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&tampered.stderr);
    assert!(
        stderr.contains("shard-000000.tar") && stderr.contains("SHA-256"),
        "{stderr}"
    );
    assert!(!out.join("policy.onnx").exists(), "no model from bad input");
}
