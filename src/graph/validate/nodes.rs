//! Each node as declared: its name, its operator, its input wirings and edge tables, its
//! parameters (types against the operator's schema) and the operator's own checks.

use super::*;

impl Validator {
    /// Every node's name, operator and parameters, and the wires its `inputs` declare.
    pub(super) fn nodes(
        &mut self,
        node_entries: &IndexMap<Key, Node>,
    ) -> (Vec<NodeEntry>, Vec<Wire>) {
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
            self.node_process.push(None);
            for (key, value) in body {
                match key.get_ref().as_str() {
                    "op" => {}
                    "inputs" => self.node_inputs(index, name, op, value, &mut wires),
                    "workers" => self.node_workers_setting(index, name, value),
                    "process" => self.node_process_setting(index, name, value),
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
    pub(super) fn node_decls(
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
                wiring: Default::default(),
            };
            let params = self.node_params(name, op, params, &ctx);
            let workers = self.node_workers.get(index).copied().flatten();
            decls.push(params.map(|params| NodeDecl {
                name: name.get_ref().clone(),
                op,
                params,
                workers,
                // Set once placement is checked.
                process: 0,
            }));
        }
        decls
    }

    /// A node's own `workers`: how many workers run a per-frame operator (0: the machine's
    /// cores). Not a parameter of the operator: the runtime reads it.
    pub(super) fn node_workers_setting(&mut self, index: usize, name: &Key, value: &Node) {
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

    pub(super) fn node_name(&mut self, name: &Key) {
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

    pub(super) fn node_op(
        &mut self,
        name: &Key,
        body: &IndexMap<Key, Node>,
    ) -> Option<&'static OpSpec> {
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

    pub(super) fn node_inputs(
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
    pub(super) fn wire(&mut self, node: &str, port: &Key, source: &Node) -> Option<Wire> {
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
    pub(super) fn edge_table(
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
    pub(super) fn node_params(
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
    pub(super) fn param_types(
        &mut self,
        name: &Key,
        op: &'static OpSpec,
        params: &IndexMap<Key, Node>,
    ) {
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
                    .label(e.to_string())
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
    pub(super) fn operator_checks(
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
}
