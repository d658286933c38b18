//! `dmdflow sim experiment`: the learning loop end to end. Records scripted-expert
//! demonstrations, augments them with DMD (a bulk run of `graphs/augment.toml` for `warp` and
//! `graphs/augment-render.toml` for `render`), trains BC (real samples only) and DMD policies
//! with the same budget (`dmdflow train`), evaluates each in closed loop (`sim eval
//! --lockstep` on `graphs/sim-eval.toml`, held-out seeds), and writes the results table
//! (markdown, JSON) and a bar chart. Each stage is an ordinary `dmdflow` command run as a
//! child process, printed before it runs, so any one can be rerun by hand; a stage whose
//! output exists from the same command is not redone, so an interrupted run resumes.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::Context;
use clap::{Args, ValueEnum};
use serde::Serialize;

use super::exit;
use crate::sim::record::{RecordOptions, record};
use crate::sim::results::{self, ResultRow};
use crate::sim::{ExpertOptions, StartSpread};

/// The stages, in order; `--until` stops after one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, ValueEnum)]
pub enum Stage {
    Record,
    Augment,
    Train,
    Eval,
    Report,
}

/// A policy's training recipe.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Behaviour cloning: the real samples only (`train --real-only`).
    Bc,
    /// DMD with the plane-warp synthesizer.
    DmdWarp,
    /// DMD with the exact ray-cast synthesizer (the upper bound).
    DmdRender,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Bc => "bc",
            Method::DmdWarp => "dmd-warp",
            Method::DmdRender => "dmd-render",
        }
    }

    /// The synthesizer whose shards the method trains on (BC reads the real samples of the
    /// warp run: real samples are the same in both).
    fn synthesizer(self) -> &'static str {
        match self {
            Method::Bc | Method::DmdWarp => "warp",
            Method::DmdRender => "render",
        }
    }
}

/// Options of `sim experiment`.
#[derive(Debug, Clone, Args)]
pub struct ExperimentArgs {
    /// Everything goes here: demos/, augment-warp/, augment-render/, policies/, results.*.
    #[arg(long, default_value = "out/experiment")]
    pub out: PathBuf,
    /// Demonstration counts; each trains its policies on the first N demos.
    #[arg(long, value_delimiter = ',', default_value = "8,16,24")]
    pub demos: Vec<usize>,
    /// Policies per demonstration count.
    #[arg(long, value_delimiter = ',', default_value = "bc,dmd-warp,dmd-render")]
    pub methods: Vec<Method>,
    /// Evaluation episodes per policy.
    #[arg(long, default_value_t = 30)]
    pub episodes: u64,
    /// Frames per evaluation episode at most (ends early on success).
    #[arg(long, default_value_t = 120)]
    pub max_steps: u64,
    /// Training steps per policy, the same for every method (`train --steps`).
    #[arg(long, default_value_t = 3000)]
    pub train_steps: u64,
    /// `train --batch`, when given.
    #[arg(long)]
    pub batch: Option<usize>,
    /// `train --input-size`, when given.
    #[arg(long)]
    pub input_size: Option<u32>,
    /// `train --lr`, when given.
    #[arg(long)]
    pub lr: Option<f64>,
    /// Training seed (the same for every policy).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Threads for training and for the policy in evaluation.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Logs augmented at the same time.
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// Demonstration i is recorded with seed DEMO_SEED + i.
    #[arg(long, default_value_t = 1)]
    pub demo_seed: u64,
    /// Evaluation episode i runs seed EVAL_SEED + i; must not overlap the demos' seeds.
    #[arg(long, default_value_t = 1_000_000)]
    pub eval_seed: u64,
    /// Evaluation execution noise per axis and move (m), `sim eval --noise-m`.
    #[arg(long, default_value_t = crate::sim::robot::EXECUTION_NOISE_M)]
    pub noise_m: f64,
    /// Evaluation start spread relative to the demos' (`sim eval --start-scale`).
    #[arg(long, default_value_t = crate::sim::robot::EVAL_START_SCALE)]
    pub start_scale: f64,
    /// Camera image size of demos and evaluation.
    #[arg(long, default_value_t = 320)]
    pub width: u32,
    #[arg(long, default_value_t = 240)]
    pub height: u32,
    /// Override a parameter of both augmentation graphs (NODE.PARAM=VALUE, e.g.
    /// `perturb.samples=4`), as `run --set` does.
    #[arg(long = "augment-set", value_name = "NODE.PARAM=VALUE")]
    pub augment_set: Vec<String>,
    /// The folder holding augment.toml, augment-render.toml and sim-eval.toml.
    #[arg(long, default_value = "graphs")]
    pub graphs: PathBuf,
    /// Stop after this stage.
    #[arg(long, value_enum, default_value = "report")]
    pub until: Stage,
}

/// How one stage's commands and times went, for the results JSON.
#[derive(Debug, Default, Serialize)]
struct Timings {
    record_secs: f64,
    augment_secs: f64,
    train_secs: f64,
    eval_secs: f64,
}

/// Runs the experiment.
pub fn run(args: &ExperimentArgs, quiet: bool) -> anyhow::Result<u8> {
    let max_demos = validate(args)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create the folder {}", args.out.display()))?;
    let out = args
        .out
        .canonicalize()
        .with_context(|| format!("resolving {}", args.out.display()))?;
    let exe = std::env::current_exe().context("finding the dmdflow executable")?;
    let mut timings = Timings::default();

    let t = Instant::now();
    let demos = record_demos(args, &out, max_demos, quiet)?;
    timings.record_secs = t.elapsed().as_secs_f64();
    if args.until == Stage::Record {
        return Ok(exit::OK);
    }

    let t = Instant::now();
    for synthesizer in synthesizers(&args.methods) {
        augment(args, &exe, &out, &demos, synthesizer, quiet)?;
    }
    timings.augment_secs = t.elapsed().as_secs_f64();
    if args.until == Stage::Augment {
        return Ok(exit::OK);
    }

    let t = Instant::now();
    let mut trainer_checked = false;
    for &n in &args.demos {
        for &method in &args.methods {
            let shard_dirs: Vec<PathBuf> = demos[..n]
                .iter()
                .map(|demo| shard_dir(&out, method.synthesizer(), demo))
                .collect();
            let dir = policy_dir(&out, n, method);
            let command = train_command(args, &exe, &shard_dirs, &dir, method, quiet);
            let inputs = manifests_digest(&shard_dirs)?;
            if !stage_done(&command, &inputs, &dir, "train", "policy.onnx") && !trainer_checked {
                require_trainer(&exe)?;
                trainer_checked = true;
            }
            run_stage(command, &inputs, &dir, "train", "policy.onnx")?;
        }
    }
    timings.train_secs = t.elapsed().as_secs_f64();
    if args.until == Stage::Train {
        return Ok(exit::OK);
    }

    let t = Instant::now();
    for &n in &args.demos {
        for &method in &args.methods {
            let dir = policy_dir(&out, n, method);
            // The policy's hash: a policy trained anew is evaluated anew.
            let policy = files_digest(&[dir.join("policy.onnx")])?;
            let command = eval_command(args, &exe, &dir, quiet);
            run_stage(command, &policy, &dir, "eval", "eval.json")?;
        }
    }
    timings.eval_secs = t.elapsed().as_secs_f64();
    if args.until == Stage::Eval {
        return Ok(exit::OK);
    }
    write_results(args, &out, &timings)?;
    Ok(exit::OK)
}

/// Checks the options; returns the largest demonstration count.
fn validate(args: &ExperimentArgs) -> anyhow::Result<usize> {
    let max_demos = args.demos.iter().copied().max().unwrap_or(0);
    anyhow::ensure!(
        max_demos > 0 && args.demos.iter().all(|&n| n > 0),
        "--demos needs counts of at least 1, found {:?}",
        args.demos
    );
    anyhow::ensure!(
        !args.methods.is_empty(),
        "--methods needs at least one method"
    );
    anyhow::ensure!(args.episodes > 0, "--episodes must be at least 1");
    // Held-out evaluation: no evaluation episode may reuse a demonstration's scene and start.
    let demo_seeds = args.demo_seed..args.demo_seed + max_demos as u64;
    let eval_seeds = args.eval_seed..args.eval_seed + args.episodes;
    anyhow::ensure!(
        demo_seeds.end <= eval_seeds.start || eval_seeds.end <= demo_seeds.start,
        "evaluation seeds {}..{} overlap the demonstrations' {}..{}: choose another --eval-seed",
        eval_seeds.start,
        eval_seeds.end,
        demo_seeds.start,
        demo_seeds.end
    );
    Ok(max_demos)
}

/// The synthesizers the methods need, each once, warp first.
fn synthesizers(methods: &[Method]) -> Vec<&'static str> {
    let mut out: Vec<&'static str> = Vec::new();
    for name in ["warp", "render"] {
        if methods.iter().any(|m| m.synthesizer() == name) {
            out.push(name);
        }
    }
    out
}

/// Records the demonstrations (observable starts at the demos' spread, seed DEMO_SEED + i);
/// a log already there is kept, since the same seed records the same bytes.
fn record_demos(
    args: &ExperimentArgs,
    out: &Path,
    count: usize,
    quiet: bool,
) -> anyhow::Result<Vec<PathBuf>> {
    let dir = out.join("demos");
    std::fs::create_dir_all(&dir)
        .with_context(|| format!("cannot create the folder {}", dir.display()))?;
    let mut demos = Vec::new();
    for i in 0..count {
        let path = dir.join(format!("demo-{i:03}.mcap"));
        let seed = args.demo_seed + i as u64;
        if !path.exists() {
            let options = RecordOptions {
                out: path.clone(),
                seed,
                width: args.width,
                height: args.height,
                jpeg_quality: 90,
                play_steps: None,
                expert: ExpertOptions {
                    start: StartSpread::Observable { scale: 1.0 },
                    ..ExpertOptions::default()
                },
            };
            let summary = record(&options)?;
            if !quiet {
                println!(
                    "demo {i}: seed {seed}, {} frames, expert {}",
                    summary.frames,
                    if summary.success {
                        "succeeded"
                    } else {
                        "did not reach the target"
                    }
                );
            }
        }
        demos.push(path);
    }
    let list = out.join("demos.list");
    let text: String = demos.iter().map(|p| format!("{}\n", p.display())).collect();
    std::fs::write(&list, text).with_context(|| format!("writing {}", list.display()))?;
    Ok(demos)
}

/// The graph of a synthesizer.
fn augment_graph(args: &ExperimentArgs, synthesizer: &str) -> PathBuf {
    match synthesizer {
        "render" => args.graphs.join("augment-render.toml"),
        _ => args.graphs.join("augment.toml"),
    }
}

/// Augments every demo with one synthesizer: a bulk run (resumable by itself).
fn augment(
    args: &ExperimentArgs,
    exe: &Path,
    out: &Path,
    demos: &[PathBuf],
    synthesizer: &str,
    quiet: bool,
) -> anyhow::Result<()> {
    debug_assert!(!demos.is_empty());
    let mut command = Command::new(exe);
    if quiet {
        command.arg("--quiet");
    }
    command
        .arg("run")
        .arg(augment_graph(args, synthesizer))
        .arg("--inputs")
        .arg(format!("@{}", out.join("demos.list").display()))
        .arg("--out")
        .arg(out.join(format!("augment-{synthesizer}")))
        .arg("--jobs")
        .arg(args.jobs.to_string());
    for set in &args.augment_set {
        command.arg("--set").arg(set);
    }
    run_command(command, "augment")
}

/// Where the bulk run put a demo's shards.
fn shard_dir(out: &Path, synthesizer: &str, demo: &Path) -> PathBuf {
    let stem = demo.file_stem().map_or_else(
        || demo.display().to_string(),
        |s| s.to_string_lossy().into_owned(),
    );
    out.join(format!("augment-{synthesizer}")).join(stem)
}

fn policy_dir(out: &Path, demos: usize, method: Method) -> PathBuf {
    out.join("policies")
        .join(format!("{demos:02}-demos-{}", method.name()))
}

/// Fails, saying so, when this build has no `dmdflow train` (the trainer of issue #12).
fn require_trainer(exe: &Path) -> anyhow::Result<()> {
    let probe = Command::new(exe)
        .args(["train", "--help"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .with_context(|| format!("starting {} train --help", exe.display()))?;
    anyhow::ensure!(
        probe.success(),
        "train: {} has no `train` command (`dmdflow train --help` exited with {:?}); the train stage needs the trainer",
        exe.display(),
        probe.code()
    );
    Ok(())
}

/// The trainer call (the interface `dmdflow train` guarantees), the one place it is made.
fn train_command(
    args: &ExperimentArgs,
    exe: &Path,
    shard_dirs: &[PathBuf],
    out: &Path,
    method: Method,
    quiet: bool,
) -> Command {
    let mut command = Command::new(exe);
    command.arg("train").args(shard_dirs).arg("--out").arg(out);
    if method == Method::Bc {
        command.arg("--real-only");
    }
    command
        .arg("--steps")
        .arg(args.train_steps.to_string())
        .arg("--seed")
        .arg(args.seed.to_string())
        .arg("--threads")
        .arg(args.threads.to_string());
    if let Some(batch) = args.batch {
        command.arg("--batch").arg(batch.to_string());
    }
    if let Some(size) = args.input_size {
        command.arg("--input-size").arg(size.to_string());
    }
    if let Some(lr) = args.lr {
        command.arg("--lr").arg(lr.to_string());
    }
    if quiet {
        command.arg("--quiet");
    }
    command
}

/// The closed-loop evaluation of the policy in `dir`: lockstep, held-out seeds, its own
/// shared-memory services (so evaluations of other runs cannot cross).
fn eval_command(args: &ExperimentArgs, exe: &Path, dir: &Path, quiet: bool) -> Command {
    let model = dir.join("policy.onnx");
    let service = format!("dmdflow/experiment/{}", std::process::id());
    let camera = format!("{service}/camera");
    let actions = format!("{service}/actions");
    let mut command = Command::new(exe);
    if quiet {
        command.arg("--quiet");
    }
    command
        .arg("sim")
        .arg("eval")
        .arg("--graph")
        .arg(args.graphs.join("sim-eval.toml"))
        .arg("--set")
        .arg(format!("policy.model={}", model.display()))
        .arg("--set")
        .arg(format!("policy.threads={}", args.threads))
        .arg("--set")
        .arg(format!("camera.service={camera}"))
        .arg("--set")
        .arg(format!("robot.service={actions}"))
        .arg("--camera-service")
        .arg(&camera)
        .arg("--action-service")
        .arg(&actions)
        .arg("--lockstep")
        .arg("--episodes")
        .arg(args.episodes.to_string())
        .arg("--seed")
        .arg(args.eval_seed.to_string())
        .arg("--max-steps")
        .arg(args.max_steps.to_string())
        .arg("--width")
        .arg(args.width.to_string())
        .arg("--height")
        .arg(args.height.to_string())
        .arg("--noise-m")
        .arg(args.noise_m.to_string())
        .arg("--start-scale")
        .arg(args.start_scale.to_string())
        .arg("--report")
        .arg(dir.join("eval.json"));
    command
}

/// The command as a person would type it.
fn command_line(command: &Command) -> String {
    std::iter::once(command.get_program())
        .chain(command.get_args())
        .map(|a| a.to_string_lossy().into_owned())
        .collect::<Vec<_>>()
        .join(" ")
}

/// Runs `command`; fails naming the stage and the command unless it exits 0.
fn run_command(mut command: Command, stage: &str) -> anyhow::Result<()> {
    let line = command_line(&command);
    eprintln!("[{stage}] {line}");
    let status = command
        .status()
        .with_context(|| format!("{stage}: starting `{line}`"))?;
    anyhow::ensure!(
        status.success(),
        "{stage}: `{line}` exited with {}",
        status
            .code()
            .map_or_else(|| "a signal".to_owned(), |c| format!("code {c}"))
    );
    Ok(())
}

/// SHA-256 of every shard folder's manifest, one `hash path` line each: what a policy was
/// trained from, so shards made anew (other augmentation settings) retrain it.
fn manifests_digest(shard_dirs: &[PathBuf]) -> anyhow::Result<String> {
    let manifests: Vec<PathBuf> = shard_dirs.iter().map(|d| d.join("manifest.json")).collect();
    files_digest(&manifests)
}

/// SHA-256 of each file, one `hash path` line each.
fn files_digest(files: &[PathBuf]) -> anyhow::Result<String> {
    use sha2::{Digest, Sha256};
    let mut out = String::new();
    for file in files {
        let bytes = std::fs::read(file).with_context(|| format!("reading {}", file.display()))?;
        let hash = Sha256::digest(&bytes);
        let hex: String = hash.iter().map(|b| format!("{b:02x}")).collect();
        out.push_str(&format!("{hex} {}\n", file.display()));
    }
    Ok(out)
}

/// Runs a train or eval stage unless `dir` holds its `output` from this very command and
/// these very `inputs` (the command line and the inputs' hashes are kept beside it in
/// `<stage>-command.txt`, written after success). A policy trained anew makes its old
/// evaluation stale, so training removes the eval stamp.
fn run_stage(
    command: Command,
    inputs: &str,
    dir: &Path,
    stage: &str,
    output: &str,
) -> anyhow::Result<()> {
    if stage_done(&command, inputs, dir, stage, output) {
        eprintln!(
            "[{stage}] done before, kept: {}",
            dir.join(output).display()
        );
        return Ok(());
    }
    std::fs::create_dir_all(dir)
        .with_context(|| format!("cannot create the folder {}", dir.display()))?;
    if stage == "train" {
        let stale = dir.join("eval-command.txt");
        if stale.exists() {
            std::fs::remove_file(&stale)
                .with_context(|| format!("removing the stale {}", stale.display()))?;
        }
    }
    let line = command_line(&command);
    run_command(command, stage)?;
    let stamp = dir.join(format!("{stage}-command.txt"));
    std::fs::write(&stamp, format!("{line}\n{inputs}"))
        .with_context(|| format!("writing {}", stamp.display()))
}

/// Whether `dir` holds the stage's `output` made by this very command from these `inputs`.
fn stage_done(command: &Command, inputs: &str, dir: &Path, stage: &str, output: &str) -> bool {
    let line = command_line(command);
    let stamp = dir.join(format!("{stage}-command.txt"));
    // The eval command names the experiment's process id in its services: not part of what
    // the stage computes, so left out of the comparison.
    let key = |s: &str| {
        s.split(' ')
            .map(|w| {
                if w.contains("dmdflow/experiment/") {
                    "SERVICE"
                } else {
                    w
                }
            })
            .collect::<Vec<_>>()
            .join(" ")
    };
    let wanted = format!("{}\n{inputs}", key(&line));
    dir.join(output).is_file()
        && std::fs::read_to_string(&stamp).is_ok_and(|done| {
            let (first, rest) = done.split_once('\n').unwrap_or((done.as_str(), ""));
            format!("{}\n{rest}", key(first)) == wanted
        })
}

/// Reads every policy's evaluation report and writes results.md, results.json, results.png.
fn write_results(args: &ExperimentArgs, out: &Path, timings: &Timings) -> anyhow::Result<()> {
    let mut rows = Vec::new();
    for &n in &args.demos {
        for &method in &args.methods {
            let dir = policy_dir(out, n, method);
            let path = dir.join("eval.json");
            let text = std::fs::read_to_string(&path)
                .with_context(|| format!("reading the evaluation report {}", path.display()))?;
            let report: serde_json::Value = serde_json::from_str(&text)
                .with_context(|| format!("{} is not JSON", path.display()))?;
            let number = |key: &str| {
                report[key]
                    .as_f64()
                    .with_context(|| format!("{}: no number `{key}`", path.display()))
            };
            let interval = report["success_rate_95"]
                .as_array()
                .and_then(|a| Some([a.first()?.as_f64()?, a.get(1)?.as_f64()?]))
                .with_context(|| format!("{}: no `success_rate_95` pair", path.display()))?;
            rows.push(ResultRow {
                demos: n,
                method: method.name().to_owned(),
                episodes: number("episodes_run")? as u64,
                successes: number("successes")? as u64,
                success_rate: number("success_rate")?,
                success_rate_95: interval,
                mean_final_distance_m: number("mean_final_distance_m")?,
                deadline_misses: number("deadline_misses")? as u64,
                frames: number("frames")? as u64,
                policy: format!(
                    "policies/{}/policy.onnx",
                    dir.file_name()
                        .map_or_else(String::new, |f| f.to_string_lossy().into_owned())
                ),
            });
        }
    }
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let machine = machine();
    let max_demos = args.demos.iter().copied().max().unwrap_or(0) as u64;
    let json = serde_json::json!({
        "command": command,
        "machine": machine,
        "demo_seeds": [args.demo_seed, args.demo_seed + max_demos - 1],
        "eval_seeds": [args.eval_seed, args.eval_seed + args.episodes - 1],
        "episodes_per_policy": args.episodes,
        "max_steps": args.max_steps,
        "train_steps": args.train_steps,
        "timings": timings,
        "rows": rows,
    });
    let md = format!(
        "# DMD vs BC in closed loop (simulated push)\n\n{}\nCommand: `{command}`\n\nMachine: {machine}\n\nDemos: seeds {} to {} (observable starts, scale 1). Evaluation: {} lockstep episodes per policy, seeds {} to {} (observable starts, scale {}, execution noise {} m), at most {} frames each. Training: {} steps per policy.\n",
        results::markdown(&rows),
        args.demo_seed,
        args.demo_seed + max_demos - 1,
        args.episodes,
        args.eval_seed,
        args.eval_seed + args.episodes - 1,
        args.start_scale,
        args.noise_m,
        args.max_steps,
        args.train_steps,
    );
    let write = |name: &str, text: String| {
        let path = out.join(name);
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))
    };
    write("results.md", md.clone())?;
    write("results.json", serde_json::to_string_pretty(&json)? + "\n")?;
    let png = out.join("results.png");
    results::write_chart(&rows, &png).with_context(|| format!("writing {}", png.display()))?;
    print!("{md}");
    Ok(())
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
