//! The augmentation graph on recorder logs: labels against the recorder's own poses, the
//! warp against the recorder's rendering of the perturbed camera, byte-identical shards
//! whatever the thread count, and shards as Python's `webdataset` reads them.

use crate::support;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use dmdflow::augment::label::{relative, rotation_vector, view_from_target};
use dmdflow::augment::perturb::{self, METRIC_MAGNITUDE_M, PerturbationRanges, TaskPreset};
use dmdflow::augment::warp::{Plane, psnr, warp};
use dmdflow::frame::Intrinsics;
use dmdflow::graph::{self, Override};
use dmdflow::operator::Outcome;
use dmdflow::runtime::{RunOptions, RunReport, run};
use dmdflow::sim::record::{self, RecordOptions};
use dmdflow::sim::{ExpertOptions, PUCK_COLOUR, Scene, render};
use nalgebra::Isometry3;

fn record_log(dir: &Path, seed: u64) -> (PathBuf, Scene, Vec<dmdflow::sim::DemoFrame>) {
    let out = dir.join(format!("demo{seed}.mcap"));
    let options = RecordOptions {
        out: out.clone(),
        seed,
        width: 320,
        height: 240,
        jpeg_quality: 95,
        play_steps: None,
        expert: ExpertOptions::default(),
        scene: Default::default(),
        depth: false,
    };
    record::record(&options).unwrap();
    let (scene, demo) = record::episode(&options).unwrap();
    (out, scene, demo.frames)
}

fn augment(extra: &[&str]) -> (graph::Graph, Vec<Override>) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("graphs/augment.toml");
    let overrides: Vec<Override> = extra.iter().map(|s| Override::parse(s).unwrap()).collect();
    (
        graph::load(&path, &overrides).unwrap_or_else(|r| panic!("{r}")),
        overrides,
    )
}

fn run_augment(extra: &[&str]) -> RunReport {
    let (g, _) = augment(extra);
    let report = run(&g, RunOptions::default()).unwrap();
    assert_eq!(report.outcome, Outcome::Complete, "{:?}", report.failure);
    assert!(!report.lost_data(), "{}", report.render_table());
    report
}

fn read_index(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("index.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn arr(v: &serde_json::Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < tol)
}

/// Labels of the frame-log of a labeled run, keyed by sample key.
fn labeled_with_report(
    dir: &Path,
    log: &Path,
    label: &[&str],
    perturb: &[&str],
) -> (BTreeMap<String, serde_json::Value>, RunReport) {
    let frames = dir.join("labels.jsonl");
    let mut text = format!(
        "[graph]\nseed = 11\n\
         [nodes.log]\nop = \"mcap-source\"\npaths = [\"{}\"]\ntopics = [\"/camera/image\", \"/camera/pose\", \"/camera/calibration\"]\n\
         [nodes.decode]\nop = \"decode\"\ncrop_square = true\nresize = [64, 64]\ninputs.compressed = \"log.images\"\n\
         [nodes.join]\nop = \"pose-join\"\ninputs.images = \"decode.image\"\ninputs.poses = \"log.poses\"\ninputs.calibration = \"log.calibration\"\n\
         [nodes.perturb]\nop = \"perturb-sample\"\ninputs.posed = \"join.posed\"\n{}\n\
         [nodes.synth]\nop = \"synthesize\"\ninputs.views = \"perturb.views\"\n\
         [nodes.label]\nop = \"label\"\ninputs.views = \"synth.images\"\n{}\n\
         [nodes.out]\nop = \"frame-log\"\npath = \"{}\"\ninputs.frames = \"label.samples\"\n",
        log.display(),
        perturb.join("\n"),
        label.join("\n"),
        frames.display()
    );
    text.push('\n');
    let g = graph::validate("t.toml", &text, &dir.join("t.toml"), &[])
        .unwrap_or_else(|r| panic!("{r}"));
    let report = run(&g, RunOptions::default()).unwrap();
    assert_eq!(report.outcome, Outcome::Complete, "{:?}", report.failure);
    let samples = std::fs::read_to_string(&frames)
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (v["key"].as_str().unwrap().to_owned(), v)
        })
        .collect();
    (samples, report)
}

fn labeled(
    dir: &Path,
    log: &Path,
    label: &[&str],
    perturb: &[&str],
) -> BTreeMap<String, serde_json::Value> {
    labeled_with_report(dir, log, label, perturb).0
}

#[test]
#[allow(
    clippy::too_many_lines,
    reason = "one end-to-end scenario, read top to bottom"
)]
fn labels_equal_the_ground_truth_from_the_recorder_poses() {
    let dir = tempfile::tempdir().unwrap();
    let (log, _, truth) = record_log(dir.path(), 4);
    let n = truth.len() as u64;
    let name = log.file_name().unwrap().to_str().unwrap().to_owned();
    let steps: Vec<Isometry3<f64>> = truth.iter().map(|f| f.world_from_camera).collect();
    // The recorder's frames are regular: s is the largest step between adjacent frames.
    let s = steps
        .windows(2)
        .map(|w| (w[1].translation.vector - w[0].translation.vector).norm())
        .fold(0.0f64, f64::max);
    let cases: [(&str, &[&str], &[&str]); 4] = [
        (
            "3-DoF metric",
            &["k = 3", "min_motion = 0.0", "min_motion_deg = 0.0"],
            // Push's own magnitudes are relative (the reference's COLMAP data); metric here.
            &[
                "preset = \"push\"",
                "scale = \"metric\"",
                "every_n = 4",
                "samples = 2",
            ],
        ),
        (
            "6-DoF metric",
            &[
                "k = 2",
                "dof = \"full\"",
                "min_motion = 0.0",
                "min_motion_deg = 0.0",
            ],
            &["preset = \"stack\"", "every_n = 5", "samples = 2"],
        ),
        (
            "3-DoF unit (scale-less)",
            &[
                "k = 3",
                "units = \"unit\"",
                "min_motion = 0.0",
                "min_motion_deg = 0.0",
            ],
            // No scale: push's preset samples [0.2 s, s], as the reference's push data.
            &["preset = \"push\"", "every_n = 6", "samples = 1"],
        ),
        (
            "6-DoF trajectory-scale",
            &[
                "k = 4",
                "dof = \"full\"",
                "units = \"trajectory-scale\"",
                "min_motion = 0.0",
                "min_motion_deg = 0.0",
            ],
            &[
                "preset = \"pour\"",
                "scale = \"relative\"",
                "every_n = 7",
                "samples = 2",
            ],
        ),
    ];
    for (what, label, perturb_params) in cases {
        let samples = labeled(dir.path(), &log, label, perturb_params);
        let k: u64 = label[0].trim_start_matches("k = ").parse().unwrap();
        let every: u64 = perturb_params
            .iter()
            .find_map(|p| p.strip_prefix("every_n = "))
            .unwrap()
            .parse()
            .unwrap();
        let per: u32 = perturb_params
            .iter()
            .find_map(|p| p.strip_prefix("samples = "))
            .unwrap()
            .parse()
            .unwrap();
        let preset = if perturb_params[0].contains("stack") {
            TaskPreset::Stack
        } else if perturb_params[0].contains("pour") {
            TaskPreset::Pour
        } else {
            TaskPreset::Push
        };
        // An explicit scale wins; else the preset's own (push relative, the others metric).
        let relative_scale = if perturb_params.iter().any(|p| p.contains("\"relative\"")) {
            true
        } else if perturb_params.iter().any(|p| p.contains("\"metric\"")) {
            false
        } else {
            preset.magnitude().1
        };
        let ranges = PerturbationRanges {
            magnitude: if relative_scale {
                perturb::RELATIVE_MAGNITUDE
            } else {
                METRIC_MAGNITUDE_M
            },
            relative: relative_scale,
            rotation_deg: preset.rotation_deg(),
        };
        let full = label.iter().any(|l| l.contains("full"));
        let mut expected_count = 0;
        for t in 0..n {
            let views: Vec<(String, Option<Isometry3<f64>>)> =
                std::iter::once((format!("demo4-{t:06}-real"), None))
                    .chain((0..per).filter(|_| t % every == 0).map(|i| {
                        (
                            format!("demo4-{t:06}-s{i}"),
                            Some(perturb::sample(
                                &ranges,
                                s,
                                &mut perturb::sample_rng(11, &name, t, i),
                            )),
                        )
                    }))
                    .collect();
            for (key, t_from_tilde) in views {
                // The t+k edge: frames with no t+k are dropped, not clamped.
                if t + k >= n {
                    assert!(
                        !samples.contains_key(&key),
                        "{what}: {key} has no frame t+{k} and must be dropped"
                    );
                    continue;
                }
                expected_count += 1;
                let got = samples
                    .get(&key)
                    .unwrap_or_else(|| panic!("{what}: {key} missing"));
                let t_from_target = relative(
                    &truth[t as usize].world_from_camera,
                    &truth[(t + k) as usize].world_from_camera,
                );
                let truth_label = view_from_target(&t_from_target, t_from_tilde.as_ref());
                let mut translation = truth_label.translation.vector;
                if label.iter().any(|l| l.contains("\"unit\"")) {
                    translation /= translation.norm();
                }
                if label.iter().any(|l| l.contains("trajectory-scale")) {
                    translation /= s;
                }
                assert!(
                    close(
                        &arr(&got["label"]["translation"]),
                        translation.as_slice(),
                        1e-9
                    ),
                    "{what} {key}: {} vs {translation:?}",
                    got["label"]["translation"]
                );
                if full {
                    assert!(
                        close(
                            &arr(&got["label"]["rotation"]),
                            &rotation_vector(&truth_label),
                            1e-9
                        ),
                        "{what} {key}"
                    );
                } else {
                    assert!(
                        got["label"]["rotation"].is_null(),
                        "{what}: 3-DoF has no rotation label"
                    );
                }
                assert_eq!(got["target_frame"], t + k);
            }
        }
        assert_eq!(samples.len(), expected_count, "{what}");
    }
}

#[test]
fn near_static_frames_are_filtered_and_reported_without_counting_as_loss() {
    let dir = tempfile::tempdir().unwrap();
    let (log, _, truth) = record_log(dir.path(), 4);
    let n = truth.len() as u64;
    // A 5 cm threshold over k = 1 (1 cm steps) filters every synthesized view whose source
    // does not also turn by a degree or more; real views are never filtered for it.
    let (samples, report) = labeled_with_report(
        dir.path(),
        &log,
        &["k = 1", "min_motion = 0.05", "min_motion_deg = 1.0"],
        &["every_n = 1", "samples = 1"],
    );
    // perturb-sample leaves out, by label's rule, the views label would drop, and counts them.
    let node = |name: &str| report.nodes.iter().find(|n| n.node == name).unwrap();
    let (perturb, label) = (node("perturb"), node("label"));
    let statics = perturb.filtered["static-frame"] as usize;
    assert!(statics >= 10, "{statics}");
    assert!(label.filtered.is_empty(), "{:?}", label.filtered);
    assert_eq!(label.items_in as usize, samples.len());
    // Every view but the last frame's (no t+1) is either labeled or filtered as static, and
    // every real view with a t+1 is labeled: the filter is for synthesized views only.
    assert_eq!(
        samples.len() + statics + perturb.filtered["no-target-frame"] as usize,
        2 * perturb.items_in as usize
    );
    let real = samples.keys().filter(|k| k.ends_with("-real")).count();
    assert_eq!(real, n as usize - 1, "a real view was filtered as static");
    assert_eq!(statics + (samples.len() - real), n as usize - 1);
    assert!(samples.values().all(|s| s["label"]["rotation"].is_null()));
    assert!(!report.lost_data(), "configured filtering is not data loss");
}

/// The warp against the recorder's own rendering of the perturbed camera.
#[test]
fn warp_matches_the_recorder_rendering_of_the_perturbed_camera() {
    let dir = tempfile::tempdir().unwrap();
    let (_, scene, truth) = record_log(dir.path(), 6);
    let k = Intrinsics {
        fx: 260.0 * 256.0 / 240.0,
        fy: 260.0 * 256.0 / 240.0,
        cx: 128.0,
        cy: 128.0,
        width: 256,
        height: 256,
    };
    let table = Plane::from_coefficients([0.0, 0.0, 1.0, 0.0]).unwrap();
    let mut planar = scene.clone();
    planar.puck.center_xy = [5.0, 5.0]; // out of every view: the scene is exactly the plane
    for preset in [TaskPreset::Push, TaskPreset::Stack, TaskPreset::Pour] {
        let ranges = PerturbationRanges {
            magnitude: METRIC_MAGNITUDE_M,
            relative: false,
            rotation_deg: preset.rotation_deg(),
        };
        let mut worst_planar = f64::INFINITY;
        let mut worst_with_puck = f64::INFINITY;
        for (t, frame) in truth.iter().enumerate().step_by(15) {
            let t_from_tilde = perturb::sample(
                &ranges,
                0.0,
                &mut perturb::sample_rng(0, "warp", t as u64, 0),
            );
            let world_from_tilde = frame.world_from_camera * t_from_tilde;
            let plane_in_t = table.in_frame(&frame.world_from_camera);
            for (scene, worst) in [
                (&planar, &mut worst_planar),
                (&scene.clone(), &mut worst_with_puck),
            ] {
                let mut scene = scene.clone();
                if scene.puck.center_xy != [5.0, 5.0] {
                    scene.puck.center_xy = frame.puck_xy;
                }
                let source = render(&scene, &frame.world_from_camera, &k);
                let truth_image = render(&scene, &world_from_tilde, &k);
                let warped = warp(&source, &k, &t_from_tilde, &plane_in_t);
                // Off-plane pixels (the puck in either view) are outside the warp's model.
                let mask: Vec<bool> = (0..warped.valid.len())
                    .map(|p| {
                        warped.valid[p] == 1
                            && truth_image[p * 3..p * 3 + 3] != PUCK_COLOUR[..]
                            && warped.rgb[p * 3..p * 3 + 3] != PUCK_COLOUR[..]
                    })
                    .collect();
                let quality = psnr(&warped.rgb, &truth_image, &mask);
                *worst = worst.min(quality);
                assert!(
                    warped.valid_count as f64 > 0.4 * warped.valid.len() as f64,
                    "{preset:?} frame {t}: {} valid of {}",
                    warped.valid_count,
                    warped.valid.len()
                );
            }
        }
        println!(
            "{preset:?}: worst PSNR {worst_planar:.1} dB on the plane, {worst_with_puck:.1} dB with the puck masked"
        );
        assert!(
            worst_planar > WARP_PSNR_DB,
            "{preset:?}: {worst_planar:.1} dB"
        );
        assert!(
            worst_with_puck > WARP_PSNR_DB - 7.0,
            "{preset:?}: {worst_with_puck:.1} dB"
        );
    }
}

/// The warp's stated quality on valid pixels, for perturbations in the preset ranges: above
/// 40 dB where the scene is the plane (bilinear resampling of the recorder's texture), above
/// 33 dB with the (off-plane) puck in view and its pixels masked (its shadowless edges and
/// the table it hides are outside a plane's model).
const WARP_PSNR_DB: f64 = 40.0;

/// The augmentation graph's text with `extra` appended (its paths resolve as the file's do).
fn augment_with(extra: &str, overrides: &[&str]) -> graph::Graph {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("graphs/augment.toml");
    let text = std::fs::read_to_string(&path).unwrap() + extra;
    let overrides: Vec<Override> = overrides
        .iter()
        .map(|s| Override::parse(s).unwrap())
        .collect();
    graph::validate("augment.toml", &text, &path, &overrides).unwrap_or_else(|r| panic!("{r}"))
}

#[test]
fn views_label_would_drop_are_never_synthesized_and_the_counts_stay() {
    let dir = tempfile::tempdir().unwrap();
    // Below 2 cm of motion to t+3 whatever the turn is static: most of the fixture's frames.
    // The filter is for synthesized views only, so three of them for every frame.
    let strict = [
        "label.min_motion=0.02",
        "label.min_motion_deg=90.0",
        "perturb.every_n=1",
        "perturb.samples=3",
    ];
    let run_to = |out: &Path, extra: &str| {
        let mut overrides = vec![format!("shards.path={}", out.display())];
        overrides.extend(strict.iter().map(|s| (*s).to_owned()));
        let overrides: Vec<&str> = overrides.iter().map(String::as_str).collect();
        let g = augment_with(extra, &overrides);
        let report = run(&g, RunOptions::default()).unwrap();
        assert_eq!(report.outcome, Outcome::Complete, "{:?}", report.failure);
        assert!(!report.lost_data(), "{}", report.render_table());
        report
    };
    let pruned = run_to(&dir.path().join("pruned"), "");
    // A second consumer of the synthesized views: every view must then be made, and label
    // drops what it drops itself.
    let watched = run_to(
        &dir.path().join("watched"),
        "\n[nodes.watch]\nop = \"discard\"\ninputs.frames = \"synth.images\"\n",
    );
    let node = |r: &RunReport, name: &str| r.nodes.iter().find(|n| n.node == name).unwrap().clone();
    let (perturb, synth, label) = (
        node(&pruned, "perturb"),
        node(&pruned, "synth"),
        node(&pruned, "label"),
    );
    let dropped: u64 = perturb.filtered.values().sum();
    let all_views = perturb.items_out + dropped;
    assert!(
        dropped * 2 > all_views,
        "label drops most views: {dropped} of {all_views}"
    );
    // Only the views label keeps are synthesized, and label drops none.
    assert_eq!(synth.items_in, label.items_out);
    assert!(label.filtered.is_empty(), "{:?}", label.filtered);
    // The same drops, by reason, as label makes when it sees every view.
    let (w_perturb, w_synth, w_label) = (
        node(&watched, "perturb"),
        node(&watched, "synth"),
        node(&watched, "label"),
    );
    assert!(w_perturb.filtered.is_empty(), "{:?}", w_perturb.filtered);
    assert_eq!(w_synth.items_in, all_views);
    assert_eq!(w_label.filtered, perturb.filtered);
    assert_eq!(w_label.items_out, label.items_out);
    // And the very same shards (the manifests differ in the graph they record).
    let shards = |d: &str| {
        let mut f = files_of(&dir.path().join(d));
        f.remove("manifest.json");
        f
    };
    assert!(
        shards("pruned") == shards("watched"),
        "pruning changed the shards"
    );
}

/// Every file of a shard folder, the manifest included (the worker count is a run setting,
/// not part of the graph the manifest records) with the folder's own path, which it records
/// as `shards.path`, replaced by `OUT`.
fn files_of(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .map(|p| {
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            let mut bytes = std::fs::read(&p).unwrap();
            if name == "manifest.json" {
                let text = String::from_utf8(bytes).unwrap();
                bytes = text.replace(&dir.display().to_string(), "OUT").into_bytes();
            }
            (name, bytes)
        })
        .collect()
}

#[test]
fn shards_are_byte_identical_across_runs_and_worker_counts() {
    let dir = tempfile::tempdir().unwrap();
    let mut outputs = Vec::new();
    // One worker per node; every core; more workers than cores (items come back out of
    // order more often); one worker again; and a node's own setting over the graph's.
    let settings = [
        "graph.workers=1",
        "graph.workers=0",
        "graph.workers=5",
        "graph.workers=1",
        "synth.workers=3",
    ];
    for (i, workers) in settings.iter().enumerate() {
        let out = dir.path().join(format!("run{i}"));
        let report = run_augment(&[
            &format!("shards.path={}", out.display()),
            workers,
            "shards.samples_per_shard=50",
        ]);
        let ran_on = |node: &str| {
            report
                .nodes
                .iter()
                .find(|n| n.node == node)
                .unwrap()
                .workers
        };
        let expected = match *workers {
            "graph.workers=1" => 1,
            "graph.workers=5" => 5,
            "synth.workers=3" => 3,
            _ => std::thread::available_parallelism().unwrap().get().min(16),
        };
        let node = if i == 4 { "synth" } else { "decode" };
        assert_eq!(ran_on(node), expected, "{workers}");
        if i < 4 {
            for per_frame in ["decode", "synth", "label", "shards"] {
                assert_eq!(ran_on(per_frame), expected, "{workers}: {per_frame}");
            }
            // Sequential operators run on their one thread whatever the setting.
            assert_eq!(ran_on("perturb"), 1);
        }
        outputs.push(files_of(&out));
    }
    assert!(outputs[0].len() > 3, "{:?}", outputs[0].keys());
    for (i, other) in outputs.iter().enumerate().skip(1) {
        assert!(
            outputs[0] == *other,
            "{} and {} give different shards",
            settings[0],
            settings[i]
        );
    }
}

#[test]
fn webdataset_reads_the_shards_with_the_manifest_count_and_index_labels() {
    let python = support::python();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("shards");
    let report = run_augment(&[
        &format!("shards.path={}", out.display()),
        "shards.samples_per_shard=64",
    ]);
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
    let index = read_index(&out);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/read_shards.py");
    let result = Command::new(&python)
        .arg(&script)
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        result.status.success(),
        "{}",
        String::from_utf8_lossy(&result.stderr)
    );
    let read: serde_json::Value = serde_json::from_slice(&result.stdout).unwrap();
    assert_eq!(read["samples"], manifest["samples"]);
    assert_eq!(manifest["samples"].as_u64().unwrap(), index.len() as u64);
    assert_eq!(
        index.len() as u64,
        report
            .nodes
            .iter()
            .find(|n| n.node == "shards")
            .unwrap()
            .items_in
    );
    for entry in &index {
        let key = entry["key"].as_str().unwrap();
        assert!(
            close(
                &arr(&read["labels"][key]),
                &arr(&entry["label"]["translation"]),
                1e-12
            ),
            "{key}"
        );
    }
    // The manifest records the graph that made the shards and what it counted.
    assert_eq!(manifest["extra"]["graph"]["name"], "augment");
    let counts = &manifest["extra"]["counts"];
    assert_eq!(
        counts["real"].as_u64().unwrap() + counts["synthesized"].as_u64().unwrap(),
        index.len() as u64
    );
}

#[test]
fn a_failed_rerun_keeps_the_previous_shards_and_a_complete_one_replaces_them() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("shards");
    run_augment(&[&format!("shards.path={}", out.display())]);
    let before = files_of(&out);
    // A rerun that fails half way (a corrupt frame) must leave the previous run untouched.
    let bad = dir.path().join("bad.mcap");
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/push_demo.mcap");
    let mut w = dmdflow::mcapio::LogWriter::create(&bad).unwrap();
    for m in dmdflow::mcapio::LogReader::open(&fixture, &Default::default()).unwrap() {
        let m = m.unwrap();
        let mut message = m.message.unwrap();
        if let dmdflow::codecs::Message::CompressedImage(c) = &mut message
            && m.sequence == 50
        {
            c.data.truncate(100);
        }
        w.write(&m.topic, &message, m.log_time_nanos, m.publish_time_nanos)
            .unwrap();
    }
    w.commit().unwrap();
    let (g, _) = augment(&[
        &format!("shards.path={}", out.display()),
        &format!("log.paths=[\"{}\"]", bad.display()),
    ]);
    let report = run(&g, RunOptions::default()).unwrap();
    assert_eq!(report.outcome, Outcome::Failed);
    assert_eq!(files_of(&out), before);
    assert!(
        !dir.path().join("shards.partial").exists(),
        "the failed run's staging folder is removed"
    );
    // A different complete run replaces the folder.
    run_augment(&[
        &format!("shards.path={}", out.display()),
        "perturb.samples=1",
    ]);
    assert_ne!(files_of(&out), before);
}

#[test]
fn nvs_pairs_follow_the_pairing_rules() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pairs");
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("graphs/nvs-pairs.toml");
    let g = graph::load(
        &path,
        &[Override::parse(&format!("shards.path={}", out.display())).unwrap()],
    )
    .unwrap();
    let report = run(&g, RunOptions::default()).unwrap();
    assert_eq!(report.outcome, Outcome::Complete);
    let index = read_index(&out);
    assert!(!index.is_empty());
    for entry in &index {
        let (a, b) = (
            entry["frame_a"].as_u64().unwrap(),
            entry["frame_b"].as_u64().unwrap(),
        );
        let gap = a.abs_diff(b);
        assert!(
            (15..=60).contains(&gap),
            "{a} and {b} are {gap} frames apart"
        );
    }
    // Every frame with a partner 15-60 frames away gets one pair: 147 frames, all but none.
    assert_eq!(index.len(), 147);
}

/// Every `KEY.json` of the pair shards in `dir`.
fn pair_records(dir: &Path) -> Vec<serde_json::Value> {
    let mut records = Vec::new();
    for (name, data) in files_of(dir) {
        if !name.ends_with(".tar") {
            continue;
        }
        let mut archive = tar::Archive::new(&data[..]);
        for entry in archive.entries().unwrap() {
            let mut entry = entry.unwrap();
            if entry.path().unwrap().to_string_lossy().ends_with(".json") {
                records.push(serde_json::from_reader(&mut entry).unwrap());
            }
        }
    }
    records
}

#[test]
fn nvs_pairs_offer_every_allowed_pair_in_the_trajectory_scale() {
    let dir = tempfile::tempdir().unwrap();
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("graphs/nvs-pairs.toml");
    let pairs = |units: &str| {
        let out = dir.path().join(units);
        let sets = [
            format!("shards.path={}", out.display()),
            "pairs.selection=\"all\"".to_owned(),
            format!("pairs.units=\"{units}\""),
            "log.end_nanos=3000000000".to_owned(),
        ];
        let overrides: Vec<Override> = sets.iter().map(|s| Override::parse(s).unwrap()).collect();
        let report = run(
            &graph::load(&path, &overrides).unwrap(),
            RunOptions::default(),
        )
        .unwrap();
        assert_eq!(report.outcome, Outcome::Complete);
        let frames = report
            .nodes
            .iter()
            .find(|n| n.node == "pairs")
            .unwrap()
            .items_in;
        let mut records = pair_records(&out);
        records.sort_by_key(|r| r["key"].as_str().unwrap().to_owned());
        (frames, records)
    };
    let (frames, metric) = pairs("metric");
    let (_, scaled) = pairs("trajectory-scale");
    // Every ordered pair 15 to 60 frames apart (no gripper topic: one state).
    let allowed: usize = (0..frames)
        .map(|a| {
            (0..frames)
                .filter(|b| (15..=60).contains(&a.abs_diff(*b)))
                .count()
        })
        .sum();
    assert!(allowed > 0);
    assert_eq!(metric.len(), allowed);
    assert_eq!(scaled.len(), allowed);
    let s = scaled[0]["length_unit"].as_f64().unwrap();
    assert!(
        s > 0.0 && s < 0.1,
        "the fixture's largest step is a few cm: {s}"
    );
    for (m, r) in metric.iter().zip(&scaled) {
        assert_eq!(m["key"], r["key"]);
        assert_eq!(m["length_unit"].as_f64().unwrap(), 1.0);
        assert_eq!(
            r["length_unit"].as_f64().unwrap(),
            s,
            "one scale per trajectory"
        );
        let raw: Vec<f64> = arr(&r["a_from_b"]["translation"])
            .iter()
            .map(|v| v * s)
            .collect();
        assert!(
            close(&raw, &arr(&m["a_from_b"]["translation"]), 1e-12),
            "{m} {r}"
        );
        assert_eq!(
            m["a_from_b"]["rotation_xyzw"],
            r["a_from_b"]["rotation_xyzw"]
        );
    }
}

#[test]
fn shard_write_can_write_the_samples_as_an_mcap_log_for_viewing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("samples.mcap");
    let report = run_augment(&[
        &format!("shards.path={}", out.display()),
        "shards.format=\"mcap\"",
    ]);
    let samples = report
        .nodes
        .iter()
        .find(|n| n.node == "shards")
        .unwrap()
        .items_in;
    let mut topics: BTreeMap<String, u64> = BTreeMap::new();
    for m in dmdflow::mcapio::LogReader::open(&out, &Default::default()).unwrap() {
        let m = m.unwrap();
        assert!(m.message.is_ok());
        *topics.entry(m.topic.to_string()).or_default() += 1;
    }
    assert_eq!(
        topics.values().sum::<u64>(),
        2 * samples,
        "an image and a label per sample: {topics:?}"
    );
    assert_eq!(topics["/samples/real/image"], topics["/samples/real/label"]);
    assert!(
        topics.contains_key("/samples/synthesized/0/image")
            && topics.contains_key("/samples/synthesized/1/label"),
        "{topics:?}"
    );
}

/// The synthesized and real sample counts a shipped task graph writes on the fixture log.
fn task_counts(task: &str, out: &Path) -> (u64, u64) {
    let shards = out.join(task);
    let run = support::dmdflow()
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["--quiet", "run"])
        .arg(format!("graphs/task-{task}.toml"))
        .arg("--set")
        .arg(format!("shards.path={}", shards.display()))
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(0), "{}", support::output_text(&run));
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(shards.join("manifest.json")).unwrap())
            .unwrap();
    let counts = &manifest["extra"]["counts"];
    (
        counts["synthesized"].as_u64().unwrap(),
        counts["real"].as_u64().unwrap(),
    )
}

#[test]
fn the_task_graphs_synthesize_as_the_references_readme_recipes() {
    let tmp = tempfile::tempdir().unwrap();
    // Push (`--every_x_frame 1 --mult 1`): one view of every frame. Real views label toward
    // t+1 and synthesized ones toward t+3, so of the fixture's n frames n-1 are real samples
    // and n-3 synthesized.
    let (synthesized, real) = task_counts("push", tmp.path());
    let frames = real + 1;
    assert_eq!(
        synthesized,
        frames - 3,
        "push: {synthesized} views of {frames} frames"
    );
    // Stack, pour, hang (`--every_x_frame 10 --mult 1`): one view of frames 0, 10, 20, ...
    // where the label's horizon (30 frames at 59.94 fps: 5 at the fixture's 10 Hz) is in
    // the log.
    for task in ["stack", "pour", "hang"] {
        let (synthesized, _) = task_counts(task, tmp.path());
        let expected = (0..frames).step_by(10).filter(|k| k + 5 < frames).count() as u64;
        assert_eq!(synthesized, expected, "{task}: views of {frames} frames");
    }
}
