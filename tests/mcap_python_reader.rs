//! Checks that files written by LogWriter read back with the official Python `mcap` reader and
//! `mcap-protobuf-support` decoder (from the test venv the README's test command makes).

mod support;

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
