//! Checks that files written by LogWriter read back with the official Python `mcap` reader and
//! `mcap-protobuf-support` decoder (from the test venv the README's test command makes).

use crate::support;

use std::path::Path;
use std::process::Command;

use dmdflow::codecs::{CompressedImageMsg, Message, PoseMsg};
use dmdflow::mcapio::LogWriter;

#[test]
fn official_python_reader_reads_our_file() {
    let python = support::python();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("py.mcap");
    let mut w = LogWriter::create_with_chunk_size(&path, 2048).unwrap();
    for i in 0..50u64 {
        let pose = Message::Pose(PoseMsg {
            stamp_nanos: i,
            frame_id: "map".into(),
            translation: [1.5 + i as f64, -2.0, 0.25],
            rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
        });
        let image = Message::CompressedImage(CompressedImageMsg {
            stamp_nanos: i,
            frame_id: "cam".into(),
            format: "jpeg".into(),
            data: vec![i as u8; 300],
        });
        // Out of log-time order across the two topics.
        w.write("/pose", &pose, 1_000 + i * 10, 0).unwrap();
        w.write("/cam/image", &image, 500 + i * 20, 0).unwrap();
    }
    assert_eq!(w.commit().unwrap().messages, 100);

    let script =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/check_official_reader.py");
    let out = Command::new(&python)
        .arg(&script)
        .arg(&path)
        .arg("100")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "python reader failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(stdout.trim(), r#"{"/cam/image": 50, "/pose": 50}"#);
}

#[test]
fn official_python_reader_lists_the_same_messages_as_mcap_sink_wrote() {
    let python = support::python();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("convert.mcap");
    let graph = Path::new(env!("CARGO_MANIFEST_DIR")).join("graphs/convert.toml");
    let overrides =
        [dmdflow::graph::Override::parse(&format!("out.path={}", out.display())).unwrap()];
    let g = dmdflow::graph::load(&graph, &overrides).unwrap_or_else(|r| panic!("{r}"));
    let report = dmdflow::runtime::run(&g, dmdflow::runtime::RunOptions::default()).unwrap();
    assert_eq!(report.outcome, dmdflow::operator::Outcome::Complete);

    let ours: Vec<(String, u64)> = dmdflow::mcapio::LogReader::open(&out, &Default::default())
        .unwrap()
        .map(|m| {
            let m = m.unwrap();
            (m.topic.to_string(), m.log_time_nanos)
        })
        .collect();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/list_messages.py");
    let listed = Command::new(&python)
        .arg(&script)
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        listed.status.success(),
        "{}",
        String::from_utf8_lossy(&listed.stderr)
    );
    let theirs: Vec<(String, u64)> = String::from_utf8_lossy(&listed.stdout)
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (
                v["topic"].as_str().unwrap().to_owned(),
                v["log_time"].as_u64().unwrap(),
            )
        })
        .collect();
    assert_eq!(ours.len(), 295);
    let mut ours_sorted = ours.clone();
    let mut theirs_sorted = theirs.clone();
    ours_sorted.sort();
    theirs_sorted.sort();
    assert_eq!(ours_sorted, theirs_sorted);
}
