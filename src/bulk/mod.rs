//! Bulk runs: one graph over many inputs (`dmdflow run GRAPH --inputs ...`), each input one
//! ordinary run of the runtime with the graph's input and output parameters set, resumable
//! through done markers, sliceable with `--shard i/n`, merged into one manifest.
//!
//! Layout of an output folder `OUT` (see `schemas/graph-format.md`, "Bulk runs"):
//!
//! ```text
//! OUT/<name>[.ext]                  one input's output (a shard folder, an MCAP log ...)
//! OUT/<name>[.ext].done             its done marker (input sha256, graph fingerprint)
//! OUT/bulk-report-shard-I-of-N.json what the last run of shard I did, input by input
//! OUT/manifest.json, OUT/index.jsonl  the merge over all inputs (`dmdflow merge OUT`)
//! ```

pub mod inputs;
pub mod marker;
pub mod merge;
pub mod report;
pub mod runner;

pub use inputs::{Input, InputsError, ShardSpec, expand, output_name};
pub use merge::{MergeError, MergeSummary, merge};
pub use report::{BulkReport, InputReport, InputStatus};
pub use runner::{BulkError, BulkOptions, BulkProgress, BulkProgressCallback, run};

use std::io::Write;
use std::path::Path;

/// Writes `bytes` to `path` through `path.partial`, synced and renamed, so a reader (or a
/// rerun after a kill) sees the whole file or none of it.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let partial = crate::ops::output_file::partial_path(path);
    {
        let mut file = std::fs::File::create(&partial)?;
        file.write_all(bytes)?;
        file.sync_all()?;
    }
    std::fs::rename(&partial, path)
}

/// Lower-case hex SHA-256 of a file, read in blocks so any size takes constant memory.
pub(crate) fn sha256_file(path: &Path) -> std::io::Result<(String, u64)> {
    use sha2::{Digest, Sha256};
    use std::io::Read;
    let mut file = std::fs::File::open(path)?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    let mut bytes = 0u64;
    loop {
        let n = file.read(&mut buf)?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
        bytes += n as u64;
    }
    Ok((crate::augment::shard::hex(&hasher.finalize()), bytes))
}
