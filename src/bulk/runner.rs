//! Runs one graph over many inputs: a fixed pool of workers, each input one ordinary run of
//! the runtime with the graph's input and output parameters set, done markers to skip what a
//! previous run finished, and one aggregate progress for all of them.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use super::inputs::{Input, ShardSpec, output_name};
use super::marker::{self, DoneMarker, MARKER_VERSION};
use super::report::{BulkReport, InputReport, InputStatus};
use crate::graph::{self, Graph, Override};
use crate::operator::Outcome;
use crate::output::{partial_path, remove_any};
use crate::runtime::{self, RunOptions, RunReport};

/// What a bulk run needs besides the graph.
pub struct BulkOptions {
    /// The graph file, read again (with the per-input parameters) for every input.
    pub graph_file: PathBuf,
    /// `--set` overrides for every input.
    pub overrides: Vec<Override>,
    /// This shard's inputs, in order.
    pub inputs: Vec<Input>,
    pub shard: ShardSpec,
    /// The output folder (absolute); every output lands below it.
    pub out_dir: PathBuf,
    /// Inputs run at the same time (each runs its graph's threads).
    pub jobs: usize,
    /// Set by Ctrl-C: running inputs stop and are not marked done; no new input starts.
    pub interrupt: Arc<AtomicBool>,
    /// Called about every `progress_interval`.
    pub on_progress: Option<BulkProgressCallback>,
    pub progress_interval: Duration,
}

/// A progress callback, called from the bulk run's progress thread.
pub type BulkProgressCallback = Box<dyn Fn(&BulkProgress) + Send + Sync>;

/// Overall progress of a bulk run.
#[derive(Debug, Clone, Copy, Default)]
pub struct BulkProgress {
    pub elapsed: Duration,
    pub inputs_total: usize,
    pub inputs_finished: usize,
    pub inputs_running: usize,
    pub failed: usize,
    /// Items emitted by the sources of every input so far.
    pub frames: u64,
    /// Items taken in by the sinks of every input so far.
    pub samples: u64,
    /// Input bytes in all, and of the inputs finished (for the time left).
    pub bytes_total: u64,
    pub bytes_finished: u64,
}

impl BulkProgress {
    /// Seconds left at the rate input bytes were finished so far; None before any was.
    pub fn secs_left(&self) -> Option<f64> {
        if self.bytes_finished == 0 || self.elapsed.is_zero() {
            return None;
        }
        let rate = self.bytes_finished as f64 / self.elapsed.as_secs_f64();
        Some(self.bytes_total.saturating_sub(self.bytes_finished) as f64 / rate)
    }
}

/// Problems that stop a bulk run as a whole (one input's problems only fail that input).
#[derive(Debug, thiserror::Error)]
pub enum BulkError {
    #[error("cannot create the output folder {}: {source}", path.display())]
    OutDir {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot start bulk worker thread: {0}")]
    Spawn(std::io::Error),
    #[error("cannot write the bulk report {}: {source}", path.display())]
    Report {
        path: PathBuf,
        source: crate::output::OutputError,
    },
}

/// Counters shared between the workers and the progress thread.
#[derive(Default)]
struct Counters {
    finished: AtomicUsize,
    running: AtomicUsize,
    failed: AtomicUsize,
    frames_done: AtomicU64,
    samples_done: AtomicU64,
    /// Of the inputs running now, per worker (shared with each run's progress callback).
    frames_running: Vec<Arc<AtomicU64>>,
    samples_running: Vec<Arc<AtomicU64>>,
    bytes_finished: AtomicU64,
}

/// Runs `base`'s graph over every input of `options` and reports input by input. `base` is
/// the graph loaded for bulk with the `--set` overrides (its input and output parameters
/// named); it fixes the fingerprint the done markers are checked against.
pub fn run(base: &Graph, options: BulkOptions) -> Result<BulkReport, BulkError> {
    let started = Instant::now();
    std::fs::create_dir_all(&options.out_dir).map_err(|source| BulkError::OutDir {
        path: options.out_dir.clone(),
        source,
    })?;
    let plan = Plan::new(base);
    let pool = Pool::new(&options, started);
    pool.run(&plan, &options)?;
    if let Some(on_progress) = &options.on_progress {
        on_progress(&pool.snapshot());
    }
    let interrupted = options.interrupt.load(Ordering::SeqCst);
    let results = pool.results.into_inner().unwrap_or_else(|e| e.into_inner());
    let inputs = results
        .into_iter()
        .zip(&options.inputs)
        .map(|(r, input)| {
            r.unwrap_or_else(|| {
                let (status, reason) = if interrupted {
                    (InputStatus::Interrupted, "interrupted before it started")
                } else {
                    (InputStatus::Failed, "its worker thread panicked")
                };
                InputReport::new(input, plan.output_rel(input), status, Some(reason.into()))
            })
        })
        .collect();
    let report = BulkReport {
        graph: base.name.clone(),
        shard: options.shard.to_string(),
        interrupted,
        elapsed_secs: started.elapsed().as_secs_f64(),
        inputs,
    };
    let path = options.out_dir.join(report.file_name(options.shard));
    let mut text = serde_json::to_vec_pretty(&report).unwrap_or_default();
    text.push(b'\n');
    crate::output::write_atomic(&path, &text)
        .map_err(|source| BulkError::Report { path, source })?;
    Ok(report)
}

/// The workers' shared state: what they count, the next input to take, the reports.
struct Pool {
    started: Instant,
    counters: Counters,
    /// Each input's size, and their sum (for the time left).
    sizes: Vec<u64>,
    bytes_total: u64,
    inputs_total: usize,
    results: Mutex<Vec<Option<InputReport>>>,
    next: AtomicUsize,
    all_done: AtomicBool,
}

impl Pool {
    fn new(options: &BulkOptions, started: Instant) -> Pool {
        let jobs = options.jobs.clamp(1, options.inputs.len().max(1));
        let sizes: Vec<u64> = options
            .inputs
            .iter()
            .map(|i| std::fs::metadata(&i.path).map_or(0, |m| m.len()))
            .collect();
        Pool {
            started,
            counters: Counters {
                frames_running: (0..jobs).map(|_| Arc::default()).collect(),
                samples_running: (0..jobs).map(|_| Arc::default()).collect(),
                ..Counters::default()
            },
            bytes_total: sizes.iter().sum(),
            sizes,
            inputs_total: options.inputs.len(),
            results: Mutex::new(vec![None; options.inputs.len()]),
            next: AtomicUsize::new(0),
            all_done: AtomicBool::new(false),
        }
    }

    fn snapshot(&self) -> BulkProgress {
        let c = &self.counters;
        let running = |counts: &[Arc<AtomicU64>]| {
            counts
                .iter()
                .map(|c| c.load(Ordering::Relaxed))
                .sum::<u64>()
        };
        BulkProgress {
            elapsed: self.started.elapsed(),
            inputs_total: self.inputs_total,
            inputs_finished: c.finished.load(Ordering::Relaxed),
            inputs_running: c.running.load(Ordering::Relaxed),
            failed: c.failed.load(Ordering::Relaxed),
            frames: c.frames_done.load(Ordering::Relaxed) + running(&c.frames_running),
            samples: c.samples_done.load(Ordering::Relaxed) + running(&c.samples_running),
            bytes_total: self.bytes_total,
            bytes_finished: c.bytes_finished.load(Ordering::Relaxed),
        }
    }

    /// Runs every input on the workers (one named thread each) and, with a progress
    /// callback, a progress thread; returns when every worker ended.
    fn run(&self, plan: &Plan, options: &BulkOptions) -> Result<(), BulkError> {
        thread::scope(|scope| -> Result<(), BulkError> {
            let mut workers = Vec::new();
            for worker in 0..self.counters.frames_running.len() {
                let handle = thread::Builder::new()
                    .name(format!("bulk:worker-{worker}"))
                    .spawn_scoped(scope, move || self.work(plan, options, worker))
                    .map_err(BulkError::Spawn)?;
                workers.push(handle);
            }
            if let Some(on_progress) = &options.on_progress {
                thread::Builder::new()
                    .name("bulk:progress".into())
                    .spawn_scoped(scope, move || {
                        while !self.all_done.load(Ordering::Relaxed) {
                            on_progress(&self.snapshot());
                            thread::sleep(options.progress_interval);
                        }
                    })
                    .map_err(BulkError::Spawn)?;
            }
            for w in workers {
                // A worker that panicked leaves its inputs' slots empty: they are reported.
                let _ = w.join();
            }
            self.all_done.store(true, Ordering::Relaxed);
            Ok(())
        })
    }

    /// One worker: the next input not taken, until none is left or the run is interrupted.
    fn work(&self, plan: &Plan, options: &BulkOptions, worker: usize) {
        let counters = &self.counters;
        loop {
            if options.interrupt.load(Ordering::SeqCst) {
                return;
            }
            let k = self.next.fetch_add(1, Ordering::SeqCst);
            let Some(input) = options.inputs.get(k) else {
                return;
            };
            counters.running.fetch_add(1, Ordering::Relaxed);
            let report = plan.run_input(input, options, counters, worker);
            counters.running.fetch_sub(1, Ordering::Relaxed);
            counters.frames_running[worker].store(0, Ordering::Relaxed);
            counters.samples_running[worker].store(0, Ordering::Relaxed);
            counters
                .frames_done
                .fetch_add(report.frames, Ordering::Relaxed);
            counters
                .samples_done
                .fetch_add(report.samples, Ordering::Relaxed);
            counters
                .bytes_finished
                .fetch_add(self.sizes[k], Ordering::Relaxed);
            if report.status == InputStatus::Failed {
                counters.failed.fetch_add(1, Ordering::Relaxed);
            }
            counters.finished.fetch_add(1, Ordering::Relaxed);
            let mut results = self.results.lock().unwrap_or_else(|e| e.into_inner());
            results[k] = Some(report);
        }
    }
}

/// Where one input's output and marker go.
struct Place<'a> {
    /// The output relative to the output folder.
    rel: String,
    output: &'a Path,
    marker: &'a Path,
}

/// What is the same for every input of a run.
struct Plan {
    fingerprint: String,
    /// For each input parameter, whether the graph gives it as a list (`paths = [...]`).
    input_params: Vec<(graph::ParamRef, bool)>,
    output_param: Option<graph::ParamRef>,
    /// The graph's own output's extension (`.mcap`), kept on every input's output.
    output_ext: String,
}

impl Plan {
    fn new(base: &Graph) -> Plan {
        let value = |p: &graph::ParamRef| {
            base.nodes
                .iter()
                .find(|n| n.name == p.node)
                .and_then(|n| n.params.get(&p.param))
                .cloned()
        };
        let input_params = base
            .bulk
            .inputs
            .iter()
            .map(|p| (p.clone(), matches!(value(p), Some(toml::Value::Array(_)))))
            .collect();
        let output_ext = base
            .bulk
            .output
            .as_ref()
            .and_then(value)
            .and_then(|v| v.as_str().map(PathBuf::from))
            .and_then(|p| p.extension().map(|e| format!(".{}", e.to_string_lossy())))
            .unwrap_or_default();
        Plan {
            fingerprint: marker::graph_fingerprint(base),
            input_params,
            output_param: base.bulk.output.clone(),
            output_ext,
        }
    }

    /// The input's output, relative to the output folder, with `/` separators.
    fn output_rel(&self, input: &Input) -> String {
        format!("{}{}", output_name(&input.name), self.output_ext)
    }

    /// The `--set` overrides for one input (its paths, absolute), and the values its outputs
    /// record for them instead (the input's name, the output's path relative to the output
    /// folder: see [`Graph::described_as`]).
    fn overrides(
        &self,
        input: &Input,
        output: (&Path, &str),
        user: &[Override],
    ) -> (Vec<Override>, Vec<(graph::ParamRef, toml::Value)>) {
        let mut overrides = user.to_vec();
        let mut described = Vec::new();
        let path = input.path.to_string_lossy().into_owned();
        for (p, is_list) in &self.input_params {
            let value = |text: &str| {
                let text = toml::Value::String(text.to_owned());
                if *is_list {
                    toml::Value::Array(vec![text])
                } else {
                    text
                }
            };
            overrides.push(Override {
                target: p.node.clone(),
                key: p.param.clone(),
                text: format!("{p}={path}"),
                value: value(&path),
            });
            described.push((p.clone(), value(&input.name)));
        }
        if let Some(p) = &self.output_param {
            let (out, rel) = (output.0.to_string_lossy().into_owned(), output.1);
            overrides.push(Override {
                target: p.node.clone(),
                key: p.param.clone(),
                text: format!("{p}={out}"),
                value: toml::Value::String(out),
            });
            described.push((p.clone(), toml::Value::String(rel.to_owned())));
        }
        (overrides, described)
    }

    fn run_input(
        &self,
        input: &Input,
        options: &BulkOptions,
        counters: &Counters,
        worker: usize,
    ) -> InputReport {
        let started = Instant::now();
        let rel = self.output_rel(input);
        let output = options.out_dir.join(&rel);
        let marker_path = marker::marker_path(&output);
        let fail = |reason: String| {
            let mut r = InputReport::new(input, rel.clone(), InputStatus::Failed, Some(reason));
            r.elapsed_secs = started.elapsed().as_secs_f64();
            r
        };
        let (input_sha256, input_bytes) = match crate::output::sha256_file(&input.path) {
            Ok(digest) => digest,
            Err(e) => return fail(format!("cannot read {}: {e}", input.path.display())),
        };
        if let Some(m) = marker::read(&marker_path)
            && m.matches(&input_sha256, &self.fingerprint)
            && output.exists()
        {
            let mut r = InputReport::new(
                input,
                rel,
                InputStatus::Skipped,
                Some("done before: its marker matches the input and the graph".into()),
            );
            r.items = m.items;
            r.lost = m.lost;
            return r;
        }
        // Whatever is there was made from other bytes, by another graph, or was cut short:
        // the output is absent until this run completes it.
        for stale in [
            &marker_path,
            &partial_path(&marker_path),
            &output,
            &partial_path(&output),
        ] {
            if let Err(e) = remove_any(stale) {
                return fail(format!("cannot remove the stale {}: {e}", stale.display()));
            }
        }
        if let Some(parent) = output.parent()
            && let Err(e) = std::fs::create_dir_all(parent)
        {
            return fail(format!("cannot create {}: {e}", parent.display()));
        }
        let (overrides, described_as) = self.overrides(input, (&output, &rel), &options.overrides);
        let graph = match graph::load(&options.graph_file, &overrides) {
            Ok(g) => Graph { described_as, ..g },
            Err(report) => {
                let reasons: Vec<String> = report
                    .problems
                    .iter()
                    .map(|p| format!("{}: {}", p.code, p.message))
                    .collect();
                return fail(reasons.join("; "));
            }
        };
        let run_options = RunOptions {
            interrupt: options.interrupt.clone(),
            on_progress: Some({
                let frames = counters.frames_running[worker].clone();
                let samples = counters.samples_running[worker].clone();
                Box::new(move |p: &runtime::Progress| {
                    frames.store(p.produced, Ordering::Relaxed);
                    samples.store(p.consumed, Ordering::Relaxed);
                })
            }),
            progress_interval: Duration::from_millis(250),
            stamp_frames: false,
            on_started: None,
        };
        let result = runtime::run(&graph, run_options);
        let report = match result {
            Ok(r) => r,
            Err(e) => return fail(runtime::error_chain(&e)),
        };
        let place = Place {
            rel,
            output: &output,
            marker: &marker_path,
        };
        let mut r = self.finish_input(input, &graph, &report, place, (input_sha256, input_bytes));
        r.elapsed_secs = started.elapsed().as_secs_f64();
        r
    }

    /// Why a run did not complete its input (its status and reason), cleaning up what it
    /// left; None where the output is there and holds something.
    fn unfinished(&self, report: &RunReport, output: &Path) -> Option<(InputStatus, String)> {
        if let Some(failure) = &report.failure {
            let reason = format!(
                "node `{}` ({}) failed: {}",
                failure.node, failure.op, failure.message
            );
            return Some((InputStatus::Failed, reason));
        }
        match report.outcome {
            Outcome::Complete => {}
            Outcome::Failed => return Some((InputStatus::Failed, "the run failed".into())),
            Outcome::Interrupted => {
                // Kept by the runtime as `.partial`; a rerun redoes the input anyway.
                let _ = remove_any(&partial_path(output));
                return Some((InputStatus::Interrupted, "interrupted".into()));
            }
        }
        if !output.exists() {
            let reason = format!(
                "the run completed but wrote nothing at {}: is `{}` the graph's output?",
                output.display(),
                self.output_param
                    .as_ref()
                    .map_or_else(String::new, |p| p.to_string())
            );
            return Some((InputStatus::Failed, reason));
        }
        if report.wrote_nothing() {
            // Nothing written is not done: no marker, no empty output for the merge to list.
            let _ = remove_any(output);
            let reason = report
                .warnings
                .iter()
                .map(|w| format!("{} (hint: {})", w.message, w.hint))
                .collect::<Vec<_>>()
                .join("; ");
            return Some((InputStatus::Failed, reason));
        }
        None
    }

    /// After a run: the input's report, and its marker where the run completed it.
    fn finish_input(
        &self,
        input: &Input,
        graph: &Graph,
        report: &RunReport,
        place: Place<'_>,
        (input_sha256, input_bytes): (String, u64),
    ) -> InputReport {
        let Place {
            rel,
            output,
            marker: marker_path,
        } = place;
        let (frames, samples) = source_and_sink_items(graph, report);
        let with_counts = |mut r: InputReport| {
            r.frames = frames;
            r.samples = samples;
            r
        };
        if let Some((status, reason)) = self.unfinished(report, output) {
            return with_counts(InputReport::new(input, rel, status, Some(reason)));
        }
        let lost = report.lost_data().then(|| {
            format!(
                "{} skipped, {} dropped",
                report.skipped_total(),
                report.dropped_total()
            )
        });
        let items = report.written.iter().map(|w| w.items).sum();
        let m = DoneMarker {
            version: MARKER_VERSION,
            input: input.name.clone(),
            input_sha256,
            input_bytes,
            graph_sha256: self.fingerprint.clone(),
            output: rel.clone(),
            items,
            lost: lost.clone(),
        };
        if let Err(e) = marker::write(marker_path, &m) {
            return with_counts(InputReport::new(
                input,
                rel,
                InputStatus::Failed,
                Some(e.to_string()),
            ));
        }
        let mut r = with_counts(InputReport::new(input, rel, InputStatus::Done, None));
        r.items = items;
        r.lost = lost;
        r
    }
}

/// Items out of the source nodes and into the sink nodes.
fn source_and_sink_items(graph: &Graph, report: &RunReport) -> (u64, u64) {
    let mut frames = 0;
    let mut samples = 0;
    for (node, metrics) in graph.nodes.iter().zip(&report.nodes) {
        if node.op.inputs.is_empty() {
            frames += metrics.items_out;
        }
        if node.op.outputs.is_empty() {
            samples += metrics.items_in;
        }
    }
    (frames, samples)
}
