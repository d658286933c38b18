//! What an operator is: its declaration (typed ports and a typed parameter struct, enough to
//! check a graph without building anything) and its runtime lifecycle: built, started (a
//! node with resources becomes a running node of another type), process, flush, finish.

pub mod params;
pub mod stream_end;
pub mod wiring;

use std::path::{Path, PathBuf};

use schemars::JsonSchema;
use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::frame::{Frame, FrameKind};
pub use crate::transport::Emitter;

/// Errors an operator returns; each operator module has its own `thiserror` enum that
/// converts into this.
pub type BoxError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// An item arrived on an input port index the operator does not declare: a bug in the
/// runtime's wiring, reported as an error rather than a panic.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("operator `{operator}` has no input port {port} (it declares {declared})")]
pub struct UnknownPort {
    pub operator: &'static str,
    pub port: usize,
    pub declared: usize,
}

impl UnknownPort {
    pub fn of<K: OperatorKind>(port: usize) -> UnknownPort {
        UnknownPort {
            operator: K::NAME,
            port,
            declared: K::INPUTS.len(),
        }
    }
}

/// Checks that each port index constant of an operator names the port declared at that
/// index, for the test every operator with such constants has.
#[cfg(test)]
pub(crate) fn assert_port_indices(ports: &[PortSpec], indices: &[(usize, &str)]) {
    for &(index, name) in indices {
        let declared = ports.get(index).map(|p| p.name);
        assert_eq!(
            declared,
            Some(name),
            "port index {index} should be `{name}`"
        );
    }
}

/// The type a port accepts or produces.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum PortType {
    Kind(FrameKind),
    /// Inputs only: any kind of frame (diagnostic sinks).
    Any,
}

impl PortType {
    /// Whether frames produced on a port of type `produced` may be wired into this one.
    pub fn accepts(self, produced: PortType) -> bool {
        match (self, produced) {
            (PortType::Any, _) => true,
            (PortType::Kind(want), PortType::Kind(have)) => want == have,
            (PortType::Kind(_), PortType::Any) => false,
        }
    }
}

impl std::fmt::Display for PortType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PortType::Kind(kind) => kind.fmt(f),
            PortType::Any => f.write_str("any"),
        }
    }
}

/// One declared input or output port.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct PortSpec {
    pub name: &'static str,
    #[serde(rename = "type")]
    pub port_type: PortType,
    /// Inputs only: a graph must connect it.
    pub required: bool,
    pub doc: &'static str,
}

impl PortSpec {
    pub const fn input(name: &'static str, kind: FrameKind, doc: &'static str) -> Self {
        PortSpec {
            name,
            port_type: PortType::Kind(kind),
            required: true,
            doc,
        }
    }

    pub const fn optional_input(name: &'static str, kind: FrameKind, doc: &'static str) -> Self {
        PortSpec {
            name,
            port_type: PortType::Kind(kind),
            required: false,
            doc,
        }
    }

    pub const fn any_input(name: &'static str, doc: &'static str) -> Self {
        PortSpec {
            name,
            port_type: PortType::Any,
            required: true,
            doc,
        }
    }

    pub const fn output(name: &'static str, kind: FrameKind, doc: &'static str) -> Self {
        PortSpec {
            name,
            port_type: PortType::Kind(kind),
            required: false,
            doc,
        }
    }
}

/// Whether the graph runs over logs (nothing dropped) or live (latest frame wins).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    Offline,
    Online,
}

impl Mode {
    pub fn name(self) -> &'static str {
        match self {
            Mode::Offline => "offline",
            Mode::Online => "online",
        }
    }

    /// The edge policy and capacity an edge gets unless it sets its own.
    pub fn default_edge(self) -> (crate::transport::EdgePolicy, usize) {
        match self {
            Mode::Offline => (crate::transport::EdgePolicy::Block, 16),
            Mode::Online => (crate::transport::EdgePolicy::DropOldest, 1),
        }
    }
}

/// Facts available when checking and building a node.
#[derive(Debug, Clone)]
pub struct NodeContext {
    pub node: String,
    /// Relative paths in parameters resolve against the graph file's folder.
    pub graph_dir: PathBuf,
    /// The graph's seed, for operators that draw random numbers.
    pub seed: u64,
    /// Offline over logs or online against a live robot: operators with clock-based checks
    /// (deadlines, watchdogs) apply them online only.
    pub mode: Mode,
    /// Names of this node's input ports that the graph connects.
    pub connected_inputs: Vec<&'static str>,
    /// The whole graph as JSON (name, mode, seed, every node's operator and parameters), for
    /// operators that record how their output was made in it (a manifest); Null while
    /// checking. Never read to plan: that is `wiring`.
    pub graph: std::sync::Arc<serde_json::Value>,
    /// The whole graph's wiring, typed, for an operator that plans around its consumers;
    /// empty while checking.
    pub wiring: std::sync::Arc<wiring::Wiring>,
}

impl NodeContext {
    pub fn is_connected(&self, port: &str) -> bool {
        self.connected_inputs.contains(&port)
    }

    pub fn resolve(&self, path: &Path) -> PathBuf {
        normalize(&self.graph_dir.join(path))
    }
}

/// A context for building a node in a unit test: offline, seed 0, paths relative to the
/// current folder, every input connected.
#[cfg(test)]
pub(crate) fn test_context(node: &str, connected_inputs: Vec<&'static str>) -> NodeContext {
    NodeContext {
        node: node.to_owned(),
        graph_dir: PathBuf::from("."),
        seed: 0,
        mode: Mode::Offline,
        connected_inputs,
        graph: Default::default(),
        wiring: Default::default(),
    }
}

/// Removes `.` and `dir/..` pairs without touching the file system, so paths in reports read
/// as a person would write them (`out/a.mcap`, not `graphs/../out/a.mcap`).
pub fn normalize(path: &Path) -> PathBuf {
    use std::path::Component;
    let mut out: Vec<Component> = Vec::new();
    for c in path.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir if matches!(out.last(), Some(Component::Normal(_))) => {
                out.pop();
            }
            other => out.push(other),
        }
    }
    if out.is_empty() {
        PathBuf::from(".")
    } else {
        out.iter().collect()
    }
}

/// A parameter problem an operator finds beyond its types (a range, a missing file).
#[derive(Debug, Clone, PartialEq)]
pub struct ParamProblem {
    /// The parameter at fault; None blames the node as a whole.
    pub param: Option<String>,
    pub message: String,
}

impl ParamProblem {
    pub fn new(param: &str, message: impl Into<String>) -> Self {
        ParamProblem {
            param: Some(param.to_owned()),
            message: message.into(),
        }
    }
}

/// How a run ended, and the files operators leave, belong to the output commit cycle.
pub use crate::output::{Outcome, Written};

/// A node with no inputs: reads a log, a device or a generator.
///
/// A `Source` is running: what it needs (a file open, a device connected) it already holds,
/// since a source with resources is built as [`Built::Unstarted`] and exists as a `Source`
/// only once acquiring them succeeded.
pub trait Source: Send {
    /// Emit the next item or items; `Done` when exhausted. The runtime calls it until Done
    /// or until the run is stopped.
    fn produce(&mut self, out: &mut Emitter) -> Result<Produced, BoxError>;

    /// How many items the source expects to emit, for progress; None if unknown.
    fn expected_items(&self) -> Option<u64> {
        None
    }

    /// Release resources; commit or remove outputs according to the outcome. Called once,
    /// after every node stopped; it takes the node, so nothing can use it after.
    fn finish(self: Box<Self>, _outcome: Outcome) -> Result<Vec<Written>, BoxError> {
        Ok(Vec::new())
    }
}

/// Whether a source has more to emit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Produced {
    More,
    Done,
}

/// A node with inputs: a transform (with outputs) or a sink (without).
///
/// Items on different input ports arrive in no fixed order relative to each other; an
/// operator with several inputs must give the same result whatever the interleaving
/// (buffer by timestamp, for instance).
///
/// Like a [`Source`], an `Operator` is running: one with resources (an output file, a model)
/// is built as [`Built::Unstarted`] and holds them from the moment it exists.
pub trait Operator: Send {
    /// Handle one item that arrived on input port `port` (its index in the declaration).
    fn process(&mut self, port: usize, frame: Frame, out: &mut Emitter) -> Result<(), BoxError>;

    /// How often [`Operator::tick`] runs, whether or not items arrive; None (the default)
    /// never. For watchdogs: a live operator must act when its inputs fall silent.
    fn tick_interval(&self) -> Option<std::time::Duration> {
        None
    }

    /// Called every `tick_interval`, between items (never during `process`).
    fn tick(&mut self, _out: &mut Emitter) -> Result<(), BoxError> {
        Ok(())
    }

    /// Input port `port` ended (its producer finished); other inputs may still deliver.
    fn input_ended(&mut self, _port: usize, _out: &mut Emitter) -> Result<(), BoxError> {
        Ok(())
    }

    /// All inputs ended: emit whatever is buffered.
    fn flush(&mut self, _out: &mut Emitter) -> Result<(), BoxError> {
        Ok(())
    }

    /// Release resources; commit or remove outputs according to the outcome. Called once,
    /// after every node stopped; it takes the node, so nothing can use it after.
    fn finish(self: Box<Self>, _outcome: Outcome) -> Result<Vec<Written>, BoxError> {
        Ok(Vec::new())
    }
}

/// A node as its operator built it: ready to run, or still to be started.
///
/// Building only prepares (and may fail, as `cannot build`); acquiring resources is
/// starting. A node without resources is built running. A node with resources is built as
/// [`Built::Unstarted`], a starter that acquires them and hands back the running node, a
/// type of its own that holds them directly (no `Option` filled in later), so no method of
/// a running node can find them missing. The runtime starts every node, in graph order,
/// after all are built and before any runs ([`Built::start`]).
pub enum Built {
    Source(Box<dyn Source>),
    Operator(Box<dyn Operator>),
    /// A per-frame operator: the runtime may run its work on several workers at once.
    PerFrame(PerFrameNode),
    /// A node that acquires resources (opens files, loads models, connects) when started.
    Unstarted(Starter),
}

/// Acquires a node's resources and hands back the running node; called at most once.
pub type Starter = Box<dyn FnOnce() -> Result<Running, BoxError> + Send>;

impl Built {
    /// A node with resources: `start` acquires them and returns the running node.
    pub fn unstarted(start: impl FnOnce() -> Result<Running, BoxError> + Send + 'static) -> Built {
        Built::Unstarted(Box::new(start))
    }

    /// The running node: as built, or what its starter hands back. A failed start drops what
    /// the starter had acquired (a `.partial` output is removed); nothing else is touched.
    pub fn start(self) -> Result<Running, BoxError> {
        Ok(match self {
            Built::Source(source) => Running::Source(source),
            Built::Operator(operator) => Running::Operator(operator),
            Built::PerFrame(node) => Running::PerFrame(node),
            Built::Unstarted(start) => start()?,
        })
    }
}

/// A started node, as the runtime runs it: it holds whatever it acquired.
pub enum Running {
    Source(Box<dyn Source>),
    Operator(Box<dyn Operator>),
    /// A per-frame operator: the runtime may run its work on several workers at once.
    PerFrame(PerFrameNode),
}

impl Running {
    /// Releases the node's resources and commits or removes its outputs ([`Source::finish`],
    /// [`Operator::finish`]).
    pub fn finish(self, outcome: Outcome) -> Result<Vec<Written>, BoxError> {
        match self {
            Running::Source(source) => source.finish(outcome),
            Running::Operator(operator) => operator.finish(outcome),
            Running::PerFrame(node) => node.finish(outcome),
        }
    }
}

/// The work of a per-frame operator on one item: it reads `&self` only and carries nothing
/// from one item to the next, so the runtime may hand items to several workers at once. What
/// it emits (and skips, filters, times) through `out` reaches the node's outputs in input
/// order whatever the worker count; what it returns goes to the node's [`InOrder`] part.
pub trait PerFrame: Send + Sync + 'static {
    /// What the work makes of one item for the node's in-order part (an encoded sample for
    /// a writer); `()` for operators that only emit.
    type Prepared: Send + 'static;

    fn process(
        &self,
        port: usize,
        frame: Frame,
        out: &mut Emitter,
    ) -> Result<Self::Prepared, BoxError>;
}

/// The part of a per-frame operator that must see items one at a time in input order (the
/// file a writer appends to). It runs on the node's own thread. Like an [`Operator`], it is
/// running: one that writes a file is made with the file open, by the node's starter.
pub trait InOrder: Send + Sized + 'static {
    /// What the node's work prepares for it: [`PerFrame::Prepared`] of the work it is built
    /// with ([`PerFrameNode::with_in_order`] ties the two).
    type Prepared: Send + 'static;

    /// Takes what the work made of the next item in input order.
    fn take(&mut self, prepared: Self::Prepared, out: &mut Emitter) -> Result<(), BoxError>;

    /// Release resources; commit or remove outputs according to the outcome. Called once;
    /// it takes the part, so nothing can use it after.
    fn finish(self, _outcome: Outcome) -> Result<Vec<Written>, BoxError> {
        Ok(Vec::new())
    }
}

/// One item's prepared result as the runtime carries it from a worker to the node's thread:
/// the work's [`PerFrame::Prepared`], opaque to the runtime, taken back by the in-order part
/// the node was built with, whose type [`PerFrameNode::with_in_order`] checked to be the same.
pub struct Prepared(Box<dyn std::any::Any + Send>);

/// Per-frame work as the runtime runs it on its workers, whatever its prepared type.
pub trait Work: Send + Sync {
    fn prepare(&self, port: usize, frame: Frame, out: &mut Emitter) -> Result<Prepared, BoxError>;
}

impl<W: PerFrame> Work for W {
    fn prepare(&self, port: usize, frame: Frame, out: &mut Emitter) -> Result<Prepared, BoxError> {
        Ok(Prepared(Box::new(self.process(port, frame, out)?)))
    }
}

/// An in-order part as the node's thread drives it, whatever its prepared type.
trait Ordered: Send {
    fn take(&mut self, prepared: Prepared, out: &mut Emitter) -> Result<(), BoxError>;
    fn finish(self: Box<Self>, outcome: Outcome) -> Result<Vec<Written>, BoxError>;
}

/// Work that only emits: what it prepares (`()`) is dropped.
struct Nothing;

impl Ordered for Nothing {
    fn take(&mut self, _prepared: Prepared, _out: &mut Emitter) -> Result<(), BoxError> {
        Ok(())
    }

    fn finish(self: Box<Self>, _outcome: Outcome) -> Result<Vec<Written>, BoxError> {
        Ok(Vec::new())
    }
}

impl<O: InOrder> Ordered for O {
    fn take(&mut self, prepared: Prepared, out: &mut Emitter) -> Result<(), BoxError> {
        // `with_in_order` built this node from work whose `Prepared` is `O::Prepared`, and
        // only that work's results come here: the downcast cannot fail.
        let prepared = prepared.0.downcast::<O::Prepared>().map_err(|_| {
            "a per-frame node's in-order part was handed another work's result".to_owned()
        })?;
        InOrder::take(self, *prepared, out)
    }

    fn finish(self: Box<Self>, outcome: Outcome) -> Result<Vec<Written>, BoxError> {
        InOrder::finish(*self, outcome)
    }
}

/// A per-frame operator as built: its shared work and, for writers, its in-order part.
pub struct PerFrameNode {
    work: std::sync::Arc<dyn Work>,
    in_order: Box<dyn Ordered>,
}

impl PerFrameNode {
    /// A node whose work only emits.
    pub fn new(work: impl PerFrame<Prepared = ()>) -> Self {
        PerFrameNode {
            work: std::sync::Arc::new(work),
            in_order: Box::new(Nothing),
        }
    }

    /// A node whose work prepares each item for `in_order`, which takes them in input order.
    pub fn with_in_order<W: PerFrame, O: InOrder<Prepared = W::Prepared>>(
        work: W,
        in_order: O,
    ) -> Self {
        PerFrameNode {
            work: std::sync::Arc::new(work),
            in_order: Box::new(in_order),
        }
    }

    /// The work, for the runtime's workers.
    pub fn work(&self) -> std::sync::Arc<dyn Work> {
        self.work.clone()
    }

    /// Hands one item's prepared result to the in-order part.
    pub fn take(&mut self, prepared: Prepared, out: &mut Emitter) -> Result<(), BoxError> {
        self.in_order.take(prepared, out)
    }

    /// Finishes the in-order part ([`InOrder::finish`]): the work has nothing to commit.
    pub fn finish(self, outcome: Outcome) -> Result<Vec<Written>, BoxError> {
        self.in_order.finish(outcome)
    }
}

/// One worker, the node's own thread: the work and the in-order part one item after the
/// other. The runtime runs a per-frame node so when it has one worker, and unit tests use it.
impl Operator for PerFrameNode {
    fn process(&mut self, port: usize, frame: Frame, out: &mut Emitter) -> Result<(), BoxError> {
        let prepared = self.work.prepare(port, frame, out)?;
        self.in_order.take(prepared, out)
    }

    fn finish(self: Box<Self>, outcome: Outcome) -> Result<Vec<Written>, BoxError> {
        (*self).finish(outcome)
    }
}

/// The declaration of an operator kind. Implemented by a zero-sized type per operator; the
/// registry erases it into an [`OpSpec`].
pub trait OperatorKind: 'static {
    /// Parameters: `#[serde(deny_unknown_fields)]`, doc comments become `dmdflow ops` text.
    type Config: DeserializeOwned + JsonSchema;
    /// The name used as `op = "..."` in graph files.
    const NAME: &'static str;
    /// One sentence for `dmdflow ops`.
    const SUMMARY: &'static str;
    const INPUTS: &'static [PortSpec];
    const OUTPUTS: &'static [PortSpec];
    /// The reasons this operator filters items by (`Emitter::filter`), each with what it
    /// means and what to change when it removes most of a run's input.
    const FILTERS: &'static [FilterReason] = &[];
    /// The cargo feature the operator's runtime needs, where it links a system library.
    const NEEDS: Option<BuildFeature> = None;

    /// Checks beyond the parameter types (ranges, files that must exist), so that a graph
    /// that passes `dmdflow check` does not fail later for a reason visible now.
    fn check(_config: &Self::Config, _ctx: &NodeContext) -> Vec<ParamProblem> {
        Vec::new()
    }

    fn build(config: Self::Config, ctx: &NodeContext) -> Result<Built, BoxError>;
}

/// A reason an operator leaves items out by configuration (not data loss), and the hint a
/// run prints when it removes most of the input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FilterReason {
    pub reason: &'static str,
    pub hint: &'static str,
}

/// A type-erased operator declaration, as held by the registry.
/// A cargo feature an operator needs (it links a system library), and whether this build has
/// it: an operator without its feature is declared all the same, so graphs using it are
/// checked and fail with what to do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BuildFeature {
    pub feature: &'static str,
    pub enabled: bool,
    /// The Debian packages the feature builds and runs against.
    pub packages: &'static str,
}

impl BuildFeature {
    /// Why `operator` cannot run in this build, and how to get a build where it can.
    pub fn missing_message(&self, operator: &str) -> String {
        format!(
            "`{operator}` needs dmdflow built with the `{feature}` cargo feature, which this build lacks: install the system libraries (Debian: `apt-get install {packages}`) and build with `cargo build --release --features {feature}` (docs/building.md)",
            feature = self.feature,
            packages = self.packages,
        )
    }
}

pub struct OpSpec {
    pub name: &'static str,
    pub summary: &'static str,
    pub inputs: &'static [PortSpec],
    pub outputs: &'static [PortSpec],
    pub filters: &'static [FilterReason],
    pub needs: Option<BuildFeature>,
    schema: fn() -> schemars::Schema,
    check: fn(toml::Value, &NodeContext) -> Result<Vec<ParamProblem>, ParamProblem>,
    build: fn(toml::Value, &NodeContext) -> Result<Built, BoxError>,
}

impl std::fmt::Debug for OpSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OpSpec")
            .field("name", &self.name)
            .finish_non_exhaustive()
    }
}

impl OpSpec {
    pub fn of<K: OperatorKind>() -> OpSpec {
        OpSpec {
            name: K::NAME,
            summary: K::SUMMARY,
            inputs: K::INPUTS,
            outputs: K::OUTPUTS,
            filters: K::FILTERS,
            needs: K::NEEDS,
            schema: || schemars::schema_for!(K::Config),
            check: |params, ctx| {
                let config: K::Config = deserialize_config(params)?;
                Ok(K::check(&config, ctx))
            },
            build: |params, ctx| {
                let config: K::Config = deserialize_config(params).map_err(|p| p.message)?;
                K::build(config, ctx)
            },
        }
    }

    /// This declaration with other ports: the runtime's proxy of a node in another process
    /// of the graph has that node's ports and its own behaviour (`runtime::process`).
    pub fn with_ports(
        mut self,
        inputs: &'static [PortSpec],
        outputs: &'static [PortSpec],
    ) -> OpSpec {
        self.inputs = inputs;
        self.outputs = outputs;
        self
    }

    /// The JSON Schema of the parameter struct (property names, types, defaults, docs).
    pub fn param_schema(&self) -> schemars::Schema {
        (self.schema)()
    }

    /// Deserializes the parameters into the typed config and runs the operator's own checks.
    /// `Err` is a parameter that does not deserialize (with the parameter's path).
    pub fn check(
        &self,
        params: toml::Value,
        ctx: &NodeContext,
    ) -> Result<Vec<ParamProblem>, ParamProblem> {
        (self.check)(params, ctx)
    }

    pub fn build(&self, params: toml::Value, ctx: &NodeContext) -> Result<Built, BoxError> {
        (self.build)(params, ctx)
    }

    pub fn input(&self, name: &str) -> Option<(usize, &'static PortSpec)> {
        self.inputs.iter().enumerate().find(|(_, p)| p.name == name)
    }

    pub fn output(&self, name: &str) -> Option<(usize, &'static PortSpec)> {
        self.outputs
            .iter()
            .enumerate()
            .find(|(_, p)| p.name == name)
    }
}

fn deserialize_config<T: DeserializeOwned>(params: toml::Value) -> Result<T, ParamProblem> {
    serde_path_to_error::deserialize(params).map_err(|e| {
        let path = e.path().to_string();
        let message = e.into_inner().message().to_owned();
        ParamProblem {
            param: (path != ".").then_some(path),
            message,
        }
    })
}
