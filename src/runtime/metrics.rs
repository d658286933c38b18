//! What a run reports at its end: per node items in and out, busy time, skips, and per input
//! edge deliveries and drops; written as JSON by `--metrics`.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::graph::Mode;
use crate::operator::{Outcome, Written};
use crate::transport::{EdgePolicy, Skipped, Stamp};

#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    pub graph: String,
    pub mode: Mode,
    pub outcome: Outcome,
    pub elapsed_secs: f64,
    pub nodes: Vec<NodeMetrics>,
    pub written: Vec<Written>,
    /// The first node that failed, and why.
    pub failure: Option<NodeFailure>,
    /// Later failures, usually consequences of the first.
    pub other_failures: Vec<NodeFailure>,
    /// What a complete run must say loudly (most input filtered, nothing written).
    pub warnings: Vec<RunWarning>,
}

/// Something a finished run says loudly, with what to change.
#[derive(Debug, Clone, Serialize)]
pub struct RunWarning {
    /// The node it concerns (empty for the run as a whole).
    pub node: String,
    pub message: String,
    pub hint: String,
}

/// Why a node failed: its message for people, its causes one by one, and the error itself
/// for callers that look for a particular cause (`error.downcast_ref`).
#[derive(Debug, Clone, Serialize)]
pub struct NodeFailure {
    pub node: String,
    pub op: String,
    /// The whole chain on one line, each fact once.
    pub message: String,
    /// The error, then each of its sources in turn.
    pub causes: Vec<String>,
    #[serde(skip)]
    pub error: std::sync::Arc<dyn std::error::Error + Send + Sync>,
}

impl NodeFailure {
    pub fn new(node: &str, op: &str, error: crate::operator::BoxError) -> NodeFailure {
        let error: std::sync::Arc<dyn std::error::Error + Send + Sync> = error.into();
        let mut causes = Vec::new();
        let mut next: Option<&(dyn std::error::Error + 'static)> = Some(error.as_ref());
        while let Some(cause) = next {
            causes.push(cause.to_string());
            next = cause.source();
        }
        NodeFailure {
            node: node.to_owned(),
            op: op.to_owned(),
            message: super::error_chain(error.as_ref()),
            causes,
            error,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct NodeMetrics {
    pub node: String,
    pub op: String,
    pub items_in: u64,
    /// Of those, items whose pixels were read in place from another process's shared memory
    /// (zero-copy: nothing on the way copied them).
    pub items_in_shared_memory: u64,
    pub items_out: u64,
    /// Workers the node ran on: more than one for a per-frame node only.
    pub workers: usize,
    /// Time inside the operator's own code, excluding waits on full output edges; for a
    /// per-frame node on several workers, the sum over its workers.
    pub busy_secs: f64,
    /// Time waiting for consumers to take output (backpressure).
    pub blocked_secs: f64,
    pub skipped: BTreeMap<String, Skipped>,
    /// Items left out by the graph's configuration, by reason (not data loss).
    pub filtered: BTreeMap<String, u64>,
    /// Seconds the operator spent in named parts of its busy time (e.g. `network`).
    pub timings_secs: BTreeMap<String, f64>,
    pub inputs: Vec<EdgeMetrics>,
    /// With `--stamp-frames`: when the node took and sent on each frame (wall clock).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub stamps: Vec<Stamp>,
}

#[derive(Debug, Clone, Serialize)]
pub struct EdgeMetrics {
    pub port: String,
    pub from: String,
    pub policy: EdgePolicy,
    pub capacity: usize,
    pub delivered: u64,
    pub dropped: u64,
}

impl RunReport {
    pub fn skipped_total(&self) -> u64 {
        self.nodes
            .iter()
            .flat_map(|n| n.skipped.values())
            .map(|s| s.count)
            .sum()
    }

    pub fn dropped_total(&self) -> u64 {
        self.nodes
            .iter()
            .flat_map(|n| &n.inputs)
            .map(|e| e.dropped)
            .sum()
    }

    /// Whether data was lost: any skip, or any drop in an offline graph (online graphs drop
    /// stale frames by design; their drops are reported, not treated as loss).
    pub fn lost_data(&self) -> bool {
        self.skipped_total() > 0 || (self.mode == Mode::Offline && self.dropped_total() > 0)
    }

    /// Whether the run had outputs and wrote no item to any of them: not a success, whatever
    /// else the run did.
    pub fn wrote_nothing(&self) -> bool {
        !self.written.is_empty() && self.written.iter().all(|w| w.items == 0)
    }

    /// What a finished run must say loudly: nodes whose filters removed most of their input
    /// (with the operator's own hint for the main reason), and a run that wrote nothing
    /// (with the first node that emitted nothing).
    pub fn warnings(&self) -> Vec<RunWarning> {
        let mut warnings = Vec::new();
        for n in &self.nodes {
            let filtered: u64 = n.filtered.values().sum();
            // Items the node considered: its inputs, or for a node that filters what it would
            // emit (perturb-sample leaving out views for label), its outputs and those.
            let considered = n.items_in.max(n.items_out + filtered);
            if n.items_in == 0 || filtered * 2 <= considered {
                continue;
            }
            let Some((main, _)) = n.filtered.iter().max_by_key(|(_, count)| **count) else {
                continue;
            };
            let reasons: Vec<String> = n
                .filtered
                .iter()
                .map(|(reason, count)| format!("{count} x {reason}"))
                .collect();
            let hint = crate::ops::registry::find(&n.op)
                .and_then(|spec| spec.filters.iter().find(|f| f.reason == main))
                .map_or("see the operator's parameters (`dmdflow ops`)", |f| f.hint);
            warnings.push(RunWarning {
                node: n.node.clone(),
                message: format!(
                    "node `{}` ({}) filtered {filtered} of its {} items ({})",
                    n.node,
                    n.op,
                    considered,
                    reasons.join(", ")
                ),
                hint: hint.to_owned(),
            });
        }
        if self.wrote_nothing() {
            let paths: Vec<String> = self
                .written
                .iter()
                .map(|w| w.path.display().to_string())
                .collect();
            let silent = self
                .nodes
                .iter()
                .find(|n| n.items_in > 0 && n.items_out == 0);
            let (node, hint) = match silent {
                Some(n) => (
                    n.node.clone(),
                    format!(
                        "node `{}` ({}) took {} items and emitted none; see its filtered and skipped counts above",
                        n.node, n.op, n.items_in
                    ),
                ),
                None => (
                    String::new(),
                    "no input reached the outputs: check the source's paths and topics".to_owned(),
                ),
            };
            warnings.push(RunWarning {
                node,
                message: format!(
                    "the run wrote nothing: no item in {} (exit code 4)",
                    paths.join(", ")
                ),
                hint,
            });
        }
        warnings
    }

    /// A table of the nodes for the terminal.
    pub fn render_table(&self) -> String {
        let mut out = format!(
            "{:<16} {:<14} {:>9} {:>9} {:>9} {:>9} {:>8} {:>8}\n",
            "node", "op", "in", "out", "busy s", "blocked s", "dropped", "skipped"
        );
        for n in &self.nodes {
            let dropped: u64 = n.inputs.iter().map(|e| e.dropped).sum();
            let skipped: u64 = n.skipped.values().map(|s| s.count).sum();
            out.push_str(&format!(
                "{:<16} {:<14} {:>9} {:>9} {:>9.3} {:>9.3} {:>8} {:>8}\n",
                n.node,
                n.op,
                n.items_in,
                n.items_out,
                n.busy_secs,
                n.blocked_secs,
                dropped,
                skipped
            ));
        }
        for n in &self.nodes {
            for (part, secs) in &n.timings_secs {
                out.push_str(&format!(
                    "{}: {secs:.3} s of {:.3} s busy in {part}\n",
                    n.node, n.busy_secs
                ));
            }
            for (reason, count) in &n.filtered {
                out.push_str(&format!("filtered by {}: {count} x {reason}\n", n.node));
            }
            for (reason, s) in &n.skipped {
                out.push_str(&format!(
                    "skipped by {}: {} x {reason} (first: {})\n",
                    n.node, s.count, s.first
                ));
            }
        }
        out
    }
}
