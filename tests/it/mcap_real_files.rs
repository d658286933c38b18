//! Reads and inspects MCAP files written by other tools (rosbag2, the `mcap` crate's test data).

use std::path::PathBuf;

use dmdflow::mcapio::{LogReader, McapIoError, ReadOptions, inspect};

use crate::support;

fn files(dir: &str) -> Vec<PathBuf> {
    let dir = support::real_data().join(dir);
    let entries = std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    let mut out: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    out.sort();
    out
}

#[test]
fn rosbag2_files_inspect_and_are_rejected_as_unsupported() {
    let files = files("rosbag2");
    assert!(!files.is_empty(), "no rosbag2 files in fixtures/real");
    for path in files {
        let report = inspect(&path).unwrap_or_else(|e| panic!("inspect {}: {e}", path.display()));
        println!("{report}");
        assert!(!report.channels.is_empty(), "{}", path.display());
        assert!(report.channels.iter().all(|c| !c.decodable));
        let json = serde_json::to_string(&report).unwrap();
        assert!(json.contains("\"channels\""));

        let err = match LogReader::open(&path, &ReadOptions::default()) {
            Ok(_) => panic!("{} opened although nothing is supported", path.display()),
            Err(e) => e,
        };
        let McapIoError::UnsupportedSchema { topic, schema, .. } = &err else {
            panic!("{}: unexpected error {err}", path.display());
        };
        let text = err.to_string();
        println!("  open: {text:.200}");
        assert!(text.contains(topic.as_str()) && text.contains(schema.as_str()));
        assert!(text.contains(&path.display().to_string()));
        assert!(text.contains("foxglove.CompressedImage (protobuf)"));

        // A topic that does not exist names the ones that do.
        let opts = ReadOptions {
            topics: vec!["/no/such/topic".into()],
            ..ReadOptions::default()
        };
        match LogReader::open(&path, &opts) {
            Err(McapIoError::TopicNotFound {
                topic, available, ..
            }) => {
                assert_eq!(topic, "/no/such/topic");
                assert!(available.contains(report.channels[0].topic.as_str()));
            }
            Err(e) => panic!("{}: unexpected error {e}", path.display()),
            Ok(_) => panic!("{}: missing topic accepted", path.display()),
        }
    }
}

#[test]
fn wrong_format_encoding_is_reported() {
    let path = support::real_data()
        .join("rosbag2/rosbag2_tests_resources_mcap_wrong_rmw_test_wrong_rmw_test_0.mcap");
    let report = inspect(&path).unwrap();
    assert!(
        report
            .channels
            .iter()
            .all(|c| c.message_encoding == "wrong_format")
    );
    assert_eq!(report.message_count, 7);
    let err = LogReader::open(&path, &ReadOptions::default())
        .err()
        .unwrap();
    assert!(err.to_string().contains("ros2msg/wrong_format"), "{err}");
}

#[test]
fn mcap_crate_files() {
    let files = files("mcap-crate");
    assert_eq!(files.len(), 4, "the mcap crate's four test files");
    for path in files {
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        let inspected = inspect(&path);
        let opened = LogReader::open(&path, &ReadOptions::default());
        match &inspected {
            Ok(r) => println!("{r}"),
            Err(e) => println!("{name}: inspect error: {e}"),
        }
        match &opened {
            Ok(r) => println!("{name}: opened, indexed={}", r.is_indexed()),
            Err(e) => println!("{name}: open error: {e}"),
        }
        if name == "chunk_not_closed.mcap" {
            let e = inspected.expect_err("truncated file must not inspect");
            assert!(matches!(e, McapIoError::Corrupt { .. }), "{e}");
            assert!(e.to_string().contains("chunk_not_closed.mcap"));
            let e = opened.err().expect("truncated file must not open");
            assert!(matches!(e, McapIoError::Corrupt { .. }), "{e}");
        } else if name == "zstd_chunk_with_padding.mcap" {
            // No summary and no channel records: its 12 messages sit on undeclared channel 0.
            let r = inspected.unwrap();
            assert!(!r.indexed);
            assert_eq!(r.message_count, 12);
            assert_eq!(r.channels.len(), 1);
            assert_eq!(r.channels[0].topic, "");
            let e = opened.err().expect("messages on an undeclared channel");
            assert!(e.to_string().contains("channel 0"), "{e}");
        } else {
            let r = inspected.unwrap();
            assert!(r.indexed);
            assert_eq!(r.message_count, 826);
            // Every message is on a declared channel, and the counts add up.
            let per_channel: u64 = r.channels.iter().map(|c| c.message_count).sum();
            assert_eq!(per_channel, 826, "{name}");
            assert!(matches!(
                opened.err().unwrap(),
                McapIoError::UnsupportedSchema { .. }
            ));
        }
    }
}
