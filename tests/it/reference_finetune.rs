//! From dmdflow's logs to the reference's fine-tuning and back into the diffuse graph:
//! `tools/mcap_to_reference.py` writes the reference's training layout from MCAP logs, which
//! `dmdflow import reference` reads back with the same poses, images and gripper states; its
//! interpolated poses are `pose-join`'s; and, with the reference checkout (`DMD_REFERENCE`),
//! the reference's own `SlamDataset` and `loss_fn` fine-tune the reduced network on the
//! exported fixture for a few CPU steps (`tools/finetune_reference.py`), the loss falls on a
//! fixed batch, `tools/export_reference.py` exports the checkpoint, and the shipped
//! `graphs/augment-diffuse.toml` writes views and samples with it.
//!
//! The layout tests need only the test venv (tests/requirements.txt); the fine-tuning test also
//! PyTorch (tests/requirements-torch.txt). Without `DMD_REFERENCE` it says so loudly and does
//! nothing, except under CI, where it fails.

use crate::support;
use support::dmdflow;

use std::collections::BTreeMap;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Instant;

use dmdflow::codecs::Message;
use dmdflow::geometry::isometry_from_xyz_quat_xyzw;
use dmdflow::mcapio::{LogReader, ReadOptions};
use dmdflow::ops::pose_join::{GripperStates, load_gripper_states};
use nalgebra::Isometry3;
use serde_json::Value;

/// The fixture: 147 frames at 10 Hz, 320x240, fx = fy = 260, principal point in the centre:
/// (159.5, 119.5) as its calibration and OpenCV write it, pixel centres at integers.
const FIXTURE_FRAMES: usize = 147;
const FIXTURE_INTRINSICS: &str = "260,260,159.5,119.5";
/// Poses must come back within this (the bound); measured about 1e-15.
const POSE_TOLERANCE: f64 = 1e-6;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn fixture() -> PathBuf {
    root().join("fixtures/push_demo.mcap")
}

/// Runs a Python tool of `tools/` with the test venv; returns its output and wall time.
fn python_tool(name: &str, args: &[String], reference: Option<&Path>) -> (Output, f64) {
    let mut command = Command::new(support::python());
    command.arg(root().join("tools").join(name)).args(args);
    if let Some(reference) = reference {
        command.env("DMD_REFERENCE", reference);
    }
    let started = Instant::now();
    let out = command
        .output()
        .unwrap_or_else(|e| panic!("run tools/{name}: {e}"));
    (out, started.elapsed().as_secs_f64())
}

/// `tools/mcap_to_reference.py LOGS --out OUT EXTRA...`, which must succeed.
fn export_layout(logs: &[&Path], out: &Path, extra: &[&str]) -> f64 {
    let mut args: Vec<String> = logs.iter().map(|p| p.display().to_string()).collect();
    args.push("--out".to_owned());
    args.push(out.display().to_string());
    args.extend(extra.iter().map(|s| (*s).to_owned()));
    let (run, secs) = python_tool("mcap_to_reference.py", &args, None);
    assert!(
        run.status.success(),
        "tools/mcap_to_reference.py {} failed (is tests/requirements.txt installed in .venv?):\n{}",
        args.join(" "),
        support::output_text(&run)
    );
    secs
}

/// One frame of a log: the image's stamp and bytes and its pose (a pose at the same stamp).
struct LogFrame {
    stamp: u64,
    jpeg: Vec<u8>,
    pose: Isometry3<f64>,
}

fn log_frames(log: &Path) -> Vec<LogFrame> {
    // `/gripper` has no codec (pose-join reads it raw): name the camera topics.
    let options = ReadOptions {
        topics: ["/camera/image", "/camera/pose"].map(String::from).to_vec(),
        ..ReadOptions::default()
    };
    let reader = LogReader::open(log, &options).unwrap_or_else(|e| panic!("{e}"));
    let mut images = Vec::new();
    let mut poses = BTreeMap::new();
    for m in reader {
        match m.unwrap().message.unwrap() {
            Message::CompressedImage(i) => images.push((i.stamp_nanos, i.data)),
            Message::Pose(p) => {
                let pose = isometry_from_xyz_quat_xyzw(p.translation, p.rotation_xyzw).unwrap();
                poses.insert(p.stamp_nanos, pose);
            }
            _ => {}
        }
    }
    images
        .into_iter()
        .map(|(stamp, jpeg)| LogFrame {
            stamp,
            jpeg,
            pose: *poses
                .get(&stamp)
                .unwrap_or_else(|| panic!("{}: no pose at {stamp} ns", log.display())),
        })
        .collect()
}

fn read_json(path: &Path) -> Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// `raw_labels.json`: image name to its 4x4 matrix, rows.
fn raw_labels(dir: &Path) -> BTreeMap<String, Vec<Vec<f64>>> {
    let v = read_json(&dir.join("raw_labels.json"));
    v.as_object()
        .expect("raw_labels.json is an object")
        .iter()
        .map(|(name, m)| (name.clone(), rows(m)))
        .collect()
}

fn rows(m: &Value) -> Vec<Vec<f64>> {
    let rows: Vec<Vec<f64>> = m
        .as_array()
        .expect("a matrix is a list of rows")
        .iter()
        .map(|r| {
            r.as_array()
                .expect("a row is a list")
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect()
        })
        .collect();
    assert!(
        rows.len() == 4 && rows.iter().all(|r| r.len() == 4),
        "not 4x4: {m}"
    );
    rows
}

/// Largest difference between a pose and a matrix given row by row.
fn pose_difference(pose: &Isometry3<f64>, m: &[Vec<f64>]) -> f64 {
    let h = pose.to_homogeneous();
    let mut worst = 0.0f64;
    for (r, row) in m.iter().enumerate() {
        for (c, v) in row.iter().enumerate() {
            worst = worst.max((h[(r, c)] - v).abs());
        }
    }
    worst
}

fn matrix_difference(a: &[Vec<f64>], b: &[Vec<f64>]) -> f64 {
    a.iter()
        .flatten()
        .zip(b.iter().flatten())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// The gripper states the test gives the fixture's frames: open, closing, closed, opening.
fn gripper_state(k: usize) -> i8 {
    match k {
        0..60 => 0,
        60..65 => -1,
        65..120 => 1,
        _ => -2,
    }
}

fn write_gripper_states(dir: &Path, n: usize) {
    let states: BTreeMap<String, i8> = (0..n)
        .map(|k| (format!("{k:05}.jpg"), gripper_state(k)))
        .collect();
    std::fs::write(
        dir.join("gripper_state.json"),
        serde_json::to_string(&states).unwrap(),
    )
    .unwrap();
}

fn read_gripper_json(dir: &Path) -> BTreeMap<String, i64> {
    read_json(&dir.join("gripper_state.json"))
        .as_object()
        .expect("gripper_state.json is an object")
        .iter()
        .map(|(k, v)| (k.clone(), v.as_i64().unwrap()))
        .collect()
}

fn image_names(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir.join("images"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

/// `dmdflow import reference DIR --out OUT` with the fixture's intrinsics; must succeed.
fn import_reference(dir: &Path, out: &Path) {
    let run = dmdflow()
        .args(["import", "reference"])
        .arg(dir)
        .arg("--out")
        .arg(out)
        .args(["--intrinsics", FIXTURE_INTRINSICS])
        // The fixture's rate: a raw_labels.json-only layout is stamped at it.
        .args(["--rate-hz", "10"])
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(0), "{}", support::output_text(&run));
}

/// The fixture exported (A), given gripper states, imported back with `dmdflow import
/// reference` (log B), exported again (C).
struct RoundTrip {
    frames: Vec<LogFrame>,
    layout_a: PathBuf,
    log_b: PathBuf,
    layout_c: PathBuf,
}

fn round_trip(dir: &Path) -> RoundTrip {
    let fixture_log = fixture();
    let frames = log_frames(&fixture_log);
    assert_eq!(frames.len(), FIXTURE_FRAMES);
    export_layout(&[fixture_log.as_path()], &dir.join("a"), &[]);
    let layout_a = dir.join("a/push_demo");
    write_gripper_states(&layout_a, frames.len());
    import_reference(&layout_a, &dir.join("b"));
    let log_b = dir.join("b/push_demo.mcap");
    export_layout(&[log_b.as_path()], &dir.join("c"), &[]);
    RoundTrip {
        frames,
        layout_a,
        log_b,
        layout_c: dir.join("c/push_demo"),
    }
}

#[test]
#[allow(clippy::too_many_lines)] // One round trip: A checked, B checked, C checked.
fn a_log_exported_to_the_reference_layout_imports_back_with_its_poses_images_and_gripper() {
    let tmp = tempfile::tempdir().unwrap();
    let rt = round_trip(tmp.path());
    let n = rt.frames.len();

    // A: the fixture's images byte for byte, named by frame, and its poses.
    let names: Vec<String> = (0..n).map(|k| format!("{k:05}.jpg")).collect();
    assert_eq!(image_names(&rt.layout_a), names);
    let labels_a = raw_labels(&rt.layout_a);
    assert_eq!(labels_a.keys().cloned().collect::<Vec<_>>(), names);
    for (k, f) in rt.frames.iter().enumerate() {
        let bytes = std::fs::read(rt.layout_a.join("images").join(&names[k])).unwrap();
        assert!(bytes == f.jpeg, "frame {k}: JPEG bytes differ");
        let d = pose_difference(&f.pose, &labels_a[&names[k]]);
        assert!(d < POSE_TOLERANCE, "frame {k}: raw_labels.json off by {d}");
    }
    let record = read_json(&rt.layout_a.join("layout.json"));
    assert_eq!(record["poses"]["exact"], n);
    assert_eq!(record["images"]["as_recorded"], n);
    assert_eq!(record["focal_length"], 260.0);
    // The log's calibration as it is: OpenCV's pixel centres, as the layout's users read it.
    assert_eq!(
        (&record["intrinsics"]["cx"], &record["intrinsics"]["cy"]),
        (&Value::from(159.5), &Value::from(119.5))
    );
    assert_eq!(
        record["gripper_states"], false,
        "the fixture has no /gripper"
    );

    // B: what `dmdflow import reference` reads from A (its camera_trajectory.csv): the same
    // poses, stamps, images and the gripper states A was given.
    let back = log_frames(&rt.log_b);
    assert_eq!(back.len(), n);
    for (k, (a, b)) in rt.frames.iter().zip(&back).enumerate() {
        assert_eq!(a.stamp, b.stamp, "frame {k}: stamp");
        assert!(a.jpeg == b.jpeg, "frame {k}: JPEG bytes differ");
        let dt = (a.pose.translation.vector - b.pose.translation.vector).norm();
        let dr = (a.pose.rotation.inverse() * b.pose.rotation).angle();
        assert!(
            dt < POSE_TOLERANCE && dr < POSE_TOLERANCE,
            "frame {k}: pose off by {dt} m, {dr} rad"
        );
    }
    let GripperStates::ByStamp(states) = load_gripper_states(&rt.log_b).unwrap() else {
        panic!("an MCAP gives states by stamp")
    };
    for (k, f) in rt.frames.iter().enumerate() {
        let want = f64::from(gripper_state(k));
        assert_eq!(states.get(&f.stamp), Some(&want), "frame {k}");
    }

    // C: B exported again is A again, gripper states included.
    assert_eq!(image_names(&rt.layout_c), names);
    let labels_c = raw_labels(&rt.layout_c);
    assert_eq!(
        labels_c.keys().collect::<Vec<_>>(),
        labels_a.keys().collect::<Vec<_>>()
    );
    for name in &names {
        let d = matrix_difference(&labels_a[name], &labels_c[name]);
        assert!(d < POSE_TOLERANCE, "{name}: raw_labels.json off by {d}");
        let (a, c) = (
            std::fs::read(rt.layout_a.join("images").join(name)).unwrap(),
            std::fs::read(rt.layout_c.join("images").join(name)).unwrap(),
        );
        assert!(a == c, "{name}: JPEG bytes differ");
    }
    let want: BTreeMap<String, i64> = (0..n)
        .map(|k| (names[k].clone(), i64::from(gripper_state(k))))
        .collect();
    assert_eq!(read_gripper_json(&rt.layout_c), want);
    let record = read_json(&rt.layout_c.join("layout.json"));
    assert_eq!(record["topics"]["gripper"], "/gripper");
}

/// raw_labels.json's matrices read back as poses: written from the log's quaternions and
/// turned back into quaternions, float rounding only (measured below 1e-15).
const RAW_LABELS_TOLERANCE: f64 = 1e-9;

#[test]
fn a_layout_imported_from_its_raw_labels_alone_has_the_logs_poses_and_gripper_states() {
    let tmp = tempfile::tempdir().unwrap();
    let fixture_log = fixture();
    let frames = log_frames(&fixture_log);
    export_layout(&[fixture_log.as_path()], &tmp.path().join("a"), &[]);
    let layout = tmp.path().join("a/push_demo");
    write_gripper_states(&layout, frames.len());
    // The reference's own layout has no csv: the poses come from raw_labels.json alone, the
    // stamps from --rate-hz (10 Hz, the fixture's rate).
    std::fs::remove_file(layout.join("camera_trajectory.csv")).unwrap();
    import_reference(&layout, &tmp.path().join("b"));
    let log = tmp.path().join("b/push_demo.mcap");
    let back = log_frames(&log);
    assert_eq!(back.len(), frames.len());
    let (mut worst_t, mut worst_r) = (0.0f64, 0.0f64);
    for (k, (a, b)) in frames.iter().zip(&back).enumerate() {
        assert_eq!(b.stamp, k as u64 * 100_000_000, "frame {k}: stamp");
        assert!(a.jpeg == b.jpeg, "frame {k}: JPEG bytes differ");
        worst_t = worst_t.max((a.pose.translation.vector - b.pose.translation.vector).norm());
        worst_r = worst_r.max((a.pose.rotation.inverse() * b.pose.rotation).angle());
    }
    assert!(
        worst_t < RAW_LABELS_TOLERANCE && worst_r < RAW_LABELS_TOLERANCE,
        "poses off by up to {worst_t} m, {worst_r} rad"
    );
    let GripperStates::ByStamp(states) = load_gripper_states(&log).unwrap() else {
        panic!("an MCAP gives states by stamp")
    };
    for (k, b) in back.iter().enumerate() {
        let want = f64::from(gripper_state(k));
        assert_eq!(states.get(&b.stamp), Some(&want), "frame {k}");
    }
    let _ = writeln!(
        std::io::stderr(),
        "raw_labels.json round trip: poses off by at most {worst_t:e} m, {worst_r:e} rad"
    );
}

/// Seconds with exactly the digits of `nanos`, as a TUM trajectory writes them.
fn seconds(nanos: u64) -> String {
    format!("{}.{:09}", nanos / 1_000_000_000, nanos % 1_000_000_000)
}

/// An image folder (frame numbers, stamped at 10 Hz by the importer) and a TUM trajectory
/// with the fixture's poses 30 ms after each image, less the poses in `skip`, imported as one
/// log: every image's pose must be interpolated.
fn tum_log(dir: &Path, frames: &[LogFrame], name: &str, skip: &[usize]) -> (PathBuf, Output) {
    let images = dir.join(format!("{name}-images"));
    std::fs::create_dir_all(&images).unwrap();
    let mut trajectory = String::new();
    for (k, f) in frames.iter().enumerate() {
        std::fs::write(images.join(format!("{k:05}.jpg")), &f.jpeg).unwrap();
        if skip.contains(&k) {
            continue;
        }
        let t = f.pose.translation.vector;
        let q = f.pose.rotation.coords;
        trajectory.push_str(&format!(
            "{} {} {} {} {} {} {} {}\n",
            seconds(f.stamp + 30_000_000),
            t.x,
            t.y,
            t.z,
            q.x,
            q.y,
            q.z,
            q.w
        ));
    }
    let trajectory_path = dir.join(format!("{name}.txt"));
    std::fs::write(&trajectory_path, trajectory).unwrap();
    let log = dir.join(format!("{name}.mcap"));
    let run = dmdflow()
        .args(["import", "tum"])
        .arg(&images)
        .arg("--trajectory")
        .arg(&trajectory_path)
        .arg("--out")
        .arg(&log)
        .args(["--intrinsics", FIXTURE_INTRINSICS])
        .output()
        .unwrap();
    (log, run)
}

#[test]
#[allow(clippy::too_many_lines)] // One log three ways: interpolated, gapped, topic missing.
fn interpolated_poses_are_pose_joins_and_an_image_without_one_is_an_error() {
    let tmp = tempfile::tempdir().unwrap();
    let frames = log_frames(&fixture());
    let (log, run) = tum_log(tmp.path(), &frames, "tum", &[]);
    // The first image (0 ms) is before the first pose (30 ms): the importer drops it.
    assert_eq!(run.status.code(), Some(3), "{}", support::output_text(&run));

    // dmdflow's own pose-join on the same log: graphs/convert.toml writes every image with the
    // pose it interpolated, at the image's stamp.
    let converted = tmp.path().join("converted.mcap");
    let run = dmdflow()
        .current_dir(root())
        .args(["--quiet", "run", "graphs/convert.toml"])
        .arg("--set")
        .arg(format!("log.paths=[\"{}\"]", log.display()))
        .arg("--set")
        .arg(format!("out.path={}", converted.display()))
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(0), "{}", support::output_text(&run));

    // The graph's tolerance (its pose-join's max_gap_secs is 0.15).
    let out = tmp.path().join("layouts");
    export_layout(
        &[log.as_path(), converted.as_path()],
        &out,
        &["--max-gap-secs", "0.15"],
    );
    let ours = raw_labels(&out.join("tum"));
    let theirs = raw_labels(&out.join("converted"));
    assert_eq!(ours.len(), frames.len() - 1);
    assert_eq!(
        ours.keys().collect::<Vec<_>>(),
        theirs.keys().collect::<Vec<_>>()
    );
    let worst = ours
        .iter()
        .map(|(name, m)| matrix_difference(m, &theirs[name]))
        .fold(0.0, f64::max);
    assert!(
        worst < 1e-9,
        "interpolated poses differ from pose-join's by {worst}"
    );
    let record = read_json(&out.join("tum/layout.json"));
    assert_eq!(record["poses"]["interpolated"], frames.len() - 1);
    assert_eq!(record["poses"]["exact"], 0);

    // Without the pose at 4.93 s the images at 4.9 and 5.0 s are bracketed by poses 200 ms
    // apart: an error naming the log, the topic and the first such frame (the log's frame 48:
    // its images start at 0.1 s), and nothing written for that log.
    let (gap_log, _) = tum_log(tmp.path(), &frames, "gap", &[49]);
    let args = vec![
        gap_log.display().to_string(),
        "--out".to_owned(),
        out.display().to_string(),
        "--max-gap-secs".to_owned(),
        "0.15".to_owned(),
    ];
    let (run, _) = python_tool("mcap_to_reference.py", &args, None);
    let said = support::output_text(&run);
    assert_eq!(run.status.code(), Some(1), "{said}");
    let gap_name = gap_log.display().to_string();
    for needle in [
        gap_name.as_str(),
        "topic /camera/image: frame 48",
        "stamp 4900000000 ns",
        "no pose on /camera/pose",
        "200 ms apart",
    ] {
        assert!(said.contains(needle), "`{needle}` not in: {said}");
    }
    assert!(!out.join("gap").exists() && !out.join("gap.partial").exists());

    // A missing topic is named, with the topics the log has.
    let args = vec![
        log.display().to_string(),
        "--out".to_owned(),
        out.display().to_string(),
        "--pose-topic".to_owned(),
        "/arm/pose".to_owned(),
    ];
    let (run, _) = python_tool("mcap_to_reference.py", &args, None);
    let said = support::output_text(&run);
    assert_eq!(run.status.code(), Some(1), "{said}");
    assert!(
        said.contains("no topic /arm/pose (the pose topic; the log has /camera/calibration, /camera/image, /camera/pose)"),
        "{said}"
    );
}

fn mean(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len() as f64
}

/// Fine-tuning steps, pairs per step and in the fixed batch: small enough for CI's CPU.
const STEPS: usize = 4;

#[test]
#[allow(clippy::too_many_lines)] // One walk: layout, fine-tune, export, run the graph.
fn the_reference_fine_tunes_on_an_exported_log_and_the_diffuse_graph_runs_its_export() {
    let Some(reference) =
        support::reference_checkout("reference_finetune", "the fine-tuning round trip tests")
    else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let rt = round_trip(tmp.path());
    let n = rt.frames.len();

    // The reference reads 360-row images only: the imported log (with gripper states) at 360
    // rows, 480x360, fx = fy = 390.
    let data = tmp.path().join("data");
    let layout_secs = export_layout(&[rt.log_b.as_path()], &data, &["--height", "360"]);
    let record = read_json(&data.join("push_demo/layout.json"));
    assert_eq!(record["images"]["height"], 360);
    assert_eq!(record["images"]["width"], 480);
    assert_eq!(record["images"]["encoded_jpeg"], n);
    assert_eq!(record["focal_length"], 390.0);
    // 240 to 360 rows scales distances from the top-left corner, half a pixel before pixel
    // 0's centre: (159.5 + 0.5) * 1.5 - 0.5, where 159.5 * 1.5 = 239.25 would be a quarter
    // pixel off.
    assert_eq!(
        (&record["intrinsics"]["cx"], &record["intrinsics"]["cy"]),
        (&Value::from(239.5), &Value::from(179.5))
    );
    assert_eq!(record["warnings"], Value::Array(Vec::new()));

    let run_dir = tmp.path().join("run");
    let steps_arg = STEPS.to_string();
    let args: Vec<String> = [
        "--data",
        data.to_str().unwrap(),
        "--out",
        run_dir.to_str().unwrap(),
        "--steps",
        steps_arg.as_str(),
        "--batch",
        "2",
        "--eval-batch",
        "2",
        "--seed",
        "0",
        "--threads",
        "2",
    ]
    .iter()
    .map(|s| (*s).to_owned())
    .collect();
    let (run, finetune_secs) =
        python_tool("finetune_reference.py", &args, Some(reference.as_path()));
    assert!(
        run.status.success(),
        "tools/finetune_reference.py failed (is tests/requirements-torch.txt installed in .venv?):\n{}",
        support::output_text(&run)
    );
    let report = read_json(&run_dir.join("report.json"));

    // What the reference's SlamDataset read: the log's poses in order, and its gripper states.
    let dataset = report["dataset"].as_array().unwrap();
    assert_eq!(dataset.len(), 1, "one trajectory");
    let read = &dataset[0];
    assert_eq!(read["focal_length"], 390.0);
    let imgs = read["imgs"].as_array().unwrap();
    let poses = read["poses_orig"].as_array().unwrap();
    assert_eq!((imgs.len(), poses.len()), (n, n));
    for (k, (f, m)) in rt.frames.iter().zip(poses).enumerate() {
        assert_eq!(imgs[k], format!("images/{k:05}.jpg"));
        let d = pose_difference(&f.pose, &rows(m));
        assert!(
            d < POSE_TOLERANCE,
            "frame {k}: SlamDataset's pose off by {d}"
        );
    }
    let states: Vec<i64> = read["gripper_state"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_i64().unwrap())
        .collect();
    let want: Vec<i64> = (0..n).map(|k| i64::from(gripper_state(k))).collect();
    assert_eq!(states, want);
    // The pose the reference conditions on is P inv(W_b) W_a P of the file's matrices.
    let relative = report["relative_pose_max_abs_diff"].as_f64().unwrap();
    assert!(relative < 1e-9, "relative pose off by {relative}");

    // The loss falls. On a fixed batch (the same pairs, noise levels and noise after every
    // step, so only the weights move it): the mean of the last half of the steps below the
    // mean of the first half, the last step and the exported EMA weights below the start.
    let before = report["fixed_batch_loss_before"].as_f64().unwrap();
    let after_ema = report["fixed_batch_loss_after_ema"].as_f64().unwrap();
    let steps = report["steps"].as_array().unwrap();
    assert_eq!(steps.len(), STEPS);
    let fixed: Vec<f64> = steps
        .iter()
        .map(|s| s["fixed_batch_loss"].as_f64().unwrap())
        .collect();
    let own: Vec<f64> = steps.iter().map(|s| s["loss"].as_f64().unwrap()).collect();
    let half = STEPS / 2;
    let figures = format!(
        "fixed batch: before {before}, steps {fixed:?}, EMA {after_ema}; step losses {own:?}"
    );
    assert!(fixed.iter().chain(&own).all(|v| v.is_finite()), "{figures}");
    assert!(
        mean(&fixed[STEPS - half..]) < mean(&fixed[..half]),
        "the loss does not fall: {figures}"
    );
    assert!(fixed[STEPS - 1] < before, "{figures}");
    assert!(after_ema < before, "{figures}");
    // The exporter loads exactly what was trained.
    assert_eq!(report["exporter_load_max_abs_diff"]["score_ema"], 0.0);
    assert_eq!(report["exporter_load_max_abs_diff"]["vqgan"], 0.0);
    assert!(
        report["weights"]["vqgan"]
            .as_str()
            .unwrap()
            .starts_with("random and frozen")
    );

    // Export the fine-tuned checkpoint; its self-check passes.
    let models = run_dir.join("models");
    let args: Vec<String> = [
        "export",
        "--checkpoint",
        run_dir.join("score.pth").to_str().unwrap(),
        "--vqgan",
        run_dir.join("vqgan.ckpt").to_str().unwrap(),
        "--pose-units",
        "metric",
        "--size",
        "reduced",
        "--check-steps",
        "1",
        "--out",
        models.to_str().unwrap(),
    ]
    .iter()
    .map(|s| (*s).to_owned())
    .collect();
    let (run, export_secs) = python_tool("export_reference.py", &args, Some(reference.as_path()));
    assert!(
        run.status.success(),
        "tools/export_reference.py export failed:\n{}",
        support::output_text(&run)
    );
    let exported = read_json(&models.join("models.json"));
    assert_eq!(exported["weights"]["ema"], true);
    // SlamDataset trains on raw_labels.json's poses as they are: the graph's metric units.
    assert_eq!(report["pose_units"], "metric");
    assert_eq!(exported["pose_units"]["units"], "metric");
    for (name, check) in exported["self_check"].as_object().unwrap() {
        assert_eq!(check["ok"], true, "{name}: {check}");
    }

    // The shipped diffuse graph with the exported models on the fixture: a short stretch and
    // two sampler steps, one view per source frame; its labels are the stack preset's (30 and
    // 10 frames at 59.94 fps: 5 and 2 frames of this 10 Hz log).
    let shards = tmp.path().join("shards");
    let mut sets: Vec<String> = ["encoder", "score", "decoder"]
        .iter()
        .map(|m| format!("synth.{m}={}", models.join(format!("{m}.onnx")).display()))
        .collect();
    sets.extend(
        [
            "log.end_nanos=1600000000",
            "synth.steps=2",
            "perturb.samples=1",
            "label.min_motion=0.0",
            "label.min_motion_deg=0.0",
        ]
        .map(String::from),
    );
    sets.push(format!("shards.path={}", shards.display()));
    let mut command = dmdflow();
    command
        .current_dir(root())
        .args(["--quiet", "run", "graphs/augment-diffuse.toml"]);
    for set in &sets {
        command.arg("--set").arg(set);
    }
    let started = Instant::now();
    let run = command.output().unwrap();
    let graph_secs = started.elapsed().as_secs_f64();
    assert_eq!(run.status.code(), Some(0), "{}", support::output_text(&run));
    let manifest = read_json(&shards.join("manifest.json"));
    // Frames 0 and 10 of the first 16 (10 per second; 10 has its t+5), one view each, and the
    // 14 real frames that have their t+2.
    assert_eq!(manifest["extra"]["counts"]["synthesized"], 2, "{manifest}");
    assert_eq!(manifest["extra"]["counts"]["real"], 14, "{manifest}");
    let mut views = 0;
    for shard in manifest["shards"].as_array().unwrap() {
        let path = shards.join(shard["name"].as_str().unwrap());
        let mut archive = tar::Archive::new(std::fs::File::open(&path).unwrap());
        for entry in archive.entries().unwrap() {
            let entry = entry.unwrap();
            let name = entry.path().unwrap().to_string_lossy().into_owned();
            if name.ends_with("-s0.jpg") {
                assert!(entry.size() > 0, "{name} is empty");
                views += 1;
            }
        }
    }
    assert_eq!(views, 2, "synthesized views in the shards");

    let timings = report["timings_secs"].clone();
    let _ = writeln!(
        std::io::stderr(),
        "reference_finetune: layout export {layout_secs:.1} s, fine-tuning {finetune_secs:.1} s \
         ({STEPS} steps; {timings}), model export {export_secs:.1} s, diffuse graph \
         {graph_secs:.1} s; {figures}"
    );
}

#[test]
fn raw_and_png_images_are_written_as_the_same_jpeg_close_to_their_pixels() {
    let tmp = tempfile::tempdir().unwrap();
    let mut logs = Vec::new();
    for encoding in ["raw", "png"] {
        let log = tmp.path().join(format!("{encoding}.mcap"));
        let run = dmdflow()
            .current_dir(root())
            .args(["--quiet", "run", "graphs/convert.toml"])
            .args(["--set", "log.end_nanos=500000000"])
            .arg("--set")
            .arg(format!("out.image_encoding={encoding}"))
            .arg("--set")
            .arg(format!("out.path={}", log.display()))
            .output()
            .unwrap();
        assert_eq!(run.status.code(), Some(0), "{}", support::output_text(&run));
        logs.push(log);
    }
    let out = tmp.path().join("layouts");
    // mcap-sink writes raw images on PREFIX/image_raw.
    export_layout(
        &[logs[0].as_path()],
        &out,
        &["--image-topic", "/camera/image_raw"],
    );
    export_layout(&[logs[1].as_path()], &out, &[]);
    let raw: Vec<(u32, u32, Vec<u8>)> = {
        let options = ReadOptions {
            topics: vec!["/camera/image_raw".to_owned()],
            ..ReadOptions::default()
        };
        let reader = LogReader::open(&logs[0], &options).unwrap_or_else(|e| panic!("{e}"));
        reader
            .filter_map(|m| match m.unwrap().message.unwrap() {
                Message::RawImage(r) => {
                    assert_eq!(r.encoding, "rgb8");
                    assert_eq!(r.step, r.width * 3);
                    Some((r.width, r.height, r.data))
                }
                _ => None,
            })
            .collect()
    };
    assert_eq!(raw.len(), 5);
    for name in ["raw", "png"] {
        let record = read_json(&out.join(name).join("layout.json"));
        assert_eq!(record["images"]["encoded_jpeg"], 5, "{name}");
        assert_eq!(record["images"]["as_recorded"], 0, "{name}");
        assert_eq!(record["images"]["jpeg_quality"], 95, "{name}");
    }
    for (k, (width, height, pixels)) in raw.iter().enumerate() {
        let file = format!("{k:05}.jpg");
        let from_raw = std::fs::read(out.join("raw/images").join(&file)).unwrap();
        let from_png = std::fs::read(out.join("png/images").join(&file)).unwrap();
        assert!(
            from_raw == from_png,
            "{file}: the raw and PNG logs' JPEGs differ"
        );
        let decoded = image::load_from_memory(&from_raw).unwrap().into_rgb8();
        assert_eq!((decoded.width(), decoded.height()), (*width, *height));
        let error: u64 = decoded
            .as_raw()
            .iter()
            .zip(pixels)
            .map(|(a, b)| u64::from(a.abs_diff(*b)))
            .sum();
        let mean = error as f64 / pixels.len() as f64;
        // Measured 0.9 with Pillow's decoder; other decoders upsample chroma a little
        // differently.
        assert!(
            mean < 3.0,
            "{file}: JPEG (quality 95) off by {mean} levels on average"
        );
    }
}
