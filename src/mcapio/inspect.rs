//! [`inspect()`]: what an MCAP file holds (channels, schemas, counts, time span, chunking) and
//! whether the engine can decode each channel; printable as a table or serialisable as JSON.

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::path::Path;

use serde::Serialize;

use super::McapIoError;
use super::scan::{self, Item};
use crate::codecs;

/// One channel of an inspected file.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ChannelReport {
    pub channel_id: u16,
    pub topic: String,
    pub schema_name: String,
    pub schema_encoding: String,
    pub message_encoding: String,
    pub message_count: u64,
    pub first_log_time_nanos: Option<u64>,
    pub last_log_time_nanos: Option<u64>,
    /// Whether [`codecs::codec_for`] knows this channel's (schema, encodings).
    pub decodable: bool,
}

/// What [`inspect()`] found in a file.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct InspectReport {
    pub path: String,
    pub profile: String,
    pub library: String,
    /// True if the file has a summary section with chunk and message indexes (read through
    /// them); false if it was scanned linearly.
    pub indexed: bool,
    pub message_count: u64,
    pub start_time_nanos: Option<u64>,
    pub end_time_nanos: Option<u64>,
    pub chunk_count: u64,
    /// Chunk count per compression; uncompressed chunks are listed as `none`.
    pub chunk_compression: BTreeMap<String, u64>,
    /// Sorted by topic, then channel id. A channel that messages reference but the file never
    /// declares is listed with an empty topic and schema.
    pub channels: Vec<ChannelReport>,
}

/// Per-channel accumulator.
#[derive(Default)]
struct Tally {
    count: u64,
    first: Option<u64>,
    last: Option<u64>,
}

impl Tally {
    fn add(&mut self, t: u64) {
        self.count += 1;
        self.first = Some(self.first.map_or(t, |f| f.min(t)));
        self.last = Some(self.last.map_or(t, |l| l.max(t)));
    }
}

fn compression_label(c: &str) -> String {
    if c.is_empty() {
        "none".into()
    } else {
        c.into()
    }
}

/// Channels by id: (topic, schema name, schema encoding, message encoding).
type Channels = BTreeMap<u16, (String, String, String, String)>;

/// Inspects `path`: through the summary and message indexes when the file has them (cheap),
/// otherwise by streaming through the file one chunk at a time.
pub fn inspect(path: impl AsRef<Path>) -> Result<InspectReport, McapIoError> {
    let path = path.as_ref();
    let mmap = scan::map_file(path)?;
    let (profile, library) = scan::read_header(path, &mmap)?;
    let summary = scan::read_summary(path, &mmap)?;
    // Per-channel first/last times need message indexes. A chunk without message index offsets
    // is taken to hold no messages (writers put schema/channel-only chunks out like that) as long
    // as other chunks have them; the statistics, when present, must then agree with the count.
    let summary = summary.filter(|s| {
        s.chunk_indexes
            .iter()
            .any(|ci| !ci.message_index_offsets.is_empty())
    });
    let indexed = match summary {
        Some(s) => index_tallies(path, &mmap, &s)?.map(|t| (s, t)),
        None => None,
    };
    let mut report = InspectReport {
        path: path.display().to_string(),
        profile,
        library,
        indexed: indexed.is_some(),
        message_count: 0,
        start_time_nanos: None,
        end_time_nanos: None,
        chunk_count: 0,
        chunk_compression: BTreeMap::new(),
        channels: Vec::new(),
    };
    let (channels, tallies) = match indexed {
        Some((summary, tallies)) => (summary_channels(&summary, &mut report), tallies),
        None => scan_channels(path, &mmap, &mut report)?,
    };
    add_channels(&mut report, channels, tallies);
    Ok(report)
}

fn count_chunk(report: &mut InspectReport, compression: &str) {
    report.chunk_count += 1;
    *report
        .chunk_compression
        .entry(compression_label(compression))
        .or_default() += 1;
}

/// The channels and chunks the summary lists.
fn summary_channels(summary: &mcap::Summary, report: &mut InspectReport) -> Channels {
    let mut channels = Channels::new();
    for c in summary.channels.values() {
        let (name, enc) = c
            .schema
            .as_ref()
            .map(|s| (s.name.clone(), s.encoding.clone()))
            .unwrap_or_default();
        channels.insert(
            c.id,
            (c.topic.clone(), name, enc, c.message_encoding.clone()),
        );
    }
    for ci in &summary.chunk_indexes {
        count_chunk(report, &ci.compression);
    }
    channels
}

/// The channels, chunks and per-channel tallies of a file read from end to end.
fn scan_channels(
    path: &Path,
    mmap: &[u8],
    report: &mut InspectReport,
) -> Result<(Channels, BTreeMap<u16, Tally>), McapIoError> {
    let mut channels = Channels::new();
    let mut tallies: BTreeMap<u16, Tally> = BTreeMap::new();
    let mut schemas: HashMap<u16, (String, String)> = HashMap::new();
    scan::scan_linear(path, mmap, &mut |item| {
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
                let (name, enc) = schemas.get(&schema_id).cloned().unwrap_or_default();
                channels.insert(id, (topic, name, enc, message_encoding));
            }
            Item::Chunk { compression } => count_chunk(report, &compression),
            Item::Message {
                channel_id,
                log_time,
                ..
            } => tallies.entry(channel_id).or_default().add(log_time),
        }
        Ok(())
    })?;
    Ok((channels, tallies))
}

/// One line per channel with its tally, the totals and the file's time span.
fn add_channels(report: &mut InspectReport, channels: Channels, mut tallies: BTreeMap<u16, Tally>) {
    for (id, (topic, schema_name, schema_encoding, message_encoding)) in channels {
        let tally = tallies.remove(&id).unwrap_or_default();
        report.message_count += tally.count;
        report.channels.push(ChannelReport {
            channel_id: id,
            decodable: codecs::codec_for(&schema_name, &schema_encoding, &message_encoding)
                .is_some(),
            topic,
            schema_name,
            schema_encoding,
            message_encoding,
            message_count: tally.count,
            first_log_time_nanos: tally.first,
            last_log_time_nanos: tally.last,
        });
    }
    // Messages on channels the file never declares (invalid, but seen in the wild) are listed
    // with an empty topic and schema so the totals add up.
    for (id, tally) in tallies {
        report.message_count += tally.count;
        report.channels.push(ChannelReport {
            channel_id: id,
            topic: String::new(),
            schema_name: String::new(),
            schema_encoding: String::new(),
            message_encoding: String::new(),
            message_count: tally.count,
            first_log_time_nanos: tally.first,
            last_log_time_nanos: tally.last,
            decodable: false,
        });
    }
    report.start_time_nanos = report
        .channels
        .iter()
        .filter_map(|c| c.first_log_time_nanos)
        .min();
    report.end_time_nanos = report
        .channels
        .iter()
        .filter_map(|c| c.last_log_time_nanos)
        .max();
    report
        .channels
        .sort_by(|a, b| (&a.topic, a.channel_id).cmp(&(&b.topic, b.channel_id)));
}

/// Per-channel counts and times from the message indexes; None if they disagree with the
/// statistics (so the caller scans the file instead).
fn index_tallies(
    path: &Path,
    mmap: &[u8],
    summary: &mcap::Summary,
) -> Result<Option<BTreeMap<u16, Tally>>, McapIoError> {
    let mut tallies: BTreeMap<u16, Tally> = BTreeMap::new();
    for ci in &summary.chunk_indexes {
        if ci.message_index_offsets.is_empty() {
            continue;
        }
        let indexes =
            summary
                .read_message_indexes(mmap, ci)
                .map_err(|source| McapIoError::Mcap {
                    path: path.to_path_buf(),
                    context: format!(
                        "reading message indexes of the chunk at byte {}",
                        ci.chunk_start_offset
                    ),
                    source,
                })?;
        for (channel, entries) in indexes {
            let tally = tallies.entry(channel.id).or_default();
            for e in entries {
                tally.add(e.log_time);
            }
        }
    }
    let counted: u64 = tallies.values().map(|t| t.count).sum();
    match &summary.stats {
        Some(stats) if stats.message_count != counted => Ok(None),
        _ => Ok(Some(tallies)),
    }
}

fn opt_nanos(t: Option<u64>) -> String {
    t.map_or_else(|| "-".into(), |t| t.to_string())
}

impl fmt::Display for InspectReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let span = match (self.start_time_nanos, self.end_time_nanos) {
            (Some(s), Some(e)) => {
                format!("{s} .. {e} ns ({:.3} s)", e.saturating_sub(s) as f64 / 1e9)
            }
            _ => "-".into(),
        };
        let compression = self
            .chunk_compression
            .iter()
            .map(|(c, n)| format!("{c}: {n}"))
            .collect::<Vec<_>>()
            .join(", ");
        writeln!(f, "file:      {}", self.path)?;
        writeln!(f, "profile:   {:?}", self.profile)?;
        writeln!(f, "library:   {:?}", self.library)?;
        writeln!(
            f,
            "index:     {}",
            if self.indexed {
                "summary with chunk and message indexes"
            } else {
                "none (scanned linearly)"
            }
        )?;
        writeln!(f, "messages:  {}", self.message_count)?;
        writeln!(f, "time span: {span}")?;
        if compression.is_empty() {
            writeln!(f, "chunks:    {}", self.chunk_count)?;
        } else {
            writeln!(f, "chunks:    {} ({compression})", self.chunk_count)?;
        }

        let header = [
            "ID",
            "TOPIC",
            "SCHEMA",
            "SCHEMA ENC",
            "MSG ENC",
            "MESSAGES",
            "FIRST (ns)",
            "LAST (ns)",
            "DECODABLE",
        ];
        let rows: Vec<[String; 9]> = self
            .channels
            .iter()
            .map(|c| {
                [
                    c.channel_id.to_string(),
                    if c.topic.is_empty() {
                        "(undeclared)".into()
                    } else {
                        c.topic.clone()
                    },
                    c.schema_name.clone(),
                    c.schema_encoding.clone(),
                    c.message_encoding.clone(),
                    c.message_count.to_string(),
                    opt_nanos(c.first_log_time_nanos),
                    opt_nanos(c.last_log_time_nanos),
                    if c.decodable { "yes" } else { "no" }.to_string(),
                ]
            })
            .collect();
        let mut widths = header.map(str::len);
        for row in &rows {
            for (w, cell) in widths.iter_mut().zip(row) {
                *w = (*w).max(cell.chars().count());
            }
        }
        // Numbers right-aligned, text left-aligned.
        let numeric = [true, false, false, false, false, true, true, true, false];
        let mut line = |cells: &[String]| -> fmt::Result {
            let mut out = String::new();
            for (i, cell) in cells.iter().enumerate() {
                if i > 0 {
                    out.push_str("  ");
                }
                let pad = widths[i].saturating_sub(cell.chars().count());
                if numeric[i] {
                    out.push_str(&" ".repeat(pad));
                    out.push_str(cell);
                } else {
                    out.push_str(cell);
                    out.push_str(&" ".repeat(pad));
                }
            }
            writeln!(f, "{}", out.trim_end())
        };
        line(&header.map(String::from))?;
        for row in &rows {
            line(row)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codecs::MessageKind;
    use crate::codecs::test_fixtures::sample;
    use crate::mcapio::LogWriter;

    #[test]
    fn inspect_own_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("i.mcap");
        let mut w = LogWriter::create_with_chunk_size(&path, 1).unwrap();
        w.write("/pose", &sample(MessageKind::Pose), 20, 20)
            .unwrap();
        w.write("/cam/info", &sample(MessageKind::Calibration), 5, 5)
            .unwrap();
        w.write("/pose", &sample(MessageKind::Pose), 10, 10)
            .unwrap();
        w.commit().unwrap();
        let r = inspect(&path).unwrap();
        assert!(r.indexed);
        assert_eq!(r.profile, "");
        assert!(r.library.starts_with("dmdflow "));
        assert_eq!(r.message_count, 3);
        assert_eq!((r.start_time_nanos, r.end_time_nanos), (Some(5), Some(20)));
        // One message per chunk, plus the writer's chunk holding only schemas and channels.
        assert!(r.chunk_count >= 3);
        assert_eq!(r.chunk_compression.get("zstd"), Some(&r.chunk_count));
        let topics: Vec<&str> = r.channels.iter().map(|c| c.topic.as_str()).collect();
        assert_eq!(topics, ["/cam/info", "/pose"]);
        let pose = &r.channels[1];
        assert_eq!(pose.schema_name, "foxglove.PoseInFrame");
        assert_eq!(
            (
                pose.schema_encoding.as_str(),
                pose.message_encoding.as_str()
            ),
            ("protobuf", "protobuf")
        );
        assert_eq!(pose.message_count, 2);
        assert_eq!(
            (pose.first_log_time_nanos, pose.last_log_time_nanos),
            (Some(10), Some(20))
        );
        assert!(pose.decodable);

        let table = r.to_string();
        assert!(table.contains("foxglove.CameraCalibration"));
        // Every table row has the same column layout: the header and rows align on DECODABLE.
        let lines: Vec<&str> = table
            .lines()
            .filter(|l| l.contains("protobuf") || l.starts_with("ID"))
            .collect();
        assert_eq!(lines.len(), 3);
        let col = lines[0].find("DECODABLE").unwrap();
        assert!(
            lines[1..].iter().all(|l| l[col..].starts_with("yes")),
            "{table}"
        );

        let json: serde_json::Value = serde_json::to_value(&r).unwrap();
        assert_eq!(json["channels"][1]["message_count"], 2);
        assert_eq!(json["chunk_compression"]["zstd"], r.chunk_count);
    }

    #[test]
    fn not_an_mcap() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.mcap");
        std::fs::write(&path, b"hello, this is not an mcap file at all").unwrap();
        let err = inspect(&path).unwrap_err();
        assert!(matches!(err, McapIoError::NotMcap { .. }), "{err}");
        std::fs::write(&path, b"").unwrap();
        assert!(matches!(inspect(&path), Err(McapIoError::NotMcap { .. })));
    }
}
