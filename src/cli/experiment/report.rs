//! The report stage of `sim experiment`: reads every policy's evaluation, pairs the methods
//! on their seeds (`sim::results`, `sim::paired`) and writes `results.md`, `results.json`,
//! `results.png` and `timings.json`. The results depend only on what was computed (the same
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
    let mut outcomes = Vec::new();
    for e in episodes {
        outcomes.push(EpisodeOutcome {
            seed: number(e, "seed")? as u64,
            success: e["success"]
                .as_bool()
                .with_context(|| format!("{}: an episode without `success`", path.display()))?,
            final_distance_m: number(e, "puck_to_target_m")?,
            puck_moved_m: number(e, "puck_moved_m")?,
        });
    }
    let relative = dir.strip_prefix(out).unwrap_or(&dir).join("policy.onnx");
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
    let mut policy_dirs = Vec::new();
    for r in replicates {
        for &n in &args.demos {
            for &method in &args.methods {
                policy_dirs.push(policy_dir(r, n, method, args.trainer));
                let e = read_evaluation(out, r, n, method, args.trainer)?;
                misses.push(serde_json::json!({
                    "replicate": r.index, "demos": n, "method": method.name(),
                    "deadline_misses": e.deadline_misses,
                }));
                rows.push(e.row);
            }
        }
    }
    let summary = results::summarise(&rows);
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
        "comparisons": summary.comparisons,
    });
    let md = markdown(args, &command, &rows, &summary);
    let write = |name: &str, text: String| {
        let path = out.join(name);
        crate::output::write_atomic(&path, text.as_bytes())
            .map(drop)
            .with_context(|| format!("writing {}", path.display()))
    };
    write("results.md", md.clone())?;
    write("results.json", serde_json::to_string_pretty(&json)? + "\n")?;
    let png = out.join("results.png");
    results::write_chart(&summary.pooled, &png)
        .with_context(|| format!("writing {}", png.display()))?;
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
        "the puck's centre within {} m of the target's at the end of a step; the episode ends there (the judge of the paper's protocol), or after max_steps frames as a failure",
        crate::sim::SUCCESS_RADIUS_M
    )
}

fn markdown(args: &ExperimentArgs, command: &str, rows: &[ResultRow], summary: &Summary) -> String {
    let source = crate::program::built_from_text();
    format!(
        "# DMD vs BC in closed loop (simulated push), {} replicates\n\n## Pooled over replicates\n\n{}\n## Paired comparisons (same evaluation seeds)\n\nPer replicate: exact McNemar test on the discordant episodes. Pooled: the exact McNemar test on the discordant episodes summed over replicates (the exact conditional Mantel-Haenszel test for matched pairs, each evaluation seed its own stratum).\n\n{}\n## Per replicate\n\n{}\nSuccess: {}.\n\nCommand: `{command}`\n\nProgram: dmdflow executable SHA-256 {}, {source}.\n\nMachine: {}\n\nEvaluation: {} lockstep episodes per policy and replicate, at most {} frames each, starts at scale {}, execution noise {} m. Training: {}, {} steps, batch {}, input {} px, lr {} for every policy. Seeds: results.json.\n",
        args.replicates,
        results::pooled_markdown(&summary.pooled),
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
