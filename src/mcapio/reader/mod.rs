//! [`LogReader`]: reads one memory-mapped MCAP file message by message in log-time order,
//! decompressing one chunk at a time through the summary section's chunk indexes.
//!
//! # Ordering
//! Messages come out sorted by log time; ties are broken by file order (chunk offset, then record
//! offset within the chunk), so a read is deterministic. Chunks may overlap in time: a chunk is
//! only loaded once the smallest pending log time reaches its `message_start_time`, so at most
//! the chunks that actually overlap are held at once (one, for the usual non-overlapping file).
//!
//! # Unindexed files
//! Files without a summary section or without chunk indexes (e.g. a recording that was cut off)
//! are read by a linear scan that buffers the selected messages in memory and sorts them. That is
//! only done for files under [`LINEAR_FALLBACK_LIMIT_BYTES`]; larger ones are refused with
//! [`McapIoError::NoIndex`], which suggests `mcap recover`. A truncated file gives
//! [`McapIoError::Corrupt`] naming the byte where it ends.

mod chunks;
mod open;
mod raw;
#[cfg(test)]
mod tests;

use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use memmap2::Mmap;

use super::McapIoError;
use super::scan::{self, Item, OP_CHUNK, OP_MESSAGE, RECORD_PREFIX_LEN, corrupt};
use crate::codecs::{self, Codec, CodecError, Message};

/// Largest unindexed file that is read by buffering it linearly (64 MiB).
pub const LINEAR_FALLBACK_LIMIT_BYTES: u64 = 64 * 1024 * 1024;

/// What to read from a file.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ReadOptions {
    /// Topics to read; empty means every topic in the file.
    pub topics: Vec<String>,
    /// Inclusive lower bound on log time.
    pub start_nanos: Option<u64>,
    /// Exclusive upper bound on log time.
    pub end_nanos: Option<u64>,
}

/// One message as read from a log.
#[derive(Debug, Clone, PartialEq)]
pub struct ReadMessage {
    pub topic: Arc<str>,
    pub channel_id: u16,
    /// Index of this message within its topic in this read, from 0.
    pub sequence: u64,
    pub log_time_nanos: u64,
    pub publish_time_nanos: u64,
    /// Decode errors are per message so the caller can choose to fail or to count them.
    pub message: Result<Message, CodecError>,
}

/// A channel chosen by the read options, with its resolved codec.
struct SelectedChannel {
    topic: Arc<str>,
    /// Index into `LogReader::topic_sequences`.
    topic_index: usize,
    codec: Codec,
}

/// Channel description independent of where it came from (summary or linear scan).
struct ChannelInfo {
    id: u16,
    topic: String,
    schema_name: String,
    schema_encoding: String,
    message_encoding: String,
}

struct TimeRange {
    start_nanos: u64,
    end_nanos: Option<u64>,
}

impl TimeRange {
    fn contains(&self, t: u64) -> bool {
        t >= self.start_nanos && self.end_nanos.is_none_or(|end| t < end)
    }

    /// Whether a chunk spanning `[first, last]` (inclusive) can hold a message in range.
    fn overlaps(&self, first: u64, last: u64) -> bool {
        last >= self.start_nanos && self.end_nanos.is_none_or(|end| first < end)
    }
}

/// A chunk from the chunk index that has not been decompressed yet.
struct PendingChunk {
    message_start_time: u64,
    offset: u64,
    length: u64,
}

/// Where a loaded chunk's records live.
enum ChunkBuffer {
    /// Decompressed into memory (counted in the high-water mark).
    Owned(Vec<u8>),
    /// Uncompressed chunk: the records are read straight from the map.
    Mapped { start: usize, len: usize },
}

/// A selected message inside a loaded chunk.
struct Entry {
    log_time: u64,
    publish_time: u64,
    channel_id: u16,
    record_offset: usize,
    data_start: usize,
    data_len: usize,
}

struct LoadedChunk {
    offset: u64,
    buffer: ChunkBuffer,
    /// Sorted by (log time, record offset); `next` is the first not yet returned.
    entries: Vec<Entry>,
    next: usize,
}

impl LoadedChunk {
    fn head_key(&self) -> Option<(u64, u64, usize)> {
        self.entries
            .get(self.next)
            .map(|e| (e.log_time, self.offset, e.record_offset))
    }

    fn owned_len(&self) -> usize {
        match &self.buffer {
            ChunkBuffer::Owned(v) => v.len(),
            ChunkBuffer::Mapped { .. } => 0,
        }
    }
}

/// A message buffered by the linear fallback.
struct BufferedMessage {
    channel_id: u16,
    log_time: u64,
    publish_time: u64,
    data: Vec<u8>,
}

enum Source {
    Indexed {
        pending: VecDeque<PendingChunk>,
        loaded: Vec<LoadedChunk>,
    },
    Buffered(std::vec::IntoIter<BufferedMessage>),
}

/// Reads one MCAP file; iterate it for [`ReadMessage`]s in log-time order. An `Err` item (IO or
/// structural problem) ends the iteration.
pub struct LogReader {
    path: PathBuf,
    mmap: Mmap,
    channels: BTreeMap<u16, SelectedChannel>,
    /// Every channel the file declares, selected or not, to reject messages on unknown ones.
    declared: BTreeSet<u16>,
    topics: Vec<Arc<str>>,
    topic_sequences: Vec<u64>,
    range: TimeRange,
    source: Source,
    message_count: Option<u64>,
    indexed: bool,
    held_bytes: usize,
    high_water_bytes: usize,
    finished: bool,
}

impl LogReader {
    /// Number of messages this read will yield (selected topics and time range), from the
    /// summary statistics or message indexes; None if the file does not say.
    pub fn message_count(&self) -> Option<u64> {
        self.message_count
    }

    /// The message kind of each selected topic, sorted by topic (a topic whose channels
    /// decode to different kinds appears once per kind).
    pub fn topic_kinds(&self) -> Vec<(Arc<str>, codecs::MessageKind)> {
        let kinds: BTreeSet<(Arc<str>, codecs::MessageKind)> = self
            .channels
            .values()
            .map(|c| (c.topic.clone(), c.codec.kind()))
            .collect();
        kinds.into_iter().collect()
    }

    /// The selected topics, sorted.
    pub fn topics(&self) -> &[Arc<str>] {
        &self.topics
    }

    /// The file being read.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// True if the file is read through its chunk index, false for the buffered linear fallback.
    pub fn is_indexed(&self) -> bool {
        self.indexed
    }

    /// Most bytes of decompressed chunk data (or, for the linear fallback, buffered message data)
    /// held at once so far. Uncompressed chunks are read from the map and do not count.
    pub fn decompressed_high_water_bytes(&self) -> usize {
        self.high_water_bytes
    }
}

impl Iterator for LogReader {
    type Item = Result<ReadMessage, McapIoError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.finished {
            return None;
        }
        match self.next_message() {
            Ok(Some(m)) => Some(Ok(m)),
            Ok(None) => {
                self.finished = true;
                None
            }
            Err(e) => {
                self.finished = true;
                Some(Err(e))
            }
        }
    }
}

pub use raw::{read_metadata, read_raw_topic};
