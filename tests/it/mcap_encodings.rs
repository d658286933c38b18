//! Logs of every supported message kind in each supported encoding (built with the `mcap`
//! writer) decode to the same frames and poses.

use std::collections::BTreeMap;
use std::path::Path;

use dmdflow::codecs::{
    self, CalibrationMsg, CompressedImageMsg, Message, MessageKind, PoseMsg, RawImageMsg,
    TransformMsg,
};
use dmdflow::graph;
use dmdflow::operator::Outcome;
use dmdflow::runtime::{RunOptions, run};

fn jpeg() -> Vec<u8> {
    let img = image::RgbImage::from_fn(8, 6, |x, y| {
        image::Rgb([(x * 30) as u8, (y * 40) as u8, 90])
    });
    let mut out = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut out),
        image::ImageFormat::Jpeg,
    )
    .unwrap();
    out
}

/// (topic, message) at stamps 1 s, 2 s, 3 s.
fn messages() -> Vec<(&'static str, Message)> {
    let mut out = Vec::new();
    for i in 1..=3u64 {
        let t = i * 1_000_000_000;
        let f = i as f64;
        out.push((
            "/image",
            Message::CompressedImage(CompressedImageMsg {
                stamp_nanos: t,
                frame_id: "cam".into(),
                format: "jpeg".into(),
                data: jpeg(),
            }),
        ));
        out.push((
            "/raw",
            Message::RawImage(RawImageMsg {
                stamp_nanos: t,
                frame_id: "cam".into(),
                width: 2,
                height: 3,
                encoding: "bgr8".into(),
                is_bigendian: false,
                step: 6,
                data: (0u8..18).map(|v| v * i as u8).collect(),
            }),
        ));
        out.push((
            "/pose",
            Message::Pose(PoseMsg {
                stamp_nanos: t,
                frame_id: "world".into(),
                translation: [f, 2.0 * f, 0.5],
                rotation_xyzw: [0.0, 0.0, 0.6, 0.8],
            }),
        ));
        out.push((
            "/poses",
            Message::Poses(vec![PoseMsg {
                stamp_nanos: t,
                frame_id: "world".into(),
                translation: [0.0, f, 0.0],
                rotation_xyzw: [0.6, 0.0, 0.0, 0.8],
            }]),
        ));
        out.push((
            "/tf",
            Message::Transforms(vec![TransformMsg {
                stamp_nanos: t,
                parent_frame_id: "world".into(),
                child_frame_id: "camera".into(),
                translation: [f, 0.0, 1.0],
                rotation_xyzw: [0.0, 0.6, 0.0, 0.8],
            }]),
        ));
        out.push((
            "/calib",
            Message::Calibration(CalibrationMsg {
                stamp_nanos: t,
                frame_id: "cam".into(),
                width: 8,
                height: 6,
                distortion_model: "plumb_bob".into(),
                d: vec![0.0; 5],
                k: [5.0, 0.0, 4.0, 0.0, 5.5, 3.0, 0.0, 0.0, 1.0],
                r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                p: [5.0, 0.0, 4.0, 0.0, 0.0, 5.5, 3.0, 0.0, 0.0, 0.0, 1.0, 0.0],
            }),
        ));
    }
    out
}

type Encoder = fn(&Message) -> Vec<u8>;
type Schema = fn(MessageKind) -> (&'static str, Vec<u8>);

fn write_log(
    path: &Path,
    schema_encoding: &str,
    message_encoding: &str,
    encode: Encoder,
    schema: Schema,
) {
    let mut w = mcap::Writer::new(std::io::BufWriter::new(
        std::fs::File::create(path).unwrap(),
    ))
    .unwrap();
    let mut channels = BTreeMap::new();
    for (i, (topic, message)) in messages().into_iter().enumerate() {
        let channel = *channels.entry(topic).or_insert_with(|| {
            let (name, data) = schema(message.kind());
            let schema_id = w.add_schema(name, schema_encoding, &data).unwrap();
            w.add_channel(schema_id, topic, message_encoding, &BTreeMap::new())
                .unwrap()
        });
        let t = 1_000_000_000 * (1 + i as u64 / 6);
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: i as u32,
            log_time: t,
            publish_time: t,
        };
        w.write_to_known_channel(&header, &encode(&message))
            .unwrap();
    }
    w.finish().unwrap();
}

/// Every frame the source emits, as frame-log lines without the file name.
fn frames_of(dir: &Path, log: &Path) -> Vec<serde_json::Value> {
    let text = format!(
        "[nodes.log]\nop = \"mcap-source\"\npaths = [\"{}\"]\ncamera_frame = \"camera\"\n\
         [nodes.dec]\nop = \"decode\"\ninputs.compressed = \"log.images\"\n\
         [nodes.dec_raw]\nop = \"decode\"\ninputs.raw = \"log.raw\"\n\
         [nodes.images]\nop = \"frame-log\"\npath = \"images.jsonl\"\ninputs.frames = \"dec.image\"\n\
         [nodes.raw]\nop = \"frame-log\"\npath = \"raw.jsonl\"\ninputs.frames = \"dec_raw.image\"\n\
         [nodes.poses]\nop = \"frame-log\"\npath = \"poses.jsonl\"\ninputs.frames = \"log.poses\"\n\
         [nodes.calib]\nop = \"frame-log\"\npath = \"calib.jsonl\"\ninputs.frames = \"log.calibration\"\n",
        log.display()
    );
    let g = graph::validate("t.toml", &text, &dir.join("t.toml"), &[])
        .unwrap_or_else(|r| panic!("{r}"));
    let report = run(&g, RunOptions::default()).unwrap();
    assert_eq!(
        report.outcome,
        Outcome::Complete,
        "{}: {:?}",
        log.display(),
        report.failure
    );
    let mut frames = Vec::new();
    for file in ["images", "raw", "poses", "calib"] {
        for line in std::fs::read_to_string(dir.join(format!("{file}.jsonl")))
            .unwrap()
            .lines()
        {
            let mut v: serde_json::Value = serde_json::from_str(line).unwrap();
            v.as_object_mut().unwrap().remove("log");
            frames.push(v);
        }
    }
    frames
}

#[test]
fn every_encoding_gives_the_same_frames() {
    let dir = tempfile::tempdir().unwrap();
    let encodings: [(&str, &str, &str, Encoder, Schema); 3] = [
        (
            "protobuf",
            "protobuf",
            "protobuf",
            |m| codecs::foxglove_proto::encode(m).unwrap(),
            codecs::foxglove_proto::schema,
        ),
        (
            "json",
            "jsonschema",
            "json",
            |m| codecs::foxglove_json::encode(m).unwrap(),
            codecs::foxglove_json::schema,
        ),
        (
            "cdr",
            "ros2msg",
            "cdr",
            |m| codecs::ros2_cdr::encode(m).unwrap(),
            codecs::ros2_cdr::schema,
        ),
    ];
    let mut results = Vec::new();
    for (name, schema_encoding, message_encoding, encode, schema) in encodings {
        let log = dir.path().join(format!("{name}.mcap"));
        write_log(&log, schema_encoding, message_encoding, encode, schema);
        results.push((name, frames_of(dir.path(), &log)));
    }
    let (first_name, first) = &results[0];
    // 3 images, 3 raw images, 9 poses (pose, poses, tf), 3 calibrations.
    assert_eq!(first.len(), 18, "{first:#?}");
    let pose_lines: Vec<&serde_json::Value> =
        first.iter().filter(|f| f["kind"] == "pose").collect();
    assert_eq!(pose_lines.len(), 9);
    assert!(first.iter().any(|f| f["topic"] == "/tf"
        && f["world_from_camera"]["translation"] == serde_json::json!([2.0, 0.0, 1.0])));
    assert!(
        first
            .iter()
            .any(|f| f["kind"] == "calibration" && f["intrinsics"]["fy"] == 5.5)
    );
    for (name, frames) in &results[1..] {
        assert_eq!(frames, first, "{name} differs from {first_name}");
    }
}
