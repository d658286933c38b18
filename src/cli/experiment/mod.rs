//! `dmdflow sim experiment`: the learning loop end to end, replicated. For each of R
//! replicates (disjoint demo, evaluation, training and augmentation seeds) it records
//! teleoperator-like demonstrations of the scripted expert and keeps the successful ones (the
//! demo gate), augments them with DMD (a bulk run of `graphs/experiment-warp.toml`,
//! `graphs/experiment-render.toml` or `graphs/experiment-depth.toml`, the paper's push
//! settings), trains every arm with the same budget (BC, BC with image augmentation, DMD-warp,
//! DMD-render and DMD-depth with it; `dmdflow train`, or the
//! paper's ResNet-18 in PyTorch with `--trainer torch`: `trainer`),
//! evaluates each in closed loop on the replicate's evaluation seeds (`sim eval --lockstep
//! --no-stop` on `graphs/sim-eval.toml`), with two untrained floors beside them (`sim eval
//! --floor`), and writes the results with paired statistics over replicates (`report`). Each stage is an ordinary command (`dmdflow`, or the PyTorch
//! trainer's `python tools/train_policy.py`) run as a child process,
//! printed before it runs, so any one can be rerun by hand; a stage whose output exists from
//! the same command, inputs and program is not redone, so an interrupted run resumes.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::Context;
use clap::{Args, ValueEnum};
use serde::Serialize;

use super::exit;
mod report;
mod stamp;
mod trainer;

use self::report::Timings;
use self::stamp::{StageRun, files_digest, run_command};
use self::trainer::Trainer;
use crate::sim::expert::TELEOP;
use crate::sim::record::{RecordOptions, record};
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
    /// Behaviour cloning with the standard image augmentation (`--augment-images`).
    BcAug,
    /// DMD with the plane-warp synthesizer, with image augmentation.
    DmdWarp,
    /// DMD with the exact ray-cast synthesizer (the upper bound), with image augmentation.
    DmdRender,
    /// DMD with the depth synthesizer (each pixel through the demo camera's depth, z-buffered;
    /// the demos are then recorded with `/camera/depth`), with image augmentation.
    DmdDepth,
    /// A floor that needs no training: always forward along the camera's optical axis
    /// (`sim eval --floor constant-push`), through the same guard, episodes and judge.
    ConstantPush,
    /// A floor that needs no training: a uniform direction per frame from the episode's seed
    /// (`sim eval --floor random`).
    Random,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Bc => "bc",
            Method::BcAug => "bc-aug",
            Method::DmdWarp => "dmd-warp",
            Method::DmdRender => "dmd-render",
            Method::DmdDepth => "dmd-depth",
            Method::ConstantPush => "constant-push",
            Method::Random => "random",
        }
    }

    /// The synthesizer whose shards the method trains on (BC reads the real samples of the
    /// warp run: real samples are the same in both); None for a floor, which is not trained.
    fn synthesizer(self) -> Option<&'static str> {
        match self {
            Method::Bc | Method::BcAug | Method::DmdWarp => Some("warp"),
            Method::DmdRender => Some("render"),
            Method::DmdDepth => Some("depth"),
            Method::ConstantPush | Method::Random => None,
        }
    }

    /// Whether the method trains a policy (the floors do not).
    pub(super) fn trained(self) -> bool {
        self.synthesizer().is_some()
    }

    pub(super) fn real_only(self) -> bool {
        matches!(self, Method::Bc | Method::BcAug)
    }

    pub(super) fn augment_images(self) -> bool {
        self != Method::Bc
    }
}

/// Seeds of one replicate lie in their own block of this many: demos from
/// `--demo-seed + r * SEED_BLOCK`, evaluation from `--eval-seed + r * SEED_BLOCK`.
pub const SEED_BLOCK: u64 = 100_000;

/// Options of `sim experiment`.
#[derive(Debug, Clone, Args)]
#[command(after_help = "\
Time on this project's 2-core machine (docs/experiment/README.md): the defaults are 30
replicates of 50 evaluation episodes (the power calculation there), 240 policies. That is an
estimate, not a measurement: no run was made at these defaults. From the 3-replicate run's
figures (43 s to train a policy with the built-in trainer, 4.2 ms per closed-loop frame, 20 s
of record and augment per replicate) and every episode now running its 120 frames (no judge
stop, so that all radii come from one set of episodes): about 9.5 min per replicate, 4.7
hours in all. The earlier defaults (3 replicates of 100 episodes, 24 policies) took 30 min. With --trainer torch
one policy at the defaults (ResNet-18, 1000 steps of 32 at 64 px, 2 threads, 16 demos of
DMD-warp) took 2422 CPU s (55 min wall, the machine shared): 24 such policies are 8 hours or
more here, far past 90 minutes. Run the PyTorch arms where a GPU is, or fewer of them here.

Example (the paper's policy, from torchvision's ImageNet weights on disk):
  dmdflow sim experiment --out out/experiment-torch --trainer torch \\
      --torch-weights resnet18-f37072fd.pth")]
pub struct ExperimentArgs {
    /// Everything goes here: replicate-R/{demos, augment-warp, augment-render, policies,
    /// floors}, results.*, training.json, timings.json.
    #[arg(long, default_value = "out/experiment")]
    pub out: PathBuf,
    /// Independent replicates: disjoint demo, evaluation, training and augmentation seeds. The
    /// replicate is the unit of the primary test; 30 detects an 18-point difference at
    /// p < 0.01 with about 80% power (docs/experiment/README.md, "Power").
    #[arg(long, default_value_t = 30)]
    pub replicates: usize,
    /// Demonstration counts; each trains its policies on the first N kept demos.
    #[arg(long, value_delimiter = ',', default_value = "8,16")]
    pub demos: Vec<usize>,
    /// Policies per demonstration count. The floors (`constant-push`, `random`) are not
    /// trained and do not depend on the demos: each is evaluated once per replicate, in
    /// replicate-R/floors/, and reported beside every demo count.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "bc,bc-aug,dmd-warp,dmd-render,constant-push,random"
    )]
    pub methods: Vec<Method>,
    /// Evaluation episodes per policy (the same seeds for every method of a replicate). Past
    /// 50 they buy little: the spread between replicates' policies dominates.
    #[arg(long, default_value_t = 50)]
    pub episodes: u64,
    /// Frames per evaluation episode at most (ends early on success).
    #[arg(long, default_value_t = 120)]
    pub max_steps: u64,
    /// Training steps per policy, the same for every method (`train --steps`).
    #[arg(long, default_value_t = 1000)]
    pub train_steps: u64,
    /// `train --batch`, the same for every method.
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// `train --input-size`, the same for every method.
    #[arg(long, default_value_t = 64)]
    pub input_size: u32,
    /// `train --lr`, the same for every method. Without it: 1e-3 for `--trainer dmdflow` (10x
    /// that trainer's default, so that the step budget converges), 1e-4 for `--trainer torch`
    /// (the paper's).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Training seed of replicate 1; replicate r uses SEED + r - 1 (weights, shuffles, image
    /// augmentation), and so does its augmentation graph (`graph.seed`).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Threads for training and for the policy in evaluation.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Logs augmented at the same time.
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// Demonstration seeds of replicate r are tried from DEMO_SEED + (r - 1) * 100000 on,
    /// keeping the successful demos.
    #[arg(long, default_value_t = 1)]
    pub demo_seed: u64,
    /// Evaluation episode i of replicate r runs seed EVAL_SEED + (r - 1) * 100000 + i; no
    /// replicate's block may overlap a demo block. The default leaves room for 99 replicates'
    /// demo blocks below it (the 3-replicate runs in docs/experiment/ used 1000000).
    #[arg(long, default_value_t = 10_000_000)]
    pub eval_seed: u64,
    /// Evaluation execution noise per axis and move (m), `sim eval --noise-m`.
    #[arg(long, default_value_t = crate::sim::robot::EXECUTION_NOISE_M)]
    pub noise_m: f64,
    /// Evaluation start spread relative to the demos' (`sim eval --start-scale`).
    #[arg(long, default_value_t = crate::sim::robot::EVAL_START_SCALE)]
    pub start_scale: f64,
    /// The world of demos and evaluation (`sim record --scene`, `sim eval --scene`). Give
    /// each scene its own `--out`: recorded demos are kept by file name.
    #[arg(long, value_enum, default_value_t = crate::sim::SceneKind::PushFlat)]
    pub scene: crate::sim::SceneKind,
    /// Camera image size of demos and evaluation. The policy sees a 64 px square either way;
    /// a closed-loop frame at 160x120 took 10.5 ms against 17 ms at 320x240 (rendering, JPEG
    /// and decode; measured), which keeps three replicates inside the time budget.
    #[arg(long, default_value_t = 160)]
    pub width: u32,
    #[arg(long, default_value_t = 120)]
    pub height: u32,
    /// Override a parameter of both augmentation graphs (NODE.PARAM=VALUE, e.g.
    /// `perturb.samples=4`), as `run --set` does.
    #[arg(long = "augment-set", value_name = "NODE.PARAM=VALUE")]
    pub augment_set: Vec<String>,
    /// The folder holding experiment-warp.toml, experiment-render.toml, experiment-depth.toml
    /// and sim-eval.toml.
    #[arg(long, default_value = "graphs")]
    pub graphs: PathBuf,
    /// Stop after this stage.
    #[arg(long, value_enum, default_value = "report")]
    pub until: Stage,
    /// Who trains every arm: `dmdflow` (`dmdflow train`, the built-in network; policies in
    /// replicate-R/policies/) or `torch` (`tools/train_policy.py`, the paper's ResNet-18 in
    /// PyTorch, on CUDA where PyTorch sees it; policies in replicate-R/policies-torch/). Both
    /// get the same steps, batch, input size, seed and threads, and are evaluated alike.
    #[arg(long, value_enum, default_value = "dmdflow")]
    pub trainer: Trainer,
    /// The Python that runs `--trainer torch` (with tests/requirements-torch.txt installed)
    /// [default: .venv/bin/python, relative to the current folder]. A missing one is an error.
    #[arg(long, value_name = "PATH")]
    pub python: Option<PathBuf>,
    /// The PyTorch trainer `--trainer torch` runs [default: tools/train_policy.py, relative to
    /// the current folder].
    #[arg(long, value_name = "PATH")]
    pub torch_script: Option<PathBuf>,
    /// torchvision's ImageNet ResNet-18 weights on disk (resnet18-f37072fd.pth), for `--trainer
    /// torch` (its `--weights`); without them the ResNet-18 starts from random weights.
    #[arg(long, value_name = "PATH")]
    pub torch_weights: Option<PathBuf>,
}

/// What a replicate is made of: its seeds and folder.
#[derive(Debug, Clone, Serialize)]
pub struct Replicate {
    /// 1-based.
    pub index: usize,
    #[serde(skip)]
    pub dir: PathBuf,
    /// The first demo seed tried; kept and rejected demos are listed in the results.
    pub demo_seed: u64,
    pub eval_seed: u64,
    /// Training seed and augmentation graph seed.
    pub seed: u64,
}

/// The kept demonstrations of a replicate.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Demos {
    #[serde(skip)]
    pub paths: Vec<PathBuf>,
    pub kept_seeds: Vec<u64>,
    pub rejected_seeds: Vec<u64>,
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
    let replicates = replicates(args, &out);
    let mut timings = Timings::default();

    let t = Instant::now();
    let mut demos = Vec::new();
    for r in &replicates {
        demos.push(record_demos(args, r, max_demos, quiet)?);
    }
    timings.record_secs = t.elapsed().as_secs_f64();
    if args.until == Stage::Record {
        return Ok(exit::OK);
    }

    let t = Instant::now();
    for (r, kept) in replicates.iter().zip(&demos) {
        for synthesizer in synthesizers(&args.methods) {
            augment(args, &exe, r, &kept.paths, synthesizer, quiet)?;
        }
    }
    timings.augment_secs = t.elapsed().as_secs_f64();
    if args.until == Stage::Augment {
        return Ok(exit::OK);
    }

    let t = Instant::now();
    train_all(args, &exe, &replicates, &demos, quiet)?;
    timings.train_secs = t.elapsed().as_secs_f64();
    if args.until == Stage::Train {
        return Ok(exit::OK);
    }

    let t = Instant::now();
    let eval_graph = files_digest(&[args.graphs.join("sim-eval.toml")])?;
    for r in &replicates {
        for &n in &args.demos {
            for &method in &args.methods {
                let dir = policy_dir(r, n, method, args.trainer);
                let (command, run_names, inputs) = if method.trained() {
                    // The policy's hash: a policy trained anew is evaluated anew.
                    let policy = files_digest(&[dir.join("policy.onnx")])?;
                    let (command, run_names) = eval_command(args, &exe, r, &dir, quiet);
                    (command, run_names, format!("{policy}{eval_graph}"))
                } else {
                    // The same folder at every count: kept after the first.
                    let command = floor_eval_command(args, &exe, r, &dir, method, quiet);
                    (command, Vec::new(), eval_graph.clone())
                };
                StageRun {
                    name: "eval",
                    command,
                    run_names,
                    inputs,
                    dir,
                    output: "eval.json",
                }
                .run(&[])?;
            }
        }
    }
    timings.eval_secs = t.elapsed().as_secs_f64();
    if args.until == Stage::Eval {
        return Ok(exit::OK);
    }
    report::write(args, &out, &replicates, &demos, &timings)?;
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
    anyhow::ensure!(args.replicates > 0, "--replicates must be at least 1");
    trainer::check_options(args)?;
    anyhow::ensure!(
        args.episodes > 0 && args.episodes <= SEED_BLOCK,
        "--episodes must be in 1..={SEED_BLOCK} (a replicate's block of seeds), found {}",
        args.episodes
    );
    // Held-out evaluation: no evaluation episode of any replicate may reuse a demonstration's
    // scene and start, and replicates share no seed.
    let span = SEED_BLOCK * args.replicates as u64;
    let demo_seeds = args.demo_seed..args.demo_seed + span;
    let eval_seeds = args.eval_seed..args.eval_seed + span;
    anyhow::ensure!(
        demo_seeds.end <= eval_seeds.start || eval_seeds.end <= demo_seeds.start,
        "evaluation seeds {}..{} overlap the demonstrations' {}..{} ({} replicates of {SEED_BLOCK} seeds each): choose another --eval-seed",
        eval_seeds.start,
        eval_seeds.end,
        demo_seeds.start,
        demo_seeds.end,
        args.replicates
    );
    Ok(max_demos)
}

fn replicates(args: &ExperimentArgs, out: &Path) -> Vec<Replicate> {
    (0..args.replicates)
        .map(|r| Replicate {
            index: r + 1,
            dir: out.join(format!("replicate-{}", r + 1)),
            demo_seed: args.demo_seed + r as u64 * SEED_BLOCK,
            eval_seed: args.eval_seed + r as u64 * SEED_BLOCK,
            seed: args.seed + r as u64,
        })
        .collect()
}

/// The synthesizers the methods need, each once, warp first.
fn synthesizers(methods: &[Method]) -> Vec<&'static str> {
    let mut out: Vec<&'static str> = Vec::new();
    for name in ["warp", "render", "depth"] {
        if methods.iter().any(|m| m.synthesizer() == Some(name)) {
            out.push(name);
        }
    }
    out
}

/// The demo gate gives up after this many tries per demo wanted: an expert that fails this
/// often is broken, not unlucky.
const TRIES_PER_DEMO: usize = 4;

/// Records teleoperator-like demonstrations (observable starts at the demos' spread, the
/// [`TELEOP`] imperfection) from the replicate's first demo seed on, keeping the successful
/// ones (`demos/demo-SEED.mcap`) until `count` are kept; a failed one is moved to
/// `demos/rejected/`. A log already in either place is not recorded again: the same seed
/// records the same bytes.
fn record_demos(
    args: &ExperimentArgs,
    r: &Replicate,
    count: usize,
    quiet: bool,
) -> anyhow::Result<Demos> {
    let dir = r.dir.join("demos");
    let rejected_dir = dir.join("rejected");
    std::fs::create_dir_all(&rejected_dir)
        .with_context(|| format!("cannot create the folder {}", rejected_dir.display()))?;
    let mut demos = Demos::default();
    let tries = (count * TRIES_PER_DEMO) as u64;
    for seed in r.demo_seed..r.demo_seed + tries {
        if demos.paths.len() == count {
            break;
        }
        let name = format!("demo-{seed:06}.mcap");
        let (kept, rejected) = (dir.join(&name), rejected_dir.join(&name));
        if !kept.exists() && !rejected.exists() {
            let unchecked = dir.join(format!("unchecked-{seed:06}.mcap"));
            let summary = record(&demo_options(args, &unchecked, seed))?;
            let to = if summary.success { &kept } else { &rejected };
            crate::output::commit_as(&unchecked, to)
                .with_context(|| format!("keeping the demo of seed {seed}"))?;
            if !quiet {
                println!(
                    "replicate {}: demo seed {seed}, {} frames, {}",
                    r.index,
                    summary.frames,
                    if summary.success {
                        "kept"
                    } else {
                        "did not reach the target: rejected"
                    }
                );
            }
        }
        if kept.exists() {
            demos.kept_seeds.push(seed);
            demos.paths.push(kept);
        } else {
            demos.rejected_seeds.push(seed);
        }
    }
    anyhow::ensure!(
        demos.paths.len() == count,
        "record: replicate {}: only {} of {tries} demonstrations from seed {} reached the target, {count} wanted",
        r.index,
        demos.paths.len(),
        r.demo_seed
    );
    let list = r.dir.join("demos.list");
    let text: String = demos
        .paths
        .iter()
        .map(|p| format!("{}\n", p.display()))
        .collect();
    crate::output::write_atomic(&list, text.as_bytes())
        .with_context(|| format!("writing {}", list.display()))?;
    Ok(demos)
}

fn demo_options(args: &ExperimentArgs, out: &Path, seed: u64) -> RecordOptions {
    RecordOptions {
        out: out.to_path_buf(),
        seed,
        width: args.width,
        height: args.height,
        jpeg_quality: 90,
        play_steps: None,
        expert: ExpertOptions {
            start: StartSpread::Observable { scale: 1.0 },
            teleop: Some(TELEOP),
            ..ExpertOptions::default()
        },
        scene: args.scene,
        // Only the depth arm reads it; the other arms' demos stay the logs they always were.
        depth: args.methods.contains(&Method::DmdDepth),
    }
}

/// The graph of a synthesizer: the paper's push settings (schemas/sim.md, "The experiment").
fn augment_graph(args: &ExperimentArgs, synthesizer: &str) -> PathBuf {
    args.graphs.join(format!("experiment-{synthesizer}.toml"))
}

/// Augments every kept demo with one synthesizer: a bulk run (resumable by itself: its done
/// markers key on the program and the graph), seeded with the replicate's seed.
fn augment(
    args: &ExperimentArgs,
    exe: &Path,
    r: &Replicate,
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
        .arg(format!("@{}", r.dir.join("demos.list").display()))
        .arg("--out")
        .arg(r.dir.join(format!("augment-{synthesizer}")))
        .arg("--jobs")
        .arg(args.jobs.to_string())
        .arg("--set")
        .arg(format!("graph.seed={}", r.seed));
    for set in &args.augment_set {
        command.arg("--set").arg(set);
    }
    run_command(command, "augment")
}

/// Trains every (replicate, count, method) policy on the first N kept demos' shards.
fn train_all(
    args: &ExperimentArgs,
    exe: &Path,
    replicates: &[Replicate],
    demos: &[Demos],
    quiet: bool,
) -> anyhow::Result<()> {
    let mut trainer_checked = false;
    for (r, kept) in replicates.iter().zip(demos) {
        for &n in &args.demos {
            for &method in &args.methods {
                let Some(synthesizer) = method.synthesizer() else {
                    continue;
                };
                let shard_dirs: Vec<PathBuf> = kept.paths[..n]
                    .iter()
                    .map(|demo| shard_dir(r, synthesizer, demo))
                    .collect();
                let dir = policy_dir(r, n, method, args.trainer);
                let stage = StageRun {
                    name: "train",
                    command: trainer::command(args, exe, r, &shard_dirs, &dir, method, quiet),
                    run_names: Vec::new(),
                    inputs: trainer::stamp_inputs(args, manifests_digest(&shard_dirs)?)?,
                    dir,
                    output: "policy.onnx",
                };
                if !stage.is_done() && !trainer_checked {
                    trainer::require(args, exe)?;
                    trainer_checked = true;
                }
                // A policy trained anew makes its old evaluation stale.
                stage.run(&["eval"])?;
            }
        }
    }
    Ok(())
}

/// Where the bulk run put a demo's shards.
fn shard_dir(r: &Replicate, synthesizer: &str, demo: &Path) -> PathBuf {
    let stem = demo.file_stem().map_or_else(
        || demo.display().to_string(),
        |s| s.to_string_lossy().into_owned(),
    );
    r.dir.join(format!("augment-{synthesizer}")).join(stem)
}

/// Where a method's policy and evaluation are; a floor's, one per replicate whatever the
/// count and trainer, in `floors/NAME/`.
pub(super) fn policy_dir(r: &Replicate, demos: usize, method: Method, trainer: Trainer) -> PathBuf {
    if !method.trained() {
        return r.dir.join("floors").join(method.name());
    }
    r.dir
        .join(trainer.policies_folder())
        .join(format!("{demos:02}-demos-{}", method.name()))
}

/// The closed-loop evaluation of the policy in `dir`: lockstep, the replicate's held-out
/// seeds, its own shared-memory services (so evaluations of other runs cannot cross), and
/// the text that names those services (this run's alone, not part of what it computes).
fn eval_command(
    args: &ExperimentArgs,
    exe: &Path,
    r: &Replicate,
    dir: &Path,
    quiet: bool,
) -> (Command, Vec<String>) {
    let model = dir.join("policy.onnx");
    let service = format!("dmdflow/experiment/{}", std::process::id());
    let camera = format!("{service}/camera");
    let actions = format!("{service}/actions");
    let mut command = sim_eval(args, exe, quiet);
    command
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
        .arg(&actions);
    episode_args(&mut command, args, r, dir);
    (command, vec![service])
}

/// The floor's evaluation (`sim eval --floor`): the same episodes, noise, judge and guard
/// (the evaluation graph's) as a trained policy's, with no engine and nothing rendered.
fn floor_eval_command(
    args: &ExperimentArgs,
    exe: &Path,
    r: &Replicate,
    dir: &Path,
    method: Method,
    quiet: bool,
) -> Command {
    let mut command = sim_eval(args, exe, quiet);
    command.arg("--floor").arg(method.name());
    episode_args(&mut command, args, r, dir);
    command
}

/// `dmdflow sim eval` on the experiment's evaluation graph.
fn sim_eval(args: &ExperimentArgs, exe: &Path, quiet: bool) -> Command {
    let mut command = Command::new(exe);
    if quiet {
        command.arg("--quiet");
    }
    command
        .arg("sim")
        .arg("eval")
        .arg("--graph")
        .arg(args.graphs.join("sim-eval.toml"));
    command
}

/// The episodes every arm is evaluated on, trained or floor: lockstep, the replicate's
/// seeds, the world (scene, image size, start spread, execution noise) and judge-free
/// episodes run to their last frame; the report into the arm's folder.
fn episode_args(command: &mut Command, args: &ExperimentArgs, r: &Replicate, dir: &Path) {
    command
        .arg("--lockstep")
        .arg("--no-stop")
        .arg("--episodes")
        .arg(args.episodes.to_string())
        .arg("--seed")
        .arg(r.eval_seed.to_string())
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
        .arg("--scene")
        .arg(args.scene.name())
        .arg("--report")
        .arg(dir.join("eval.json"));
}

/// SHA-256 of every shard folder's manifest, one `hash path` line each: what a policy was
/// trained from, so shards made anew (other augmentation settings) retrain it.
fn manifests_digest(shard_dirs: &[PathBuf]) -> anyhow::Result<String> {
    let manifests: Vec<PathBuf> = shard_dirs.iter().map(|d| d.join("manifest.json")).collect();
    files_digest(&manifests)
}
