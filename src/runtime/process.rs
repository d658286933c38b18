//! One process of a placed graph (`dmdflow run GRAPH --process NAME`): the graph cut down to
//! the nodes placed in NAME, each edge from or to another process replaced by a proxy node
//! named after the node at the other end and with its ports (one per incoming edge, one per
//! remote consumer). A remote producer becomes a
//! source that reads the edge's iceoryx2 service (`transport::shm::edge`); a remote consumer
//! a sink that publishes on it. So edges, policies, capacities, counters and the report are
//! the runtime's own, unchanged: the consumer's input keeps its edge's `block` or
//! `drop-oldest` policy and capacity, and its pixels stay in the producer's sample.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::frame::Frame;
use crate::graph::{EdgeDecl, Graph, NodeDecl, Process};
use crate::operator::{
    BoxError, Built, NodeContext, OpSpec, Operator, OperatorKind, Produced, Running, Source,
};
use crate::transport::shm::edge::{Delivery, EdgeSample, EdgeService, encode_frame};
use crate::transport::shm::peer_watch::PeerWatch;
use crate::transport::shm::{PublisherState, ShmPublisher, ShmSubscriber};
use crate::transport::{EdgePolicy, Emitter, SendError};

/// How often a `block` edge without a subscriber looks whether one came (a consumer process
/// starting or restarting).
const PEER_CHECK: Duration = Duration::from_millis(50);
/// How long a source proxy waits for its producers' wake-ups (on all of its edges at once)
/// before it looks again on its own (whether its peers live, whether the run stops); a frame
/// wakes it at once.
const WAIT: Duration = Duration::from_millis(10);

/// A process the graph does not place any node in.
#[derive(Debug, thiserror::Error)]
#[error("graph `{graph}` has no process `{process}`; its processes: {known}")]
pub struct UnknownProcess {
    pub graph: String,
    pub process: String,
    pub known: String,
}

/// Set while this process's run is being interrupted: a proxy waiting for a peer gives up.
/// One per process, because a process runs one graph process at a time.
fn interrupt() -> &'static Mutex<Option<Arc<AtomicBool>>> {
    static INTERRUPT: OnceLock<Mutex<Option<Arc<AtomicBool>>>> = OnceLock::new();
    INTERRUPT.get_or_init(|| Mutex::new(None))
}

/// Hands the proxies the run's interrupt flag.
pub(super) fn set_interrupt(flag: Arc<AtomicBool>) {
    *interrupt().lock().unwrap_or_else(|e| e.into_inner()) = Some(flag);
}

fn interrupted() -> bool {
    interrupt()
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .as_ref()
        .is_some_and(|f| f.load(Ordering::Relaxed))
}

/// The edge `edge` of `graph` as both processes open it.
pub fn edge_service(graph: &Graph, edge: &EdgeDecl, fingerprint: &str) -> EdgeService {
    EdgeService {
        graph: graph.name.clone(),
        edge: graph.edge_label(edge),
        fingerprint: fingerprint.to_owned(),
        policy: edge.policy,
        capacity: edge.capacity,
    }
}

/// The index of process `process` in `graph`.
pub fn find_process(graph: &Graph, process: &str) -> Result<usize, UnknownProcess> {
    graph
        .processes
        .iter()
        .position(|p| p.name == process)
        .ok_or_else(|| UnknownProcess {
            graph: graph.name.clone(),
            process: process.to_owned(),
            known: graph
                .processes
                .iter()
                .map(|p| p.name.as_str())
                .collect::<Vec<_>>()
                .join(", "),
        })
}

/// The part of `graph` that runs in process `process`, with proxies for the other processes.
pub fn subgraph(graph: &Graph, process: &str) -> Result<Graph, UnknownProcess> {
    let here = find_process(graph, process)?;
    let fingerprint = graph.fingerprint();
    let mut index_of = vec![None; graph.nodes.len()];
    let mut nodes: Vec<NodeDecl> = Vec::new();
    for &i in &graph.processes[here].nodes {
        index_of[i] = Some(nodes.len());
        nodes.push(NodeDecl {
            process: 0,
            ..graph.nodes[i].clone()
        });
    }
    let (mut edges, sources, sinks) = split_edges(graph, here, &index_of, &fingerprint);
    // Sources first, then the process's own nodes in graph order, then the sinks.
    let mut order = Vec::new();
    for (remote, proxy_edge, edge) in sources {
        nodes.push(proxy_node(graph, remote, vec![proxy_edge], true));
        let proxy = nodes.len() - 1;
        order.push(proxy);
        edges.push(EdgeDecl {
            from_node: proxy,
            to_node: index_of[edge.to_node].unwrap_or_default(),
            ..edge
        });
    }
    order.extend(
        graph
            .order
            .iter()
            .filter(|&&i| graph.nodes[i].process == here)
            .filter_map(|&i| index_of[i]),
    );
    for (remote, proxy_edges, sink_edges) in sinks {
        nodes.push(proxy_node(graph, remote, proxy_edges, false));
        let proxy = nodes.len() - 1;
        order.push(proxy);
        for edge in sink_edges {
            edges.push(EdgeDecl {
                from_node: index_of[edge.from_node].unwrap_or_default(),
                to_node: proxy,
                ..edge
            });
        }
    }
    Ok(Graph {
        processes: vec![Process {
            name: process.to_owned(),
            nodes: (0..nodes.len()).collect(),
            supervision: graph.processes[here].supervision.clone(),
        }],
        nodes,
        edges,
        order,
        path: graph.path.clone(),
        name: graph.name.clone(),
        mode: graph.mode,
        seed: graph.seed,
        workers: graph.workers,
        interrupt_ends: graph.interrupt_ends,
        bulk: graph.bulk.clone(),
        described_as: graph.described_as.clone(),
    })
}

/// Per incoming edge: the remote producer, its proxy's edge, the edge.
type SourceProxies = Vec<(usize, ProxyEdge, EdgeDecl)>;
/// Per remote consumer: the node, its proxy's edges, the edges into it.
type SinkProxies = Vec<(usize, Vec<ProxyEdge>, Vec<EdgeDecl>)>;

/// Edges within the process (renumbered), then those that cross: a source proxy per
/// incoming edge, a sink proxy per remote consumer with the edges into it.
#[expect(
    clippy::type_complexity,
    reason = "three lists named by the caller's bindings"
)]
fn split_edges(
    graph: &Graph,
    here: usize,
    index_of: &[Option<usize>],
    fingerprint: &str,
) -> (
    Vec<EdgeDecl>,
    Vec<(usize, ProxyEdge, EdgeDecl)>,
    Vec<(usize, Vec<ProxyEdge>, Vec<EdgeDecl>)>,
) {
    // A source proxy per incoming edge (a remote port that feeds two nodes here is two
    // services, each with its edge's policy, so each proxy's port feeds one edge); a sink
    // proxy per remote consumer, with the edges into its inputs (each input is one edge).
    let mut sources: SourceProxies = Vec::new();
    let mut sinks: SinkProxies = Vec::new();
    let mut edges = Vec::new();
    for edge in &graph.edges {
        let from_here = graph.nodes[edge.from_node].process == here;
        let to_here = graph.nodes[edge.to_node].process == here;
        let proxy_edge = |port| ProxyEdge::of(&edge_service(graph, edge, fingerprint), port);
        match (from_here, to_here) {
            (true, true) => edges.push(EdgeDecl {
                from_node: index_of[edge.from_node].unwrap_or_default(),
                to_node: index_of[edge.to_node].unwrap_or_default(),
                ..edge.clone()
            }),
            (false, false) => {}
            (false, true) => {
                sources.push((edge.from_node, proxy_edge(edge.from_port), edge.clone()));
            }
            (true, false) => match sinks.iter_mut().find(|(r, _, _)| *r == edge.to_node) {
                Some((_, proxy_edges, sink_edges)) => {
                    proxy_edges.push(proxy_edge(edge.to_port));
                    sink_edges.push(edge.clone());
                }
                None => sinks.push((
                    edge.to_node,
                    vec![proxy_edge(edge.to_port)],
                    vec![edge.clone()],
                )),
            },
        }
    }
    (edges, sources, sinks)
}

/// The proxy of node `remote` (another process's), serving `proxy_edges`.
fn proxy_node(
    graph: &Graph,
    remote: usize,
    proxy_edges: Vec<ProxyEdge>,
    incoming: bool,
) -> NodeDecl {
    let node = &graph.nodes[remote];
    let config = ProxyConfig { edges: proxy_edges };
    // Plain strings and numbers: serialising them to TOML cannot fail.
    let params = toml::Value::try_from(&config).unwrap_or(toml::Value::Table(Default::default()));
    NodeDecl {
        name: node.name.clone(),
        op: proxy_spec(node.op, incoming),
        params,
        workers: None,
        process: 0,
    }
}

/// The declaration of a proxy for a node of operator `remote`: its ports, our behaviour.
/// Made once per operator and direction and kept for the process's life (a handful at most).
fn proxy_spec(remote: &'static OpSpec, incoming: bool) -> &'static OpSpec {
    type Specs = Vec<(&'static str, bool, &'static OpSpec)>;
    static SPECS: OnceLock<Mutex<Specs>> = OnceLock::new();
    let mut specs = SPECS
        .get_or_init(|| Mutex::new(Vec::new()))
        .lock()
        .unwrap_or_else(|e| e.into_inner());
    if let Some((_, _, spec)) = specs
        .iter()
        .find(|(name, dir, _)| *name == remote.name && *dir == incoming)
    {
        return spec;
    }
    let spec: &'static OpSpec = if incoming {
        Box::leak(Box::new(
            OpSpec::of::<FromProcess>().with_ports(&[], remote.outputs),
        ))
    } else {
        Box::leak(Box::new(
            OpSpec::of::<ToProcess>().with_ports(remote.inputs, &[]),
        ))
    };
    specs.push((remote.name, incoming, spec));
    spec
}

/// One edge a proxy serves, as its parameters carry it.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ProxyEdge {
    /// The proxy's port: the remote producer's output, or the remote consumer's input.
    port: usize,
    graph: String,
    edge: String,
    fingerprint: String,
    drop_oldest: bool,
    capacity: usize,
}

impl ProxyEdge {
    fn of(service: &EdgeService, port: usize) -> ProxyEdge {
        ProxyEdge {
            port,
            graph: service.graph.clone(),
            edge: service.edge.clone(),
            fingerprint: service.fingerprint.clone(),
            drop_oldest: service.policy == EdgePolicy::DropOldest,
            capacity: service.capacity,
        }
    }

    fn service(&self) -> EdgeService {
        EdgeService {
            graph: self.graph.clone(),
            edge: self.edge.clone(),
            fingerprint: self.fingerprint.clone(),
            policy: if self.drop_oldest {
                EdgePolicy::DropOldest
            } else {
                EdgePolicy::Block
            },
            capacity: self.capacity,
        }
    }
}

/// Parameters of a proxy (made by [`subgraph`], never written in a graph file).
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ProxyConfig {
    edges: Vec<ProxyEdge>,
}

/// A remote producer: frames from its edges' services.
pub struct FromProcess;

impl OperatorKind for FromProcess {
    type Config = ProxyConfig;
    const NAME: &'static str = "from-process";
    const SUMMARY: &'static str =
        "Frames of a producer in another process of the graph, read in place from shared memory.";
    const INPUTS: &'static [crate::operator::PortSpec] = &[];
    const OUTPUTS: &'static [crate::operator::PortSpec] = &[];

    fn build(config: ProxyConfig, _ctx: &NodeContext) -> Result<Built, BoxError> {
        Ok(Built::unstarted(move || {
            let edges = config
                .edges
                .into_iter()
                .map(|e| {
                    let service = e.service();
                    Ok(Incoming {
                        subscriber: ShmSubscriber::open_edge(&service)?,
                        service,
                        port: e.port,
                        ended: false,
                        next_sequence: None,
                        peer_alive: false,
                        watch: PeerWatch::new(Instant::now()),
                    })
                })
                .collect::<Result<_, BoxError>>()?;
            Ok(Running::Source(Box::new(FromProcessNode { edges })))
        }))
    }
}

/// An edge from another process, subscribed to since the proxy started.
struct Incoming {
    service: EdgeService,
    port: usize,
    subscriber: ShmSubscriber,
    ended: bool,
    /// The edge sequence the next frame should carry; a higher one means the overwriting
    /// queue dropped the frames between. None until the first frame: a consumer restarted
    /// beside a running producer starts from the frame it first sees (the frames before went
    /// to the consumer that died, which counted them).
    next_sequence: Option<u64>,
    peer_alive: bool,
    /// The edge's silence, and when its producer is next looked at.
    watch: PeerWatch,
}

struct FromProcessNode {
    edges: Vec<Incoming>,
}

impl Source for FromProcessNode {
    fn produce(&mut self, out: &mut Emitter) -> Result<Produced, BoxError> {
        let mut received = false;
        for edge in self.edges.iter_mut().filter(|e| !e.ended) {
            match edge.subscriber.receive_frame() {
                Ok(Some((_, EdgeSample::End))) => edge.ended = true,
                Ok(Some((sequence, EdgeSample::Frame(frame)))) => {
                    received = true;
                    edge.peer_alive = true;
                    edge.watch.frame(Instant::now());
                    // A lower sequence is a restarted producer counting from 0 again.
                    if let Some(next) = edge.next_sequence.filter(|&next| sequence > next) {
                        out.count_dropped(edge.port, sequence - next);
                    }
                    edge.next_sequence = Some(sequence + 1);
                    out.emit(edge.port, frame)?;
                }
                Ok(None) => {}
                Err(crate::transport::shm::ShmError::Malformed { detail, .. }) => {
                    let what = format!("edge {}: {detail}", edge.service.edge);
                    out.skip("malformed-frame", || what);
                }
                Err(e) => return Err(e.into()),
            }
        }
        if self.edges.iter().all(|e| e.ended) {
            return Ok(Produced::Done);
        }
        if received {
            return Ok(Produced::More);
        }
        let now = Instant::now();
        for edge in self.edges.iter_mut().filter(|e| !e.ended) {
            if edge.watch.look_due(now) {
                match edge.subscriber.publishers() {
                    PublisherState::Died if edge.peer_alive => {
                        edge.peer_alive = false;
                        let what = format!(
                            "edge {}: the producer's process died; waiting for it to come back",
                            edge.service.edge
                        );
                        out.skip("peer-lost", || what);
                    }
                    PublisherState::Alive => edge.peer_alive = true,
                    PublisherState::None | PublisherState::Died => {}
                }
            }
        }
        let open: Vec<&ShmSubscriber> = self
            .edges
            .iter()
            .filter(|e| !e.ended)
            .map(|e| &e.subscriber)
            .collect();
        ShmSubscriber::wait_for_any(&open, WAIT)?;
        Ok(Produced::More)
    }
}

/// A remote consumer: frames published on its edges' services.
pub struct ToProcess;

impl OperatorKind for ToProcess {
    type Config = ProxyConfig;
    const NAME: &'static str = "to-process";
    const SUMMARY: &'static str =
        "Frames for a consumer in another process of the graph, written once into shared memory.";
    const INPUTS: &'static [crate::operator::PortSpec] = &[];
    const OUTPUTS: &'static [crate::operator::PortSpec] = &[];

    fn build(config: ProxyConfig, _ctx: &NodeContext) -> Result<Built, BoxError> {
        Ok(Built::unstarted(move || {
            let edges = config
                .edges
                .into_iter()
                .map(|e| {
                    let service = e.service();
                    Ok(Outgoing {
                        publisher: ShmPublisher::open_edge(&service)?,
                        service,
                        port: e.port,
                        sequence: 0,
                    })
                })
                .collect::<Result<Vec<_>, BoxError>>()?;
            for edge in &edges {
                wait_for_consumer(&edge.publisher)?;
            }
            Ok(Running::Operator(Box::new(ToProcessNode { edges })))
        }))
    }
}

/// An edge to another process, published on since the proxy started.
struct Outgoing {
    service: EdgeService,
    port: usize,
    publisher: ShmPublisher,
    sequence: u64,
}

struct ToProcessNode {
    edges: Vec<Outgoing>,
}

impl Outgoing {
    /// Sends with the edge's policy: `block` waits for a live subscriber with room (one that
    /// is not there yet, or died and is being restarted); `drop-oldest` sends to whoever is
    /// there and counts a frame nobody took. A frame costs one send: the registry is scanned
    /// (for a dead subscriber) only when a send found no subscriber or no room for a slice.
    fn send(
        &self,
        out: &mut Emitter,
        what: &'static str,
        publish: impl Fn(&ShmPublisher) -> Result<Delivery, crate::transport::shm::ShmError>,
    ) -> Result<(), BoxError> {
        let publisher = &self.publisher;
        let block = self.service.policy == EdgePolicy::Block;
        loop {
            if out.is_stopping() || interrupted() {
                return Err(SendError::Stopping.into());
            }
            match publish(publisher)? {
                // Nobody to block on: the consumer's process is starting or restarting.
                Delivery::Sent(0) if block => wait_for_consumer(publisher)?,
                Delivery::Sent(0) if what == "end" => return Ok(()),
                Delivery::Sent(0) => {
                    let edge = self.service.edge.clone();
                    out.skip("no-subscriber", || {
                        format!("edge {edge}: no consumer process connected; the frame was dropped")
                    });
                    return Ok(());
                }
                Delivery::Sent(_) => return Ok(()),
                // No room for a whole slice: a subscriber that died keeps its full queue until
                // its port is reclaimed, which this count does; then the next send sees it gone.
                Delivery::Full => {
                    publisher.subscribers();
                }
            }
        }
    }
}

/// Waits, while the process starts, until the edge's consumer process has opened its end,
/// so a producer never runs ahead of a consumer that is still starting (loading a model) and
/// loses its first frames on a `drop-oldest` edge. Processes of a graph do not feed each
/// other in a cycle (`dmdflow check`), so consumers come up first and nothing waits on
/// itself; a consumer that never comes is the supervisor's `health_timeout_ms` to judge.
fn wait_for_consumer(publisher: &ShmPublisher) -> Result<(), BoxError> {
    while publisher.subscribers() == 0 {
        if interrupted() {
            return Err(SendError::Stopping.into());
        }
        std::thread::sleep(PEER_CHECK);
    }
    Ok(())
}

impl Operator for ToProcessNode {
    fn process(&mut self, port: usize, frame: Frame, out: &mut Emitter) -> Result<(), BoxError> {
        let Some(edge) = self.edges.iter_mut().find(|e| e.port == port) else {
            return Err(format!("to-process: no edge on input {port}").into());
        };
        let wire = encode_frame(&frame, edge.sequence)?;
        edge.sequence += 1;
        edge.send(out, "frame", |publisher| publisher.publish_frame(&wire))
    }

    fn input_ended(&mut self, port: usize, out: &mut Emitter) -> Result<(), BoxError> {
        let Some(edge) = self.edges.iter().find(|e| e.port == port) else {
            return Ok(());
        };
        edge.send(out, "end", ShmPublisher::publish_end)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    const PLACED: &str = r#"
[graph]
mode = "online"
[nodes.camera]
op = "test-pattern"
process = "camera"
[nodes.decode]
op = "decode"
process = "camera"
inputs.raw = "camera.image"
[nodes.log]
op = "frame-log"
path = "frames.jsonl"
process = "sink"
inputs.frames = "decode.image"
"#;

    fn names(graph: &Graph) -> Vec<(&str, &str)> {
        graph
            .nodes
            .iter()
            .map(|n| (n.name.as_str(), n.op.name))
            .collect()
    }

    #[test]
    fn a_process_runs_its_own_nodes_and_a_proxy_for_each_node_across() {
        let graph = crate::graph::validate("g.toml", PLACED, Path::new("g.toml"), &[])
            .unwrap_or_else(|r| panic!("{r}"));
        let camera = subgraph(&graph, "camera").unwrap();
        assert_eq!(
            names(&camera),
            [
                ("camera", "test-pattern"),
                ("decode", "decode"),
                ("log", "to-process")
            ]
        );
        // The proxy has the remote node's ports, so the edge keeps its label and policy.
        let labels: Vec<String> = camera.edges.iter().map(|e| camera.edge_label(e)).collect();
        assert_eq!(
            labels,
            ["camera.image -> decode.raw", "decode.image -> log.frames"]
        );
        assert_eq!(camera.edges[1].policy, EdgePolicy::DropOldest);
        assert_eq!(camera.order, [0, 1, 2]);

        let sink = subgraph(&graph, "sink").unwrap();
        assert_eq!(
            names(&sink),
            [("log", "frame-log"), ("decode", "from-process")]
        );
        assert_eq!(sink.order, [1, 0]);
        assert_eq!(sink.connected_inputs(0), ["frames"]);
        let labels: Vec<String> = sink.edges.iter().map(|e| sink.edge_label(e)).collect();
        assert_eq!(labels, ["decode.image -> log.frames"]);

        let error = subgraph(&graph, "policy").unwrap_err().to_string();
        assert!(
            error.contains("no process `policy`; its processes: camera, sink"),
            "{error}"
        );
    }
}
