//! The edges: every wiring's producer resolved to a port of its type, inputs left
//! unconnected, and an order where producers come first (a cycle is reported).

use super::*;

impl Validator {
    pub(super) fn resolve_wires(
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

    pub(super) fn unconnected_inputs(&mut self, nodes: &[NodeEntry], wires: &[Wire]) {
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

    /// A `synthesize` node with `synthesizer = "depth"` reprojects through each view's depth,
    /// so depth frames must reach it: some edge upstream of it carries depth (an
    /// `mcap-source`'s `depth` output into `pose-join`). Known from the wiring alone, so
    /// `check` refuses the graph instead of the run failing at its first view.
    pub(super) fn depth_reaches_depth_synthesizers(
        &mut self,
        nodes: &[NodeEntry],
        edges: &[Option<EdgeDecl>],
    ) {
        let edges: Vec<&EdgeDecl> = edges.iter().flatten().collect();
        for (index, (name, op, params)) in nodes.iter().enumerate() {
            let is_synthesize = op.is_some_and(|op| op.name == crate::augment::SYNTHESIZE_OPERATOR);
            let Some(synthesizer) = params.iter().find(|(k, _)| k.get_ref() == "synthesizer")
            else {
                continue;
            };
            let depth = matches!(synthesizer.1.get_ref(), Value::String(s) if s == "depth");
            if !(is_synthesize && depth) {
                continue;
            }
            let mut seen = vec![false; nodes.len()];
            let mut stack = vec![index];
            let mut carries_depth = false;
            while let Some(n) = stack.pop() {
                for e in edges.iter().filter(|e| e.to_node == n) {
                    let port = nodes
                        .get(e.from_node)
                        .and_then(|(_, op, _)| (*op)?.outputs.get(e.from_port));
                    carries_depth |= port.is_some_and(|p| {
                        p.port_type == PortType::Kind(crate::frame::FrameKind::Depth)
                    });
                    if let Some(s) = seen.get_mut(e.from_node)
                        && !*s
                    {
                        *s = true;
                        stack.push(e.from_node);
                    }
                }
            }
            if !carries_depth {
                self.push(
                    Problem::new(
                        "no-depth",
                        format!(
                            "node `{}`: synthesizer = \"depth\" needs depth on its views, and no depth stream reaches it",
                            name.get_ref()
                        ),
                        span_of(synthesizer.1),
                    )
                    .label("no depth upstream")
                    .node(name.get_ref())
                    .help(Some(
                        "give the mcap-source a depth_topic and connect its `depth` output to pose-join's `depth` input (graphs/augment-depth.toml)".into(),
                    )),
                );
            }
        }
    }

    /// Kahn's algorithm; a cycle is reported once, at the wire that closes it.
    pub(super) fn topological_order(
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
