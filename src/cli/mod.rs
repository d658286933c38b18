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
mod sim;
mod train;
mod up;

use self::bench::BenchCommand;
use self::import::ImportCommand;
use self::run::RunArgs;
use self::sim::SimCommand;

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
        Command::Sim { command } => sim::run(command, quiet),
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
