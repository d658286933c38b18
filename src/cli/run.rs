//! `dmdflow run`: one run of a graph (or of one process of a placed graph), or a bulk run
//! over many inputs (`--inputs`), with the report, metrics and exit code.

use std::path::PathBuf;

use anyhow::Context;

use super::console::{interrupt_flag, parse_overrides, print_report};
use super::{bulk, graph_args, progress, up};
use crate::exit;
use crate::graph;
use crate::operator::Outcome;
use crate::runtime::{self, RunOptions};

#[derive(Debug, clap::Args)]
pub struct RunArgs {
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

/// `dmdflow run`: over many inputs with `--inputs`, else once.
pub(super) fn command(args: &RunArgs, quiet: bool) -> anyhow::Result<u8> {
    match &args.inputs {
        Some(inputs) => run_bulk_command(args, inputs, quiet),
        None => run_command(args, quiet),
    }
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
    let bulk_args = bulk::BulkArgs {
        inputs,
        out,
        jobs: args.jobs,
        shard: args.shard.unwrap_or(crate::bulk::ShardSpec::WHOLE),
    };
    bulk::bulk_run(&args.graph.file, overrides, &bulk_args, quiet)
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
