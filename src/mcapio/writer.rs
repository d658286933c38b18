//! [`LogWriter`]: writes decoded messages to a new MCAP file as Foxglove protobuf, atomically:
//! everything goes to `PATH.partial`, which becomes `PATH` only on [`LogWriter::commit`].

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use mcap::records::MessageHeader;

use super::McapIoError;
use crate::codecs::{Message, MessageKind, foxglove_proto};
use crate::output::PartialFile;

/// Default uncompressed chunk size: big enough for good zstd ratios, small enough that a reader
/// holds little memory per chunk.
pub const DEFAULT_CHUNK_SIZE_BYTES: u64 = 4 * 1024 * 1024;

/// What a finished write produced.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WriteSummary {
    /// Where the file now is (`PATH` after commit, `PATH.partial` after `finish_partial`).
    pub path: PathBuf,
    pub messages: u64,
    /// Size of the finished file.
    pub bytes: u64,
}

struct ChannelState {
    id: u16,
    kind: MessageKind,
    next_sequence: u32,
}

/// Writes one MCAP file. Dropping it without [`commit`](Self::commit) or
/// [`finish_partial`](Self::finish_partial) aborts: the partial file is removed.
pub struct LogWriter {
    path: PathBuf,
    partial: PathBuf,
    /// None once finished or aborted; Drop then has nothing to clean up.
    writer: Option<mcap::Writer<PartialFile>>,
    channels: BTreeMap<String, ChannelState>,
    schemas: BTreeMap<MessageKind, u16>,
    /// Topics of JSON messages with their own JSON schema: channel id and next sequence.
    json_channels: BTreeMap<String, (u16, u32)>,
    messages: u64,
}

impl LogWriter {
    /// Starts writing `path` (via `path.partial`) with the default chunk size.
    pub fn create(path: impl AsRef<Path>) -> Result<Self, McapIoError> {
        Self::create_with_chunk_size(path, DEFAULT_CHUNK_SIZE_BYTES)
    }

    /// Starts writing `path` with chunks of about `chunk_size_bytes` uncompressed bytes.
    pub fn create_with_chunk_size(
        path: impl AsRef<Path>,
        chunk_size_bytes: u64,
    ) -> Result<Self, McapIoError> {
        let path = path.as_ref().to_path_buf();
        // A stale `.partial` from a crashed run is overwritten: it was never committed.
        let file = PartialFile::create(&path)?;
        let partial = file.partial_path().to_path_buf();
        let writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .use_chunks(true)
            .chunk_size(Some(chunk_size_bytes.max(1)))
            .emit_summary_offsets(true)
            .emit_statistics(true)
            .emit_chunk_indexes(true)
            .emit_message_indexes(true)
            .profile("")
            .library(concat!("dmdflow ", env!("CARGO_PKG_VERSION")))
            // Multithreaded zstd output depends on the worker count, hence on the machine;
            // one thread keeps the same inputs giving the same bytes everywhere.
            .compression_threads(0)
            // A failed start drops the partial file, which removes it.
            .create(file)
            .map_err(|source| McapIoError::Mcap {
                path: partial.clone(),
                context: "starting the MCAP file".into(),
                source,
            })?;
        Ok(Self {
            path,
            partial,
            writer: Some(writer),
            channels: BTreeMap::new(),
            schemas: BTreeMap::new(),
            json_channels: BTreeMap::new(),
            messages: 0,
        })
    }

    /// The file being written until commit.
    pub fn partial_path(&self) -> &Path {
        &self.partial
    }

    /// Messages written so far.
    pub fn message_count(&self) -> u64 {
        self.messages
    }

    /// Writes a metadata record (indexed in the summary) of string key-value pairs.
    pub fn write_metadata(
        &mut self,
        name: &str,
        metadata: BTreeMap<String, String>,
    ) -> Result<(), McapIoError> {
        let writer = self
            .writer
            .as_mut()
            .ok_or_else(|| McapIoError::WriterClosed {
                path: self.path.clone(),
                detail: "already finished".into(),
            })?;
        let record = mcap::records::Metadata {
            name: name.to_owned(),
            metadata,
        };
        writer
            .write_metadata(&record)
            .map_err(|source| McapIoError::Mcap {
                path: self.partial.clone(),
                context: format!("writing metadata `{name}`"),
                source,
            })
    }

    /// Appends one message. The first message on a topic registers its channel with the
    /// Foxglove protobuf schema of the message's kind; later messages must have the same kind.
    /// Log times need not be increasing.
    pub fn write(
        &mut self,
        topic: &str,
        message: &Message,
        log_time_nanos: u64,
        publish_time_nanos: u64,
    ) -> Result<(), McapIoError> {
        let kind = message.kind();
        if self.json_channels.contains_key(topic) {
            return Err(McapIoError::TopicEncoding {
                path: self.path.clone(),
                topic: topic.to_owned(),
                registered: "JSON",
            });
        }
        if let Some(ch) = self.channels.get(topic)
            && ch.kind != kind
        {
            return Err(McapIoError::KindMismatch {
                path: self.path.clone(),
                topic: topic.to_string(),
                registered: ch.kind,
                found: kind,
                log_time_nanos,
            });
        }
        // Encode before touching the file so a bad message leaves it unchanged.
        let data = foxglove_proto::encode(message).map_err(|source| McapIoError::Encode {
            path: self.path.clone(),
            topic: topic.to_string(),
            log_time_nanos,
            source,
        })?;
        let path = &self.partial;
        let writer = self
            .writer
            .as_mut()
            .ok_or_else(|| McapIoError::WriterClosed {
                path: path.clone(),
                detail: "already finished".into(),
            })?;
        let mcap_err = |context: String| {
            move |source| McapIoError::Mcap {
                path: path.clone(),
                context,
                source,
            }
        };
        if !self.channels.contains_key(topic) {
            let schema_id = match self.schemas.get(&kind) {
                Some(id) => *id,
                None => {
                    let (name, schema) = foxglove_proto::schema(kind);
                    let id = writer
                        .add_schema(name, "protobuf", &schema)
                        .map_err(mcap_err(format!("adding schema {name}")))?;
                    self.schemas.insert(kind, id);
                    id
                }
            };
            let id = writer
                .add_channel(schema_id, topic, "protobuf", &BTreeMap::new())
                .map_err(mcap_err(format!("adding channel for topic {topic}")))?;
            self.channels.insert(
                topic.to_string(),
                ChannelState {
                    id,
                    kind,
                    next_sequence: 0,
                },
            );
        }
        let Some(ch) = self.channels.get_mut(topic) else {
            // Inserted just above.
            return Ok(());
        };
        append(
            writer,
            path,
            (ch.id, &mut ch.next_sequence),
            topic,
            (log_time_nanos, publish_time_nanos),
            &data,
        )?;
        self.messages += 1;
        Ok(())
    }

    /// Appends one JSON message on a topic whose schema is not a Foxglove one (e.g. the gripper
    /// state, `schemas/conventions.md`): the first message registers the channel with
    /// `schema_name` and the JSON Schema `schema`. A topic is either JSON or Foxglove.
    pub fn write_json(
        &mut self,
        topic: &str,
        schema_name: &str,
        schema: &[u8],
        data: &[u8],
        log_time_nanos: u64,
    ) -> Result<(), McapIoError> {
        let path = &self.partial;
        let writer = self
            .writer
            .as_mut()
            .ok_or_else(|| McapIoError::WriterClosed {
                path: path.clone(),
                detail: "already finished".into(),
            })?;
        let mcap_err = |context: String| {
            move |source| McapIoError::Mcap {
                path: path.clone(),
                context,
                source,
            }
        };
        if self.channels.contains_key(topic) {
            return Err(McapIoError::TopicEncoding {
                path: path.clone(),
                topic: topic.to_owned(),
                registered: "Foxglove",
            });
        }
        if !self.json_channels.contains_key(topic) {
            let schema_id = writer
                .add_schema(schema_name, "jsonschema", schema)
                .map_err(mcap_err(format!("adding schema {schema_name}")))?;
            let id = writer
                .add_channel(schema_id, topic, "json", &BTreeMap::new())
                .map_err(mcap_err(format!("adding channel for topic {topic}")))?;
            self.json_channels.insert(topic.to_owned(), (id, 0));
        }
        let Some((id, sequence)) = self.json_channels.get_mut(topic) else {
            // Inserted just above.
            return Ok(());
        };
        append(
            writer,
            path,
            (*id, sequence),
            topic,
            (log_time_nanos, log_time_nanos),
            data,
        )?;
        self.messages += 1;
        Ok(())
    }

    /// Finishes the file (summary, indexes, footer), syncs it and renames it to `PATH`.
    pub fn commit(mut self) -> Result<WriteSummary, McapIoError> {
        let closed = self.finish()?.commit()?;
        Ok(self.summary(closed))
    }

    /// Finishes the file properly but leaves it at `PATH.partial` (e.g. an interrupted run whose
    /// output is valid but must not be mistaken for a complete one).
    pub fn finish_partial(mut self) -> Result<WriteSummary, McapIoError> {
        let closed = self.finish()?.keep_partial()?;
        Ok(self.summary(closed))
    }

    /// Discards the output: removes `PATH.partial`.
    pub fn abort(mut self) -> Result<(), McapIoError> {
        match self.writer.take() {
            // Unfinished: the summary is not worth writing into a file about to go.
            Some(writer) => Ok(writer.into_inner().remove()?),
            None => Ok(()),
        }
    }

    /// Writes the summary section and hands back the file to commit or keep.
    fn finish(&mut self) -> Result<PartialFile, McapIoError> {
        let Some(mut writer) = self.writer.take() else {
            return Err(McapIoError::WriterClosed {
                path: self.partial.clone(),
                detail: "already finished".into(),
            });
        };
        // On error the writer, and with it the half-written partial file, is dropped: removed.
        writer.finish().map_err(|source| McapIoError::Mcap {
            path: self.partial.clone(),
            context: "writing the summary section".into(),
            source,
        })?;
        Ok(writer.into_inner())
    }

    fn summary(&self, closed: crate::output::Closed) -> WriteSummary {
        WriteSummary {
            path: closed.path,
            messages: self.messages,
            bytes: closed.bytes,
        }
    }
}

/// Writes one message on a registered channel `(id, next sequence)` at `(log, publish)` time
/// and advances the sequence. MCAP sequence numbers are u32; they wrap, as the spec allows.
fn append(
    writer: &mut mcap::Writer<PartialFile>,
    path: &Path,
    (channel_id, sequence): (u16, &mut u32),
    topic: &str,
    (log_time, publish_time): (u64, u64),
    data: &[u8],
) -> Result<(), McapIoError> {
    writer
        .write_to_known_channel(
            &MessageHeader {
                channel_id,
                sequence: *sequence,
                log_time,
                publish_time,
            },
            data,
        )
        .map_err(|source| McapIoError::Mcap {
            path: path.to_path_buf(),
            context: format!("writing message on {topic} at log time {log_time} ns"),
            source,
        })?;
    *sequence = sequence.wrapping_add(1);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codecs::test_fixtures::sample;
    use crate::mcapio::{LogReader, ReadOptions};

    fn write_some(w: &mut LogWriter) {
        w.write("/pose", &sample(MessageKind::Pose), 2, 2).unwrap();
        w.write("/img", &sample(MessageKind::CompressedImage), 1, 1)
            .unwrap();
        w.write("/pose", &sample(MessageKind::Pose), 3, 3).unwrap();
    }

    #[test]
    fn commit_renames_into_place() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.mcap");
        let mut w = LogWriter::create(&path).unwrap();
        assert_eq!(w.partial_path(), dir.path().join("out.mcap.partial"));
        write_some(&mut w);
        assert!(w.partial_path().exists() && !path.exists());
        let summary = w.commit().unwrap();
        assert_eq!(summary.messages, 3);
        assert_eq!(summary.path, path);
        assert_eq!(summary.bytes, std::fs::metadata(&path).unwrap().len());
        assert!(!dir.path().join("out.mcap.partial").exists());
        let n = LogReader::open(&path, &ReadOptions::default())
            .unwrap()
            .count();
        assert_eq!(n, 3);
    }

    #[test]
    fn summary_has_statistics_indexes_and_sequences() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("stats.mcap");
        let mut w = LogWriter::create(&path).unwrap();
        write_some(&mut w);
        w.commit().unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        let stats = summary.stats.as_ref().unwrap();
        assert_eq!(stats.message_count, 3);
        assert_eq!(stats.channel_count, 2);
        assert_eq!(stats.schema_count, 2);
        assert_eq!(summary.chunk_indexes.len(), 1);
        assert_eq!(summary.chunk_indexes[0].compression, "zstd");
        assert_eq!(summary.chunk_indexes[0].message_index_offsets.len(), 2);
        let mut seqs: Vec<(String, u32)> = mcap::MessageStream::new(&bytes)
            .unwrap()
            .map(|m| {
                let m = m.unwrap();
                (m.channel.topic.clone(), m.sequence)
            })
            .collect();
        seqs.sort();
        let want = [("/img", 0), ("/pose", 0), ("/pose", 1)];
        assert_eq!(seqs, want.map(|(t, s)| (t.to_string(), s)));
    }

    #[test]
    fn finish_partial_leaves_a_valid_partial_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.mcap");
        let mut w = LogWriter::create(&path).unwrap();
        write_some(&mut w);
        let summary = w.finish_partial().unwrap();
        assert_eq!(summary.path, dir.path().join("p.mcap.partial"));
        assert!(!path.exists() && summary.path.exists());
        let n = LogReader::open(&summary.path, &ReadOptions::default())
            .unwrap()
            .count();
        assert_eq!(n, 3);
    }

    #[test]
    fn abort_and_drop_remove_everything() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.mcap");
        let mut w = LogWriter::create(&path).unwrap();
        write_some(&mut w);
        w.abort().unwrap();
        assert!(!path.exists() && !dir.path().join("a.mcap.partial").exists());

        let mut w = LogWriter::create(&path).unwrap();
        write_some(&mut w);
        drop(w);
        assert!(!path.exists() && !dir.path().join("a.mcap.partial").exists());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    #[test]
    fn kind_change_on_a_topic_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("k.mcap");
        let mut w = LogWriter::create(&path).unwrap();
        w.write("/x", &sample(MessageKind::Pose), 1, 1).unwrap();
        let err = w
            .write("/x", &sample(MessageKind::RawImage), 7, 7)
            .unwrap_err();
        assert!(matches!(err, McapIoError::KindMismatch { .. }));
        let text = err.to_string();
        assert!(text.contains("/x") && text.contains("Pose") && text.contains("RawImage"));
        assert!(text.contains("k.mcap") && text.contains('7'), "{text}");
        // The writer is still usable.
        w.write("/x", &sample(MessageKind::Pose), 2, 2).unwrap();
        assert_eq!(w.commit().unwrap().messages, 2);
    }

    #[test]
    fn create_in_missing_directory_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("no/such/dir/x.mcap");
        let err = LogWriter::create(&path).err().unwrap();
        assert!(err.to_string().contains("x.mcap.partial"), "{err}");
    }
}
