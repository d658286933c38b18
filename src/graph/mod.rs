//! Graph files: parsing the TOML (with spans), validating it against the operator
//! declarations into a typed [`Graph`], and drawing it.
//!
//! The file format is documented in `schemas/graph-format.md`.

pub mod diagnostic;
pub mod dot;
mod validate;

use std::path::{Path, PathBuf};

use serde::Serialize;

/// TOML with spans and the did-you-mean helper sit below `operator`, which checks
/// parameters with them; graph files are their main user.
pub use crate::operator::Mode;
pub use crate::{hint, spanned};
pub use diagnostic::{GraphReport, Problem};
pub use validate::{validate, validate_as};

use crate::operator::OpSpec;
use crate::transport::EdgePolicy;

/// A checked graph: every operator known, every port wired to a port of its type, no cycle,
/// every parameter of the right type.
#[derive(Debug)]
pub struct Graph {
    pub path: PathBuf,
    pub name: String,
    pub mode: Mode,
    pub seed: u64,
    /// `[graph] workers`: how many workers run each per-frame node (0: the machine's
    /// cores); None: the mode's default. A run setting, not part of what the outputs are
    /// made of, so `describe` leaves it out.
    pub workers: Option<usize>,
    /// `[graph] on_interrupt = "end"`: Ctrl-C ends the sources' streams as if they had run
    /// out, and the run completes and commits its outputs (a recording's stop key); by
    /// default an interrupted run keeps them as `.partial`.
    pub interrupt_ends: bool,
    /// The parameters a bulk run sets per input (`[graph] input` and `output`).
    pub bulk: BulkParams,
    /// Values [`describe`](Graph::describe) records in place of the ones the run uses. A
    /// bulk run sets each input's paths absolute and records the input by its name and the
    /// output by its path relative to the output folder, so what its outputs say about
    /// themselves names no folder of the machine: a moved output folder resumes and merges
    /// as before. Empty outside bulk runs.
    pub described_as: Vec<(ParamRef, toml::Value)>,
    pub nodes: Vec<NodeDecl>,
    /// Where the nodes run (`process` on a node; `schemas/graph-format.md`): at least one,
    /// the default process `main` when no node names one. A run setting like `workers`:
    /// `dmdflow run` runs every node in one process whatever the placement (`--process NAME`
    /// and `dmdflow up` run them apart), and `describe` leaves it out, so placement never
    /// changes what the outputs are made of.
    pub processes: Vec<Process>,
    pub edges: Vec<EdgeDecl>,
    /// Node indices in an order where every producer comes before its consumers.
    pub order: Vec<usize>,
}

/// A node's parameter, named by `NODE.PARAM` in a graph setting.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParamRef {
    pub node: String,
    pub param: String,
}

impl std::fmt::Display for ParamRef {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}.{}", self.node, self.param)
    }
}

/// Which parameters take the input file and the output path when the graph runs over many
/// inputs; empty / None where the graph does not say.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct BulkParams {
    pub inputs: Vec<ParamRef>,
    pub output: Option<ParamRef>,
}

#[derive(Debug, Clone)]
pub struct NodeDecl {
    pub name: String,
    pub op: &'static OpSpec,
    /// The parameters as a TOML table, already known to deserialize into the op's config.
    pub params: toml::Value,
    /// The node's own `workers` setting, over the graph's.
    pub workers: Option<usize>,
    /// Index into [`Graph::processes`] of the process it runs in.
    pub process: usize,
}

/// A process of the graph and the nodes placed in it (indices into [`Graph::nodes`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Process {
    pub name: String,
    pub nodes: Vec<usize>,
    /// How `dmdflow up` supervises it (`[processes.NAME]`).
    pub supervision: Supervision,
}

/// What `dmdflow up` does when a process of the graph exits (`schemas/graph-format.md`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Supervision {
    pub restart: Restart,
    /// Restarts allowed in all (after a failure each); then its failure is the run's.
    pub max_restarts: u64,
    /// Wait before each restart, doubled after each one.
    pub backoff_ms: u64,
    /// How long a started process has to build and start its nodes and open its edges.
    pub health_timeout_ms: u64,
}

/// The restart policy of a process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Restart {
    /// An exit of the process, whatever its code, is final.
    Never,
    /// A failure (an exit code other than 0, or a signal) restarts it, up to `max_restarts`.
    OnFailure,
}

impl Default for Supervision {
    fn default() -> Self {
        Supervision {
            restart: Restart::Never,
            max_restarts: 3,
            backoff_ms: 200,
            health_timeout_ms: 30_000,
        }
    }
}

impl Graph {
    /// Whether nodes are placed in more than one process.
    pub fn is_placed(&self) -> bool {
        self.processes.len() > 1
    }

    /// SHA-256 (hex) of what every process of a placed graph must agree on: the description
    /// (operators, wiring, parameters after `--set`, seed), where each node runs, each
    /// edge's policy and capacity, and the dmdflow version. Names the graph's edges between
    /// processes (`transport::shm::edge`), so two graphs, or one file run with other
    /// parameters, never share an edge. Supervision settings are left out: they change how
    /// processes are restarted, not what crosses.
    pub fn fingerprint(&self) -> String {
        use sha2::Digest;
        let placement: Vec<&str> = self
            .nodes
            .iter()
            .map(|n| self.processes[n.process].name.as_str())
            .collect();
        let text = serde_json::json!({
            "dmdflow": env!("CARGO_PKG_VERSION"),
            "graph": self.describe(),
            "placement": placement,
            "edges": self.edges,
        })
        .to_string();
        crate::output::hex(&sha2::Sha256::digest(text.as_bytes()))
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct EdgeDecl {
    pub from_node: usize,
    pub from_port: usize,
    pub to_node: usize,
    pub to_port: usize,
    pub policy: EdgePolicy,
    pub capacity: usize,
}

impl Graph {
    /// The wiring operators may plan around when they are built (`operator::wiring`).
    pub fn wiring(&self) -> crate::operator::wiring::Wiring {
        use crate::operator::wiring::{WiredNode, Wiring};
        let nodes = self
            .nodes
            .iter()
            .map(|n| WiredNode {
                name: n.name.clone(),
                op: n.op,
                params: n.params.clone(),
            })
            .collect();
        let edges = self
            .edges
            .iter()
            .filter_map(|e| {
                let port = self.nodes.get(e.from_node)?.op.outputs.get(e.from_port)?;
                Some((e.from_node, port.name, e.to_node))
            })
            .collect();
        Wiring::new(nodes, edges)
    }

    /// The folder relative parameter paths resolve against.
    pub fn dir(&self) -> PathBuf {
        graph_dir(&self.path)
    }

    /// The graph as JSON: name, file name, mode, seed, and every node's operator, inputs and
    /// parameters (after overrides, and with [`described_as`](Graph::described_as) in place
    /// of the values it names), in file order. No absolute paths but those a user gave, so
    /// it is the same on every machine.
    pub fn describe(&self) -> serde_json::Value {
        let nodes: Vec<serde_json::Value> = self
            .nodes
            .iter()
            .enumerate()
            .map(|(i, n)| {
                let inputs: serde_json::Map<String, serde_json::Value> = self
                    .edges
                    .iter()
                    .filter(|e| e.to_node == i)
                    .map(|e| {
                        let from = &self.nodes[e.from_node];
                        (n.op.inputs[e.to_port].name.to_owned(), serde_json::json!(format!("{}.{}", from.name, from.op.outputs[e.from_port].name)))
                    })
                    .collect();
                let mut params = n.params.clone();
                if let Some(table) = params.as_table_mut() {
                    for (p, value) in self.described_as.iter().filter(|(p, _)| p.node == n.name) {
                        table.insert(p.param.clone(), value.clone());
                    }
                }
                serde_json::json!({"name": n.name, "op": n.op.name, "params": params, "inputs": inputs})
            })
            .collect();
        serde_json::json!({
            "name": self.name,
            "file": self.path.file_name().map(|f| f.to_string_lossy().into_owned()),
            "mode": self.mode.name(),
            "seed": self.seed,
            "nodes": nodes,
        })
    }

    pub fn connected_inputs(&self, node: usize) -> Vec<&'static str> {
        let op = self.nodes[node].op;
        self.edges
            .iter()
            .filter(|e| e.to_node == node)
            .map(|e| op.inputs[e.to_port].name)
            .collect()
    }

    pub fn edge_label(&self, edge: &EdgeDecl) -> String {
        let from = &self.nodes[edge.from_node];
        let to = &self.nodes[edge.to_node];
        format!(
            "{}.{} -> {}.{}",
            from.name,
            from.op.outputs[edge.from_port].name,
            to.name,
            to.op.inputs[edge.to_port].name
        )
    }
}

fn graph_dir(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// A `--set target.key=value` override from the command line.
#[derive(Debug, Clone, PartialEq)]
pub struct Override {
    /// A node name, or `graph` for the graph settings.
    pub target: String,
    pub key: String,
    pub value: toml::Value,
    /// The text as given, for diagnostics.
    pub text: String,
}

/// A `--set` that is not `node.param=value`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum OverrideError {
    #[error("`{text}` is not of the form node.param=value")]
    NoValue { text: String },
    #[error("`{lhs}` is not of the form node.param")]
    NoParam { lhs: String },
}

impl Override {
    /// Parses `node.param=value`; the value is TOML (`3`, `true`, `"x"`, `[1, 2]`) or else a
    /// bare string.
    pub fn parse(text: &str) -> Result<Override, OverrideError> {
        let (lhs, rhs) = text.split_once('=').ok_or_else(|| OverrideError::NoValue {
            text: text.to_owned(),
        })?;
        let (target, key) = lhs
            .trim()
            .split_once('.')
            .ok_or_else(|| OverrideError::NoParam {
                lhs: lhs.to_owned(),
            })?;
        let rhs = rhs.trim();
        let value = toml::from_str::<toml::Table>(&format!("v = {rhs}"))
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(rhs.to_owned()));
        Ok(Override {
            target: target.to_owned(),
            key: key.to_owned(),
            value,
            text: text.to_owned(),
        })
    }
}

/// Reads, parses and validates a graph file.
pub fn load(path: &Path, overrides: &[Override]) -> Result<Graph, GraphReport> {
    load_as(path, overrides, false)
}

/// As [`load`], for a run over many inputs: the graph must name its input and output
/// parameters. With `first_input`, the graph is checked as it runs: its input parameters
/// set to that input and its output into `out_dir`, so the file's placeholder input (which
/// `--inputs` replaces) need not exist.
pub fn load_for_bulk(
    path: &Path,
    overrides: &[Override],
    first_input: Option<(&Path, &Path)>,
) -> Result<Graph, GraphReport> {
    let mut all = overrides.to_vec();
    if let Some((input, out_dir)) = first_input {
        all.extend(bulk_template_overrides(path, input, out_dir));
    }
    load_as(path, &all, true)
}

/// The overrides a bulk run gives its graph for one input, read from the file's `[graph]`
/// `input` and `output` settings as written (a list parameter gets a one-path list; the
/// output keeps its file name, for its extension, inside `out_dir`). Settings that do not
/// resolve give nothing here; validation reports them.
fn bulk_template_overrides(path: &Path, input: &Path, out_dir: &Path) -> Vec<Override> {
    let Some(root) = std::fs::read_to_string(path)
        .ok()
        .and_then(|text| text.parse::<toml::Table>().ok())
    else {
        return Vec::new();
    };
    let param = |text: &str| -> Option<(String, String, Option<toml::Value>)> {
        let (node, key) = text.split_once('.')?;
        let value = root
            .get("nodes")
            .and_then(|n| n.get(node))
            .and_then(|n| n.get(key))
            .cloned();
        Some((node.to_owned(), key.to_owned(), value))
    };
    let settings = root.get("graph");
    let inputs: Vec<String> = match settings.and_then(|g| g.get("input")) {
        Some(toml::Value::String(s)) => vec![s.clone()],
        Some(toml::Value::Array(a)) => a
            .iter()
            .filter_map(|v| v.as_str().map(String::from))
            .collect(),
        _ => Vec::new(),
    };
    let mut out = Vec::new();
    let input_text = input.to_string_lossy().into_owned();
    for text in &inputs {
        let Some((node, key, value)) = param(text) else {
            continue;
        };
        let path_value = toml::Value::String(input_text.clone());
        let value = match value {
            Some(toml::Value::Array(_)) => toml::Value::Array(vec![path_value]),
            _ => path_value,
        };
        out.push(Override {
            text: format!("{text}={input_text}"),
            target: node,
            key,
            value,
        });
    }
    if let Some((node, key, value)) = settings
        .and_then(|g| g.get("output"))
        .and_then(|o| o.as_str())
        .and_then(param)
    {
        let name = value
            .as_ref()
            .and_then(|v| v.as_str())
            .and_then(|p| Path::new(p).file_name().map(|n| n.to_os_string()))
            .unwrap_or_else(|| "output".into());
        let out_path = out_dir.join(name).to_string_lossy().into_owned();
        out.push(Override {
            text: format!("{node}.{key}={out_path}"),
            target: node,
            key,
            value: toml::Value::String(out_path),
        });
    }
    out
}

fn load_as(path: &Path, overrides: &[Override], bulk: bool) -> Result<Graph, GraphReport> {
    let display = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| GraphReport {
        path: display.clone(),
        text: "".into(),
        problems: vec![Problem::new(
            "unreadable",
            format!("cannot read the graph file: {e}"),
            None,
        )],
    })?;
    validate_as(&display, &text, path, overrides, bulk)
}

#[cfg(test)]
mod tests {
    use super::Override;

    #[test]
    fn parses_overrides_as_toml_or_string() {
        let o = Override::parse("decode.width=256").unwrap();
        assert_eq!((o.target.as_str(), o.key.as_str()), ("decode", "width"));
        assert_eq!(o.value, toml::Value::Integer(256));
        let o = Override::parse("src.path=logs/a.mcap").unwrap();
        assert_eq!(o.value, toml::Value::String("logs/a.mcap".into()));
        assert!(Override::parse("nodot=1").is_err());
    }
}
