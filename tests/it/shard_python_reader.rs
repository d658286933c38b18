//! Cross-checks the shard writer against the Python `webdataset` reader PyTorch training uses.

use std::io::Cursor;
use std::path::PathBuf;
use std::process::Command;

use crate::support;
use image::{ImageFormat, Rgb, RgbImage};
use serde_json::{Value, json};

use dmdflow::augment::shard::{ShardOptions, ShardSample, ShardWriter};
use support::python;

fn jpeg(seed: u32) -> Vec<u8> {
    let img = RgbImage::from_fn(48, 32, |x, y| {
        Rgb([(x * 5) as u8, (y * 7) as u8, (seed * 31) as u8])
    });
    let mut out = Cursor::new(Vec::new());
    img.write_to(&mut out, ImageFormat::Jpeg).unwrap();
    out.into_inner()
}

#[test]
fn webdataset_reads_what_we_write() {
    let python = python();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("shards");
    let mut writer = ShardWriter::create(ShardOptions::new(&dir, 10)).unwrap();
    for i in 0..25u32 {
        let frame = i / 5;
        let (kind, index) = if i % 5 == 0 {
            ("real", 0)
        } else {
            ("synthesized", i % 5)
        };
        let key = format!("push_demo-{frame:06}-s{index}");
        let translation = [
            0.001 * f64::from(i),
            -0.002 * f64::from(i),
            0.5 - f64::from(i) / 8.0,
        ];
        let meta = json!({"key": key, "log": "push_demo", "frame": frame, "kind": kind,
            "sample_index": index, "label": {"translation": translation}});
        writer
            .write(&ShardSample {
                key: key.clone(),
                files: vec![
                    ("jpg".into(), jpeg(i)),
                    ("json".into(), serde_json::to_vec(&meta).unwrap()),
                ],
                index_entry: json!({"kind": kind, "frame": frame}),
            })
            .unwrap();
    }
    let manifest = writer.commit(json!({"test": true})).unwrap();

    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/python/read_shards.py");
    let output = Command::new(&python)
        .arg(&script)
        .arg(&dir)
        .output()
        .unwrap_or_else(|e| panic!("could not run {}: {e}", python.display()));
    assert!(
        output.status.success(),
        "{} {} failed ({}):\n{}",
        python.display(),
        script.display(),
        output.status,
        String::from_utf8_lossy(&output.stderr)
    );
    let read: Value = serde_json::from_slice(&output.stdout).unwrap();

    assert_eq!(read["samples"], manifest.samples);
    let index = std::fs::read_to_string(dir.join("index.jsonl")).unwrap();
    let lines: Vec<Value> = index
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len() as u64, manifest.samples);
    let order: Vec<&Value> = lines.iter().map(|l| &l["key"]).collect();
    assert_eq!(
        read["order"].as_array().unwrap().iter().collect::<Vec<_>>(),
        order
    );
    for (i, line) in lines.iter().enumerate() {
        let key = line["key"].as_str().unwrap();
        assert_eq!(read["shards"][key], line["shard"], "{key}");
        assert_eq!(read["image_sizes"][key], json!([48, 32]), "{key}");
        let i = i as f64;
        let expected = [0.001 * i, -0.002 * i, 0.5 - i / 8.0];
        let got: Vec<f64> = read["labels"][key]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        // serde_json without `float_roundtrip` may parse the last digit differently; the
        // values themselves survive Python exactly, which is not what this test is about.
        assert_eq!(got.len(), 3, "{key}");
        for (g, e) in got.iter().zip(expected) {
            assert!((g - e).abs() < 1e-12, "{key}: {got:?} vs {expected:?}");
        }
    }
    let per_shard: Vec<u64> = manifest.shards.iter().map(|s| s.samples).collect();
    assert_eq!(per_shard, [10, 10, 5]);
}
