//! Whole graphs run through the runtime: backpressure offline, drops online, failures,
//! interrupts, and outputs that look complete only when the run was.

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::Duration;

use dmdflow::graph::{self, Override, validate};
use dmdflow::operator::Outcome;
use dmdflow::runtime::{RunError, RunOptions, RunReport, run};

fn fanout_graph(dir: &Path) -> String {
    format!(
        "[graph]\nmode = \"offline\"\ncapacity = 4\n\
         [nodes.src]\nop = \"test-pattern\"\ncount = 200\nwidth = 32\nheight = 24\n\
         [nodes.log]\nop = \"frame-log\"\npath = \"{}\"\ninputs.frames = \"src.image\"\n\
         [nodes.slow]\nop = \"discard\"\ndelay_secs = 0.002\ninputs.frames = \"src.image\"\n",
        dir.join("frames.jsonl").display()
    )
}

fn run_text(text: &str, overrides: &[Override]) -> RunReport {
    let g = validate("test.toml", text, Path::new("test.toml"), overrides)
        .unwrap_or_else(|r| panic!("{r}"));
    run(&g, RunOptions::default()).unwrap()
}

fn node<'a>(report: &'a RunReport, name: &str) -> &'a dmdflow::runtime::NodeMetrics {
    report.nodes.iter().find(|n| n.node == name).unwrap()
}

fn sequences(path: &Path) -> Vec<u64> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["sequence"]
                .as_u64()
                .unwrap()
        })
        .collect()
}

#[test]
fn offline_fan_out_to_a_slow_sink_loses_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let report = run_text(&fanout_graph(dir.path()), &[]);
    assert_eq!(report.outcome, Outcome::Complete);
    assert_eq!(node(&report, "slow").items_in, 200);
    assert_eq!(node(&report, "log").items_in, 200);
    assert_eq!(report.dropped_total(), 0);
    assert!(!report.lost_data());
    assert_eq!(
        sequences(&dir.path().join("frames.jsonl")),
        (0..200).collect::<Vec<_>>()
    );
    // The producer waited on the slow sink: backpressure, not loss.
    assert!(
        node(&report, "src").blocked_secs > 0.1,
        "{:?}",
        node(&report, "src")
    );
}

#[test]
fn the_same_graph_online_drops_stale_frames_and_counts_them() {
    let dir = tempfile::tempdir().unwrap();
    let report = run_text(
        &fanout_graph(dir.path()),
        &[Override::parse("graph.mode=online").unwrap()],
    );
    assert_eq!(report.outcome, Outcome::Complete);
    let slow = node(&report, "slow");
    let edge = &slow.inputs[0];
    assert_eq!(edge.policy, dmdflow::transport::EdgePolicy::DropOldest);
    assert!(
        edge.dropped > 100,
        "a 2 ms sink cannot keep up with a free-running source: {edge:?}"
    );
    // Every frame was either delivered to the queue and then taken, or dropped from it.
    assert_eq!(slow.items_in + edge.dropped, 200, "{slow:?}");
    assert!(!report.lost_data(), "online drops are the policy, not loss");
    // Whatever reached the sinks did so in order.
    let seen = sequences(&dir.path().join("frames.jsonl"));
    assert!(seen.windows(2).all(|w| w[0] < w[1]));
}

#[test]
fn drop_oldest_on_one_edge_of_an_offline_graph_is_data_loss() {
    let text = "[nodes.src]\nop = \"test-pattern\"\ncount = 100\nwidth = 8\nheight = 8\n\
                [nodes.slow]\nop = \"discard\"\ndelay_secs = 0.002\n\
                inputs.frames = { from = \"src.image\", policy = \"drop-oldest\", capacity = 2 }\n";
    let report = run_text(text, &[]);
    assert!(report.dropped_total() > 0);
    assert!(report.lost_data());
}

fn write_jpeg(path: &Path, shade: u8) {
    let img = image::RgbImage::from_fn(40, 30, |x, y| {
        image::Rgb([shade, (x * 6) as u8, (y * 8) as u8])
    });
    img.save_with_format(path, image::ImageFormat::Jpeg)
        .unwrap();
}

fn image_folder(corrupt_at: Option<usize>) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("images");
    std::fs::create_dir(&frames).unwrap();
    for i in 0..6 {
        let path = frames.join(format!("{i:05}.jpg"));
        if Some(i) == corrupt_at {
            std::fs::write(&path, b"\xff\xd8 this is not a jpeg").unwrap();
        } else {
            write_jpeg(&path, (i * 40) as u8);
        }
    }
    dir
}

fn decode_graph(dir: &Path, on_error: &str) -> String {
    format!(
        "[nodes.files]\nop = \"image-files\"\ndir = \"{}\"\n\
         [nodes.dec]\nop = \"decode\"\nresize = [16, 16]\non_error = \"{on_error}\"\ninputs.compressed = \"files.images\"\n\
         [nodes.log]\nop = \"frame-log\"\npath = \"{}\"\ninputs.frames = \"dec.image\"\n",
        dir.join("images").display(),
        dir.join("out/frames.jsonl").display()
    )
}

#[test]
fn a_failing_node_stops_the_run_with_its_name_and_leaves_no_output() {
    let dir = image_folder(Some(3));
    let report = run_text(&decode_graph(dir.path(), "fail"), &[]);
    assert_eq!(report.outcome, Outcome::Failed);
    let failure = report.failure.as_ref().unwrap();
    assert_eq!(failure.node, "dec");
    assert!(failure.message.contains("00003.jpg"), "{}", failure.message);
    assert!(failure.message.contains("frame 3"), "{}", failure.message);
    let out = dir.path().join("out");
    assert!(!out.join("frames.jsonl").exists());
    assert!(!out.join("frames.jsonl.partial").exists());
    assert!(report.written.is_empty());
}

#[test]
fn a_node_that_cannot_start_stops_the_run_by_name_and_what_started_before_it_leaves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let kept = dir.path().join("frames.jsonl");
    std::fs::write(&kept, "an earlier run's line\n").unwrap();
    // A file where `late`'s folder would be: its output cannot be created.
    std::fs::write(dir.path().join("blocker"), "").unwrap();
    let text = format!(
        "[nodes.src]\nop = \"test-pattern\"\ncount = 5\nwidth = 8\nheight = 8\n\
         [nodes.early]\nop = \"frame-log\"\npath = \"{}\"\ninputs.frames = \"src.image\"\n\
         [nodes.late]\nop = \"frame-log\"\npath = \"{}\"\ninputs.frames = \"src.image\"\n",
        kept.display(),
        dir.path().join("blocker/frames.jsonl").display()
    );
    let g = validate("t.toml", &text, Path::new("t.toml"), &[]).unwrap_or_else(|r| panic!("{r}"));
    let position = |name: &str| g.nodes.iter().position(|n| n.name == name);
    assert!(position("early") < position("late"), "`early` starts first");
    let error = match run(&g, RunOptions::default()) {
        Err(error) => error,
        Ok(report) => panic!("the run went ahead: {:?}", report.outcome),
    };
    assert!(
        matches!(&error, RunError::Start { node, .. } if node == "late"),
        "{error}"
    );
    let message = error.to_string();
    assert!(
        message.starts_with("node `late` (frame-log): cannot start: "),
        "{message}"
    );
    // `early` had started (its `.partial` open); dropped unrun, it leaves the earlier file be.
    assert_eq!(
        std::fs::read_to_string(&kept).unwrap(),
        "an earlier run's line\n"
    );
    assert!(!dir.path().join("frames.jsonl.partial").exists());
}

#[test]
fn skipping_bad_frames_is_counted_and_reported_as_loss() {
    let dir = image_folder(Some(2));
    let report = run_text(&decode_graph(dir.path(), "skip"), &[]);
    assert_eq!(report.outcome, Outcome::Complete);
    assert_eq!(report.skipped_total(), 1);
    assert!(report.lost_data());
    let skipped = &node(&report, "dec").skipped["undecodable"];
    assert!(skipped.first.contains("frame 2"), "{}", skipped.first);
    assert_eq!(
        sequences(&dir.path().join("out/frames.jsonl")),
        vec![0, 1, 3, 4, 5]
    );
}

#[test]
fn an_interrupted_run_flushes_and_keeps_its_output_as_partial() {
    let dir = tempfile::tempdir().unwrap();
    let text = format!(
        "[nodes.src]\nop = \"test-pattern\"\ncount = 100000\nrate_hz = 200.0\nwidth = 8\nheight = 8\n\
         [nodes.log]\nop = \"frame-log\"\npath = \"{}\"\ninputs.frames = \"src.image\"\n",
        dir.path().join("frames.jsonl").display()
    );
    let g = validate("t.toml", &text, Path::new("t.toml"), &[]).unwrap();
    let options = RunOptions::default();
    let interrupt = options.interrupt.clone();
    let stopper = std::thread::Builder::new()
        .name("stopper".into())
        .spawn(move || {
            std::thread::sleep(Duration::from_millis(300));
            interrupt.store(true, Ordering::SeqCst);
        })
        .expect("spawn the stopper thread");
    let report = run(&g, options).unwrap();
    stopper.join().unwrap();
    assert_eq!(report.outcome, Outcome::Interrupted);
    let partial: PathBuf = dir.path().join("frames.jsonl.partial");
    assert!(!dir.path().join("frames.jsonl").exists());
    let written = sequences(&partial);
    assert_eq!(report.written[0].items, written.len() as u64);
    assert!(!report.written[0].complete);
    let emitted = node(&report, "src").items_out;
    assert_eq!(
        written.len() as u64,
        emitted,
        "everything emitted before the stop was flushed"
    );
    assert!(emitted > 10 && emitted < 100000);
}

#[test]
fn shipped_fanout_graph_runs_in_both_modes() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("graphs/fanout.toml");
    let out = tempfile::tempdir().unwrap();
    let log = Override::parse(&format!(
        "log.path={}",
        out.path().join("f.jsonl").display()
    ))
    .unwrap();
    for mode in ["offline", "online"] {
        let mode_override = Override::parse(&format!("graph.mode={mode}")).unwrap();
        let g = graph::load(&path, &[log.clone(), mode_override]).unwrap_or_else(|r| panic!("{r}"));
        let report = run(&g, RunOptions::default()).unwrap();
        assert_eq!(report.outcome, Outcome::Complete, "{mode}");
        if mode == "offline" {
            assert_eq!(report.dropped_total(), 0);
        }
    }
}
