//! The training set: every sample of the given shard folders, each view prepared once the way
//! the policy will see it live (`models::policy::Preprocess`: centre square, resize), its
//! label read from the sample record, split into training and validation by source frame.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::augment::shard_read::{SampleFiles, ShardFolder, ShardReadError};
use crate::models::policy::{PolicyError, Preprocess};
use crate::rng::mix64;

/// Why the training set could not be read.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error(transparent)]
    Shards(#[from] ShardReadError),
    #[error("{}: no shard folder here or in its subfolders (a folder with a manifest.json of format `webdataset`, written by shard-write)", path.display())]
    NoShards { path: PathBuf },
    #[error("{}: sample `{key}`: {problem}", shard.display())]
    Sample {
        shard: PathBuf,
        key: String,
        problem: String,
    },
    #[error("{}: sample `{key}`: its view does not decode: {source}", shard.display())]
    Image {
        shard: PathBuf,
        key: String,
        source: Box<image::ImageError>,
    },
    #[error("{}: sample `{key}`: {source}", shard.display())]
    Prepare {
        shard: PathBuf,
        key: String,
        source: Box<PolicyError>,
    },
    #[error("sample key `{key}` appears in {} and in {}: a folder was given twice, or two runs share a log name", first.display(), second.display())]
    Duplicate {
        key: String,
        first: PathBuf,
        second: PathBuf,
    },
    #[error(
        "{with} of {total} samples have a {head} label and {without} do not: mixed shards (every sample must have it, or none)"
    )]
    MixedHeads {
        head: &'static str,
        with: usize,
        without: usize,
        total: usize,
    },
    #[error("no samples to train on{}", if *real_only { " (--real-only keeps only real views, and there are none)" } else { "" })]
    Empty { real_only: bool },
    #[error(
        "validation fraction {fraction} leaves {train} training samples: use a smaller --val-fraction"
    )]
    NoTraining { fraction: f64, train: usize },
}

/// Real frame or synthesized view, as the sample record says.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    Real,
    Synthesized,
}

/// One training example, prepared.
#[derive(Debug, Clone)]
pub struct Example {
    pub key: String,
    pub kind: Kind,
    /// `side` x `side` RGB8, already cropped and resized.
    pub pixels: Vec<u8>,
    pub translation: [f32; 3],
    pub rotation: Option<[f32; 3]>,
    pub gripper: Option<f32>,
}

/// Counts of examples by split and kind, as the report lists them.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq, Eq)]
pub struct Counts {
    pub real: usize,
    pub synthesized: usize,
}

impl Counts {
    fn of(examples: &[Example]) -> Counts {
        let real = examples.iter().filter(|e| e.kind == Kind::Real).count();
        Counts {
            real,
            synthesized: examples.len() - real,
        }
    }
}

/// One shard folder that went into training.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Eq)]
pub struct SourceFolder {
    pub path: PathBuf,
    pub samples: u64,
    pub manifest_sha256: String,
}

/// The whole set, split.
#[derive(Debug)]
pub struct Dataset {
    pub train: Vec<Example>,
    pub validation: Vec<Example>,
    pub folders: Vec<SourceFolder>,
    /// Samples present in the shards but left out by `--real-only`.
    pub left_out_synthesized: usize,
    /// Which optional heads every sample has a label for.
    pub rotation: bool,
    pub gripper: bool,
    /// The labels' `translation_units` (all samples agree, or this is `"mixed"`).
    pub translation_units: String,
}

/// What to read and how.
#[derive(Debug, Clone)]
pub struct DatasetOptions {
    pub paths: Vec<PathBuf>,
    pub real_only: bool,
    pub val_fraction: f64,
    pub seed: u64,
    pub preprocess: Preprocess,
}

#[derive(Deserialize)]
struct Record {
    kind: Kind,
    log: String,
    frame: u64,
    label: Label,
}

#[derive(Deserialize)]
struct Label {
    translation: [f64; 3],
    rotation: Option<[f64; 3]>,
    gripper: Option<f64>,
    #[serde(default)]
    translation_units: Option<String>,
}

/// The shard folders under each path: the path itself when it is one, else its subfolders
/// that are (a bulk run's output), in name order.
pub fn shard_folders(paths: &[PathBuf]) -> Result<Vec<PathBuf>, DatasetError> {
    let mut folders = Vec::new();
    for path in paths {
        if is_webdataset(path) {
            folders.push(path.clone());
            continue;
        }
        let entries = std::fs::read_dir(path).map_err(|source| ShardReadError::Io {
            action: "list",
            path: path.clone(),
            source,
        })?;
        let mut found: Vec<PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_dir() && is_webdataset(p))
            .collect();
        if found.is_empty() {
            return Err(DatasetError::NoShards { path: path.clone() });
        }
        found.sort();
        folders.extend(found);
    }
    Ok(folders)
}

fn is_webdataset(dir: &Path) -> bool {
    ShardFolder::is_shard_folder(dir)
        && std::fs::read(dir.join("manifest.json"))
            .ok()
            .and_then(|b| serde_json::from_slice::<Value>(&b).ok())
            .is_some_and(|v| v["format"] == crate::augment::shard::FORMAT)
}

/// Reads every sample, prepares its view and splits the set.
pub fn load(options: &DatasetOptions) -> Result<Dataset, DatasetError> {
    let mut examples: Vec<(u64, Example)> = Vec::new();
    let mut seen: BTreeMap<String, PathBuf> = BTreeMap::new();
    let mut folders = Vec::new();
    let mut left_out_synthesized = 0;
    let mut units: Option<String> = None;
    for dir in shard_folders(&options.paths)? {
        let folder = ShardFolder::open(&dir)?;
        folder.for_each_sample(|shard, files| {
            if let Some(first) = seen.get(&files.key) {
                return Err(DatasetError::Duplicate {
                    key: files.key.clone(),
                    first: first.clone(),
                    second: shard.to_path_buf(),
                });
            }
            seen.insert(files.key.clone(), shard.to_path_buf());
            match example(shard, files, options)? {
                Parsed::LeftOut => left_out_synthesized += 1,
                Parsed::Example(group, example, unit) => {
                    units = Some(match units.take() {
                        None => unit,
                        Some(u) if u == unit => u,
                        Some(_) => "mixed".to_owned(),
                    });
                    examples.push((group, example));
                }
            }
            Ok(())
        })?;
        folders.push(SourceFolder {
            path: dir.clone(),
            samples: folder.manifest.samples,
            manifest_sha256: folder.manifest_sha256.clone(),
        });
    }
    if examples.is_empty() {
        return Err(DatasetError::Empty {
            real_only: options.real_only,
        });
    }
    let rotation = agreed_head(&examples, "rotation", |e| e.rotation.is_some())?;
    let gripper = agreed_head(&examples, "gripper", |e| e.gripper.is_some())?;

    // Split by source frame, so the views synthesized from a held-out frame are held out
    // with it; the draw depends only on the seed and the frame, not on the other samples.
    let threshold = (options.val_fraction.clamp(0.0, 1.0) * u64::MAX as f64) as u64;
    let (mut train, mut validation) = (Vec::new(), Vec::new());
    for (group, example) in examples {
        if options.val_fraction > 0.0 && mix64(group ^ mix64(options.seed)) < threshold {
            validation.push(example);
        } else {
            train.push(example);
        }
    }
    if train.is_empty() {
        return Err(DatasetError::NoTraining {
            fraction: options.val_fraction,
            train: 0,
        });
    }
    Ok(Dataset {
        train,
        validation,
        folders,
        left_out_synthesized,
        rotation,
        gripper,
        translation_units: units.unwrap_or_default(),
    })
}

impl Dataset {
    pub fn train_counts(&self) -> Counts {
        Counts::of(&self.train)
    }

    pub fn validation_counts(&self) -> Counts {
        Counts::of(&self.validation)
    }
}

fn agreed_head(
    examples: &[(u64, Example)],
    head: &'static str,
    has: impl Fn(&Example) -> bool,
) -> Result<bool, DatasetError> {
    let with = examples.iter().filter(|(_, e)| has(e)).count();
    match with {
        0 => Ok(false),
        n if n == examples.len() => Ok(true),
        _ => Err(DatasetError::MixedHeads {
            head,
            with,
            without: examples.len() - with,
            total: examples.len(),
        }),
    }
}

enum Parsed {
    /// A synthesized view, left out by `--real-only`.
    LeftOut,
    Example(u64, Example, String),
}

fn example(
    shard: &Path,
    files: SampleFiles,
    options: &DatasetOptions,
) -> Result<Parsed, DatasetError> {
    let key = files.key;
    let problem = |problem: String| DatasetError::Sample {
        shard: shard.to_path_buf(),
        key: key.clone(),
        problem,
    };
    let Some(json) = files.files.get("json") else {
        return Err(problem("no .json record".to_owned()));
    };
    let record: Record = serde_json::from_slice(json)
        .map_err(|e| problem(format!("its .json is not a labeled sample record: {e}")))?;
    if options.real_only && record.kind == Kind::Synthesized {
        return Ok(Parsed::LeftOut);
    }
    let Some(view) = files.files.get("jpg").or_else(|| files.files.get("png")) else {
        return Err(problem("no .jpg or .png view".to_owned()));
    };
    let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
    let label = &record.label;
    if !finite(&label.translation)
        || !label.rotation.is_none_or(|r| finite(&r))
        || !label.gripper.is_none_or(f64::is_finite)
    {
        return Err(problem("its label has a non-finite value".to_owned()));
    }
    let rgb = image::load_from_memory(view)
        .map_err(|source| DatasetError::Image {
            shard: shard.to_path_buf(),
            key: key.clone(),
            source: Box::new(source),
        })?
        .to_rgb8();
    let mut rgb = rgb;
    if let Some(mask) = files.files.get("mask.png") {
        let mask = image::load_from_memory(mask)
            .map_err(|source| DatasetError::Image {
                shard: shard.to_path_buf(),
                key: key.clone(),
                source: Box::new(source),
            })?
            .to_luma8();
        if mask.dimensions() != rgb.dimensions() {
            return Err(problem(format!(
                "its mask is {}x{}, its view {}x{}",
                mask.width(),
                mask.height(),
                rgb.width(),
                rgb.height()
            )));
        }
        let (w, h) = (rgb.width() as usize, rgb.height() as usize);
        let valid: Vec<bool> = mask.as_raw().iter().map(|&v| v > 127).collect();
        fill_invalid(&mut rgb, &valid, w, h);
    }
    let pixels = options
        .preprocess
        .square_pixels(rgb.as_raw(), rgb.width(), rgb.height())
        .map_err(|source| DatasetError::Prepare {
            shard: shard.to_path_buf(),
            key: key.clone(),
            source: Box::new(source),
        })?;
    let group = mix64(name_hash(&record.log) ^ mix64(record.frame));
    let f3 = |v: [f64; 3]| v.map(|x| x as f32);
    Ok(Parsed::Example(
        group,
        Example {
            key: key.clone(),
            kind: record.kind,
            pixels,
            translation: f3(label.translation),
            rotation: label.rotation.map(f3),
            gripper: label.gripper.map(|g| g as f32),
        },
        label
            .translation_units
            .clone()
            .unwrap_or_else(|| "unknown".to_owned()),
    ))
}

/// Overwrites the pixels a synthesizer had no source for (`valid` false) with the nearest
/// valid pixel of their row, or where a row has none, with the nearest row that has: the
/// black of an empty pixel would tell the network where the view was perturbed to, which no
/// real frame can. The fill replicates edges as the trainer's shift augmentation does
/// (`augment`), so filled borders look like the borders every augmented real frame has.
pub fn fill_invalid(rgb: &mut image::RgbImage, valid: &[bool], w: usize, h: usize) {
    let pixels: &mut [u8] = rgb;
    let mut row_has_valid = vec![false; h];
    for (y, has) in row_has_valid.iter_mut().enumerate() {
        let row = &valid[y * w..(y + 1) * w];
        let Some(first) = row.iter().position(|&v| v) else {
            continue;
        };
        *has = true;
        // Left of the first valid pixel: the first; after it, the last valid one seen, then
        // a second pass from the right for gaps closer to a later valid pixel.
        let mut nearest = vec![first; w];
        let mut last = first;
        for (x, n) in nearest.iter_mut().enumerate().skip(first) {
            if row[x] {
                last = x;
            }
            *n = last;
        }
        let mut next: Option<usize> = None;
        for x in (0..w).rev() {
            if row[x] {
                next = Some(x);
            } else if let Some(nx) = next
                && (nx - x) < x.abs_diff(nearest[x])
            {
                nearest[x] = nx;
            }
        }
        for x in 0..w {
            if !row[x] {
                let (to, from) = (3 * (y * w + x), 3 * (y * w + nearest[x]));
                pixels.copy_within(from..from + 3, to);
            }
        }
    }
    for y in 0..h {
        if row_has_valid[y] {
            continue;
        }
        let source = (0..h)
            .filter(|&r| row_has_valid[r])
            .min_by_key(|&r| r.abs_diff(y));
        if let Some(r) = source {
            let (to, from) = (3 * y * w, 3 * r * w);
            pixels.copy_within(from..from + 3 * w, to);
        }
    }
}

/// FNV-1a of a log name: a stable number for grouping its frames.
fn name_hash(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn invalid_pixels_take_the_nearest_valid_pixel_and_empty_rows_the_nearest_row() {
        let (w, h) = (5usize, 3usize);
        let mut rgb = image::RgbImage::from_fn(w as u32, h as u32, |x, y| {
            image::Rgb([(10 * x + 100 * y) as u8, 0, 0])
        });
        // Row 0: valid at x = 1 and 4; row 1: none valid; row 2: all valid.
        let mut valid = vec![false; w * h];
        valid[1] = true;
        valid[4] = true;
        for x in 0..w {
            valid[2 * w + x] = true;
        }
        fill_invalid(&mut rgb, &valid, w, h);
        let red = |x: u32, y: u32| rgb.get_pixel(x, y)[0];
        // Row 0: x0 <- x1, x2 <- x1 (1 away vs 2), x3 <- x4.
        assert_eq!(
            (0..5).map(|x| red(x, 0)).collect::<Vec<_>>(),
            [10, 10, 10, 40, 40]
        );
        // Row 1 is a copy of its nearest filled row (row 0 and row 2 tie: the first).
        assert_eq!(
            (0..5).map(|x| red(x, 1)).collect::<Vec<_>>(),
            [10, 10, 10, 40, 40]
        );
        assert_eq!(red(3, 2), 230);
    }
}
