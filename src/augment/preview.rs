//! Contact-sheet preview of a shard directory: owns reading shards back for a human look,
//! grouping real and synthesized views of one frame into a row, and drawing labels as arrows.
//!
//! Sheet layout: one row per chosen frame; column 0 is the frame's real view (green frame),
//! columns 1.. its synthesized views (orange frame) in `sample_index` order. Each thumbnail
//! carries its label: an arrow from the centre along the label's (x, y) translation and a
//! circle at the centre for z (filled = forward, hollow = backward), on one scale shared by
//! the whole sheet so arrows compare across thumbnails.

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

/// The shard files `dir/manifest.json` lists, each checked to lie inside `dir`.
fn read_shard_paths(dir: &Path) -> Result<Vec<PathBuf>, PreviewError> {
    let manifest_path = dir.join(MANIFEST_NAME);
    let text = std::fs::read(&manifest_path).map_err(|source| PreviewError::Io {
        action: "read",
        path: manifest_path.clone(),
        source,
    })?;
    let manifest: ShardManifest =
        serde_json::from_slice(&text).map_err(|source| PreviewError::Manifest {
            path: manifest_path.clone(),
            source,
        })?;
    manifest
        .shards
        .iter()
        .map(|s| shard_path(dir, &s.name))
        .collect()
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

impl SampleIndex {
    fn read(shards: &[PathBuf]) -> Result<SampleIndex, PreviewError> {
        let mut index = SampleIndex {
            metas: HashMap::new(),
            image_entries: HashMap::new(),
            seen_keys: HashSet::new(),
        };
        for (shard_index, shard) in shards.iter().enumerate() {
            for_each_entry(shard, |key, extension, entry| {
                index.seen_keys.insert(key.to_owned());
                if extension == "json" {
                    let data = read_entry(entry, shard, key, extension, MAX_JSON_BYTES)?;
                    let value: Value =
                        serde_json::from_slice(&data).map_err(|source| PreviewError::Json {
                            shard: shard.clone(),
                            entry: format!("{key}.{extension}"),
                            source,
                        })?;
                    if let Some(meta) = SampleMeta::from_json(&value) {
                        index.metas.insert(key.to_owned(), meta);
                    }
                } else if let Some(rank) = image_rank(extension) {
                    let better = match index.image_entries.get(key) {
                        Some((_, existing)) => image_rank(existing).is_none_or(|r| rank < r),
                        None => true,
                    };
                    if better {
                        index
                            .image_entries
                            .insert(key.to_owned(), (shard_index, extension.to_owned()));
                    }
                }
                Ok(())
            })?;
        }
        Ok(index)
    }

    fn samples(&self) -> u64 {
        self.metas.len() as u64
    }

    fn skipped(&self) -> u64 {
        (self.seen_keys.len() as u64).saturating_sub(self.samples())
    }
}

/// Real and synthesized views of each (log, frame), in key order.
fn group_by_frame(metas: &HashMap<String, SampleMeta>) -> BTreeMap<(String, u64), Group> {
    let mut groups: BTreeMap<(String, u64), Group> = BTreeMap::new();
    let mut keys: Vec<&String> = metas.keys().collect();
    keys.sort(); // HashMap order must not decide which duplicate real view wins.
    for key in keys {
        // Invariant: `key` was taken from `metas` just above.
        let meta = &metas[key];
        let group = groups.entry((meta.log.clone(), meta.frame)).or_default();
        match meta.kind {
            SampleKind::Real => {
                if group.real.is_none() {
                    group.real = Some(key.clone());
                }
            }
            SampleKind::Synthesized => group
                .synthesized
                .push((meta.sample_index.unwrap_or(u64::MAX), key.clone())),
        }
    }
    groups
}

/// Where every thumbnail goes: the chosen rows and the sheet's size.
struct Layout {
    rows: Vec<PreviewRow>,
    width: u32,
    height: u32,
    stride: u32,
}

impl Layout {
    /// Chooses rows evenly across `candidates` and places their cells.
    fn of(
        candidates: &[(&(String, u64), &Group)],
        index: &SampleIndex,
        options: &PreviewOptions,
    ) -> Result<Layout, PreviewError> {
        let rows_keys: Vec<_> = spread(candidates.len(), options.max_rows)
            .into_iter()
            .map(|i| {
                // Invariant: `spread` returns indices below `candidates.len()`.
                let (id, group) = candidates[i];
                let mut synthesized: Vec<&(u64, String)> = group.synthesized.iter().collect();
                synthesized.sort();
                let views = synthesized
                    .into_iter()
                    .take(options.max_views_per_row)
                    .map(|(_, k)| k)
                    .collect::<Vec<&String>>();
                (id, group.real.as_ref(), views)
            })
            .collect();
        let columns = 1 + rows_keys.iter().map(|r| r.2.len()).max().unwrap_or(0);
        let stride = u64::from(options.thumb + 2 * FRAME_WIDTH + GAP);
        let width = u64::from(GAP) + columns as u64 * stride;
        let height = u64::from(GAP) + rows_keys.len() as u64 * stride;
        if width > u64::from(MAX_SHEET_SIDE) || height > u64::from(MAX_SHEET_SIDE) {
            return Err(PreviewError::SheetTooLarge {
                width,
                height,
                limit: MAX_SHEET_SIDE,
            });
        }
        // All fit in u32: checked against MAX_SHEET_SIDE above.
        let stride = stride as u32;
        let rows = rows_keys
            .iter()
            .enumerate()
            .map(|(r, (id, real, views))| {
                let y = GAP + r as u32 * stride + FRAME_WIDTH;
                let cell = |key: &String, column: usize| {
                    // Invariant: every grouped key came from `metas`.
                    let meta = &index.metas[key];
                    PreviewCell {
                        key: key.clone(),
                        kind: meta.kind,
                        sample_index: meta.sample_index,
                        x: GAP + column as u32 * stride + FRAME_WIDTH,
                        y,
                        translation: meta.translation,
                        // Known once the thumbnails are decoded.
                        image_missing: true,
                    }
                };
                let mut cells: Vec<PreviewCell> = real.iter().map(|k| cell(k, 0)).collect();
                cells.extend(views.iter().enumerate().map(|(c, k)| cell(k, c + 1)));
                PreviewRow {
                    log: id.0.clone(),
                    frame: id.1,
                    cells,
                }
            })
            .collect();
        Ok(Layout {
            rows,
            width: width as u32,
            height: height as u32,
            stride,
        })
    }
}

/// Pass 2: decodes only the images that are shown, each fitted to a thumbnail.
fn decode_thumbnails(
    shards: &[PathBuf],
    index: &SampleIndex,
    rows: &[PreviewRow],
    thumb: u32,
) -> Result<HashMap<String, RgbImage>, PreviewError> {
    let wanted: HashSet<&str> = rows
        .iter()
        .flat_map(|r| &r.cells)
        .map(|c| c.key.as_str())
        .collect();
    let wanted_shards: HashSet<usize> = wanted
        .iter()
        .filter_map(|k| index.image_entries.get(*k).map(|(s, _)| *s))
        .collect();
    let mut thumbs: HashMap<String, RgbImage> = HashMap::new();
    for (shard_index, shard) in shards.iter().enumerate() {
        if !wanted_shards.contains(&shard_index) {
            continue;
        }
        for_each_entry(shard, |key, extension, entry| {
            let is_chosen = index
                .image_entries
                .get(key)
                .is_some_and(|(s, e)| *s == shard_index && e == extension);
            if !is_chosen || !wanted.contains(key) {
                return Ok(());
            }
            let data = read_entry(entry, shard, key, extension, MAX_IMAGE_BYTES)?;
            let format = if extension.ends_with("png") {
                ImageFormat::Png
            } else {
                ImageFormat::Jpeg
            };
            let decoded = image::load_from_memory_with_format(&data, format).map_err(|source| {
                PreviewError::Image {
                    shard: shard.clone(),
                    entry: format!("{key}.{extension}"),
                    source,
                }
            })?;
            thumbs.insert(key.to_owned(), fit(&decoded.to_rgb8(), thumb));
            Ok(())
        })?;
    }
    Ok(thumbs)
}

/// The translation magnitude drawn at full length: the largest on the sheet.
fn label_scale(rows: &[PreviewRow]) -> f64 {
    rows.iter()
        .flat_map(|r| &r.cells)
        .filter_map(|c| c.translation)
        .map(|[x, y, z]| x.hypot(y).max(z.abs()))
        .fold(0.0_f64, f64::max)
}

/// A thumbnail-sized grey square crossed by one diagonal, or by both when `crossed`.
fn placeholder(thumb: u32, crossed: bool) -> RgbImage {
    let mut image = RgbImage::from_pixel(thumb, thumb, Rgb(THUMB_BACKGROUND));
    let t = thumb as f32 - 1.0;
    draw_line(&mut image, (0.0, 0.0), (t, t), EMPTY_COLOUR, 1.5);
    if crossed {
        draw_line(&mut image, (0.0, t), (t, 0.0), EMPTY_COLOUR, 1.5);
    }
    image
}

/// Draws every framed, labelled thumbnail onto the sheet.
fn draw_sheet(
    layout: &Layout,
    thumbs: &HashMap<String, RgbImage>,
    label_scale: f64,
    thumb: u32,
) -> RgbImage {
    let mut sheet = RgbImage::from_pixel(layout.width, layout.height, Rgb(BACKGROUND));
    for (r, row) in layout.rows.iter().enumerate() {
        let y = GAP + r as u32 * layout.stride + FRAME_WIDTH;
        if row.cells.first().is_none_or(|c| c.kind != SampleKind::Real) {
            let empty = placeholder(thumb, true);
            place(&mut sheet, &empty, GAP + FRAME_WIDTH, y, EMPTY_COLOUR);
        }
        for cell in &row.cells {
            let mut image = match thumbs.get(&cell.key) {
                Some(t) => t.clone(),
                None => placeholder(thumb, false),
            };
            if let Some(translation) = cell.translation {
                draw_label(&mut image, translation, label_scale);
            }
            let colour = match cell.kind {
                SampleKind::Real => REAL_COLOUR,
                SampleKind::Synthesized => SYNTHESIZED_COLOUR,
            };
            place(&mut sheet, &image, cell.x, cell.y, colour);
        }
    }
    sheet
}

/// Encodes the sheet as PNG and writes it through the output commit cycle.
fn save_png(sheet: &RgbImage, out: &Path) -> Result<(), PreviewError> {
    let mut png = io::Cursor::new(Vec::new());
    sheet
        .write_to(&mut png, ImageFormat::Png)
        .map_err(|source| PreviewError::Encode {
            path: out.to_path_buf(),
            source,
        })?;
    crate::output::write_atomic(out, png.get_ref())?;
    Ok(())
}

/// Draws an arrow from `from` to `to` (pixel-centre coordinates) with a two-stroke head at
/// `to`. Edges are anti-aliased; pixels within the stroke's core get exactly `colour`.
/// Non-finite input or a non-positive thickness draws nothing; a zero-length arrow is a dot.
pub fn draw_arrow(
    rgb: &mut RgbImage,
    from: (f32, f32),
    to: (f32, f32),
    colour: [u8; 3],
    thickness: f32,
) {
    let finite = [from.0, from.1, to.0, to.1, thickness]
        .iter()
        .all(|v| v.is_finite());
    if !finite || thickness <= 0.0 {
        return;
    }
    let (dx, dy) = (to.0 - from.0, to.1 - from.1);
    let length = dx.hypot(dy);
    if length < 0.5 {
        fill_disc(rgb, to, thickness.max(1.0), colour);
        return;
    }
    draw_line(rgb, from, to, colour, thickness);
    let head = (length * 0.35).min(4.0 + 5.0 * thickness);
    let (ux, uy) = (dx / length, dy / length);
    let angle = 28.0_f32.to_radians();
    let (sin, cos) = angle.sin_cos();
    for side in [-1.0_f32, 1.0] {
        // Rotate the backwards direction by ±angle.
        let (bx, by) = (-ux, -uy);
        let rx = bx * cos - side * by * sin;
        let ry = side * bx * sin + by * cos;
        draw_line(
            rgb,
            to,
            (to.0 + rx * head, to.1 + ry * head),
            colour,
            thickness,
        );
    }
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

impl SampleMeta {
    fn from_json(value: &Value) -> Option<Self> {
        let kind = match value.get("kind")?.as_str()? {
            "real" => SampleKind::Real,
            "synthesized" => SampleKind::Synthesized,
            _ => return None,
        };
        let translation = value
            .get("label")
            .and_then(|l| l.get("translation"))
            .and_then(Value::as_array)
            .and_then(|a| match a.as_slice() {
                [x, y, z] => Some([x.as_f64()?, y.as_f64()?, z.as_f64()?]),
                _ => None,
            })
            .filter(|t| t.iter().all(|v| v.is_finite()));
        Some(Self {
            log: value.get("log")?.as_str()?.to_owned(),
            frame: value.get("frame")?.as_u64()?,
            kind,
            sample_index: value.get("sample_index").and_then(Value::as_u64),
            translation,
        })
    }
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

/// Shard names come from a file we did not write ourselves; keep reads inside `dir`.
fn shard_path(dir: &Path, name: &str) -> Result<PathBuf, PreviewError> {
    let plain = !name.is_empty()
        && name != "."
        && name != ".."
        && !name.contains('/')
        && !name.contains('\\');
    if plain {
        Ok(dir.join(name))
    } else {
        Err(PreviewError::UnsafeShardName {
            name: name.to_owned(),
        })
    }
}

/// Lower is preferred: the plain image extensions over variants such as `a.jpg`.
fn image_rank(extension: &str) -> Option<u8> {
    match extension {
        "jpg" | "jpeg" | "png" => Some(0),
        e if e.ends_with(".jpg") || e.ends_with(".jpeg") || e.ends_with(".png") => Some(1),
        _ => None,
    }
}

/// Calls `f(key, extension, entry)` for each regular file in the tar at `shard`, splitting
/// the name at the first dot of its last path component as WebDataset does.
fn for_each_entry(
    shard: &Path,
    mut f: impl FnMut(&str, &str, &mut tar::Entry<BufReader<File>>) -> Result<(), PreviewError>,
) -> Result<(), PreviewError> {
    let tar_err = |source| PreviewError::Io {
        action: "read tar",
        path: shard.to_path_buf(),
        source,
    };
    let file = File::open(shard).map_err(|source| PreviewError::Io {
        action: "open",
        path: shard.to_path_buf(),
        source,
    })?;
    let mut archive = tar::Archive::new(BufReader::new(file));
    for entry in archive.entries().map_err(tar_err)? {
        let mut entry = entry.map_err(tar_err)?;
        if entry.header().entry_type() != tar::EntryType::Regular {
            continue;
        }
        let Some(name) = entry
            .path()
            .ok()
            .and_then(|p| p.to_str().map(str::to_owned))
        else {
            continue;
        };
        let base_start = name.rfind('/').map_or(0, |i| i + 1);
        let Some(dot) = name[base_start..].find('.').map(|d| base_start + d) else {
            continue;
        };
        let (key, extension) = (&name[..dot], &name[dot + 1..]);
        f(key, extension, &mut entry)?;
    }
    Ok(())
}

fn read_entry(
    entry: &mut impl Read,
    shard: &Path,
    key: &str,
    extension: &str,
    limit: u64,
) -> Result<Vec<u8>, PreviewError> {
    let mut data = Vec::new();
    // Read one byte past the limit to tell "exactly at the limit" from "over it".
    let read = entry
        .take(limit + 1)
        .read_to_end(&mut data)
        .map_err(|source| PreviewError::Io {
            action: "read tar entry of",
            path: shard.to_path_buf(),
            source,
        })?;
    if read as u64 > limit {
        return Err(PreviewError::EntryTooLarge {
            shard: shard.to_path_buf(),
            entry: format!("{key}.{extension}"),
            bytes: read as u64,
            limit,
        });
    }
    Ok(data)
}

/// Picks `rows` of `n` indices spread evenly, each the centre of its share; all when `n <= rows`.
fn spread(n: usize, rows: usize) -> Vec<usize> {
    if n <= rows {
        return (0..n).collect();
    }
    (0..rows).map(|i| (2 * i + 1) * n / (2 * rows)).collect()
}

/// Scales `image` to fit a `side`×`side` square, keeping its aspect ratio, centred on a
/// neutral background.
fn fit(image: &RgbImage, side: u32) -> RgbImage {
    let mut out = RgbImage::from_pixel(side, side, Rgb(THUMB_BACKGROUND));
    let (w, h) = image.dimensions();
    if w == 0 || h == 0 {
        return out;
    }
    let scale = f64::from(side) / f64::from(w.max(h));
    let tw = ((f64::from(w) * scale).round() as u32).clamp(1, side);
    let th = ((f64::from(h) * scale).round() as u32).clamp(1, side);
    let resized = image::imageops::resize(image, tw, th, image::imageops::FilterType::Triangle);
    image::imageops::replace(
        &mut out,
        &resized,
        i64::from((side - tw) / 2),
        i64::from((side - th) / 2),
    );
    out
}

/// Copies `thumb` onto `sheet` at (x, y) and draws a `FRAME_WIDTH` frame around it.
fn place(sheet: &mut RgbImage, thumb: &RgbImage, x: u32, y: u32, colour: [u8; 3]) {
    let (w, h) = thumb.dimensions();
    let x0 = x.saturating_sub(FRAME_WIDTH);
    let y0 = y.saturating_sub(FRAME_WIDTH);
    for py in y0..(y + h + FRAME_WIDTH).min(sheet.height()) {
        for px in x0..(x + w + FRAME_WIDTH).min(sheet.width()) {
            sheet.put_pixel(px, py, Rgb(colour));
        }
    }
    image::imageops::replace(sheet, thumb, i64::from(x), i64::from(y));
}

/// Draws a label on a square thumbnail; `scale` is the magnitude drawn at full length.
fn draw_label(thumb: &mut RgbImage, [x, y, z]: [f64; 3], scale: f64) {
    let side = thumb.width().min(thumb.height()) as f32;
    let centre = (
        (thumb.width() as f32 - 1.0) / 2.0,
        (thumb.height() as f32 - 1.0) / 2.0,
    );
    let thickness = (side / 64.0).max(2.0);
    let norm_xy = x.hypot(y);
    if (norm_xy == 0.0 && z == 0.0) || scale <= 0.0 {
        fill_disc(thumb, centre, thickness + 1.0, OUTLINE_COLOUR);
        fill_disc(thumb, centre, thickness, ARROW_COLOUR);
        return;
    }
    let radius = Z_CIRCLE_FRACTION * side * (z.abs() / scale) as f32;
    if radius >= 1.0 {
        if z > 0.0 {
            fill_disc(thumb, centre, radius + 1.0, OUTLINE_COLOUR);
            fill_disc(thumb, centre, radius, ARROW_COLOUR);
        } else {
            draw_ring(thumb, centre, radius, thickness + 2.0, OUTLINE_COLOUR);
            draw_ring(thumb, centre, radius, thickness, ARROW_COLOUR);
        }
    }
    if norm_xy > 0.0 {
        let length = ARROW_FRACTION * side * (norm_xy / scale) as f32;
        let tip = (
            centre.0 + (x / norm_xy) as f32 * length,
            centre.1 + (y / norm_xy) as f32 * length,
        );
        draw_arrow(thumb, centre, tip, OUTLINE_COLOUR, thickness + 2.0);
        draw_arrow(thumb, centre, tip, ARROW_COLOUR, thickness);
    }
}

/// Anti-aliased shape rasteriser: `distance(px, py)` is how far a pixel centre lies outside
/// the shape (negative inside); only the given bounding box is visited.
fn paint(
    rgb: &mut RgbImage,
    bounds: (f32, f32, f32, f32),
    colour: [u8; 3],
    distance: impl Fn(f32, f32) -> f32,
) {
    let (min_x, min_y, max_x, max_y) = bounds;
    if rgb.width() == 0 || rgb.height() == 0 {
        return;
    }
    // Clamp in float space first so huge coordinates cannot overflow the casts or loops.
    let x0 = min_x.floor().max(0.0);
    let y0 = min_y.floor().max(0.0);
    let x1 = max_x.ceil().min(rgb.width() as f32 - 1.0);
    let y1 = max_y.ceil().min(rgb.height() as f32 - 1.0);
    if !(x0 <= x1 && y0 <= y1) {
        return;
    }
    for py in y0 as u32..=y1 as u32 {
        for px in x0 as u32..=x1 as u32 {
            let coverage = (0.5 - distance(px as f32, py as f32)).clamp(0.0, 1.0);
            if coverage > 0.0 {
                let pixel = rgb.get_pixel_mut(px, py);
                for (channel, &target) in pixel.0.iter_mut().zip(&colour) {
                    let blended =
                        f32::from(*channel) * (1.0 - coverage) + f32::from(target) * coverage;
                    *channel = blended.round().clamp(0.0, 255.0) as u8;
                }
            }
        }
    }
}

fn draw_line(rgb: &mut RgbImage, a: (f32, f32), b: (f32, f32), colour: [u8; 3], thickness: f32) {
    let half = thickness / 2.0;
    let margin = half + 1.0;
    let bounds = (
        a.0.min(b.0) - margin,
        a.1.min(b.1) - margin,
        a.0.max(b.0) + margin,
        a.1.max(b.1) + margin,
    );
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let length_sq = dx * dx + dy * dy;
    paint(rgb, bounds, colour, |px, py| {
        let t = if length_sq > 0.0 {
            (((px - a.0) * dx + (py - a.1) * dy) / length_sq).clamp(0.0, 1.0)
        } else {
            0.0
        };
        (px - (a.0 + t * dx)).hypot(py - (a.1 + t * dy)) - half
    });
}

fn fill_disc(rgb: &mut RgbImage, centre: (f32, f32), radius: f32, colour: [u8; 3]) {
    let m = radius + 1.0;
    let bounds = (centre.0 - m, centre.1 - m, centre.0 + m, centre.1 + m);
    paint(rgb, bounds, colour, |px, py| {
        (px - centre.0).hypot(py - centre.1) - radius
    });
}

fn draw_ring(rgb: &mut RgbImage, centre: (f32, f32), radius: f32, thickness: f32, colour: [u8; 3]) {
    let half = thickness / 2.0;
    let m = radius + half + 1.0;
    let bounds = (centre.0 - m, centre.1 - m, centre.0 + m, centre.1 + m);
    paint(rgb, bounds, colour, |px, py| {
        ((px - centre.0).hypot(py - centre.1) - radius).abs() - half
    });
}

#[cfg(test)]
mod tests {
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

    #[test]
    fn draw_arrow_colours_its_shaft_and_head_and_survives_bad_input() {
        let mut img = RgbImage::new(50, 50);
        draw_arrow(&mut img, (5.0, 25.0), (45.0, 25.0), [255, 0, 0], 3.0);
        assert_eq!(img.get_pixel(25, 25).0, [255, 0, 0]);
        assert_eq!(img.get_pixel(25, 10).0, [0, 0, 0]);
        // The head strokes go back and to both sides from the tip.
        assert_eq!(img.get_pixel(41, 23).0[0], 255);
        assert_eq!(img.get_pixel(41, 27).0[0], 255);
        // Degenerate and hostile input must not panic.
        draw_arrow(&mut img, (10.0, 10.0), (10.0, 10.0), [0, 255, 0], 2.0);
        assert_eq!(img.get_pixel(10, 10).0, [0, 255, 0]);
        draw_arrow(&mut img, (f32::NAN, 0.0), (1.0, 1.0), [1, 1, 1], 2.0);
        draw_arrow(&mut img, (-1e30, -1e30), (1e30, 1e30), [0, 0, 255], 1.0);
        draw_arrow(&mut img, (0.0, 0.0), (10.0, 0.0), [1, 1, 1], -1.0);
        draw_arrow(
            &mut RgbImage::new(0, 0),
            (0.0, 0.0),
            (3.0, 3.0),
            [1, 1, 1],
            1.0,
        );
    }
}
