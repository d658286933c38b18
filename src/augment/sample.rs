//! The JSON record of a labeled sample, as written beside its image in training shards and
//! by `frame-log` (documented field by field in `schemas/sample.md`).

use nalgebra::Isometry3;
use serde_json::{Value, json};

use crate::frame::{LabeledSample, TranslationUnits};

/// The name a log's samples are seeded by: its file name, so moving a log does not change
/// its samples.
pub fn log_name(log: &str) -> &str {
    std::path::Path::new(log)
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or(log)
}

/// A pose as `{"translation": [x, y, z], "rotation_xyzw": [x, y, z, w]}`.
pub fn pose_json(pose: &Isometry3<f64>) -> Value {
    let t = pose.translation.vector;
    let q = pose.rotation.coords;
    json!({"translation": [t.x, t.y, t.z], "rotation_xyzw": [q.x, q.y, q.z, q.w]})
}

/// The log's name without folder and extension: stable across machines, used in keys.
pub fn log_stem(log: &str) -> String {
    let name = log_name(log);
    name.rsplit_once('.')
        .map_or(name, |(stem, _)| stem)
        .to_owned()
}

/// A log's stem with every character WebDataset would split on (or a file system would
/// mind) replaced by `_`, for sample keys.
pub fn key_stem(log: &str) -> String {
    log_stem(log)
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// The sample's key: `{log}-{frame:06}-real` or `{log}-{frame:06}-s{index}`, with any
/// character WebDataset would split on replaced.
pub fn sample_key(sample: &LabeledSample) -> String {
    let origin = &sample.source().image.origin;
    let stem = key_stem(&origin.log);
    let which = if sample.is_real() {
        "real".to_owned()
    } else {
        format!("s{}", sample.view.perturbation.sample_index)
    };
    format!("{stem}-{:06}-{which}", origin.sequence)
}

pub fn units_name(units: TranslationUnits) -> &'static str {
    match units {
        TranslationUnits::Metric => "metric",
        TranslationUnits::Unit => "unit",
        TranslationUnits::TrajectoryScale => "trajectory-scale",
        TranslationUnits::FixedScale => "fixed-scale",
    }
}

pub fn sample_json(sample: &LabeledSample) -> Value {
    let source = sample.source();
    let origin = &source.image.origin;
    let p = &sample.view.perturbation;
    json!({
        "key": sample_key(sample),
        "log": log_stem(&origin.log),
        "topic": &*origin.topic,
        "frame": origin.sequence,
        "stamp_nanos": origin.stamp_nanos,
        "kind": if sample.is_real() { "real" } else { "synthesized" },
        "sample_index": if sample.is_real() { Value::Null } else { json!(p.sample_index) },
        "target_frame": sample.target_sequence,
        "k": sample.k,
        "label": {
            "translation": sample.translation,
            "rotation": sample.rotation,
            "gripper": sample.gripper,
            "translation_units": units_name(sample.units),
        },
        "view_from_target": pose_json(&sample.view_from_target),
        "perturbation": p.t_from_tilde.as_ref().map(pose_json),
        "world_from_camera": pose_json(&source.world_from_camera),
        "intrinsics": source.intrinsics,
        "width": sample.view.image.width,
        "height": sample.view.image.height,
        "valid_fraction": sample.view.valid_fraction,
    })
}
