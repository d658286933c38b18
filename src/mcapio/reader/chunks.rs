//! Reading in log-time order: the next message of the pending chunks, each chunk
//! decompressed only when the smallest pending log time reaches it.

use super::*;

impl LogReader {
    pub(super) fn next_message(&mut self) -> Result<Option<ReadMessage>, McapIoError> {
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

pub(super) fn undeclared_channel(path: &Path, channel_id: u16, log_time: u64) -> McapIoError {
    corrupt(
        path,
        format!(
            "message at log time {log_time} ns references channel {channel_id}, which the file never declares"
        ),
    )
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
