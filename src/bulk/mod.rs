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
