//! LeRobotDataset v3.0 folders, free of the engine: the layout and `meta/info.json`
//! (`layout`), exact and mergeable feature statistics (`stats`), the parquet tables
//! (`table`), episode videos through the system's ffmpeg (`video`), the dataset writer
//! (`writer`) and the merge of several datasets into one (`merge`).
//!
//! A folder written here is what LeRobot's `LeRobotDataset` reads: `meta/info.json`,
//! `meta/stats.json`, `meta/tasks.parquet`, `meta/episodes/chunk-000/file-000.parquet`,
//! `data/chunk-XXX/file-XXX.parquet` and, for video features,
//! `videos/<key>/chunk-XXX/file-XXX.mp4`. `meta/dmdflow.json` is ours: how the dataset was
//! made and the pixel histograms a merge needs to keep image statistics exact.

pub mod layout;
pub mod merge;
pub mod stats;
pub mod table;
pub mod video;
pub mod writer;

use std::path::PathBuf;

pub use layout::{Dtype, Feature, VideoCodec, VideoOptions};
pub use merge::merge_datasets;
pub use writer::{DatasetOptions, DatasetSummary, DatasetWriter, FrameValue};

/// Everything that can go wrong writing, reading or merging a dataset.
#[derive(Debug, thiserror::Error)]
pub enum LeRobotError {
    #[error("cannot {action} {}: {source}", path.display())]
    Io {
        action: &'static str,
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: {source}", path.display())]
    Parquet {
        path: PathBuf,
        source: parquet::errors::ParquetError,
    },
    #[error("{}: {source}", path.display())]
    Arrow {
        path: PathBuf,
        source: arrow_schema::ArrowError,
    },
    #[error("{}: {source}", path.display())]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error(
        "ffmpeg is needed to encode the video feature {key} and could not be started ({source}); install it (Debian: apt-get install ffmpeg) or write images with images = \"image\""
    )]
    NoFfmpeg { key: String, source: std::io::Error },
    #[error("ffmpeg failed encoding {} (exit {status}): {stderr}", path.display())]
    Ffmpeg {
        path: PathBuf,
        status: String,
        stderr: String,
    },
    #[error("feature {key}: expected {expected}, found {found}")]
    Shape {
        key: String,
        expected: String,
        found: String,
    },
    #[error("cannot encode a frame of {key} as PNG: {source}")]
    Png {
        key: String,
        source: image::ImageError,
    },
    #[error("{}: {message}", path.display())]
    Layout { path: PathBuf, message: String },
    #[error("{}: {source}", path.display())]
    Table {
        path: PathBuf,
        source: table::TableError,
    },
    #[error(
        "datasets {} and {} differ in {what}: a merged dataset needs the same features and fps in every input",
        first.display(),
        second.display()
    )]
    Mismatch {
        first: PathBuf,
        second: PathBuf,
        what: String,
    },
    #[error("the dataset is used before it was started or after it was finished")]
    Closed,
}

impl LeRobotError {
    pub(crate) fn io(
        action: &'static str,
        path: impl Into<PathBuf>,
    ) -> impl FnOnce(std::io::Error) -> Self {
        let path = path.into();
        move |source| LeRobotError::Io {
            action,
            path,
            source,
        }
    }

    pub(crate) fn parquet(
        path: impl Into<PathBuf>,
    ) -> impl FnOnce(parquet::errors::ParquetError) -> Self {
        let path = path.into();
        move |source| LeRobotError::Parquet { path, source }
    }

    pub(crate) fn table(path: impl Into<PathBuf>) -> impl FnOnce(table::TableError) -> Self {
        let path = path.into();
        move |source| LeRobotError::Table { path, source }
    }

    pub(crate) fn arrow(path: impl Into<PathBuf>) -> impl FnOnce(arrow_schema::ArrowError) -> Self {
        let path = path.into();
        move |source| LeRobotError::Arrow { path, source }
    }
}
