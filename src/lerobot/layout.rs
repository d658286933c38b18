//! The v3.0 folder layout: file paths from chunk and file indices, the features a dataset
//! declares, and `meta/info.json`.

use std::path::{Path, PathBuf};

use serde_json::{Value, json};

/// `codebase_version` in `meta/info.json`: the format LeRobot's current loader reads.
pub const CODEBASE_VERSION: &str = "v3.0";
pub const INFO_PATH: &str = "meta/info.json";
pub const STATS_PATH: &str = "meta/stats.json";
pub const TASKS_PATH: &str = "meta/tasks.parquet";
/// Ours: how the dataset was made, and what a merge needs (pixel histograms).
pub const DMDFLOW_PATH: &str = "meta/dmdflow.json";
pub const DATA_PATH_TEMPLATE: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
pub const VIDEO_PATH_TEMPLATE: &str =
    "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
/// LeRobot's defaults: files per chunk folder, and the size at which a new file starts.
pub const DEFAULT_CHUNKS_SIZE: u64 = 1000;
pub const DEFAULT_DATA_FILE_SIZE_MB: u64 = 100;
pub const DEFAULT_VIDEO_FILE_SIZE_MB: u64 = 200;
/// The quantiles LeRobot's stats carry, as fractions and as their keys.
pub const QUANTILES: [(f64, &str); 5] = [
    (0.01, "q01"),
    (0.10, "q10"),
    (0.50, "q50"),
    (0.90, "q90"),
    (0.99, "q99"),
];

/// The n-th file of a sequence as (chunk index, file index): `chunks_size` files per chunk.
pub fn chunk_and_file(n: u64, chunks_size: u64) -> (u64, u64) {
    (n / chunks_size, n % chunks_size)
}

pub fn data_file(chunk: u64, file: u64) -> PathBuf {
    PathBuf::from(format!("data/chunk-{chunk:03}/file-{file:03}.parquet"))
}

pub fn episodes_file(chunk: u64, file: u64) -> PathBuf {
    PathBuf::from(format!(
        "meta/episodes/chunk-{chunk:03}/file-{file:03}.parquet"
    ))
}

pub fn video_file(key: &str, chunk: u64, file: u64) -> PathBuf {
    PathBuf::from(format!("videos/{key}/chunk-{chunk:03}/file-{file:03}.mp4"))
}

/// Whether `dir` holds a dataset a previous run of ours wrote (safe to replace).
pub fn is_dmdflow_dataset(dir: &Path) -> bool {
    dir.join(INFO_PATH).is_file() && dir.join(DMDFLOW_PATH).is_file()
}

/// A feature's storage type, as `dtype` in `meta/info.json`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    Float32,
    Int64,
    /// PNG bytes embedded in the frames parquet.
    Image,
    /// An mp4 per episode under `videos/`.
    Video,
}

impl Dtype {
    pub fn name(self) -> &'static str {
        match self {
            Dtype::Float32 => "float32",
            Dtype::Int64 => "int64",
            Dtype::Image => "image",
            Dtype::Video => "video",
        }
    }

    pub fn is_visual(self) -> bool {
        matches!(self, Dtype::Image | Dtype::Video)
    }
}

/// One declared feature: its key, dtype, shape and a name for every axis or element. Every
/// feature carries names, since LeRobot's training breaks on features without them.
#[derive(Debug, Clone, PartialEq)]
pub struct Feature {
    pub key: String,
    pub dtype: Dtype,
    /// `[n]` for vectors (`[1]` is a scalar column), `[height, width, 3]` for images.
    pub shape: Vec<usize>,
    pub names: Vec<String>,
}

impl Feature {
    pub fn vector(key: &str, dtype: Dtype, names: &[&str]) -> Feature {
        Feature {
            key: key.to_owned(),
            dtype,
            shape: vec![names.len()],
            names: names.iter().map(|n| (*n).to_owned()).collect(),
        }
    }

    pub fn visual(key: &str, dtype: Dtype, width: u32, height: u32) -> Feature {
        Feature {
            key: key.to_owned(),
            dtype,
            shape: vec![height as usize, width as usize, 3],
            names: vec!["height".into(), "width".into(), "channels".into()],
        }
    }

    /// Values per frame of a vector feature.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// (width, height) of an image or video feature.
    pub fn size(&self) -> (u32, u32) {
        let h = self.shape.first().copied().unwrap_or(0);
        let w = self.shape.get(1).copied().unwrap_or(0);
        (w as u32, h as u32)
    }
}

/// The five columns every frame has, in LeRobot's order.
pub fn default_features() -> Vec<Feature> {
    vec![
        Feature::vector("timestamp", Dtype::Float32, &["timestamp"]),
        Feature::vector("frame_index", Dtype::Int64, &["frame_index"]),
        Feature::vector("episode_index", Dtype::Int64, &["episode_index"]),
        Feature::vector("index", Dtype::Int64, &["index"]),
        Feature::vector("task_index", Dtype::Int64, &["task_index"]),
    ]
}

/// How video features are encoded.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Default,
    serde::Deserialize,
    serde::Serialize,
    schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum VideoCodec {
    /// AV1 with libsvtav1: LeRobot's default.
    #[default]
    Av1,
    /// H.264 with libx264, which LeRobot also decodes.
    H264,
}

impl VideoCodec {
    pub fn encoder(self) -> &'static str {
        match self {
            VideoCodec::Av1 => "libsvtav1",
            VideoCodec::H264 => "libx264",
        }
    }

    /// The codec's name as PyAV reports it (`video.codec` in info.json).
    pub fn codec_name(self) -> &'static str {
        match self {
            VideoCodec::Av1 => "av1",
            VideoCodec::H264 => "h264",
        }
    }
}

/// Encoder settings; the defaults are LeRobot's (`yuv420p`, a keyframe every 2 frames,
/// CRF 30, SVT-AV1 preset 12).
#[derive(Debug, Clone, PartialEq)]
pub struct VideoOptions {
    pub codec: VideoCodec,
    pub crf: u32,
    pub gop: u32,
    pub preset: String,
}

impl Default for VideoOptions {
    fn default() -> Self {
        VideoOptions {
            codec: VideoCodec::Av1,
            crf: 30,
            gop: 2,
            preset: "12".into(),
        }
    }
}

impl VideoOptions {
    /// The preset for the codec: a number for SVT-AV1, a name for x264.
    pub fn preset_for_codec(&self) -> String {
        match (self.codec, self.preset.parse::<u32>()) {
            (VideoCodec::H264, Ok(_)) => "veryfast".into(),
            _ => self.preset.clone(),
        }
    }
}

/// `features` of `meta/info.json`, in declaration order (the five default columns last, as
/// LeRobot writes them).
pub fn features_json(features: &[Feature], fps: u32, video: &VideoOptions) -> Value {
    let mut map = serde_json::Map::new();
    let defaults: Vec<&Feature> = default_features_ref().collect();
    for f in features.iter().chain(defaults) {
        let mut entry = serde_json::Map::new();
        entry.insert("dtype".into(), f.dtype.name().into());
        entry.insert("shape".into(), json!(f.shape));
        entry.insert("names".into(), json!(f.names));
        if f.dtype == Dtype::Video {
            let preset: Value = match video.preset_for_codec().parse::<u64>() {
                Ok(n) => n.into(),
                Err(_) => video.preset_for_codec().into(),
            };
            entry.insert(
                "info".into(),
                json!({
                    "video.height": f.shape[0],
                    "video.width": f.shape[1],
                    "video.codec": video.codec.codec_name(),
                    "video.pix_fmt": "yuv420p",
                    "video.fps": fps,
                    "video.channels": 3,
                    "has_audio": false,
                    "video.g": video.gop,
                    "video.crf": video.crf,
                    "video.preset": preset,
                    "video.fast_decode": 0,
                    "video.video_backend": "pyav",
                    "video.extra_options": {},
                    "is_depth_map": false,
                }),
            );
        }
        map.insert(f.key.clone(), Value::Object(entry));
    }
    Value::Object(map)
}

fn default_features_ref() -> impl Iterator<Item = &'static Feature> {
    static DEFAULTS: std::sync::LazyLock<Vec<Feature>> = std::sync::LazyLock::new(|| {
        default_features()
            .into_iter()
            .map(|mut f| {
                // LeRobot declares the default columns with `names: null`; we name them
                // (their own name) so that no feature lacks names.
                f.names = vec![f.key.clone()];
                f
            })
            .collect()
    });
    DEFAULTS.iter()
}

/// Totals and settings for `meta/info.json`.
#[derive(Debug, Clone)]
pub struct InfoFields {
    pub fps: u32,
    pub robot_type: Option<String>,
    pub total_episodes: u64,
    pub total_frames: u64,
    pub total_tasks: u64,
    pub chunks_size: u64,
    pub data_files_size_in_mb: u64,
    pub video_files_size_in_mb: u64,
    pub has_video: bool,
}

pub fn info_json(fields: &InfoFields, features: Value) -> Value {
    json!({
        "codebase_version": CODEBASE_VERSION,
        "fps": fields.fps,
        "features": features,
        "total_episodes": fields.total_episodes,
        "total_frames": fields.total_frames,
        "total_tasks": fields.total_tasks,
        "chunks_size": fields.chunks_size,
        "data_files_size_in_mb": fields.data_files_size_in_mb,
        "video_files_size_in_mb": fields.video_files_size_in_mb,
        "data_path": DATA_PATH_TEMPLATE,
        "video_path": if fields.has_video { Value::from(VIDEO_PATH_TEMPLATE) } else { Value::Null },
        "robot_type": fields.robot_type,
        "splits": {"train": format!("0:{}", fields.total_episodes)},
    })
}

/// Writes pretty JSON with a final newline.
pub fn write_json(path: &Path, value: &Value) -> Result<(), super::LeRobotError> {
    let mut text =
        serde_json::to_vec_pretty(value).map_err(|source| super::LeRobotError::Json {
            path: path.to_path_buf(),
            source,
        })?;
    text.push(b'\n');
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(super::LeRobotError::io("create", dir))?;
    }
    std::fs::write(path, text).map_err(super::LeRobotError::io("write", path))
}

pub fn read_json(path: &Path) -> Result<Value, super::LeRobotError> {
    let bytes = std::fs::read(path).map_err(super::LeRobotError::io("read", path))?;
    serde_json::from_slice(&bytes).map_err(|source| super::LeRobotError::Json {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunk_and_file_roll_over_at_chunks_size() {
        assert_eq!(chunk_and_file(0, 1000), (0, 0));
        assert_eq!(chunk_and_file(999, 1000), (0, 999));
        assert_eq!(chunk_and_file(1000, 1000), (1, 0));
        assert_eq!(
            video_file("observation.images.wrist", 1, 2),
            PathBuf::from("videos/observation.images.wrist/chunk-001/file-002.mp4")
        );
    }

    #[test]
    fn every_feature_has_names_and_videos_their_encoding() {
        let features = vec![
            Feature::visual("observation.images.wrist", Dtype::Video, 256, 128),
            Feature::vector("action", Dtype::Float32, &["dx", "dy"]),
        ];
        let json = features_json(&features, 10, &VideoOptions::default());
        for (key, f) in json.as_object().unwrap() {
            assert!(
                f["names"].as_array().is_some_and(|n| !n.is_empty()),
                "{key}"
            );
        }
        let video = &json["observation.images.wrist"];
        assert_eq!(video["shape"], json!([128, 256, 3]));
        assert_eq!(video["info"]["video.codec"], "av1");
        assert_eq!(video["info"]["video.g"], 2);
        assert_eq!(json["timestamp"]["dtype"], "float32");
    }
}
