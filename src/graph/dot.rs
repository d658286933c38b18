//! Draws a checked graph in Graphviz DOT: nodes with their operator, edges with port names,
//! frame types and policies; a graph placed in several processes draws each as a cluster.

use super::Graph;

pub fn to_dot(graph: &Graph) -> String {
    let mut out = format!(
        "digraph \"{}\" {{\n  rankdir=LR;\n  node [shape=box, fontname=\"monospace\"];\n",
        escape(&graph.name)
    );
    let node_line = |i: usize, indent: &str| {
        let node = &graph.nodes[i];
        format!(
            "{indent}\"{}\" [label=\"{}\\n({})\"];\n",
            escape(&node.name),
            escape(&node.name),
            node.op.name
        )
    };
    if graph.is_placed() {
        for (p, process) in graph.processes.iter().enumerate() {
            out.push_str(&format!(
                "  subgraph \"cluster_{p}\" {{\n    label=\"process {}\";\n    style=rounded;\n",
                escape(&process.name)
            ));
            for &i in graph.order.iter().filter(|&&i| graph.nodes[i].process == p) {
                out.push_str(&node_line(i, "    "));
            }
            out.push_str("  }\n");
        }
    } else {
        for &i in &graph.order {
            out.push_str(&node_line(i, "  "));
        }
    }
    for edge in &graph.edges {
        let from = &graph.nodes[edge.from_node];
        let to = &graph.nodes[edge.to_node];
        let out_port = &from.op.outputs[edge.from_port];
        let in_port = &to.op.inputs[edge.to_port];
        out.push_str(&format!(
            "  \"{}\" -> \"{}\" [label=\"{} -> {}\\n{} | {} x{}\"];\n",
            escape(&from.name),
            escape(&to.name),
            out_port.name,
            in_port.name,
            out_port.port_type,
            edge.policy.name(),
            edge.capacity
        ));
    }
    out.push_str("}\n");
    out
}

fn escape(s: &str) -> String {
    s.replace('\\', "\\\\").replace('"', "\\\"")
}
