//! `dmdflow sim record`: renders an expert (or play) episode of the push scene and writes it
//! as an MCAP log with JPEG images, ground-truth camera poses, calibration and the puck's
//! pose, in Foxglove schemas, and on request the aligned depth of every frame. The scene
//! itself goes into the log's metadata so any other camera pose can be rendered later as
//! ground truth.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use serde::Serialize;

use super::{
    Demo, ExpertOptions, Intrinsics, Scene, SceneKind, SimError, encode_jpeg, play_demo, push_demo,
    render_with_depth,
};
use crate::codecs::{CalibrationMsg, CompressedImageMsg, Message, PoseMsg, RawImageMsg};
use crate::mcapio::{LogWriter, McapIoError};

/// Topics the recorder writes (and the fixture graphs read).
pub use crate::codecs::topics::{
    CALIBRATION_TOPIC, DEPTH_TOPIC, IMAGE_TOPIC, POSE_TOPIC, PUCK_TOPIC,
};
/// Metadata record holding the scene as JSON.
pub const SCENE_METADATA: &str = "dmdflow.scene";

#[derive(Debug, Clone, Serialize)]
pub struct RecordOptions {
    /// Not part of the recorded metadata: the same episode is the same bytes wherever written.
    #[serde(skip)]
    pub out: PathBuf,
    pub seed: u64,
    /// Image size; the focal length scales with the width (260 px at 320).
    pub width: u32,
    pub height: u32,
    pub jpeg_quality: u8,
    /// Random motion around the puck for this many steps instead of an expert push.
    pub play_steps: Option<usize>,
    pub expert: ExpertOptions,
    /// The world of the episode. Left out of the recorded options when flat, as `depth` is
    /// when off, so logs recorded before either existed stay byte-identical.
    #[serde(skip_serializing_if = "SceneKind::is_flat")]
    pub scene: SceneKind,
    /// Also write each frame's depth on [`DEPTH_TOPIC`] (see [`depth_image_msg`]).
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub depth: bool,
}

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Mcap(#[from] Box<McapIoError>),
    #[error("image size {width}x{height} is not usable: both must be between 16 and 4096")]
    Size { width: u32, height: u32 },
}

#[derive(Debug, Clone, Serialize)]
pub struct RecordSummary {
    pub path: PathBuf,
    pub frames: usize,
    pub success: bool,
    pub bytes: u64,
}

/// The recorder's camera for an image size.
pub fn intrinsics(width: u32, height: u32) -> Intrinsics {
    let f = 260.0 * f64::from(width) / 320.0;
    Intrinsics {
        fx: f,
        fy: f,
        cx: f64::from(width) / 2.0,
        cy: f64::from(height) / 2.0,
        width,
        height,
    }
}

pub(crate) fn pose_msg(stamp_nanos: u64, pose: &Isometry3<f64>) -> Message {
    Message::Pose(PoseMsg::from_isometry(stamp_nanos, "world", pose))
}

pub(crate) fn calibration_msg(stamp_nanos: u64, k: &Intrinsics) -> Message {
    Message::Calibration(CalibrationMsg::pinhole(
        stamp_nanos,
        "camera",
        &k.to_integer_centred(),
    ))
}

/// Depth as `/camera/depth` carries it, the way a RealSense writes it: `foxglove.RawImage`,
/// `16UC1`, little-endian u16 millimetres (rounded), 0 for no reading (the sky, and anything
/// past the 65.535 m a u16 holds), `step = width * 2`, stamped and framed as the colour image
/// and sharing its calibration. `depth_m` is z along the optical axis (m), 0.0 for none.
pub fn depth_image_msg(stamp_nanos: u64, k: &Intrinsics, depth_m: &[f32]) -> Message {
    let mut data = Vec::with_capacity(depth_m.len() * 2);
    for &z in depth_m {
        let mm = f64::from(z) * 1000.0 + 0.5;
        let v = if z > 0.0 && mm < 65536.0 {
            mm as u16
        } else {
            0
        };
        data.extend_from_slice(&v.to_le_bytes());
    }
    Message::RawImage(RawImageMsg {
        stamp_nanos,
        frame_id: "camera".into(),
        width: k.width,
        height: k.height,
        encoding: "16UC1".into(),
        step: k.width * 2,
        data,
    })
}

/// Runs the episode and renders every frame of it.
pub fn episode(options: &RecordOptions) -> Result<(Scene, Demo), RecordError> {
    let scene = Scene::new(options.scene, options.seed);
    let demo = match options.play_steps {
        Some(steps) => play_demo(&scene, &options.expert, options.seed, steps)?,
        None => push_demo(&scene, &options.expert, options.seed)?,
    };
    Ok((scene, demo))
}

/// Records one episode to `options.out` (written as `.partial`, renamed when complete).
pub fn record(options: &RecordOptions) -> Result<RecordSummary, RecordError> {
    let (w, h) = (options.width, options.height);
    if !(16..=4096).contains(&w) || !(16..=4096).contains(&h) {
        return Err(RecordError::Size {
            width: w,
            height: h,
        });
    }
    let k = intrinsics(w, h);
    let (scene, demo) = episode(options)?;
    let mut writer = LogWriter::create(&options.out).map_err(Box::new)?;
    let mut metadata = BTreeMap::new();
    // Serializing plain structs of numbers cannot fail.
    metadata.insert(
        "scene".to_owned(),
        serde_json::to_string(&scene).unwrap_or_default(),
    );
    metadata.insert(
        "intrinsics".to_owned(),
        serde_json::to_string(&k).unwrap_or_default(),
    );
    metadata.insert(
        "options".to_owned(),
        serde_json::to_string(options).unwrap_or_default(),
    );
    writer
        .write_metadata(SCENE_METADATA, metadata)
        .map_err(Box::new)?;

    let first_stamp = demo.frames.first().map_or(0, |f| f.stamp_nanos);
    writer
        .write(
            CALIBRATION_TOPIC,
            &calibration_msg(first_stamp, &k),
            first_stamp,
            first_stamp,
        )
        .map_err(Box::new)?;
    let mut world = scene.clone();
    for frame in &demo.frames {
        world.puck.center_xy = frame.puck_xy;
        let (rgb, depth) = render_with_depth(&world, &frame.world_from_camera, &k);
        let jpeg = encode_jpeg(&rgb, w, h, options.jpeg_quality)?;
        let t = frame.stamp_nanos;
        if options.depth {
            writer
                .write(DEPTH_TOPIC, &depth_image_msg(t, &k, &depth), t, t)
                .map_err(Box::new)?;
        }
        let image = Message::CompressedImage(CompressedImageMsg {
            stamp_nanos: t,
            frame_id: "camera".into(),
            format: "jpeg".into(),
            data: jpeg,
        });
        writer.write(IMAGE_TOPIC, &image, t, t).map_err(Box::new)?;
        writer
            .write(POSE_TOPIC, &pose_msg(t, &frame.world_from_camera), t, t)
            .map_err(Box::new)?;
        let puck = Isometry3::from_parts(
            Translation3::new(frame.puck_xy[0], frame.puck_xy[1], scene.puck.height / 2.0),
            UnitQuaternion::identity(),
        );
        writer
            .write(PUCK_TOPIC, &pose_msg(t, &puck), t, t)
            .map_err(Box::new)?;
    }
    let summary = writer.commit().map_err(Box::new)?;
    Ok(RecordSummary {
        path: summary.path,
        frames: demo.frames.len(),
        success: demo.success,
        bytes: summary.bytes,
    })
}

/// Reads the scene a recorder log was made from, for rendering ground truth.
pub fn scene_of(path: &Path) -> Result<Option<Scene>, McapIoError> {
    let metadata = crate::mcapio::read_metadata(path, SCENE_METADATA)?;
    Ok(metadata.and_then(|m| m.get("scene").and_then(|s| serde_json::from_str(s).ok())))
}

/// A recorder log's scene with the puck's position at every frame: what the `render`
/// synthesizer needs to draw the log's world from any camera at any of its frames.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedScene {
    /// The scene as recorded (the puck at its start position).
    pub scene: Scene,
    /// The puck centre (m) by frame stamp (ns), from `/scene/puck`.
    pub puck_xy_by_stamp: BTreeMap<u64, [f64; 2]>,
}

/// Why a log's recorded scene could not be read.
#[derive(Debug, thiserror::Error)]
pub enum RecordedSceneError {
    #[error(transparent)]
    Mcap(#[from] Box<McapIoError>),
    #[error(
        "{}: metadata `{SCENE_METADATA}` has no readable `scene` entry (expected the JSON a `dmdflow sim record` log carries): {detail}",
        path.display()
    )]
    BadScene { path: PathBuf, detail: String },
    #[error(
        "{}: topic {PUCK_TOPIC}: message at log time {log_time_nanos} ns is not a pose: {detail}",
        path.display()
    )]
    BadPuck {
        path: PathBuf,
        log_time_nanos: u64,
        detail: String,
    },
}

impl RecordedScene {
    /// Reads the scene and the puck's track of a recorder log; `None` when the log has no
    /// `dmdflow.scene` metadata (it was not made by `dmdflow sim record`).
    pub fn read(path: &Path) -> Result<Option<RecordedScene>, RecordedSceneError> {
        let Some(metadata) =
            crate::mcapio::read_metadata(path, SCENE_METADATA).map_err(Box::new)?
        else {
            return Ok(None);
        };
        let bad = |detail: String| RecordedSceneError::BadScene {
            path: path.to_path_buf(),
            detail,
        };
        let json = metadata
            .get("scene")
            .ok_or_else(|| bad("no `scene` key".into()))?;
        let scene: Scene = serde_json::from_str(json).map_err(|e| bad(e.to_string()))?;
        let options = crate::mcapio::ReadOptions {
            topics: vec![PUCK_TOPIC.to_owned()],
            ..Default::default()
        };
        let mut puck_xy_by_stamp = BTreeMap::new();
        for read in crate::mcapio::LogReader::open(path, &options).map_err(Box::new)? {
            let read = read.map_err(Box::new)?;
            let bad_puck = |detail: String| RecordedSceneError::BadPuck {
                path: path.to_path_buf(),
                log_time_nanos: read.log_time_nanos,
                detail,
            };
            match &read.message {
                Ok(crate::codecs::Message::Pose(pose)) => {
                    let [x, y, _] = pose.translation;
                    puck_xy_by_stamp.insert(read.log_time_nanos, [x, y]);
                }
                Ok(other) => return Err(bad_puck(format!("found {:?}", other.kind()))),
                Err(e) => return Err(bad_puck(e.to_string())),
            }
        }
        Ok(Some(RecordedScene {
            scene,
            puck_xy_by_stamp,
        }))
    }

    /// The world at the frame stamped `stamp_nanos` (the puck where it was then); `None` when
    /// the log has no puck pose at that stamp.
    pub fn at(&self, stamp_nanos: u64) -> Option<Scene> {
        let xy = self.puck_xy_by_stamp.get(&stamp_nanos)?;
        let mut scene = self.scene.clone();
        scene.puck.center_xy = *xy;
        Some(scene)
    }
}
