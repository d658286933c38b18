//! The `dmdflow` command line: parses arguments, runs a command, maps the result to an exit
//! code. Results go to stdout, diagnostics and progress to stderr.

mod bench;
mod bulk;
mod check;
mod console;
mod experiment;
mod franka;
mod graph_args;
mod import;
mod inspect;
mod live;
mod ops_list;
mod progress;
mod run;
mod train;
mod up;

use self::bench::BenchCommand;
use self::import::ImportCommand;
use self::run::RunArgs;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use crate::runtime;

pub use crate::exit;

const AFTER_HELP: &str = "\
Exit codes:
  0    success
  1    error while running (a node failed; its outputs are removed; for `franka`: the robot
       or the link to it failed)
  2    usage error or invalid graph (nothing was run)
  3    finished, but data was lost or skipped (see the report)
  4    finished, but wrote nothing: every output is empty (the report names the filter or
       node that removed everything, with a hint); in a bulk run, an input counts as failed
  130  interrupted by Ctrl-C (outputs kept as *.partial; `franka`: the arm held and the
       motion finished)
`up` exits with the code of the first process that failed for good (128+N for signal N;
restarts by [processes.NAME]), or 0 when every process exited 0.

Graph files are TOML; see schemas/graph-format.md. `dmdflow ops` lists the operators.";

#[derive(Debug, Parser)]
#[command(name = "dmdflow", version, about = "A streaming dataflow engine over MCAP robot logs for Diffusion Meets DAgger", after_help = AFTER_HELP)]
pub struct Cli {
    /// Print nothing but errors.
    #[arg(long, short, global = true)]
    quiet: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Validate graph files without running them; reports every problem with its location.
    Check {
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Also require what a run over --inputs needs: `[graph] input` and `output`.
        #[arg(long)]
        bulk: bool,
        /// Override a parameter: NODE.PARAM=VALUE (or graph.SETTING=VALUE).
        #[arg(long = "set", value_name = "NODE.PARAM=VALUE")]
        set: Vec<String>,
    },
    /// Run a graph, once, or over many inputs with --inputs; with --process, only the nodes
    /// placed in one process, joined to the others over shared memory.
    Run(RunArgs),
    /// Run a placed graph as one supervised process per placement group (`process = "..."`
    /// on nodes; `[processes.NAME]` sets restart, max_restarts, backoff_ms,
    /// health_timeout_ms); no child outlives it. Exits 0 when every process exited 0, else
    /// the failing process's code once its restarts are spent.
    Up(up::UpArgs),
    /// Merge a bulk run's output folder (every shard reported) into one manifest.json and
    /// index.jsonl over all inputs, in input-name order.
    Merge {
        /// The folder given to `run --out`.
        dir: PathBuf,
    },
    /// Convert recordings in other layouts to MCAP logs the graphs read.
    Import {
        #[command(subcommand)]
        command: ImportCommand,
    },
    /// List the operators with their ports and parameters.
    Ops {
        /// Show only this operator.
        name: Option<String>,
        /// Print as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Show what an MCAP log holds: topics, schemas, encodings, counts, time span, and
    /// whether the engine can decode each topic.
    Inspect {
        file: PathBuf,
        /// Print as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Draw a PNG contact sheet of a shard folder: source frames, their synthesized views
    /// and the label arrows, so a person can check a run by looking.
    Preview {
        /// A shard folder written by shard-write.
        dir: PathBuf,
        /// The PNG to write.
        #[arg(long)]
        out: PathBuf,
        /// Source frames (rows) to show.
        #[arg(long, default_value_t = 8)]
        rows: usize,
        /// Synthesized views per row.
        #[arg(long, default_value_t = 4)]
        views: usize,
        /// Thumbnail size in pixels.
        #[arg(long, default_value_t = 160)]
        thumb: u32,
    },
    /// The synthetic eye-in-hand push scene.
    Sim {
        #[command(subcommand)]
        command: SimCommand,
    },
    /// Measure the live path (frame publish to action receive through a live graph and the
    /// simulated robot, the policy's inference alone, the transport for 64 KiB and 6 MiB), or
    /// the synthesizers against the exact render (`bench depth-warp`).
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
    /// Drive a Franka Research 3 (or a simulator speaking FCI) with the engine's actions: 1 kHz
    /// interpolation within limits, the robot's own limit check on every command, hold when
    /// the engine holds or goes silent; publishes the hand camera's pose for the engine
    /// (`--poses`). See schemas/franka.md.
    Franka(Box<franka::FrankaArgs>),
    Train(Box<train::TrainArgs>),
    /// Print a checked graph's structure.
    Graph {
        file: PathBuf,
        /// As Graphviz DOT (the only format for now).
        #[arg(long, required = true)]
        dot: bool,
        #[arg(long = "set", value_name = "NODE.PARAM=VALUE")]
        set: Vec<String>,
    },
}

#[derive(Debug, Subcommand)]
enum SimCommand {
    /// The scene as a live robot: publishes camera frames (with the camera pose) over shared
    /// memory at a set rate, applies the actions it receives with the push dynamics, records
    /// each episode to MCAP and reports success, deadline misses and latency.
    Robot(live::RobotArgs),
    /// Start the engine on a live graph and run N robot episodes from randomized starts
    /// against it; prints the success rate (with --report, a JSON report).
    Eval(live::EvalArgs),
    /// The learning loop end to end, in R replicates: record teleoperator-like expert demos
    /// (successful ones kept), augment them (warp and render), train BC, BC with image
    /// augmentation and DMD policies with the same budget, evaluate each (and two untrained
    /// floors) in lockstep on held-out seeds, and write results.md, results.json, results.png
    /// and training.json with paired tests over replicates.
    Experiment(Box<experiment::ExperimentArgs>),
    /// Record a demonstration (a scripted expert pushing the puck to the target, or play
    /// data) as an MCAP log with JPEG images, ground-truth poses and calibration.
    Record {
        /// The MCAP file to write.
        #[arg(long)]
        out: PathBuf,
        /// Seeds the scene layout, the start pose and the motion.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 320)]
        width: u32,
        #[arg(long, default_value_t = 240)]
        height: u32,
        #[arg(long, default_value_t = 90)]
        jpeg_quality: u8,
        /// Control (and camera) rate of the episode.
        #[arg(long, default_value_t = 10.0)]
        rate_hz: f64,
        /// Record this many steps of random play around the puck instead of an expert push.
        #[arg(long)]
        play_steps: Option<usize>,
        /// Start where the task is observable: near the hover pose behind the puck, facing
        /// the target, offsets up to SCALE times the demos' (1 for demonstrations), puck and
        /// target in view. Without it the start is anywhere over the table (schemas/sim.md).
        #[arg(long, value_name = "SCALE")]
        start_scale: Option<f64>,
        /// The world: push-flat (the 2 cm puck on the table) or push-3d (a 4-6 cm box to
        /// push and 2-4 static objects 5-15 cm tall beside its path; schemas/sim.md).
        #[arg(long, value_enum, default_value_t = crate::sim::SceneKind::PushFlat)]
        scene: crate::sim::SceneKind,
        /// Also write each frame's depth on /camera/depth (16UC1 millimetres, 0 for no
        /// reading, aligned to the colour image; schemas/conventions.md, "Depth").
        #[arg(long)]
        depth: bool,
    },
    /// Publish the scene's camera frames over iceoryx2 shared memory at a set rate, as a live
    /// camera process does (RGB8, the expert's episode, stamped with the wall clock).
    Camera {
        /// The iceoryx2 service to publish on.
        #[arg(long, default_value = "dmdflow/camera")]
        service: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 320)]
        width: u32,
        #[arg(long, default_value_t = 240)]
        height: u32,
        #[arg(long, default_value_t = 30.0)]
        rate_hz: f64,
        /// Frames to publish (the episode repeats); 0 for no end.
        #[arg(long, default_value_t = 0)]
        frames: u64,
    },
}

/// Runs the command line; the process exit code comes back.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    match dispatch(&cli) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            // Our errors often show their cause in their own message; print each fact once.
            eprintln!("error: {}", runtime::error_chain(e.as_ref()));
            ExitCode::from(exit::ERROR)
        }
    }
}

/// One handler per command.
fn dispatch(cli: &Cli) -> anyhow::Result<u8> {
    let quiet = cli.quiet;
    match &cli.command {
        Command::Check { files, set, bulk } => check::check(files, set, *bulk, quiet),
        Command::Run(args) => run::command(args, quiet),
        Command::Up(args) => up::up(args, quiet),
        Command::Merge { dir } => bulk::merge(dir, quiet),
        Command::Import { command } => import::import(command, quiet),
        Command::Franka(args) => franka::run(args, quiet),
        Command::Train(args) => Ok(train::run(args, quiet)),
        Command::Ops { name, json } => ops_list::print(name.as_deref(), *json),
        Command::Preview {
            dir,
            out,
            rows,
            views,
            thumb,
        } => {
            let options = crate::augment::preview::PreviewOptions {
                out: out.clone(),
                max_rows: *rows,
                max_views_per_row: *views,
                thumb: *thumb,
            };
            inspect::preview(dir, &options, quiet)
        }
        Command::Sim { command } => sim(command, quiet),
        Command::Bench {
            command: BenchCommand::DepthWarp(args),
        } => bench::depth_warp(args),
        Command::Bench {
            command: BenchCommand::Live(args),
        } => live::bench_live(args),
        Command::Inspect { file, json } => inspect::inspect(file, *json),
        Command::Graph { file, set, .. } => check::graph_dot(file, set),
    }
}

/// `dmdflow sim ...`.
fn sim(command: &SimCommand, quiet: bool) -> anyhow::Result<u8> {
    match command {
        SimCommand::Camera {
            service,
            seed,
            width,
            height,
            rate_hz,
            frames,
        } => {
            crate::sim::camera::publish(&crate::sim::camera::CameraOptions {
                service: service.clone(),
                seed: *seed,
                width: *width,
                height: *height,
                rate_hz: *rate_hz,
                frames: *frames,
            })?;
            Ok(exit::OK)
        }
        SimCommand::Robot(args) => live::sim_robot(args),
        SimCommand::Eval(args) => live::sim_eval(args),
        SimCommand::Experiment(args) => experiment::run(args, quiet),
        SimCommand::Record {
            out,
            seed,
            width,
            height,
            jpeg_quality,
            rate_hz,
            play_steps,
            start_scale,
            scene,
            depth,
        } => {
            let options = crate::sim::record::RecordOptions {
                out: out.clone(),
                seed: *seed,
                width: *width,
                height: *height,
                jpeg_quality: *jpeg_quality,
                play_steps: *play_steps,
                expert: crate::sim::ExpertOptions {
                    rate_hz: *rate_hz,
                    start: start_scale.map_or(crate::sim::StartSpread::Anywhere, |scale| {
                        crate::sim::StartSpread::Observable { scale }
                    }),
                    ..crate::sim::ExpertOptions::default()
                },
                scene: *scene,
                depth: *depth,
            };
            sim_record(&options, quiet)
        }
    }
}

/// `dmdflow sim record`.
fn sim_record(options: &crate::sim::record::RecordOptions, quiet: bool) -> anyhow::Result<u8> {
    let summary = crate::sim::record::record(options)?;
    if !quiet {
        println!(
            "wrote {}: {} frames, {} bytes, expert {}",
            summary.path.display(),
            summary.frames,
            summary.bytes,
            if summary.success {
                "succeeded"
            } else {
                "did not reach the target"
            }
        );
    }
    Ok(exit::OK)
}
