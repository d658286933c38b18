//! LeRobotDataset v3.0 output, read back the way LeRobot reads it (pyarrow, pandas, PyAV;
//! `tests/python/check_lerobot.py`): the shipped fixture through `graphs/to-lerobot.toml`
//! (video, and the same frames as PNG to compare against), the DMD variant, a bulk run over
//! several logs, reruns, frames off the fps grid and episodes of one frame.
//!
//! Needs `ffmpeg` (Debian's package: libsvtav1 and libx264) on PATH; without it these tests
//! fail with the install command, they do not skip.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use crate::support;
use serde_json::Value;

use dmdflow::lerobot::{DatasetOptions, DatasetWriter, Dtype, Feature, FrameValue, VideoOptions};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn dmdflow() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dmdflow"));
    c.current_dir(repo()).arg("--quiet");
    c
}

fn run(mut c: Command) -> Output {
    c.output().expect("run dmdflow")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn assert_ok(o: &Output, what: &str) {
    assert!(
        o.status.success(),
        "{what} failed ({}):\n{}",
        o.status,
        stderr(o)
    );
}

/// Runs the checker on `dataset` (and its PNG twin `source`); returns its report.
fn check(dataset: &Path, source: Option<&Path>) -> Value {
    let mut c = Command::new(support::python());
    c.arg(repo().join("tests/python/check_lerobot.py"))
        .arg(dataset);
    if let Some(s) = source {
        c.arg("--source").arg(s);
    }
    let out = c.output().expect("run check_lerobot.py");
    assert!(
        out.status.success(),
        "check_lerobot.py {} found a problem:\n{}",
        dataset.display(),
        stderr(&out)
    );
    serde_json::from_slice(&out.stdout).expect("the checker's JSON")
}

fn convert(graph: &str, out: &Path, sets: &[&str]) -> Output {
    let mut c = dmdflow();
    c.args(["run", graph, "--set"])
        .arg(format!("dataset.path={}", out.display()));
    for s in sets {
        c.args(["--set", s]);
    }
    run(c)
}

fn tree(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    fn walk(base: &Path, dir: &Path, out: &mut BTreeMap<String, Vec<u8>>) {
        for e in std::fs::read_dir(dir).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(base, &p, out);
            } else {
                let rel = p.strip_prefix(base).unwrap().to_string_lossy().into_owned();
                out.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}

fn assert_same_tree(a: &BTreeMap<String, Vec<u8>>, b: &BTreeMap<String, Vec<u8>>, what: &str) {
    assert_eq!(
        a.keys().collect::<Vec<_>>(),
        b.keys().collect::<Vec<_>>(),
        "{what}: files differ"
    );
    for (name, bytes) in a {
        assert!(b[name] == *bytes, "{what}: {name} differs");
    }
}

#[test]
fn the_fixture_converts_to_a_dataset_whose_video_frames_match_the_source() {
    if !support::ffmpeg_or_skip(
        "lerobot_dataset::the_fixture_converts_to_a_dataset_whose_video_frames_match_the_source",
    ) {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let (video, png) = (tmp.path().join("video"), tmp.path().join("png"));
    assert_ok(
        &convert("graphs/to-lerobot.toml", &video, &[]),
        "to-lerobot",
    );
    assert_ok(
        &convert("graphs/to-lerobot.toml", &png, &["dataset.images=image"]),
        "to-lerobot with images = image",
    );
    let report = check(&video, Some(&png));
    assert_eq!(report["frames"], 147, "{report}");
    assert_eq!(report["episodes"], 1);
    assert_eq!(report["videos"][0], "observation.images.wrist");
    assert!(
        report["worst_psnr_db"].as_f64().unwrap() >= 28.0,
        "{report}"
    );
    let png_report = check(&png, None);
    assert_eq!(png_report["images"][0], "observation.images.wrist");

    let info: Value =
        serde_json::from_slice(&std::fs::read(video.join("meta/info.json")).unwrap()).unwrap();
    assert_eq!(info["codebase_version"], "v3.0");
    assert_eq!(info["fps"], 10);
    let wrist = &info["features"]["observation.images.wrist"];
    assert_eq!(wrist["info"]["video.codec"], "av1");
    assert_eq!(wrist["info"]["video.pix_fmt"], "yuv420p");
    assert_eq!(info["features"]["observation.state"]["shape"][0], 7);
    assert_eq!(info["features"]["action"]["names"][0], "dx");

    // The last frame stays; every other action is the motion to the next frame.
    let made: Value =
        serde_json::from_slice(&std::fs::read(video.join("meta/dmdflow.json")).unwrap()).unwrap();
    assert_eq!(made["made_by"]["episodes"][0]["off_grid_frames"], 0);
}

#[test]
fn a_rerun_gives_the_same_bytes() {
    if !support::ffmpeg_or_skip("lerobot_dataset::a_rerun_gives_the_same_bytes") {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("dataset");
    assert_ok(&convert("graphs/to-lerobot.toml", &out, &[]), "first run");
    let first = tree(&out);
    assert_ok(&convert("graphs/to-lerobot.toml", &out, &[]), "rerun");
    assert_same_tree(&first, &tree(&out), "rerun");
    assert!(first.keys().any(|k| k.ends_with(".mp4")));
}

#[test]
fn dmd_samples_become_image_features_with_their_perturbation_and_flag() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("dmd");
    assert_ok(
        &convert("graphs/dmd-lerobot.toml", &out, &[]),
        "dmd-lerobot",
    );
    let report = check(&out, None);
    let frames = report["frames"].as_u64().unwrap();
    let synthesized = report["synthesized"].as_u64().unwrap();
    assert!(synthesized > 0 && synthesized < frames, "{report}");
    for key in [
        "dmd.synthesized",
        "dmd.perturbation",
        "dmd.valid_fraction",
        "dmd.source_frame",
    ] {
        assert!(
            report["features"]
                .as_array()
                .unwrap()
                .iter()
                .any(|f| f == key),
            "no {key}: {report}"
        );
    }
    assert_eq!(report["videos"].as_array().unwrap().len(), 0);
    assert_eq!(report["images"][0], "observation.images.wrist");
}

#[test]
fn samples_refuse_video_storage_before_running() {
    let tmp = tempfile::tempdir().unwrap();
    let out = convert(
        "graphs/dmd-lerobot.toml",
        &tmp.path().join("dmd"),
        &["dataset.images=video"],
    );
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(stderr(&out).contains("images"), "{}", stderr(&out));
}

#[test]
fn a_bulk_run_over_several_logs_gives_one_dataset_and_reruns_give_the_same_bytes() {
    if !support::ffmpeg_or_skip(
        "lerobot_dataset::a_bulk_run_over_several_logs_gives_one_dataset_and_reruns_give_the_same_bytes",
    ) {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let logs = tmp.path().join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    for seed in 1..=3 {
        support::record_small(
            &logs.join(format!("demo{seed}.mcap")),
            seed,
            4 + seed as usize,
        );
    }
    let out = tmp.path().join("bulk");
    let bulk = || {
        let mut c = dmdflow();
        c.args([
            "run",
            "graphs/to-lerobot.toml",
            "--set",
            "decode.resize=[64, 64]",
        ])
        .arg("--inputs")
        .arg(logs.join("*.mcap"))
        .arg("--out")
        .arg(&out)
        .args(["--jobs", "2"]);
        run(c)
    };
    assert_ok(&bulk(), "bulk run");
    let merged = out.join("lerobot");
    let report = check(&merged, None);
    assert_eq!(report["episodes"], 3, "{report}");
    let lengths: Vec<u64> = report["lengths"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    // Episodes in log-name order, each as long as its own dataset.
    for (i, seed) in (1..=3).enumerate() {
        let own = check(&out.join(format!("demo{seed}")), None);
        assert_eq!(own["frames"].as_u64().unwrap(), lengths[i], "demo{seed}");
    }
    assert_eq!(report["tasks"].as_array().unwrap().len(), 1);
    let manifest: Value =
        serde_json::from_slice(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["lerobot"], "lerobot");

    let first = tree(&merged);
    assert_ok(&bulk(), "bulk rerun");
    assert_same_tree(&first, &tree(&merged), "bulk rerun");
}

#[test]
fn frames_off_the_fps_grid_are_counted_and_reported() {
    if !support::ffmpeg_or_skip("lerobot_dataset::frames_off_the_fps_grid_are_counted_and_reported")
    {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let log = tmp.path().join("ten_hz.mcap");
    support::record_small(&log, 5, 6);
    let out = tmp.path().join("dataset");
    // Recorded at 10 Hz, declared 15 fps: the frames drift off the 15 fps grid. Not quiet:
    // the run's table names the skip reason and its first frame.
    let mut c = Command::new(env!("CARGO_BIN_EXE_dmdflow"));
    c.current_dir(repo())
        .args(["run", "graphs/to-lerobot.toml", "--set"])
        .arg(format!("dataset.path={}", out.display()))
        .arg("--set")
        .arg(format!("log.paths=[\"{}\"]", log.display()))
        .args(["--set", "decode.resize=[64, 64]", "--set", "dataset.fps=15"]);
    let o = run(c);
    assert_eq!(o.status.code(), Some(3), "{}", stderr(&o));
    assert!(stderr(&o).contains("off-fps-grid"), "{}", stderr(&o));
    let made: Value =
        serde_json::from_slice(&std::fs::read(out.join("meta/dmdflow.json")).unwrap()).unwrap();
    assert!(
        made["made_by"]["episodes"][0]["off_grid_frames"]
            .as_u64()
            .unwrap()
            > 0
    );
    // The dataset is still whole and on its own grid.
    check(&out, None);
}

#[test]
fn episodes_of_one_frame_read_back() {
    if !support::ffmpeg_or_skip("lerobot_dataset::episodes_of_one_frame_read_back") {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("one");
    let options = DatasetOptions {
        fps: 30,
        robot_type: None,
        features: vec![
            Feature::visual("observation.images.cam", Dtype::Video, 64, 64),
            Feature::vector("observation.state", Dtype::Float32, &["a", "b"]),
        ],
        video: VideoOptions::default(),
        chunks_size: 2,
        data_files_size_in_mb: 100,
    };
    let mut writer = DatasetWriter::create(&root, options).unwrap();
    for e in 0..3u8 {
        writer
            .begin_episode(if e == 1 { "other" } else { "task" })
            .unwrap();
        let rgb: Vec<u8> = (0..64 * 64 * 3)
            .map(|i| (i as u8).wrapping_mul(e + 1))
            .collect();
        writer
            .push(&[FrameValue::Rgb(&rgb), FrameValue::F32(&[f32::from(e), 1.0])])
            .unwrap();
    }
    let summary = writer.finish(serde_json::json!({"test": true})).unwrap();
    assert_eq!((summary.episodes, summary.frames), (3, 3));
    // chunks_size 2: the third episode's video is the first file of chunk 1.
    assert!(
        root.join("videos/observation.images.cam/chunk-001/file-000.mp4")
            .is_file()
    );
    let report = check(&root, None);
    assert_eq!(report["lengths"], serde_json::json!([1, 1, 1]));
    assert_eq!(report["tasks"], serde_json::json!(["task", "other"]));
}
