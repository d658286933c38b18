//! Real logs as the reference treats them, on recorder logs and imported layouts made from
//! them: horizons in original frames or seconds with the task presets' targets on a 60 fps
//! and a 10 fps log, a run that writes nothing failing loudly, frames around gripper motion,
//! lost frames matched by number, the per-frame step size, the quality gates, the bulk
//! template, fisheye rectification against the scene, and a damaged JPEG inside a
//! well-formed log.

use crate::support;
use support::dmdflow;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Output;

use dmdflow::augment::rectify::{RectifyMap, rectified_pinhole};
use dmdflow::codecs::Message;
use dmdflow::frame::Intrinsics;
use dmdflow::geometry::fisheye::KannalaBrandt;
use dmdflow::geometry::isometry_from_xyz_quat_xyzw;
use dmdflow::geometry::principal_point_to_integer_centred;
use dmdflow::mcapio::{LogReader, LogWriter, ReadOptions};
use dmdflow::sim::record::{self, RecordOptions};
use dmdflow::sim::render::render_fisheye;
use dmdflow::sim::scene::Scene;
use dmdflow::sim::{DemoFrame, ExpertOptions, render};
use nalgebra::Isometry3;
use support::reference_layout::{self, Layout};

/// An expert push recorded at `rate_hz`, 64 x 48 pixels, with its ground truth.
fn record_at(dir: &Path, name: &str, rate_hz: f64) -> (PathBuf, Vec<DemoFrame>) {
    let out = dir.join(format!("{name}.mcap"));
    let options = RecordOptions {
        out: out.clone(),
        seed: 2,
        width: 64,
        height: 48,
        jpeg_quality: 90,
        play_steps: None,
        expert: ExpertOptions {
            rate_hz,
            ..ExpertOptions::default()
        },
        scene: Default::default(),
        depth: false,
    };
    record::record(&options).unwrap();
    let (_, demo) = record::episode(&options).unwrap();
    (out, demo.frames)
}

/// A graph from the recorder topics to a frame-log of labeled samples.
fn label_graph(
    log: &Path,
    decode: &str,
    join: &str,
    perturb: &str,
    label: &str,
    out: &Path,
) -> String {
    format!(
        "[graph]\nseed = 5\n\
         [nodes.log]\nop = \"mcap-source\"\npaths = [\"{}\"]\ntopics = [\"/camera/image\", \"/camera/pose\", \"/camera/calibration\"]\n\
         [nodes.decode]\nop = \"decode\"\ninputs.compressed = \"log.images\"\n{decode}\n\
         [nodes.join]\nop = \"pose-join\"\ninputs.images = \"decode.image\"\ninputs.poses = \"log.poses\"\ninputs.calibration = \"log.calibration\"\n{join}\n\
         [nodes.perturb]\nop = \"perturb-sample\"\ninputs.posed = \"join.posed\"\n{perturb}\n\
         [nodes.synth]\nop = \"synthesize\"\ninputs.views = \"perturb.views\"\n\
         [nodes.label]\nop = \"label\"\ninputs.views = \"synth.images\"\n{label}\n\
         [nodes.out]\nop = \"frame-log\"\npath = \"{}\"\ninputs.frames = \"label.samples\"\n",
        log.display(),
        out.display()
    )
}

/// Runs a graph text with the CLI (as a user does) and reads its frame-log.
fn run_graph(dir: &Path, graph: &str, out: &Path) -> (Output, Vec<serde_json::Value>) {
    let file = dir.join("g.toml");
    std::fs::write(&file, graph).unwrap();
    let metrics = dir.join("metrics.json");
    let run = dmdflow()
        .arg("run")
        .arg(&file)
        .arg("--metrics")
        .arg(&metrics)
        .output()
        .unwrap();
    let samples = std::fs::read_to_string(out)
        .map(|t| {
            t.lines()
                .map(|l| serde_json::from_str(l).unwrap())
                .collect()
        })
        .unwrap_or_default();
    (run, samples)
}

fn pose(v: &serde_json::Value) -> Isometry3<f64> {
    let f = |a: &serde_json::Value| -> Vec<f64> {
        a.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    let t = f(&v["translation"]);
    let q = f(&v["rotation_xyzw"]);
    isometry_from_xyz_quat_xyzw([t[0], t[1], t[2]], [q[0], q[1], q[2], q[3]]).unwrap()
}

fn vec3(v: &serde_json::Value) -> nalgebra::Vector3<f64> {
    let a: Vec<f64> = v
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    nalgebra::Vector3::new(a[0], a[1], a[2])
}

/// What a preset's labels are: translation units, and whether rotation is labeled.
#[derive(Clone, Copy)]
enum PresetLabels {
    /// 3-DoF, the unit-length translation (push, stack).
    UnitTranslation,
    /// 6-DoF, metric translation and the rotation vector (pour, hang).
    MetricFull,
}

/// Checks every sample of a preset run against the recorder's ground truth: the target
/// frame lies the preset's horizon ahead (real and synthesized views each their own), and
/// the label is the motion toward it in the preset's units and degrees of freedom.
fn check_preset_targets(
    samples: &[serde_json::Value],
    truth: &[DemoFrame],
    (synthesized_ahead, real_ahead): (u64, u64),
    labels: PresetLabels,
) -> (usize, usize) {
    let (mut real, mut synthesized) = (0, 0);
    for s in samples {
        let frame = s["frame"].as_u64().unwrap();
        let target = s["target_frame"].as_u64().unwrap();
        let ahead = if s["perturbation"].is_null() {
            real += 1;
            real_ahead
        } else {
            synthesized += 1;
            synthesized_ahead
        };
        assert_eq!(target - frame, ahead, "{}", s["key"]);
        assert_eq!(s["k"].as_u64(), Some(ahead));
        let t_from_target = truth[frame as usize].world_from_camera.inverse()
            * truth[target as usize].world_from_camera;
        let view_from_target = match s["perturbation"].is_null() {
            true => t_from_target,
            false => pose(&s["perturbation"]).inverse() * t_from_target,
        };
        let got = vec3(&s["label"]["translation"]);
        let want = match labels {
            PresetLabels::UnitTranslation => {
                assert_eq!(s["label"]["translation_units"], "unit");
                assert!(s["label"]["rotation"].is_null(), "{}: 3-DoF", s["key"]);
                view_from_target.translation.vector.normalize()
            }
            PresetLabels::MetricFull => {
                assert_eq!(s["label"]["translation_units"], "metric");
                let rotation = vec3(&s["label"]["rotation"]);
                let want = view_from_target.rotation.scaled_axis();
                assert!((rotation - want).norm() < 1e-9, "{}: rotation", s["key"]);
                view_from_target.translation.vector
            }
        };
        assert!(
            (got - want).norm() < 1e-9,
            "{}: {got:?} vs {want:?}",
            s["key"]
        );
    }
    (real, synthesized)
}

/// Every synthesized view's perturbation lies in the preset's ranges: translation magnitude
/// in metres, and extrinsic x, y, z Euler angles (R = Rz Ry Rx) in degrees.
fn check_perturbation_ranges(
    samples: &[serde_json::Value],
    magnitude: [f64; 2],
    rotation_deg: [[f64; 2]; 3],
) {
    let mut widest = [0.0f64; 3];
    for s in samples.iter().filter(|s| !s["perturbation"].is_null()) {
        let p = pose(&s["perturbation"]);
        let m = p.translation.vector.norm();
        assert!(
            (magnitude[0] - 1e-12..=magnitude[1] + 1e-12).contains(&m),
            "{}: {m} m",
            s["key"]
        );
        let (x, y, z) = p.rotation.euler_angles();
        for (axis, angle) in [x, y, z].into_iter().enumerate() {
            let [lo, hi] = rotation_deg[axis];
            let deg = angle.to_degrees();
            assert!(
                (lo - 1e-6..=hi + 1e-6).contains(&deg),
                "{}: axis {axis} {deg} deg outside [{lo}, {hi}]",
                s["key"]
            );
            widest[axis] = widest[axis].max(deg.abs());
        }
    }
    // The ranges are drawn from, not only bounds: each non-empty one is reached to a third.
    for (axis, [lo, hi]) in rotation_deg.into_iter().enumerate() {
        let reach = lo.abs().max(hi.abs());
        assert!(
            widest[axis] >= reach / 3.0,
            "axis {axis}: widest {}",
            widest[axis]
        );
    }
}

#[test]
fn the_stack_preset_keeps_the_references_horizons_on_a_60_fps_and_a_10_fps_log() {
    let dir = tempfile::tempdir().unwrap();
    // The reference's 30 and 10 raw frames at 59.94 fps: 30 and 10 frames at 60 fps, 5 and 2
    // at 10 fps.
    for (rate, synthesized_ahead, real_ahead) in [(60.0, 30, 10), (10.0, 5, 2)] {
        let (log, truth) = record_at(dir.path(), &format!("push{rate}"), rate);
        let out = dir.path().join(format!("stack{rate}.jsonl"));
        let g = label_graph(
            &log,
            "",
            "",
            "preset = \"stack\"\nevery_n = 7\nsamples = 2",
            "preset = \"stack\"",
            &out,
        );
        let (run, samples) = run_graph(dir.path(), &g, &out);
        assert!(run.status.success(), "{}", support::output_text(&run));
        let (real, synthesized) = check_preset_targets(
            &samples,
            &truth,
            (synthesized_ahead, real_ahead),
            PresetLabels::UnitTranslation,
        );
        assert!(
            real > 0 && synthesized > 0,
            "{rate} Hz: {real} real, {synthesized} synthesized"
        );
        // Every frame with a frame `real_ahead` later has its real view.
        assert_eq!(real, truth.len() - real_ahead as usize, "{rate} Hz");
        check_perturbation_ranges(
            &samples,
            [0.02, 0.04],
            [[-10.0, 10.0], [-10.0, 10.0], [-10.0, 15.0]],
        );
    }
}

#[test]
fn the_pour_preset_labels_metric_6_dof_at_the_references_horizons_on_60_and_10_fps() {
    let dir = tempfile::tempdir().unwrap();
    for (rate, synthesized_ahead, real_ahead) in [(60.0, 30, 10), (10.0, 5, 2)] {
        let (log, truth) = record_at(dir.path(), &format!("pour{rate}"), rate);
        let out = dir.path().join(format!("pour{rate}.jsonl"));
        let g = label_graph(
            &log,
            "",
            "",
            "preset = \"pour\"\nevery_n = 5\nsamples = 2",
            "preset = \"pour\"",
            &out,
        );
        let (run, samples) = run_graph(dir.path(), &g, &out);
        assert!(run.status.success(), "{}", support::output_text(&run));
        let (real, synthesized) = check_preset_targets(
            &samples,
            &truth,
            (synthesized_ahead, real_ahead),
            PresetLabels::MetricFull,
        );
        assert_eq!(real, truth.len() - real_ahead as usize, "{rate} Hz");
        assert!(synthesized > 0, "{rate} Hz");
        check_perturbation_ranges(
            &samples,
            [0.02, 0.04],
            [[0.0, 0.0], [0.0, 0.0], [-10.0, 10.0]],
        );
    }
}

#[test]
fn the_push_preset_labels_three_frames_ahead_and_real_views_one_with_relative_magnitudes() {
    let dir = tempfile::tempdir().unwrap();
    // The paper's push horizon counts frames (its COLMAP data has no clock to speak of): t+3
    // for synthesized views and t+1 for real ones at any rate, with no rotation.
    for rate in [60.0, 10.0] {
        let (log, truth) = record_at(dir.path(), &format!("push{rate}"), rate);
        let out = dir.path().join(format!("push{rate}.jsonl"));
        let g = label_graph(
            &log,
            "",
            "",
            "preset = \"push\"\nevery_n = 3\nsamples = 2",
            "preset = \"push\"",
            &out,
        );
        let (run, samples) = run_graph(dir.path(), &g, &out);
        assert!(run.status.success(), "{}", support::output_text(&run));
        let (real, synthesized) =
            check_preset_targets(&samples, &truth, (3, 1), PresetLabels::UnitTranslation);
        assert_eq!(real, truth.len() - 1, "{rate} Hz");
        assert!(synthesized > 0, "{rate} Hz");
        // [0.2 s, s], s the largest step between adjacent frames.
        let s = truth
            .windows(2)
            .map(|w| {
                (w[1].world_from_camera.translation.vector
                    - w[0].world_from_camera.translation.vector)
                    .norm()
            })
            .fold(0.0f64, f64::max);
        check_perturbation_ranges(&samples, [0.2 * s, s], [[0.0, 0.0]; 3]);
    }
}

#[test]
fn a_run_that_writes_nothing_exits_4_naming_the_filter_and_a_hint() {
    let dir = tempfile::tempdir().unwrap();
    let (log, _) = record_at(dir.path(), "still", 30.0);
    let out = dir.path().join("none.jsonl");
    // Every synthesized view's source moves less than 10 m toward its target.
    let g = label_graph(
        &log,
        "",
        "",
        "every_n = 1\nsamples = 1\ninclude_real = false",
        "k = 3\nmin_motion = 10.0\nmin_motion_deg = 360.0",
        &out,
    );
    let (run, samples) = run_graph(dir.path(), &g, &out);
    let said = support::output_text(&run);
    assert_eq!(run.status.code(), Some(4), "{said}");
    assert!(samples.is_empty());
    assert!(said.contains("wrote nothing"), "{said}");
    assert!(said.contains("static-frame"), "{said}");
    assert!(
        said.contains("hint: ") && said.contains("horizon_secs"),
        "{said}"
    );

    // With the real views in, the run writes them and succeeds, but still says that most
    // views were filtered, and why (perturb-sample leaves them out for label, by its rule).
    let g = label_graph(
        &log,
        "",
        "",
        "every_n = 1\nsamples = 3",
        "k = 3\nmin_motion = 10.0\nmin_motion_deg = 360.0",
        &out,
    );
    let (run, samples) = run_graph(dir.path(), &g, &out);
    let said = support::output_text(&run);
    assert_eq!(run.status.code(), Some(0), "{said}");
    assert!(samples.iter().all(|s| s["perturbation"].is_null()) && !samples.is_empty());
    assert!(
        said.contains("warning: node `perturb` (perturb-sample) filtered"),
        "{said}"
    );
    let metrics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("metrics.json")).unwrap())
            .unwrap();
    assert_eq!(metrics["warnings"][0]["node"], "perturb");
}

/// A reference-layout folder from a small recorder log: some frames lost, the gripper file
/// keyed by image file name as the reference writes it, with the frames in `moving` closing.
fn reference_folder(
    dir: &Path,
    seed: u64,
    lost: &BTreeSet<usize>,
    moving: &BTreeSet<usize>,
) -> (PathBuf, Vec<reference_layout::LogFrame>, Vec<i8>) {
    let log = dir.join(format!("rec-{seed}.mcap"));
    support::record_small(&log, seed, 20);
    let frames = reference_layout::log_frames(&log);
    let folder = dir.join(format!("demo_{seed}"));
    reference_layout::write(&frames, &folder, Layout::OrbSlamCsv, lost);
    let states: Vec<i8> = (0..frames.len())
        .map(|k| {
            if moving.contains(&k) {
                -1
            } else {
                i8::from(k > frames.len() / 2)
            }
        })
        .collect();
    let by_name: serde_json::Map<String, serde_json::Value> = states
        .iter()
        .enumerate()
        .map(|(k, s)| (format!("{k:05}.jpg"), serde_json::json!(s)))
        .collect();
    std::fs::write(
        folder.join("gripper_state.json"),
        serde_json::to_string(&by_name).unwrap(),
    )
    .unwrap();
    (folder, frames, states)
}

fn import(folder: &Path, out: &Path, gates: &[&str]) -> Output {
    dmdflow()
        .args(["import", "reference"])
        .arg(folder)
        .arg("--out")
        .arg(out)
        .args(["--intrinsics", "52,52,32,24"])
        .args(gates)
        .output()
        .unwrap()
}

#[test]
fn an_import_with_lost_frames_and_a_moving_gripper_labels_by_original_frame_number() {
    let dir = tempfile::tempdir().unwrap();
    let lost: BTreeSet<usize> = [4, 5, 11].into();
    let moving: BTreeSet<usize> = [7, 8].into();
    let (folder, frames, states) = reference_folder(dir.path(), 3, &lost, &moving);
    let imported = dir.path().join("imported");
    let run = import(&folder, &imported, &["--min-valid", "5", "--max-lost", "3"]);
    assert_eq!(
        run.status.code(),
        Some(3),
        "lost frames are counted: {}",
        support::output_text(&run)
    );
    assert!(
        support::output_text(&run).contains("passes the quality gates"),
        "{}",
        support::output_text(&run)
    );
    let log = imported.join("demo_3.mcap");
    let out = dir.path().join("labels.jsonl");
    let g = label_graph(
        &log,
        "",
        &format!("gripper_states = \"{}\"", log.display()),
        "every_n = 1\nsamples = 1\nscale = \"relative\"",
        "k = 2\nmin_motion = 0.0\nmin_motion_deg = 0.0",
        &out,
    );
    let (run, samples) = run_graph(dir.path(), &g, &out);
    assert!(run.status.success(), "{}", support::output_text(&run));
    // The log's sequences count its images; the original frame numbers skip the lost ones.
    let kept: Vec<usize> = (0..frames.len()).filter(|k| !lost.contains(k)).collect();
    let mut real_of = BTreeSet::new();
    for s in &samples {
        let original = kept[s["frame"].as_u64().unwrap() as usize];
        let target = kept[s["target_frame"].as_u64().unwrap() as usize];
        assert_eq!(
            target,
            original + 2,
            "{}: two original frames ahead",
            s["key"]
        );
        assert_eq!(
            s["stamp_nanos"].as_u64().unwrap(),
            frames[original].stamp_nanos
        );
        // The gripper state is the one the file gives the original frame.
        assert_eq!(
            s["label"]["gripper"].as_f64(),
            Some(f64::from(states[original])),
            "{}",
            s["key"]
        );
        if s["perturbation"].is_null() {
            real_of.insert(original);
        } else {
            assert!(
                !moving.contains(&original),
                "{}: a moving-gripper frame synthesized",
                s["key"]
            );
        }
    }
    // Real views of the moving-gripper frames stay; frames whose t+2 was lost have none.
    for k in &moving {
        assert!(real_of.contains(k), "frame {k}: its real view was dropped");
    }
    for k in &kept {
        let has_target = kept.contains(&(k + 2));
        assert_eq!(real_of.contains(k), has_target, "frame {k}");
    }
    perturbations_stay_within_the_per_frame_step(&frames, &kept, &samples);
    let metrics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("metrics.json")).unwrap())
            .unwrap();
    let perturb = metrics["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|n| n["node"] == "perturb")
        .unwrap();
    assert_eq!(perturb["filtered"]["gripper-moving"], moving.len() as u64);
}

/// The step size s divides each step by its frame gap: the step across lost frames (several
/// periods) does not count as one, so no perturbation exceeds the per-frame step.
fn perturbations_stay_within_the_per_frame_step(
    frames: &[reference_layout::LogFrame],
    kept: &[usize],
    samples: &[serde_json::Value],
) {
    let step = |a: usize, b: usize| {
        (frames[b].world_from_camera.translation.vector
            - frames[a].world_from_camera.translation.vector)
            .norm()
    };
    let per_frame = kept
        .windows(2)
        .map(|w| step(w[0], w[1]) / (w[1] - w[0]) as f64)
        .fold(0.0f64, f64::max);
    let naive = kept
        .windows(2)
        .map(|w| step(w[0], w[1]))
        .fold(0.0f64, f64::max);
    assert!(
        naive > per_frame * 1.05,
        "the test needs a lost-frame step to be the largest"
    );
    let mut largest = 0.0f64;
    for s in samples.iter().filter(|s| !s["perturbation"].is_null()) {
        let m = pose(&s["perturbation"]).translation.vector.norm();
        assert!(m <= per_frame * (1.0 + 1e-9), "{m} above s = {per_frame}");
        largest = largest.max(m);
    }
    assert!(largest > 0.2 * per_frame);
}

#[test]
fn the_quality_gates_reject_a_demo_with_too_many_lost_or_too_few_valid_frames() {
    let dir = tempfile::tempdir().unwrap();
    let (folder, frames, _) = reference_folder(dir.path(), 4, &[1, 2, 3].into(), &BTreeSet::new());
    let out = dir.path().join("out");
    // The reference's defaults: a 20-frame demo has fewer than 60 valid frames.
    let run = import(&folder, &out, &[]);
    let said = support::output_text(&run);
    assert_eq!(run.status.code(), Some(3), "{said}");
    assert!(
        said.contains(&format!(
            "{} valid frames, fewer than --min-valid 60",
            frames.len() - 3
        )),
        "{said}"
    );
    assert!(!out.join("demo_4.mcap").exists());
    let run = import(&folder, &out, &["--min-valid", "5", "--max-lost", "2"]);
    let said = support::output_text(&run);
    assert_eq!(run.status.code(), Some(3), "{said}");
    assert!(
        said.contains("3 lost frames, more than --max-lost 2"),
        "{said}"
    );
    assert!(!out.join("demo_4.mcap").exists());
    let run = import(&folder, &out, &["--min-valid", "5", "--max-lost", "3"]);
    let said = support::output_text(&run);
    assert!(
        said.contains(&format!(
            "passes the quality gates ({} valid >= 5, 3 lost <= 3)",
            frames.len() - 3
        )),
        "{said}"
    );
    assert!(out.join("demo_4.mcap").is_file());
}

#[test]
fn the_references_gripper_file_keyed_by_image_name_reads_and_a_bad_key_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("gripper_state.json");
    std::fs::write(
        &file,
        r#"{"00000.jpg": 0, "00001.jpg": -1, "00012.jpg": 1, "3": -2}"#,
    )
    .unwrap();
    let states = dmdflow::codecs::gripper::read_gripper_states(&file).unwrap();
    assert_eq!(
        states,
        BTreeMap::from([(0, 0.0), (1, -1.0), (3, -2.0), (12, 1.0)])
    );
    std::fs::write(&file, r#"{"frame_a.jpg": 0}"#).unwrap();
    let err = dmdflow::codecs::gripper::read_gripper_states(&file)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("key `frame_a.jpg`") && err.contains("00012.jpg"),
        "{err}"
    );
}

#[test]
fn a_bulk_run_checks_the_graph_with_its_inputs_not_the_placeholder() {
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    for seed in [1, 2] {
        support::record_small(&logs.join(format!("d{seed}.mcap")), seed, 6);
    }
    let template =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("graphs/augment.toml"))
            .unwrap()
            .replace("../fixtures/push_demo.mcap", "placeholder/not-there.mcap");
    let graph = dir.path().join("template.toml");
    std::fs::write(&graph, template).unwrap();
    // A plain run of the template names its missing placeholder...
    let plain = dmdflow().arg("check").arg(&graph).output().unwrap();
    assert_eq!(plain.status.code(), Some(2));
    assert!(
        support::output_text(&plain).contains("not-there.mcap"),
        "{}",
        support::output_text(&plain)
    );
    // ...a bulk run checks the graph as it runs, with the inputs in its place.
    let bulk = dmdflow()
        .args(["--quiet", "run"])
        .arg(&graph)
        .arg("--inputs")
        .arg(format!("{}/*.mcap", logs.display()))
        .arg("--out")
        .arg(dir.path().join("out"))
        .output()
        .unwrap();
    assert_eq!(
        bulk.status.code(),
        Some(0),
        "{}",
        support::output_text(&bulk)
    );
    assert!(dir.path().join("out/d1/index.jsonl").is_file());
}

/// Rewrites a recorder log with the JPEG of frame `cut` cut in half: the MCAP stays well
/// formed, the image does not.
fn cut_one_jpeg(log: &Path, out: &Path, cut: usize) {
    let options = ReadOptions {
        topics: ["/camera/image", "/camera/pose", "/camera/calibration"]
            .map(String::from)
            .to_vec(),
        ..ReadOptions::default()
    };
    let mut writer = LogWriter::create(out).unwrap();
    let mut images = 0;
    for m in LogReader::open(log, &options).unwrap() {
        let m = m.unwrap();
        let mut message = m.message.unwrap();
        if let Message::CompressedImage(i) = &mut message {
            if images == cut {
                i.data.truncate(i.data.len() / 2);
            }
            images += 1;
        }
        writer
            .write(&m.topic, &message, m.log_time_nanos, m.publish_time_nanos)
            .unwrap();
    }
    writer.commit().unwrap();
}

#[test]
fn a_jpeg_cut_in_half_inside_a_well_formed_log_is_a_decode_error_never_a_sample() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("whole.mcap");
    support::record_small(&log, 7, 8);
    let damaged = dir.path().join("damaged.mcap");
    cut_one_jpeg(&log, &damaged, 3);
    let out = dir.path().join("labels.jsonl");
    let g = label_graph(
        &damaged,
        "",
        "",
        "every_n = 2\nsamples = 1",
        "k = 1\nmin_motion = 0.0",
        &out,
    );
    let (run, samples) = run_graph(dir.path(), &g, &out);
    let said = support::output_text(&run);
    assert_eq!(run.status.code(), Some(1), "{said}");
    assert!(
        said.contains("damaged.mcap frame 3 (topic /camera/image"),
        "{said}"
    );
    assert!(said.contains("Jpeg"), "{said}");
    assert!(samples.is_empty(), "a failed run keeps no output");

    let g = label_graph(
        &damaged,
        "on_error = \"skip\"",
        "",
        "every_n = 2\nsamples = 1",
        "k = 1\nmin_motion = 0.0",
        &out,
    );
    let (run, samples) = run_graph(dir.path(), &g, &out);
    let said = support::output_text(&run);
    assert_eq!(run.status.code(), Some(3), "a counted skip: {said}");
    assert!(said.contains("1 x undecodable"), "{said}");
    assert!(!samples.is_empty());
    assert!(
        samples.iter().all(|s| s["frame"] != 3),
        "the damaged frame became a sample"
    );
}

/// The recorder's scene seen through a GoPro-like fisheye (the reference's Kannala-Brandt
/// coefficients at 320 x 240).
/// The test's fisheye: the GoPro's coefficients (the reference's calibration), at 960 x 720
/// with f = 330 px, three times the focal length of the 360 x 360, 69 degree view it is
/// rectified to, as the GoPro's 797 px is of the reference's 262 px.
fn fisheye() -> KannalaBrandt {
    KannalaBrandt {
        fx: 330.0,
        fy: 330.0,
        cx: 480.0,
        cy: 360.0,
        k: [-0.021_961_18, -0.018_959_72, 0.001_693_88, -0.000_168_07],
    }
}

/// The fisheye image size of `fisheye()`.
const FISHEYE_SIZE: (u32, u32) = (960, 720);

/// PSNR of two RGB8 images over the pixels where `valid` is set and the truth is not sky.
fn psnr_valid(a: &[u8], truth: &[u8], valid: &[bool]) -> f64 {
    let sky = dmdflow::sim::SKY_COLOUR;
    let mask: Vec<bool> = valid
        .iter()
        .enumerate()
        .map(|(p, v)| *v && truth[p * 3..p * 3 + 3] != sky)
        .collect();
    dmdflow::augment::warp::psnr(a, truth, &mask)
}

#[test]
fn a_rectified_fisheye_rendering_matches_the_pinhole_rendering_of_the_scene() {
    let (scene, demo) = record::episode(&RecordOptions {
        out: PathBuf::new(),
        seed: 0,
        width: 320,
        height: 240,
        jpeg_quality: 90,
        play_steps: None,
        expert: ExpertOptions::default(),
        scene: Default::default(),
        depth: false,
    })
    .unwrap();
    let cam = fisheye();
    let out = rectified_pinhole(360, 360, [69.0, 69.0]);
    let map = RectifyMap::new(&cam, FISHEYE_SIZE.0, FISHEYE_SIZE.1, out);
    assert_eq!(
        map.valid_count(),
        360 * 360,
        "69 degrees lie inside the fisheye image"
    );
    // Measured as the pinhole pipeline's warp is (tests/it/augment_graph.rs,
    // schemas/conventions.md): on the planar scene (the puck out of view), and with the
    // (off-plane) puck in view and its pixels masked.
    let mut planar = scene.clone();
    planar.puck.center_xy = [5.0, 5.0];
    let (mut worst_planar, mut worst_with_puck) = (f64::INFINITY, f64::INFINITY);
    for frame in demo.frames.iter().step_by(40) {
        let mut with_puck = scene.clone();
        with_puck.puck.center_xy = frame.puck_xy;
        for (scene, worst) in [
            (&planar, &mut worst_planar),
            (&with_puck, &mut worst_with_puck),
        ] {
            let fish = render_fisheye(scene, &frame.world_from_camera, &cam, FISHEYE_SIZE);
            let rectified = map.apply(&fish);
            let truth = render(scene, &frame.world_from_camera, &out);
            *worst = worst.min(psnr_off_puck(&rectified, &truth));
        }
    }
    eprintln!(
        "rectified fisheye vs pinhole rendering: worst PSNR {worst_planar:.1} dB on the plane, {worst_with_puck:.1} dB with the puck masked"
    );
    assert!(worst_planar > PINHOLE_PLANAR_PSNR_DB, "{worst_planar} dB");
    assert!(
        worst_with_puck > PINHOLE_PUCK_MASKED_PSNR_DB,
        "{worst_with_puck} dB"
    );
}

/// The pinhole pipeline's thresholds (the warp's, `tests/it/augment_graph.rs`): bilinear
/// resampling of the recorder's texture on the plane, and with the puck's pixels masked.
const PINHOLE_PLANAR_PSNR_DB: f64 = 40.0;
const PINHOLE_PUCK_MASKED_PSNR_DB: f64 = 33.0;

/// PSNR over the pixels that show neither sky nor the puck in either image.
fn psnr_off_puck(view: &[u8], truth: &[u8]) -> f64 {
    let puck = dmdflow::sim::PUCK_COLOUR;
    let valid: Vec<bool> = (0..view.len() / 3)
        .map(|p| truth[p * 3..p * 3 + 3] != puck[..] && view[p * 3..p * 3 + 3] != puck[..])
        .collect();
    psnr_valid(view, truth, &valid)
}

/// A reference-layout folder of fisheye renderings of the recorder's push, imported with
/// the fisheye calibration: the scene and the imported log.
fn imported_fisheye_log(dir: &Path) -> (Scene, PathBuf) {
    let options = RecordOptions {
        out: PathBuf::new(),
        seed: 1,
        width: 320,
        height: 240,
        jpeg_quality: 95,
        play_steps: None,
        expert: ExpertOptions::default(),
        scene: Default::default(),
        depth: false,
    };
    let (scene, demo) = record::episode(&options).unwrap();
    let cam = fisheye();
    let frames: Vec<reference_layout::LogFrame> = demo
        .frames
        .iter()
        .take(40)
        .map(|f| {
            let rgb = render_fisheye(&scene, &f.world_from_camera, &cam, FISHEYE_SIZE);
            let (w, h) = FISHEYE_SIZE;
            reference_layout::LogFrame {
                stamp_nanos: f.stamp_nanos,
                jpeg: dmdflow::sim::encode_jpeg(&rgb, w, h, 95).unwrap(),
                world_from_camera: f.world_from_camera,
            }
        })
        .collect();
    let folder = dir.join("fisheye_demo");
    reference_layout::write(&frames, &folder, Layout::OrbSlamCsv, &BTreeSet::new());
    let imported = dir.join("imported");
    let d = cam.k.map(|v| v.to_string()).join(",");
    // `--intrinsics` is the K OpenCV would calibrate for this camera: pixel centres at
    // integers, so the principal point half a pixel nearer the origin than `cam`'s.
    let [cx, cy] = principal_point_to_integer_centred([cam.cx, cam.cy]);
    let k = format!("{},{},{cx},{cy}", cam.fx, cam.fy);
    let run = dmdflow()
        .args(["import", "reference"])
        .arg(&folder)
        .arg("--out")
        .arg(&imported)
        // `=`: the coefficients start with a minus sign, which would read as a flag.
        .args([
            "--intrinsics",
            &k,
            &format!("--fisheye={d}"),
            "--min-valid",
            "1",
        ])
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", support::output_text(&run));
    (scene, imported.join("fisheye_demo.mcap"))
}

#[test]
fn a_fisheye_log_converts_to_rectified_views_with_their_intrinsics_carried_through() {
    let dir = tempfile::tempdir().unwrap();
    let (scene, log) = imported_fisheye_log(dir.path());
    let out = dir.path().join("labels.jsonl");
    // Rectified to the reference's 360 x 360 at 69 degrees, then resized to 128 x 128.
    let g = label_graph(
        &log,
        &format!(
            "fisheye_calibration = \"{}\"\nresize = [128, 128]",
            log.display()
        ),
        "",
        "every_n = 5\nsamples = 1\ninclude_real = true",
        "k = 1\nmin_motion = 0.0",
        &out,
    );
    let (run, samples) = run_graph(dir.path(), &g, &out);
    assert!(run.status.success(), "{}", support::output_text(&run));
    let want = rectified_pinhole(360, 360, [69.0, 69.0]);
    let k: Intrinsics = serde_json::from_value(samples[0]["intrinsics"].clone()).unwrap();
    let scale = 128.0 / 360.0;
    assert!(
        (k.fx - want.fx * scale).abs() < 1e-9 && (k.cx - want.cx * scale).abs() < 1e-9,
        "{k:?}"
    );
    assert_eq!((k.width, k.height), (128, 128));

    // The real views, rectified from the fisheye JPEGs, against the pinhole rendering of the
    // same pose with the intrinsics they carry.
    let shards = dir.path().join("shards");
    let g = label_graph(
        &log,
        &format!("fisheye_calibration = \"{}\"", log.display()),
        "",
        "every_n = 1000\nsamples = 0",
        "k = 1\nmin_motion = 0.0",
        &out,
    )
    .replace(
        "op = \"frame-log\"",
        &format!(
            "op = \"shard-write\"\nimage = \"png\"\npath = \"{}\"",
            shards.display()
        ),
    )
    .replace(
        &format!("path = \"{}\"\ninputs.frames", out.display()),
        "inputs.samples",
    );
    let (run, _) = run_graph(dir.path(), &g, &out);
    assert!(run.status.success(), "{}", support::output_text(&run));
    let mut checked = 0;
    let mut worst = f64::INFINITY;
    for (json, png) in shard_samples(&shards) {
        let k: Intrinsics = serde_json::from_value(json["intrinsics"].clone()).unwrap();
        let world_from_camera = pose(&json["world_from_camera"]);
        let truth = render(&scene, &world_from_camera, &k);
        let view = image::load_from_memory(&png)
            .unwrap()
            .into_rgb8()
            .into_raw();
        assert_eq!((k.width, k.height), (360, 360));
        worst = worst.min(psnr_off_puck(&view, &truth));
        checked += 1;
    }
    eprintln!(
        "fisheye log: {checked} rectified views, worst PSNR {worst:.1} dB against the scene (puck masked)"
    );
    assert!(checked >= 39, "{checked}");
    // JPEG and all, within the pinhole pipeline's threshold for the puck-masked scene.
    assert!(worst > PINHOLE_PUCK_MASKED_PSNR_DB, "{worst} dB");
}

/// (sample JSON, view image bytes) of every sample in a shard folder.
fn shard_samples(dir: &Path) -> Vec<(serde_json::Value, Vec<u8>)> {
    use std::io::Read;
    let mut shards: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "tar"))
        .collect();
    shards.sort();
    let mut files = BTreeMap::<String, Vec<u8>>::new();
    for shard in shards {
        let mut archive = tar::Archive::new(std::fs::File::open(shard).unwrap());
        for entry in archive.entries().unwrap() {
            let mut entry = entry.unwrap();
            let name = entry.path().unwrap().to_string_lossy().into_owned();
            let mut bytes = Vec::new();
            entry.read_to_end(&mut bytes).unwrap();
            files.insert(name, bytes);
        }
    }
    files
        .iter()
        .filter_map(|(name, bytes)| {
            let key = name.strip_suffix(".json")?;
            let view = files.get(&format!("{key}.png"))?;
            Some((serde_json::from_slice(bytes).unwrap(), view.clone()))
        })
        .collect()
}
