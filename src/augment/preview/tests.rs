use super::sheet::spread;
use super::*;
use crate::augment::shard::{ShardOptions, ShardSample, ShardWriter};
use serde_json::json;

fn jpeg(seed: u8, w: u32, h: u32) -> Vec<u8> {
    let img = RgbImage::from_fn(w, h, |x, y| {
        Rgb([
            (x * 255 / w) as u8,
            (y * 255 / h) as u8,
            seed.wrapping_mul(37),
        ])
    });
    let mut out = io::Cursor::new(Vec::new());
    img.write_to(&mut out, ImageFormat::Jpeg).unwrap();
    out.into_inner()
}

fn sample(frame: u64, kind: &str, index: u64, translation: [f64; 3]) -> ShardSample {
    let key = if kind == "real" {
        format!("push_demo-{frame:06}-r")
    } else {
        format!("push_demo-{frame:06}-s{index}")
    };
    let meta = json!({
        "key": key, "log": "push_demo", "topic": "/camera/image", "frame": frame,
        "stamp_nanos": frame * 100_000_000, "kind": kind, "sample_index": index,
        "target_frame": frame + 3, "k": 3,
        "label": {"translation": translation, "rotation": null, "gripper": null,
                  "translation_units": "metric"},
        "perturbation": {"translation": [0.0, 0.02, 0.0], "rotation_xyzw": [0, 0, 0, 1]},
        "width": 64, "height": 64, "valid_fraction": 0.97
    });
    ShardSample {
        key: key.clone(),
        files: vec![
            ("jpg".to_owned(), jpeg((frame * 5 + index) as u8, 64, 64)),
            ("json".to_owned(), serde_json::to_vec(&meta).unwrap()),
        ],
        index_entry: json!({"frame": frame, "kind": kind}),
    }
}

/// Frames 0..8; even frames have 3 synthesized views (written in reverse sample_index
/// order to check sorting), odd frames only a real one. Frame 4, view 1 holds the
/// sheet's largest label: (0.04, 0, 0), straight right.
fn build_shards(dir: &Path) {
    let mut writer = ShardWriter::create(ShardOptions::new(dir, 7)).unwrap();
    for frame in 0..8u64 {
        writer
            .write(&sample(frame, "real", 0, [0.0, 0.0, 0.01]))
            .unwrap();
        if frame % 2 == 0 {
            for index in (1..=3).rev() {
                let t = if frame == 4 && index == 1 {
                    [0.04, 0.0, 0.0]
                } else {
                    [0.01 * index as f64, -0.01, -0.005 * index as f64]
                };
                writer
                    .write(&sample(frame, "synthesized", index, t))
                    .unwrap();
            }
        }
    }
    writer.commit(json!({})).unwrap();
}

#[test]
fn spread_is_even_and_distinct() {
    assert_eq!(spread(3, 8), [0, 1, 2]);
    assert_eq!(spread(4, 2), [1, 3]);
    assert_eq!(spread(10, 3), [1, 5, 8]);
    assert_eq!(spread(5, 1), [2]);
}

#[test]
fn sheet_groups_rows_by_frame_and_draws_labels() {
    let tmp = tempfile::tempdir().unwrap();
    build_shards(tmp.path());
    let out = std::env::temp_dir().join("preview-example.png");
    let options = PreviewOptions {
        out: out.clone(),
        max_rows: 3,
        max_views_per_row: 2,
        thumb: 96,
    };
    let summary = contact_sheet(tmp.path(), &options).unwrap();

    assert_eq!(summary.samples, 8 + 4 * 3);
    assert_eq!(summary.frames, 8);
    assert_eq!(summary.frames_with_synthesized, 4);
    // 4 candidate frames (0, 2, 4, 6) into 3 rows: indices 0, 2, 3.
    let frames: Vec<u64> = summary.rows.iter().map(|r| r.frame).collect();
    assert_eq!(frames, [0, 4, 6]);
    let stride = 96 + 2 * FRAME_WIDTH + GAP;
    assert_eq!(summary.width, GAP + 3 * stride);
    assert_eq!(summary.height, GAP + 3 * stride);

    for row in &summary.rows {
        assert_eq!(row.log, "push_demo");
        let kinds: Vec<SampleKind> = row.cells.iter().map(|c| c.kind).collect();
        assert_eq!(
            kinds,
            [
                SampleKind::Real,
                SampleKind::Synthesized,
                SampleKind::Synthesized
            ]
        );
        let tag = format!("push_demo-{:06}-", row.frame);
        assert!(row.cells.iter().all(|c| c.key.starts_with(&tag)), "{row:?}");
        let indices: Vec<Option<u64>> = row.cells[1..].iter().map(|c| c.sample_index).collect();
        assert_eq!(indices, [Some(1), Some(2)]);
        assert!(row.cells.iter().all(|c| !c.image_missing));
    }
    assert!((summary.label_scale - 0.04).abs() < 1e-12);

    let sheet = image::open(&out).unwrap().to_rgb8();
    assert_eq!(sheet.dimensions(), (summary.width, summary.height));

    // Frame 4, view 1: the full-length arrow points right from the centre.
    let cell = &summary.rows[1].cells[1];
    assert_eq!(cell.key, "push_demo-000004-s1");
    let centre = (cell.x as f32 + 47.5, cell.y as f32 + 47.5);
    let mid = (centre.0 + 0.2 * 96.0, centre.1);
    let px = sheet.get_pixel(mid.0.round() as u32, mid.1.round() as u32);
    assert_eq!(px.0, ARROW_COLOUR, "pixel along the arrow");
    // Beyond the tip (0.4 * thumb) the image shows through again.
    let beyond = sheet.get_pixel((centre.0 + 0.47 * 96.0) as u32, centre.1 as u32);
    assert_ne!(beyond.0, ARROW_COLOUR);

    // Frame colours just outside each thumbnail.
    let real = &summary.rows[0].cells[0];
    assert_eq!(sheet.get_pixel(real.x - 1, real.y - 1).0, REAL_COLOUR);
    let synth = &summary.rows[0].cells[1];
    assert_eq!(
        sheet.get_pixel(synth.x - 1, synth.y - 1).0,
        SYNTHESIZED_COLOUR
    );
}

#[test]
fn no_synthesized_frames_is_an_error() {
    let tmp = tempfile::tempdir().unwrap();
    let mut writer = ShardWriter::create(ShardOptions::new(tmp.path(), 7)).unwrap();
    writer.write(&sample(0, "real", 0, [0.0; 3])).unwrap();
    writer.commit(json!({})).unwrap();
    let options = PreviewOptions::new(tmp.path().join("p.png"));
    let err = contact_sheet(tmp.path(), &options).unwrap_err();
    assert!(matches!(
        err,
        PreviewError::NoSynthesizedFrames {
            samples: 1,
            frames: 1
        }
    ));
}

#[test]
fn missing_manifest_names_the_path() {
    let tmp = tempfile::tempdir().unwrap();
    let err =
        contact_sheet(tmp.path(), &PreviewOptions::new(tmp.path().join("p.png"))).unwrap_err();
    assert!(err.to_string().contains("manifest.json"), "{err}");
}
