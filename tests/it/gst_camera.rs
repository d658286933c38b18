//! `gst-source` over real GStreamer pipelines: what a graph receives is what the pipeline
//! made (the same JPEG bytes, the same pixels), stamped on the wall clock at capture; the
//! committed demonstration's JPEGs played by `multifilesrc` give the policy the actions the
//! MCAP log of the same frames gives; pipelines that cannot run are refused with the element
//! named; a stalled camera ends the stream after `idle_secs`. Skipped (with a SKIPPED line)
//! where GStreamer or an element is missing; a failure in CI.

use crate::support;

use std::path::{Path, PathBuf};

use dmdflow::codecs::Message;
use dmdflow::graph::validate;
use dmdflow::mcapio::LogReader;
use dmdflow::operator::Outcome;
use dmdflow::runtime::{RunOptions, RunReport, run};
use gstreamer as gst;
use gstreamer::prelude::*;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Plays `head ! multifilesink` to the end: the buffers the pipeline makes, one file each, as
/// GStreamer itself writes them (for raw video, rows padded to 4 bytes).
fn pipeline_buffers(head: &str, dir: &Path) -> Vec<Vec<u8>> {
    std::fs::create_dir_all(dir).unwrap();
    let description = format!("{head} ! multifilesink location={}/%05d.bin", dir.display());
    let pipeline = gst::parse::launch(&description).unwrap();
    pipeline.set_state(gst::State::Playing).unwrap();
    let bus = pipeline.bus().unwrap();
    let message = bus
        .timed_pop_filtered(
            gst::ClockTime::from_seconds(120),
            &[gst::MessageType::Eos, gst::MessageType::Error],
        )
        .expect("the reference pipeline ends");
    pipeline.set_state(gst::State::Null).unwrap();
    assert!(
        matches!(message.view(), gst::MessageView::Eos(_)),
        "{description}: {message:?}"
    );
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    files.iter().map(|f| std::fs::read(f).unwrap()).collect()
}

fn run_graph(text: &str) -> RunReport {
    let graph =
        validate("test.toml", text, Path::new("test.toml"), &[]).unwrap_or_else(|r| panic!("{r}"));
    run(&graph, RunOptions::default()).unwrap()
}

fn toml_string(s: &str) -> String {
    toml::Value::String(s.to_owned()).to_string()
}

/// What an MCAP log holds, by kind: (log time, bytes) of compressed images, raw images, and
/// the JSON of actions.
#[derive(Default)]
struct Logged {
    compressed: Vec<(u64, Vec<u8>)>,
    raw: Vec<(u64, u32, u32, Vec<u8>)>,
    actions: Vec<serde_json::Value>,
}

fn logged(path: &Path) -> Logged {
    let mut out = Logged::default();
    for m in LogReader::open(path, &Default::default()).unwrap() {
        let m = m.unwrap();
        match m.message.unwrap() {
            Message::CompressedImage(c) => out.compressed.push((m.log_time_nanos, c.data)),
            Message::RawImage(r) => out.raw.push((m.log_time_nanos, r.width, r.height, r.data)),
            _ => {}
        }
    }
    out.actions = dmdflow::mcapio::read_raw_topic(path, "/actions")
        .unwrap()
        .into_iter()
        .map(|(_, data)| serde_json::from_slice(&data).unwrap())
        .collect();
    out
}

#[test]
fn jpeg_frames_reach_the_graph_byte_for_byte_stamped_at_capture() {
    let test = "jpeg_frames_reach_the_graph_byte_for_byte_stamped_at_capture";
    if !support::gstreamer_or_skip(
        test,
        &["videotestsrc", "timeoverlay", "jpegenc", "multifilesink"],
    ) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let head = "videotestsrc num-buffers=15 pattern=ball ! \
                video/x-raw,width=160,height=120,framerate=30/1 ! timeoverlay ! jpegenc quality=85";
    let expected = pipeline_buffers(head, &dir.path().join("reference"));
    assert_eq!(expected.len(), 15);
    let out = dir.path().join("frames.mcap");
    let before = dmdflow::clock::wall_clock_nanos();
    let report = run_graph(&format!(
        "[graph]\nmode = \"offline\"\n\
         [nodes.camera]\nop = \"gst-source\"\npipeline = {}\n\
         [nodes.log]\nop = \"mcap-sink\"\npath = {}\ninputs.compressed = \"camera.compressed\"\n",
        toml_string(&format!("{head} ! appsink")),
        toml_string(&out.display().to_string()),
    ));
    let after = dmdflow::clock::wall_clock_nanos();
    assert_eq!(report.outcome, Outcome::Complete, "{:?}", report.failure);
    let got = logged(&out);
    let bytes: Vec<&Vec<u8>> = got.compressed.iter().map(|(_, b)| b).collect();
    assert_eq!(bytes.len(), expected.len());
    assert!(
        bytes.iter().zip(&expected).all(|(a, b)| *a == b),
        "JPEG bytes differ"
    );
    // The first frame was captured when the pipeline started playing, inside the run; the
    // others follow at the stream's 1/30 s, whenever they were pulled.
    let stamps: Vec<u64> = got.compressed.iter().map(|(t, _)| *t).collect();
    assert!(before <= stamps[0] && stamps[0] <= after, "{stamps:?}");
    for pair in stamps.windows(2) {
        let step = pair[1] as i64 - pair[0] as i64;
        assert!((step - 33_333_333).abs() < 250_000, "step {step} ns");
    }
}

#[test]
fn raw_frames_reach_decode_pixel_for_pixel_with_padded_rows_repacked() {
    let test = "raw_frames_reach_decode_pixel_for_pixel_with_padded_rows_repacked";
    if !support::gstreamer_or_skip(
        test,
        &[
            "videotestsrc",
            "timeoverlay",
            "videoconvert",
            "multifilesink",
        ],
    ) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    // 162 RGB pixels are 486 bytes a row, which GStreamer pads to 488.
    let (width, height) = (162usize, 90usize);
    let head = format!(
        "videotestsrc num-buffers=10 pattern=smpte ! timeoverlay ! videoconvert ! \
         video/x-raw,format=RGB,width={width},height={height},framerate=10/1"
    );
    let expected = pipeline_buffers(&head, &dir.path().join("reference"));
    assert_eq!(expected.len(), 10);
    assert_eq!(expected[0].len(), 488 * height, "GStreamer pads the rows");
    let out = dir.path().join("frames.mcap");
    let report = run_graph(&format!(
        "[graph]\nmode = \"offline\"\n\
         [nodes.camera]\nop = \"gst-source\"\npipeline = {}\n\
         [nodes.decode]\nop = \"decode\"\ninputs.raw = \"camera.raw\"\n\
         [nodes.log]\nop = \"mcap-sink\"\npath = {}\nimage_encoding = \"raw\"\n\
         inputs.images = \"decode.image\"\n",
        toml_string(&format!("{head} ! appsink")),
        toml_string(&out.display().to_string()),
    ));
    assert_eq!(report.outcome, Outcome::Complete, "{:?}", report.failure);
    let got = logged(&out);
    assert_eq!(got.raw.len(), expected.len());
    for (i, ((_, w, h, pixels), padded)) in got.raw.iter().zip(&expected).enumerate() {
        assert_eq!((*w as usize, *h as usize), (width, height));
        let rows: Vec<u8> = padded
            .chunks(488)
            .flat_map(|r| &r[..width * 3])
            .copied()
            .collect();
        assert!(pixels == &rows, "frame {i}: pixels differ");
    }
}

/// The committed demonstration's JPEGs, one file each, in order.
fn fixture_jpegs(dir: &Path) -> Vec<Vec<u8>> {
    std::fs::create_dir_all(dir).unwrap();
    let fixture = repo().join("fixtures/push_demo.mcap");
    let jpegs = logged(&fixture).compressed;
    for (i, (_, data)) in jpegs.iter().enumerate() {
        std::fs::write(dir.join(format!("{i:05}.jpg")), data).unwrap();
    }
    jpegs.into_iter().map(|(_, d)| d).collect()
}

#[test]
fn fixture_jpegs_played_by_gstreamer_give_the_policy_the_actions_the_log_gives() {
    let test = "fixture_jpegs_played_by_gstreamer_give_the_policy_the_actions_the_log_gives";
    if !support::gstreamer_or_skip(test, &["multifilesrc"]) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let jpegs = fixture_jpegs(&dir.path().join("jpegs"));
    let model = support::models_dir().join("policy_resnet18.onnx");
    let pipeline = format!(
        "multifilesrc location={}/%05d.jpg stop-index={} caps=image/jpeg,framerate=10/1 ! appsink",
        dir.path().join("jpegs").display(),
        jpegs.len() - 1
    );
    let graph = |source: String, port: &str, out: &Path| {
        format!(
            "[graph]\nmode = \"offline\"\n{source}\n\
             [nodes.decode]\nop = \"decode\"\ninputs.compressed = \"camera.{port}\"\n\
             [nodes.policy]\nop = \"policy-infer\"\nmodel = {}\nthreads = 1\n\
             inputs.images = \"decode.image\"\n\
             [nodes.log]\nop = \"mcap-sink\"\npath = {}\ninputs.actions = \"policy.actions\"\n\
             inputs.compressed = \"camera.{port}\"\n",
            toml_string(&model.display().to_string()),
            toml_string(&out.display().to_string()),
        )
    };
    let from_gst = dir.path().join("gst.mcap");
    let report = run_graph(&graph(
        format!(
            "[nodes.camera]\nop = \"gst-source\"\npipeline = {}\n",
            toml_string(&pipeline)
        ),
        "compressed",
        &from_gst,
    ));
    assert_eq!(report.outcome, Outcome::Complete, "{:?}", report.failure);
    let from_log = dir.path().join("log.mcap");
    let report = run_graph(&graph(
        format!(
            "[nodes.camera]\nop = \"mcap-source\"\npaths = [{}]\ntopics = [\"/camera/image\"]\n",
            toml_string(&repo().join("fixtures/push_demo.mcap").display().to_string())
        ),
        "images",
        &from_log,
    ));
    assert_eq!(report.outcome, Outcome::Complete, "{:?}", report.failure);
    let (gst, log) = (logged(&from_gst), logged(&from_log));
    let bytes: Vec<Vec<u8>> = gst.compressed.into_iter().map(|(_, d)| d).collect();
    assert!(
        bytes == jpegs,
        "the graph got other bytes than the files hold"
    );
    // The stamps differ (capture on this run's clock against the recording's); all else
    // the policy made is the same.
    let strip = |actions: Vec<serde_json::Value>| -> Vec<serde_json::Value> {
        actions
            .into_iter()
            .map(|mut a| {
                a.as_object_mut().unwrap().remove("stamp_nanos");
                a
            })
            .collect()
    };
    let (gst_actions, log_actions) = (strip(gst.actions), strip(log.actions));
    assert_eq!(gst_actions.len(), jpegs.len());
    assert_eq!(gst_actions, log_actions);
}

/// The run's failure, or the error that stopped it starting, as text.
fn failure(text: &str) -> String {
    let graph =
        validate("test.toml", text, Path::new("test.toml"), &[]).unwrap_or_else(|r| panic!("{r}"));
    match run(&graph, RunOptions::default()) {
        Err(e) => format!("{e:#}"),
        Ok(report) => match report.failure {
            Some(f) => f.message,
            None => panic!("the run should fail: {:?}", report.outcome),
        },
    }
}

fn camera_graph(pipeline: &str) -> String {
    format!(
        "[graph]\nmode = \"offline\"\n\
         [nodes.camera]\nop = \"gst-source\"\npipeline = {}\nfirst_frame_secs = 60.0\n\
         [nodes.sink]\nop = \"discard\"\ninputs.frames = \"camera.compressed\"\n",
        toml_string(pipeline)
    )
}

#[test]
fn pipelines_that_cannot_run_are_refused_naming_the_element_and_what_was_expected() {
    let test = "pipelines_that_cannot_run_are_refused_naming_the_element_and_what_was_expected";
    if !support::gstreamer_or_skip(
        test,
        &["videotestsrc", "audiotestsrc", "fakesink", "v4l2src"],
    ) {
        return;
    }
    // Found by the check, before anything plays.
    let checked = |pipeline: &str| -> String {
        match validate(
            "test.toml",
            &camera_graph(pipeline),
            Path::new("t.toml"),
            &[],
        ) {
            Ok(_) => panic!("`{pipeline}` should not pass the check"),
            Err(report) => report.to_string(),
        }
    };
    let typo = checked("videotestsrcc ! appsink");
    assert!(typo.contains("videotestsrcc"), "{typo}");
    let no_sink = checked("videotestsrc ! fakesink");
    assert!(no_sink.contains("no appsink"), "{no_sink}");
    // Linked (GStreamer refuses a link whose caps cannot meet before we see it), but the
    // appsink's caps take nothing the graph can.
    let caps = checked("audiotestsrc ! appsink caps=audio/x-raw");
    assert!(
        caps.contains("audio/x-raw") && caps.contains("image/jpeg"),
        "{caps}"
    );
    // Found when it plays: caps the graph cannot take, a camera that is not there.
    let negotiation = failure(&camera_graph(
        "videotestsrc num-buffers=3 ! video/x-raw,format=I420 ! appsink",
    ));
    assert!(
        negotiation.contains("element `videotestsrc")
            && negotiation.contains("video/x-raw,format=RGB"),
        "{negotiation}"
    );
    let device = "/dev/video-dmdflow-test-absent";
    let absent = failure(&camera_graph(&format!("v4l2src device={device} ! appsink")));
    assert!(
        absent.contains("element `v4l2src") && absent.contains(device),
        "{absent}"
    );
}

#[test]
fn a_stalled_camera_ends_the_stream_after_idle_secs() {
    let test = "a_stalled_camera_ends_the_stream_after_idle_secs";
    if !support::gstreamer_or_skip(test, &["videotestsrc"]) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("frames.jsonl");
    // One frame now, the next in a minute: the camera has stalled.
    let report = run_graph(&format!(
        "[graph]\nmode = \"online\"\n\
         [nodes.camera]\nop = \"gst-source\"\nidle_secs = 0.5\npipeline = {}\n\
         [nodes.log]\nop = \"frame-log\"\npath = {}\nwall_clock = true\n\
         inputs.frames = \"camera.raw\"\n",
        toml_string(
            "videotestsrc is-live=true ! video/x-raw,format=RGB,width=32,height=24,framerate=1/60 ! appsink"
        ),
        toml_string(&frames.display().to_string()),
    ));
    assert_eq!(report.outcome, Outcome::Complete, "{:?}", report.failure);
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&frames)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 1, "{lines:?}");
    // Stamped at capture, before it was logged.
    let stamp = lines[0]["stamp_nanos"].as_u64().unwrap();
    let logged_at = lines[0]["logged_at_nanos"].as_u64().unwrap();
    assert!(stamp <= logged_at, "{stamp} > {logged_at}");
}

#[test]
fn a_recording_keeps_the_jpeg_bytes_the_pipeline_made() {
    let test = "a_recording_keeps_the_jpeg_bytes_the_pipeline_made";
    if !support::gstreamer_or_skip(test, &["videotestsrc", "jpegenc", "multifilesink"]) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let head = "videotestsrc num-buffers=12 pattern=ball ! \
                video/x-raw,width=320,height=240,framerate=30/1 ! jpegenc quality=80";
    let expected = pipeline_buffers(head, &dir.path().join("reference"));
    let out = dir.path().join("recorded.mcap");
    // Decoded on the way (as the recording graph decodes for its pose join), written with
    // the camera's own bytes.
    let report = run_graph(&format!(
        "[graph]\nmode = \"offline\"\n\
         [nodes.camera]\nop = \"gst-source\"\npipeline = {}\n\
         [nodes.decode]\nop = \"decode\"\ninputs.compressed = \"camera.compressed\"\n\
         [nodes.log]\nop = \"mcap-sink\"\npath = {}\nimage_encoding = \"camera\"\ninputs.images = \"decode.image\"\n",
        toml_string(&format!("{head} ! appsink")),
        toml_string(&out.display().to_string()),
    ));
    assert_eq!(report.outcome, Outcome::Complete, "{:?}", report.failure);
    let got = logged(&out);
    assert_eq!(got.compressed.len(), expected.len());
    for (k, ((_, bytes), want)) in got.compressed.iter().zip(&expected).enumerate() {
        assert!(
            bytes == want,
            "frame {k}: the recorded JPEG is not the pipeline's"
        );
    }
}

#[test]
fn a_recording_that_loses_frames_to_a_faster_camera_says_so_as_data_lost() {
    let test = "a_recording_that_loses_frames_to_a_faster_camera_says_so_as_data_lost";
    if !support::gstreamer_or_skip(test, &["videotestsrc", "jpegenc"]) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("recorded.mcap");
    // Not live: the source makes its 45 frames as fast as it can, faster than decode takes
    // 640x480 JPEGs on most machines; online the newest wins and a recording counts the rest.
    // The edges block, as graphs/record-franka.toml's do, so no frame is lost after the camera.
    let frames = 45;
    let report = run_graph(&format!(
        "[graph]\nmode = \"online\"\n\
         [nodes.camera]\nop = \"gst-source\"\nkeep_every_frame = true\npipeline = {}\n\
         [nodes.decode]\nop = \"decode\"\ninputs.compressed = {{ from = \"camera.compressed\", policy = \"block\", capacity = 64 }}\n\
         [nodes.log]\nop = \"mcap-sink\"\npath = {}\nimage_encoding = \"camera\"\ninputs.images = {{ from = \"decode.image\", policy = \"block\", capacity = 64 }}\n",
        toml_string(&format!(
            "videotestsrc num-buffers={frames} ! video/x-raw,width=640,height=480 ! jpegenc ! appsink"
        )),
        toml_string(&out.display().to_string()),
    ));
    assert_eq!(report.outcome, Outcome::Complete, "{:?}", report.failure);
    let camera = report.nodes.iter().find(|n| n.node == "camera").unwrap();
    let lost = camera.skipped.get("superseded").map_or(0, |s| s.count);
    let recorded = logged(&out).compressed.len() as u64;
    // Every frame is either in the log or counted as lost, never filtered away quietly.
    assert_eq!(recorded + lost, frames, "{recorded} recorded, {lost} lost");
    assert!(
        !camera.filtered.contains_key("superseded"),
        "{:?}",
        camera.filtered
    );
    assert_eq!(
        report.lost_data(),
        lost > 0,
        "exit 3 exactly when frames were lost"
    );
}
