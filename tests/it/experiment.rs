//! `dmdflow sim experiment`: its stages on their own (record with the demo gate, augment with
//! warp and render on the push settings), its refusals, and a reduced replicated run end to
//! end (few demos, training steps and episodes) that checks the pipeline and its
//! reproducibility (twice from clean, the second interrupted and resumed: the same result bytes), not the
//! numbers; and the same loop, tinier, with the paper's ResNet-18 trained in PyTorch
//! (`--trainer torch`; a SKIPPED line without tests/requirements-torch.txt, a failure in CI).

use sha2::Digest;
use std::path::Path;
use std::process::{Command, Output};

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn experiment(out: &Path, extra: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_dmdflow"))
        .current_dir(root())
        .args(["sim", "experiment", "--out"])
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

fn ok(out: &Output) {
    assert!(
        out.status.success(),
        "exit {:?}\nstdout:\n{}\nstderr:\n{}",
        out.status.code(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn json(path: &Path) -> serde_json::Value {
    let text =
        std::fs::read_to_string(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    serde_json::from_str(&text).unwrap()
}

/// Shard folder -> (real, synthesized) counts from its manifest.
fn counts(dir: &Path) -> (u64, u64) {
    let manifest = json(&dir.join("manifest.json"));
    let c = &manifest["extra"]["counts"];
    (
        c["real"].as_u64().unwrap_or(0),
        c["synthesized"].as_u64().unwrap_or(0),
    )
}

/// The real samples' JSON records of a shard folder's index, by key.
fn real_keys(dir: &Path) -> Vec<String> {
    std::fs::read_to_string(dir.join("index.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["kind"] == "real")
        .map(|v| v["key"].as_str().unwrap().to_owned())
        .collect()
}

#[test]
fn record_and_augment_stages_keep_successful_teleop_demos_and_label_on_the_push_settings() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("exp");
    let args = ["--replicates", "1", "--demos", "2", "--until", "augment"];
    let run = experiment(&out, &args);
    ok(&run);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        stderr.contains("[augment] ") && stderr.contains("graph.seed=0"),
        "commands are printed, with the replicate's seed: {stderr}"
    );
    let rep = out.join("replicate-1");
    let list = std::fs::read_to_string(rep.join("demos.list")).unwrap();
    let demos: Vec<&Path> = list.lines().map(Path::new).collect();
    assert_eq!(demos.len(), 2, "{list}");
    for demo in &demos {
        let stem = demo.file_stem().unwrap().to_str().unwrap();
        assert!(stem.starts_with("demo-"), "{stem}");
        let scene = dmdflow::sim::record::RecordedScene::read(demo).unwrap();
        assert!(scene.is_some(), "{} carries its scene", demo.display());
        // Demos start where the task is observable and are teleoperated.
        let metadata = dmdflow::mcapio::read_metadata(demo, "dmdflow.scene")
            .unwrap()
            .unwrap();
        let options = &metadata["options"];
        assert!(options.contains("\"observable\""), "{options}");
        assert!(options.contains("\"teleop\""), "{options}");
        let warp = rep.join(format!("augment-warp/{stem}"));
        let render = rep.join(format!("augment-render/{stem}"));
        let (real_w, synth_w) = counts(&warp);
        let (real_r, synth_r) = counts(&render);
        assert!(real_w > 10 && synth_w > 10, "{real_w} + {synth_w}");
        // The same views are made by both; only the synthesized pixels differ.
        assert_eq!((real_w, synth_w), (real_r, synth_r));
        assert_eq!(real_keys(&warp), real_keys(&render));
        // The push preset: unit-length labels for real and synthesized views alike.
        for line in std::fs::read_to_string(warp.join("index.jsonl"))
            .unwrap()
            .lines()
        {
            let v: serde_json::Value = serde_json::from_str(line).unwrap();
            let Some(t) = v["label"]["translation"].as_array() else {
                continue;
            };
            let norm = t
                .iter()
                .map(|x| x.as_f64().unwrap().powi(2))
                .sum::<f64>()
                .sqrt();
            assert!((norm - 1.0).abs() < 1e-6, "{line}");
        }
    }
    // Every seed tried is either kept or rejected, in order from the replicate's first seed.
    let seeds: Vec<u64> = demos
        .iter()
        .map(|d| {
            d.file_stem().unwrap().to_str().unwrap()[5..]
                .parse()
                .unwrap()
        })
        .collect();
    assert!(seeds[0] >= 1, "{seeds:?}");
    for seed in 1..seeds[1] {
        let name = format!("demo-{seed:06}.mcap");
        assert!(
            rep.join("demos").join(&name).exists()
                || rep.join("demos/rejected").join(&name).exists(),
            "seed {seed} was tried"
        );
    }
    // A second run finds everything done and changes nothing.
    let before = std::fs::read(rep.join("augment-render/manifest.json")).unwrap();
    ok(&experiment(&out, &args));
    assert_eq!(
        before,
        std::fs::read(rep.join("augment-render/manifest.json")).unwrap()
    );
}

#[test]
fn evaluation_seeds_overlapping_the_demos_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    // Replicate 2's demo block (100001..) reaches evaluation seed 150000.
    let run = experiment(
        &dir.path().join("exp"),
        &[
            "--replicates",
            "2",
            "--demos",
            "8",
            "--demo-seed",
            "1",
            "--eval-seed",
            "150000",
            "--until",
            "record",
        ],
    );
    assert_eq!(run.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(stderr.contains("overlap"), "{stderr}");
    assert!(!dir.path().join("exp/replicate-1").exists(), "nothing ran");
}

/// The results a run leaves, as bytes.
fn result_files(out: &Path) -> Vec<(String, Vec<u8>)> {
    ["results.json", "results.md", "results.png", "training.json"]
        .iter()
        .map(|name| (name.to_string(), std::fs::read(out.join(name)).unwrap()))
        .collect()
}

const REDUCED: [&str; 18] = [
    "--replicates",
    "2",
    "--demos",
    "1",
    "--methods",
    "bc,dmd-warp,constant-push,random",
    "--episodes",
    "3",
    "--max-steps",
    "10",
    "--train-steps",
    "4",
    "--batch",
    "4",
    "--input-size",
    "32",
    "--threads",
    "2",
];

/// What the reduced run reports beyond the pooled tables: the statistics over replicates
/// (checked against the per-replicate comparisons they come from) and every trained policy's
/// training report.
fn the_replicate_statistics_and_training_reports_are_there(
    out: &Path,
    results: &serde_json::Value,
) {
    for row in results["policies"].as_array().unwrap() {
        // No judge stop: every episode ran its 10 frames; the radii come from them.
        assert_eq!(row["frames"], 30, "{row}");
        let radii = row["at_radii"].as_array().unwrap();
        assert_eq!(radii.len(), 3, "{row}");
        assert_eq!(radii[1]["judged"], row["successes"], "the headline: {row}");
    }
    let comparisons = results["comparisons"].as_array().unwrap();
    // The replicate as the unit: one paired difference per replicate, its mean, interval and
    // the exact Wilcoxon p, with the pooled McNemar p kept beside it.
    let by_replicate = results["by_replicate"].as_array().unwrap();
    assert_eq!(by_replicate.len(), 6, "{by_replicate:?}");
    assert_eq!(by_replicate[0]["first"], "bc");
    assert_eq!(by_replicate[0]["second"], "dmd-warp");
    let pair = &by_replicate[0];
    let diffs: Vec<f64> = pair["differences_points"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d.as_f64().unwrap())
        .collect();
    assert_eq!(diffs.len(), 2, "{pair}");
    for (d, c) in diffs.iter().zip(comparisons) {
        assert!(
            (d - 100.0 * c["difference"].as_f64().unwrap()).abs() < 1e-9,
            "{pair}"
        );
    }
    assert!((pair["mean_points"].as_f64().unwrap() - (diffs[0] + diffs[1]) / 2.0).abs() < 1e-9);
    let p = pair["wilcoxon"]["p_value"].as_f64().unwrap();
    assert!(p >= 0.5, "two replicates cannot give less than 2/4: {pair}");
    assert_eq!(pair["pooled_mcnemar_p"], comparisons[2]["p_value"]);
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(
        md.contains("## Paired differences over replicates (the primary test)"),
        "{md}"
    );
    // Every policy's training report: a loss per step, and where its full report is.
    let training = json(&out.join("training.json"));
    let trained = training["policies"].as_array().unwrap();
    assert_eq!(trained.len(), 4, "the floors are not trained: {training}");
    for t in trained {
        assert_eq!(t["step_loss"].as_array().unwrap().len(), 4, "{t}");
        assert!(out.join(t["report"].as_str().unwrap()).is_file(), "{t}");
        assert_eq!(t["final_step_loss"], t["step_loss"][3], "{t}");
    }
}

/// The whole loop, reduced: 2 replicates of 1 demo, BC, DMD-warp and the two floors, a few
/// training steps, 3 episodes of 10 frames. Run from clean, rerun over its own folder, and from clean again interrupted
/// after training and resumed: the results are the same bytes each time.
#[test]
fn a_reduced_experiment_gives_the_same_results_from_clean_twice_and_resumed() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("exp");
    ok(&experiment(&out, &REDUCED));
    let first = result_files(&out);

    let results = json(&out.join("results.json"));
    let policies = results["policies"].as_array().unwrap();
    assert_eq!(policies.len(), 8, "2 replicates x 4 methods");
    for row in policies {
        assert_eq!(row["episodes"], 3, "{row}");
        assert_eq!(row["outcomes"].as_array().unwrap().len(), 3, "{row}");
        let rate = row["success_rate"].as_f64().unwrap();
        let [lo, hi] = [
            row["success_rate_95"][0].as_f64().unwrap(),
            row["success_rate_95"][1].as_f64().unwrap(),
        ];
        assert!(lo <= rate && rate <= hi, "{row}");
        let policy = out.join(row["policy"].as_str().unwrap());
        let eval = json(&policy.with_file_name("eval.json"));
        assert_eq!(eval["pacing"], "lockstep");
    }
    // Both methods of a replicate ran the replicate's seeds; replicates ran other seeds.
    let seeds = |row: &serde_json::Value| -> Vec<u64> {
        row["outcomes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|o| o["seed"].as_u64().unwrap())
            .collect()
    };
    assert_eq!(seeds(&policies[0]), seeds(&policies[1]));
    assert_eq!(seeds(&policies[0])[0], 10_000_000);
    assert_eq!(
        seeds(&policies[0]),
        seeds(&policies[3]),
        "the random floor too"
    );
    assert_eq!(seeds(&policies[4])[0], 10_100_000);
    assert!(
        out.join("replicate-2/floors/constant-push/eval.json")
            .is_file()
    );
    // A comparison per replicate and a pooled one.
    let comparisons = results["comparisons"].as_array().unwrap();
    assert_eq!(
        comparisons.len(),
        6 * 3,
        "6 pairs, each per replicate and pooled"
    );
    assert!(comparisons[2]["replicate"].is_null());
    the_replicate_statistics_and_training_reports_are_there(&out, &results);
    let exe = std::fs::read(env!("CARGO_BIN_EXE_dmdflow")).unwrap();
    let hash: String = sha2::Sha256::digest(&exe)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    assert_eq!(results["program_sha256"], hash);
    // BC trained on the real samples only, DMD with image augmentation.
    let stamp = |method: &str| {
        std::fs::read_to_string(out.join(format!(
            "replicate-1/policies/01-demos-{method}/train-command.txt"
        )))
        .unwrap()
    };
    assert!(stamp("bc").contains("--real-only") && !stamp("bc").contains("--augment-images"));
    assert!(stamp("dmd-warp").contains("--augment-images"));
    assert!(stamp("dmd-warp").contains(&format!("program {hash}")));

    // Every stage is kept on a rerun; a stage made by another program is redone.
    let stamp_path = out.join("replicate-2/policies/01-demos-bc/train-command.txt");
    let other = stamp("bc").replace(&hash, &"0".repeat(64));
    std::fs::write(&stamp_path, other).unwrap();
    let again = experiment(&out, &REDUCED);
    ok(&again);
    let stderr = String::from_utf8_lossy(&again.stderr);
    assert_eq!(
        stderr.matches("[train] done before, kept").count(),
        3,
        "{stderr}"
    );
    assert_eq!(
        stderr.matches("[eval] done before, kept").count(),
        3 + 4,
        "3 trained policies' and the 4 floors': {stderr}"
    );
    assert_eq!(
        result_files(&out),
        first,
        "a retrained policy is the same bytes"
    );

    // From clean again, interrupted after training and resumed.
    std::fs::remove_dir_all(&out).unwrap();
    let mut until: Vec<&str> = REDUCED.to_vec();
    until.extend(["--until", "train"]);
    ok(&experiment(&out, &until));
    assert!(!out.join("results.json").exists());
    ok(&experiment(&out, &REDUCED));
    assert_eq!(
        result_files(&out),
        first,
        "from clean again, resumed after training"
    );
    let timings = json(&out.join("timings.json"));
    assert!(timings["stages"]["eval_secs"].as_f64().is_some());
}

#[test]
fn the_torch_trainer_without_its_python_is_refused_before_anything_runs() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("exp");
    let missing = dir.path().join("no-venv/bin/python");
    let run = experiment(
        &out,
        &[
            "--replicates",
            "1",
            "--demos",
            "1",
            "--trainer",
            "torch",
            "--python",
            missing.to_str().unwrap(),
        ],
    );
    assert_eq!(run.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        stderr.contains(&format!("no {}", missing.display())) && stderr.contains("--python"),
        "names what it looked for: {stderr}"
    );
    assert!(!out.join("replicate-1").exists(), "nothing ran");

    // An option of the PyTorch trainer with the built-in one is a mistake, not ignored.
    let run = experiment(&out, &["--python", missing.to_str().unwrap()]);
    assert_eq!(run.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        stderr.contains("--python is for --trainer torch"),
        "{stderr}"
    );
}

/// What a `--trainer torch` run's results say: the trainer (script, its hash, the torch that
/// ran), the paper's learning rate, a success rate for every arm from a ResNet-18 trained in
/// PyTorch, and the stamps that name the script.
fn torch_results_name_the_trainer_and_rate_every_arm(out: &Path, files: &[(String, Vec<u8>)]) {
    let results = json(&out.join("results.json"));
    let trainer = &results["settings"]["trainer"];
    assert_eq!(trainer["name"], "torch", "{trainer}");
    assert!(
        trainer["command"]
            .as_str()
            .unwrap()
            .ends_with("train_policy.py train --arch resnet18"),
        "{trainer}"
    );
    assert_eq!(trainer["script_sha256"].as_str().unwrap().len(), 64);
    assert!(trainer["imagenet_weights_sha256"].is_null());
    let ran_on = trainer["ran_on"].as_array().unwrap();
    assert_eq!(ran_on.len(), 1, "{trainer}");
    assert!(
        ran_on[0].as_str().unwrap().starts_with("torch "),
        "{trainer}"
    );
    assert_eq!(results["settings"]["lr"], 1e-4, "the paper's learning rate");
    let md = String::from_utf8_lossy(&files[1].1);
    assert!(md.contains("PyTorch ResNet-18"), "{md}");

    let policies = results["policies"].as_array().unwrap();
    let methods: Vec<&str> = policies
        .iter()
        .map(|p| p["method"].as_str().unwrap())
        .collect();
    assert_eq!(methods, TORCH_ARMS);
    for row in policies {
        let rate = row["success_rate"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&rate), "{row}");
        assert_eq!(row["episodes"], 2, "{row}");
        let policy = row["policy"].as_str().unwrap();
        assert!(policy.starts_with("replicate-1/policies-torch/"), "{row}");
        let report = json(&out.join(policy).with_file_name("report.json"));
        assert_eq!(report["trainer"], "pytorch", "{policy}");
        assert_eq!(report["options"]["arch"], "resnet18", "{policy}");
        assert_eq!(report["steps"], 2, "{policy}");
        assert_eq!(report["options"]["seed"], 0, "{policy}");
    }
    assert_eq!(
        results["pooled"].as_array().unwrap().len(),
        TORCH_ARMS.len(),
        "every arm"
    );
    let stamp = std::fs::read_to_string(
        out.join("replicate-1/policies-torch/01-demos-bc/train-command.txt"),
    )
    .unwrap();
    assert!(
        stamp.contains("train_policy.py train ")
            && stamp.contains("--arch resnet18")
            && stamp.contains("--real-only"),
        "{stamp}"
    );
    assert!(
        stamp.contains("tools/train_policy.py\n"),
        "the script's hash: {stamp}"
    );
}

/// The arms the PyTorch run trains: between them every option the arms pass the trainer
/// (`--real-only` on the demos; `--augment-images` on synthesized samples, here the render
/// synthesizer's). BC + aug and DMD (warp) combine the same options over other folders; the
/// built-in trainer then trains all four on the same folder.
const TORCH_ARMS: [&str; 2] = ["bc", "dmd-render"];

/// The whole loop with the paper's ResNet-18 trained in PyTorch, as small as the options go:
/// one replicate of one demo, two arms, two training steps at 32 px, two short episodes.
/// Then the built-in trainer on the same folder trains its own policies (none of PyTorch's
/// is taken for one of its), and PyTorch's are kept on a rerun, giving the same results.
#[test]
fn a_tiny_experiment_trained_in_pytorch_names_the_trainer_and_rates_every_arm() {
    let test = "a_tiny_experiment_trained_in_pytorch_names_the_trainer_and_rates_every_arm";
    let Some(python) = crate::support::torch_python(test) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("exp");
    let methods = TORCH_ARMS.join(",");
    let tiny = [
        "--replicates",
        "1",
        "--demos",
        "1",
        "--episodes",
        "2",
        "--max-steps",
        "10",
        "--train-steps",
        "2",
        "--batch",
        "4",
        "--input-size",
        "32",
        "--threads",
        "2",
    ];
    let mut torch: Vec<&str> = tiny.to_vec();
    torch.extend(["--methods", &methods]);
    torch.extend(["--trainer", "torch", "--python", python.to_str().unwrap()]);
    ok(&experiment(&out, &torch));
    let first = result_files(&out);

    torch_results_name_the_trainer_and_rate_every_arm(&out, &first);

    // The built-in trainer trains its own policies, every arm's, in their own folder.
    let mut built_in: Vec<&str> = tiny.to_vec();
    built_in.extend(["--until", "train"]);
    let run = experiment(&out, &built_in);
    ok(&run);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert_eq!(stderr.matches("[train] done before").count(), 0, "{stderr}");
    assert_eq!(stderr.matches("[train] ").count(), 4, "{stderr}");
    assert!(
        out.join("replicate-1/policies/01-demos-bc/policy.onnx")
            .is_file()
    );

    // Back to PyTorch: its policies and evaluations are kept, the results the same bytes.
    let run = experiment(&out, &torch);
    ok(&run);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert_eq!(
        stderr.matches("[train] done before, kept").count(),
        TORCH_ARMS.len(),
        "{stderr}"
    );
    assert_eq!(
        stderr.matches("[eval] done before, kept").count(),
        TORCH_ARMS.len(),
        "{stderr}"
    );
    assert_eq!(result_files(&out), first);
}

#[test]
fn the_depth_arm_runs_on_push_3d_from_demos_recorded_with_depth() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("exp");
    let args = [
        "--scene",
        "push-3d",
        "--replicates",
        "1",
        "--demos",
        "1",
        "--methods",
        "dmd-warp,dmd-depth,constant-push",
        "--episodes",
        "2",
        "--max-steps",
        "10",
        "--train-steps",
        "4",
        "--batch",
        "4",
        "--input-size",
        "32",
    ];
    ok(&experiment(&out, &args));
    let results = json(&out.join("results.json"));
    assert_eq!(results["settings"]["scene"], "push-3d");
    let methods: Vec<&str> = results["policies"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["method"].as_str().unwrap())
        .collect();
    assert_eq!(methods, ["dmd-warp", "dmd-depth", "constant-push"]);
    // Every arm, the untrained floor too, is evaluated in the experiment's scene.
    for row in results["policies"].as_array().unwrap() {
        let policy = out.join(row["policy"].as_str().unwrap());
        let eval = json(&policy.with_file_name("eval.json"));
        assert_eq!(eval["scene"], "push-3d", "{}", row["method"]);
    }
    // The depth arm synthesized from the demos' own depth: its shards exist beside warp's,
    // the same real samples, its views made through /camera/depth.
    let replicate = out.join("replicate-1");
    let demo = std::fs::read_dir(replicate.join("demos"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|e| e == "mcap"))
        .expect("a kept demo");
    let inspect = Command::new(env!("CARGO_BIN_EXE_dmdflow"))
        .arg("inspect")
        .arg(&demo)
        .output()
        .unwrap();
    assert!(
        String::from_utf8_lossy(&inspect.stdout).contains("/camera/depth"),
        "{}",
        String::from_utf8_lossy(&inspect.stdout)
    );
    let stem = demo.file_stem().unwrap().to_string_lossy().into_owned();
    let (warp_real, warp_views) = counts(&replicate.join("augment-warp").join(&stem));
    let (depth_real, depth_views) = counts(&replicate.join("augment-depth").join(&stem));
    assert_eq!(depth_real, warp_real);
    assert!(
        depth_views > 0 && depth_views <= warp_views,
        "{depth_views} of {warp_views}"
    );
}
