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
use super::stats::{FeatureStats, PixelHistogram, STAT_KEYS};
use super::table::{
    self, NamedColumn, ParquetFile, f64_list_array, int_array, int_column, numeric_values,
    with_columns,
};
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

/// The numbering columns a merge rewrites. Their per-episode `stats/*` columns cannot be
/// carried over (an episode's indices move, its task index may change), so they are
/// recomputed from the renumbered frames.
const RENUMBERED: [&str; 3] = ["episode_index", "index", "task_index"];

/// The renumbered values of [`RENUMBERED`] per (new) episode index, in that order.
type RenumberedValues = BTreeMap<i64, [Vec<f64>; 3]>;

fn collect_renumbered(into: &mut RenumberedValues, episode: &[i64], index: &[i64], task: &[i64]) {
    for ((&e, &i), &t) in episode.iter().zip(index).zip(task) {
        let values = into.entry(e).or_default();
        values[0].push(e as f64);
        values[1].push(i as f64);
        values[2].push(t as f64);
    }
}

/// The `stats/{name}/{stat}` columns (all but `count`, which a renumbering keeps) of the
/// renumbered features, recomputed for the episodes `new_episodes` of one batch.
fn renumbered_stats(
    batch: &RecordBatch,
    new_episodes: &[i64],
    values: &RenumberedValues,
    path: &Path,
) -> Result<Vec<NamedColumn>, LeRobotError> {
    let mut columns = Vec::new();
    for (n, name) in RENUMBERED.iter().enumerate() {
        let mut per_episode = Vec::with_capacity(new_episodes.len());
        for e in new_episodes {
            let stats = values
                .get(e)
                .and_then(|v| FeatureStats::of_vectors(&v[n], 1))
                .ok_or_else(|| LeRobotError::Layout {
                    path: path.to_path_buf(),
                    message: format!("episode {e} has no frames in the data files"),
                })?;
            per_episode.push(stats);
        }
        for stat in STAT_KEYS.iter().filter(|s| **s != "count") {
            let column = format!("stats/{name}/{stat}");
            if batch.column_by_name(&column).is_some() {
                let rows: Vec<Vec<f64>> = per_episode.iter().map(|s| s.stat(stat)).collect();
                columns.push((column, f64_list_array(&rows)));
            }
        }
    }
    Ok(columns)
}

/// The int64 column `name` of `batch`, each value plus `by`.
fn shifted(
    batch: &RecordBatch,
    name: &str,
    by: i64,
    path: &Path,
) -> Result<Vec<i64>, LeRobotError> {
    Ok(int_values(batch, name, path)?
        .iter()
        .map(|v| v + by)
        .collect())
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
    let mut merger = Merger::new(first, out)?;
    for input in inputs {
        merger.add(input)?;
    }
    merger.finish()
}

/// The state of a merge: what the first input fixes (features, chunking), what is carried
/// over so far, and the counters that renumber the next input.
struct Merger {
    first: PathBuf,
    out: PathBuf,
    info0: Value,
    features: Map<String, Value>,
    chunks_size: u64,
    video_keys: Vec<String>,
    tasks: Vec<String>,
    /// Numeric feature values of the merged frames, for `meta/stats.json`.
    values: BTreeMap<String, Vec<f64>>,
    pixels: BTreeMap<String, PixelHistogram>,
    renumbered: RenumberedValues,
    episode_batches: Vec<RecordBatch>,
    made_by: Vec<Value>,
    /// Episodes and frames of the inputs before the current one.
    episodes: i64,
    frames: i64,
    data_files: u64,
    video_files: BTreeMap<String, u64>,
    bytes: u64,
}

/// Where one input's (chunk, file) numbers went in the merged dataset.
type FileMap = BTreeMap<(i64, i64), (i64, i64)>;

impl Merger {
    fn new(first: &Path, out: &Path) -> Result<Merger, LeRobotError> {
        let info0 = read_json(&first.join(INFO_PATH))?;
        let features = info0["features"].as_object().cloned().unwrap_or_default();
        let chunks_size = info0["chunks_size"]
            .as_u64()
            .unwrap_or(layout::DEFAULT_CHUNKS_SIZE);
        let video_keys = features
            .iter()
            .filter(|(_, f)| f["dtype"] == "video")
            .map(|(k, _)| k.clone())
            .collect();
        std::fs::create_dir_all(out).map_err(LeRobotError::io("create", out))?;
        Ok(Merger {
            first: first.to_path_buf(),
            out: out.to_path_buf(),
            info0,
            features,
            chunks_size,
            video_keys,
            tasks: Vec::new(),
            values: BTreeMap::new(),
            pixels: BTreeMap::new(),
            renumbered: RenumberedValues::new(),
            episode_batches: Vec::new(),
            made_by: Vec::new(),
            episodes: 0,
            frames: 0,
            data_files: 0,
            video_files: BTreeMap::new(),
            bytes: 0,
        })
    }

    fn add(&mut self, input: &Path) -> Result<(), LeRobotError> {
        self.check_and_note(input)?;
        let task_map = self.merge_tasks(input)?;
        let data_map = self.copy_frames(input, &task_map)?;
        let mut video_maps = BTreeMap::new();
        for key in self.video_keys.clone() {
            let map = self.copy_videos(input, &key)?;
            video_maps.insert(key, map);
        }
        let (episodes, frames) = self.rewrite_episodes(input, &data_map, &video_maps)?;
        self.episodes += episodes;
        self.frames += frames;
        Ok(())
    }

    /// Refuses an input whose fps or features differ from the first, or that dmdflow did
    /// not write (its pixel histograms are needed); notes its provenance and histograms.
    fn check_and_note(&mut self, input: &Path) -> Result<(), LeRobotError> {
        let info = read_json(&input.join(INFO_PATH))?;
        for what in ["fps", "features"] {
            if info[what] != self.info0[what] {
                return Err(LeRobotError::Mismatch {
                    first: self.first.clone(),
                    second: input.to_path_buf(),
                    what: what.into(),
                });
            }
        }
        let own_path = input.join(DMDFLOW_PATH);
        let own = read_json(&own_path)?;
        if own["format"] != DMDFLOW_FORMAT {
            return Err(LeRobotError::Layout {
                path: own_path,
                message: format!("expected format {DMDFLOW_FORMAT}"),
            });
        }
        self.made_by.push(json!({
            "dataset": input.file_name().map(|n| n.to_string_lossy().into_owned()),
            "made_by": own["made_by"],
        }));
        for (key, h) in own["pixel_histograms"].as_object().into_iter().flatten() {
            let h = PixelHistogram::from_json(h).ok_or_else(|| LeRobotError::Layout {
                path: own_path.clone(),
                message: format!("pixel_histograms.{key} is not 3 x 256 counts"),
            })?;
            self.pixels.entry(key.clone()).or_default().add(&h);
        }
        Ok(())
    }

    /// The input's task indices in the merged task list (tasks merged by their text).
    fn merge_tasks(&mut self, input: &Path) -> Result<Vec<i64>, LeRobotError> {
        let tasks = &mut self.tasks;
        Ok(read_tasks(input)?
            .into_iter()
            .map(|t| match tasks.iter().position(|x| *x == t) {
                Some(i) => i as i64,
                None => {
                    tasks.push(t);
                    tasks.len() as i64 - 1
                }
            })
            .collect())
    }

    /// Frames: one output file per input file, indices moved past the inputs before.
    fn copy_frames(&mut self, input: &Path, task_map: &[i64]) -> Result<FileMap, LeRobotError> {
        let mut data_map = FileMap::new();
        for path in parquet_files(input, "data")? {
            let (chunk, file) = chunk_and_file(self.data_files, self.chunks_size);
            data_map.insert(file_indices(&path), (chunk as i64, file as i64));
            let target = self.out.join(layout::data_file(chunk, file));
            let mut writer: Option<ParquetFile> = None;
            for batch in table::read_row_groups(&path)? {
                let batch = self.renumber_frames(&batch, task_map, &path)?;
                let writer = match writer.as_mut() {
                    Some(w) => w,
                    None => writer.insert(ParquetFile::create(&target, batch.schema())?),
                };
                writer.write_row_group(&batch)?;
            }
            if let Some(w) = writer {
                self.bytes += w.close()?;
                self.data_files += 1;
            }
        }
        Ok(data_map)
    }

    /// One batch of frames renumbered; its values noted for the statistics.
    fn renumber_frames(
        &mut self,
        batch: &RecordBatch,
        task_map: &[i64],
        path: &Path,
    ) -> Result<RecordBatch, LeRobotError> {
        let episode = shifted(batch, "episode_index", self.episodes, path)?;
        let index = shifted(batch, "index", self.frames, path)?;
        let task: Vec<i64> = int_values(batch, "task_index", path)?
            .iter()
            .map(|&t| task_map.get(t as usize).copied().unwrap_or(t))
            .collect();
        collect_renumbered(&mut self.renumbered, &episode, &index, &task);
        let batch = with_columns(
            batch,
            &[
                ("episode_index".into(), int_array(episode)),
                ("index".into(), int_array(index)),
                ("task_index".into(), int_array(task)),
            ],
        )
        .map_err(LeRobotError::arrow(path))?;
        for (key, f) in &self.features {
            if matches!(f["dtype"].as_str(), Some("float32" | "int64"))
                && let Some(v) = batch
                    .column_by_name(key)
                    .and_then(|c| numeric_values(c.as_ref()))
            {
                self.values.entry(key.clone()).or_default().extend(v);
            }
        }
        Ok(batch)
    }

    /// Videos of one feature: every input file gets the feature's next file number
    /// (hard-linked where the file system allows, copied otherwise).
    fn copy_videos(&mut self, input: &Path, key: &str) -> Result<FileMap, LeRobotError> {
        let base = input.join(format!("videos/{key}"));
        let mut files = Vec::new();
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
        let mut map = FileMap::new();
        for path in files {
            let n = self.video_files.entry(key.to_owned()).or_insert(0);
            let (chunk, file) = chunk_and_file(*n, self.chunks_size);
            *n += 1;
            map.insert(file_indices(&path), (chunk as i64, file as i64));
            let target = self.out.join(layout::video_file(key, chunk, file));
            if let Some(dir) = target.parent() {
                std::fs::create_dir_all(dir).map_err(LeRobotError::io("create", dir))?;
            }
            if std::fs::hard_link(&path, &target).is_err() {
                std::fs::copy(&path, &target).map_err(LeRobotError::io("copy", &path))?;
            }
            self.bytes += std::fs::metadata(&target).map_or(0, |m| m.len());
        }
        Ok(map)
    }

    /// Episodes: the frames' renumbering, the new file numbers, and the per-episode stats
    /// of the renumbered columns. Returns the input's episode and frame counts.
    fn rewrite_episodes(
        &mut self,
        input: &Path,
        data_map: &FileMap,
        video_maps: &BTreeMap<String, FileMap>,
    ) -> Result<(i64, i64), LeRobotError> {
        let (mut episodes, mut frames) = (0, 0);
        for path in parquet_files(input, "meta/episodes")? {
            for batch in table::read_row_groups(&path)? {
                let lengths = int_values(&batch, "length", &path)?;
                episodes += lengths.len() as i64;
                frames += lengths.iter().sum::<i64>();
                let batch = self.rewrite_episode_batch(&batch, data_map, video_maps, &path)?;
                self.episode_batches.push(batch);
            }
        }
        Ok((episodes, frames))
    }

    fn rewrite_episode_batch(
        &self,
        batch: &RecordBatch,
        data_map: &FileMap,
        video_maps: &BTreeMap<String, FileMap>,
        path: &Path,
    ) -> Result<RecordBatch, LeRobotError> {
        let new_episodes = shifted(batch, "episode_index", self.episodes, path)?;
        let mut replace = renumbered_stats(batch, &new_episodes, &self.renumbered, path)?;
        replace.push(("episode_index".into(), int_array(new_episodes)));
        for name in ["dataset_from_index", "dataset_to_index"] {
            let values = shifted(batch, name, self.frames, path)?;
            replace.push((name.into(), int_array(values)));
        }
        let mut remap = |prefix: &str, map: &FileMap| -> Result<(), LeRobotError> {
            let chunks = int_values(batch, &format!("{prefix}/chunk_index"), path)?;
            let files = int_values(batch, &format!("{prefix}/file_index"), path)?;
            let mapped: Vec<(i64, i64)> = chunks
                .iter()
                .zip(&files)
                .map(|(&c, &f)| map.get(&(c, f)).copied().unwrap_or((c, f)))
                .collect();
            replace.push((
                format!("{prefix}/chunk_index"),
                int_array(mapped.iter().map(|m| m.0).collect()),
            ));
            replace.push((
                format!("{prefix}/file_index"),
                int_array(mapped.iter().map(|m| m.1).collect()),
            ));
            Ok(())
        };
        remap("data", data_map)?;
        for (key, map) in video_maps {
            remap(&format!("videos/{key}"), map)?;
        }
        with_columns(batch, &replace).map_err(LeRobotError::arrow(path))
    }

    /// Writes the merged episodes, tasks, statistics and info.
    fn finish(mut self) -> Result<DatasetSummary, LeRobotError> {
        let episodes_path = self.out.join(layout::episodes_file(0, 0));
        if let Some(first_batch) = self.episode_batches.first() {
            let mut w = ParquetFile::create(&episodes_path, first_batch.schema())?;
            for b in &self.episode_batches {
                w.write_row_group(b).map_err(|_| LeRobotError::Mismatch {
                    first: self.first.clone(),
                    second: episodes_path.clone(),
                    what: "episode columns".into(),
                })?;
            }
            self.bytes += w.close()?;
        }
        let tasks_batch =
            table::tasks_batch(&self.tasks).map_err(LeRobotError::table(&self.out))?;
        self.bytes += table::write_table(&self.out.join(TASKS_PATH), &tasks_batch)?;
        write_json(&self.out.join(STATS_PATH), &Value::Object(self.stats()))?;
        let histograms: Map<String, Value> = self
            .pixels
            .iter()
            .map(|(k, h)| (k.clone(), h.to_json()))
            .collect();
        write_json(
            &self.out.join(DMDFLOW_PATH),
            &json!({"format": DMDFLOW_FORMAT, "made_by": {"merged": self.made_by}, "pixel_histograms": histograms}),
        )?;
        let (episodes, frames) = (self.episodes, self.frames);
        let mut info = self.info0.clone();
        info["total_episodes"] = episodes.into();
        info["total_frames"] = frames.into();
        info["total_tasks"] = self.tasks.len().into();
        info["splits"] = json!({"train": format!("0:{episodes}")});
        write_json(&self.out.join(INFO_PATH), &info)?;
        Ok(DatasetSummary {
            episodes: episodes as u64,
            frames: frames as u64,
            bytes: self.bytes,
        })
    }

    /// `meta/stats.json`: numbers from the merged frames, pixels from the summed histograms.
    fn stats(&self) -> Map<String, Value> {
        let mut stats = Map::new();
        for (key, f) in &self.features {
            let width = f["shape"].as_array().map_or(1, |s| {
                s.iter().filter_map(Value::as_u64).product::<u64>() as usize
            });
            let s = match f["dtype"].as_str() {
                Some("image" | "video") => self.pixels.get(key).and_then(FeatureStats::of_pixels),
                _ => self
                    .values
                    .get(key)
                    .and_then(|v| FeatureStats::of_vectors(v, width)),
            };
            if let Some(s) = s {
                stats.insert(key.clone(), s.to_json());
            }
        }
        stats
    }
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
