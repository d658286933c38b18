//! Done markers: the small file beside an input's output that says the output is complete,
//! and for which input bytes and which graph it was made, so a rerun skips exactly what is
//! still valid.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::graph::Graph;

/// Bumped when what a marker vouches for changes meaning.
pub const MARKER_VERSION: u32 = 1;

/// What a done marker records. It holds no times or host names: the same run makes the same
/// marker, so a resumed run's folder is byte-identical to an uninterrupted one's.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct DoneMarker {
    pub version: u32,
    /// The input's name (its path below the inputs' common folder).
    pub input: String,
    pub input_sha256: String,
    pub input_bytes: u64,
    /// See [`graph_fingerprint`].
    pub graph_sha256: String,
    /// The output's path relative to the output folder.
    pub output: String,
    /// Items the run wrote (samples, for a shard folder).
    pub items: u64,
    /// Where the run finished but counted lost data: what was lost; None when nothing was.
    pub lost: Option<String>,
}

#[derive(Debug, thiserror::Error)]
pub enum MarkerError {
    #[error("cannot write the done marker {}: {source}", path.display())]
    Write {
        path: PathBuf,
        source: crate::output::OutputError,
    },
}

/// The marker's path: the output's path with `.done` appended.
pub fn marker_path(output: &Path) -> PathBuf {
    let mut name = output.file_name().unwrap_or_default().to_os_string();
    name.push(".done");
    output.with_file_name(name)
}

/// SHA-256 of the graph as it runs for every input: its description (operators, wiring,
/// parameters after `--set`, seed; JSON with sorted keys) and the program that runs it (the
/// executable's hash, `program::identity`: a rebuilt engine may make other bytes, so its
/// markers vouch for nothing the old one made). The per-input parameters are not in it: they
/// are the marker's input and output.
pub fn graph_fingerprint(graph: &Graph) -> String {
    let mut description = graph.describe();
    // Without this the fingerprint would change with the graph file's placeholder input.
    if let Some(nodes) = description.get_mut("nodes").and_then(|n| n.as_array_mut()) {
        for node in nodes {
            let name = node["name"].as_str().unwrap_or_default().to_owned();
            if let Some(params) = node.get_mut("params").and_then(|p| p.as_object_mut()) {
                for p in graph.bulk.inputs.iter().chain(&graph.bulk.output) {
                    if p.node == name {
                        params.remove(&p.param);
                    }
                }
            }
        }
    }
    let text = serde_json::json!({
        "dmdflow": env!("CARGO_PKG_VERSION"),
        "program": crate::program::identity(),
        "graph": description,
    })
    .to_string();
    crate::output::hex(&Sha256::digest(text.as_bytes()))
}

/// Reads a marker; None when it is missing or unreadable (either way the output is redone).
pub fn read(path: &Path) -> Option<DoneMarker> {
    let bytes = std::fs::read(path).ok()?;
    serde_json::from_slice(&bytes).ok()
}

/// Writes a marker atomically (through `.partial`, synced, renamed).
pub fn write(path: &Path, marker: &DoneMarker) -> Result<(), MarkerError> {
    let mut text = serde_json::to_vec_pretty(marker).unwrap_or_default();
    text.push(b'\n');
    crate::output::write_atomic(path, &text).map_err(|source| MarkerError::Write {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(())
}

impl DoneMarker {
    /// Whether this marker vouches for an output made from these input bytes by this graph.
    pub fn matches(&self, input_sha256: &str, graph_sha256: &str) -> bool {
        self.version == MARKER_VERSION
            && self.input_sha256 == input_sha256
            && self.graph_sha256 == graph_sha256
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn markers_round_trip_and_match_only_their_input_and_graph() {
        let tmp = tempfile::tempdir().unwrap();
        let output = tmp.path().join("ep1");
        let path = marker_path(&output);
        assert_eq!(path.file_name().unwrap(), "ep1.done");
        let marker = DoneMarker {
            version: MARKER_VERSION,
            input: "ep1.mcap".into(),
            input_sha256: "aa".into(),
            input_bytes: 3,
            graph_sha256: "gg".into(),
            output: "ep1".into(),
            items: 12,
            lost: None,
        };
        write(&path, &marker).unwrap();
        assert!(!tmp.path().join("ep1.done.partial").exists());
        let back = read(&path).unwrap();
        assert_eq!(back, marker);
        assert!(back.matches("aa", "gg"));
        assert!(!back.matches("ab", "gg"), "changed input");
        assert!(!back.matches("aa", "gh"), "changed graph");
        std::fs::write(&path, b"{ not json").unwrap();
        assert!(read(&path).is_none());
    }
}
