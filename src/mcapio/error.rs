//! The error type of the MCAP I/O module: every variant names the file and, where one is
//! involved, the topic, schema or log time, so a user can find the bad data.

use std::path::PathBuf;

use crate::codecs::{CodecError, MessageKind};

/// Everything that can go wrong reading, writing or inspecting an MCAP file.
#[derive(Debug, thiserror::Error)]
pub enum McapIoError {
    /// An operating-system level failure (open, map, write, rename, ...).
    #[error("{}: cannot {action}: {source}", path.display())]
    Io {
        path: PathBuf,
        action: &'static str,
        #[source]
        source: std::io::Error,
    },
    /// Creating, finishing, renaming or removing the output file failed.
    #[error(transparent)]
    Output(#[from] crate::output::OutputError),
    /// A topic was first written with one encoding (Foxglove or plain JSON) and then the other.
    #[error("{}: topic {topic} already carries {registered} messages", path.display())]
    TopicEncoding {
        path: PathBuf,
        topic: String,
        registered: &'static str,
    },
    /// The file does not start with the MCAP magic bytes.
    #[error("{}: not an MCAP file ({detail})", path.display())]
    NotMcap { path: PathBuf, detail: String },
    /// The file is truncated or structurally broken; `detail` says where and how.
    #[error("{}: corrupt or truncated MCAP: {detail}", path.display())]
    Corrupt { path: PathBuf, detail: String },
    /// The `mcap` crate rejected the file or a write; `context` says what we were doing.
    #[error("{}: {context}: {source}", path.display())]
    Mcap {
        path: PathBuf,
        context: String,
        #[source]
        source: mcap::McapError,
    },
    /// The file has no usable summary/index and is too large to read linearly into memory.
    #[error(
        "{}: file has no summary/index and is {size_bytes} bytes, over the {limit_bytes}-byte limit for unindexed reading; rebuild the index with `mcap recover {} -o recovered.mcap`",
        path.display(),
        path.display()
    )]
    NoIndex {
        path: PathBuf,
        size_bytes: u64,
        limit_bytes: u64,
    },
    /// A requested topic is not in the file.
    #[error("{}: topic {topic} not found; the file has topics: {available}", path.display())]
    TopicNotFound {
        path: PathBuf,
        topic: String,
        /// Comma-separated, sorted.
        available: String,
    },
    /// A selected channel's (schema, schema encoding, message encoding) has no codec.
    #[error(
        "{}: topic {topic}: schema `{schema}` ({schema_encoding}/{message_encoding}) is not supported; supported: {}",
        path.display(),
        supported_list()
    )]
    UnsupportedSchema {
        path: PathBuf,
        topic: String,
        schema: String,
        schema_encoding: String,
        /// The message lists [`crate::codecs::supported`]; it is not stored, to keep the error small.
        message_encoding: String,
    },
    /// A chunk uses a compression this build cannot decompress.
    #[error(
        "{}: chunk at byte {chunk_offset} uses compression `{compression}`, which is not supported (supported: none, zstd)",
        path.display()
    )]
    UnsupportedCompression {
        path: PathBuf,
        chunk_offset: u64,
        compression: String,
    },
    /// The requested time range ends before it starts.
    #[error("invalid time range: end {end_nanos} ns is before start {start_nanos} ns")]
    InvalidTimeRange { start_nanos: u64, end_nanos: u64 },
    /// A topic was first written with one message kind and later with another.
    #[error(
        "{}: topic {topic} was registered for {registered:?} messages, cannot write {found:?} at log time {log_time_nanos} ns",
        path.display()
    )]
    KindMismatch {
        path: PathBuf,
        topic: String,
        registered: MessageKind,
        found: MessageKind,
        log_time_nanos: u64,
    },
    /// A message could not be encoded.
    #[error("{}: topic {topic}: cannot encode message at log time {log_time_nanos} ns: {source}", path.display())]
    Encode {
        path: PathBuf,
        topic: String,
        log_time_nanos: u64,
        #[source]
        source: CodecError,
    },
    /// The writer was used after it failed or was finished.
    #[error("{}: writer is no longer usable: {detail}", path.display())]
    WriterClosed { path: PathBuf, detail: String },
}

/// Renders [`crate::codecs::supported`] for error messages: `name (encoding), ...`.
pub(crate) fn supported_list() -> String {
    crate::codecs::supported()
        .iter()
        .map(|(name, enc)| format!("{name} ({enc})"))
        .collect::<Vec<_>>()
        .join(", ")
}
