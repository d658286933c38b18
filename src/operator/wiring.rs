//! The graph's wiring, typed, as an operator may read it when it is built: which nodes
//! consume which of a node's outputs, with their operators' declarations and parameters.
//! For an operator that plans around what follows it (perturb-sample leaves out the views
//! label would drop); the graph makes it (`Graph::wiring`), so no operator walks an untyped
//! description or looks another up by name in the registry.

use super::OpSpec;

/// Every node of the graph, and who consumes each of its outputs.
#[derive(Debug, Default)]
pub struct Wiring {
    nodes: Vec<WiredNode>,
    /// (producer node, its output port's name, consumer node).
    edges: Vec<(usize, &'static str, usize)>,
}

/// One node as the wiring knows it.
#[derive(Debug)]
pub struct WiredNode {
    pub name: String,
    pub op: &'static OpSpec,
    pub params: toml::Value,
}

impl Wiring {
    /// `nodes` in the graph's order; `edges` as (producer index, output port name, consumer
    /// index).
    pub fn new(nodes: Vec<WiredNode>, edges: Vec<(usize, &'static str, usize)>) -> Wiring {
        Wiring { nodes, edges }
    }

    /// The nodes that consume output `port` of node `node`, in the graph's order.
    pub fn consumers(&self, node: &str, port: &str) -> Vec<&WiredNode> {
        let Some(producer) = self.nodes.iter().position(|n| n.name == node) else {
            return Vec::new();
        };
        let mut consumers: Vec<usize> = self
            .edges
            .iter()
            .filter(|(from, out, _)| *from == producer && *out == port)
            .map(|(_, _, to)| *to)
            .collect();
        consumers.sort_unstable();
        consumers.dedup();
        consumers
            .into_iter()
            .filter_map(|i| self.nodes.get(i))
            .collect()
    }
}
