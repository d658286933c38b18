//! `lerobot-write`: a LeRobotDataset v3.0 folder, from demonstrations (posed frames: one
//! episode per log, the camera pose as state, the motion to the next frame as action, the
//! images as video or PNG) or from DMD samples (labeled views: real and synthesized views
//! as PNG images with their label as action, the perturbation and a synthesized flag as
//! extra features). Written into `PATH.partial` and renamed when the run completes.

use std::path::PathBuf;
use std::sync::Arc;

use nalgebra::Isometry3;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::augment::label::{relative, rotation_vector};
use crate::augment::sample::units_name;
use crate::frame::{Frame, FrameKind, Image, LabeledSample, PosedImage};
use crate::lerobot::layout::{DEFAULT_CHUNKS_SIZE, DEFAULT_DATA_FILE_SIZE_MB, is_dmdflow_dataset};
use crate::lerobot::{
    DatasetOptions, DatasetWriter, Dtype, Feature, FrameValue, LeRobotError, VideoCodec,
    VideoOptions,
};
use crate::operator::{
    BoxError, Built, NodeContext, Operator, OperatorKind, Outcome, ParamProblem, PortSpec,
    UnknownPort, Written,
};
use crate::output::{FolderKind, PartialDir};
use crate::transport::Emitter;

pub struct LeRobotWrite;

/// How camera images are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum ImageStorage {
    /// One mp4 per episode (`dtype = "video"`); demonstrations only.
    Video,
    /// PNG in the frames parquet (`dtype = "image"`).
    Image,
}

/// Parameters of `lerobot-write`.
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct LeRobotWriteConfig {
    /// The dataset folder, relative to the graph file's folder. A previous run's dataset
    /// there is replaced only when this run completes.
    pub path: PathBuf,
    /// Frames per second of the dataset: frame i has timestamp i / fps.
    pub fps: u32,
    /// The task every episode is labeled with (LeRobot's language instruction).
    pub task: String,
    /// Camera name: the image feature is `observation.images.<camera>`.
    #[serde(default = "default_camera")]
    pub camera: String,
    /// `video` or `image`; default video for demonstrations, image for DMD samples.
    #[serde(default)]
    pub images: Option<ImageStorage>,
    /// Video codec: av1 (libsvtav1, LeRobot's default) or h264 (libx264).
    #[serde(default)]
    pub video_codec: VideoCodec,
    /// Constant rate factor (lower is better quality).
    #[serde(default = "default_crf")]
    pub crf: u32,
    /// Keyframe interval in frames (LeRobot: 2, so any frame decodes fast).
    #[serde(default = "default_gop")]
    pub gop: u32,
    /// Encoder preset; default 12 for AV1, veryfast for H.264.
    #[serde(default)]
    pub preset: Option<String>,
    /// A recorded frame further than this fraction of a period from its place on the fps
    /// grid (first frame + i / fps) is counted as off the grid and reported.
    #[serde(default = "default_grid_tolerance")]
    pub grid_tolerance: f64,
    /// `robot_type` in info.json.
    #[serde(default)]
    pub robot_type: Option<String>,
    /// Files per chunk folder.
    #[serde(default = "default_chunks_size")]
    pub chunks_size: u64,
    /// A new data file starts once the current one is this large (MB).
    #[serde(default = "default_data_file_mb")]
    pub data_files_size_in_mb: u64,
}

fn default_camera() -> String {
    "wrist".into()
}
fn default_crf() -> u32 {
    30
}
fn default_gop() -> u32 {
    2
}
fn default_grid_tolerance() -> f64 {
    0.25
}
fn default_chunks_size() -> u64 {
    DEFAULT_CHUNKS_SIZE
}
fn default_data_file_mb() -> u64 {
    DEFAULT_DATA_FILE_SIZE_MB
}

/// Which input feeds the dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    Demonstrations,
    Samples,
}

const POSED: usize = 0;
const SAMPLES: usize = 1;

impl OperatorKind for LeRobotWrite {
    type Config = LeRobotWriteConfig;
    const NAME: &'static str = "lerobot-write";
    const SUMMARY: &'static str = "Writes demonstrations (posed frames) or DMD samples (labeled views) as a LeRobotDataset v3.0 folder.";
    const INPUTS: &'static [PortSpec] = &[
        PortSpec::optional_input(
            "posed",
            FrameKind::PosedImage,
            "demonstration frames: one episode per log, the action toward the next frame",
        ),
        PortSpec::optional_input(
            "samples",
            FrameKind::LabeledSample,
            "DMD samples: real and synthesized views with their labels",
        ),
    ];
    const OUTPUTS: &'static [PortSpec] = &[];

    fn check(config: &Self::Config, ctx: &NodeContext) -> Vec<ParamProblem> {
        let mut problems = Vec::new();
        if config.fps == 0 {
            problems.push(ParamProblem::new("fps", "must be at least 1"));
        }
        if config.task.trim().is_empty() {
            problems.push(ParamProblem::new(
                "task",
                "must name the task (LeRobot's language instruction)",
            ));
        }
        if config.camera.is_empty() || config.camera.contains(['/', '.']) {
            problems.push(ParamProblem::new(
                "camera",
                format!(
                    "must be a plain name (no `/` or `.`), found {:?}",
                    config.camera
                ),
            ));
        }
        if !(0.0..=0.5).contains(&config.grid_tolerance) {
            problems.push(ParamProblem::new(
                "grid_tolerance",
                format!(
                    "must be 0 to 0.5 of a period, found {}",
                    config.grid_tolerance
                ),
            ));
        }
        if config.chunks_size == 0 {
            problems.push(ParamProblem::new("chunks_size", "must be at least 1"));
        }
        if config.data_files_size_in_mb == 0 {
            problems.push(ParamProblem::new(
                "data_files_size_in_mb",
                "must be at least 1",
            ));
        }
        if config.crf > 63 {
            problems.push(ParamProblem::new(
                "crf",
                format!("must be 0 to 63, found {}", config.crf),
            ));
        }
        if config.gop == 0 {
            problems.push(ParamProblem::new("gop", "must be at least 1"));
        }
        match (ctx.is_connected("posed"), ctx.is_connected("samples")) {
            (true, true) => problems.push(ParamProblem {
                param: None,
                message: "connect either `posed` (demonstrations) or `samples` (DMD samples): one dataset holds one kind".into(),
            }),
            (false, true) if config.images == Some(ImageStorage::Video) => problems.push(ParamProblem::new(
                "images",
                "DMD samples are independent views, not a video: use images = \"image\"",
            )),
            _ => {}
        }
        if let Err(refused) = DATASET_FOLDER.check_replaceable(&ctx.resolve(&config.path)) {
            problems.push(ParamProblem::new("path", refused.to_string()));
        }
        problems
    }

    fn build(config: Self::Config, ctx: &NodeContext) -> Result<Built, BoxError> {
        let mode = if ctx.is_connected("samples") {
            Mode::Samples
        } else {
            Mode::Demonstrations
        };
        Ok(Built::Operator(Box::new(LeRobotWriteNode {
            path: ctx.resolve(&config.path),
            node: ctx.node.clone(),
            mode,
            config,
            graph: ctx.graph.clone(),
            dataset: None,
            folder: None,
            episode: None,
            episodes: Vec::new(),
            units: None,
        })))
    }
}

#[derive(Debug, thiserror::Error)]
pub enum LeRobotWriteError {
    #[error(transparent)]
    Dataset(#[from] LeRobotError),
    #[error("{log} frame {frame}: {what} (the dataset's features were fixed by its first frame)")]
    Inconsistent {
        log: String,
        frame: u64,
        what: String,
    },
    #[error("{log} frame {frame}: {source}")]
    Pixels {
        log: String,
        frame: u64,
        source: crate::frame::pixels::WrongSize,
    },
    #[error("node {node}: no frames arrived, so there is no dataset to write to {}", path.display())]
    NoFrames { node: String, path: PathBuf },
}

/// What the first frame fixed about every frame.
#[derive(Debug, Clone, Copy)]
struct Shape {
    gripper: bool,
    rotation: bool,
    width: u32,
    height: u32,
}

/// The episode being written.
struct Episode {
    log: Arc<str>,
    first_stamp_nanos: u64,
    frames: u64,
    /// Demonstrations: the frame waiting for its successor (its action needs it).
    pending: Option<Arc<PosedImage>>,
    off_grid: u64,
    max_grid_error_secs: f64,
}

struct LeRobotWriteNode {
    path: PathBuf,
    node: String,
    mode: Mode,
    config: LeRobotWriteConfig,
    graph: Arc<Value>,
    dataset: Option<(DatasetWriter, Shape)>,
    /// The staged folder the dataset is written in, from its first frame.
    folder: Option<PartialDir>,
    episode: Option<Episode>,
    /// Per finished episode: its log and what the checks found.
    episodes: Vec<Value>,
    /// The labels' translation units (samples), from the first sample.
    units: Option<&'static str>,
}

/// A dataset a previous run of ours wrote, the one kind of folder `lerobot-write` (and the
/// bulk merge's `lerobot/`) replaces.
pub const DATASET_FOLDER: FolderKind = FolderKind {
    what: "a dataset of a previous run (no meta/info.json and meta/dmdflow.json)",
    is_ours: is_dmdflow_dataset,
};

/// The image's pixels as RGB8, the frame named where its buffer has the wrong size.
fn rgb8(image: &Image) -> Result<bytes::Bytes, LeRobotWriteError> {
    crate::frame::pixels::to_rgb8(image).map_err(|source| LeRobotWriteError::Pixels {
        log: image.origin.log.to_string(),
        frame: image.origin.sequence,
        source,
    })
}

/// `[x, y, z, qx, qy, qz, qw]` of a pose.
fn pose_values(pose: &Isometry3<f64>) -> Vec<f32> {
    let t = pose.translation.vector;
    let q = pose.rotation.quaternion();
    [t.x, t.y, t.z, q.i, q.j, q.k, q.w]
        .iter()
        .map(|&v| v as f32)
        .collect()
}

/// `[dx, dy, dz, rx, ry, rz]` of a relative motion.
fn motion_values(motion: &Isometry3<f64>) -> Vec<f32> {
    let t = motion.translation.vector;
    let r = rotation_vector(motion);
    [t.x, t.y, t.z, r[0], r[1], r[2]]
        .iter()
        .map(|&v| v as f32)
        .collect()
}

const STATE_NAMES: [&str; 7] = ["x", "y", "z", "qx", "qy", "qz", "qw"];

impl LeRobotWriteNode {
    fn image_key(&self) -> String {
        format!("observation.images.{}", self.config.camera)
    }

    fn storage(&self) -> ImageStorage {
        self.config.images.unwrap_or(match self.mode {
            Mode::Demonstrations => ImageStorage::Video,
            Mode::Samples => ImageStorage::Image,
        })
    }

    fn features(&self, shape: Shape) -> Vec<Feature> {
        let dtype = match self.storage() {
            ImageStorage::Video => Dtype::Video,
            ImageStorage::Image => Dtype::Image,
        };
        let with_gripper = |names: &[&'static str]| {
            let mut n = names.to_vec();
            if shape.gripper {
                n.push("gripper");
            }
            n
        };
        let mut features = vec![
            Feature::visual(&self.image_key(), dtype, shape.width, shape.height),
            Feature::vector(
                "observation.state",
                Dtype::Float32,
                &with_gripper(&STATE_NAMES),
            ),
        ];
        let action: &[&str] = if shape.rotation {
            &["dx", "dy", "dz", "rx", "ry", "rz"]
        } else {
            &["dx", "dy", "dz"]
        };
        features.push(Feature::vector(
            "action",
            Dtype::Float32,
            &with_gripper(action),
        ));
        if self.mode == Mode::Samples {
            features.push(Feature::vector(
                "dmd.synthesized",
                Dtype::Int64,
                &["synthesized"],
            ));
            features.push(Feature::vector(
                "dmd.perturbation",
                Dtype::Float32,
                &["tx", "ty", "tz", "rx", "ry", "rz"],
            ));
            features.push(Feature::vector(
                "dmd.valid_fraction",
                Dtype::Float32,
                &["valid_fraction"],
            ));
            features.push(Feature::vector(
                "dmd.source_frame",
                Dtype::Int64,
                &["source_frame"],
            ));
            features.push(Feature::vector(
                "dmd.sample_index",
                Dtype::Int64,
                &["sample_index"],
            ));
        }
        features
    }

    /// Opens the dataset on the first frame, which fixes its features.
    fn open(&mut self, shape: Shape) -> Result<(), BoxError> {
        if self.dataset.is_some() {
            return Ok(());
        }
        let folder = PartialDir::create(&self.path, DATASET_FOLDER)?;
        let video =
            VideoOptions {
                codec: self.config.video_codec,
                crf: self.config.crf,
                gop: self.config.gop,
                preset: self.config.preset.clone().unwrap_or_else(|| {
                    match self.config.video_codec {
                        VideoCodec::Av1 => "12".into(),
                        VideoCodec::H264 => "veryfast".into(),
                    }
                }),
            };
        if self.storage() == ImageStorage::Video {
            crate::lerobot::video::check_size(
                &self.image_key(),
                shape.width,
                shape.height,
                &video,
            )?;
        }
        let options = DatasetOptions {
            fps: self.config.fps,
            robot_type: self.config.robot_type.clone(),
            features: self.features(shape),
            video,
            chunks_size: self.config.chunks_size,
            data_files_size_in_mb: self.config.data_files_size_in_mb,
        };
        self.dataset = Some((
            DatasetWriter::create(folder.partial_path(), options)?,
            shape,
        ));
        self.folder = Some(folder);
        Ok(())
    }

    /// Starts a new episode when `log` differs from the current one's.
    fn episode_for(&mut self, log: &Arc<str>, stamp_nanos: u64) -> Result<(), BoxError> {
        if self.episode.as_ref().is_some_and(|e| e.log == *log) {
            return Ok(());
        }
        self.end_episode()?;
        if let Some((dataset, _)) = self.dataset.as_mut() {
            dataset.begin_episode(&self.config.task)?;
        }
        self.episode = Some(Episode {
            log: log.clone(),
            first_stamp_nanos: stamp_nanos,
            frames: 0,
            pending: None,
            off_grid: 0,
            max_grid_error_secs: 0.0,
        });
        Ok(())
    }

    fn end_episode(&mut self) -> Result<(), BoxError> {
        if let Some(pending) = self.episode.as_mut().and_then(|e| e.pending.take()) {
            self.write_demonstration(&pending, None)?;
        }
        if let Some(e) = self.episode.take() {
            self.episodes.push(json!({
                "log": crate::augment::sample::log_stem(&e.log),
                "frames": e.frames,
                "off_grid_frames": e.off_grid,
                "max_grid_error_secs": e.max_grid_error_secs,
            }));
        }
        if let Some((dataset, _)) = self.dataset.as_mut() {
            dataset.end_episode()?;
        }
        Ok(())
    }

    /// Checks frame `stamp_nanos` against the fps grid; counts and reports it when off.
    fn check_grid(&mut self, stamp_nanos: u64, sequence: u64, out: &mut Emitter) {
        let fps = f64::from(self.config.fps);
        let tolerance = self.config.grid_tolerance;
        let Some(e) = self.episode.as_mut() else {
            return;
        };
        let recorded = stamp_nanos.saturating_sub(e.first_stamp_nanos) as f64 * 1e-9;
        let expected = e.frames as f64 / fps;
        let error = (recorded - expected).abs();
        e.max_grid_error_secs = e.max_grid_error_secs.max(error);
        if error > tolerance / fps {
            e.off_grid += 1;
            let log = e.log.clone();
            let frame = e.frames;
            out.skip("off-fps-grid", || {
                format!(
                    "{log} frame {sequence}: recorded {recorded:.4} s after the episode's first frame, but dataset frame {frame} sits at {expected:.4} s on the {fps} fps grid (tolerance {:.4} s); its timestamp is written as {expected:.4} s",
                    tolerance / fps
                )
            });
        }
    }

    fn shape_of(image: &Image, gripper: bool, rotation: bool) -> Shape {
        Shape {
            gripper,
            rotation,
            width: image.width,
            height: image.height,
        }
    }

    fn consistent(
        &self,
        log: &str,
        frame: u64,
        image: &Image,
        gripper: bool,
        rotation: bool,
    ) -> Result<(), LeRobotWriteError> {
        let Some((_, shape)) = &self.dataset else {
            return Ok(());
        };
        let what = if (image.width, image.height) != (shape.width, shape.height) {
            format!(
                "image {}x{}, expected {}x{}",
                image.width, image.height, shape.width, shape.height
            )
        } else if gripper != shape.gripper {
            format!(
                "gripper state {}, expected {}",
                if gripper { "present" } else { "absent" },
                if shape.gripper { "one" } else { "none" }
            )
        } else if rotation != shape.rotation {
            format!(
                "rotation label {}, expected {}",
                if rotation { "present" } else { "absent" },
                if shape.rotation { "one" } else { "none" }
            )
        } else {
            return Ok(());
        };
        Err(LeRobotWriteError::Inconsistent {
            log: log.to_owned(),
            frame,
            what,
        })
    }

    /// Writes demonstration frame `frame` with the action toward `next` (None: the last
    /// frame, which stays where it is).
    fn write_demonstration(
        &mut self,
        frame: &PosedImage,
        next: Option<&PosedImage>,
    ) -> Result<(), BoxError> {
        let Some((dataset, shape)) = self.dataset.as_mut() else {
            return Err(LeRobotError::Closed.into());
        };
        let mut state = pose_values(&frame.world_from_camera);
        let mut action = match next {
            Some(n) => motion_values(&relative(&frame.world_from_camera, &n.world_from_camera)),
            None => vec![0.0; 6],
        };
        if shape.gripper {
            state.push(frame.gripper.unwrap_or_default() as f32);
            let target = next.and_then(|n| n.gripper).or(frame.gripper);
            action.push(target.unwrap_or_default() as f32);
        }
        let pixels = rgb8(&frame.image)?;
        dataset.push(&[
            FrameValue::Rgb(&pixels),
            FrameValue::F32(&state),
            FrameValue::F32(&action),
        ])?;
        if let Some(e) = self.episode.as_mut() {
            e.frames += 1;
        }
        Ok(())
    }

    fn process_posed(&mut self, frame: Arc<PosedImage>, out: &mut Emitter) -> Result<(), BoxError> {
        let origin = &frame.image.origin;
        self.consistent(
            &origin.log,
            origin.sequence,
            &frame.image,
            frame.gripper.is_some(),
            true,
        )?;
        self.open(Self::shape_of(&frame.image, frame.gripper.is_some(), true))?;
        self.episode_for(&origin.log, origin.stamp_nanos)?;
        let pending = self.episode.as_mut().and_then(|e| e.pending.take());
        if let Some(previous) = pending {
            self.write_demonstration(&previous, Some(&frame))?;
        }
        self.check_grid(origin.stamp_nanos, origin.sequence, out);
        if let Some(e) = self.episode.as_mut() {
            e.pending = Some(frame);
        }
        Ok(())
    }

    fn process_sample(&mut self, sample: Arc<LabeledSample>) -> Result<(), BoxError> {
        let origin = &sample.source().image.origin;
        let image = &sample.view.image;
        let (gripper, rotation) = (sample.gripper.is_some(), sample.rotation.is_some());
        self.consistent(&origin.log, origin.sequence, image, gripper, rotation)?;
        self.open(Self::shape_of(image, gripper, rotation))?;
        self.episode_for(&origin.log, origin.stamp_nanos)?;
        let p = &sample.view.perturbation;
        let world_from_view = match &p.t_from_tilde {
            Some(t_from_tilde) => sample.source().world_from_camera * t_from_tilde,
            None => sample.source().world_from_camera,
        };
        let mut state = pose_values(&world_from_view);
        let mut action: Vec<f32> = sample.translation.iter().map(|&v| v as f32).collect();
        if let Some(r) = sample.rotation {
            action.extend(r.iter().map(|&v| v as f32));
        }
        if let Some(g) = sample.gripper {
            // The label carries the gripper at t; the action is the gripper at t+k.
            let target = p.trajectory.gripper.get(&(origin.sequence + sample.k));
            state.push(g as f32);
            action.push(target.copied().unwrap_or(g) as f32);
        }
        let perturbation = p
            .t_from_tilde
            .as_ref()
            .map_or_else(|| vec![0.0; 6], motion_values);
        let pixels = rgb8(image)?;
        let Some((dataset, _)) = self.dataset.as_mut() else {
            return Err(LeRobotError::Closed.into());
        };
        dataset.push(&[
            FrameValue::Rgb(&pixels),
            FrameValue::F32(&state),
            FrameValue::F32(&action),
            FrameValue::I64(i64::from(!sample.is_real())),
            FrameValue::F32(&perturbation),
            FrameValue::F32(&[sample.view.valid_fraction as f32]),
            FrameValue::I64(origin.sequence as i64),
            FrameValue::I64(i64::from(p.sample_index)),
        ])?;
        if let Some(e) = self.episode.as_mut() {
            e.frames += 1;
        }
        Ok(())
    }

    fn made_by(&self, label_units: Option<&str>) -> Value {
        json!({
            "input": match self.mode { Mode::Demonstrations => "posed", Mode::Samples => "samples" },
            "action": match self.mode {
                Mode::Demonstrations => "camera motion to the next frame in the current camera frame (metres, rotation vector in radians); the last frame of an episode stays",
                Mode::Samples => "the sample's label: motion of the view toward frame t+k",
            },
            "label_units": label_units,
            "state": "world_from_camera as x, y, z, qx, qy, qz, qw",
            "graph": *self.graph,
            "episodes": self.episodes,
        })
    }
}

impl Operator for LeRobotWriteNode {
    fn process(&mut self, port: usize, frame: Frame, out: &mut Emitter) -> Result<(), BoxError> {
        match port {
            POSED => self.process_posed(frame.into_posed_image()?, out),
            SAMPLES => {
                let s = frame.into_labeled_sample()?;
                if self.units.is_none() {
                    self.units = Some(units_name(s.units));
                }
                self.process_sample(s)
            }
            other => Err(UnknownPort::of::<LeRobotWrite>(other).into()),
        }
    }

    fn flush(&mut self, _out: &mut Emitter) -> Result<(), BoxError> {
        self.end_episode()
    }

    fn finish(mut self: Box<Self>, outcome: Outcome) -> Result<Vec<Written>, BoxError> {
        let made_by = self.made_by(self.units);
        let (Some((dataset, _)), Some(folder)) = (self.dataset.take(), self.folder.take()) else {
            return match outcome {
                Outcome::Complete => Err(LeRobotWriteError::NoFrames {
                    node: self.node.clone(),
                    path: self.path.clone(),
                }
                .into()),
                _ => Ok(Vec::new()),
            };
        };
        if outcome == Outcome::Failed {
            drop(dataset);
            folder.remove()?;
            return Ok(Vec::new());
        }
        let summary = dataset.finish(made_by)?;
        let Some(path) = folder.close(outcome)? else {
            return Ok(Vec::new());
        };
        Ok(vec![Written {
            path,
            items: summary.frames,
            bytes: summary.bytes,
            complete: outcome == Outcome::Complete,
        }])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn port_indices_name_the_declared_ports() {
        crate::operator::assert_port_indices(
            LeRobotWrite::INPUTS,
            &[(POSED, "posed"), (SAMPLES, "samples")],
        );
    }
}
