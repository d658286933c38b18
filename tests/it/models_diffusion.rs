//! The diffusion synthesizer through the graph, on the real ONNX Runtime with the exact
//! stand-in models (encoder: 8x8 block mean; score: exact score of the conditioning latent;
//! decoder: 8x8 repeat): every synthesized view must come out as decode(encode(source)),
//! the same whatever the batch size with `corrector_norm = "per-view"` (the default, the
//! reference's batch-averaged step, makes a view depend on its batch: tested here too).

use crate::support;

use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

use dmdflow::graph;
use dmdflow::operator::Outcome;
use dmdflow::runtime::{RunOptions, RunReport, run};

fn graph_text(
    dir: &Path,
    models: &Path,
    sampler: &str,
    steps: usize,
    batch: usize,
    out: &str,
) -> String {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/push_demo.mcap");
    format!(
        "[graph]\nseed = 5\n\
         [nodes.log]\nop = \"mcap-source\"\npaths = [\"{}\"]\ntopics = [\"/camera/image\", \"/camera/pose\", \"/camera/calibration\"]\nend_nanos = 4100000000\n\
         [nodes.decode]\nop = \"decode\"\ncrop_square = true\nresize = [256, 256]\ninputs.compressed = \"log.images\"\n\
         [nodes.join]\nop = \"pose-join\"\ninputs.images = \"decode.image\"\ninputs.poses = \"log.poses\"\ninputs.calibration = \"log.calibration\"\n\
         [nodes.perturb]\nop = \"perturb-sample\"\npreset = \"stack\"\nevery_n = 10\nsamples = 2\ninputs.posed = \"join.posed\"\n\
         [nodes.synth]\nop = \"synthesize\"\nsynthesizer = \"diffuse\"\nencoder = \"{m}/latent_encoder.onnx\"\nscore = \"{m}/exact_score_cond.onnx\"\ndecoder = \"{m}/latent_decoder.onnx\"\nsampler = \"{sampler}\"\nsteps = {steps}\nbatch = {batch}\ncorrector_norm = \"per-view\"\nthreads = 1\ninputs.views = \"perturb.views\"\n\
         [nodes.label]\nop = \"label\"\nmin_motion = 0.0\nmin_motion_deg = 0.0\ninputs.views = \"synth.images\"\n\
         [nodes.shards]\nop = \"shard-write\"\npath = \"{}\"\nimage = \"png\"\ninputs.samples = \"label.samples\"\n",
        fixture.display(),
        dir.join(out).display(),
        m = models.display(),
    )
}

fn run_graph(dir: &Path, text: &str) -> RunReport {
    let g =
        graph::validate("d.toml", text, &dir.join("d.toml"), &[]).unwrap_or_else(|r| panic!("{r}"));
    let report = run(&g, RunOptions::default()).unwrap();
    assert_eq!(report.outcome, Outcome::Complete, "{:?}", report.failure);
    report
}

/// Every file of every shard, by entry name.
fn shard_files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut files = BTreeMap::new();
    let mut shards: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "tar"))
        .collect();
    shards.sort();
    for shard in shards {
        let mut archive = tar::Archive::new(std::fs::File::open(shard).unwrap());
        for entry in archive.entries().unwrap() {
            let mut entry = entry.unwrap();
            let name = entry.path().unwrap().to_string_lossy().into_owned();
            let mut data = Vec::new();
            entry.read_to_end(&mut data).unwrap();
            files.insert(name, data);
        }
    }
    files
}

/// decode(encode(source)) of the stand-in models, in RGB8.
fn block_mean(rgb: &image::RgbImage) -> Vec<u8> {
    let mut out = vec![0u8; 256 * 256 * 3];
    for by in 0..32 {
        for bx in 0..32 {
            for c in 0..3 {
                let mut sum = 0.0f32;
                for y in 0..8 {
                    for x in 0..8 {
                        sum += f32::from(rgb.get_pixel(bx * 8 + x, by * 8 + y)[c]) / 127.5 - 1.0;
                    }
                }
                // Truncated, as the synthesizer quantises (the reference's uint8 cast).
                let v = (((sum / 64.0) + 1.0) * 127.5).clamp(0.0, 255.0) as u8;
                for y in 0..8 {
                    for x in 0..8 {
                        out[((by * 8 + y) * 256 + bx * 8 + x) as usize * 3 + c] = v;
                    }
                }
            }
        }
    }
    out
}

#[test]
fn diffused_views_are_the_known_image_whatever_the_batch() {
    let models = support::models_dir();
    let dir = tempfile::tempdir().unwrap();
    // The reference's predictor-corrector decodes the last corrector's mean, which keeps the
    // last predictor's noise of sigma_min = 0.01 (up to ~5 sigma_min, ~6 levels); score_sde's
    // order decodes a predictor mean.
    for (sampler, steps, tolerance) in [
        ("predictor-corrector", 30, 8u8),
        ("corrector-predictor", 30, 1u8),
        ("euler", 20, 8u8),
        ("ddim", 10, 1u8),
    ] {
        let text = |batch: usize| {
            let text = graph_text(
                dir.path(),
                &models,
                sampler,
                steps,
                batch,
                &format!("{sampler}-{batch}"),
            );
            if sampler == "ddim" {
                text.replace("exact_score_cond.onnx", "exact_eps_cond.onnx")
            } else {
                text
            }
        };
        let one = run_graph(dir.path(), &text(1));
        let synth = one.nodes.iter().find(|n| n.node == "synth").unwrap();
        assert!(
            synth.timings_secs["network"] > 0.0 && synth.timings_secs["network"] <= synth.busy_secs
        );
        run_graph(dir.path(), &text(3));
        let a = shard_files(&dir.path().join(format!("{sampler}-1")));
        let b = shard_files(&dir.path().join(format!("{sampler}-3")));
        assert!(
            a == b,
            "{sampler}: batch 1 and batch 3 give different shards"
        );
        let mut checked = 0;
        for (name, data) in &a {
            let Some(key) = name.strip_suffix(".png") else {
                continue;
            };
            if key.ends_with("-real") || key.contains(".mask") {
                continue;
            }
            let real = image::load_from_memory(
                &a[&format!("{}-real.png", &key[..key.rfind('-').unwrap()])],
            )
            .unwrap()
            .into_rgb8();
            let made = image::load_from_memory(data).unwrap().into_rgb8();
            let want = block_mean(&real);
            let worst = made
                .as_raw()
                .iter()
                .zip(&want)
                .map(|(x, y)| x.abs_diff(*y))
                .max()
                .unwrap();
            assert!(worst <= tolerance, "{sampler} {key}: off by {worst}");
            checked += 1;
        }
        // Frames 0, 10, 20, 30 (frame 40 has no t+3 in the 42 frames read) x 2 samples.
        assert_eq!(checked, 8, "{sampler}");
    }
}

#[test]
fn a_missing_or_wrong_diffusion_model_fails_check() {
    let models = support::models_dir();
    let dir = tempfile::tempdir().unwrap();
    let text = graph_text(dir.path(), &models, "euler", 4, 1, "x")
        .replace("exact_score_cond.onnx", "exact_score_ve.onnx");
    let report = graph::validate("d.toml", &text, &dir.path().join("d.toml"), &[]).unwrap_err();
    let message = &report.problems[0].message;
    assert!(
        message.contains("exact_score_ve.onnx: not a view-synthesis VE score (contract v2"),
        "{message}"
    );
    assert!(message.contains("no input `cond`"), "{message}");
    assert!(message.contains("no input `pose`"), "{message}");
    assert!(message.contains("no input `focal_y`"), "{message}");
    let text =
        graph_text(dir.path(), &models, "euler", 4, 1, "x").replace("encoder = ", "# encoder = ");
    let report = graph::validate("d.toml", &text, &dir.path().join("d.toml"), &[]).unwrap_err();
    assert!(
        report.problems[0]
            .message
            .contains("synthesizer = \"diffuse\" needs `encoder`"),
        "{}",
        report.problems[0].message
    );
}

#[test]
fn a_graph_whose_pose_units_the_score_model_was_not_trained_with_fails_check_naming_both() {
    let models = support::models_dir();
    let dir = tempfile::tempdir().unwrap();
    // The stand-in score model records metric units (make_models.py), as the graph's default.
    let text = graph_text(dir.path(), &models, "euler", 4, 1, "x").replace(
        "sampler = \"euler\"",
        "sampler = \"euler\"\npose_units = \"trajectory-scale\"",
    );
    let report = graph::validate("d.toml", &text, &dir.path().join("d.toml"), &[]).unwrap_err();
    let problem = &report.problems[0];
    assert!(
        problem.message.starts_with(
            "node `synth`: parameter `pose_units`: pose_units = \"trajectory-scale\", but the score model was trained with pose_units = \"metric\""
        ),
        "{}",
        problem.message
    );
    assert!(
        problem.message.ends_with("exact_score_cond.onnx"),
        "{}",
        problem.message
    );
    // The caret is on the graph's own `pose_units`.
    let span = problem.span.clone().expect("a span in the file");
    let line_start = text[..span.start].rfind('\n').map_or(0, |i| i + 1);
    let line_end = span.start + text[span.start..].find('\n').unwrap_or(0);
    assert_eq!(
        &text[line_start..line_end],
        "pose_units = \"trajectory-scale\""
    );
}

#[test]
fn the_default_batch_corrector_ties_a_view_to_its_batch_and_repeats_byte_for_byte() {
    let models = support::models_dir();
    let dir = tempfile::tempdir().unwrap();
    let text = |batch: usize, out: &str| {
        graph_text(dir.path(), &models, "predictor-corrector", 6, batch, out)
            .replace("corrector_norm = \"per-view\"\n", "")
    };
    run_graph(dir.path(), &text(3, "a"));
    run_graph(dir.path(), &text(3, "b"));
    run_graph(dir.path(), &text(1, "c"));
    let [a, b, c] = ["a", "b", "c"].map(|o| shard_files(&dir.path().join(o)));
    assert!(a == b, "the same graph twice gives different shards");
    // The reference's step is the batch's: three views together are not three views alone.
    assert!(
        a != c,
        "batch 3 and batch 1 agree under corrector_norm = \"batch\""
    );
    let bad = text(1, "x").replace("steps = 6", "steps = 6\ncorrector_norm = \"batched\"");
    let report = graph::validate("d.toml", &bad, &dir.path().join("d.toml"), &[]).unwrap_err();
    let message = report.render_plain();
    assert!(
        message.contains("corrector_norm") && message.contains("per-view"),
        "{message}"
    );
}

#[test]
fn the_shipped_diffusion_graph_hands_the_model_the_references_crop_of_the_recorded_image() {
    use dmdflow::models::source_view::SourceResize;
    let models = support::models_dir();
    let dir = tempfile::tempdir().unwrap();
    let shards = dir.path().join("shards");
    let sets = [
        format!(
            "synth.encoder={}",
            models.join("latent_encoder.onnx").display()
        ),
        format!(
            "synth.score={}",
            models.join("exact_score_cond.onnx").display()
        ),
        format!(
            "synth.decoder={}",
            models.join("latent_decoder.onnx").display()
        ),
        // score_sde's order decodes a predictor mean: within a level of the block means.
        "synth.sampler=\"corrector-predictor\"".to_owned(),
        "synth.steps=30".to_owned(),
        "log.end_nanos=1600000000".to_owned(),
        "label.min_motion=0.0".to_owned(),
        "label.min_motion_deg=0.0".to_owned(),
        "shards.image=\"png\"".to_owned(),
        format!("shards.path={}", shards.display()),
    ];
    let overrides: Vec<graph::Override> = sets
        .iter()
        .map(|s| graph::Override::parse(s).unwrap())
        .collect();
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("graphs/augment-diffuse.toml");
    let g = graph::load(&path, &overrides).unwrap_or_else(|r| panic!("{}", r.render_plain()));
    let report = run(&g, RunOptions::default()).unwrap();
    assert_eq!(report.outcome, Outcome::Complete, "{:?}", report.failure);
    let files = shard_files(&shards);
    let mut checked = 0;
    for (name, data) in &files {
        let Some(key) = name.strip_suffix("-s0.png") else {
            continue;
        };
        // The real view is the image as recorded (decode resizes nothing) ...
        let real = image::load_from_memory(&files[&format!("{key}-real.png")])
            .unwrap()
            .into_rgb8();
        assert_eq!(real.dimensions(), (320, 240), "{key}: the real view");
        let made = image::load_from_memory(data).unwrap().into_rgb8();
        assert_eq!(made.dimensions(), (256, 256), "{key}: the model's view");
        // ... and the stand-in models give back the block means of what they were given:
        // synthesize's own crop of it (the reference's crop_like_dataset, which
        // tests/it/models_reference.rs checks against the reference's code). For a 320x240
        // view it covers the region a centre square would, so block means cannot tell bicubic
        // from bilinear; what is pinned here is that the model's input is made from the
        // recorded image by synthesize, not from decode's resize.
        let worst = |resize: SourceResize| {
            let input = resize.apply(real.as_raw(), 320, 240).unwrap();
            let input = image::RgbImage::from_raw(256, 256, input.rgb.into_owned()).unwrap();
            let want = block_mean(&input);
            made.as_raw()
                .iter()
                .zip(&want)
                .map(|(x, y)| x.abs_diff(*y))
                .max()
                .unwrap()
        };
        let reference = worst(SourceResize::ReferenceBicubic);
        assert!(
            reference <= 1,
            "{key}: off the reference's crop by {reference}"
        );
        checked += 1;
    }
    // Frames 0 and 10 of the first 16, one view each (the reference's --mult 1).
    assert_eq!(checked, 2);
}
