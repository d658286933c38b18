//! Opening a log: its summary and chunk indexes where it has them (else a linear scan
//! that buffers the selected messages), the topic selection checked against the codecs,
//! and the message count the read will yield.

use super::chunks::undeclared_channel;
use super::*;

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
        let selected = Selected {
            channels,
            topics,
            declared: infos.iter().map(|c| c.id).collect(),
        };
        Ok(Self::new(
            path,
            mmap,
            selected,
            range,
            Source::Indexed {
                pending,
                loaded: Vec::new(),
            },
            message_count,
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
        let selected = Selected {
            channels,
            topics,
            declared,
        };
        let mut reader = Self::new(
            path,
            mmap,
            selected,
            range,
            Source::Buffered(messages.into_iter()),
            message_count,
        );
        reader.held_bytes = held_bytes;
        reader.high_water_bytes = held_bytes;
        Ok(reader)
    }

    /// A reader at the start of `source`, which yields `message_count` messages of the
    /// `selected` channels.
    fn new(
        path: PathBuf,
        mmap: Mmap,
        selected: Selected,
        range: TimeRange,
        source: Source,
        message_count: Option<u64>,
    ) -> Self {
        let Selected {
            channels,
            topics,
            declared,
        } = selected;
        let indexed = matches!(source, Source::Indexed { .. });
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
}

/// What a read takes from the file's channels.
struct Selected {
    channels: BTreeMap<u16, SelectedChannel>,
    /// The selected topics, sorted.
    topics: Vec<Arc<str>>,
    /// Every channel the file declares, selected or not.
    declared: BTreeSet<u16>,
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
