//! `dmdflow run --inputs` and `dmdflow merge`: a graph over many inputs, sliced for array jobs,
//! and the merge of their shards into one manifest.

use std::path::Path;

use anyhow::Context;

use super::console::{interrupt_flag, print_report};
use super::progress;
use crate::exit;
use crate::graph::{self, Override};

pub(super) struct BulkArgs<'a> {
    pub inputs: &'a str,
    pub out: &'a Path,
    pub jobs: usize,
    pub shard: crate::bulk::ShardSpec,
}

pub(super) fn bulk_run(
    file: &Path,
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

/// `dmdflow merge OUT`.
pub(super) fn merge(dir: &Path, quiet: bool) -> anyhow::Result<u8> {
    let summary = crate::bulk::merge(dir)?;
    print_merge(&summary, quiet);
    Ok(if summary.missing.is_empty() {
        exit::OK
    } else {
        exit::DATA_LOST
    })
}
