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
    /// Opens `path`, reads its summary and validates the selected topics and their codecs.
    pub fn open(path: impl AsRef<Path>, options: &ReadOptions) -> Result<Self, McapIoError> {
        let path = path.as_ref().to_path_buf();
        if let (Some(start_nanos), Some(end_nanos)) = (options.start_nanos, options.end_nanos)
            && end_nanos < start_nanos
        {
            return Err(McapIoError::InvalidTimeRange {
                start_nanos,
                end_nanos,
            });
        }
        let range = TimeRange {
            start_nanos: options.start_nanos.unwrap_or(0),
            end_nanos: options.end_nanos,
        };
        let mmap = scan::map_file(&path)?;
        scan::check_magic(&path, &mmap)?;

        let summary = scan::read_summary(&path, &mmap)?;
        let usable = summary.filter(|s| {
            !s.chunk_indexes.is_empty() || s.stats.as_ref().is_some_and(|st| st.message_count == 0)
        });

        match usable {
            Some(summary) => Self::open_indexed(path, mmap, options, range, &summary),
            None => Self::open_linear(path, mmap, options, range),
        }
    }

    fn open_indexed(
        path: PathBuf,
        mmap: Mmap,
        options: &ReadOptions,
        range: TimeRange,
        summary: &mcap::Summary,
    ) -> Result<Self, McapIoError> {
        let mut infos: Vec<ChannelInfo> = summary
            .channels
            .values()
            .map(|c| ChannelInfo {
                id: c.id,
                topic: c.topic.clone(),
                schema_name: c
                    .schema
                    .as_ref()
                    .map(|s| s.name.clone())
                    .unwrap_or_default(),
                schema_encoding: c
                    .schema
                    .as_ref()
                    .map(|s| s.encoding.clone())
                    .unwrap_or_default(),
                message_encoding: c.message_encoding.clone(),
            })
            .collect();
        infos.sort_by_key(|c| c.id);
        let (channels, topics) = select_channels(&path, &infos, options)?;

        let mut chunks: Vec<&mcap::records::ChunkIndex> = summary
            .chunk_indexes
            .iter()
            .filter(|ci| range.overlaps(ci.message_start_time, ci.message_end_time))
            .filter(|ci| {
                // Without message indexes we cannot tell which channels a chunk holds.
                ci.message_index_offsets.is_empty()
                    || ci
                        .message_index_offsets
                        .keys()
                        .any(|id| channels.contains_key(id))
            })
            .collect();
        chunks.sort_by_key(|ci| (ci.message_start_time, ci.chunk_start_offset));

        let whole_range = range.start_nanos == 0 && range.end_nanos.is_none();
        let message_count = match (&summary.stats, whole_range) {
            (Some(stats), true) => Some(
                channels
                    .keys()
                    .map(|id| stats.channel_message_counts.get(id).copied().unwrap_or(0))
                    .sum(),
            ),
            _ => count_from_message_indexes(&mmap, summary, &chunks, &channels, &range),
        };

        let pending = chunks
            .iter()
            .map(|ci| PendingChunk {
                message_start_time: ci.message_start_time,
                offset: ci.chunk_start_offset,
                length: ci.chunk_length,
            })
            .collect();
        let declared = infos.iter().map(|c| c.id).collect();
        Ok(Self::new(
            path,
            mmap,
            channels,
            declared,
            topics,
            range,
            Source::Indexed {
                pending,
                loaded: Vec::new(),
            },
            message_count,
            true,
        ))
    }

    fn open_linear(
        path: PathBuf,
        mmap: Mmap,
        options: &ReadOptions,
        range: TimeRange,
    ) -> Result<Self, McapIoError> {
        let size_bytes = mmap.len() as u64;
        if size_bytes > LINEAR_FALLBACK_LIMIT_BYTES {
            return Err(McapIoError::NoIndex {
                path,
                size_bytes,
                limit_bytes: LINEAR_FALLBACK_LIMIT_BYTES,
            });
        }
        // First pass: channels and schemas, so selection can be validated before buffering.
        let mut schemas: HashMap<u16, (String, String)> = HashMap::new();
        let mut raw_channels: BTreeMap<u16, (u16, String, String)> = BTreeMap::new();
        scan::scan_linear(&path, &mmap, &mut |item| {
            match item {
                Item::Schema { id, name, encoding } => {
                    schemas.insert(id, (name, encoding));
                }
                Item::Channel {
                    id,
                    schema_id,
                    topic,
                    message_encoding,
                } => {
                    raw_channels.insert(id, (schema_id, topic, message_encoding));
                }
                _ => {}
            }
            Ok(())
        })?;
        let infos: Vec<ChannelInfo> = raw_channels
            .into_iter()
            .map(|(id, (schema_id, topic, message_encoding))| {
                let (schema_name, schema_encoding) =
                    schemas.get(&schema_id).cloned().unwrap_or_default();
                ChannelInfo {
                    id,
                    topic,
                    schema_name,
                    schema_encoding,
                    message_encoding,
                }
            })
            .collect();
        let (channels, topics) = select_channels(&path, &infos, options)?;
        let declared: BTreeSet<u16> = infos.iter().map(|c| c.id).collect();

        let mut messages = Vec::new();
        let mut held_bytes = 0usize;
        scan::scan_linear(&path, &mmap, &mut |item| {
            if let Item::Message {
                channel_id,
                log_time,
                ..
            } = item
                && !declared.contains(&channel_id)
            {
                return Err(undeclared_channel(&path, channel_id, log_time));
            }
            if let Item::Message {
                channel_id,
                log_time,
                publish_time,
                data,
            } = item
                && channels.contains_key(&channel_id)
                && range.contains(log_time)
            {
                held_bytes += data.len();
                messages.push(BufferedMessage {
                    channel_id,
                    log_time,
                    publish_time,
                    data: data.to_vec(),
                });
            }
            Ok(())
        })?;
        // Stable sort keeps file order among equal log times.
        messages.sort_by_key(|m| m.log_time);
        let message_count = Some(messages.len() as u64);
        let mut reader = Self::new(
            path,
            mmap,
            channels,
            declared,
            topics,
            range,
            Source::Buffered(messages.into_iter()),
            message_count,
            false,
        );
        reader.held_bytes = held_bytes;
        reader.high_water_bytes = held_bytes;
        Ok(reader)
    }

    #[allow(clippy::too_many_arguments)]
    fn new(
        path: PathBuf,
        mmap: Mmap,
        channels: BTreeMap<u16, SelectedChannel>,
        declared: BTreeSet<u16>,
        topics: Vec<Arc<str>>,
        range: TimeRange,
        source: Source,
        message_count: Option<u64>,
        indexed: bool,
    ) -> Self {
        Self {
            path,
            mmap,
            topic_sequences: vec![0; topics.len()],
            channels,
            declared,
            topics,
            range,
            source,
            message_count,
            indexed,
            held_bytes: 0,
            high_water_bytes: 0,
            finished: false,
        }
    }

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

    fn next_message(&mut self) -> Result<Option<ReadMessage>, McapIoError> {
        let (channel_id, log_time, publish_time, message) = match &mut self.source {
            Source::Buffered(iter) => {
                let Some(m) = iter.next() else {
                    return Ok(None);
                };
                self.held_bytes -= m.data.len();
                let Some(ch) = self.channels.get(&m.channel_id) else {
                    return Ok(None);
                };
                (
                    m.channel_id,
                    m.log_time,
                    m.publish_time,
                    ch.codec.decode(&m.data),
                )
            }
            Source::Indexed { pending, loaded } => {
                // Load every chunk that could hold a message earlier than (or tied with) the
                // earliest one already loaded; ties go to file order, so `<=` is needed.
                loop {
                    let earliest = loaded.iter().filter_map(|c| c.head_key()).min();
                    let due = pending.front().is_some_and(|p| {
                        earliest.is_none_or(|(t, _, _)| p.message_start_time <= t)
                    });
                    if !due {
                        break;
                    }
                    let Some(p) = pending.pop_front() else { break };
                    let chunk = load_chunk(
                        &self.path,
                        &self.mmap,
                        &p,
                        &self.channels,
                        &self.declared,
                        &self.range,
                    )?;
                    if !chunk.entries.is_empty() {
                        self.held_bytes += chunk.owned_len();
                        self.high_water_bytes = self.high_water_bytes.max(self.held_bytes);
                        loaded.push(chunk);
                    }
                }
                let Some(best) = loaded
                    .iter()
                    .enumerate()
                    .filter_map(|(i, c)| c.head_key().map(|k| (k, i)))
                    .min()
                    .map(|(_, i)| i)
                else {
                    return Ok(None);
                };
                // Invariant: `best` came from `enumerate` and its head_key() was Some, so the
                // index and `chunk.next` are in bounds.
                let chunk = &mut loaded[best];
                let entry = &chunk.entries[chunk.next];
                chunk.next += 1;
                let records: &[u8] = match &chunk.buffer {
                    ChunkBuffer::Owned(v) => v,
                    ChunkBuffer::Mapped { start, len } => &self.mmap[*start..*start + *len],
                };
                let data = &records[entry.data_start..entry.data_start + entry.data_len];
                let Some(ch) = self.channels.get(&entry.channel_id) else {
                    return Ok(None);
                };
                let out = (
                    entry.channel_id,
                    entry.log_time,
                    entry.publish_time,
                    ch.codec.decode(data),
                );
                if chunk.next == chunk.entries.len() {
                    // Release the buffer as soon as its last message is out.
                    self.held_bytes -= chunk.owned_len();
                    loaded.swap_remove(best);
                }
                out
            }
        };
        // Invariant: entries and buffered messages only hold selected channel ids.
        let Some(ch) = self.channels.get(&channel_id) else {
            return Ok(None);
        };
        let seq = &mut self.topic_sequences[ch.topic_index];
        let sequence = *seq;
        *seq += 1;
        Ok(Some(ReadMessage {
            topic: ch.topic.clone(),
            channel_id,
            sequence,
            log_time_nanos: log_time,
            publish_time_nanos: publish_time,
            message,
        }))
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

fn undeclared_channel(path: &Path, channel_id: u16, log_time: u64) -> McapIoError {
    corrupt(
        path,
        format!(
            "message at log time {log_time} ns references channel {channel_id}, which the file never declares"
        ),
    )
}

/// Selected channels by id, and the selected topics, sorted.
type Selection = (BTreeMap<u16, SelectedChannel>, Vec<Arc<str>>);

/// Applies the topic selection and checks every selected channel has a codec.
fn select_channels(
    path: &Path,
    infos: &[ChannelInfo],
    options: &ReadOptions,
) -> Result<Selection, McapIoError> {
    let available: BTreeSet<&str> = infos.iter().map(|c| c.topic.as_str()).collect();
    for topic in &options.topics {
        if !available.contains(topic.as_str()) {
            return Err(McapIoError::TopicNotFound {
                path: path.to_path_buf(),
                topic: topic.clone(),
                available: if available.is_empty() {
                    "(none)".into()
                } else {
                    available.iter().copied().collect::<Vec<_>>().join(", ")
                },
            });
        }
    }
    let wanted: BTreeSet<&str> = options.topics.iter().map(String::as_str).collect();
    let mut selected: Vec<&ChannelInfo> = infos
        .iter()
        // "Every topic" means every topic of frames: dmdflow's own JSON records (actions,
        // gripper states) are read by the operators that use them, not as frames.
        .filter(|c| {
            if wanted.is_empty() {
                !c.schema_name.starts_with("dmdflow.")
            } else {
                wanted.contains(c.topic.as_str())
            }
        })
        .collect();
    // Validate in (topic, id) order so the reported channel does not depend on map order.
    selected.sort_by(|a, b| (&a.topic, a.id).cmp(&(&b.topic, b.id)));
    let topics: Vec<Arc<str>> = selected
        .iter()
        .map(|c| c.topic.as_str())
        .collect::<BTreeSet<_>>()
        .into_iter()
        .map(Arc::from)
        .collect();
    let mut channels = BTreeMap::new();
    for c in selected {
        let codec = codecs::codec_for(&c.schema_name, &c.schema_encoding, &c.message_encoding)
            .ok_or_else(|| McapIoError::UnsupportedSchema {
                path: path.to_path_buf(),
                topic: c.topic.clone(),
                schema: c.schema_name.clone(),
                schema_encoding: c.schema_encoding.clone(),
                message_encoding: c.message_encoding.clone(),
            })?;
        // `topics` holds every selected topic, so the search cannot fail.
        let topic_index = topics
            .binary_search_by(|t| (**t).cmp(c.topic.as_str()))
            .unwrap_or(0);
        channels.insert(
            c.id,
            SelectedChannel {
                topic: topics[topic_index].clone(),
                topic_index,
                codec,
            },
        );
    }
    Ok((channels, topics))
}

/// Counts selected messages in range from the message indexes; None if any chunk lacks them.
fn count_from_message_indexes(
    mmap: &[u8],
    summary: &mcap::Summary,
    chunks: &[&mcap::records::ChunkIndex],
    channels: &BTreeMap<u16, SelectedChannel>,
    range: &TimeRange,
) -> Option<u64> {
    // Chunks without message index offsets hold no messages when others have them (writers
    // emit schema/channel-only chunks like that); if none have them, we cannot count.
    let any_indexed = summary
        .chunk_indexes
        .iter()
        .any(|ci| !ci.message_index_offsets.is_empty());
    let mut total = 0u64;
    for ci in chunks {
        if ci.message_index_offsets.is_empty() {
            if any_indexed {
                continue;
            }
            return None;
        }
        let indexes = summary.read_message_indexes(mmap, ci).ok()?;
        total += indexes
            .iter()
            .filter(|(channel, _)| channels.contains_key(&channel.id))
            .flat_map(|(_, entries)| entries)
            .filter(|e| range.contains(e.log_time))
            .count() as u64;
    }
    Some(total)
}

/// Decompresses one chunk and lists its selected, in-range messages in (log time, offset) order.
fn load_chunk(
    path: &Path,
    mmap: &Mmap,
    pending: &PendingChunk,
    channels: &BTreeMap<u16, SelectedChannel>,
    declared: &BTreeSet<u16>,
    range: &TimeRange,
) -> Result<LoadedChunk, McapIoError> {
    let offset = pending.offset;
    let bad_index = || {
        corrupt(
            path,
            format!(
                "chunk index points at bytes {offset}..+{} but the file is {} bytes",
                pending.length,
                mmap.len()
            ),
        )
    };
    let start = usize::try_from(offset).map_err(|_| bad_index())?;
    let end = usize::try_from(pending.length)
        .ok()
        .and_then(|len| start.checked_add(len))
        .filter(|end| *end <= mmap.len())
        .ok_or_else(bad_index)?;
    let record = scan::record_at(&mmap[..end], start)
        .map_err(|detail| corrupt(path, detail))?
        .filter(|r| r.opcode == OP_CHUNK)
        .ok_or_else(|| {
            corrupt(
                path,
                format!("chunk index points at byte {offset}, which is not a chunk record"),
            )
        })?;
    let fields = scan::parse_chunk(record.body)
        .ok_or_else(|| corrupt(path, format!("chunk record at byte {offset} is malformed")))?;
    let records = scan::decompress(path, offset, &fields)?;
    let buffer = match records {
        std::borrow::Cow::Owned(v) => ChunkBuffer::Owned(v),
        std::borrow::Cow::Borrowed(_) => ChunkBuffer::Mapped {
            start: start + RECORD_PREFIX_LEN + fields.records_offset_in_body,
            len: fields.records.len(),
        },
    };
    let bytes: &[u8] = match &buffer {
        ChunkBuffer::Owned(v) => v,
        ChunkBuffer::Mapped { start, len } => &mmap[*start..*start + *len],
    };

    let mut entries = Vec::new();
    let mut pos = 0;
    while let Some(rec) = scan::record_at(bytes, pos)
        .map_err(|detail| corrupt(path, format!("in chunk at byte {offset}: {detail}")))?
    {
        if rec.opcode == OP_MESSAGE {
            let m = scan::parse_message(rec.body).ok_or_else(|| {
                corrupt(
                    path,
                    format!("in chunk at byte {offset}: message record at byte {pos} is malformed"),
                )
            })?;
            if !declared.contains(&m.channel_id) {
                return Err(undeclared_channel(path, m.channel_id, m.log_time));
            }
            if channels.contains_key(&m.channel_id) && range.contains(m.log_time) {
                let data_start = pos + RECORD_PREFIX_LEN + m.data_offset_in_body;
                entries.push(Entry {
                    log_time: m.log_time,
                    publish_time: m.publish_time,
                    channel_id: m.channel_id,
                    record_offset: pos,
                    data_start,
                    data_len: m.data.len(),
                });
            }
        }
        pos = rec.next;
    }
    // Writers append in arrival order, so a chunk need not be sorted by log time.
    entries.sort_by_key(|e| (e.log_time, e.record_offset));
    Ok(LoadedChunk {
        offset,
        buffer,
        entries,
        next: 0,
    })
}

/// The key-value pairs of the first metadata record called `name`, if the file has one.
/// Uses the summary's metadata index; files without one have no readable metadata here.
pub fn read_metadata(
    path: impl AsRef<Path>,
    name: &str,
) -> Result<Option<BTreeMap<String, String>>, McapIoError> {
    let path = path.as_ref();
    let mmap = scan::map_file(path)?;
    let Some(summary) = scan::read_summary(path, &mmap)? else {
        return Ok(None);
    };
    let Some(index) = summary.metadata_indexes.iter().find(|i| i.name == name) else {
        return Ok(None);
    };
    let record = mcap::read::metadata(&mmap, index).map_err(|source| McapIoError::Mcap {
        path: path.to_path_buf(),
        context: format!("reading metadata `{name}`"),
        source,
    })?;
    Ok(Some(record.metadata))
}

/// Every message on `topic` as `(log time, raw bytes)`, in file order, whatever its schema:
/// for small side topics the engine reads without a codec (the gripper state). Empty when the
/// file has no such topic.
pub fn read_raw_topic(path: &Path, topic: &str) -> Result<Vec<(u64, Vec<u8>)>, McapIoError> {
    let mmap = scan::map_file(path)?;
    // Our own bounds-checked scan, not the `mcap` crate's linear reader: that one reserves
    // whatever length a damaged string claims before reading it.
    let mut channels = std::collections::BTreeSet::new();
    let mut out = Vec::new();
    scan::scan_linear(path, &mmap, &mut |item| {
        match item {
            scan::Item::Channel {
                id, topic: name, ..
            } if name == topic => {
                channels.insert(id);
            }
            scan::Item::Message {
                channel_id,
                log_time,
                data,
                ..
            } if channels.contains(&channel_id) => out.push((log_time, data.to_vec())),
            _ => {}
        }
        Ok(())
    })?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codecs::test_fixtures::sample;
    use crate::codecs::{CompressedImageMsg, MessageKind};
    use crate::mcapio::LogWriter;

    /// (topic, message, log time) in write order.
    type Written = Vec<(String, Message, u64)>;

    fn write_log(path: &Path, chunk_size: u64, items: &Written) {
        let mut w = LogWriter::create_with_chunk_size(path, chunk_size).unwrap();
        for (topic, msg, t) in items {
            w.write(topic, msg, *t, *t + 1).unwrap();
        }
        w.commit().unwrap();
    }

    /// What a read must return: stable-sorted by log time (ties in write order), filtered.
    fn expected(
        items: &Written,
        topics: &[&str],
        start: u64,
        end: u64,
    ) -> Vec<(String, Message, u64)> {
        let mut out: Written = items
            .iter()
            .filter(|(topic, _, t)| {
                (topics.is_empty() || topics.contains(&topic.as_str())) && *t >= start && *t < end
            })
            .cloned()
            .collect();
        out.sort_by_key(|(_, _, t)| *t);
        out
    }

    fn read_all(path: &Path, options: &ReadOptions) -> (Vec<ReadMessage>, Option<u64>, usize) {
        let mut reader = LogReader::open(path, options).unwrap();
        let count = reader.message_count();
        let msgs: Vec<ReadMessage> = reader.by_ref().map(|m| m.unwrap()).collect();
        (msgs, count, reader.decompressed_high_water_bytes())
    }

    fn check(got: &[ReadMessage], want: &[(String, Message, u64)]) {
        assert_eq!(got.len(), want.len());
        let mut per_topic: BTreeMap<String, u64> = BTreeMap::new();
        for (g, (topic, msg, t)) in got.iter().zip(want) {
            assert_eq!(&*g.topic, topic.as_str());
            assert_eq!(g.log_time_nanos, *t);
            assert_eq!(g.publish_time_nanos, *t + 1);
            assert_eq!(g.message.as_ref().unwrap(), msg);
            let seq = per_topic.entry(topic.clone()).or_default();
            assert_eq!(g.sequence, *seq, "sequence within {topic}");
            *seq += 1;
        }
    }

    fn mixed_log() -> Written {
        let image = sample(MessageKind::CompressedImage);
        let pose = sample(MessageKind::Pose);
        let calib = sample(MessageKind::Calibration);
        let raw = sample(MessageKind::RawImage);
        vec![
            ("/pose".into(), pose.clone(), 30),
            ("/cam/image".into(), image.clone(), 10),
            ("/pose".into(), pose.clone(), 10),
            ("/cam/info".into(), calib.clone(), 5),
            ("/cam/image".into(), image.clone(), 40),
            ("/cam/raw".into(), raw.clone(), 20),
            ("/pose".into(), pose, 20),
            ("/cam/image".into(), image, 0),
            ("/cam/info".into(), calib, 50),
        ]
    }

    #[test]
    fn round_trip_in_log_time_order_single_and_many_chunks() {
        let dir = tempfile::tempdir().unwrap();
        let items = mixed_log();
        // One big chunk, and one message per chunk (overlapping chunks, since writes are out
        // of order).
        for chunk_size in [DEFAULT_CHUNK, 1] {
            let path = dir.path().join(format!("mixed_{chunk_size}.mcap"));
            write_log(&path, chunk_size, &items);
            let (got, count, _) = read_all(&path, &ReadOptions::default());
            let want = expected(&items, &[], 0, u64::MAX);
            check(&got, &want);
            assert_eq!(count, Some(want.len() as u64));
            // Ties at t=10 and t=20 keep write (file) order.
            let order: Vec<(&str, u64)> =
                got.iter().map(|m| (&*m.topic, m.log_time_nanos)).collect();
            assert_eq!(
                order,
                vec![
                    ("/cam/image", 0),
                    ("/cam/info", 5),
                    ("/cam/image", 10),
                    ("/pose", 10),
                    ("/cam/raw", 20),
                    ("/pose", 20),
                    ("/pose", 30),
                    ("/cam/image", 40),
                    ("/cam/info", 50)
                ]
            );
        }
    }

    const DEFAULT_CHUNK: u64 = crate::mcapio::writer::DEFAULT_CHUNK_SIZE_BYTES;

    #[test]
    fn topic_selection_and_time_range() {
        let dir = tempfile::tempdir().unwrap();
        let items = mixed_log();
        for chunk_size in [DEFAULT_CHUNK, 1] {
            let path = dir.path().join(format!("sel_{chunk_size}.mcap"));
            write_log(&path, chunk_size, &items);

            let opts = ReadOptions {
                topics: vec!["/pose".into(), "/cam/info".into()],
                ..ReadOptions::default()
            };
            let (got, count, _) = read_all(&path, &opts);
            let want = expected(&items, &["/pose", "/cam/info"], 0, u64::MAX);
            check(&got, &want);
            assert_eq!(count, Some(5));

            let opts = ReadOptions {
                topics: vec![],
                start_nanos: Some(10),
                end_nanos: Some(30),
            };
            let (got, count, _) = read_all(&path, &opts);
            let want = expected(&items, &[], 10, 30);
            check(&got, &want);
            assert_eq!(count, Some(4));

            let opts = ReadOptions {
                topics: vec!["/cam/image".into()],
                start_nanos: Some(5),
                end_nanos: None,
            };
            let (got, count, _) = read_all(&path, &opts);
            check(&got, &expected(&items, &["/cam/image"], 5, u64::MAX));
            assert_eq!(count, Some(2));

            let opts = ReadOptions {
                start_nanos: Some(1000),
                ..ReadOptions::default()
            };
            assert_eq!(read_all(&path, &opts).0.len(), 0);
        }
    }

    #[test]
    fn bad_options_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("opts.mcap");
        write_log(&path, DEFAULT_CHUNK, &mixed_log());
        let opts = ReadOptions {
            topics: vec!["/pose".into(), "/lidar".into()],
            ..ReadOptions::default()
        };
        let err = LogReader::open(&path, &opts).err().unwrap();
        let text = err.to_string();
        assert!(
            text.contains("opts.mcap") && text.contains("/lidar"),
            "{text}"
        );
        assert!(
            text.contains("/cam/image, /cam/info, /cam/raw, /pose"),
            "{text}"
        );

        let opts = ReadOptions {
            start_nanos: Some(5),
            end_nanos: Some(4),
            ..ReadOptions::default()
        };
        assert!(matches!(
            LogReader::open(&path, &opts),
            Err(McapIoError::InvalidTimeRange { .. })
        ));
        let missing = dir.path().join("missing.mcap");
        let err = LogReader::open(&missing, &ReadOptions::default())
            .err()
            .unwrap();
        assert!(matches!(err, McapIoError::Io { .. }));
        assert!(err.to_string().contains("missing.mcap"));
    }

    /// Deterministic pseudo-random log times, many small overlapping chunks.
    #[test]
    fn random_order_merges_overlapping_chunks() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("random.mcap");
        let pose = sample(MessageKind::Pose);
        let image = sample(MessageKind::CompressedImage);
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut items: Written = Vec::new();
        for i in 0..400u64 {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            // Mostly increasing with jitter, plus many exact ties.
            let t = i * 10 + (state % 200) / 20 * 10;
            let (topic, msg) = if state.is_multiple_of(3) {
                ("/cam/image", image.clone())
            } else {
                ("/pose", pose.clone())
            };
            items.push((topic.into(), msg, t));
        }
        write_log(&path, 600, &items);
        let summary = mcap::Summary::read(&std::fs::read(&path).unwrap())
            .unwrap()
            .unwrap();
        assert!(summary.chunk_indexes.len() > 20);
        let (got, count, _) = read_all(&path, &ReadOptions::default());
        check(&got, &expected(&items, &[], 0, u64::MAX));
        assert_eq!(count, Some(400));
        let opts = ReadOptions {
            topics: vec!["/pose".into()],
            start_nanos: Some(1000),
            end_nanos: Some(3000),
        };
        let (got, count, _) = read_all(&path, &opts);
        let want = expected(&items, &["/pose"], 1000, 3000);
        check(&got, &want);
        assert_eq!(count, Some(want.len() as u64));
    }

    #[test]
    fn memory_is_bounded_by_a_chunk() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("big.mcap");
        let mut w = LogWriter::create_with_chunk_size(&path, 64 * 1024).unwrap();
        let mut total = 0usize;
        for i in 0..400u64 {
            let data: Vec<u8> = (0..16 * 1024u32)
                .map(|j| (j as u64 * 31 + i) as u8)
                .collect();
            total += data.len();
            let msg = Message::CompressedImage(CompressedImageMsg {
                stamp_nanos: i,
                frame_id: "cam".into(),
                format: "jpeg".into(),
                data,
            });
            w.write("/cam/image", &msg, i * 1000, i * 1000).unwrap();
        }
        w.commit().unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        let max_chunk = summary
            .chunk_indexes
            .iter()
            .map(|c| c.uncompressed_size)
            .max()
            .unwrap() as usize;
        assert!(summary.chunk_indexes.len() >= 50);

        let (got, _, high_water) = read_all(&path, &ReadOptions::default());
        assert_eq!(got.len(), 400);
        assert!(high_water > 0);
        assert!(
            high_water <= 2 * max_chunk,
            "held {high_water} bytes, largest chunk {max_chunk}"
        );
        assert!(
            high_water * 20 < total,
            "held {high_water} of {total} bytes"
        );
    }

    #[test]
    fn truncated_files_error_and_never_panic() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("whole.mcap");
        write_log(&path, 200, &mixed_log());
        let bytes = std::fs::read(&path).unwrap();
        let cut = dir.path().join("cut.mcap");
        let mut errors = 0;
        for len in (0..bytes.len()).step_by(7) {
            std::fs::write(&cut, &bytes[..len]).unwrap();
            let result = LogReader::open(&cut, &ReadOptions::default())
                .and_then(|r| r.collect::<Result<Vec<_>, _>>());
            if let Err(e) = result {
                errors += 1;
                assert!(e.to_string().contains("cut.mcap"), "{e}");
            }
            // Inspect must not panic either.
            let _ = crate::mcapio::inspect(&cut);
        }
        assert!(errors > 0);
        // A cut in the middle of the data section names the problem.
        std::fs::write(&cut, &bytes[..bytes.len() / 3]).unwrap();
        let e = LogReader::open(&cut, &ReadOptions::default())
            .err()
            .unwrap();
        assert!(matches!(e, McapIoError::Corrupt { .. }), "{e}");
    }

    #[test]
    fn flipped_bytes_never_panic() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("whole.mcap");
        write_log(&path, 200, &mixed_log());
        let bytes = std::fs::read(&path).unwrap();
        let bad = dir.path().join("bad.mcap");
        for pos in (0..bytes.len()).step_by(5) {
            let mut b = bytes.clone();
            b[pos] ^= 0xA5;
            std::fs::write(&bad, &b).unwrap();
            if let Ok(r) = LogReader::open(&bad, &ReadOptions::default()) {
                for m in r {
                    if m.is_err() {
                        break;
                    }
                }
            }
            let _ = crate::mcapio::inspect(&bad);
        }
    }

    #[test]
    fn unindexed_small_file_is_read_linearly() {
        // A file written without a summary section, via the mcap crate directly.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("noindex.mcap");
        let pose = sample(MessageKind::Pose);
        {
            let file = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
            let mut w = mcap::WriteOptions::new()
                .emit_summary_records(false)
                .emit_summary_offsets(false)
                .emit_statistics(false)
                .emit_chunk_indexes(false)
                .emit_message_indexes(false)
                .chunk_size(Some(100))
                .create(file)
                .unwrap();
            let (name, schema) = crate::codecs::foxglove_proto::schema(MessageKind::Pose);
            let sid = w.add_schema(name, "protobuf", &schema).unwrap();
            let cid = w
                .add_channel(sid, "/pose", "protobuf", &BTreeMap::new())
                .unwrap();
            let data = crate::codecs::foxglove_proto::encode(&pose).unwrap();
            for t in [30u64, 10, 20, 10] {
                let header = mcap::records::MessageHeader {
                    channel_id: cid,
                    sequence: 0,
                    log_time: t,
                    publish_time: t,
                };
                w.write_to_known_channel(&header, &data).unwrap();
            }
            w.finish().unwrap();
        }
        let reader = LogReader::open(&path, &ReadOptions::default()).unwrap();
        assert!(!reader.is_indexed());
        assert_eq!(reader.message_count(), Some(4));
        let got: Vec<ReadMessage> = reader.map(|m| m.unwrap()).collect();
        let times: Vec<u64> = got.iter().map(|m| m.log_time_nanos).collect();
        assert_eq!(times, vec![10, 10, 20, 30]);
        assert_eq!(
            got.iter().map(|m| m.sequence).collect::<Vec<_>>(),
            vec![0, 1, 2, 3]
        );
        assert_eq!(got[0].message.as_ref().unwrap(), &pose);
        let report = crate::mcapio::inspect(&path).unwrap();
        assert!(!report.indexed);
        assert_eq!(report.channels[0].message_count, 4);
    }

    #[test]
    fn decode_errors_are_per_message() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("garbage.mcap");
        {
            let file = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
            let mut w = mcap::WriteOptions::new().create(file).unwrap();
            let (name, schema) = crate::codecs::foxglove_proto::schema(MessageKind::Pose);
            let sid = w.add_schema(name, "protobuf", &schema).unwrap();
            let cid = w
                .add_channel(sid, "/pose", "protobuf", &BTreeMap::new())
                .unwrap();
            let good = crate::codecs::foxglove_proto::encode(&sample(MessageKind::Pose)).unwrap();
            for (t, data) in [(1u64, vec![0xFFu8, 0xFF, 0xFF]), (2, good)] {
                let header = mcap::records::MessageHeader {
                    channel_id: cid,
                    sequence: 0,
                    log_time: t,
                    publish_time: t,
                };
                w.write_to_known_channel(&header, &data).unwrap();
            }
            w.finish().unwrap();
        }
        let got: Vec<ReadMessage> = LogReader::open(&path, &ReadOptions::default())
            .unwrap()
            .map(|m| m.unwrap())
            .collect();
        assert_eq!(got.len(), 2);
        assert!(got[0].message.is_err());
        assert!(got[1].message.is_ok());
    }

    #[test]
    fn uncompressed_chunks_are_read_from_the_map() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("plain.mcap");
        let pose = sample(MessageKind::Pose);
        {
            let file = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
            let mut w = mcap::WriteOptions::new()
                .compression(None)
                .chunk_size(Some(150))
                .create(file)
                .unwrap();
            let (name, schema) = crate::codecs::foxglove_proto::schema(MessageKind::Pose);
            let sid = w.add_schema(name, "protobuf", &schema).unwrap();
            let cid = w
                .add_channel(sid, "/pose", "protobuf", &BTreeMap::new())
                .unwrap();
            let data = crate::codecs::foxglove_proto::encode(&pose).unwrap();
            for t in [50u64, 40, 30, 20, 10, 0] {
                let header = mcap::records::MessageHeader {
                    channel_id: cid,
                    sequence: 0,
                    log_time: t,
                    publish_time: t,
                };
                w.write_to_known_channel(&header, &data).unwrap();
            }
            w.finish().unwrap();
        }
        let mut reader = LogReader::open(&path, &ReadOptions::default()).unwrap();
        assert!(reader.is_indexed());
        let got: Vec<ReadMessage> = reader.by_ref().map(|m| m.unwrap()).collect();
        let times: Vec<u64> = got.iter().map(|m| m.log_time_nanos).collect();
        assert_eq!(times, vec![0, 10, 20, 30, 40, 50]);
        assert!(got.iter().all(|m| m.message.as_ref() == Ok(&pose)));
        assert_eq!(reader.decompressed_high_water_bytes(), 0);
        let report = crate::mcapio::inspect(&path).unwrap();
        assert!(report.chunk_compression.contains_key("none"));
    }
}
