//! Writing one dataset into a folder, episode by episode: frames go into the current data
//! file (a new one starts past `data_files_size_in_mb`), images into the frames as PNG or
//! into one mp4 per episode and feature, and `finish` writes the metadata last. The folder
//! is the caller's to commit (it writes into a staging folder and renames it).

use std::path::{Path, PathBuf};

use serde_json::{Map, Value, json};

use super::LeRobotError;
use super::layout::{
    self, DMDFLOW_PATH, Dtype, Feature, INFO_PATH, InfoFields, STATS_PATH, TASKS_PATH,
    VideoOptions, chunk_and_file,
};
use super::stats::{FeatureStats, PixelHistogram};
use super::table::{self, Column, EpisodeRow, ParquetFile, VideoRef};
use super::video::VideoEncoder;
use crate::frame::ImageFormat;

/// Value of `format` in `meta/dmdflow.json`.
pub const DMDFLOW_FORMAT: &str = "dmdflow-lerobot";

/// What a dataset holds and how it is laid out.
#[derive(Debug, Clone)]
pub struct DatasetOptions {
    pub fps: u32,
    pub robot_type: Option<String>,
    /// The dataset's own features, in order (the five default columns are added).
    pub features: Vec<Feature>,
    pub video: VideoOptions,
    pub chunks_size: u64,
    pub data_files_size_in_mb: u64,
}

/// One feature's value in one frame, in the order of [`DatasetOptions::features`].
#[derive(Debug, Clone, Copy)]
pub enum FrameValue<'a> {
    F32(&'a [f32]),
    I64(i64),
    /// Tightly packed RGB8 of the feature's size.
    Rgb(&'a [u8]),
}

/// What `finish` wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetSummary {
    pub episodes: u64,
    pub frames: u64,
    pub bytes: u64,
}

struct Episode {
    task_index: i64,
    /// Per stored feature (see `table::stored_features`).
    columns: Vec<Column>,
    histograms: Vec<PixelHistogram>,
    encoders: Vec<Option<VideoEncoder>>,
    frames: u64,
}

pub struct DatasetWriter {
    root: PathBuf,
    options: DatasetOptions,
    stored: Vec<Feature>,
    schema: arrow_schema::SchemaRef,
    tasks: Vec<String>,
    episodes: Vec<EpisodeRow>,
    total_frames: u64,
    data: Option<ParquetFile>,
    data_files: u64,
    bytes: u64,
    current: Option<Episode>,
    /// Every value of every numeric stored feature, for the dataset's statistics.
    all_values: Vec<Vec<f64>>,
    /// Per feature of `options.features` (empty for non-visual ones).
    all_pixels: Vec<PixelHistogram>,
}

impl DatasetWriter {
    /// Starts a dataset in `root` (created; expected empty).
    pub fn create(root: &Path, options: DatasetOptions) -> Result<DatasetWriter, LeRobotError> {
        std::fs::create_dir_all(root).map_err(LeRobotError::io("create", root))?;
        let stored = table::stored_features(&options.features);
        let schema = table::frames_schema(&options.features);
        Ok(DatasetWriter {
            root: root.to_path_buf(),
            all_values: vec![Vec::new(); stored.len()],
            all_pixels: vec![PixelHistogram::default(); options.features.len()],
            stored,
            schema,
            options,
            tasks: Vec::new(),
            episodes: Vec::new(),
            total_frames: 0,
            data: None,
            data_files: 0,
            bytes: 0,
            current: None,
        })
    }

    pub fn features(&self) -> &[Feature] {
        &self.options.features
    }

    pub fn episodes(&self) -> u64 {
        self.episodes.len() as u64
    }

    pub fn frames(&self) -> u64 {
        self.total_frames + self.current.as_ref().map_or(0, |e| e.frames)
    }

    /// Starts the next episode (ending the current one, if any).
    pub fn begin_episode(&mut self, task: &str) -> Result<(), LeRobotError> {
        self.end_episode()?;
        let task_index = match self.tasks.iter().position(|t| t == task) {
            Some(i) => i,
            None => {
                self.tasks.push(task.to_owned());
                self.tasks.len() - 1
            }
        } as i64;
        let columns = self
            .stored
            .iter()
            .map(|f| match f.dtype {
                Dtype::Float32 => Column::F32(Vec::new()),
                Dtype::Int64 => Column::I64(Vec::new()),
                Dtype::Image | Dtype::Video => Column::Png(Vec::new()),
            })
            .collect();
        self.current = Some(Episode {
            task_index,
            columns,
            histograms: vec![PixelHistogram::default(); self.options.features.len()],
            encoders: self.options.features.iter().map(|_| None).collect(),
            frames: 0,
        });
        Ok(())
    }

    /// Adds one frame to the current episode.
    pub fn push(&mut self, values: &[FrameValue]) -> Result<(), LeRobotError> {
        let episode_index = self.episodes.len() as u64;
        let fps = self.options.fps;
        let Some(episode) = self.current.as_mut() else {
            return Err(LeRobotError::Closed);
        };
        if values.len() != self.options.features.len() {
            return Err(LeRobotError::Shape {
                key: "frame".into(),
                expected: format!("{} feature values", self.options.features.len()),
                found: values.len().to_string(),
            });
        }
        let mut column = 0;
        let last_column = episode.columns.len() - 1;
        for (i, (f, value)) in self.options.features.iter().zip(values).enumerate() {
            let shape_error = |found: String| LeRobotError::Shape {
                key: f.key.clone(),
                expected: format!("{} {:?}", f.dtype.name(), f.shape),
                found,
            };
            match (
                f.dtype,
                value,
                &mut episode.columns[column.min(last_column)],
            ) {
                (Dtype::Float32, FrameValue::F32(v), Column::F32(out)) if v.len() == f.len() => {
                    out.extend_from_slice(v);
                }
                (Dtype::Int64, FrameValue::I64(v), Column::I64(out)) => out.push(*v),
                (Dtype::Image, FrameValue::Rgb(rgb), Column::Png(out)) => {
                    check_rgb(f, rgb)?;
                    let (w, h) = f.size();
                    let png = png(rgb, w, h).map_err(|source| LeRobotError::Png {
                        key: f.key.clone(),
                        source,
                    })?;
                    out.push(png);
                    episode.histograms[i].add_rgb(rgb);
                }
                (Dtype::Video, FrameValue::Rgb(rgb), _) => {
                    check_rgb(f, rgb)?;
                    if episode.encoders[i].is_none() {
                        let (chunk, file) = chunk_and_file(episode_index, self.options.chunks_size);
                        let path = self.root.join(layout::video_file(&f.key, chunk, file));
                        let (w, h) = f.size();
                        episode.encoders[i] = Some(VideoEncoder::start(
                            &f.key,
                            &path,
                            w,
                            h,
                            fps,
                            &self.options.video,
                        )?);
                    }
                    if let Some(encoder) = episode.encoders[i].as_mut() {
                        encoder.push(rgb)?;
                    }
                    episode.histograms[i].add_rgb(rgb);
                }
                (_, value, _) => return Err(shape_error(describe(value))),
            }
            if f.dtype != Dtype::Video {
                column += 1;
            }
        }
        // The default columns follow the dataset's own stored features.
        let frame_index = episode.frames as i64;
        let defaults = &mut episode.columns[column..];
        if let [
            Column::F32(timestamp),
            Column::I64(frame),
            Column::I64(episode_col),
            Column::I64(index),
            Column::I64(task),
        ] = defaults
        {
            // Frames sit on the fps grid: LeRobot finds video frames by these timestamps.
            timestamp.push((frame_index as f64 / f64::from(fps)) as f32);
            frame.push(frame_index);
            episode_col.push(episode_index as i64);
            index.push(self.total_frames as i64 + frame_index);
            task.push(episode.task_index);
        }
        episode.frames += 1;
        Ok(())
    }

    /// Writes the current episode out; nothing happens when none is open.
    pub fn end_episode(&mut self) -> Result<(), LeRobotError> {
        let Some(mut episode) = self.current.take() else {
            return Ok(());
        };
        if episode.frames == 0 {
            return Ok(());
        }
        let episode_index = self.episodes.len() as u64;
        let batch = table::frames_batch(&self.schema, &self.options.features, &episode.columns)
            .map_err(LeRobotError::table(&self.root))?;
        let limit = self.options.data_files_size_in_mb * 1024 * 1024;
        if self
            .data
            .as_ref()
            .is_some_and(|d| d.bytes_written() >= limit)
        {
            self.close_data_file()?;
        }
        if self.data.is_none() {
            let (chunk, file) = chunk_and_file(self.data_files, self.options.chunks_size);
            let path = self.root.join(layout::data_file(chunk, file));
            self.data = Some(ParquetFile::create(&path, self.schema.clone())?);
        }
        let (data_chunk, data_file) = chunk_and_file(self.data_files, self.options.chunks_size);
        if let Some(data) = self.data.as_mut() {
            data.write_row_group(&batch)?;
        }

        let seconds = episode.frames as f64 / f64::from(self.options.fps);
        let mut videos = Vec::new();
        for (f, encoder) in self
            .options
            .features
            .iter()
            .zip(episode.encoders.iter_mut())
        {
            if let Some(encoder) = encoder.take() {
                let path = encoder.finish()?;
                self.bytes += std::fs::metadata(&path).map_or(0, |m| m.len());
                let (chunk, file) = chunk_and_file(episode_index, self.options.chunks_size);
                videos.push(VideoRef {
                    key: f.key.clone(),
                    chunk,
                    file,
                    from_secs: 0.0,
                    to_secs: seconds,
                });
            }
        }

        let mut stats = Vec::new();
        for (i, f) in self.options.features.iter().enumerate() {
            if f.dtype.is_visual() {
                if let Some(s) = FeatureStats::of_pixels(&episode.histograms[i]) {
                    stats.push((f.key.clone(), s));
                }
                self.all_pixels[i].add(&episode.histograms[i]);
            }
        }
        // Numeric stats for every stored numeric feature, visual stats in feature order.
        let mut numeric = Vec::new();
        for (c, f) in self.stored.iter().enumerate() {
            let values: Vec<f64> = match &episode.columns[c] {
                Column::F32(v) => v.iter().map(|&x| f64::from(x)).collect(),
                Column::I64(v) => v.iter().map(|&x| x as f64).collect(),
                Column::Png(_) => continue,
            };
            if let Some(s) = FeatureStats::of_vectors(&values, f.len()) {
                numeric.push((f.key.clone(), s));
            }
            self.all_values[c].extend(values);
        }
        let stats = order_stats(&self.options.features, &self.stored, numeric, stats);

        let from_index = self.total_frames as i64;
        self.total_frames += episode.frames;
        self.episodes.push(EpisodeRow {
            episode_index: episode_index as i64,
            tasks: vec![self.tasks[episode.task_index as usize].clone()],
            length: episode.frames as i64,
            data_chunk,
            data_file,
            from_index,
            to_index: self.total_frames as i64,
            videos,
            stats,
        });
        Ok(())
    }

    fn close_data_file(&mut self) -> Result<(), LeRobotError> {
        if let Some(data) = self.data.take() {
            self.bytes += data.close()?;
            self.data_files += 1;
        }
        Ok(())
    }

    /// The dataset's statistics over every frame so far.
    pub fn dataset_stats(&self) -> Vec<(String, FeatureStats)> {
        let numeric = self
            .stored
            .iter()
            .zip(&self.all_values)
            .filter_map(|(f, v)| Some((f.key.clone(), FeatureStats::of_vectors(v, f.len())?)))
            .collect();
        let pixels = self
            .options
            .features
            .iter()
            .zip(&self.all_pixels)
            .filter(|(f, _)| f.dtype.is_visual())
            .filter_map(|(f, h)| Some((f.key.clone(), FeatureStats::of_pixels(h)?)))
            .collect();
        order_stats(&self.options.features, &self.stored, numeric, pixels)
    }

    /// Ends the last episode and writes the metadata; `made_by` goes into
    /// `meta/dmdflow.json` (the graph, the sources, the checks).
    pub fn finish(mut self, made_by: Value) -> Result<DatasetSummary, LeRobotError> {
        self.end_episode()?;
        self.close_data_file()?;
        let root = self.root.clone();
        let episodes = table::episodes_batch(&self.episodes).map_err(LeRobotError::table(&root))?;
        self.bytes += table::write_table(&self.root.join(layout::episodes_file(0, 0)), &episodes)?;
        let tasks = table::tasks_batch(&self.tasks).map_err(LeRobotError::table(&root))?;
        self.bytes += table::write_table(&self.root.join(TASKS_PATH), &tasks)?;

        let stats = self.dataset_stats();
        let mut stats_json = Map::new();
        for (key, s) in &stats {
            stats_json.insert(key.clone(), s.to_json());
        }
        layout::write_json(&self.root.join(STATS_PATH), &Value::Object(stats_json))?;

        let mut histograms = Map::new();
        for (f, h) in self.options.features.iter().zip(&self.all_pixels) {
            if f.dtype.is_visual() {
                histograms.insert(f.key.clone(), h.to_json());
            }
        }
        layout::write_json(
            &self.root.join(DMDFLOW_PATH),
            &json!({
                "format": DMDFLOW_FORMAT,
                "made_by": made_by,
                "pixel_histograms": histograms,
            }),
        )?;

        let info = InfoFields {
            fps: self.options.fps,
            robot_type: self.options.robot_type.clone(),
            total_episodes: self.episodes.len() as u64,
            total_frames: self.total_frames,
            total_tasks: self.tasks.len() as u64,
            chunks_size: self.options.chunks_size,
            data_files_size_in_mb: self.options.data_files_size_in_mb,
            video_files_size_in_mb: layout::DEFAULT_VIDEO_FILE_SIZE_MB,
            has_video: self
                .options
                .features
                .iter()
                .any(|f| f.dtype == Dtype::Video),
        };
        let features = layout::features_json(
            &self.options.features,
            self.options.fps,
            &self.options.video,
        );
        // info.json last: a folder with it (and dmdflow.json) is complete.
        layout::write_json(
            &self.root.join(INFO_PATH),
            &layout::info_json(&info, features),
        )?;
        Ok(DatasetSummary {
            episodes: self.episodes.len() as u64,
            frames: self.total_frames,
            bytes: self.bytes,
        })
    }
}

/// Stats in the order of the features (visual and numeric interleaved as declared), then
/// the default columns.
fn order_stats(
    features: &[Feature],
    stored: &[Feature],
    numeric: Vec<(String, FeatureStats)>,
    visual: Vec<(String, FeatureStats)>,
) -> Vec<(String, FeatureStats)> {
    let mut all: Vec<(String, FeatureStats)> = numeric.into_iter().chain(visual).collect();
    let rank = |key: &str| {
        features
            .iter()
            .position(|f| f.key == key)
            .or_else(|| {
                stored
                    .iter()
                    .position(|f| f.key == key)
                    .map(|p| p + features.len())
            })
            .unwrap_or(usize::MAX)
    };
    all.sort_by_key(|(k, _)| rank(k));
    all
}

/// PNG bytes of an RGB8 frame (lossless: LeRobot's image features are PNG too).
fn png(rgb: &[u8], width: u32, height: u32) -> Result<Vec<u8>, image::ImageError> {
    crate::codecs::image_data::encode(rgb, width, height, ImageFormat::Png, 0, false)
}

/// Ok where `rgb` holds a whole image of the feature's size.
fn check_rgb(f: &Feature, rgb: &[u8]) -> Result<(), LeRobotError> {
    let (w, h) = f.size();
    let expected = w as usize * h as usize * 3;
    if rgb.len() == expected {
        return Ok(());
    }
    Err(LeRobotError::Shape {
        key: f.key.clone(),
        expected: format!("{} {:?}", f.dtype.name(), f.shape),
        found: format!(
            "{} bytes of RGB (a {w}x{h} image; every frame must have the size of the first)",
            rgb.len()
        ),
    })
}

fn describe(value: &FrameValue) -> String {
    match value {
        FrameValue::F32(v) => format!("{} float32 values", v.len()),
        FrameValue::I64(_) => "an int64".into(),
        FrameValue::Rgb(v) => format!("{} bytes of RGB", v.len()),
    }
}
