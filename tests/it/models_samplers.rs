//! The samplers: their arithmetic against an independent numpy implementation on recorded
//! numbers, and each sampler ending at the known image through the exact-output denoisers on
//! the real ONNX Runtime.

use crate::support;

use std::path::Path;

use dmdflow::models::runtime::{self, Device};
use dmdflow::models::sampler::{self, PcOptions, PcOrder, PcStep, VeSchedule};
use dmdflow::sim::rng::SplitMix64;
use ort::value::TensorRef;
use serde_json::Value;

fn reference() -> Value {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/models/reference_sampler.json");
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn assert_close(what: &str, ours: &[f64], theirs: &[f64]) {
    assert_eq!(ours.len(), theirs.len(), "{what}");
    for (i, (a, b)) in ours.iter().zip(theirs).enumerate() {
        assert!(
            (a - b).abs() <= 1e-9 + 1e-9 * b.abs(),
            "{what}[{i}]: ours {a}, recorded {b}"
        );
    }
}

fn target(reference: &Value) -> Vec<f64> {
    floats(&reference["target"]["values"])
}

fn exact_score(target: Vec<f64>) -> impl FnMut(&[f64], f64) -> Result<Vec<f64>, String> {
    move |x: &[f64], sigma: f64| {
        Ok(x.iter()
            .zip(&target)
            .map(|(x, t)| (t - x) / (sigma * sigma))
            .collect())
    }
}

#[test]
fn predictor_corrector_matches_the_recorded_reference_arithmetic() {
    let r = reference();
    for (case, steps, order) in [
        ("ve_pc_10", 10, PcOrder::Reference),
        ("ve_pc_50", 50, PcOrder::Reference),
        ("ve_pc_10_score_sde", 10, PcOrder::ScoreSde),
    ] {
        let recorded = &r[case];
        let options = PcOptions {
            steps,
            order,
            ..PcOptions::default()
        };
        let mut trace: Vec<PcStep> = Vec::new();
        let mut score = exact_score(target(&r));
        let out = sampler::predictor_corrector(
            48,
            &options,
            &mut [SplitMix64::new(42)],
            &mut score,
            Some(&mut trace),
        )
        .unwrap();
        for step in recorded["steps"].as_array().unwrap() {
            let i = step["step"].as_u64().unwrap() as usize - 1;
            let ours = &trace[i];
            let what = |name: &str| format!("{case} step {} {name}", i + 1);
            assert_close(
                &what("sigma"),
                &[ours.sigma],
                &[step["sigma"].as_f64().unwrap()],
            );
            assert_close(&what("G"), &[ours.g], &[step["G"].as_f64().unwrap()]);
            assert_close(
                &what("corrector step"),
                &ours.corrector_step,
                &floats(&step["corrector_step_size"]),
            );
            for (name, ours) in [
                ("predictor_mean", &ours.predictor_mean),
                ("predictor_x", &ours.predictor_x),
                ("corrector_mean", &ours.corrector_mean),
                ("corrector_x", &ours.corrector_x),
            ] {
                assert_close(
                    &what(name),
                    &ours[..8],
                    &floats(&step[format!("{name}_first8")]),
                );
            }
        }
        assert_close(
            &format!("{case} final"),
            &out,
            &floats(&recorded["final_mean"]),
        );
    }
}

#[test]
fn the_two_orders_differ_and_each_outputs_its_last_updates_mean() {
    let r = reference();
    let run = |order| {
        let mut trace = Vec::new();
        let options = PcOptions {
            steps: 10,
            order,
            ..PcOptions::default()
        };
        let mut score = exact_score(target(&r));
        let out = sampler::predictor_corrector(
            48,
            &options,
            &mut [SplitMix64::new(42)],
            &mut score,
            Some(&mut trace),
        )
        .unwrap();
        (out, trace)
    };
    let (reference_out, reference_trace) = run(PcOrder::Reference);
    let (score_sde_out, score_sde_trace) = run(PcOrder::ScoreSde);
    assert_eq!(reference_out, reference_trace[9].corrector_mean);
    assert_eq!(score_sde_out, score_sde_trace[9].predictor_mean);
    assert_ne!(reference_out, score_sde_out);
}

#[test]
fn ddim_and_the_euler_ode_match_the_recorded_reference() {
    let r = reference();
    let alpha_bar = sampler::vp_alpha_bar(1e-4, 0.02, 1000);
    let t = target(&r);
    let mut eps = {
        let t = t.clone();
        move |x: &[f64], ab: f64| -> Result<Vec<f64>, String> {
            Ok(x.iter()
                .zip(&t)
                .map(|(x, t)| (x - ab.sqrt() * t) / (1.0 - ab).sqrt())
                .collect())
        }
    };
    let out = sampler::ddim(48, &alpha_bar, 10, &mut [SplitMix64::new(42)], &mut eps).unwrap();
    assert_close("ddim final", &out, &floats(&r["vp_ddim_10"]["final_x"]));
    for (a, b) in out.iter().zip(&t) {
        assert!(
            (a - b).abs() < 1e-12,
            "DDIM with the exact eps model ends at the target"
        );
    }
    let mut score = exact_score(t);
    let out = sampler::euler_ode(
        48,
        &VeSchedule::PCNVS,
        8,
        &mut [SplitMix64::new(42)],
        &mut score,
    )
    .unwrap();
    assert_close(
        "euler final",
        &out,
        &floats(&r["ve_euler_pf_ode_8"]["final_x"]),
    );
}

/// A 32x32 RGB target in [-1, 1] (the model's value range), from the recorder's renderer.
fn target_image() -> Vec<f64> {
    let scene = dmdflow::sim::Scene::new_push(1);
    let k = dmdflow::sim::record::intrinsics(32, 32);
    let pose = dmdflow::sim::camera_pose(
        &nalgebra::Point3::new(scene.puck.center_xy[0], scene.puck.center_xy[1] - 0.15, 0.2),
        std::f64::consts::FRAC_PI_2,
        0.9,
    );
    let rgb = dmdflow::sim::render(&scene, &pose, &k);
    // HWC to CHW, scaled to [-1, 1].
    let mut chw = vec![0.0; 3 * 32 * 32];
    for (p, px) in rgb.chunks(3).enumerate() {
        for c in 0..3 {
            chw[c * 1024 + p] = f64::from(px[c]) / 127.5 - 1.0;
        }
    }
    chw
}

/// Runs a contract-checked exact model on one item.
fn onnx_network<'p>(
    path: &'p Path,
    level_input: &'static str,
    output: &'static str,
    target: Vec<f64>,
) -> impl FnMut(&[f64], f64) -> Result<Vec<f64>, String> + use<'p> {
    let mut session =
        runtime::open_session(path, Device::Cpu, 1, runtime::IdleThreads::Spin).unwrap();
    let contract = if level_input == "sigma" {
        &dmdflow::models::contract::VE_SCORE
    } else {
        &dmdflow::models::contract::VP_EPS
    };
    dmdflow::models::contract::check(&session, contract, path).unwrap();
    let target32: Vec<f32> = target.iter().map(|&v| v as f32).collect();
    move |x: &[f64], level: f64| {
        let x32: Vec<f32> = x.iter().map(|&v| v as f32).collect();
        let level32 = [level as f32];
        let outputs = session
            .run(ort::inputs![
                "x" => TensorRef::from_array_view(([1usize, 3, 32, 32], &x32[..])).map_err(|e| e.to_string())?,
                level_input => TensorRef::from_array_view(([1usize], &level32[..])).map_err(|e| e.to_string())?,
                "target" => TensorRef::from_array_view(([1usize, 3, 32, 32], &target32[..])).map_err(|e| e.to_string())?,
            ])
            .map_err(|e| e.to_string())?;
        let (_, values) = outputs[output]
            .try_extract_tensor::<f32>()
            .map_err(|e| e.to_string())?;
        Ok(values.iter().map(|&v| f64::from(v)).collect())
    }
}

fn max_error(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

#[test]
fn every_sampler_ends_at_the_known_image_through_the_exact_onnx_denoisers() {
    let models = support::models_dir();
    let target = target_image();
    let ve_path = models.join("exact_score_ve.onnx");
    let mut ve = onnx_network(&ve_path, "sigma", "score", target.clone());
    for (order, tolerance) in [(PcOrder::ScoreSde, 1e-3), (PcOrder::Reference, 0.06)] {
        let options = PcOptions {
            steps: 100,
            order,
            ..PcOptions::default()
        };
        let pc =
            sampler::predictor_corrector(3072, &options, &mut [SplitMix64::new(7)], &mut ve, None)
                .unwrap();
        // score_sde's order ends on a predictor mean: float32 network arithmetic at sigma up to
        // 378 leaves errors of a few float32 ulps of x. The reference's ends on the corrector's
        // mean after the last predictor added noise of sigma_min = 0.01: up to ~5 sigma_min.
        assert!(
            max_error(&pc, &target) < tolerance,
            "predictor-corrector {order:?}: {}",
            max_error(&pc, &target)
        );
    }
    let euler = sampler::euler_ode(
        3072,
        &VeSchedule::PCNVS,
        12,
        &mut [SplitMix64::new(7)],
        &mut ve,
    )
    .unwrap();
    // The ODE leaves (sigma_min / sigma_max) of the initial noise: 0.01 / 378 * ~3 sigma_max.
    assert!(
        max_error(&euler, &target) < 0.05,
        "euler: {}",
        max_error(&euler, &target)
    );
    let vp_path = models.join("exact_eps_vp.onnx");
    let mut vp = onnx_network(&vp_path, "alpha_bar", "eps", target.clone());
    let alpha_bar = sampler::vp_alpha_bar(1e-4, 0.02, 1000);
    let ddim = sampler::ddim(3072, &alpha_bar, 20, &mut [SplitMix64::new(7)], &mut vp).unwrap();
    assert!(
        max_error(&ddim, &target) < 1e-3,
        "ddim: {}",
        max_error(&ddim, &target)
    );
}
