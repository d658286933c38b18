//! Runs a checked graph: one named thread per node, bounded edges between them, end of
//! stream flowing from sources to sinks, and outputs committed only when the run completes.

pub mod metrics;
pub mod parallel;
pub mod process;

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use crossbeam_channel::Select;

pub use metrics::{EdgeMetrics, NodeFailure, NodeMetrics, RunReport, RunWarning};

use crate::frame::Frame;
use crate::graph::Graph;
use crate::operator::{BoxError, Built, Mode, NodeContext, Outcome, Produced, Running};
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
    #[error(transparent)]
    UnknownProcess(#[from] process::UnknownProcess),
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
    /// Stamp every frame at every node (`NodeMetrics::stamps`), for following live frames
    /// stage by stage; off by default, since the stamps grow with the run.
    pub stamp_frames: bool,
    /// Called once every node is built and started, before any frame moves (`dmdflow up`
    /// hears from it that the process is healthy).
    pub on_started: Option<Box<dyn FnOnce() + Send>>,
}

impl Default for RunOptions {
    fn default() -> Self {
        RunOptions {
            interrupt: Arc::new(AtomicBool::new(false)),
            on_progress: None,
            progress_interval: Duration::from_millis(200),
            stamp_frames: false,
            on_started: None,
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
    /// An interrupt ends the streams like their own end (`[graph] on_interrupt = "end"`).
    interrupt_ends: bool,
    failures: Mutex<Vec<NodeFailure>>,
}

impl Shared {
    fn fail(&self, node: &str, op: &str, error: BoxError) {
        let failure = NodeFailure::new(node, op, error);
        let mut failures = self.failures.lock().unwrap_or_else(|e| e.into_inner());
        failures.push(failure);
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
    node: Running,
    /// Workers of a per-frame node (1: on the node's own thread).
    workers: usize,
    emitter: Emitter,
    inputs: Vec<(usize, EdgeReceiver)>,
    counters: Arc<NodeCounters>,
}

/// What a node thread hands back: the operator (to finish), and its timing.
struct NodeDone {
    /// None once finished, or when its thread died.
    node: Option<Running>,
    /// Workers the node ran on (1 for all but per-frame nodes).
    workers: usize,
    busy: Duration,
    blocked: Duration,
}

/// Builds every node, starts them all, runs the graph to its end and commits or removes
/// outputs according to how it ended. Every node runs here, whatever the placement.
pub fn run(graph: &Graph, options: RunOptions) -> Result<RunReport, RunError> {
    let planned = Planned::of(graph);
    run_with(graph, planned, options)
}

/// Runs only the nodes `graph` places in `process`; its edges from and to the other
/// processes go through shared memory (`process`). The nodes see the whole graph's
/// description, as in one process, so they behave the same.
pub fn run_process(
    graph: &Graph,
    process: &str,
    options: RunOptions,
) -> Result<RunReport, RunError> {
    let part = process::subgraph(graph, process)?;
    process::set_interrupt(options.interrupt.clone());
    run_with(&part, Planned::of(graph), options)
}

/// What every node is told of the whole graph (of all its processes), made once a run.
struct Planned {
    description: Arc<serde_json::Value>,
    wiring: Arc<crate::operator::wiring::Wiring>,
}

impl Planned {
    fn of(graph: &Graph) -> Planned {
        Planned {
            description: Arc::new(graph.describe()),
            wiring: Arc::new(graph.wiring()),
        }
    }
}

fn run_with(
    graph: &Graph,
    planned: Planned,
    mut options: RunOptions,
) -> Result<RunReport, RunError> {
    let started = Instant::now();
    let shared = Arc::new(Shared {
        interrupt: options.interrupt.clone(),
        failed: Arc::new(AtomicBool::new(false)),
        cut_short: AtomicBool::new(false),
        interrupt_ends: graph.interrupt_ends,
        failures: Mutex::new(Vec::new()),
    });
    let nodes = build_nodes(graph, &planned)?;
    if let Some(on_started) = options.on_started.take() {
        on_started();
    }
    let expected = nodes
        .iter()
        .map(|n| match n {
            Running::Source(s) => s.expected_items(),
            Running::Operator(_) | Running::PerFrame(_) => Some(0),
        })
        .sum::<Option<u64>>();
    let (wiring, senders, receivers) = Wiring::of(graph);
    let workers: Vec<usize> = (0..graph.nodes.len())
        .map(|i| node_workers(graph, i))
        .collect();
    let mut runs = node_runs(
        nodes,
        &workers,
        senders,
        receivers,
        &wiring.counters,
        &shared,
    );

    if options.stamp_frames {
        runs.iter_mut().for_each(|r| r.emitter.stamp_frames());
    }
    let done = Arc::new(AtomicBool::new(false));
    let monitor = options.on_progress.take().map(|on_progress| {
        let watch = ProgressWatch {
            started,
            expected,
            counters: wiring.counters.clone(),
            is_source: graph.nodes.iter().map(|n| n.op.inputs.is_empty()).collect(),
            is_sink: graph
                .nodes
                .iter()
                .map(|n| n.op.outputs.is_empty())
                .collect(),
        };
        watch.spawn(on_progress, options.progress_interval, done.clone())
    });
    let mut results = run_nodes(graph, runs, &shared)?;
    done.store(true, Ordering::Relaxed);
    if let Some(Ok(m)) = monitor {
        let _ = m.join();
    }

    let outcome = if shared.failed.load(Ordering::SeqCst) {
        Outcome::Failed
    } else if shared.cut_short.load(Ordering::SeqCst) {
        Outcome::Interrupted
    } else {
        Outcome::Complete
    };
    let (outcome, written) = finish_nodes(graph, &mut results, outcome, &shared);

    let mut failures =
        std::mem::take(&mut *shared.failures.lock().unwrap_or_else(|e| e.into_inner()));
    let failure = (!failures.is_empty()).then(|| failures.remove(0));
    let mut report = RunReport {
        graph: graph.name.clone(),
        mode: graph.mode,
        outcome,
        elapsed_secs: started.elapsed().as_secs_f64(),
        nodes: node_metrics(graph, &wiring, &results),
        written,
        failure,
        other_failures: failures,
        warnings: Vec::new(),
    };
    // Only a complete run is judged for writing nothing or filtering most of its input: a
    // failed or interrupted one already says why it stopped.
    if report.outcome == Outcome::Complete {
        report.warnings = report.warnings();
    }
    Ok(report)
}

/// Builds every node from its declaration, then starts them all in graph order (files opened,
/// models loaded: each unstarted node hands back its running one) before any runs. A start
/// that fails drops the nodes started before it, which removes their `.partial` outputs and
/// touches nothing already committed.
fn build_nodes(graph: &Graph, planned: &Planned) -> Result<Vec<Running>, RunError> {
    let mut built = Vec::with_capacity(graph.nodes.len());
    for (index, node) in graph.nodes.iter().enumerate() {
        let ctx = NodeContext {
            graph: planned.description.clone(),
            wiring: planned.wiring.clone(),
            connected_inputs: graph.connected_inputs(index),
            node: node.name.clone(),
            graph_dir: graph.dir(),
            seed: graph.seed,
            mode: graph.mode,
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
    // Consumers start before their producers (the reverse of the topological order), so a
    // source opens its device or service last: a camera (or a robot waiting for the engine
    // to subscribe) sends its first frame only once everything downstream is ready for it,
    // including the other processes a proxy waits for, instead of into a graph still
    // loading its model.
    let mut built: Vec<Option<Built>> = built.into_iter().map(Some).collect();
    let mut started: Vec<Option<Running>> = (0..built.len()).map(|_| None).collect();
    let start_order = graph
        .order
        .iter()
        .rev()
        .copied()
        .chain(0..graph.nodes.len())
        .collect::<Vec<_>>();
    for index in start_order {
        let Some(b) = built[index].take() else {
            continue;
        };
        let node = &graph.nodes[index];
        let running = b.start().map_err(|source| RunError::Start {
            node: node.name.clone(),
            op: node.op.name.to_owned(),
            source,
        })?;
        started[index] = Some(running);
    }
    Ok(started.into_iter().flatten().collect())
}

/// Senders of each node, grouped by output port.
type NodeSenders = Vec<Vec<transport::EdgeSender>>;
/// Receivers of each node, with the input port each feeds.
type NodeReceivers = Vec<(usize, EdgeReceiver)>;

/// What the report reads of a run's edges and nodes afterwards.
struct Wiring {
    /// Per consumer, per input edge: `producer.port`.
    edge_labels: Vec<Vec<String>>,
    counters: Vec<Arc<NodeCounters>>,
    input_counters: Vec<Vec<(usize, Arc<transport::EdgeCounters>)>>,
}

impl Wiring {
    /// Makes every edge: its sender goes to the producer's port, its receiver to the consumer.
    fn of(graph: &Graph) -> (Wiring, Vec<NodeSenders>, Vec<NodeReceivers>) {
        let mut senders: Vec<NodeSenders> = graph
            .nodes
            .iter()
            .map(|n| n.op.outputs.iter().map(|_| Vec::new()).collect())
            .collect();
        let mut receivers: Vec<NodeReceivers> = graph.nodes.iter().map(|_| Vec::new()).collect();
        let mut edge_labels: Vec<Vec<String>> = graph.nodes.iter().map(|_| Vec::new()).collect();
        for edge in &graph.edges {
            let (tx, rx) =
                transport::edge(edge.policy, edge.capacity, &graph.nodes[edge.to_node].name);
            senders[edge.from_node][edge.from_port].push(tx);
            receivers[edge.to_node].push((edge.to_port, rx));
            let from = &graph.nodes[edge.from_node];
            edge_labels[edge.to_node].push(format!(
                "{}.{}",
                from.name, from.op.outputs[edge.from_port].name
            ));
        }
        let counters = graph
            .nodes
            .iter()
            .map(|_| Arc::new(NodeCounters::default()))
            .collect();
        let input_counters = receivers
            .iter()
            .map(|rs| {
                rs.iter()
                    .map(|(port, r)| (*port, r.counters.clone()))
                    .collect()
            })
            .collect();
        let wiring = Wiring {
            edge_labels,
            counters,
            input_counters,
        };
        (wiring, senders, receivers)
    }
}

/// Hands each started node its emitter and inputs.
fn node_runs(
    started: Vec<Running>,
    workers: &[usize],
    senders: Vec<NodeSenders>,
    receivers: Vec<NodeReceivers>,
    counters: &[Arc<NodeCounters>],
    shared: &Shared,
) -> Vec<NodeRun> {
    started
        .into_iter()
        .zip(senders)
        .zip(receivers)
        .zip(counters)
        .zip(workers)
        .map(|((((node, ports), inputs), c), w)| NodeRun {
            node,
            workers: *w,
            emitter: Emitter::new(ports, shared.failed.clone(), c.clone())
                .interrupted_by(shared.interrupt.clone()),
            inputs,
            counters: c.clone(),
        })
        .collect()
}

/// What the progress thread reads.
struct ProgressWatch {
    started: Instant,
    expected: Option<u64>,
    counters: Vec<Arc<NodeCounters>>,
    is_source: Vec<bool>,
    is_sink: Vec<bool>,
}

impl ProgressWatch {
    fn snapshot(&self) -> Progress {
        let sum = |select: &[bool], read: fn(&NodeCounters) -> u64| {
            self.counters
                .iter()
                .zip(select)
                .filter(|(_, s)| **s)
                .map(|(c, _)| read(c))
                .sum()
        };
        Progress {
            elapsed: self.started.elapsed(),
            produced: sum(&self.is_source, |c| c.items_out.load(Ordering::Relaxed)),
            expected: self.expected,
            consumed: sum(&self.is_sink, |c| c.items_in.load(Ordering::Relaxed)),
        }
    }

    /// Calls `on_progress` every `interval` until `done`, and once more at the end.
    fn spawn(
        self,
        mut on_progress: ProgressCallback,
        interval: Duration,
        done: Arc<AtomicBool>,
    ) -> std::io::Result<thread::JoinHandle<()>> {
        thread::Builder::new()
            .name("progress".into())
            .spawn(move || {
                while !done.load(Ordering::Relaxed) {
                    on_progress(&self.snapshot());
                    thread::sleep(interval);
                }
                on_progress(&self.snapshot());
            })
    }
}

/// One named thread per node; waits for them all.
fn run_nodes(
    graph: &Graph,
    runs: Vec<NodeRun>,
    shared: &Arc<Shared>,
) -> Result<Vec<NodeDone>, RunError> {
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
    Ok(handles
        .into_iter()
        .map(|h| {
            h.join().unwrap_or(NodeDone {
                node: None,
                workers: 1,
                busy: Duration::ZERO,
                blocked: Duration::ZERO,
            })
        })
        .collect())
}

/// Finishes every node in graph order with the run's outcome: outputs committed, kept or
/// removed. A node that fails to finish turns the outcome to failed for the nodes after it.
fn finish_nodes(
    graph: &Graph,
    results: &mut [NodeDone],
    mut outcome: Outcome,
    shared: &Shared,
) -> (Outcome, Vec<crate::operator::Written>) {
    let mut written = Vec::new();
    for &i in &graph.order {
        let node = &graph.nodes[i];
        let finished = match results[i].node.take() {
            Some(running) => running.finish(outcome),
            None => Ok(Vec::new()),
        };
        match finished {
            Ok(w) => written.extend(w),
            Err(e) => {
                shared.fail(&node.name, node.op.name, e);
                // Outputs not yet committed must not be committed after one failed to be.
                outcome = Outcome::Failed;
            }
        }
    }
    (outcome, written)
}

/// How many workers run node `index` if it is per-frame: its own `workers`, else the graph's,
/// else the mode's default: offline the machine's cores (bounded); online one, since live
/// frames come one at a time and a hop to a worker would only add latency. 0 is the cores.
pub fn node_workers(graph: &Graph, index: usize) -> usize {
    let set = graph.nodes[index].workers.or(graph.workers);
    match (set, graph.mode) {
        (Some(0), _) | (None, Mode::Offline) => parallel::default_workers(),
        (Some(n), _) => n,
        (None, Mode::Online) => 1,
    }
}

/// Every node's counters and timings, and its input edges', for the report.
fn node_metrics(graph: &Graph, wiring: &Wiring, results: &[NodeDone]) -> Vec<NodeMetrics> {
    graph
        .nodes
        .iter()
        .enumerate()
        .map(|(i, node)| {
            let c = &wiring.counters[i];
            let skipped = c.skipped.lock().unwrap_or_else(|e| e.into_inner()).clone();
            let filtered = c.filtered.lock().unwrap_or_else(|e| e.into_inner()).clone();
            let timings_secs = c
                .timings
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .iter()
                .map(|(k, v)| (k.clone(), v.as_secs_f64()))
                .collect();
            let inputs = wiring.input_counters[i]
                .iter()
                .zip(&wiring.edge_labels[i])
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
                workers: results[i].workers,
                busy_secs: results[i].busy.as_secs_f64(),
                blocked_secs: results[i].blocked.as_secs_f64(),
                skipped,
                filtered,
                timings_secs,
                inputs,
                stamps: std::mem::take(&mut *c.stamps.lock().unwrap_or_else(|e| e.into_inner())),
            }
        })
        .collect()
}

/// The body of one node's thread.
fn run_node(name: &str, op: &str, mut run: NodeRun, shared: &Shared) -> NodeDone {
    let mut time = Timing::default();
    let workers = match &run.node {
        Running::PerFrame(_) => run.workers.max(1),
        _ => 1,
    };
    let result = catch_unwind(AssertUnwindSafe(|| match &mut run.node {
        Running::Source(source) => {
            source_loop(source.as_mut(), &mut run.emitter, shared, &mut time)
        }
        Running::PerFrame(node) if workers > 1 => parallel::per_frame_loop(
            name,
            node,
            workers,
            parallel::NodeIo {
                emitter: &mut run.emitter,
                inputs: &run.inputs,
                counters: &run.counters,
            },
            shared,
            &mut time,
        ),
        Running::PerFrame(node) => operator_loop(
            node,
            &mut run.emitter,
            &run.inputs,
            &run.counters,
            shared,
            &mut time,
        ),
        Running::Operator(operator) => operator_loop(
            operator.as_mut(),
            &mut run.emitter,
            &run.inputs,
            &run.counters,
            shared,
            &mut time,
        ),
    }));
    let error: Option<BoxError> = match result {
        Ok(Ok(())) => None,
        Ok(Err(e)) if matches!(e.downcast_ref::<SendError>(), Some(SendError::Stopping)) => None,
        Ok(Err(e)) => Some(e),
        Err(panic) => Some(panic_message(panic.as_ref()).into()),
    };
    if let Some(e) = error {
        shared.fail(name, op, e);
    }
    // Dropping the emitter and receivers here ends this node's edges for its neighbours.
    let NodeRun { node, .. } = run;
    NodeDone {
        node: Some(node),
        workers,
        busy: time.busy.saturating_sub(time.blocked),
        blocked: time.blocked,
    }
}

/// `panicked: what`, from a caught panic's payload.
fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    let what = panic
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| panic.downcast_ref::<&str>().map(|s| (*s).to_owned()))
        .unwrap_or_else(|| "unknown panic".to_owned());
    format!("panicked: {what}")
}

/// Counts an item a node took in, and whether it lies in received shared memory.
fn count_input(counters: &NodeCounters, frame: &Frame) {
    counters.items_in.fetch_add(1, Ordering::Relaxed);
    if frame
        .payload_bytes()
        .is_some_and(|b| transport::shm::is_received_sample(b.as_ptr()))
    {
        counters
            .items_in_shared_memory
            .fetch_add(1, Ordering::Relaxed);
    }
}

/// Where a node's time went: working (busy) and, within it, waiting on full edges.
#[derive(Default)]
struct Timing {
    busy: Duration,
    blocked: Duration,
}

impl Timing {
    /// Runs one step of the operator, counting its time.
    fn step<T>(&mut self, emitter: &mut Emitter, f: impl FnOnce(&mut Emitter) -> T) -> T {
        let t = Instant::now();
        let result = f(emitter);
        self.busy += t.elapsed();
        self.blocked += emitter.take_blocked();
        result
    }
}

/// A source produces until it is done, the run is interrupted or a node failed.
fn source_loop(
    source: &mut dyn crate::operator::Source,
    emitter: &mut Emitter,
    shared: &Shared,
    time: &mut Timing,
) -> Result<(), BoxError> {
    loop {
        if shared.failed.load(Ordering::Relaxed) {
            return Ok(());
        }
        if shared.interrupt.load(Ordering::Relaxed) {
            if !shared.interrupt_ends {
                shared.cut_short.store(true, Ordering::SeqCst);
            }
            return Ok(());
        }
        if time.step(emitter, |out| source.produce(out))? == Produced::Done {
            return Ok(());
        }
    }
}

/// An operator takes items from whichever input is ready (and ticks, if it asks to) until
/// every input ended, then flushes.
fn operator_loop(
    operator: &mut dyn crate::operator::Operator,
    emitter: &mut Emitter,
    inputs: &[(usize, EdgeReceiver)],
    counters: &NodeCounters,
    shared: &Shared,
    time: &mut Timing,
) -> Result<(), BoxError> {
    let mut select = Select::new();
    for (_, input) in inputs {
        select.recv(&input.rx);
    }
    let mut open = inputs.len();
    let tick_every = operator.tick_interval();
    let mut next_tick = tick_every.map(|every| Instant::now() + every);
    while open > 0 {
        if let (Some(every), Some(due)) = (tick_every, next_tick)
            && Instant::now() >= due
        {
            time.step(emitter, |out| operator.tick(out))?;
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
        let (port, input) = &inputs[index];
        match ready.recv(&input.rx) {
            Ok(frame) => {
                count_input(counters, &frame);
                emitter.taken_now();
                // A sink's stamp is when it finished with the item.
                let sink_origin = (emitter.is_stamping() && !emitter.has_outputs())
                    .then(|| frame.origin().clone());
                time.step(emitter, |out| operator.process(*port, frame, out))?;
                if let Some(origin) = sink_origin {
                    emitter.done_with(&origin);
                }
            }
            Err(_) => {
                select.remove(index);
                open -= 1;
                if shared.failed.load(Ordering::Relaxed) {
                    continue;
                }
                time.step(emitter, |out| operator.input_ended(*port, out))?;
            }
        }
    }
    if shared.failed.load(Ordering::Relaxed) {
        return Ok(());
    }
    time.step(emitter, |out| operator.flush(out))
}
