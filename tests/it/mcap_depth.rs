//! Depth as real logs carry it, through whole graphs: RGB-D logs written by the official
//! writers (`tests/python/write_rgbd_logs.py`: ROS 2 `sensor_msgs/msg/Image` 16UC1 little-
//! and big-endian with padded rows, 32FC1 with NaN and infinity, a 16-bit PNG in a
//! `CompressedImage`, plain and behind compressedDepth's header; `foxglove.RawImage` and
//! `foxglove.CompressedImage` in protobuf, `foxglove.RawImage` 32FC1 in JSON), read by
//! mcap-source, joined by pose-join and checked value by value; decode's crop and resize
//! carrying depth by nearest neighbour; a depth camera of its own size registered to the
//! colour camera, and refused without its calibration; `synthesizer = "depth"` end to end, and
//! refused by `check` where no depth reaches it.

use crate::support;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use dmdflow::graph;
use dmdflow::operator::Outcome;
use dmdflow::runtime::{RunOptions, RunReport, run};

const W: usize = 8;
const H: usize = 6;
const ROS_COLOUR: &str = "/camera/camera/color/image_raw";
const ROS_INFO: &str = "/camera/camera/color/camera_info";
const ROS_DEPTH: &str = "/camera/camera/aligned_depth_to_color/image_raw";
const ROS_DEPTH_INFO: &str = "/camera/camera/depth/camera_info";

/// The logs, written once per test run; None (after a loud skip) without the writers.
fn logs() -> Option<&'static Path> {
    static DIR: OnceLock<Option<tempfile::TempDir>> = OnceLock::new();
    DIR.get_or_init(|| {
        let python = support::python_with(
            "mcap_depth",
            &["mcap_ros2.writer", "mcap_protobuf.writer", "numpy", "PIL"],
            "run .venv/bin/pip install -r tests/requirements.txt",
        )?;
        let dir = tempfile::tempdir().unwrap();
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/write_rgbd_logs.py");
        let out = std::process::Command::new(python)
            .arg(&script)
            .arg(dir.path())
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", support::output_text(&out));
        Some(dir)
    })
    .as_ref()
    .map(|d| d.path())
}

/// The script's pattern in millimetres: a ramp left of a step edge, 0 (no reading) at (0, 0).
fn mm(width: usize, i: usize, j: usize) -> u16 {
    if (i, j) == (0, 0) {
        return 0;
    }
    if i < width / 2 {
        (300 + 10 * i + 100 * j) as u16
    } else {
        (2000 + j) as u16
    }
}

/// What 16-bit depth becomes at 0.001 m per unit: millimetres times 0.001 in f64, rounded
/// once to f32.
fn metres_16(i: usize, j: usize) -> f32 {
    (f64::from(mm(W, i, j)) * 0.001) as f32
}

/// The script's 32FC1 depth: millimetres over 1000 in f32.
fn metres_32(i: usize, j: usize) -> f32 {
    f32::from(mm(W, i, j)) / 1000.0f32
}

struct Case<'a> {
    /// Names its graph and output, unique across the tests (they share the logs' folder).
    name: String,
    log: &'a str,
    source: String,
    decode: &'a str,
    join: String,
}

/// ROS 2 logs: colour, its CameraInfo and poses on their topics, depth on `depth_topic`.
fn ros(
    name: &str,
    log: &str,
    extra_source: &str,
    decode: &'static str,
    extra_join: &str,
) -> Case<'static> {
    Case {
        name: name.to_owned(),
        log: Box::leak(log.to_owned().into_boxed_str()),
        source: format!(
            "topics = [\"{ROS_COLOUR}\", \"{ROS_INFO}\", \"/camera/pose\"]\ndepth_topic = \"{ROS_DEPTH}\"\n{extra_source}"
        ),
        decode,
        join: format!(
            "inputs.poses = \"log.poses\"\ninputs.calibration = \"log.calibration\"\n{extra_join}"
        ),
    }
}

/// Foxglove logs: colour and depth topics; poses from the TUM file, intrinsics a parameter.
fn foxglove(name: &str, log: &'static str, colour: &str, depth: &str) -> Case<'static> {
    Case {
        name: name.to_owned(),
        log,
        source: format!("topics = [\"{colour}\"]\ndepth_topic = \"{depth}\"\n"),
        decode: "",
        join: "trajectory = \"poses.tum\"\nintrinsics = { fx = 10.0, fy = 10.0, cx = 3.5, cy = 2.5 }\n"
            .to_owned(),
    }
}

fn write_graph(dir: &Path, case: &Case) -> PathBuf {
    let g = dir.join(format!("{}.toml", case.name));
    let text = format!(
        "[nodes.log]\nop = \"mcap-source\"\npaths = [\"{}\"]\n{}\n\
         [nodes.dec]\nop = \"decode\"\ninputs.raw = \"log.raw\"\n{}\n\
         [nodes.join]\nop = \"pose-join\"\ninputs.images = \"dec.image\"\ninputs.depth = \"log.depth\"\n{}\n\
         [nodes.frames]\nop = \"frame-log\"\npath = \"{}.jsonl\"\ndepth_values = true\ninputs.frames = \"join.posed\"\n",
        dir.join(case.log).display(),
        case.source,
        case.decode,
        case.join,
        case.name,
    );
    std::fs::write(&g, text).unwrap();
    g
}

/// Runs a case's graph: the report and the posed images' lines.
fn run_case(dir: &Path, case: &Case) -> (RunReport, Vec<serde_json::Value>) {
    let g = graph::load(&write_graph(dir, case), &[]).unwrap_or_else(|r| panic!("{r}"));
    let report = run(&g, RunOptions::default()).unwrap();
    let path = dir.join(format!("{}.jsonl", case.name));
    let lines = std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    (report, lines)
}

fn depth_values(line: &serde_json::Value) -> Vec<f32> {
    line["depth"]["metres"]
        .as_array()
        .unwrap_or_else(|| panic!("no depth values: {line}"))
        .iter()
        .map(|v| v.as_f64().unwrap() as f32)
        .collect()
}

fn expected(f: impl Fn(usize, usize) -> f32, width: usize, height: usize) -> Vec<f32> {
    (0..height)
        .flat_map(|j| (0..width).map(move |i| (i, j)))
        .map(|(i, j)| f(i, j))
        .collect()
}

#[test]
fn mcap_depth_of_every_encoding_arrives_in_metres_value_for_value() {
    let Some(dir) = logs() else { return };
    // The script's 32FC1 has NaN at (0, 0) and infinity at column 1 of row 0.
    let nan_and_inf = |i: usize, j: usize| {
        if (i, j) == (1, 0) {
            0.0
        } else {
            metres_32(i, j)
        }
    };
    let cases: Vec<(Case, Vec<f32>)> = vec![
        (
            ros("16uc1", "ros2_16uc1.mcap", "", "", ""),
            expected(metres_16, W, H),
        ),
        (
            ros("16uc1-be", "ros2_16uc1_be.mcap", "", "", ""),
            expected(metres_16, W, H),
        ),
        (
            ros("32fc1", "ros2_32fc1.mcap", "", "", ""),
            expected(nan_and_inf, W, H),
        ),
        (
            ros("png16", "ros2_png16.mcap", "", "", ""),
            expected(metres_16, W, H),
        ),
        (
            ros("compressed-depth", "ros2_compressed_depth.mcap", "", "", ""),
            expected(metres_16, W, H),
        ),
        (
            foxglove(
                "fox-raw",
                "foxglove_proto.mcap",
                "/cam/color",
                "/cam/depth_raw",
            ),
            expected(metres_16, W, H),
        ),
        (
            foxglove(
                "fox-png",
                "foxglove_proto.mcap",
                "/cam/color",
                "/cam/depth_png",
            ),
            expected(metres_16, W, H),
        ),
        (
            foxglove("fox-json", "foxglove_json.mcap", "/cam/color", "/cam/depth"),
            expected(metres_32, W, H),
        ),
    ];
    for (case, want) in cases {
        let name = case.name.clone();
        let (report, lines) = run_case(dir, &case);
        assert!(report.failure.is_none(), "{name}: {:?}", report.failure);
        assert_eq!(report.outcome, Outcome::Complete, "{name}");
        // Frames 0 and 1 have depth 3 ms after them; frame 2 has none: a counted skip.
        assert_eq!(lines.len(), 2, "{name}");
        let join = report.nodes.iter().find(|n| n.node == "join").unwrap();
        let skipped = &join.skipped["no-depth"];
        assert_eq!(skipped.count, 1, "{name}");
        assert!(
            skipped.first.contains("frame 2") && skipped.first.contains("no depth within 20 ms"),
            "{name}: {}",
            skipped.first
        );
        for line in &lines {
            assert_eq!(line["depth"]["width"], 8, "{name}");
            assert_eq!(line["depth"]["height"], 6, "{name}");
            let got = depth_values(line);
            assert_eq!(got, want, "{name}");
            let stamp = line["stamp_nanos"].as_u64().unwrap();
            assert_eq!(
                line["depth"]["stamp_nanos"].as_u64(),
                Some(stamp + 3_000_000)
            );
        }
    }
}

#[test]
fn mcap_depth_follows_decodes_crop_and_resize_by_the_nearest_reading() {
    let Some(dir) = logs() else { return };
    // The centre 4x4 of 8x6 starts at (2, 1); doubled to 8x8, output pixel (i, j) lies over
    // recorded pixel (2 + i / 2, 1 + j / 2).
    let case = ros(
        "crop-resize",
        "ros2_16uc1.mcap",
        "",
        "crop = [4, 4]\nresize = [8, 8]\n",
        "",
    );
    let (report, lines) = run_case(dir, &case);
    assert!(report.failure.is_none(), "{:?}", report.failure);
    let want = expected(|i, j| metres_16(2 + i / 2, 1 + j / 2), 8, 8);
    for line in &lines {
        assert_eq!(
            (line["width"].as_u64(), line["height"].as_u64()),
            (Some(8), Some(8))
        );
        assert_eq!(depth_values(line), want);
        // Every value is one the sensor measured: none between the two sides of the edge.
        let map = &line["depth"]["from_recorded"];
        assert_eq!(
            (map["offset_x"].as_f64(), map["scale_x"].as_f64()),
            (Some(2.0), Some(2.0))
        );
        // The posed image's intrinsics and the depth's pixel map are the same map.
        assert_eq!(line["intrinsics"]["width"], 8);
    }
}

#[test]
fn mcap_depth_of_its_own_size_is_registered_with_its_calibration_and_refused_without() {
    let Some(dir) = logs() else { return };
    let registered = ros(
        "registered",
        "ros2_registered.mcap",
        &format!("depth_calibration_topic = \"{ROS_DEPTH_INFO}\"\n"),
        "",
        "inputs.depth_calibration = \"log.depth_calibration\"\n",
    );
    let (report, lines) = run_case(dir, &registered);
    assert!(report.failure.is_none(), "{:?}", report.failure);
    assert_eq!(lines.len(), 2);
    // The 4x3 camera at half the focal length puts depth pixel (i, j)'s centre on colour
    // pixel (2i + 1, 2j + 1); no reading reaches the others.
    let want = expected(
        |u, v| {
            if u % 2 == 1 && v % 2 == 1 {
                (f64::from(mm(4, u / 2, v / 2)) * 0.001) as f32
            } else {
                0.0
            }
        },
        W,
        H,
    );
    for line in &lines {
        assert_eq!(depth_values(line), want);
    }
    // Without the depth camera's calibration the 4x3 depth cannot go with 8x6 colour.
    let unregistered = ros("unregistered", "ros2_registered.mcap", "", "", "");
    let (report, lines) = run_case(dir, &unregistered);
    let failure = report.failure.expect("refused");
    assert!(lines.is_empty());
    for needed in [
        "node `join`",
        "ros2_registered.mcap frame 0",
        ROS_DEPTH,
        "the depth image is 4x3 and the colour camera 8x6",
        "depth_calibration_topic",
    ] {
        assert!(
            failure.message.contains(needed),
            "{needed}: {}",
            failure.message
        );
    }
}

/// An augmentation graph over the 16UC1 log, synthesizing with `synthesizer`.
fn augment_graph(dir: &Path, name: &str, with_depth: bool) -> PathBuf {
    let depth_source = if with_depth {
        format!("depth_topic = \"{ROS_DEPTH}\"\n")
    } else {
        String::new()
    };
    let depth_join = if with_depth {
        "inputs.depth = \"log.depth\"\n"
    } else {
        ""
    };
    let text = format!(
        "[nodes.log]\nop = \"mcap-source\"\npaths = [\"{}\"]\n\
         topics = [\"{ROS_COLOUR}\", \"{ROS_INFO}\", \"/camera/pose\"]\n{depth_source}\
         [nodes.dec]\nop = \"decode\"\ninputs.raw = \"log.raw\"\n\
         [nodes.join]\nop = \"pose-join\"\ninputs.images = \"dec.image\"\ninputs.poses = \"log.poses\"\n\
         inputs.calibration = \"log.calibration\"\n{depth_join}\
         [nodes.perturb]\nop = \"perturb-sample\"\nscale = \"metric\"\nsamples = 2\ninputs.posed = \"join.posed\"\n\
         [nodes.synth]\nop = \"synthesize\"\nsynthesizer = \"depth\"\ninputs.views = \"perturb.views\"\n\
         [nodes.frames]\nop = \"frame-log\"\npath = \"{name}.jsonl\"\ninputs.frames = \"synth.images\"\n",
        dir.join("ros2_16uc1.mcap").display(),
    );
    let g = dir.join(format!("{name}.toml"));
    std::fs::write(&g, text).unwrap();
    g
}

#[test]
fn mcap_depth_synthesizer_reprojects_rgbd_views_and_check_refuses_it_without_depth() {
    let Some(dir) = logs() else { return };
    let g = graph::load(&augment_graph(dir, "synth-depth", true), &[])
        .unwrap_or_else(|r| panic!("{r}"));
    let report = run(&g, RunOptions::default()).unwrap();
    assert!(report.failure.is_none(), "{:?}", report.failure);
    let text = std::fs::read_to_string(dir.join("synth-depth.jsonl")).unwrap();
    let views: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    // Two frames with depth, each its real view; frame 0 (every_n = 2) two perturbed ones.
    assert_eq!(views.len(), 4, "{text}");
    assert!(views.iter().all(|v| v["kind"] == "synthesized-view"));
    let again = run(&g, RunOptions::default()).unwrap();
    assert!(again.failure.is_none());
    assert_eq!(
        std::fs::read_to_string(dir.join("synth-depth.jsonl")).unwrap(),
        text,
        "the same views every run"
    );

    let e = graph::load(&augment_graph(dir, "synth-no-depth", false), &[])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("node `synth`: synthesizer = \"depth\" needs depth on its views, and no depth stream reaches it"),
        "{e}"
    );
}

#[test]
fn mcap_depth_example_graph_runs_on_the_committed_fixture_which_its_script_makes() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let fixture = repo.join("fixtures/rgbd/realsense_box.mcap");
    let out = tempfile::tempdir().unwrap();
    let g = graph::load(
        &repo.join("graphs/augment-depth.toml"),
        &[graph::Override::parse(&format!(
            "shards.path={}",
            out.path().join("shards").display()
        ))
        .unwrap()],
    )
    .unwrap_or_else(|r| panic!("{r}"));
    let report = run(&g, RunOptions::default()).unwrap();
    assert!(report.failure.is_none(), "{:?}", report.failure);
    assert_eq!(report.outcome, Outcome::Complete);
    let join = report.nodes.iter().find(|n| n.node == "join").unwrap();
    assert!(join.skipped.is_empty(), "{:?}", join.skipped);
    let synth = report.nodes.iter().find(|n| n.node == "synth").unwrap();
    assert_eq!(synth.items_in, synth.items_out);
    assert!(
        synth.items_out > 12,
        "real and perturbed views: {}",
        synth.items_out
    );
    // The committed file is what the script makes (skipped loudly without its writer).
    let Some(python) = support::python_with(
        "mcap_depth_example_fixture",
        &["mcap_ros2.writer", "numpy"],
        "run .venv/bin/pip install -r tests/requirements.txt",
    ) else {
        return;
    };
    let again = out.path().join("again.mcap");
    let made = std::process::Command::new(python)
        .arg(repo.join("tests/python/write_rgbd_logs.py"))
        .arg("--fixture")
        .arg(&again)
        .output()
        .unwrap();
    assert!(made.status.success(), "{}", support::output_text(&made));
    assert!(
        std::fs::read(&again).unwrap() == std::fs::read(&fixture).unwrap(),
        "fixtures/rgbd/realsense_box.mcap is not what tests/python/write_rgbd_logs.py --fixture makes"
    );
}
