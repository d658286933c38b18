//! Low-level MCAP record access shared by the reader and the inspector: bounds-checked record
//! parsing, chunk decompression with CRC checks, and a streaming linear scan for unindexed files.
//!
//! We parse records ourselves (rather than through `mcap`'s linear reader) so that every
//! structural problem becomes a [`McapIoError::Corrupt`] that says at which byte and in which
//! record things went wrong, and so that chunk decompression is under our control (memory
//! accounting, size checks).

use std::borrow::Cow;
use std::fs::File;
use std::io::Read;
use std::path::Path;

use memmap2::Mmap;

use super::McapIoError;

pub(crate) const OP_HEADER: u8 = 0x01;
pub(crate) const OP_FOOTER: u8 = 0x02;
pub(crate) const OP_SCHEMA: u8 = 0x03;
pub(crate) const OP_CHANNEL: u8 = 0x04;
pub(crate) const OP_MESSAGE: u8 = 0x05;
pub(crate) const OP_CHUNK: u8 = 0x06;
pub(crate) const OP_DATA_END: u8 = 0x0F;

/// Opcode (1 byte) plus record length (8 bytes).
pub(crate) const RECORD_PREFIX_LEN: usize = 9;

/// Memory-maps a file read-only, refusing files too short to hold the MCAP magic.
pub(crate) fn map_file(path: &Path) -> Result<Mmap, McapIoError> {
    let io = |action: &'static str| {
        move |source| McapIoError::Io {
            path: path.to_path_buf(),
            action,
            source,
        }
    };
    let file = File::open(path).map_err(io("open"))?;
    let len = file.metadata().map_err(io("stat"))?.len();
    if len < mcap::MAGIC.len() as u64 {
        return Err(McapIoError::NotMcap {
            path: path.to_path_buf(),
            detail: format!("file is only {len} bytes"),
        });
    }
    // SAFETY: the map is read-only. Like every mmap-based reader we rely on nobody truncating or
    // rewriting the file while it is open; logs are immutable once written (the writer renames
    // finished files into place), which is the documented contract of this module.
    unsafe { Mmap::map(&file) }.map_err(io("memory-map"))
}

/// Checks the leading magic bytes.
pub(crate) fn check_magic(path: &Path, bytes: &[u8]) -> Result<(), McapIoError> {
    if bytes.starts_with(mcap::MAGIC) {
        Ok(())
    } else {
        Err(McapIoError::NotMcap {
            path: path.to_path_buf(),
            detail: "missing MCAP magic bytes at the start".into(),
        })
    }
}

/// The summary section, or None for a file that was never closed (no footer to find it by).
pub(crate) fn read_summary(path: &Path, mmap: &[u8]) -> Result<Option<mcap::Summary>, McapIoError> {
    if !has_end_magic(mmap) {
        return Ok(None);
    }
    check_summary_lengths(mmap).map_err(|detail| corrupt(path, detail))?;
    mcap::Summary::read(mmap).map_err(|source| McapIoError::Mcap {
        path: path.to_path_buf(),
        context: "reading the summary section".into(),
        source,
    })
}

/// A length-prefixed field of a summary record, as the MCAP specification lays them out.
#[derive(Clone, Copy)]
enum Field {
    U8,
    U16,
    U32,
    U64,
    /// `u32` byte length, then UTF-8.
    Str,
    /// `u32` byte length, then bytes.
    Bytes,
    /// `u32` byte length, then (string, string) pairs.
    StrMap,
}

/// The fields of each summary record the `mcap` crate parses, up to its last variable-length
/// one (what follows is fixed-size and checked by the crate itself). Integer maps are
/// checked as byte arrays: their entries are fixed-size.
fn summary_layout(opcode: u8) -> &'static [Field] {
    use Field::*;
    match opcode {
        OP_SCHEMA => &[U16, Str, Str, Bytes],
        OP_CHANNEL => &[U16, U16, Str, Str, StrMap],
        // Chunk index: times, chunk offset and length, message index offsets, their length,
        // compression.
        0x08 => &[U64, U64, U64, U64, Bytes, U64, Str],
        // Attachment index: offset, length, times, data size, name, media type.
        0x0A => &[U64, U64, U64, U64, U64, Str, Str],
        // Statistics: counts and times, then the per-channel message counts.
        0x0B => &[U64, U16, U32, U32, U32, U32, U64, U64, Bytes],
        // Metadata and metadata index: name, then the map or nothing more.
        0x0C => &[Str, StrMap],
        0x0D => &[U64, U64, Str],
        0x0E => &[U8, U64, U64],
        _ => &[],
    }
}

/// Checks that every length-prefixed field of one record lies inside its body.
fn fields_fit(body: &[u8], layout: &[Field]) -> Option<()> {
    let mut f = Fields::new(body);
    for field in layout {
        match *field {
            Field::U8 => f.take(1).map(drop)?,
            Field::U16 => f.take(2).map(drop)?,
            Field::U32 => f.take(4).map(drop)?,
            Field::U64 => f.take(8).map(drop)?,
            Field::Str | Field::Bytes => {
                let len = usize::try_from(f.u32()?).ok()?;
                f.take(len)?;
            }
            Field::StrMap => {
                let len = usize::try_from(f.u32()?).ok()?;
                let mut entries = Fields::new(f.take(len)?);
                while entries.pos() < len {
                    for _ in 0..2 {
                        let n = usize::try_from(entries.u32()?).ok()?;
                        entries.take(n)?;
                    }
                }
            }
        }
    }
    Some(())
}

/// Walks the summary section (footer to its start) before the `mcap` crate parses it: every
/// record inside the file and every length inside its record. The crate reserves a string's
/// or a byte array's claimed length before it reads it, so a damaged length of up to 4 GiB
/// would be allocated; here it is a `Corrupt` error instead.
fn check_summary_lengths(mmap: &[u8]) -> Result<(), RecordDamage> {
    let footer_at = mmap.len() - mcap::MAGIC.len() - RECORD_PREFIX_LEN - 20;
    let footer = record_at(&mmap[..mmap.len() - mcap::MAGIC.len()], footer_at)?
        .filter(|r| r.opcode == OP_FOOTER)
        .ok_or(RecordDamage::NoFooter { at: footer_at })?;
    let summary_start = Fields::new(footer.body)
        .u64()
        .ok_or(RecordDamage::FooterCutOff { at: footer_at })?;
    if summary_start == 0 {
        return Ok(());
    }
    let start = usize::try_from(summary_start)
        .ok()
        .filter(|s| *s <= footer_at)
        .ok_or(RecordDamage::SummaryStart {
            start: summary_start,
            footer_at,
        })?;
    let section = &mmap[..footer_at];
    let mut pos = start;
    while let Some(record) = record_at(section, pos)? {
        if fields_fit(record.body, summary_layout(record.opcode)).is_none() {
            return Err(RecordDamage::SummaryRecord {
                pos,
                opcode: record.opcode,
                len: record.body.len(),
            });
        }
        pos = record.next;
    }
    Ok(())
}

/// True if the file ends with the MCAP magic, i.e. it was closed properly and has a footer.
pub(crate) fn has_end_magic(bytes: &[u8]) -> bool {
    // Header magic + footer record (9 + 20 bytes) + end magic.
    bytes.len() >= 2 * mcap::MAGIC.len() + RECORD_PREFIX_LEN + 20 && bytes.ends_with(mcap::MAGIC)
}

pub(crate) fn corrupt(path: &Path, detail: impl std::fmt::Display) -> McapIoError {
    McapIoError::Corrupt {
        path: path.to_path_buf(),
        detail: detail.to_string(),
    }
}

/// A record, or the summary section, whose lengths do not fit the bytes around them.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub(crate) enum RecordDamage {
    #[error(
        "record header at byte {pos} is cut off ({remaining} of {RECORD_PREFIX_LEN} bytes present)"
    )]
    HeaderCutOff { pos: usize, remaining: usize },
    #[error(
        "record at byte {pos} (opcode 0x{opcode:02x}) claims {len} bytes but only {available} remain"
    )]
    BodyCutOff {
        pos: usize,
        opcode: u8,
        len: u64,
        available: usize,
    },
    #[error("no footer record at byte {at}")]
    NoFooter { at: usize },
    #[error("footer at byte {at} is cut off")]
    FooterCutOff { at: usize },
    #[error("footer says the summary starts at byte {start}, past the footer at {footer_at}")]
    SummaryStart { start: u64, footer_at: usize },
    #[error(
        "summary record at byte {pos} (opcode 0x{opcode:02x}): a length inside it runs past its {len} bytes"
    )]
    SummaryRecord { pos: usize, opcode: u8, len: usize },
}

/// A little-endian cursor over a record body; every read is bounds-checked and returns None when
/// the body is too short, which callers turn into a `Corrupt` error naming the record.
pub(crate) struct Fields<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Fields<'a> {
    pub(crate) fn new(buf: &'a [u8]) -> Self {
        Self { buf, pos: 0 }
    }

    pub(crate) fn pos(&self) -> usize {
        self.pos
    }

    pub(crate) fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let end = self.pos.checked_add(n)?;
        let out = self.buf.get(self.pos..end)?;
        self.pos = end;
        Some(out)
    }

    fn array<const N: usize>(&mut self) -> Option<[u8; N]> {
        self.take(N)?.try_into().ok()
    }

    pub(crate) fn u16(&mut self) -> Option<u16> {
        self.array().map(u16::from_le_bytes)
    }

    pub(crate) fn u32(&mut self) -> Option<u32> {
        self.array().map(u32::from_le_bytes)
    }

    pub(crate) fn u64(&mut self) -> Option<u64> {
        self.array().map(u64::from_le_bytes)
    }

    /// A `u32` length-prefixed UTF-8 string.
    pub(crate) fn string(&mut self) -> Option<String> {
        let len = usize::try_from(self.u32()?).ok()?;
        String::from_utf8(self.take(len)?.to_vec()).ok()
    }

    pub(crate) fn rest(&mut self) -> &'a [u8] {
        let out = self.buf.get(self.pos..).unwrap_or(&[]);
        self.pos = self.buf.len();
        out
    }
}

/// One record found in a byte range: opcode, body, and the offset of the record after it.
pub(crate) struct RawRecord<'a> {
    pub opcode: u8,
    pub body: &'a [u8],
    pub next: usize,
}

/// Reads the record starting at `pos` in `buf`. `Ok(None)` at the exact end of the buffer;
/// an error message (without the file name) if the record is cut off.
pub(crate) fn record_at(buf: &[u8], pos: usize) -> Result<Option<RawRecord<'_>>, RecordDamage> {
    if pos >= buf.len() {
        return Ok(None);
    }
    let remaining = buf.len() - pos;
    let mut fields = Fields::new(&buf[pos..]);
    let (Some(opcode), Some(len)) = (fields.take(1).map(|b| b[0]), fields.u64()) else {
        return Err(RecordDamage::HeaderCutOff { pos, remaining });
    };
    let available = remaining - RECORD_PREFIX_LEN;
    let body = usize::try_from(len)
        .ok()
        .and_then(|len| fields.take(len))
        .ok_or(RecordDamage::BodyCutOff {
            pos,
            opcode,
            len,
            available,
        })?;
    Ok(Some(RawRecord {
        opcode,
        body,
        next: pos + RECORD_PREFIX_LEN + body.len(),
    }))
}

/// The fields of a Chunk record body.
pub(crate) struct ChunkFields<'a> {
    pub uncompressed_size: u64,
    pub uncompressed_crc: u32,
    pub compression: String,
    /// The (possibly compressed) records, borrowed from the file.
    pub records: &'a [u8],
    /// Offset of `records` within the chunk record body.
    pub records_offset_in_body: usize,
}

pub(crate) fn parse_chunk(body: &[u8]) -> Option<ChunkFields<'_>> {
    let mut f = Fields::new(body);
    // Message start and end times: the chunk index already has them.
    f.u64()?;
    f.u64()?;
    let uncompressed_size = f.u64()?;
    let uncompressed_crc = f.u32()?;
    let compression = f.string()?;
    let records_len = usize::try_from(f.u64()?).ok()?;
    let records_offset_in_body = f.pos();
    let records = f.take(records_len)?;
    Some(ChunkFields {
        uncompressed_size,
        uncompressed_crc,
        compression,
        records,
        records_offset_in_body,
    })
}

/// A Message record's header fields and payload.
pub(crate) struct MessageFields<'a> {
    pub channel_id: u16,
    pub log_time: u64,
    pub publish_time: u64,
    pub data: &'a [u8],
    /// Offset of `data` within the message record body.
    pub data_offset_in_body: usize,
}

pub(crate) fn parse_message(body: &[u8]) -> Option<MessageFields<'_>> {
    let mut f = Fields::new(body);
    let channel_id = f.u16()?;
    let _sequence = f.u32()?;
    let log_time = f.u64()?;
    let publish_time = f.u64()?;
    let data_offset_in_body = f.pos();
    Some(MessageFields {
        channel_id,
        log_time,
        publish_time,
        data: f.rest(),
        data_offset_in_body,
    })
}

/// Decompresses a chunk's records (borrowing them when uncompressed) and verifies the size and,
/// when the writer recorded one, the CRC.
pub(crate) fn decompress<'a>(
    path: &Path,
    chunk_offset: u64,
    chunk: &ChunkFields<'a>,
) -> Result<Cow<'a, [u8]>, McapIoError> {
    let size_mismatch = |got: usize| {
        corrupt(
            path,
            format!(
                "chunk at byte {chunk_offset}: records decompress to {got} bytes, header says {}",
                chunk.uncompressed_size
            ),
        )
    };
    let out: Cow<'a, [u8]> = match chunk.compression.as_str() {
        "" => Cow::Borrowed(chunk.records),
        "zstd" => {
            let expected =
                usize::try_from(chunk.uncompressed_size).map_err(|_| size_mismatch(usize::MAX))?;
            // Never trust the header's size for the allocation up front (a corrupt header could
            // claim exabytes); grow from a bounded guess and stop one byte past the claim.
            let mut out = Vec::with_capacity(expected.min(64 << 20));
            let decoder = zstd::stream::read::Decoder::with_buffer(chunk.records)
                .map_err(|e| corrupt(path, format!("chunk at byte {chunk_offset}: zstd: {e}")))?
                .single_frame();
            decoder
                .take(chunk.uncompressed_size.saturating_add(1))
                .read_to_end(&mut out)
                .map_err(|e| {
                    corrupt(
                        path,
                        format!("chunk at byte {chunk_offset}: zstd decompression failed: {e}"),
                    )
                })?;
            Cow::Owned(out)
        }
        other => {
            return Err(McapIoError::UnsupportedCompression {
                path: path.to_path_buf(),
                chunk_offset,
                compression: other.to_string(),
            });
        }
    };
    if out.len() as u64 != chunk.uncompressed_size {
        return Err(size_mismatch(out.len()));
    }
    if chunk.uncompressed_crc != 0 {
        let crc = crc32fast::hash(&out);
        if crc != chunk.uncompressed_crc {
            return Err(corrupt(
                path,
                format!(
                    "chunk at byte {chunk_offset}: CRC {crc:08x} does not match recorded {:08x}",
                    chunk.uncompressed_crc
                ),
            ));
        }
    }
    Ok(out)
}

/// What a linear scan reports, in file order.
pub(crate) enum Item<'a> {
    Schema {
        id: u16,
        name: String,
        encoding: String,
    },
    Channel {
        id: u16,
        schema_id: u16,
        topic: String,
        message_encoding: String,
    },
    Chunk {
        compression: String,
    },
    Message {
        channel_id: u16,
        log_time: u64,
        publish_time: u64,
        data: &'a [u8],
    },
}

/// Streams every schema, channel, chunk and message record of the data section in file
/// order, decompressing one chunk at a time. Stops at the Data End or Footer record; a file that
/// ends before either is reported as truncated.
pub(crate) fn scan_linear(
    path: &Path,
    bytes: &[u8],
    on: &mut dyn FnMut(Item<'_>) -> Result<(), McapIoError>,
) -> Result<(), McapIoError> {
    check_magic(path, bytes)?;
    let mut pos = mcap::MAGIC.len();
    loop {
        let record = record_at(bytes, pos)
            .map_err(|detail| corrupt(path, detail))?
            .ok_or_else(|| {
                corrupt(
                    path,
                    format!(
                        "file ends at byte {pos} without a Data End or Footer record (truncated? `mcap recover` can salvage it)"
                    ),
                )
            })?;
        match record.opcode {
            OP_CHUNK => {
                let chunk = parse_chunk(record.body).ok_or_else(|| {
                    corrupt(path, format!("chunk record at byte {pos} is malformed"))
                })?;
                on(Item::Chunk {
                    compression: chunk.compression.clone(),
                })?;
                let records = decompress(path, pos as u64, &chunk)?;
                let mut inner = 0;
                while let Some(rec) = record_at(&records, inner)
                    .map_err(|detail| corrupt(path, format!("in chunk at byte {pos}: {detail}")))?
                {
                    let location = || format!("in chunk at byte {pos}, record at byte {inner}");
                    inner_record(path, rec.opcode, rec.body, &location, on)?;
                    inner = rec.next;
                }
            }
            OP_DATA_END | OP_FOOTER => return Ok(()),
            op => {
                let location = || format!("at byte {pos}");
                inner_record(path, op, record.body, &location, on)?;
            }
        }
        pos = record.next;
    }
}

/// Handles the records that may appear both at top level and inside chunks.
fn inner_record(
    path: &Path,
    opcode: u8,
    body: &[u8],
    location: &dyn Fn() -> String,
    on: &mut dyn FnMut(Item<'_>) -> Result<(), McapIoError>,
) -> Result<(), McapIoError> {
    let malformed =
        |what: &str| corrupt(path, format!("{what} record {} is malformed", location()));
    match opcode {
        OP_SCHEMA => {
            let mut f = Fields::new(body);
            let (Some(id), Some(name), Some(encoding)) = (f.u16(), f.string(), f.string()) else {
                return Err(malformed("schema"));
            };
            on(Item::Schema { id, name, encoding })
        }
        OP_CHANNEL => {
            let mut f = Fields::new(body);
            let (Some(id), Some(schema_id), Some(topic), Some(message_encoding)) =
                (f.u16(), f.u16(), f.string(), f.string())
            else {
                return Err(malformed("channel"));
            };
            on(Item::Channel {
                id,
                schema_id,
                topic,
                message_encoding,
            })
        }
        OP_MESSAGE => {
            let m = parse_message(body).ok_or_else(|| malformed("message"))?;
            on(Item::Message {
                channel_id: m.channel_id,
                log_time: m.log_time,
                publish_time: m.publish_time,
                data: m.data,
            })
        }
        // Attachments, metadata, message indexes and unknown records carry nothing we need.
        _ => Ok(()),
    }
}

/// Reads the Header record (profile, library) that follows the leading magic.
pub(crate) fn read_header(path: &Path, bytes: &[u8]) -> Result<(String, String), McapIoError> {
    check_magic(path, bytes)?;
    let pos = mcap::MAGIC.len();
    let rec = record_at(bytes, pos)
        .map_err(|detail| corrupt(path, detail))?
        .ok_or_else(|| corrupt(path, "file ends right after the magic bytes"))?;
    let mut f = Fields::new(rec.body);
    match (rec.opcode, f.string(), f.string()) {
        (OP_HEADER, Some(profile), Some(library)) => Ok((profile, library)),
        _ => Err(corrupt(
            path,
            "the first record is not a well-formed Header record",
        )),
    }
}
