//! The simulator made fit for the learning loop: the exact `render` synthesizer against
//! direct renders and the real frames, its refusal of logs without a scene, observable and
//! wider evaluation starts, and lockstep `sim eval` with its JSON report.

use crate::support;
use support::dmdflow;

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::Command;

use dmdflow::frame::Intrinsics;
use dmdflow::sim::record::RecordedScene;
use dmdflow::sim::robot::{EVAL_START_SCALE, wilson_95};
use dmdflow::sim::{
    ExpertOptions, PUCK_COLOUR, Scene, StartSpread, TARGET_COLOUR, push_demo, render, start_pose,
};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn fixture() -> PathBuf {
    root().join("fixtures/push_demo.mcap")
}

/// Every sample of a webdataset shard folder: key -> (json, image bytes).
fn read_samples(dir: &Path) -> BTreeMap<String, (serde_json::Value, Vec<u8>)> {
    let mut json = BTreeMap::new();
    let mut images = BTreeMap::new();
    let mut shards: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "tar"))
        .collect();
    shards.sort();
    for shard in shards {
        let mut archive = tar::Archive::new(std::fs::File::open(&shard).unwrap());
        for entry in archive.entries().unwrap() {
            let mut entry = entry.unwrap();
            let name = entry.path().unwrap().to_string_lossy().into_owned();
            let mut bytes = Vec::new();
            entry.read_to_end(&mut bytes).unwrap();
            if let Some(key) = name.strip_suffix(".json") {
                json.insert(key.to_owned(), serde_json::from_slice(&bytes).unwrap());
            } else if let Some(key) = name.strip_suffix(".png")
                && !key.ends_with(".mask")
            {
                images.insert(key.to_owned(), bytes);
            }
        }
    }
    json.into_iter()
        .map(|(k, j)| {
            let image = images
                .remove(&k)
                .unwrap_or_else(|| panic!("no image for {k}"));
            (k, (j, image))
        })
        .collect()
}

fn pose(v: &serde_json::Value) -> Isometry3<f64> {
    let t: Vec<f64> = serde_json::from_value(v["translation"].clone()).unwrap();
    let q: Vec<f64> = serde_json::from_value(v["rotation_xyzw"].clone()).unwrap();
    Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::new_normalize(Quaternion::new(q[3], q[0], q[1], q[2])),
    )
}

fn run_ok(command: &mut Command) -> std::process::Output {
    let out = command.output().unwrap();
    assert!(
        out.status.success(),
        "{command:?} exited with {:?}\nstdout:\n{}\nstderr:\n{}",
        out.status.code(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

#[test]
fn render_views_equal_direct_renders_and_zero_perturbation_matches_the_real_frame() {
    let dir = tempfile::tempdir().unwrap();
    let shards = dir.path().join("shards");
    run_ok(
        dmdflow()
            .arg("--quiet")
            .arg("run")
            .arg(root().join("graphs/augment-render.toml"))
            .arg("--set")
            .arg(format!("log.paths=[\"{}\"]", fixture().display()))
            .arg("--set")
            .arg(format!("shards.path={}", shards.display()))
            .arg("--set")
            .arg("shards.image=\"png\""),
    );
    let recorded = RecordedScene::read(&fixture()).unwrap().expect("a scene");
    let samples = read_samples(&shards);
    let (mut synthesized, mut real) = (0, 0);
    let (mut mismatched_bytes, mut total_bytes) = (0usize, 0usize);
    let mut worst_diff = 0u8;
    let mut real_abs_error = 0.0f64;
    let mut real_bytes = 0usize;
    for (key, (json, png)) in &samples {
        let image = image::load_from_memory(png).unwrap().to_rgb8();
        let k: Intrinsics = serde_json::from_value(json["intrinsics"].clone()).unwrap();
        assert_eq!(
            (image.width(), image.height()),
            (k.width, k.height),
            "{key}"
        );
        assert_eq!(
            (k.width, k.height),
            (256, 256),
            "the view's size after decode"
        );
        let stamp = json["stamp_nanos"].as_u64().unwrap();
        let world = recorded.at(stamp).expect("a puck pose per frame");
        let world_from_camera = pose(&json["world_from_camera"]);
        match json["kind"].as_str().unwrap() {
            "synthesized" => {
                synthesized += 1;
                assert_eq!(json["valid_fraction"].as_f64(), Some(1.0));
                let world_from_tilde = world_from_camera * pose(&json["perturbation"]);
                let direct = render(&world, &world_from_tilde, &k);
                for (a, b) in image.as_raw().iter().zip(&direct) {
                    let d = a.abs_diff(*b);
                    worst_diff = worst_diff.max(d);
                    mismatched_bytes += usize::from(d != 0);
                }
                total_bytes += direct.len();
            }
            "real" => {
                real += 1;
                let direct = render(&world, &world_from_camera, &k);
                for (a, b) in image.as_raw().iter().zip(&direct) {
                    real_abs_error += f64::from(a.abs_diff(*b));
                }
                real_bytes += direct.len();
            }
            other => panic!("{key}: kind {other}"),
        }
    }
    let real_mae = real_abs_error / real_bytes as f64;
    println!(
        "render: {synthesized} synthesized views, {mismatched_bytes} of {total_bytes} bytes differ from a direct render (largest {worst_diff}); zero perturbation vs the {real} decoded real frames: mean abs error {real_mae:.2} grey levels"
    );
    assert!(synthesized > 100 && real > 100, "{synthesized} / {real}");
    // The poses went through the sample JSON (shortest round-trip decimals, the quaternion
    // renormalised), so a pixel centre sitting on a rounding boundary may move by one level.
    assert!(worst_diff <= 1, "largest difference {worst_diff}");
    assert!(
        (mismatched_bytes as f64) < 1e-3 * total_bytes as f64,
        "{mismatched_bytes} of {total_bytes}"
    );
    // The real frame went through JPEG (quality 90), a centre crop and a 240 -> 256 resize.
    assert!(
        real_mae < 4.0,
        "zero perturbation: mean abs error {real_mae}"
    );
}

#[test]
fn render_refuses_a_log_without_a_scene() {
    let dir = tempfile::tempdir().unwrap();
    let plain = dir.path().join("plain.mcap");
    run_ok(
        dmdflow()
            .arg("--quiet")
            .arg("run")
            .arg(root().join("graphs/convert.toml"))
            .arg("--set")
            .arg(format!("out.path={}", plain.display())),
    );
    assert!(RecordedScene::read(&plain).unwrap().is_none());
    let out = dmdflow()
        .arg("--quiet")
        .arg("run")
        .arg(root().join("graphs/augment-render.toml"))
        .arg("--set")
        .arg(format!("log.paths=[\"{}\"]", plain.display()))
        .arg("--set")
        .arg(format!(
            "shards.path={}",
            dir.path().join("shards").display()
        ))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    for needle in [
        "synth",
        "render",
        "dmdflow.scene",
        "plain.mcap",
        "dmdflow sim record",
    ] {
        assert!(stderr.contains(needle), "no `{needle}` in:\n{stderr}");
    }
    assert!(
        !dir.path().join("shards").exists(),
        "no output from a failed run"
    );
}

/// Whether the rendered start view shows puck and target colour inside its centre square.
fn sees_puck_and_target(scene: &Scene, start: &Isometry3<f64>) -> bool {
    let k = Intrinsics::default();
    let img = render(scene, start, &k);
    let (mut puck, mut target) = (0, 0);
    for j in 0..k.height as usize {
        for i in 40..280usize {
            let o = (j * k.width as usize + i) * 3;
            let p = [img[o], img[o + 1], img[o + 2]];
            puck += usize::from(p == PUCK_COLOUR);
            target += usize::from(p == TARGET_COLOUR);
        }
    }
    puck > 20 && target > 20
}

#[test]
fn observable_starts_see_the_task_and_evaluation_starts_spread_wider() {
    let spread = |scale: f64, seeds: std::ops::Range<u64>| {
        let options = ExpertOptions {
            start: StartSpread::Observable { scale },
            ..ExpertOptions::default()
        };
        let nominal = ExpertOptions {
            start: StartSpread::Observable { scale: 0.0 },
            ..ExpertOptions::default()
        };
        let mut sum_sq = 0.0;
        let mut seen = 0;
        let n = seeds.end - seeds.start;
        for seed in seeds {
            let scene = Scene::new_push(seed);
            let start = start_pose(&scene, &options, seed).unwrap();
            let hover = start_pose(&scene, &nominal, seed).unwrap();
            sum_sq += (start.translation.vector - hover.translation.vector).norm_squared();
            seen += usize::from(sees_puck_and_target(&scene, &start));
        }
        ((sum_sq / n as f64).sqrt(), seen, n)
    };
    let (demo_rms, demo_seen, n) = spread(1.0, 1..41);
    let (eval_rms, eval_seen, _) = spread(EVAL_START_SCALE, 1_000_000..1_000_040);
    println!(
        "start offsets from the hover pose: demos rms {demo_rms:.3} m, evaluation rms {eval_rms:.3} m; puck and target in view {demo_seen}/{n} and {eval_seen}/{n}"
    );
    assert_eq!(demo_seen as u64, n);
    assert_eq!(eval_seen as u64, n);
    assert!(eval_rms > 1.5 * demo_rms, "{eval_rms} vs {demo_rms}");
    // Today's default start rarely shows both: the reason observable starts exist.
    let anywhere = (1..41)
        .filter(|&seed| {
            let scene = Scene::new_push(seed);
            let start = start_pose(&scene, &ExpertOptions::default(), seed).unwrap();
            sees_puck_and_target(&scene, &start)
        })
        .count();
    println!("anywhere starts with puck and target in view: {anywhere}/40");
    assert!(anywhere < 20);
}

#[test]
fn the_expert_succeeds_from_every_demonstration_start_of_the_experiment() {
    let options = ExpertOptions {
        start: StartSpread::Observable { scale: 1.0 },
        ..ExpertOptions::default()
    };
    let mut longest = 0;
    for seed in 1..=24 {
        let demo = push_demo(&Scene::new_push(seed), &options, seed).unwrap();
        assert!(demo.success, "seed {seed}: {} frames", demo.frames.len());
        longest = longest.max(demo.frames.len());
        // Frame 0 is the start pose itself.
        let start = start_pose(&Scene::new_push(seed), &options, seed).unwrap();
        assert_eq!(demo.frames[0].world_from_camera, start);
    }
    println!("longest demonstration: {longest} frames");
}

#[test]
fn wilson_interval_matches_known_values() {
    // 8 of 10: the textbook Wilson interval is 0.490 to 0.943.
    let [lo, hi] = wilson_95(8, 10);
    assert!(
        (lo - 0.4902).abs() < 1e-3 && (hi - 0.9433).abs() < 1e-3,
        "{lo} {hi}"
    );
    let [lo, hi] = wilson_95(0, 30);
    assert_eq!(lo, 0.0);
    assert!((hi - 0.1135).abs() < 1e-3, "{hi}");
    let [lo, hi] = wilson_95(30, 30);
    assert!(
        (lo - 0.8865).abs() < 1e-3 && (hi - 1.0).abs() < 1e-12,
        "{lo} {hi}"
    );
}

fn lockstep_eval(dir: &Path, name: &str, noise: &str) -> serde_json::Value {
    let model = support::models_dir().join("policy_resnet18.onnx");
    let service = format!("dmdflow/test/simloop/{}/{name}", std::process::id());
    let report = dir.join(format!("{name}.json"));
    run_ok(
        dmdflow()
            .current_dir(root())
            .args(["sim", "eval", "--graph", "graphs/sim-eval.toml"])
            .arg("--set")
            .arg(format!("policy.model={}", model.display()))
            .arg("--set")
            .arg(format!("camera.service={service}/camera"))
            .arg("--set")
            .arg(format!("robot.service={service}/actions"))
            .arg("--camera-service")
            .arg(format!("{service}/camera"))
            .arg("--action-service")
            .arg(format!("{service}/actions"))
            .args(["--lockstep", "--episodes", "2", "--max-steps", "12"])
            .args(["--seed", "1000000", "--noise-m", noise])
            .arg("--out")
            .arg(dir.join(name))
            .arg("--report")
            .arg(&report),
    );
    serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap()
}

#[test]
fn lockstep_eval_answers_every_frame_reports_and_repeats_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let a = lockstep_eval(dir.path(), "a", "0.002");
    let b = lockstep_eval(dir.path(), "b", "0.002");
    let exact = lockstep_eval(dir.path(), "exact", "0");
    assert_eq!(a["pacing"], "lockstep");
    assert_eq!(a["episodes_run"], 2);
    for key in [
        "success_rate",
        "mean_final_distance_m",
        "deadline_misses",
        "frames",
        "successes",
    ] {
        assert!(a[key].is_number(), "{key}: {a}");
    }
    let interval = a["success_rate_95"].as_array().unwrap();
    assert!(interval[0].as_f64().unwrap() <= a["success_rate"].as_f64().unwrap());
    let episodes = a["episodes"].as_array().unwrap();
    for e in episodes {
        // Lockstep: every frame got its action before the next one was rendered.
        assert_eq!(e["frames"], 12, "{e}");
        assert!(e["actions"].as_u64().unwrap() >= 12, "{e}");
        assert_eq!(e["seed"].as_u64().unwrap() / 1_000_000, 1);
    }
    // Same seeds, same policy, same noise: the same episodes, to the last bit of distance.
    let finals = |r: &serde_json::Value| -> Vec<(u64, f64)> {
        r["episodes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| {
                (
                    e["moves"].as_u64().unwrap(),
                    e["puck_to_target_m"].as_f64().unwrap(),
                )
            })
            .collect()
    };
    assert_eq!(finals(&a), finals(&b));
    assert_eq!(exact["noise_m"], 0.0);
    // The camera's path, as the episode logs recorded it: identical for the same seed, and
    // moved off by the noise (2 mm per move and axis) from the exact run's.
    let path = |name: &str| -> Vec<Vector3<f64>> {
        let log = dir.path().join(name).join("episode-000.mcap");
        let options = dmdflow::mcapio::ReadOptions {
            topics: vec!["/camera/pose".into()],
            ..Default::default()
        };
        dmdflow::mcapio::LogReader::open(&log, &options)
            .unwrap()
            .map(|m| match m.unwrap().message.unwrap() {
                dmdflow::codecs::Message::Pose(p) => Vector3::from(p.translation),
                other => panic!("{other:?}"),
            })
            .collect()
    };
    let (pa, pb, pe) = (path("a"), path("b"), path("exact"));
    assert_eq!(pa, pb);
    assert_eq!(pa.len(), 12);
    assert_eq!(pa[0], pe[0], "the same start");
    let drift = (pa[11] - pe[11]).norm();
    println!(
        "lockstep: {:?}; exact execution {:?}; camera drift after 11 moves {drift:.4} m",
        finals(&a),
        finals(&exact)
    );
    assert!(drift > 1e-4, "drift {drift}");
}
