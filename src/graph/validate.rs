//! Turns a parsed graph file into a typed [`Graph`], collecting every problem on the way.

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
        let order = self.topological_order(&nodes, &wires, &edges);

        if !self.problems.is_empty() {
            return None;
        }
        let nodes: Vec<NodeDecl> = decls.into_iter().collect::<Option<_>>()?;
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
            nodes,
            edges: edges.into_iter().flatten().collect(),
            order: order?,
        })
    }

    /// The parser's problems; keys repeated inside a repeated node table are part of that
    /// one problem.
    fn syntax_problems(&mut self, text: &str, errors: Vec<(String, Option<Range<usize>>)>) {
        let mut duplicate_table: Option<Range<usize>> = None;
        for (message, span) in errors {
            if let (Some(table), Some(s)) = (&duplicate_table, &span)
                && table.contains(&s.start)
            {
                continue;
            }
            if self.syntax(text, message, span) {
                duplicate_table = self.problems.last().and_then(|p| p.span.clone()).map(|s| {
                    let end = text[s.end..].find("\n[").map_or(text.len(), |i| s.end + i);
                    s.start..end
                });
            }
        }
    }

    /// The `[graph]` settings and the `[nodes]` table; anything else is a problem.
    fn sections(&mut self, root: IndexMap<Key, Node>) -> (Settings, Option<Node>) {
        let mut settings = Settings {
            name: None,
            mode: Mode::Offline,
            capacity: None,
            seed: 0,
            workers: None,
            interrupt_ends: false,
            inputs: Vec::new(),
            output: None,
            table_span: None,
        };
        let mut nodes_table = None;
        for (key, value) in root {
            match key.get_ref().as_str() {
                "graph" => {
                    settings.table_span = span_of(&key);
                    self.settings(&value, &mut settings);
                }
                "nodes" => nodes_table = Some(value),
                other => {
                    let help = did_you_mean(other, ["graph", "nodes"]);
                    self.push(
                        Problem::new(
                            "unknown-section",
                            format!("unknown section `{other}`"),
                            span_of(&key),
                        )
                        .label("expected `graph` or `nodes`")
                        .help(help),
                    );
                }
            }
        }
        (settings, nodes_table)
    }

    /// Every node's name, operator and parameters, and the wires its `inputs` declare.
    fn nodes(&mut self, node_entries: &IndexMap<Key, Node>) -> (Vec<NodeEntry>, Vec<Wire>) {
        let mut nodes: Vec<NodeEntry> = Vec::new();
        let mut wires: Vec<Wire> = Vec::new();
        for (name, body) in node_entries {
            self.node_name(name);
            let Some(body) = self.table(body, &format!("node `{}`", name.get_ref())) else {
                continue;
            };
            let index = nodes.len();
            let op = self.node_op(name, body);
            let mut params = IndexMap::new();
            self.node_workers.push(None);
            for (key, value) in body {
                match key.get_ref().as_str() {
                    "op" => {}
                    "inputs" => self.node_inputs(index, name, op, value, &mut wires),
                    "workers" => self.node_workers_setting(index, name, value),
                    _ => {
                        params.insert(key.clone(), value.clone());
                    }
                }
            }
            nodes.push((name.clone(), op, params));
        }
        (nodes, wires)
    }

    /// Each node's parameters checked against its operator; None where a node has problems.
    fn node_decls(
        &mut self,
        nodes: &[NodeEntry],
        wires: &[Wire],
        settings: &Settings,
        dir: &Path,
    ) -> Vec<Option<NodeDecl>> {
        let mut decls = Vec::new();
        for (index, (name, op, params)) in nodes.iter().enumerate() {
            let Some(op) = op else {
                decls.push(None);
                continue;
            };
            let ctx = NodeContext {
                node: name.get_ref().clone(),
                graph_dir: dir.to_path_buf(),
                seed: settings.seed,
                mode: settings.mode,
                connected_inputs: wires
                    .iter()
                    .filter(|w| w.to_node == index)
                    .map(|w| op.inputs[w.to_port].name)
                    .collect(),
                graph: Default::default(),
            };
            let params = self.node_params(name, op, params, &ctx);
            let workers = self.node_workers.get(index).copied().flatten();
            decls.push(params.map(|params| NodeDecl {
                name: name.get_ref().clone(),
                op,
                params,
                workers,
            }));
        }
        decls
    }

    /// A node's own `workers`: how many workers run a per-frame operator (0: the machine's
    /// cores). Not a parameter of the operator: the runtime reads it.
    fn node_workers_setting(&mut self, index: usize, name: &Key, value: &Node) {
        match value.get_ref() {
            Value::Integer(n) if *n >= 0 => self.node_workers[index] = Some(*n as usize),
            found => {
                let message = format!(
                    "node `{}`: `workers` expects a non-negative integer, found {}",
                    name.get_ref(),
                    found.type_name()
                );
                self.push(
                    Problem::new("setting-type", message, span_of(value))
                        .label("expected a non-negative integer"),
                );
            }
        }
    }

    /// Returns whether the problem was a duplicate node.
    fn syntax(&mut self, text: &str, message: String, span: Option<Range<usize>>) -> bool {
        let first_line = message.lines().next().unwrap_or("").to_owned();
        // A repeated [nodes.NAME] table is a duplicate node: say so in those words.
        if first_line.contains("duplicate key")
            && let Some(span) = &span
        {
            let line_start = text[..span.start].rfind('\n').map_or(0, |i| i + 1);
            let line = text[line_start..].lines().next().unwrap_or("");
            if line.trim_start().starts_with("[nodes.") {
                let name = text.get(span.clone()).unwrap_or("").trim_matches('"');
                self.push(
                    Problem::new(
                        "duplicate-node",
                        format!("node `{name}` is declared twice"),
                        Some(span.clone()),
                    )
                    .label("second declaration")
                    .node(name)
                    .help(Some("node names must be unique; rename one of them".into())),
                );
                return true;
            }
        }
        self.push(
            Problem::new("toml-syntax", format!("invalid TOML: {first_line}"), span)
                .label(first_line),
        );
        false
    }

    fn table<'a>(&mut self, value: &'a Node, what: &str) -> Option<&'a IndexMap<Key, Node>> {
        match value.get_ref() {
            Value::Table(t) => Some(t),
            other => {
                self.push(
                    Problem::new(
                        "not-a-table",
                        format!("{what} must be a table, found {}", other.type_name()),
                        span_of(value),
                    )
                    .label("expected a table"),
                );
                None
            }
        }
    }

    fn settings(&mut self, value: &Node, settings: &mut Settings) {
        let Some(table) = self.table(value, "`graph`") else {
            return;
        };
        for (key, value) in table {
            let found = value.get_ref();
            let bad_type = |expected: &str| {
                Problem::new(
                    "setting-type",
                    format!(
                        "graph setting `{}`: expected {expected}, found {}",
                        key.get_ref(),
                        found.type_name()
                    ),
                    span_of(value),
                )
                .label(format!("expected {expected}"))
            };
            match (key.get_ref().as_str(), found) {
                ("name", Value::String(s)) => settings.name = Some(s.clone()),
                ("description", Value::String(_)) => {}
                ("mode", Value::String(s)) => match s.as_str() {
                    "offline" => settings.mode = Mode::Offline,
                    "online" => settings.mode = Mode::Online,
                    other => {
                        let help = did_you_mean_value(other, ["offline", "online"]);
                        self.push(
                            Problem::new("setting-type", format!("graph setting `mode`: expected \"offline\" or \"online\", found \"{other}\""), span_of(value))
                                .label("unknown mode")
                                .help(help),
                        );
                    }
                },
                ("capacity", Value::Integer(n)) if *n >= 1 => settings.capacity = Some(*n as usize),
                ("capacity", _) => self.push(bad_type("a positive integer")),
                ("seed", Value::Integer(n)) if *n >= 0 => settings.seed = *n as u64,
                ("seed", _) => self.push(bad_type("a non-negative integer")),
                ("workers", Value::Integer(n)) if *n >= 0 => settings.workers = Some(*n as usize),
                ("workers", _) => self.push(bad_type("a non-negative integer")),
                ("on_interrupt", Value::String(s)) if s == "end" || s == "stop" => {
                    settings.interrupt_ends = s == "end";
                }
                ("on_interrupt", _) => self.push(bad_type("\"end\" or \"stop\"")),
                ("input", Value::String(s)) => settings.inputs.push(ParamSetting {
                    text: s.clone(),
                    span: span_of(value),
                }),
                ("input", Value::Array(items))
                    if !items.is_empty()
                        && items
                            .iter()
                            .all(|i| matches!(i.get_ref(), Value::String(_))) =>
                {
                    for item in items {
                        if let Value::String(s) = item.get_ref() {
                            settings.inputs.push(ParamSetting {
                                text: s.clone(),
                                span: span_of(item).or_else(|| span_of(value)),
                            });
                        }
                    }
                }
                ("input", _) => self.push(bad_type("\"NODE.PARAM\" or a non-empty array of them")),
                ("output", Value::String(s)) => {
                    settings.output = Some(ParamSetting {
                        text: s.clone(),
                        span: span_of(value),
                    })
                }
                ("output", _) => self.push(bad_type("\"NODE.PARAM\"")),
                ("name" | "description" | "mode", _) => self.push(bad_type("a string")),
                (other, _) => {
                    let help = did_you_mean(other, SETTINGS);
                    self.push(
                        Problem::new(
                            "unknown-setting",
                            format!("unknown graph setting `{other}`"),
                            span_of(key),
                        )
                        .label(format!("expected one of {}", SETTINGS.join(", ")))
                        .help(help),
                    );
                }
            }
        }
    }

    fn apply_overrides(&mut self, root: &mut Node, overrides: &[Override]) {
        let Value::Table(root) = root.get_mut() else {
            return;
        };
        for o in overrides {
            let value = match Value::from_toml(&o.value, COMMAND_LINE) {
                Ok(v) => Spanned::new(COMMAND_LINE, v),
                Err(e) => {
                    self.push(Problem::new(
                        "bad-override",
                        format!("--set {}: {e}", o.text),
                        None,
                    ));
                    continue;
                }
            };
            let key = Spanned::new(COMMAND_LINE, o.key.clone());
            if o.target == "graph" {
                let graph = root
                    .entry(Spanned::new(COMMAND_LINE, "graph".to_owned()))
                    .or_insert_with(|| Spanned::new(COMMAND_LINE, Value::Table(IndexMap::new())));
                if let Value::Table(t) = graph.get_mut() {
                    t.insert(key, value);
                }
                continue;
            }
            let node = match root.get_mut("nodes").map(|n| n.get_mut()) {
                Some(Value::Table(nodes)) => nodes.get_mut(o.target.as_str()),
                _ => None,
            };
            match node.map(|n| n.get_mut()) {
                Some(Value::Table(params)) => {
                    params.insert(key, value);
                }
                _ => {
                    let names: Vec<&str> = match root.get("nodes").map(|n| n.get_ref()) {
                        Some(Value::Table(nodes)) => {
                            nodes.keys().map(|k| k.get_ref().as_str()).collect()
                        }
                        _ => Vec::new(),
                    };
                    let help = did_you_mean(&o.target, names.iter().copied());
                    self.push(
                        Problem::new(
                            "unknown-node",
                            format!("--set {}: the graph has no node `{}`", o.text, o.target),
                            None,
                        )
                        .help(help),
                    );
                }
            }
        }
    }

    fn node_name(&mut self, name: &Key) {
        let ok = !name.get_ref().is_empty()
            && name
                .get_ref()
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
        if !ok {
            self.push(
                Problem::new(
                    "bad-node-name",
                    format!(
                        "node name `{}` may use only letters, digits, `_` and `-`",
                        name.get_ref()
                    ),
                    span_of(name),
                )
                .label("invalid name")
                .node(name.get_ref()),
            );
        }
    }

    fn node_op(&mut self, name: &Key, body: &IndexMap<Key, Node>) -> Option<&'static OpSpec> {
        let node = name.get_ref();
        let Some(op) = body.get("op") else {
            self.push(
                Problem::new(
                    "missing-op",
                    format!("node `{node}` has no `op`"),
                    span_of(name),
                )
                .label("this node needs op = \"...\"")
                .node(node)
                .help(Some("`dmdflow ops` lists the operators".into())),
            );
            return None;
        };
        let Value::String(op_name) = op.get_ref() else {
            self.push(
                Problem::new(
                    "missing-op",
                    format!(
                        "node `{node}`: `op` must be a string, found {}",
                        op.get_ref().type_name()
                    ),
                    span_of(op),
                )
                .label("expected an operator name")
                .node(node),
            );
            return None;
        };
        match registry::find(op_name) {
            Some(spec) => Some(spec),
            None => {
                let help = did_you_mean(op_name, registry::all().iter().map(|s| s.name))
                    .map(|h| format!("{h} (`dmdflow ops` lists the operators)"))
                    .or_else(|| Some("`dmdflow ops` lists the operators".into()));
                self.push(
                    Problem::new(
                        "unknown-op",
                        format!("node `{node}`: unknown operator `{op_name}`"),
                        span_of(op),
                    )
                    .label("no operator of this name")
                    .node(node)
                    .help(help),
                );
                None
            }
        }
    }

    fn node_inputs(
        &mut self,
        index: usize,
        name: &Key,
        op: Option<&'static OpSpec>,
        value: &Node,
        wires: &mut Vec<Wire>,
    ) {
        let node = name.get_ref();
        let Some(inputs) = self.table(value, &format!("`inputs` of node `{node}`")) else {
            return;
        };
        for (port, source) in inputs {
            let to_port = match op {
                Some(op) => match op.input(port.get_ref()) {
                    Some((i, _)) => Some(i),
                    None => {
                        let names: Vec<&str> = op.inputs.iter().map(|p| p.name).collect();
                        let expected = if names.is_empty() {
                            format!("operator `{}` has no inputs", op.name)
                        } else {
                            format!("inputs of `{}`: {}", op.name, names.join(", "))
                        };
                        let help = did_you_mean(port.get_ref(), names.iter().copied());
                        self.push(
                            Problem::new(
                                "unknown-port",
                                format!(
                                    "node `{node}`: operator `{}` has no input port `{}`",
                                    op.name,
                                    port.get_ref()
                                ),
                                span_of(port),
                            )
                            .label(expected)
                            .node(node)
                            .port(port.get_ref())
                            .help(help),
                        );
                        None
                    }
                },
                None => None,
            };
            let Some(wire) = self.wire(node, port, source) else {
                continue;
            };
            if let Some(to_port) = to_port {
                wires.push(Wire {
                    to_node: index,
                    to_port,
                    ..wire
                });
            }
        }
    }

    /// Reads `"node.port"` or `{ from = "node.port", policy = ..., capacity = ... }`.
    fn wire(&mut self, node: &str, port: &Key, source: &Node) -> Option<Wire> {
        let (reference, reference_span, policy, capacity) = match source.get_ref() {
            Value::String(s) => (s.clone(), span_of(source), None, None),
            Value::Table(t) => self.edge_table(node, port, t, source)?,
            other => {
                self.push(
                    Problem::new(
                        "bad-reference",
                        format!(
                            "input `{node}.{}` must be \"node.port\", found {}",
                            port.get_ref(),
                            other.type_name()
                        ),
                        span_of(source),
                    )
                    .label("expected \"node.port\"")
                    .node(node)
                    .port(port.get_ref()),
                );
                return None;
            }
        };
        let Some((from_node, from_port)) = reference.split_once('.') else {
            self.push(
                Problem::new(
                    "bad-reference",
                    format!(
                        "input `{node}.{}`: `{reference}` is not of the form \"node.port\"",
                        port.get_ref()
                    ),
                    reference_span,
                )
                .label("expected \"node.port\"")
                .node(node)
                .port(port.get_ref()),
            );
            return None;
        };
        let span = reference_span.clone().unwrap_or(COMMAND_LINE);
        Some(Wire {
            to_node: usize::MAX,
            to_port: usize::MAX,
            from_node: Spanned::new(span, from_node.to_owned()),
            from_port: from_port.to_owned(),
            span: reference_span,
            policy,
            capacity,
        })
    }

    /// `{ from = "node.port", policy = ..., capacity = ... }`: the reference (with its span),
    /// the policy and the capacity; None when `from` is missing.
    fn edge_table(
        &mut self,
        node: &str,
        port: &Key,
        t: &IndexMap<Key, Node>,
        source: &Node,
    ) -> Option<EdgeSettings> {
        let mut reference = None;
        let mut policy = None;
        let mut capacity = None;
        for (key, value) in t {
            match (key.get_ref().as_str(), value.get_ref()) {
                ("from", Value::String(s)) => reference = Some((s.clone(), span_of(value))),
                ("policy", Value::String(s)) => match s.as_str() {
                    "block" => policy = Some(EdgePolicy::Block),
                    "drop-oldest" => policy = Some(EdgePolicy::DropOldest),
                    other => {
                        let help = did_you_mean_value(other, ["block", "drop-oldest"]);
                        self.push(
                            Problem::new("edge-setting", format!("input `{node}.{}`: policy must be \"block\" or \"drop-oldest\", found \"{other}\"", port.get_ref()), span_of(value))
                                .label("unknown policy")
                                .node(node)
                                .port(port.get_ref())
                                .help(help),
                        );
                    }
                },
                ("capacity", Value::Integer(n)) if *n >= 1 => capacity = Some(*n as usize),
                (k @ ("from" | "policy" | "capacity"), found) => {
                    let expected = if k == "capacity" {
                        "a positive integer"
                    } else {
                        "a string"
                    };
                    self.push(
                        Problem::new(
                            "edge-setting",
                            format!(
                                "input `{node}.{}`: `{k}` must be {expected}, found {}",
                                port.get_ref(),
                                found.type_name()
                            ),
                            span_of(value),
                        )
                        .label(format!("expected {expected}"))
                        .node(node)
                        .port(port.get_ref()),
                    );
                }
                (other, _) => {
                    let help = did_you_mean(other, EDGE_KEYS);
                    self.push(
                        Problem::new(
                            "edge-setting",
                            format!(
                                "input `{node}.{}`: unknown edge setting `{other}`",
                                port.get_ref()
                            ),
                            span_of(key),
                        )
                        .label("expected from, policy or capacity")
                        .node(node)
                        .port(port.get_ref())
                        .help(help),
                    );
                }
            }
        }
        let Some((reference, span)) = reference else {
            self.push(
                Problem::new(
                    "edge-setting",
                    format!("input `{node}.{}` has no `from`", port.get_ref()),
                    span_of(source),
                )
                .label("expected from = \"node.port\"")
                .node(node)
                .port(port.get_ref()),
            );
            return None;
        };
        Some((reference, span, policy, capacity))
    }

    /// A node's parameters: names and types from the operator's schema, then the
    /// operator's own checks; the parameter table when all pass.
    fn node_params(
        &mut self,
        name: &Key,
        op: &'static OpSpec,
        params: &IndexMap<Key, Node>,
        ctx: &NodeContext,
    ) -> Option<toml::Value> {
        let before = self.problems.len();
        self.param_types(name, op, params);
        if self.problems.len() > before {
            return None;
        }
        let table = toml::Value::Table(
            params
                .iter()
                .map(|(k, v)| (k.get_ref().clone(), v.get_ref().to_toml()))
                .collect(),
        );
        self.operator_checks(name, op, params, &table, ctx)
            .then_some(table)
    }

    /// Unknown, mistyped and missing parameters, against the operator's schema.
    fn param_types(&mut self, name: &Key, op: &'static OpSpec, params: &IndexMap<Key, Node>) {
        let node = name.get_ref();
        let schema = ParamSchema::new(op.param_schema());
        let known = schema.names();
        for (key, value) in params {
            let param = key.get_ref().as_str();
            if !known.contains(&param) {
                let help = did_you_mean(param, known.iter().copied())
                    .or_else(|| Some(format!("`dmdflow ops {}` lists its parameters", op.name)));
                let label = if known.is_empty() {
                    format!("`{}` takes no parameters", op.name)
                } else {
                    format!("parameters of `{}`: {}", op.name, known.join(", "))
                };
                self.push(
                    Problem::new(
                        "unknown-param",
                        format!(
                            "node `{node}`: operator `{}` has no parameter `{param}`",
                            op.name
                        ),
                        span_of(key),
                    )
                    .label(label)
                    .node(node)
                    .help(help),
                );
            } else if let Err(e) = schema.check_value(param, value.get_ref()) {
                self.push(
                    Problem::new(
                        "param-type",
                        format!("node `{node}`: parameter `{param}`: {e}"),
                        span_of(value),
                    )
                    .label(e)
                    .node(node),
                );
            }
        }
        for required in schema.required() {
            if !params.contains_key(required) {
                self.push(
                    Problem::new(
                        "missing-param",
                        format!(
                            "node `{node}`: operator `{}` needs parameter `{required}`",
                            op.name
                        ),
                        span_of(name),
                    )
                    .label(format!("add {required} = ..."))
                    .node(node),
                );
            }
        }
    }

    /// The operator's own checks (ranges, files); whether they all passed.
    fn operator_checks(
        &mut self,
        name: &Key,
        op: &'static OpSpec,
        params: &IndexMap<Key, Node>,
        table: &toml::Value,
        ctx: &NodeContext,
    ) -> bool {
        let node = name.get_ref();
        let span_of_param = |param: &Option<String>| {
            param
                .as_deref()
                .map(|p| p.split(['.', '[']).next().unwrap_or(p))
                .and_then(|p| params.get(p))
                .and_then(span_of)
                .or_else(|| span_of(name))
        };
        match op.check(table.clone(), ctx) {
            Ok(problems) if problems.is_empty() => true,
            Ok(problems) => {
                for p in problems {
                    let what = p
                        .param
                        .as_deref()
                        .map(|n| format!("parameter `{n}`: "))
                        .unwrap_or_default();
                    self.push(
                        Problem::new(
                            "param-invalid",
                            format!("node `{node}`: {what}{}", p.message),
                            span_of_param(&p.param),
                        )
                        .label(p.message.clone())
                        .node(node),
                    );
                }
                false
            }
            Err(p) => {
                let what = p
                    .param
                    .as_deref()
                    .map(|n| format!("parameter `{n}`: "))
                    .unwrap_or_default();
                self.push(
                    Problem::new(
                        "param-type",
                        format!("node `{node}`: {what}{}", p.message),
                        span_of_param(&p.param),
                    )
                    .label(p.message.clone())
                    .node(node),
                );
                false
            }
        }
    }

    /// Resolves `input` and `output` to parameters that exist; with `self.bulk`, both must
    /// be given.
    fn bulk_settings(&mut self, nodes: &[NodeEntry], settings: &Settings) -> BulkParams {
        let mut resolve = |setting: &ParamSetting, which: &str| -> Option<ParamRef> {
            let Some((node, param)) = setting.text.split_once('.') else {
                self.push(
                    Problem::new(
                        "bulk-setting",
                        format!(
                            "graph setting `{which}`: `{}` is not of the form \"NODE.PARAM\"",
                            setting.text
                        ),
                        setting.span.clone(),
                    )
                    .label("expected \"NODE.PARAM\""),
                );
                return None;
            };
            let Some((_, op, _)) = nodes.iter().find(|(k, _, _)| k.get_ref() == node) else {
                let help = did_you_mean(node, nodes.iter().map(|(k, _, _)| k.get_ref().as_str()));
                self.push(
                    Problem::new(
                        "bulk-setting",
                        format!("graph setting `{which}`: the graph has no node `{node}`"),
                        setting.span.clone(),
                    )
                    .label("no such node")
                    .help(help),
                );
                return None;
            };
            let op = (*op)?;
            let schema = ParamSchema::new(op.param_schema());
            let known = schema.names();
            if !known.contains(&param) {
                let help = did_you_mean(param, known.iter().copied());
                self.push(
                    Problem::new(
                        "bulk-setting",
                        format!(
                            "graph setting `{which}`: operator `{}` of node `{node}` has no parameter `{param}`",
                            op.name
                        ),
                        setting.span.clone(),
                    )
                    .label(format!("parameters of `{}`: {}", op.name, known.join(", ")))
                    .node(node)
                    .help(help),
                );
                return None;
            }
            Some(ParamRef {
                node: node.to_owned(),
                param: param.to_owned(),
            })
        };
        let inputs: Vec<ParamRef> = settings
            .inputs
            .iter()
            .filter_map(|s| resolve(s, "input"))
            .collect();
        let output = settings.output.as_ref().and_then(|s| resolve(s, "output"));
        if self.bulk {
            let span = settings.table_span.clone().or(Some(0..0));
            if settings.inputs.is_empty() {
                self.push(
                    Problem::new(
                        "bulk-setting",
                        "a run over --inputs needs the graph to name its input parameter",
                        span.clone(),
                    )
                    .label("no `input` setting in [graph]")
                    .help(Some(
                        "add input = \"NODE.PARAM\" to [graph], e.g. input = \"log.paths\" (see schemas/graph-format.md)".into(),
                    )),
                );
            }
            if settings.output.is_none() {
                self.push(
                    Problem::new(
                        "bulk-setting",
                        "a run over --inputs needs the graph to name its output parameter",
                        span,
                    )
                    .label("no `output` setting in [graph]")
                    .help(Some(
                        "add output = \"NODE.PARAM\" to [graph], e.g. output = \"shards.path\" (see schemas/graph-format.md)".into(),
                    )),
                );
            }
        }
        BulkParams { inputs, output }
    }

    fn resolve_wires(
        &mut self,
        nodes: &[NodeEntry],
        wires: &[Wire],
        settings: &Settings,
    ) -> Vec<Option<EdgeDecl>> {
        let index: BTreeMap<&str, usize> = nodes
            .iter()
            .enumerate()
            .map(|(i, (k, _, _))| (k.get_ref().as_str(), i))
            .collect();
        wires
            .iter()
            .map(|wire| {
                let (to_name, to_op, _) = &nodes[wire.to_node];
                let to_op = (*to_op)?;
                let to_spec = &to_op.inputs[wire.to_port];
                let node = to_name.get_ref();
                let Some(&from_index) = index.get(wire.from_node.get_ref().as_str()) else {
                    let help = did_you_mean(wire.from_node.get_ref(), index.keys().copied());
                    self.push(
                        Problem::new("unknown-node", format!("input `{node}.{}` names node `{}`, which the graph does not declare", to_spec.name, wire.from_node.get_ref()), wire.span.clone())
                            .label("no such node")
                            .node(node)
                            .port(to_spec.name)
                            .help(help),
                    );
                    return None;
                };
                let (from_name, from_op, _) = &nodes[from_index];
                let from_op = (*from_op)?;
                let Some((from_port, from_spec)) = from_op.output(&wire.from_port) else {
                    let names: Vec<&str> = from_op.outputs.iter().map(|p| p.name).collect();
                    let help = closest(&wire.from_port, names.iter().copied()).map(|c| format!("did you mean `{}.{c}`?", from_name.get_ref()));
                    let label = if names.is_empty() {
                        format!("`{}` has no outputs", from_op.name)
                    } else {
                        format!("outputs of `{}` ({}): {}", from_name.get_ref(), from_op.name, names.join(", "))
                    };
                    self.push(
                        Problem::new("unknown-port", format!("input `{node}.{}`: node `{}` ({}) has no output port `{}`", to_spec.name, from_name.get_ref(), from_op.name, wire.from_port), wire.span.clone())
                            .label(label)
                            .node(node)
                            .port(to_spec.name)
                            .help(help),
                    );
                    return None;
                };
                if !to_spec.port_type.accepts(from_spec.port_type) {
                    self.push(
                        Problem::new(
                            "type-mismatch",
                            format!(
                                "input `{node}.{}` expects {}, but `{}.{}` produces {}",
                                to_spec.name, to_spec.port_type, from_name.get_ref(), from_spec.name, from_spec.port_type
                            ),
                            wire.span.clone(),
                        )
                        .label(format!("expected {}, found {}", to_spec.port_type, from_spec.port_type))
                        .node(node)
                        .port(to_spec.name),
                    );
                    return None;
                }
                let (default_policy, default_capacity) = settings.mode.default_edge();
                let policy = wire.policy.unwrap_or(default_policy);
                let capacity = wire.capacity.or(settings.capacity).unwrap_or(match policy {
                    EdgePolicy::Block => default_capacity.max(1),
                    EdgePolicy::DropOldest => 1,
                });
                Some(EdgeDecl { from_node: from_index, from_port, to_node: wire.to_node, to_port: wire.to_port, policy, capacity })
            })
            .collect()
    }

    fn unconnected_inputs(&mut self, nodes: &[NodeEntry], wires: &[Wire]) {
        for (index, (name, op, _)) in nodes.iter().enumerate() {
            let Some(op) = op else { continue };
            let any_wired = wires.iter().any(|w| w.to_node == index);
            if !op.inputs.is_empty() && op.inputs.iter().all(|p| !p.required) && !any_wired {
                let names: Vec<String> = op
                    .inputs
                    .iter()
                    .map(|p| format!("{} ({})", p.name, p.port_type))
                    .collect();
                self.push(
                    Problem::new(
                        "unconnected-input",
                        format!(
                            "node `{}`: none of its inputs is connected; connect one of {}",
                            name.get_ref(),
                            names.join(", ")
                        ),
                        span_of(name),
                    )
                    .label("needs at least one input")
                    .node(name.get_ref()),
                );
            }
            for (port_index, port) in op.inputs.iter().enumerate() {
                let wired = wires
                    .iter()
                    .any(|w| w.to_node == index && w.to_port == port_index);
                if !port.required || wired {
                    continue;
                }
                let candidates: Vec<String> = nodes
                    .iter()
                    .filter(|(other, _, _)| other.get_ref() != name.get_ref())
                    .filter_map(|(other, other_op, _)| Some((other, (*other_op)?)))
                    .flat_map(|(other, other_op)| {
                        other_op
                            .outputs
                            .iter()
                            .filter(|out| port.port_type.accepts(out.port_type))
                            .map(move |out| format!("{}.{}", other.get_ref(), out.name))
                    })
                    .collect();
                let help = match candidates.first() {
                    Some(c) => Some(format!("connect it: inputs.{} = \"{c}\"", port.name)),
                    None if port.port_type == PortType::Any => {
                        Some("no other node in this graph has outputs".to_owned())
                    }
                    None => Some(format!("no node in this graph produces {}", port.port_type)),
                };
                self.push(
                    Problem::new(
                        "unconnected-input",
                        format!(
                            "node `{}`: required input `{}` ({}) is not connected",
                            name.get_ref(),
                            port.name,
                            port.port_type
                        ),
                        span_of(name),
                    )
                    .label(format!("needs inputs.{} = \"node.port\"", port.name))
                    .node(name.get_ref())
                    .port(port.name)
                    .help(help),
                );
            }
        }
    }

    /// Kahn's algorithm; a cycle is reported once, at the wire that closes it.
    fn topological_order(
        &mut self,
        nodes: &[NodeEntry],
        wires: &[Wire],
        edges: &[Option<EdgeDecl>],
    ) -> Option<Vec<usize>> {
        let n = nodes.len();
        let mut consumers: Vec<Vec<usize>> = vec![Vec::new(); n];
        let mut pending = vec![0usize; n];
        for edge in edges.iter().flatten() {
            consumers[edge.from_node].push(edge.to_node);
            pending[edge.to_node] += 1;
        }
        let mut ready: Vec<usize> = (0..n).filter(|&i| pending[i] == 0).rev().collect();
        let mut order = Vec::with_capacity(n);
        while let Some(i) = ready.pop() {
            order.push(i);
            for &c in &consumers[i] {
                pending[c] -= 1;
                if pending[c] == 0 {
                    ready.push(c);
                }
            }
        }
        if order.len() == n {
            return Some(order);
        }
        // Walk producers back from a node left over until one repeats: that is a cycle.
        let stuck = (0..n).find(|&i| pending[i] > 0)?;
        let producer_of = |i: usize| {
            edges.iter().zip(wires).find_map(|(e, w)| match e {
                Some(e) if e.to_node == i && pending[e.from_node] > 0 => Some((e.from_node, w)),
                _ => None,
            })
        };
        let mut path = vec![stuck];
        let mut current = stuck;
        let closing_wire = loop {
            let (from, wire) = producer_of(current)?;
            if let Some(pos) = path.iter().position(|&p| p == from) {
                path.drain(..pos);
                break wire;
            }
            path.push(from);
            current = from;
        };
        path.reverse();
        let mut names: Vec<&str> = path
            .iter()
            .map(|&i| nodes[i].0.get_ref().as_str())
            .collect();
        names.push(names[0]);
        let to = nodes[closing_wire.to_node].0.get_ref();
        self.push(
            Problem::new(
                "cycle",
                format!("the graph has a cycle: {}", names.join(" -> ")),
                closing_wire.span.clone(),
            )
            .label("this input closes the cycle")
            .node(to)
            .help(Some(
                "a dataflow graph must be acyclic; remove one of these inputs".into(),
            )),
        );
        None
    }
}
