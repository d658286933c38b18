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
fn expected(items: &Written, topics: &[&str], start: u64, end: u64) -> Vec<(String, Message, u64)> {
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
        let order: Vec<(&str, u64)> = got.iter().map(|m| (&*m.topic, m.log_time_nanos)).collect();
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
