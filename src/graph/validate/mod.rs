//! Turns a parsed graph file into a typed [`Graph`], collecting every problem on the way.

mod bulk;
mod nodes;
pub(crate) mod placement;
mod syntax;
mod wiring;

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::Path;
use std::sync::Arc;

use indexmap::IndexMap;
use toml::Spanned;

use super::diagnostic::{GraphReport, Problem};
use super::{BulkParams, EdgeDecl, Graph, Mode, NodeDecl, Override, ParamRef, graph_dir};
use crate::hint::{closest, did_you_mean, did_you_mean_value};
use crate::operator::params::ParamSchema;
use crate::operator::{NodeContext, OpSpec, PortType};
use crate::ops::registry;
use crate::spanned::{self, Key, Node, Value};
use crate::transport::EdgePolicy;
use placement::ProcessSetting;

/// Spans of values that came from `--set` rather than the file.
const COMMAND_LINE: Range<usize> = usize::MAX..usize::MAX;

fn span_of<T>(s: &Spanned<T>) -> Option<Range<usize>> {
    let span = s.span();
    (span != COMMAND_LINE).then_some(span)
}

const SETTINGS: [&str; 9] = [
    "capacity",
    "description",
    "input",
    "mode",
    "name",
    "on_interrupt",
    "output",
    "seed",
    "workers",
];
const EDGE_KEYS: [&str; 3] = ["capacity", "from", "policy"];

/// Validates graph text; `path` is where it was read from (relative parameter paths resolve
/// against its folder).
pub fn validate(
    display: &str,
    text: &str,
    path: &Path,
    overrides: &[Override],
) -> Result<Graph, GraphReport> {
    validate_as(display, text, path, overrides, false)
}

/// As [`validate`]; with `bulk`, the graph must also name its input and output parameters
/// (`[graph] input` and `output`), since a bulk run sets them per input.
pub fn validate_as(
    display: &str,
    text: &str,
    path: &Path,
    overrides: &[Override],
    bulk: bool,
) -> Result<Graph, GraphReport> {
    let mut v = Validator {
        problems: Vec::new(),
        bulk,
        node_workers: Vec::new(),
        node_process: Vec::new(),
    };
    let graph = v.graph(text, path, overrides);
    let mut problems = v.problems;
    problems.sort_by_key(|p| p.span.as_ref().map_or(usize::MAX, |s| s.start));
    match graph {
        Some(graph) if problems.is_empty() => Ok(graph),
        _ => Err(GraphReport {
            path: display.to_owned(),
            text: Arc::from(text),
            problems,
        }),
    }
}

struct Validator {
    problems: Vec<Problem>,
    /// Whether the graph must name its input and output parameters.
    bulk: bool,
    /// Each node's own `workers` setting, by node index.
    node_workers: Vec<Option<usize>>,
    /// Each node's own `process` setting, by node index.
    node_process: Vec<Option<ProcessSetting>>,
}

/// A `NODE.PARAM` reference from the `input` or `output` setting, as written.
struct ParamSetting {
    text: String,
    span: Option<Range<usize>>,
}

/// An input wiring as written, before the producer is resolved.
struct Wire {
    to_node: usize,
    to_port: usize,
    from_node: Spanned<String>,
    from_port: String,
    span: Option<Range<usize>>,
    policy: Option<EdgePolicy>,
    capacity: Option<usize>,
}

/// An edge table's reference (with its span), policy and capacity.
type EdgeSettings = (
    String,
    Option<Range<usize>>,
    Option<EdgePolicy>,
    Option<usize>,
);

/// A node as declared: its name, its operator (None when unknown) and its parameters.
type NodeEntry = (Key, Option<&'static OpSpec>, IndexMap<Key, Node>);

struct Settings {
    name: Option<String>,
    mode: Mode,
    capacity: Option<usize>,
    seed: u64,
    workers: Option<usize>,
    interrupt_ends: bool,
    inputs: Vec<ParamSetting>,
    output: Option<ParamSetting>,
    /// Where `[graph]` is, for problems about a setting that is missing.
    table_span: Option<Range<usize>>,
    /// The `[processes.NAME]` tables: each name and where it is.
    processes: Vec<placement::DeclaredProcess>,
}

impl Validator {
    fn push(&mut self, problem: Problem) {
        self.problems.push(problem);
    }

    fn graph(&mut self, text: &str, path: &Path, overrides: &[Override]) -> Option<Graph> {
        let (root, syntax_errors) = spanned::parse_document(text);
        self.syntax_problems(text, syntax_errors);
        let mut root = root?;
        self.apply_overrides(&mut root, overrides);
        let Value::Table(root) = root.into_inner() else {
            return None;
        };
        let (settings, nodes_table) = self.sections(root);
        let Some(nodes_table) = nodes_table else {
            self.push(
                Problem::new("empty-graph", "the graph has no nodes", Some(0..0))
                    .label("no [nodes.NAME] tables in this file")
                    .help(Some("declare nodes as [nodes.NAME] with op = \"...\"; `dmdflow ops` lists operators".into())),
            );
            return None;
        };
        let node_entries = self.table(&nodes_table, "`nodes`")?;
        let (nodes, wires) = self.nodes(node_entries);
        if nodes.is_empty() {
            self.push(
                Problem::new(
                    "empty-graph",
                    "the graph has no nodes",
                    span_of(&nodes_table),
                )
                .label("this table declares no nodes"),
            );
        }
        let decls = self.node_decls(&nodes, &wires, &settings, &graph_dir(path));

        let bulk = self.bulk_settings(&nodes, &settings);
        let edges = self.resolve_wires(&nodes, &wires, &settings);
        self.unconnected_inputs(&nodes, &wires);
        self.depth_reaches_depth_synthesizers(&nodes, &edges);
        let order = self.topological_order(&nodes, &wires, &edges);
        let (processes, node_process) = self.placement(&nodes, &settings.processes, &wires, &edges);

        if !self.problems.is_empty() {
            return None;
        }
        let mut nodes: Vec<NodeDecl> = decls.into_iter().collect::<Option<_>>()?;
        for (node, process) in nodes.iter_mut().zip(node_process) {
            node.process = process;
        }
        let name = settings.name.unwrap_or_else(|| {
            path.file_stem()
                .map_or_else(|| "graph".to_owned(), |s| s.to_string_lossy().into_owned())
        });
        Some(Graph {
            path: path.to_path_buf(),
            name,
            mode: settings.mode,
            seed: settings.seed,
            workers: settings.workers,
            interrupt_ends: settings.interrupt_ends,
            bulk,
            described_as: Vec::new(),
            nodes,
            processes,
            edges: edges.into_iter().flatten().collect(),
            order: order?,
        })
    }
}
