//! Placement: which process each node runs in. A node names its `process`; nodes that name
//! none share the default process. `[processes.NAME]` tables describe processes. Checked here:
//! names, a declared process no node runs in, an edge between processes whose frame kind has
//! no shared-memory form, and a cycle through processes (the process graph must be a DAG
//! even where the node graph is one, so a process's inputs never wait on its own outputs);
//! and each process's supervision settings for `dmdflow up` (restart policy, restarts,
//! backoff, health timeout).

use super::*;
use crate::frame::FrameKind;
use crate::graph::{Process, Restart, Supervision};

/// The process of nodes that name none.
pub const DEFAULT_PROCESS: &str = "main";

/// Frame kinds an edge between processes can carry: the ones the shared-memory sample
/// format has a form for (`schemas/live.md`).
pub const CROSSING_KINDS: [FrameKind; 4] = [
    FrameKind::CompressedImage,
    FrameKind::Image,
    FrameKind::Pose,
    FrameKind::Action,
];

/// Keys a `[processes.NAME]` table may hold.
const PROCESS_KEYS: [&str; 5] = [
    "description",
    "restart",
    "max_restarts",
    "backoff_ms",
    "health_timeout_ms",
];

/// A `[processes.NAME]` table as declared: its name, where, and its supervision settings.
pub(super) struct DeclaredProcess {
    pub name: String,
    pub span: Option<Range<usize>>,
    pub supervision: Supervision,
}

/// A node's `process` setting as written.
pub(super) struct ProcessSetting {
    pub name: String,
}

impl Validator {
    /// A node's own `process`: the name of the process it runs in.
    pub(super) fn node_process_setting(&mut self, index: usize, name: &Key, value: &Node) {
        let Value::String(process) = value.get_ref() else {
            let message = format!(
                "node `{}`: `process` expects a process name, found {}",
                name.get_ref(),
                value.get_ref().type_name()
            );
            self.push(
                Problem::new("setting-type", message, span_of(value))
                    .label("expected a string")
                    .node(name.get_ref()),
            );
            return;
        };
        if !is_process_name(process) {
            self.push(
                Problem::new(
                    "bad-process-name",
                    format!(
                        "node `{}`: process name `{process}` may use only letters, digits, `_` and `-`",
                        name.get_ref()
                    ),
                    span_of(value),
                )
                .label("invalid name")
                .node(name.get_ref()),
            );
            return;
        }
        self.node_process[index] = Some(ProcessSetting {
            name: process.clone(),
        });
    }

    /// The `[processes]` section: each table's name and keys.
    pub(super) fn declared_processes(&mut self, section: &Node) -> Vec<DeclaredProcess> {
        let Some(table) = self.table(section, "`processes`") else {
            return Vec::new();
        };
        let mut declared = Vec::new();
        for (name, body) in table {
            if !is_process_name(name.get_ref()) {
                self.push(
                    Problem::new(
                        "bad-process-name",
                        format!(
                            "process name `{}` may use only letters, digits, `_` and `-`",
                            name.get_ref()
                        ),
                        span_of(name),
                    )
                    .label("invalid name"),
                );
                continue;
            }
            let what = format!("process `{}`", name.get_ref());
            let mut supervision = Supervision::default();
            if let Some(keys) = self.table(body, &what) {
                for (key, value) in keys {
                    if PROCESS_KEYS.contains(&key.get_ref().as_str()) {
                        self.supervision_setting(name.get_ref(), key, value, &mut supervision);
                    } else {
                        self.push(
                            Problem::new(
                                "unknown-setting",
                                format!(
                                    "process `{}`: unknown setting `{}`",
                                    name.get_ref(),
                                    key.get_ref()
                                ),
                                span_of(key),
                            )
                            .label(format!("expected one of: {}", PROCESS_KEYS.join(", ")))
                            .help(did_you_mean(key.get_ref(), PROCESS_KEYS)),
                        );
                    }
                }
            }
            declared.push(DeclaredProcess {
                name: name.get_ref().clone(),
                span: span_of(name),
                supervision,
            });
        }
        declared
    }

    /// One supervision setting of process `process` (`description` is free text).
    fn supervision_setting(
        &mut self,
        process: &str,
        key: &Key,
        value: &Node,
        supervision: &mut Supervision,
    ) {
        let found = value.get_ref();
        let bad = |expected: &str| {
            Problem::new(
                "setting-type",
                format!(
                    "process `{process}`: `{}` expects {expected}, found {}",
                    key.get_ref(),
                    found.type_name()
                ),
                span_of(value),
            )
            .label(format!("expected {expected}"))
        };
        // A u64 of milliseconds or restarts; negative numbers are refused, not wrapped.
        let count = |v: &Value| match v {
            Value::Integer(n) if *n >= 0 => Some(*n as u64),
            _ => None,
        };
        match (key.get_ref().as_str(), found) {
            ("description", Value::String(_)) => {}
            ("description", _) => self.push(bad("a string")),
            ("restart", Value::String(s)) => match s.as_str() {
                "never" => supervision.restart = Restart::Never,
                "on-failure" => supervision.restart = Restart::OnFailure,
                other => {
                    let message = format!(
                        "process `{process}`: `restart` expects \"never\" or \"on-failure\", found \"{other}\""
                    );
                    self.push(
                        Problem::new("setting-type", message, span_of(value))
                            .label("unknown restart policy")
                            .help(did_you_mean_value(other, ["never", "on-failure"])),
                    );
                }
            },
            ("restart", _) => self.push(bad("\"never\" or \"on-failure\"")),
            ("max_restarts", v) => match count(v) {
                Some(n) => supervision.max_restarts = n,
                None => self.push(bad("a non-negative integer")),
            },
            ("backoff_ms", v) => match count(v) {
                Some(n) => supervision.backoff_ms = n,
                None => self.push(bad("a non-negative integer (milliseconds)")),
            },
            ("health_timeout_ms", v) => match count(v) {
                Some(n) if n > 0 => supervision.health_timeout_ms = n,
                _ => self.push(bad("a positive integer (milliseconds)")),
            },
            _ => {}
        }
    }

    /// The processes and each node's process, checked against the edges.
    pub(super) fn placement(
        &mut self,
        nodes: &[NodeEntry],
        declared: &[DeclaredProcess],
        wires: &[Wire],
        edges: &[Option<EdgeDecl>],
    ) -> (Vec<Process>, Vec<usize>) {
        let mut processes: Vec<Process> = Vec::new();
        let mut node_process = Vec::with_capacity(nodes.len());
        for index in 0..nodes.len() {
            let name = self.node_process[index]
                .as_ref()
                .map_or(DEFAULT_PROCESS, |p| p.name.as_str());
            let at = match processes.iter().position(|p| p.name == name) {
                Some(at) => at,
                None => {
                    let supervision = declared
                        .iter()
                        .find(|d| d.name == name)
                        .map_or_else(Supervision::default, |d| d.supervision.clone());
                    processes.push(Process {
                        name: name.to_owned(),
                        nodes: Vec::new(),
                        supervision,
                    });
                    processes.len() - 1
                }
            };
            processes[at].nodes.push(index);
            node_process.push(at);
        }
        for DeclaredProcess { name, span, .. } in declared {
            if !processes.iter().any(|p| &p.name == name) {
                self.push(
                    Problem::new(
                        "empty-process",
                        format!("process `{name}` has no nodes"),
                        span.clone(),
                    )
                    .label("no node names this process")
                    .help(Some(format!(
                        "give a node `process = \"{name}\"`, or remove the table"
                    ))),
                );
            }
        }
        self.crossing_edges(nodes, &node_process, &processes, wires, edges);
        self.process_cycle(&node_process, &processes, wires, edges);
        (processes, node_process)
    }

    /// Every edge between two processes must carry a kind with a shared-memory form.
    fn crossing_edges(
        &mut self,
        nodes: &[NodeEntry],
        node_process: &[usize],
        processes: &[Process],
        wires: &[Wire],
        edges: &[Option<EdgeDecl>],
    ) {
        for (edge, wire) in edges.iter().zip(wires) {
            let Some(edge) = edge else { continue };
            if node_process[edge.from_node] == node_process[edge.to_node] {
                continue;
            }
            let Some(from_op) = nodes[edge.from_node].1 else {
                continue;
            };
            let port = &from_op.outputs[edge.from_port];
            let crosses =
                matches!(port.port_type, PortType::Kind(k) if CROSSING_KINDS.contains(&k));
            if crosses {
                continue;
            }
            let to = nodes[edge.to_node].0.get_ref();
            let kinds: Vec<String> = CROSSING_KINDS.iter().map(|k| k.to_string()).collect();
            self.push(
                Problem::new(
                    "edge-cannot-cross",
                    format!(
                        "input `{to}.{}` joins process `{}` to process `{}`, but {} frames cannot cross a process: only {} can",
                        nodes[edge.to_node].1.map_or("?", |op| op.inputs[edge.to_port].name),
                        processes[node_process[edge.from_node]].name,
                        processes[node_process[edge.to_node]].name,
                        port.port_type,
                        kinds.join(", ")
                    ),
                    wire.span.clone(),
                )
                .label(format!("{} from another process", port.port_type))
                .node(to)
                .help(Some(format!(
                    "put `{}` and `{to}` in the same process",
                    nodes[edge.from_node].0.get_ref()
                ))),
            );
        }
    }

    /// The processes joined by their edges must have no cycle.
    fn process_cycle(
        &mut self,
        node_process: &[usize],
        processes: &[Process],
        wires: &[Wire],
        edges: &[Option<EdgeDecl>],
    ) {
        let n = processes.len();
        let mut feeds = vec![std::collections::BTreeSet::new(); n];
        for edge in edges.iter().flatten() {
            let (a, b) = (node_process[edge.from_node], node_process[edge.to_node]);
            if a != b {
                feeds[a].insert(b);
            }
        }
        let mut pending = vec![0usize; n];
        for targets in &feeds {
            for &b in targets {
                pending[b] += 1;
            }
        }
        let mut ready: Vec<usize> = (0..n).filter(|&p| pending[p] == 0).collect();
        let mut done = 0;
        while let Some(p) = ready.pop() {
            done += 1;
            for &b in &feeds[p] {
                pending[b] -= 1;
                if pending[b] == 0 {
                    ready.push(b);
                }
            }
        }
        if done == n {
            return;
        }
        let in_cycle: Vec<&str> = (0..n)
            .filter(|&p| pending[p] > 0)
            .map(|p| processes[p].name.as_str())
            .collect();
        // Point at the first edge into a process left in the cycle.
        let span = edges.iter().zip(wires).find_map(|(e, w)| match e {
            Some(e)
                if node_process[e.from_node] != node_process[e.to_node]
                    && pending[node_process[e.to_node]] > 0 =>
            {
                Some(w.span.clone())
            }
            _ => None,
        });
        self.push(
            Problem::new(
                "process-cycle",
                format!(
                    "the processes form a cycle: {} feed each other",
                    in_cycle.join(", ")
                ),
                span.flatten(),
            )
            .label("this input crosses back into a process upstream of it")
            .help(Some(
                "move nodes so that frames flow one way between processes".into(),
            )),
        );
    }
}

fn is_process_name(name: &str) -> bool {
    !name.is_empty()
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
}

#[cfg(test)]
mod tests {
    use crate::graph::validate;
    use std::path::Path;

    fn check(text: &str) -> Result<crate::graph::Graph, Vec<(String, String)>> {
        validate("g.toml", text, Path::new("g.toml"), &[]).map_err(|r| {
            r.problems
                .iter()
                .map(|p| (p.code.to_owned(), p.message.clone()))
                .collect()
        })
    }

    const LIVE: &str = r#"
[graph]
mode = "online"
[nodes.camera]
op = "test-pattern"
process = "camera"
[nodes.guard]
op = "discard"
process = "guard"
inputs.frames = "camera.image"
"#;

    #[test]
    fn nodes_without_a_process_share_the_default_one_and_named_ones_their_own() {
        let text = LIVE.replace("process = \"guard\"\n", "");
        let graph = check(&text).unwrap();
        let names: Vec<(&str, Vec<usize>)> = graph
            .processes
            .iter()
            .map(|p| (p.name.as_str(), p.nodes.clone()))
            .collect();
        assert_eq!(names, [("camera", vec![0]), ("main", vec![1])]);
        assert_eq!(graph.nodes[1].process, 1);
    }

    #[test]
    fn a_declared_process_without_nodes_and_a_bad_name_are_refused() {
        let text = format!("{LIVE}[processes.policy]\ndescription = \"x\"\nrestarts = 1\n");
        let problems = check(&text).unwrap_err();
        let codes: Vec<&str> = problems.iter().map(|(c, _)| c.as_str()).collect();
        assert_eq!(codes, ["empty-process", "unknown-setting"], "{problems:?}");
        let bad = LIVE.replace("process = \"guard\"", "process = \"gu ard\"");
        assert_eq!(check(&bad).unwrap_err()[0].0, "bad-process-name");
    }

    #[test]
    fn supervision_settings_are_read_and_checked() {
        let text = format!(
            "{LIVE}[processes.guard]\nrestart = \"on-failure\"\nmax_restarts = 5\nbackoff_ms = 10\nhealth_timeout_ms = 900\n"
        );
        let graph = check(&text).unwrap();
        let guard = &graph.processes[1].supervision;
        assert_eq!(
            (
                guard.restart,
                guard.max_restarts,
                guard.backoff_ms,
                guard.health_timeout_ms
            ),
            (crate::graph::Restart::OnFailure, 5, 10, 900)
        );
        assert_eq!(
            graph.processes[0].supervision,
            crate::graph::Supervision::default()
        );
        let bad = format!(
            "{LIVE}[processes.guard]\nrestart = \"on-failur\"\nmax_restarts = -1\nhealth_timeout_ms = 0\n"
        );
        let problems = check(&bad).unwrap_err();
        let codes: Vec<&str> = problems.iter().map(|(c, _)| c.as_str()).collect();
        assert_eq!(codes, ["setting-type"; 3], "{problems:?}");
        assert!(problems[0].1.contains("\"on-failur\""), "{}", problems[0].1);
        assert!(
            problems[1].1.contains("`max_restarts`"),
            "{}",
            problems[1].1
        );
    }

    #[test]
    fn the_fingerprint_follows_parameters_and_placement_not_supervision() {
        let base = check(LIVE).unwrap().fingerprint();
        assert_eq!(base.len(), 64);
        let supervised = format!("{LIVE}[processes.guard]\nrestart = \"on-failure\"\n");
        assert_eq!(check(&supervised).unwrap().fingerprint(), base);
        let moved = LIVE.replace("process = \"guard\"", "process = \"sink\"");
        assert_ne!(check(&moved).unwrap().fingerprint(), base);
    }

    #[test]
    fn an_edge_of_a_kind_without_a_shared_memory_form_cannot_cross() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("poses.txt"), "0.0 0 0 0 0 0 0 1\n").unwrap();
        let text = r#"
[nodes.camera]
op = "test-pattern"
[nodes.join]
op = "pose-join"
trajectory = "poses.txt"
intrinsics = { fx = 100.0, fy = 100.0, cx = 50.0, cy = 50.0 }
inputs.images = "camera.image"
[nodes.sink]
op = "discard"
process = "writer"
inputs.frames = "join.posed"
"#;
        let path = dir.path().join("g.toml");
        let problems = validate("g.toml", text, &path, &[]).unwrap_err().problems;
        assert_eq!(problems.len(), 1, "{problems:?}");
        assert_eq!(problems[0].code, "edge-cannot-cross");
        assert!(
            problems[0]
                .message
                .contains("joins process `main` to process `writer`")
                && problems[0].message.contains("posed-image"),
            "{}",
            problems[0].message
        );
    }

    #[test]
    fn processes_that_feed_each_other_are_a_cycle() {
        let text = r#"
[nodes.camera]
op = "test-pattern"
process = "a"
[nodes.decode]
op = "decode"
process = "b"
inputs.raw = "camera.image"
[nodes.sink]
op = "discard"
process = "a"
inputs.frames = "decode.image"
"#;
        let problems = check(text).unwrap_err();
        assert_eq!(problems.len(), 1, "{problems:?}");
        assert_eq!(problems[0].0, "process-cycle");
        assert!(problems[0].1.contains("a, b"), "{}", problems[0].1);
    }

    #[test]
    fn dot_draws_each_process_as_a_cluster() {
        let dot = crate::graph::dot::to_dot(&check(LIVE).unwrap());
        assert!(
            dot.contains("subgraph \"cluster_0\" {\n    label=\"process camera\""),
            "{dot}"
        );
        assert!(dot.contains("label=\"process guard\""), "{dot}");
    }
}
