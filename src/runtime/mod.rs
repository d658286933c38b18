//! Runs a checked graph: one named thread per node, bounded edges between them, end of
//! stream flowing from sources to sinks, and outputs committed only when the run completes.

pub mod metrics;

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use crossbeam_channel::Select;

pub use metrics::{EdgeMetrics, NodeFailure, NodeMetrics, RunReport, RunWarning};

use crate::graph::Graph;
use crate::operator::{BoxError, Built, NodeContext, Outcome, Produced};
use crate::transport::{self, EdgeReceiver, Emitter, NodeCounters, SendError};

/// A run that could not start.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("node `{node}` ({op}): cannot build: {source}")]
    Build {
        node: String,
        op: String,
        source: BoxError,
    },
    #[error("node `{node}` ({op}): cannot start: {source}")]
    Start {
        node: String,
        op: String,
        source: BoxError,
    },
    #[error("cannot spawn the thread of node `{node}`: {source}")]
    Spawn {
        node: String,
        source: std::io::Error,
    },
}

/// Counters of a run in progress, for a progress display.
#[derive(Debug, Clone, Copy)]
pub struct Progress {
    pub elapsed: Duration,
    /// Items emitted by source nodes.
    pub produced: u64,
    /// What the sources expect to emit in all, where they know.
    pub expected: Option<u64>,
    /// Items taken in by sink nodes (nodes without outputs).
    pub consumed: u64,
}

/// A progress callback, called from the runtime's progress thread.
pub type ProgressCallback = Box<dyn FnMut(&Progress) + Send>;

pub struct RunOptions {
    /// Set (by Ctrl-C) to stop the sources; what is in flight drains and is flushed.
    pub interrupt: Arc<AtomicBool>,
    /// Called about every `progress_interval` while the run goes on.
    pub on_progress: Option<ProgressCallback>,
    pub progress_interval: Duration,
}

impl Default for RunOptions {
    fn default() -> Self {
        RunOptions {
            interrupt: Arc::new(AtomicBool::new(false)),
            on_progress: None,
            progress_interval: Duration::from_millis(200),
        }
    }
}

/// Flags every node thread shares.
struct Shared {
    interrupt: Arc<AtomicBool>,
    /// Set when a node fails: every node stops as soon as it can.
    failed: Arc<AtomicBool>,
    /// Set when a source stopped early because of an interrupt.
    cut_short: AtomicBool,
    failures: Mutex<Vec<NodeFailure>>,
}

impl Shared {
    fn fail(&self, node: &str, op: &str, error: &BoxError) {
        let mut failures = self.failures.lock().unwrap_or_else(|e| e.into_inner());
        failures.push(NodeFailure {
            node: node.to_owned(),
            op: op.to_owned(),
            message: error_chain(error.as_ref()),
        });
        self.failed.store(true, Ordering::SeqCst);
    }
}

/// `error: cause: cause`, the whole chain on one line.
pub fn error_chain(error: &(dyn std::error::Error + 'static)) -> String {
    let mut text = error.to_string();
    let mut source = error.source();
    while let Some(cause) = source {
        let cause_text = cause.to_string();
        if !text.contains(&cause_text) {
            text.push_str(": ");
            text.push_str(&cause_text);
        }
        source = cause.source();
    }
    text
}

struct NodeRun {
    built: Built,
    emitter: Emitter,
    inputs: Vec<(usize, EdgeReceiver)>,
    counters: Arc<NodeCounters>,
}

/// What a node thread hands back: the operator (to finish), and its timing.
struct NodeDone {
    built: Option<Built>,
    busy: Duration,
    blocked: Duration,
}

/// Builds every node, starts them all, runs the graph to its end and commits or removes
/// outputs according to how it ended.
pub fn run(graph: &Graph, mut options: RunOptions) -> Result<RunReport, RunError> {
    let started = Instant::now();
    let shared = Arc::new(Shared {
        interrupt: options.interrupt.clone(),
        failed: Arc::new(AtomicBool::new(false)),
        cut_short: AtomicBool::new(false),
        failures: Mutex::new(Vec::new()),
    });

    let description = Arc::new(graph.describe());
    let mut built = Vec::with_capacity(graph.nodes.len());
    for (index, node) in graph.nodes.iter().enumerate() {
        let ctx = NodeContext {
            graph: description.clone(),
            connected_inputs: graph.connected_inputs(index),
            node: node.name.clone(),
            graph_dir: graph.dir(),
            seed: graph.seed,
        };
        let b = node
            .op
            .build(node.params.clone(), &ctx)
            .map_err(|source| RunError::Build {
                node: node.name.clone(),
                op: node.op.name.to_owned(),
                source,
            })?;
        built.push(b);
    }
    for (node, b) in graph.nodes.iter().zip(built.iter_mut()) {
        let result = match b {
            Built::Source(s) => s.start(),
            Built::Operator(o) => o.start(),
        };
        result.map_err(|source| RunError::Start {
            node: node.name.clone(),
            op: node.op.name.to_owned(),
            source,
        })?;
    }
    let expected = built
        .iter()
        .map(|b| match b {
            Built::Source(s) => s.expected_items(),
            Built::Operator(_) => Some(0),
        })
        .sum::<Option<u64>>();

    // Wire the edges: senders grouped by producer port, receivers by consumer.
    let mut senders: Vec<Vec<Vec<transport::EdgeSender>>> = graph
        .nodes
        .iter()
        .map(|n| n.op.outputs.iter().map(|_| Vec::new()).collect())
        .collect();
    let mut receivers: Vec<Vec<(usize, EdgeReceiver)>> =
        graph.nodes.iter().map(|_| Vec::new()).collect();
    let mut edge_labels: Vec<Vec<String>> = graph.nodes.iter().map(|_| Vec::new()).collect();
    for edge in &graph.edges {
        let (tx, rx) = transport::edge(edge.policy, edge.capacity, &graph.nodes[edge.to_node].name);
        senders[edge.from_node][edge.from_port].push(tx);
        receivers[edge.to_node].push((edge.to_port, rx));
        let from = &graph.nodes[edge.from_node];
        edge_labels[edge.to_node].push(format!(
            "{}.{}",
            from.name, from.op.outputs[edge.from_port].name
        ));
    }
    let counters: Vec<Arc<NodeCounters>> = graph
        .nodes
        .iter()
        .map(|_| Arc::new(NodeCounters::default()))
        .collect();
    let input_counters: Vec<Vec<(usize, Arc<transport::EdgeCounters>)>> = receivers
        .iter()
        .map(|rs| {
            rs.iter()
                .map(|(port, r)| (*port, r.counters.clone()))
                .collect()
        })
        .collect();

    let mut runs: Vec<NodeRun> = Vec::new();
    for (((b, ports), inputs), c) in built.into_iter().zip(senders).zip(receivers).zip(&counters) {
        let emitter = Emitter::new(ports, shared.failed.clone(), c.clone());
        runs.push(NodeRun {
            built: b,
            emitter,
            inputs,
            counters: c.clone(),
        });
    }

    let done = Arc::new(AtomicBool::new(false));
    let monitor = options.on_progress.take().map(|mut on_progress| {
        let counters = counters.clone();
        let is_source: Vec<bool> = graph.nodes.iter().map(|n| n.op.inputs.is_empty()).collect();
        let is_sink: Vec<bool> = graph
            .nodes
            .iter()
            .map(|n| n.op.outputs.is_empty())
            .collect();
        let done = done.clone();
        let interval = options.progress_interval;
        thread::Builder::new()
            .name("progress".into())
            .spawn(move || {
                let snapshot = || Progress {
                    elapsed: started.elapsed(),
                    produced: counters
                        .iter()
                        .zip(&is_source)
                        .filter(|(_, s)| **s)
                        .map(|(c, _)| c.items_out.load(Ordering::Relaxed))
                        .sum(),
                    expected,
                    consumed: counters
                        .iter()
                        .zip(&is_sink)
                        .filter(|(_, s)| **s)
                        .map(|(c, _)| c.items_in.load(Ordering::Relaxed))
                        .sum(),
                };
                while !done.load(Ordering::Relaxed) {
                    on_progress(&snapshot());
                    thread::sleep(interval);
                }
                on_progress(&snapshot());
            })
    });

    let mut handles = Vec::new();
    for (node, run) in graph.nodes.iter().zip(runs) {
        let shared = shared.clone();
        let name = node.name.clone();
        let op = node.op.name;
        let handle = thread::Builder::new()
            .name(format!("node:{name}"))
            .spawn(move || run_node(&name, op, run, &shared))
            .map_err(|source| RunError::Spawn {
                node: node.name.clone(),
                source,
            })?;
        handles.push(handle);
    }
    let mut results: Vec<NodeDone> = handles
        .into_iter()
        .map(|h| {
            h.join().unwrap_or(NodeDone {
                built: None,
                busy: Duration::ZERO,
                blocked: Duration::ZERO,
            })
        })
        .collect();
    done.store(true, Ordering::Relaxed);
    if let Some(Ok(m)) = monitor {
        let _ = m.join();
    }

    let mut outcome = if shared.failed.load(Ordering::SeqCst) {
        Outcome::Failed
    } else if shared.cut_short.load(Ordering::SeqCst) {
        Outcome::Interrupted
    } else {
        Outcome::Complete
    };
    let mut written = Vec::new();
    for &i in &graph.order {
        let node = &graph.nodes[i];
        let finished = match results[i].built.as_mut() {
            Some(Built::Source(s)) => s.finish(outcome),
            Some(Built::Operator(o)) => o.finish(outcome),
            None => Ok(Vec::new()),
        };
        match finished {
            Ok(w) => written.extend(w),
            Err(e) => {
                shared.fail(&node.name, node.op.name, &e);
                // Outputs not yet committed must not be committed after one failed to be.
                outcome = Outcome::Failed;
            }
        }
    }

    let mut failures =
        std::mem::take(&mut *shared.failures.lock().unwrap_or_else(|e| e.into_inner()));
    let failure = (!failures.is_empty()).then(|| failures.remove(0));
    let nodes = graph
        .nodes
        .iter()
        .enumerate()
        .map(|(i, node)| {
            let c = &counters[i];
            let skipped = c.skipped.lock().unwrap_or_else(|e| e.into_inner()).clone();
            let filtered = c.filtered.lock().unwrap_or_else(|e| e.into_inner()).clone();
            let timings_secs = c
                .timings
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .iter()
                .map(|(k, v)| (k.clone(), v.as_secs_f64()))
                .collect();
            let inputs = input_counters[i]
                .iter()
                .zip(&edge_labels[i])
                .map(|((port, ec), from)| {
                    let edge = graph
                        .edges
                        .iter()
                        .find(|e| e.to_node == i && e.to_port == *port);
                    EdgeMetrics {
                        port: node.op.inputs[*port].name.to_owned(),
                        from: from.clone(),
                        policy: edge.map_or(transport::EdgePolicy::Block, |e| e.policy),
                        capacity: edge.map_or(0, |e| e.capacity),
                        delivered: ec.delivered.load(Ordering::Relaxed),
                        dropped: ec.dropped.load(Ordering::Relaxed),
                    }
                })
                .collect();
            NodeMetrics {
                node: node.name.clone(),
                op: node.op.name.to_owned(),
                items_in: c.items_in.load(Ordering::Relaxed),
                items_in_shared_memory: c.items_in_shared_memory.load(Ordering::Relaxed),
                items_out: c.items_out.load(Ordering::Relaxed),
                busy_secs: results[i].busy.as_secs_f64(),
                blocked_secs: results[i].blocked.as_secs_f64(),
                skipped,
                filtered,
                timings_secs,
                inputs,
            }
        })
        .collect();
    let mut report = RunReport {
        graph: graph.name.clone(),
        mode: graph.mode,
        outcome,
        elapsed_secs: started.elapsed().as_secs_f64(),
        nodes,
        written,
        failure,
        other_failures: failures,
        warnings: Vec::new(),
    };
    if report.outcome == Outcome::Complete {
        report.warnings = report.warnings();
    }
    Ok(report)
}

/// The body of one node's thread.
fn run_node(name: &str, op: &str, mut run: NodeRun, shared: &Shared) -> NodeDone {
    let mut busy = Duration::ZERO;
    let mut blocked = Duration::ZERO;
    let result = catch_unwind(AssertUnwindSafe(|| match &mut run.built {
        Built::Source(source) => loop {
            if shared.failed.load(Ordering::Relaxed) {
                return Ok(());
            }
            if shared.interrupt.load(Ordering::Relaxed) {
                shared.cut_short.store(true, Ordering::SeqCst);
                return Ok(());
            }
            let t = Instant::now();
            let produced = source.produce(&mut run.emitter);
            busy += t.elapsed();
            blocked += run.emitter.take_blocked();
            if produced? == Produced::Done {
                return Ok(());
            }
        },
        Built::Operator(operator) => {
            let mut select = Select::new();
            for (_, input) in &run.inputs {
                select.recv(&input.rx);
            }
            let mut open = run.inputs.len();
            let tick_every = operator.tick_interval();
            let mut next_tick = tick_every.map(|every| Instant::now() + every);
            while open > 0 {
                if let (Some(every), Some(due)) = (tick_every, next_tick)
                    && Instant::now() >= due
                {
                    let t = Instant::now();
                    let ticked = operator.tick(&mut run.emitter);
                    busy += t.elapsed();
                    blocked += run.emitter.take_blocked();
                    ticked?;
                    // Fixed rate without catch-up bursts after a long `process`.
                    next_tick = Some((due + every).max(Instant::now()));
                }
                let ready = match next_tick {
                    Some(due) => match select.select_deadline(due) {
                        Ok(ready) => ready,
                        Err(_) => continue,
                    },
                    None => select.select(),
                };
                let index = ready.index();
                let (port, input) = &run.inputs[index];
                match ready.recv(&input.rx) {
                    Ok(frame) => {
                        run.counters.items_in.fetch_add(1, Ordering::Relaxed);
                        if frame
                            .payload_bytes()
                            .is_some_and(|b| transport::shm::is_received_sample(b.as_ptr()))
                        {
                            run.counters
                                .items_in_shared_memory
                                .fetch_add(1, Ordering::Relaxed);
                        }
                        let t = Instant::now();
                        let processed = operator.process(*port, frame, &mut run.emitter);
                        busy += t.elapsed();
                        blocked += run.emitter.take_blocked();
                        processed?;
                    }
                    Err(_) => {
                        select.remove(index);
                        open -= 1;
                        if shared.failed.load(Ordering::Relaxed) {
                            continue;
                        }
                        let t = Instant::now();
                        let ended = operator.input_ended(*port, &mut run.emitter);
                        busy += t.elapsed();
                        blocked += run.emitter.take_blocked();
                        ended?;
                    }
                }
            }
            if shared.failed.load(Ordering::Relaxed) {
                return Ok(());
            }
            let t = Instant::now();
            let flushed = operator.flush(&mut run.emitter);
            busy += t.elapsed();
            blocked += run.emitter.take_blocked();
            flushed
        }
    }));
    let error: Option<BoxError> = match result {
        Ok(Ok(())) => None,
        Ok(Err(e)) if matches!(e.downcast_ref::<SendError>(), Some(SendError::Stopping)) => None,
        Ok(Err(e)) => Some(e),
        Err(panic) => {
            let what = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| (*s).to_owned()))
                .unwrap_or_else(|| "unknown panic".to_owned());
            Some(format!("panicked: {what}").into())
        }
    };
    if let Some(e) = &error {
        shared.fail(name, op, e);
    }
    // Dropping the emitter and receivers here ends this node's edges for its neighbours.
    let NodeRun { built, .. } = run;
    NodeDone {
        built: Some(built),
        busy: busy.saturating_sub(blocked),
        blocked,
    }
}
