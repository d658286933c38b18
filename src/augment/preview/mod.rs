//! Contact-sheet preview of a shard directory: owns reading shards back for a human look,
//! grouping real and synthesized views of one frame into a row, and drawing labels as arrows.
//!
//! Sheet layout: one row per chosen frame; column 0 is the frame's real view (green frame),
//! columns 1.. its synthesized views (orange frame) in `sample_index` order. Each thumbnail
//! carries its label: an arrow from the centre along the label's (x, y) translation and a
//! circle at the centre for z (filled = forward, hollow = backward), on one scale shared by
//! the whole sheet so arrows compare across thumbnails.

mod read;
mod sheet;
#[cfg(test)]
mod tests;

use read::{for_each_entry, group_by_frame, read_entry, read_shard_paths};
use sheet::{decode_thumbnails, draw_sheet, label_scale, save_png};

use std::collections::{BTreeMap, HashMap, HashSet};
use std::fs::File;
use std::io::{self, BufReader, Read};
use std::path::{Path, PathBuf};

use image::{ImageFormat, Rgb, RgbImage};
use serde::Serialize;
use serde_json::Value;

use super::shard::{MANIFEST_NAME, ShardManifest};

/// Frame colour of real views.
pub const REAL_COLOUR: [u8; 3] = [40, 200, 60];

/// Frame colour of synthesized views.
pub const SYNTHESIZED_COLOUR: [u8; 3] = [255, 140, 0];

/// Colour of label arrows and z circles; drawn over a black outline so it shows on any image.
pub const ARROW_COLOUR: [u8; 3] = [0, 230, 255];

/// Frame colour of a column with no sample (a frame without a real view).
const EMPTY_COLOUR: [u8; 3] = [90, 90, 90];

const OUTLINE_COLOUR: [u8; 3] = [0, 0, 0];

const BACKGROUND: [u8; 3] = [24, 24, 24];

const THUMB_BACKGROUND: [u8; 3] = [48, 48, 48];

/// Width of the coloured frame around each thumbnail, in pixels.
pub const FRAME_WIDTH: u32 = 3;

/// Gap between framed thumbnails and around the sheet, in pixels.
pub const GAP: u32 = 8;

/// Longest arrow, as a fraction of the thumbnail size.
pub const ARROW_FRACTION: f32 = 0.4;

/// Radius of the z circle at the sheet's largest magnitude, as a fraction of the thumbnail.
pub const Z_CIRCLE_FRACTION: f32 = 0.12;

const MAX_SHEET_SIDE: u32 = 16_384;

const MAX_THUMB: u32 = 2_048;

const MIN_THUMB: u32 = 16;

/// Entries are read whole; these bound what a corrupt header can make us allocate.
const MAX_JSON_BYTES: u64 = 16 << 20;

const MAX_IMAGE_BYTES: u64 = 256 << 20;

/// What to render and where.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PreviewOptions {
    /// PNG to write.
    pub out: PathBuf,
    /// Rows (frames) at most; chosen evenly across frames with synthesized views.
    pub max_rows: usize,
    /// Synthesized views per row at most (the real view's column comes on top).
    pub max_views_per_row: usize,
    /// Thumbnail side in pixels.
    pub thumb: u32,
}

impl PreviewOptions {
    /// Defaults: 8 rows, 4 synthesized views per row, 160 px thumbnails.
    pub fn new(out: impl Into<PathBuf>) -> Self {
        Self {
            out: out.into(),
            max_rows: 8,
            max_views_per_row: 4,
            thumb: 160,
        }
    }
}

/// Real or synthesized, from the sample JSON's `"kind"`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SampleKind {
    Real,
    Synthesized,
}

/// One thumbnail on the sheet.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PreviewCell {
    pub key: String,
    pub kind: SampleKind,
    pub sample_index: Option<u64>,
    /// Top-left pixel of the thumbnail (inside its frame) on the sheet.
    pub x: u32,
    pub y: u32,
    /// `label.translation`, if the sample had a usable one.
    pub translation: Option<[f64; 3]>,
    /// Whether the sample had no decodable image entry (a placeholder was drawn).
    pub image_missing: bool,
}

/// One row: the real view (if any) first, then synthesized views.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PreviewRow {
    pub log: String,
    pub frame: u64,
    pub cells: Vec<PreviewCell>,
}

/// What was read and drawn.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PreviewSummary {
    pub out: PathBuf,
    pub width: u32,
    pub height: u32,
    pub thumb: u32,
    /// Samples with a usable JSON entry.
    pub samples: u64,
    /// Samples skipped: no JSON entry, or JSON without `log`/`frame`/a known `kind`.
    pub skipped: u64,
    /// Distinct (log, frame) pairs.
    pub frames: usize,
    pub frames_with_synthesized: usize,
    /// Translation magnitude (metres, or whatever the labels use) drawn at full length.
    pub label_scale: f64,
    pub rows: Vec<PreviewRow>,
}

/// Why no sheet could be made.
#[derive(Debug, thiserror::Error)]
pub enum PreviewError {
    #[error("could not {action} {path}: {source}")]
    Io {
        action: &'static str,
        path: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error("{path} is not a shard manifest: {source}")]
    Manifest {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("manifest names shard {name:?}: expected a plain file name inside the shard directory")]
    UnsafeShardName { name: String },
    #[error("entry {entry:?} in {shard} is {bytes} bytes: expected at most {limit}")]
    EntryTooLarge {
        shard: PathBuf,
        entry: String,
        bytes: u64,
        limit: u64,
    },
    #[error("entry {entry:?} in {shard} is not valid JSON: {source}")]
    Json {
        shard: PathBuf,
        entry: String,
        #[source]
        source: serde_json::Error,
    },
    #[error("entry {entry:?} in {shard} is not a decodable image: {source}")]
    Image {
        shard: PathBuf,
        entry: String,
        #[source]
        source: image::ImageError,
    },
    #[error(
        "nothing to preview: {samples} samples over {frames} frames, none with a synthesized view"
    )]
    NoSynthesizedFrames { samples: u64, frames: usize },
    #[error("invalid preview option {field} = {value}: expected {expected}")]
    InvalidOptions {
        field: &'static str,
        value: String,
        expected: &'static str,
    },
    #[error(
        "sheet would be {width}x{height} px: expected at most {limit} px a side (fewer rows, views or a smaller thumb)"
    )]
    SheetTooLarge { width: u64, height: u64, limit: u32 },
    #[error("could not write PNG {path}: {source}")]
    Encode {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    #[error(transparent)]
    Output(#[from] crate::output::OutputError),
}

/// Renders a contact sheet of the shards in `dir` (as listed by its `manifest.json`) to
/// `options.out` as PNG.
pub fn contact_sheet(dir: &Path, options: &PreviewOptions) -> Result<PreviewSummary, PreviewError> {
    validate_options(options)?;
    let shards = read_shard_paths(dir)?;
    let index = SampleIndex::read(&shards)?;
    let groups = group_by_frame(&index.metas);
    let candidates: Vec<(&(String, u64), &Group)> = groups
        .iter()
        .filter(|(_, g)| !g.synthesized.is_empty())
        .collect();
    if candidates.is_empty() {
        return Err(PreviewError::NoSynthesizedFrames {
            samples: index.samples(),
            frames: groups.len(),
        });
    }
    let layout = Layout::of(&candidates, &index, options)?;
    let thumbs = decode_thumbnails(&shards, &index, &layout.rows, options.thumb)?;
    let label_scale = label_scale(&layout.rows);
    let sheet = draw_sheet(&layout, &thumbs, label_scale, options.thumb);
    save_png(&sheet, &options.out)?;

    let mut rows = layout.rows;
    for cell in rows.iter_mut().flat_map(|r| &mut r.cells) {
        // A sample whose image entry existed but was not decoded cannot happen (decode
        // errors are returned), so "missing" means no thumbnail was made.
        cell.image_missing = !thumbs.contains_key(&cell.key);
    }
    Ok(PreviewSummary {
        out: options.out.clone(),
        width: layout.width,
        height: layout.height,
        thumb: options.thumb,
        samples: index.samples(),
        skipped: index.skipped(),
        frames: groups.len(),
        frames_with_synthesized: candidates.len(),
        label_scale,
        rows,
    })
}

/// Pass 1 over the shards, metadata only, so memory stays small however large the run is.
struct SampleIndex {
    /// Samples with a usable JSON entry, by key.
    metas: HashMap<String, SampleMeta>,
    /// The best image entry of each key: (shard index, extension).
    image_entries: HashMap<String, (usize, String)>,
    /// Every key seen, usable or not.
    seen_keys: HashSet<String>,
}

/// Where every thumbnail goes: the chosen rows and the sheet's size.
struct Layout {
    rows: Vec<PreviewRow>,
    width: u32,
    height: u32,
    stride: u32,
}

#[derive(Debug, Default)]
struct Group {
    real: Option<String>,
    synthesized: Vec<(u64, String)>,
}

#[derive(Debug)]
struct SampleMeta {
    log: String,
    frame: u64,
    kind: SampleKind,
    sample_index: Option<u64>,
    translation: Option<[f64; 3]>,
}

fn validate_options(options: &PreviewOptions) -> Result<(), PreviewError> {
    if !(MIN_THUMB..=MAX_THUMB).contains(&options.thumb) {
        return Err(PreviewError::InvalidOptions {
            field: "thumb",
            value: options.thumb.to_string(),
            expected: "16..=2048 pixels",
        });
    }
    if options.max_rows == 0 {
        return Err(PreviewError::InvalidOptions {
            field: "max_rows",
            value: "0".to_owned(),
            expected: "at least 1",
        });
    }
    Ok(())
}
