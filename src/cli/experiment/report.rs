//! The report stage of `sim experiment`: reads every policy's evaluation, pairs the methods
//! on their seeds (`sim::results`, `sim::paired`, `sim::replicate_stats`) and writes
//! `results.md`, `results.json`, `results.png`, `training.json` (every policy's training
//! report) and `timings.json`. The results depend only on what was computed (the same
//! program and options give the same bytes, resumed or not); what depends on the machine's
//! speed (stage times, deadline misses) goes to `timings.json`.

use std::path::Path;

use anyhow::Context;
use serde::Serialize;

use super::trainer;
use super::{Demos, ExperimentArgs, Replicate, policy_dir};
use crate::sim::expert::TELEOP;
use crate::sim::results::{self, EpisodeOutcome, ResultRow, Summary};

/// Seconds per stage, for `timings.json`.
#[derive(Debug, Default, Serialize)]
pub struct Timings {
    pub record_secs: f64,
    pub augment_secs: f64,
    pub train_secs: f64,
    pub eval_secs: f64,
}

/// A policy's evaluation as read from its `eval.json`.
struct Evaluation {
    row: ResultRow,
    deadline_misses: u64,
}

fn read_evaluation(
    out: &Path,
    r: &Replicate,
    demos: usize,
    method: super::Method,
    trainer: trainer::Trainer,
) -> anyhow::Result<Evaluation> {
    let dir = policy_dir(r, demos, method, trainer);
    let path = dir.join("eval.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("reading the evaluation report {}", path.display()))?;
    let report: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))?;
    let number = |v: &serde_json::Value, key: &str| {
        v[key]
            .as_f64()
            .with_context(|| format!("{}: no number `{key}`", path.display()))
    };
    let episodes = report["episodes"]
        .as_array()
        .with_context(|| format!("{}: no `episodes` list", path.display()))?;
    anyhow::ensure!(
        report["stop_on_success"] == false,
        "{}: the episodes were stopped by the judge (`stop_on_success` is not false); the experiment evaluates with `sim eval --no-stop`",
        path.display()
    );
    let mut outcomes = Vec::new();
    for e in episodes {
        // Run without the judge: the judge's verdict at 2 cm is the least distance it saw.
        let min_distance_m = number(e, "min_puck_to_target_m")?;
        outcomes.push(EpisodeOutcome {
            seed: number(e, "seed")? as u64,
            success: min_distance_m < crate::sim::SUCCESS_RADIUS_M,
            final_distance_m: number(e, "puck_to_target_m")?,
            min_distance_m,
            puck_moved_m: number(e, "puck_moved_m")?,
        });
    }
    let relative = if method.trained() {
        dir.strip_prefix(out).unwrap_or(&dir).join("policy.onnx")
    } else {
        dir.strip_prefix(out).unwrap_or(&dir).join("eval.json")
    };
    Ok(Evaluation {
        row: ResultRow::new(
            r.index,
            demos,
            method.name(),
            relative.display().to_string(),
            number(&report, "frames")? as u64,
            outcomes,
        ),
        deadline_misses: number(&report, "deadline_misses")? as u64,
    })
}

/// Reads every policy's evaluation and writes the results and the timings.
pub fn write(
    args: &ExperimentArgs,
    out: &Path,
    replicates: &[Replicate],
    demos: &[Demos],
    timings: &Timings,
) -> anyhow::Result<()> {
    let mut rows = Vec::new();
    let mut misses = Vec::new();
    let mut trained = Vec::new();
    for r in replicates {
        for &n in &args.demos {
            for &method in &args.methods {
                let e = read_evaluation(out, r, n, method, args.trainer)?;
                if method.trained() {
                    trained.push((policy_dir(r, n, method, args.trainer), e.row.clone()));
                }
                misses.push(serde_json::json!({
                    "replicate": r.index, "demos": n, "method": method.name(),
                    "deadline_misses": e.deadline_misses,
                }));
                rows.push(e.row);
            }
        }
    }
    let summary = results::summarise(&rows);
    let policy_dirs: Vec<std::path::PathBuf> = trained.iter().map(|(d, _)| d.clone()).collect();
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let source = crate::program::built_from();
    let reps: Vec<serde_json::Value> = replicates
        .iter()
        .zip(demos)
        .map(|(r, d)| {
            serde_json::json!({
                "replicate": r.index,
                "demo_seeds_kept": d.kept_seeds,
                "demo_seeds_rejected": d.rejected_seeds,
                "eval_seeds": [r.eval_seed, r.eval_seed + args.episodes - 1],
                "train_seed": r.seed,
                "augment_graph_seed": r.seed,
            })
        })
        .collect();
    let json = serde_json::json!({
        "command": command,
        "program_sha256": crate::program::identity(),
        "source": source,
        "machine": machine(),
        "settings": settings(args, &policy_dirs)?,
        "replicates": reps,
        "policies": rows,
        "pooled": summary.pooled,
        "by_replicate": summary.by_replicate,
        "comparisons": summary.comparisons,
    });
    let md = markdown(args, &command, &rows, &summary);
    let write = |name: &str, text: String| {
        let path = out.join(name);
        crate::output::write_atomic(&path, text.as_bytes())
            .map(drop)
            .with_context(|| format!("writing {}", path.display()))
    };
    let training = training_reports(out, &trained)?;
    write(
        "training.json",
        serde_json::to_string_pretty(&training)? + "\n",
    )?;
    write("results.md", md.clone())?;
    write("results.json", serde_json::to_string_pretty(&json)? + "\n")?;
    let png = out.join("results.png");
    results::write_chart(&summary, &png).with_context(|| format!("writing {}", png.display()))?;
    // Timings name the code too: a speed is a property of the build that ran.
    let timing = serde_json::json!({
        "program_sha256": crate::program::identity(),
        "source": source,
        "stages": timings,
        "deadline_misses": misses,
    });
    write(
        "timings.json",
        serde_json::to_string_pretty(&timing)? + "\n",
    )?;
    print!("{md}");
    Ok(())
}

/// Every policy's training report as `training.json` keeps it: the loss of every step and
/// every epoch's training and validation loss, the sample counts and the model's SHA-256,
/// from the trainer's own `report.json` (either trainer's: the fields they share). Speeds and
/// the command line (absolute paths, this machine's) are left out so that the file is the
/// same bytes for the same program and options; the full report stays beside each policy.
fn training_reports(
    out: &Path,
    trained: &[(std::path::PathBuf, ResultRow)],
) -> anyhow::Result<serde_json::Value> {
    let mut policies = Vec::new();
    for (dir, row) in trained {
        let path = dir.join("report.json");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading the training report {}", path.display()))?;
        let report: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("{} is not JSON", path.display()))?;
        let step_loss = report["step_loss"].as_array().with_context(|| {
            format!(
                "{}: no `step_loss` list (not a training report)",
                path.display()
            )
        })?;
        let epochs: Vec<serde_json::Value> = report["epochs"]
            .as_array()
            .map(|epochs| {
                epochs
                    .iter()
                    .map(|e| {
                        serde_json::json!({
                            "epoch": e["epoch"], "step": e["step"],
                            "train_loss": e["train_loss"], "val_loss": e["val_loss"],
                        })
                    })
                    .collect()
            })
            .unwrap_or_default();
        let relative = path.strip_prefix(out).unwrap_or(&path);
        policies.push(serde_json::json!({
            "replicate": row.replicate,
            "demos": row.demos,
            "method": row.method,
            "report": relative.display().to_string(),
            "steps": report["steps"],
            "train_samples": report["train_samples"],
            "validation_samples": report["validation_samples"],
            "final_step_loss": step_loss.last(),
            "last_val_loss": epochs.last().map(|e| e["val_loss"].clone()),
            "model_sha256": report["model"]["sha256"],
            "epochs": epochs,
            "step_loss": step_loss,
        }));
    }
    Ok(serde_json::json!({
        "program_sha256": crate::program::identity(),
        "policies": policies,
    }))
}

/// The options every policy shared, as results.json records them.
fn settings(
    args: &ExperimentArgs,
    policy_dirs: &[std::path::PathBuf],
) -> anyhow::Result<serde_json::Value> {
    Ok(serde_json::json!({
        "trainer": trainer::describe(args, policy_dirs)?,
        "replicates": args.replicates,
        "demos": args.demos,
        "methods": args.methods,
        "episodes_per_policy": args.episodes,
        "max_steps": args.max_steps,
        "train_steps": args.train_steps,
        "batch": args.batch,
        "input_size": args.input_size,
        "lr": args.lr(),
        "eval_noise_m": args.noise_m,
        "eval_start_scale": args.start_scale,
        "scene": args.scene.name(),
        "demo_start_scale": 1.0,
        "teleop": TELEOP,
        "augment_set": args.augment_set,
        "success": success_rule(),
    }))
}

/// What counts as a success, in words (schemas/sim.md, "Success").
fn success_rule() -> String {
    format!(
        "the headline: the puck's centre within {} m of the target's at the end of some step (the judge of the paper's protocol, which would end the episode there), else a failure after max_steps frames. Episodes run all max_steps frames without the judge (sim eval --no-stop), recording the least distance the judge saw, so the same episodes also give the judge at 1 and 3 cm and the stricter rule: the puck within the radius when the frames ran out",
        crate::sim::SUCCESS_RADIUS_M
    )
}

fn markdown(args: &ExperimentArgs, command: &str, rows: &[ResultRow], summary: &Summary) -> String {
    let source = crate::program::built_from_text();
    format!(
        "# DMD vs BC in closed loop (simulated push), {} replicates\n\n## Paired differences over replicates (the primary test)\n\nEach replicate trains one policy per arm, so the unit is the replicate: per demo count and pair of arms, each replicate's paired difference in success rate (points, first minus second, on the replicate's shared evaluation seeds), their mean with Student's 95% t-interval, and the exact two-sided Wilcoxon signed-rank p over the replicates (zero differences dropped, ties at their mean rank, the exact null of those ranks). The pooled McNemar p over episodes is the secondary figure: it treats the episodes of one policy as independent.\n\n{}\n## Pooled over replicates\n\n{}\n## Success by radius and rule (pooled; the same episodes)\n\nJudge: the puck came within the radius at some step (the paper's protocol stops the episode there; 2 cm is the headline above). At end: the episode ran its frames without the judge and the puck ended within the radius. The policies cannot stop by themselves (unit-direction labels, every move a 1 cm step), so the at-end rule asks a pushing policy to leave the puck in the disc.\n\n{}\n## Paired comparisons over episodes (secondary; same evaluation seeds)\n\nPer replicate: exact McNemar test on the discordant episodes. Pooled: the exact McNemar test on the discordant episodes summed over replicates (the exact conditional Mantel-Haenszel test for matched pairs, each evaluation seed its own stratum).\n\n{}\n## Per replicate\n\n{}\nSuccess: {}.\n\nCommand: `{command}`\n\nProgram: dmdflow executable SHA-256 {}, {source}.\n\nMachine: {}\n\nEvaluation: {} lockstep episodes per policy and replicate, at most {} frames each, starts at scale {}, execution noise {} m. Training: {}, {} steps, batch {}, input {} px, lr {} for every policy. Seeds: results.json.\n",
        args.replicates,
        results::by_replicate_markdown(&summary.by_replicate),
        results::pooled_markdown(&summary.pooled),
        results::radii_markdown(&summary.pooled),
        results::comparisons_markdown(&summary.comparisons),
        results::markdown(rows),
        success_rule(),
        crate::program::identity(),
        machine(),
        args.episodes,
        args.max_steps,
        args.start_scale,
        args.noise_m,
        trainer::words(args),
        args.train_steps,
        args.batch,
        args.input_size,
        args.lr(),
    )
}

/// The machine, in words: cores and CPU model.
fn machine() -> String {
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, m)| m.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown CPU".to_owned());
    format!("{cores} cores, {model}")
}
