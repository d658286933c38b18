//! The `dmdflow` command line: parses arguments, runs a command, maps the result to an exit
//! code. Results go to stdout, diagnostics and progress to stderr.

mod experiment;
mod franka;
mod graph_args;
mod live;
mod ops_list;
mod progress;
mod train;
mod up;

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context;
use clap::{Parser, Subcommand};

use crate::graph::{self, GraphReport, Override};
use crate::operator::Outcome;
use crate::runtime::{self, RunOptions};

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

#[derive(Debug, clap::Args)]
struct RunArgs {
    #[command(flatten)]
    graph: graph_args::GraphArgs,
    /// Run the graph over every input: a glob ('logs/**/*.mcap', quoted) or @LIST (a file of
    /// paths, one a line). The graph names its input and output parameters in [graph].
    #[arg(long, value_name = "PATTERN|@LIST")]
    inputs: Option<String>,
    /// With --inputs: the folder every input's output goes to (OUT/<input name>).
    #[arg(long, value_name = "DIR", requires = "inputs")]
    out: Option<PathBuf>,
    /// With --inputs: inputs run at the same time.
    #[arg(long, default_value_t = 1, value_name = "N", requires = "inputs")]
    jobs: usize,
    /// With --inputs: run only the I-th of N slices of the sorted inputs (0-based; e.g.
    /// $SLURM_ARRAY_TASK_ID/N or $JOB_COMPLETION_INDEX/N); merge afterwards.
    #[arg(long, value_name = "I/N", requires = "inputs")]
    shard: Option<crate::bulk::ShardSpec>,
    /// Run only the nodes placed in this process (`process = "NAME"`; `main` for nodes that
    /// name none); edges to the graph's other processes go through iceoryx2 shared memory.
    /// Without it every node runs here, whatever the placement. `dmdflow up` starts these.
    #[arg(long, value_name = "NAME", conflicts_with = "inputs")]
    process: Option<String>,
}

#[derive(Debug, Subcommand)]
enum BenchCommand {
    /// Latency of the live loop (needs the policy model; see docs/live.md).
    Live(live::BenchLiveArgs),
    /// The plane warp and the depth reprojection (exact and RealSense-like depth) against the
    /// exact render at the experiment's push perturbations, on push-flat and push-3d: PSNR,
    /// valid fraction, the pushed object's position error and time per view (docs/benchmarks.md).
    DepthWarp(DepthWarpBenchArgs),
}

#[derive(Debug, clap::Args)]
struct DepthWarpBenchArgs {
    /// Episode seeds 0..SEEDS, one expert demo each.
    #[arg(long, default_value_t = 20)]
    seeds: u64,
    #[arg(long, default_value_t = 320)]
    width: u32,
    #[arg(long, default_value_t = 240)]
    height: u32,
    /// Also run the forward splat beside the mesh (the comparison that chose the mesh).
    #[arg(long)]
    splat: bool,
}

#[derive(Debug, Subcommand)]
enum ImportCommand {
    /// Reference-layout trajectory folders (images/%05d.jpg; raw_labels.json,
    /// camera_trajectory.csv or sparse/0/images.txt; optional gripper_state.json): one MCAP log
    /// each, OUT/<folder>.mcap. raw_labels.json gives the poses where present, stamped from a
    /// camera_trajectory.csv beside it (which must hold the same poses) or at --rate-hz.
    Reference {
        /// Trajectory folders.
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// The folder the logs go to.
        #[arg(long)]
        out: PathBuf,
        /// Pinhole intrinsics of the images: FX,FY,CX,CY in pixels, as OpenCV calibrates
        /// them (pixel centres at integers).
        #[arg(long, value_name = "FX,FY,CX,CY")]
        intrinsics: String,
        /// Frame rate, for stamps where the poses have no times (COLMAP, raw_labels.json
        /// alone; the reference's GoPro logs are 59.94).
        #[arg(long, default_value_t = 10.0)]
        rate_hz: f64,
        /// Quality gate: a demonstration with more lost frames (no valid pose) is not
        /// written (the reference's 10).
        #[arg(long, default_value_t = 10)]
        max_lost: u64,
        /// Quality gate: a demonstration with fewer valid frames is not written (the
        /// reference's 60).
        #[arg(long, default_value_t = 60)]
        min_valid: u64,
        /// The camera is a fisheye (Kannala-Brandt / OpenCV fisheye, as UMI's GoPro) with
        /// these coefficients; `--intrinsics` is then its K. The calibration says so, for
        /// `decode`'s `fisheye_calibration` to rectify the images.
        #[arg(long, value_name = "K1,K2,K3,K4")]
        fisheye: Option<String>,
    },
    /// A plain image folder with a TUM trajectory (timestamp tx ty tz qx qy qz qw).
    Tum {
        /// The image folder: files named by their time in seconds (1305031102.175304.png) or
        /// by frame number (00012.jpg, stamped at --rate-hz).
        images: PathBuf,
        /// The TUM trajectory file.
        #[arg(long)]
        trajectory: PathBuf,
        /// The MCAP log to write.
        #[arg(long)]
        out: PathBuf,
        /// Pinhole intrinsics of the images: FX,FY,CX,CY in pixels, as OpenCV calibrates
        /// them (pixel centres at integers).
        #[arg(long, value_name = "FX,FY,CX,CY")]
        intrinsics: String,
        #[arg(long, default_value_t = 10.0)]
        rate_hz: f64,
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
    /// augmentation and DMD policies with the same budget, evaluate each in lockstep on
    /// held-out seeds, and write results.md, results.json and results.png with paired tests.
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
        Command::Check { files, set, bulk } => check(files, set, *bulk, quiet),
        Command::Run(args) => match &args.inputs {
            Some(inputs) => run_bulk_command(args, inputs, quiet),
            None => run_command(args, quiet),
        },
        Command::Up(args) => up::up(args, quiet),
        Command::Merge { dir } => merge(dir, quiet),
        Command::Import { command } => import(command, quiet),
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
            preview(dir, &options, quiet)
        }
        Command::Sim { command } => sim(command, quiet),
        Command::Bench {
            command: BenchCommand::DepthWarp(args),
        } => bench_depth_warp(args),
        Command::Bench {
            command: BenchCommand::Live(args),
        } => live::bench_live(args),
        Command::Inspect { file, json } => inspect(file, *json),
        Command::Graph { file, set, .. } => graph_dot(file, set),
    }
}

/// `dmdflow check`: every file, every problem.
fn check(files: &[PathBuf], set: &[String], bulk: bool, quiet: bool) -> anyhow::Result<u8> {
    let Some(overrides) = parse_overrides(set)? else {
        return Ok(exit::INVALID);
    };
    let mut code = exit::OK;
    for file in files {
        let loaded = if bulk {
            graph::load_for_bulk(file, &overrides, None)
        } else {
            graph::load(file, &overrides)
        };
        match loaded {
            Ok(g) => {
                if !quiet {
                    println!(
                        "{}: ok ({} nodes, {} edges, {})",
                        file.display(),
                        g.nodes.len(),
                        g.edges.len(),
                        g.mode.name()
                    );
                }
            }
            Err(report) => {
                print_report(&report);
                code = exit::INVALID;
            }
        }
    }
    Ok(code)
}

/// `dmdflow run GRAPH --inputs ...`: checks the bulk-only arguments, then runs.
fn run_bulk_command(args: &RunArgs, inputs: &str, quiet: bool) -> anyhow::Result<u8> {
    let Some(overrides) = parse_overrides(&args.graph.set)? else {
        return Ok(exit::INVALID);
    };
    let Some(out) = args.out.as_deref() else {
        eprintln!("error: --inputs needs --out DIR: the folder every input's output goes to");
        return Ok(exit::INVALID);
    };
    if args.graph.metrics.is_some() {
        eprintln!("error: --metrics is per run; with --inputs see OUT/bulk-report-shard-*.json");
        return Ok(exit::INVALID);
    }
    let bulk = BulkArgs {
        inputs,
        out,
        jobs: args.jobs,
        shard: args.shard.unwrap_or(crate::bulk::ShardSpec::WHOLE),
    };
    bulk_run(&args.graph.file, overrides, &bulk, quiet)
}

/// `dmdflow run GRAPH`: one run.
fn run_command(args: &RunArgs, quiet: bool) -> anyhow::Result<u8> {
    let Some(overrides) = parse_overrides(&args.graph.set)? else {
        return Ok(exit::INVALID);
    };
    let graph = match graph::load(&args.graph.file, &overrides) {
        Ok(g) => g,
        Err(report) => {
            print_report(&report);
            return Ok(exit::INVALID);
        }
    };
    let metrics = args.graph.metrics.as_deref();
    let process = match args.process.as_deref() {
        Some(name) => match up::child_of_up(&graph, name) {
            Ok(child) => Some(child),
            Err(e) => {
                eprintln!("error: {e}");
                return Ok(exit::INVALID);
            }
        },
        None => None,
    };
    run(&graph, process, metrics, args.graph.stamp_frames, quiet)
}

/// `dmdflow merge OUT`.
fn merge(dir: &std::path::Path, quiet: bool) -> anyhow::Result<u8> {
    let summary = crate::bulk::merge(dir)?;
    print_merge(&summary, quiet);
    Ok(if summary.missing.is_empty() {
        exit::OK
    } else {
        exit::DATA_LOST
    })
}

/// `dmdflow preview DIR --out PNG`.
fn preview(
    dir: &std::path::Path,
    options: &crate::augment::preview::PreviewOptions,
    quiet: bool,
) -> anyhow::Result<u8> {
    let summary = crate::augment::preview::contact_sheet(dir, options)?;
    if !quiet {
        println!(
            "wrote {}: {} rows of {} frames, {}x{} px",
            summary.out.display(),
            summary.rows.len(),
            summary.frames,
            summary.width,
            summary.height
        );
    }
    Ok(exit::OK)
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

/// `dmdflow bench depth-warp`: one table per scene and depth source, on stdout.
fn bench_depth_warp(args: &DepthWarpBenchArgs) -> anyhow::Result<u8> {
    use crate::augment::depth_warp::Method;
    use crate::sim::synth_check::{CheckOptions, DepthSource, Synth, check, table_markdown};
    let mut synths = vec![Synth::Warp, Synth::Depth(Method::Mesh)];
    if args.splat {
        synths.push(Synth::Depth(Method::Splat));
    }
    for scene in [
        crate::sim::SceneKind::Push3d,
        crate::sim::SceneKind::PushFlat,
    ] {
        for depth in [DepthSource::Exact, DepthSource::RealSense] {
            let options = CheckOptions {
                scene,
                seeds: (0..args.seeds).collect(),
                width: args.width,
                height: args.height,
                depth,
                synths: synths.clone(),
            };
            let results = check(&options)?;
            println!("{}", table_markdown(&options, &results));
        }
    }
    Ok(exit::OK)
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

/// `dmdflow inspect LOG`.
fn inspect(file: &std::path::Path, json: bool) -> anyhow::Result<u8> {
    let report = crate::mcapio::inspect(file)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        let text = report.to_string();
        print!("{text}");
        if !text.ends_with('\n') {
            println!();
        }
    }
    Ok(exit::OK)
}

/// `dmdflow graph GRAPH --dot`.
fn graph_dot(file: &std::path::Path, set: &[String]) -> anyhow::Result<u8> {
    let Some(overrides) = parse_overrides(set)? else {
        return Ok(exit::INVALID);
    };
    match graph::load(file, &overrides) {
        Ok(g) => {
            print!("{}", graph::dot::to_dot(&g));
            Ok(exit::OK)
        }
        Err(report) => {
            print_report(&report);
            Ok(exit::INVALID)
        }
    }
}

/// None (after printing why) when an override is malformed.
fn parse_overrides(set: &[String]) -> anyhow::Result<Option<Vec<Override>>> {
    let mut overrides = Vec::new();
    for text in set {
        match Override::parse(text) {
            Ok(o) => overrides.push(o),
            Err(e) => {
                eprintln!("error: --set {e}");
                return Ok(None);
            }
        }
    }
    Ok(Some(overrides))
}

fn print_report(report: &GraphReport) {
    let stderr = std::io::stderr();
    if stderr.is_terminal() {
        eprint!("{}", report.render_fancy(true));
    } else {
        eprint!("{}", report.render_plain());
        eprintln!("{}", report.summary());
    }
}

/// Installs the Ctrl-C handler: the first sets the flag, the second exits at once.
fn interrupt_flag() -> Arc<AtomicBool> {
    let interrupt = Arc::new(AtomicBool::new(false));
    {
        let interrupt = interrupt.clone();
        // A second Ctrl-C means "now": leave without draining.
        let result = ctrlc::set_handler(move || {
            if interrupt.swap(true, Ordering::SeqCst) {
                eprintln!("\ninterrupted again: exiting without cleaning up");
                std::process::exit(i32::from(exit::INTERRUPTED));
            }
            eprintln!(
                "\ninterrupted: stopping sources, flushing what is in flight (Ctrl-C again to quit now)"
            );
        });
        if let Err(e) = result {
            eprintln!("warning: cannot install the Ctrl-C handler: {e}");
        }
    }
    interrupt
}

struct BulkArgs<'a> {
    inputs: &'a str,
    out: &'a std::path::Path,
    jobs: usize,
    shard: crate::bulk::ShardSpec,
}

fn bulk_run(
    file: &std::path::Path,
    overrides: Vec<Override>,
    args: &BulkArgs,
    quiet: bool,
) -> anyhow::Result<u8> {
    let all = match crate::bulk::expand(args.inputs) {
        Ok(all) => all,
        Err(e) => {
            // With no input to put in the placeholder's place, the graph is still checked
            // as a template, so its own problems are reported beside the inputs'.
            if let Err(report) = graph::load_for_bulk(file, &overrides, None) {
                print_report(&report);
            }
            eprintln!("error: {e}");
            return Ok(exit::INVALID);
        }
    };
    let cwd = std::env::current_dir().context("finding the current folder")?;
    let out_dir = crate::operator::normalize(&cwd.join(args.out));
    // Checked once as it will run, with an input in place of the file's placeholder.
    let first = all.first().map(|i| (i.path.as_path(), out_dir.as_path()));
    let base = match graph::load_for_bulk(file, &overrides, first) {
        Ok(g) => g,
        Err(report) => {
            print_report(&report);
            return Ok(exit::INVALID);
        }
    };
    let inputs = args.shard.slice(&all);
    if !quiet {
        eprintln!(
            "bulk run of {}: {} of {} inputs (shard {}), {} at a time, into {}",
            base.name,
            inputs.len(),
            all.len(),
            args.shard,
            args.jobs.max(1),
            out_dir.display()
        );
    }
    let options = crate::bulk::BulkOptions {
        graph_file: file.to_path_buf(),
        overrides,
        inputs,
        shard: args.shard,
        out_dir: out_dir.clone(),
        jobs: args.jobs,
        interrupt: interrupt_flag(),
        on_progress: progress::bulk_callback(quiet),
        progress_interval: std::time::Duration::from_millis(500),
    };
    let report = crate::bulk::run(&base, options)?;
    progress::bulk_finish(quiet);
    let mut code = report.exit_code();
    if !quiet || code != exit::OK {
        eprint!("{}", report.render());
    }
    // A run that is the whole of the work merges at once; a shard leaves it to `merge`.
    if args.shard.count == 1 && !report.interrupted {
        let summary = crate::bulk::merge(&out_dir)?;
        print_merge(&summary, quiet);
        if !summary.missing.is_empty() && code == exit::OK {
            code = exit::DATA_LOST;
        }
    } else if !quiet && !report.interrupted {
        eprintln!(
            "shard {} done; when every shard has run: dmdflow merge {}",
            args.shard,
            out_dir.display()
        );
    }
    Ok(code)
}

fn print_merge(summary: &crate::bulk::MergeSummary, quiet: bool) {
    if !quiet {
        println!(
            "wrote {}: {} inputs, {} samples",
            summary.manifest.display(),
            summary.inputs,
            summary.samples
        );
    }
    for (input, reason) in &summary.missing {
        eprintln!("missing from the merge: {input}: {reason}");
    }
}

fn import(command: &ImportCommand, quiet: bool) -> anyhow::Result<u8> {
    use crate::import::{self, ImportOptions};
    let (intrinsics, rate_hz) = match command {
        ImportCommand::Reference {
            intrinsics,
            rate_hz,
            ..
        }
        | ImportCommand::Tum {
            intrinsics,
            rate_hz,
            ..
        } => (intrinsics, *rate_hz),
    };
    let intrinsics = match import::parse_intrinsics(intrinsics) {
        Ok(k) => k,
        Err(e) => {
            eprintln!("error: --intrinsics {e}");
            return Ok(exit::INVALID);
        }
    };
    let gates = match command {
        ImportCommand::Reference {
            max_lost,
            min_valid,
            ..
        } => import::DemoGates {
            max_lost_frames: *max_lost,
            min_valid_frames: *min_valid,
        },
        // A TUM trajectory has no lost frames to count; every image in its span is kept.
        ImportCommand::Tum { .. } => import::DemoGates {
            max_lost_frames: u64::MAX,
            min_valid_frames: 0,
        },
    };
    let fisheye = match command {
        ImportCommand::Reference {
            fisheye: Some(text),
            ..
        } => match import::parse_fisheye(text) {
            Ok(d) => Some(d),
            Err(e) => {
                eprintln!("error: --fisheye {e}");
                return Ok(exit::INVALID);
            }
        },
        _ => None,
    };
    let options = ImportOptions {
        intrinsics,
        rate_hz,
        gates,
        fisheye,
    };
    let mut code = exit::OK;
    let mut report = |result: Result<import::ImportSummary, import::ImportError>| match result {
        Ok(s) => {
            if !quiet {
                println!("{s}");
            }
            if s.dropped > 0 {
                code = code.max(exit::DATA_LOST);
            }
        }
        Err(e) => {
            eprintln!("error: {}", runtime::error_chain(&e));
            code = exit::DATA_LOST;
        }
    };
    match command {
        ImportCommand::Reference { dirs, out, .. } => {
            for dir in dirs {
                report(import::reference::import(dir, out, &options));
            }
        }
        ImportCommand::Tum {
            images,
            trajectory,
            out,
            ..
        } => report(import::tum::import(images, trajectory, out, &options)),
    }
    Ok(code)
}

fn run(
    graph: &graph::Graph,
    process: Option<up::ProcessRun>,
    metrics: Option<&std::path::Path>,
    stamp_frames: bool,
    quiet: bool,
) -> anyhow::Result<u8> {
    let interrupt = interrupt_flag();
    let progress = progress::Display::new(quiet);
    let mut options = RunOptions {
        interrupt,
        on_progress: progress.callback(),
        stamp_frames,
        ..RunOptions::default()
    };
    let report = match process {
        Some(process) => {
            options.on_started = process.ready;
            runtime::run_process(graph, &process.name, options)
        }
        None => runtime::run(graph, options),
    }
    .with_context(|| format!("running {}", graph.path.display()))?;
    progress.finish();

    if let Some(path) = metrics {
        let json = serde_json::to_string_pretty(&report).context("serializing metrics")?;
        crate::output::write_atomic(path, json.as_bytes())
            .with_context(|| format!("writing metrics to {}", path.display()))?;
    }
    if !quiet {
        eprint!("{}", report.render_table());
    }
    for w in &report.written {
        let state = if w.complete { "" } else { " (partial)" };
        if !quiet || !w.complete {
            eprintln!(
                "wrote {}: {} items, {} bytes{state}",
                w.path.display(),
                w.items,
                w.bytes
            );
        }
    }
    if let Some(failure) = &report.failure {
        eprintln!(
            "error: node `{}` ({}) failed: {}",
            failure.node, failure.op, failure.message
        );
        for other in &report.other_failures {
            eprintln!(
                "  then node `{}` ({}): {}",
                other.node, other.op, other.message
            );
        }
        eprintln!("no output of this run was kept");
        return Ok(exit::ERROR);
    }
    // Loud whatever --quiet says: a run that filtered most of its input or wrote nothing
    // is likely not what was meant.
    for w in &report.warnings {
        eprintln!("warning: {}\n  hint: {}", w.message, w.hint);
    }
    Ok(match report.outcome {
        Outcome::Complete if report.wrote_nothing() => {
            eprintln!(
                "finished in {:.2} s, but wrote nothing (exit code 4)",
                report.elapsed_secs
            );
            exit::NOTHING_WRITTEN
        }
        Outcome::Interrupted => {
            eprintln!(
                "interrupted after {:.1} s: outputs kept under *.partial names",
                report.elapsed_secs
            );
            exit::INTERRUPTED
        }
        Outcome::Failed => exit::ERROR,
        Outcome::Complete if report.lost_data() => {
            eprintln!(
                "finished in {:.2} s, but data was lost: {} skipped, {} dropped (exit code 3)",
                report.elapsed_secs,
                report.skipped_total(),
                report.dropped_total()
            );
            exit::DATA_LOST
        }
        Outcome::Complete => {
            if !quiet {
                let dropped = report.dropped_total();
                let note = if dropped > 0 {
                    format!(" ({dropped} stale frames dropped, online mode)")
                } else {
                    String::new()
                };
                eprintln!("finished in {:.2} s{note}", report.elapsed_secs);
            }
            exit::OK
        }
    })
}
