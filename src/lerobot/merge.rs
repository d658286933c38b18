//! Several datasets with the same features and fps as one: episodes in input order and
//! renumbered, frame indices contiguous, tasks merged by their text, data files and videos
//! carried over under new file numbers (videos hard-linked where the file system allows),
//! and statistics recomputed exactly (numbers from the merged frames, pixels from the
//! inputs' histograms), so the result equals a dataset written in one run.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use arrow_array::{Array, RecordBatch, StringArray};
use serde_json::{Map, Value, json};

use super::LeRobotError;
use super::layout::{
    self, DMDFLOW_PATH, INFO_PATH, STATS_PATH, TASKS_PATH, chunk_and_file, read_json, write_json,
};
use super::stats::{FeatureStats, PixelHistogram};
use super::table::{self, ParquetFile, int_column, numeric_values, with_int_columns};
use super::writer::{DMDFLOW_FORMAT, DatasetSummary};

/// Parquet files under `dir/sub`, in chunk and file order.
fn parquet_files(dir: &Path, sub: &str) -> Result<Vec<PathBuf>, LeRobotError> {
    let base = dir.join(sub);
    let mut files = Vec::new();
    let chunks = std::fs::read_dir(&base).map_err(LeRobotError::io("list", &base))?;
    for chunk in chunks.flatten() {
        let entries =
            std::fs::read_dir(chunk.path()).map_err(LeRobotError::io("list", chunk.path()))?;
        for e in entries.flatten() {
            if e.path().extension().is_some_and(|x| x == "parquet") {
                files.push(e.path());
            }
        }
    }
    files.sort();
    Ok(files)
}

/// The task strings of a dataset, by task index.
fn read_tasks(dir: &Path) -> Result<Vec<String>, LeRobotError> {
    let path = dir.join(TASKS_PATH);
    let mut tasks = BTreeMap::new();
    for batch in table::read_row_groups(&path)? {
        let indices = int_column(&batch, "task_index");
        let names = batch
            .column_by_name("task")
            .and_then(|c| c.as_any().downcast_ref::<StringArray>());
        let (Some(indices), Some(names)) = (indices, names) else {
            return Err(LeRobotError::Layout {
                path,
                message: "expected columns task_index (int64) and task (string)".into(),
            });
        };
        for row in 0..batch.num_rows() {
            tasks.insert(indices.value(row), names.value(row).to_owned());
        }
    }
    Ok(tasks.into_values().collect())
}

fn int_values(batch: &RecordBatch, name: &str, path: &Path) -> Result<Vec<i64>, LeRobotError> {
    int_column(batch, name)
        .map(|c| c.values().to_vec())
        .ok_or_else(|| LeRobotError::Layout {
            path: path.to_path_buf(),
            message: format!("expected an int64 column {name}"),
        })
}

/// Merges `inputs` (dataset folders, in the order their episodes are to come) into `out`,
/// which must not exist yet.
pub fn merge_datasets(inputs: &[PathBuf], out: &Path) -> Result<DatasetSummary, LeRobotError> {
    let first = inputs.first().ok_or_else(|| LeRobotError::Layout {
        path: out.to_path_buf(),
        message: "no datasets to merge".into(),
    })?;
    let info0 = read_json(&first.join(INFO_PATH))?;
    let features = info0["features"].as_object().cloned().unwrap_or_default();
    let chunks_size = info0["chunks_size"]
        .as_u64()
        .unwrap_or(layout::DEFAULT_CHUNKS_SIZE);
    let video_keys: Vec<String> = features
        .iter()
        .filter(|(_, f)| f["dtype"] == "video")
        .map(|(k, _)| k.clone())
        .collect();
    std::fs::create_dir_all(out).map_err(LeRobotError::io("create", out))?;

    let mut tasks: Vec<String> = Vec::new();
    let mut values: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    let mut pixels: BTreeMap<String, PixelHistogram> = BTreeMap::new();
    let mut episode_batches = Vec::new();
    let mut made_by = Vec::new();
    let (mut episodes, mut frames, mut data_files, mut bytes) = (0i64, 0i64, 0u64, 0u64);
    let mut video_files: BTreeMap<String, u64> = BTreeMap::new();

    for input in inputs {
        let info = read_json(&input.join(INFO_PATH))?;
        for what in ["fps", "features"] {
            if info[what] != info0[what] {
                return Err(LeRobotError::Mismatch {
                    first: first.clone(),
                    second: input.clone(),
                    what: what.into(),
                });
            }
        }
        let own = read_json(&input.join(DMDFLOW_PATH))?;
        if own["format"] != DMDFLOW_FORMAT {
            return Err(LeRobotError::Layout {
                path: input.join(DMDFLOW_PATH),
                message: format!("expected format {DMDFLOW_FORMAT}"),
            });
        }
        made_by.push(json!({"dataset": input.file_name().map(|n| n.to_string_lossy().into_owned()), "made_by": own["made_by"]}));
        for (key, h) in own["pixel_histograms"].as_object().into_iter().flatten() {
            let h = PixelHistogram::from_json(h).ok_or_else(|| LeRobotError::Layout {
                path: input.join(DMDFLOW_PATH),
                message: format!("pixel_histograms.{key} is not 3 x 256 counts"),
            })?;
            pixels.entry(key.clone()).or_default().add(&h);
        }
        let task_map: Vec<i64> = read_tasks(input)?
            .into_iter()
            .map(|t| match tasks.iter().position(|x| *x == t) {
                Some(i) => i as i64,
                None => {
                    tasks.push(t);
                    tasks.len() as i64 - 1
                }
            })
            .collect();

        // Frames: one output file per input file, indices moved past the inputs before.
        let mut data_map: BTreeMap<(i64, i64), (i64, i64)> = BTreeMap::new();
        for path in parquet_files(input, "data")? {
            let (chunk, file) = chunk_and_file(data_files, chunks_size);
            let (in_chunk, in_file) = file_indices(&path);
            data_map.insert((in_chunk, in_file), (chunk as i64, file as i64));
            let target = out.join(layout::data_file(chunk, file));
            let mut writer: Option<ParquetFile> = None;
            for batch in table::read_row_groups(&path)? {
                let episode: Vec<i64> = int_values(&batch, "episode_index", &path)?
                    .iter()
                    .map(|e| e + episodes)
                    .collect();
                let index: Vec<i64> = int_values(&batch, "index", &path)?
                    .iter()
                    .map(|i| i + frames)
                    .collect();
                let task: Vec<i64> = int_values(&batch, "task_index", &path)?
                    .iter()
                    .map(|&t| task_map.get(t as usize).copied().unwrap_or(t))
                    .collect();
                let batch = with_int_columns(
                    &batch,
                    &[
                        ("episode_index", episode),
                        ("index", index),
                        ("task_index", task),
                    ],
                )
                .map_err(LeRobotError::arrow(&path))?;
                for (key, f) in &features {
                    if matches!(f["dtype"].as_str(), Some("float32" | "int64"))
                        && let Some(v) = batch
                            .column_by_name(key)
                            .and_then(|c| numeric_values(c.as_ref()))
                    {
                        values.entry(key.clone()).or_default().extend(v);
                    }
                }
                if writer.is_none() {
                    writer = Some(ParquetFile::create(&target, batch.schema())?);
                }
                if let Some(w) = writer.as_mut() {
                    w.write_row_group(&batch)?;
                }
            }
            if let Some(w) = writer {
                bytes += w.close()?;
                data_files += 1;
            }
        }

        // Videos: every input file gets the next file number of its feature.
        let mut video_map: BTreeMap<(String, i64, i64), (i64, i64)> = BTreeMap::new();
        for key in &video_keys {
            let dir = format!("videos/{key}");
            let mut files = Vec::new();
            let base = input.join(&dir);
            for chunk in std::fs::read_dir(&base)
                .map_err(LeRobotError::io("list", &base))?
                .flatten()
            {
                for e in std::fs::read_dir(chunk.path())
                    .map_err(LeRobotError::io("list", chunk.path()))?
                    .flatten()
                {
                    files.push(e.path());
                }
            }
            files.sort();
            for path in files {
                let n = video_files.entry(key.clone()).or_insert(0);
                let (chunk, file) = chunk_and_file(*n, chunks_size);
                *n += 1;
                let (in_chunk, in_file) = file_indices(&path);
                video_map.insert(
                    (key.clone(), in_chunk, in_file),
                    (chunk as i64, file as i64),
                );
                let target = out.join(layout::video_file(key, chunk, file));
                if let Some(dir) = target.parent() {
                    std::fs::create_dir_all(dir).map_err(LeRobotError::io("create", dir))?;
                }
                if std::fs::hard_link(&path, &target).is_err() {
                    std::fs::copy(&path, &target).map_err(LeRobotError::io("copy", &path))?;
                }
                bytes += std::fs::metadata(&target).map_or(0, |m| m.len());
            }
        }

        // Episodes: the same renumbering, and the new file numbers.
        let mut input_episodes = 0;
        let mut input_frames = 0;
        for path in parquet_files(input, "meta/episodes")? {
            for batch in table::read_row_groups(&path)? {
                let mut replace: Vec<(String, Vec<i64>)> = Vec::new();
                let shift = |name: &str, by: i64| -> Result<Vec<i64>, LeRobotError> {
                    Ok(int_values(&batch, name, &path)?
                        .iter()
                        .map(|v| v + by)
                        .collect())
                };
                replace.push(("episode_index".into(), shift("episode_index", episodes)?));
                replace.push((
                    "dataset_from_index".into(),
                    shift("dataset_from_index", frames)?,
                ));
                replace.push((
                    "dataset_to_index".into(),
                    shift("dataset_to_index", frames)?,
                ));
                let remap = |chunk_col: &str,
                             file_col: &str,
                             map: &dyn Fn(i64, i64) -> Option<(i64, i64)>|
                 -> Result<(Vec<i64>, Vec<i64>), LeRobotError> {
                    let chunks = int_values(&batch, chunk_col, &path)?;
                    let files = int_values(&batch, file_col, &path)?;
                    let mapped: Vec<(i64, i64)> = chunks
                        .iter()
                        .zip(&files)
                        .map(|(&c, &f)| map(c, f).unwrap_or((c, f)))
                        .collect();
                    Ok((
                        mapped.iter().map(|m| m.0).collect(),
                        mapped.iter().map(|m| m.1).collect(),
                    ))
                };
                let (c, f) = remap("data/chunk_index", "data/file_index", &|c, f| {
                    data_map.get(&(c, f)).copied()
                })?;
                replace.push(("data/chunk_index".into(), c));
                replace.push(("data/file_index".into(), f));
                for key in &video_keys {
                    let (c, f) = remap(
                        &format!("videos/{key}/chunk_index"),
                        &format!("videos/{key}/file_index"),
                        &|c, f| video_map.get(&(key.clone(), c, f)).copied(),
                    )?;
                    replace.push((format!("videos/{key}/chunk_index"), c));
                    replace.push((format!("videos/{key}/file_index"), f));
                }
                let lengths = int_values(&batch, "length", &path)?;
                input_episodes += lengths.len() as i64;
                input_frames += lengths.iter().sum::<i64>();
                let refs: Vec<(&str, Vec<i64>)> = replace
                    .iter()
                    .map(|(n, v)| (n.as_str(), v.clone()))
                    .collect();
                episode_batches
                    .push(with_int_columns(&batch, &refs).map_err(LeRobotError::arrow(&path))?);
            }
        }
        episodes += input_episodes;
        frames += input_frames;
    }

    let episodes_path = out.join(layout::episodes_file(0, 0));
    if let Some(first_batch) = episode_batches.first() {
        let mut w = ParquetFile::create(&episodes_path, first_batch.schema())?;
        for b in &episode_batches {
            w.write_row_group(b).map_err(|_| LeRobotError::Mismatch {
                first: first.clone(),
                second: episodes_path.clone(),
                what: "episode columns".into(),
            })?;
        }
        bytes += w.close()?;
    }
    let tasks_batch = table::tasks_batch(&tasks).map_err(|message| LeRobotError::Layout {
        path: out.to_path_buf(),
        message,
    })?;
    bytes += table::write_table(&out.join(TASKS_PATH), &tasks_batch)?;

    let mut stats = Map::new();
    for (key, f) in &features {
        let width = f["shape"].as_array().map_or(1, |s| {
            s.iter().filter_map(Value::as_u64).product::<u64>() as usize
        });
        let s = match f["dtype"].as_str() {
            Some("image" | "video") => pixels.get(key).and_then(FeatureStats::of_pixels),
            _ => values
                .get(key)
                .and_then(|v| FeatureStats::of_vectors(v, width)),
        };
        if let Some(s) = s {
            stats.insert(key.clone(), s.to_json());
        }
    }
    write_json(&out.join(STATS_PATH), &Value::Object(stats))?;
    let histograms: Map<String, Value> = pixels
        .iter()
        .map(|(k, h)| (k.clone(), h.to_json()))
        .collect();
    write_json(
        &out.join(DMDFLOW_PATH),
        &json!({"format": DMDFLOW_FORMAT, "made_by": {"merged": made_by}, "pixel_histograms": histograms}),
    )?;
    let mut info = info0.clone();
    info["total_episodes"] = episodes.into();
    info["total_frames"] = frames.into();
    info["total_tasks"] = tasks.len().into();
    info["splits"] = json!({"train": format!("0:{episodes}")});
    write_json(&out.join(INFO_PATH), &info)?;
    Ok(DatasetSummary {
        episodes: episodes as u64,
        frames: frames as u64,
        bytes,
    })
}

/// (chunk, file) from a path `.../chunk-CCC/file-FFF.ext`.
fn file_indices(path: &Path) -> (i64, i64) {
    let number = |s: Option<&std::ffi::OsStr>, prefix: &str| {
        s.and_then(|s| s.to_str())
            .and_then(|s| s.split('.').next())
            .and_then(|s| s.strip_prefix(prefix))
            .and_then(|s| s.parse().ok())
            .unwrap_or(-1)
    };
    let chunk = number(path.parent().and_then(Path::file_name), "chunk-");
    let file = number(path.file_name(), "file-");
    (chunk, file)
}
