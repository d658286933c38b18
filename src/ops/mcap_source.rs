//! `mcap-source`: reads MCAP logs through their summary index, chunk by chunk in log-time
//! order, and emits images, raw images, camera poses and calibration on typed outputs, and a
//! depth camera's images (in metres) and calibration where `depth_topic` names them.

use std::path::PathBuf;
use std::sync::Arc;

use bytes::Bytes;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::codecs::{
    CalibrationMsg, CodecError, CompressedImageMsg, Message, MessageKind, RawImageMsg,
};
use crate::frame::{
    Calibration, CompressedImage, DepthImage, Frame, FrameKind, FrameOrigin, Image, ImageFormat,
    Intrinsics, PixelFormat, PixelMap, Pose,
};
use crate::geometry::isometry_from_xyz_quat_xyzw;
use crate::mcapio::{LogReader, McapIoError, ReadMessage, ReadOptions};
use crate::operator::{
    BoxError, Built, NodeContext, OperatorKind, ParamProblem, PortSpec, Produced, Running, Source,
};
use crate::transport::Emitter;

pub struct McapSource;

/// What to do with a message that does not decode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum OnBadMessage {
    /// Stop the run with an error naming the file, topic and log time.
    #[default]
    Fail,
    /// Count it as skipped (reported; the run exits with code 3) and go on.
    Skip,
}

/// Parameters of `mcap-source`.
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct McapSourceConfig {
    /// MCAP files to read, one after the other (relative to the graph file's folder).
    pub paths: Vec<PathBuf>,
    /// Topics to read; when empty, every topic of the file except dmdflow's own records
    /// (`/actions`, `/gripper`). Each must have a supported schema.
    #[serde(default)]
    pub topics: Vec<String>,
    /// Read from this log time on (nanoseconds, inclusive).
    #[serde(default)]
    pub start_nanos: Option<u64>,
    /// Read up to this log time (nanoseconds, exclusive).
    #[serde(default)]
    pub end_nanos: Option<u64>,
    /// For transform topics (foxglove.FrameTransform, tf2_msgs/TFMessage): the child frame
    /// whose transform is the camera pose world_from_camera.
    #[serde(default)]
    pub camera_frame: Option<String>,
    #[serde(default)]
    pub on_bad_message: OnBadMessage,
    /// A depth camera's topic (sensor_msgs/Image or foxglove.RawImage in 16UC1, mono16 or
    /// 32FC1; or sensor_msgs/CompressedImage or foxglove.CompressedImage holding a 16-bit grey
    /// PNG, also as compressed_depth_image_transport writes it): its messages go to the
    /// `depth` output in metres instead of `images` or `raw`. RealSense:
    /// `/camera/camera/aligned_depth_to_color/image_raw`.
    #[serde(default)]
    pub depth_topic: Option<String>,
    /// Metres per unit of 16-bit depth (16UC1, mono16, PNG): 0.001 for millimetres, as
    /// RealSense and most ROS 2 drivers write. 32FC1 is metres and takes no scale.
    #[serde(default = "default_depth_scale")]
    pub depth_scale: f64,
    /// The depth camera's own calibration topic (sensor_msgs/CameraInfo,
    /// foxglove.CameraCalibration), where depth is not aligned to the colour camera: it goes
    /// to the `depth_calibration` output instead of `calibration`.
    #[serde(default)]
    pub depth_calibration_topic: Option<String>,
}

fn default_depth_scale() -> f64 {
    0.001
}

const IMAGES: usize = 0;
const RAW: usize = 1;
const POSES: usize = 2;
const CALIBRATION: usize = 3;
const DEPTH: usize = 4;
const DEPTH_CALIBRATION: usize = 5;

fn read_options(config: &McapSourceConfig) -> ReadOptions {
    let mut topics = config.topics.clone();
    // Listed topics read the depth topics too: naming them is asking for them.
    if !topics.is_empty() {
        for extra in [&config.depth_topic, &config.depth_calibration_topic]
            .into_iter()
            .flatten()
        {
            if !topics.contains(extra) {
                topics.push(extra.clone());
            }
        }
    }
    ReadOptions {
        topics,
        start_nanos: config.start_nanos,
        end_nanos: config.end_nanos,
    }
}

impl OperatorKind for McapSource {
    type Config = McapSourceConfig;
    const NAME: &'static str = "mcap-source";
    const SUMMARY: &'static str = "Reads MCAP logs (indexed, chunk by chunk, in log-time order) into images, poses, calibration and depth.";
    const INPUTS: &'static [PortSpec] = &[];
    const OUTPUTS: &'static [PortSpec] = &[
        PortSpec::output(
            "images",
            FrameKind::CompressedImage,
            "foxglove.CompressedImage, sensor_msgs/CompressedImage",
        ),
        PortSpec::output(
            "raw",
            FrameKind::Image,
            "foxglove.RawImage, sensor_msgs/Image",
        ),
        PortSpec::output(
            "poses",
            FrameKind::Pose,
            "foxglove.PoseInFrame/PosesInFrame, geometry_msgs/PoseStamped, transforms of camera_frame",
        ),
        PortSpec::output(
            "calibration",
            FrameKind::Calibration,
            "foxglove.CameraCalibration, sensor_msgs/CameraInfo",
        ),
        PortSpec::output(
            "depth",
            FrameKind::Depth,
            "depth_topic's images in metres (16UC1/mono16 times depth_scale, 32FC1, 16-bit PNG)",
        ),
        PortSpec::output(
            "depth_calibration",
            FrameKind::Calibration,
            "depth_calibration_topic's calibration",
        ),
    ];

    fn check(config: &Self::Config, ctx: &NodeContext) -> Vec<ParamProblem> {
        let mut problems = Vec::new();
        if config.paths.is_empty() {
            problems.push(ParamProblem::new("paths", "give at least one MCAP file"));
        }
        if let (Some(s), Some(e)) = (config.start_nanos, config.end_nanos)
            && e <= s
        {
            problems.push(ParamProblem::new(
                "end_nanos",
                format!("end {e} is not after start {s}"),
            ));
        }
        if !(config.depth_scale.is_finite() && config.depth_scale > 0.0) {
            problems.push(ParamProblem::new(
                "depth_scale",
                format!("must be a finite number > 0, found {}", config.depth_scale),
            ));
        }
        if config.depth_topic.is_none() && config.depth_calibration_topic.is_some() {
            problems.push(ParamProblem::new(
                "depth_calibration_topic",
                "a depth calibration without a depth_topic has nothing to calibrate",
            ));
        }
        if config.depth_topic.is_none() && ctx.is_connected("depth") {
            problems.push(ParamProblem::new(
                "depth_topic",
                "the `depth` output is connected: name the depth topic",
            ));
        }
        for path in &config.paths {
            let path = ctx.resolve(path);
            match LogReader::open(&path, &read_options(config)) {
                Ok(reader) => {
                    problems.extend(check_depth_topics(config, &path, &reader.topic_kinds()));
                    let transforms = reader
                        .topic_kinds()
                        .iter()
                        .any(|(_, k)| *k == MessageKind::Transforms);
                    if transforms && config.camera_frame.is_none() {
                        problems.push(ParamProblem::new(
                            "camera_frame",
                            format!(
                                "{} has transform topics: name the child frame that is the camera",
                                path.display()
                            ),
                        ));
                    }
                }
                Err(e) => problems.push(ParamProblem::new("paths", e.to_string())),
            }
        }
        problems
    }

    fn build(config: Self::Config, ctx: &NodeContext) -> Result<Built, BoxError> {
        let paths = config.paths.iter().map(|p| ctx.resolve(p)).collect();
        Ok(Built::unstarted(move || {
            Ok(Running::Source(Box::new(McapSourceNode::open(
                config, paths,
            )?)))
        }))
    }
}

/// A depth topic the log does not have, or one of a kind that cannot be depth.
fn check_depth_topics(
    config: &McapSourceConfig,
    path: &std::path::Path,
    kinds: &[(Arc<str>, MessageKind)],
) -> Vec<ParamProblem> {
    let mut problems = Vec::new();
    let wanted = [
        (
            "depth_topic",
            &config.depth_topic,
            &[MessageKind::RawImage, MessageKind::CompressedImage][..],
        ),
        (
            "depth_calibration_topic",
            &config.depth_calibration_topic,
            &[MessageKind::Calibration][..],
        ),
    ];
    for (param, topic, accepted) in wanted {
        let Some(topic) = topic else { continue };
        let found: Vec<MessageKind> = kinds
            .iter()
            .filter(|(t, _)| t.as_ref() == topic)
            .map(|(_, k)| *k)
            .collect();
        if found.is_empty() {
            let present: Vec<&str> = kinds.iter().map(|(t, _)| t.as_ref()).collect();
            problems.push(ParamProblem::new(
                param,
                format!(
                    "{} has no topic {topic} with a supported schema (its topics: {})",
                    path.display(),
                    present.join(", ")
                ),
            ));
        } else if let Some(k) = found.iter().find(|k| !accepted.contains(k)) {
            problems.push(ParamProblem::new(
                param,
                format!(
                    "{}: topic {topic} carries {k:?} messages, expected one of {accepted:?}",
                    path.display()
                ),
            ));
        }
    }
    problems
}

#[derive(Debug, thiserror::Error)]
pub enum McapSourceError {
    #[error(transparent)]
    Mcap(#[from] McapIoError),
    #[error("{log}: topic {topic}: message at log time {log_time_nanos} ns: {detail}")]
    BadMessage {
        log: String,
        topic: String,
        log_time_nanos: u64,
        detail: BadMessage,
    },
}

/// A started `mcap-source`: every log opened once (so a missing or damaged one fails the
/// start, and the messages are counted for progress); each is read when its turn comes.
struct McapSourceNode {
    config: McapSourceConfig,
    paths: Vec<PathBuf>,
    next_file: usize,
    /// The log being read; None between logs.
    reader: Option<LogReader>,
    log: Arc<str>,
    expected: Option<u64>,
}

fn image_format(format: &str) -> Option<ImageFormat> {
    let f = format.to_ascii_lowercase();
    if f.contains("jpeg") || f.contains("jpg") {
        Some(ImageFormat::Jpeg)
    } else if f.contains("png") {
        Some(ImageFormat::Png)
    } else {
        None
    }
}

fn pixel_format(encoding: &str) -> Option<PixelFormat> {
    match encoding {
        "rgb8" => Some(PixelFormat::Rgb8),
        "bgr8" => Some(PixelFormat::Bgr8),
        "rgba8" => Some(PixelFormat::Rgba8),
        "mono8" | "8UC1" => Some(PixelFormat::Mono8),
        _ => None,
    }
}

/// A message's own stamp where it has one, else its log time.
fn stamp(header_nanos: u64, log_time_nanos: u64) -> u64 {
    if header_nanos > 0 {
        header_nanos
    } else {
        log_time_nanos
    }
}

/// Why a message did not become frames.
#[derive(Debug, thiserror::Error)]
pub enum BadMessage {
    #[error(transparent)]
    Decode(#[from] CodecError),
    #[error("image format `{0}` is neither jpeg nor png")]
    ImageFormat(String),
    #[error("raw encoding `{0}` is not one of rgb8, bgr8, rgba8, mono8")]
    RawEncoding(String),
    #[error("raw image of {width}x{height} has no pixels")]
    NoPixels { width: u32, height: u32 },
    #[error(
        "{width}x{height} {encoding} needs rows of {row} bytes, found step {step} and {found} bytes"
    )]
    RawLength {
        width: u32,
        height: u32,
        encoding: String,
        row: usize,
        step: usize,
        found: usize,
    },
    #[error("pose is not finite or its quaternion is zero")]
    Pose,
    #[error("calibration K has fx = {fx}, fy = {fy}; both must be > 0")]
    Focal { fx: f64, fy: f64 },
    #[error("depth: {0}")]
    Depth(#[from] crate::codecs::depth::DepthDecodeError),
    #[error("a {0:?} message on the depth topic is not an image")]
    DepthKind(MessageKind),
}

/// One message's place in its log: what every frame made of it carries.
struct At {
    log: Arc<str>,
    topic: Arc<str>,
    sequence: u64,
    log_time_nanos: u64,
}

impl At {
    /// The origin of a frame stamped `header_nanos` (its log time where that is 0).
    fn origin(&self, header_nanos: u64) -> FrameOrigin {
        FrameOrigin {
            log: self.log.clone(),
            topic: self.topic.clone(),
            sequence: self.sequence,
            stamp_nanos: stamp(header_nanos, self.log_time_nanos),
        }
    }

    fn pose(
        &self,
        stamp_nanos: u64,
        t: [f64; 3],
        q: [f64; 4],
    ) -> Result<(usize, Frame), BadMessage> {
        let world_from_camera = isometry_from_xyz_quat_xyzw(t, q).ok_or(BadMessage::Pose)?;
        Ok((
            POSES,
            Frame::Pose(Arc::new(Pose {
                origin: self.origin(stamp_nanos),
                world_from_camera,
                arm: None,
            })),
        ))
    }

    fn compressed(&self, m: CompressedImageMsg) -> Result<(usize, Frame), BadMessage> {
        let format = image_format(&m.format).ok_or(BadMessage::ImageFormat(m.format))?;
        let frame = CompressedImage {
            origin: self.origin(m.stamp_nanos),
            frame_id: Arc::from(m.frame_id),
            format,
            data: Bytes::from(m.data),
        };
        Ok((IMAGES, Frame::CompressedImage(Arc::new(frame))))
    }

    fn raw(&self, mut m: RawImageMsg) -> Result<(usize, Frame), BadMessage> {
        let format =
            pixel_format(&m.encoding).ok_or_else(|| BadMessage::RawEncoding(m.encoding.clone()))?;
        let row = m.width as usize * format.bytes_per_pixel();
        let step = m.step as usize;
        if m.width == 0 || m.height == 0 {
            return Err(BadMessage::NoPixels {
                width: m.width,
                height: m.height,
            });
        }
        if step < row || m.data.len() < step.saturating_mul(m.height as usize) {
            return Err(BadMessage::RawLength {
                width: m.width,
                height: m.height,
                encoding: m.encoding,
                row,
                step,
                found: m.data.len(),
            });
        }
        // Rows padded to `step` are packed; tightly packed data is taken as is.
        let pixels = if step == row {
            m.data.truncate(row * m.height as usize);
            Bytes::from(m.data)
        } else {
            Bytes::from(
                m.data
                    .chunks(step)
                    .take(m.height as usize)
                    .flat_map(|r| r[..row].to_vec())
                    .collect::<Vec<u8>>(),
            )
        };
        let image = Image {
            origin: self.origin(m.stamp_nanos),
            frame_id: Arc::from(m.frame_id),
            width: m.width,
            height: m.height,
            format,
            pixels,
            from_recorded: PixelMap::IDENTITY,
            rectified_to: None,
            encoded: None,
        };
        Ok((RAW, Frame::Image(Arc::new(image))))
    }

    fn depth(&self, message: Message, scale: f64) -> Result<(usize, Frame), BadMessage> {
        use crate::codecs::depth::{compressed_depth_metres, raw_depth_metres};
        let (stamp_nanos, frame_id, pixels) = match message {
            Message::RawImage(m) => {
                let pixels = raw_depth_metres(
                    m.width,
                    m.height,
                    &m.encoding,
                    m.is_bigendian,
                    m.step,
                    &m.data,
                    scale,
                )?;
                (m.stamp_nanos, m.frame_id, pixels)
            }
            Message::CompressedImage(m) => {
                let pixels = compressed_depth_metres(&m.format, &m.data, scale)?;
                (m.stamp_nanos, m.frame_id, pixels)
            }
            other => return Err(BadMessage::DepthKind(other.kind())),
        };
        let depth = DepthImage {
            origin: self.origin(stamp_nanos),
            frame_id: Arc::from(frame_id),
            width: pixels.width,
            height: pixels.height,
            metres: pixels.metres.into(),
            from_recorded: PixelMap::IDENTITY,
        };
        Ok((DEPTH, Frame::Depth(Arc::new(depth))))
    }

    fn calibration(&self, m: CalibrationMsg) -> Result<(usize, Frame), BadMessage> {
        let recorded = m.integer_centred();
        if !(recorded.fx > 0.0 && recorded.fy > 0.0) {
            return Err(BadMessage::Focal {
                fx: recorded.fx,
                fy: recorded.fy,
            });
        }
        // ROS and Foxglove calibrations put pixel centres at integers; ours at + 0.5.
        let intrinsics = Intrinsics::from_integer_centred(recorded);
        let c = Calibration {
            origin: self.origin(m.stamp_nanos),
            frame_id: Arc::from(m.frame_id),
            intrinsics,
        };
        Ok((CALIBRATION, Frame::Calibration(Arc::new(c))))
    }
}

impl McapSourceNode {
    fn open(config: McapSourceConfig, paths: Vec<PathBuf>) -> Result<Self, McapIoError> {
        let mut total = Some(0u64);
        for path in &paths {
            let reader = LogReader::open(path, &read_options(&config))?;
            total = total.zip(reader.message_count()).map(|(a, b)| a + b);
        }
        Ok(McapSourceNode {
            config,
            paths,
            next_file: 0,
            reader: None,
            log: Arc::from(""),
            expected: total,
        })
    }

    /// Turns one decoded message into frames, each with its output port.
    fn frames(&self, read: ReadMessage) -> Result<Vec<(usize, Frame)>, BadMessage> {
        let at = At {
            log: self.log.clone(),
            topic: read.topic,
            sequence: read.sequence,
            log_time_nanos: read.log_time_nanos,
        };
        let message = read.message?;
        let on = |topic: &Option<String>| topic.as_deref() == Some(at.topic.as_ref());
        if on(&self.config.depth_topic) {
            return Ok(vec![at.depth(message, self.config.depth_scale)?]);
        }
        if on(&self.config.depth_calibration_topic) {
            let Message::Calibration(m) = message else {
                return Err(BadMessage::DepthKind(message.kind()));
            };
            let (_, frame) = at.calibration(m)?;
            return Ok(vec![(DEPTH_CALIBRATION, frame)]);
        }
        Ok(match message {
            Message::CompressedImage(m) => vec![at.compressed(m)?],
            Message::RawImage(m) => vec![at.raw(m)?],
            Message::Pose(m) => vec![at.pose(m.stamp_nanos, m.translation, m.rotation_xyzw)?],
            Message::Poses(ms) => ms
                .into_iter()
                .map(|m| at.pose(m.stamp_nanos, m.translation, m.rotation_xyzw))
                .collect::<Result<_, _>>()?,
            Message::Transforms(ts) => ts
                .into_iter()
                .filter(|t| Some(&t.child_frame_id) == self.config.camera_frame.as_ref())
                .map(|t| at.pose(t.stamp_nanos, t.translation, t.rotation_xyzw))
                .collect::<Result<_, _>>()?,
            Message::Calibration(m) => vec![at.calibration(m)?],
        })
    }

    fn open_next(&mut self) -> Result<bool, BoxError> {
        let Some(path) = self.paths.get(self.next_file) else {
            return Ok(false);
        };
        let reader = LogReader::open(path, &read_options(&self.config))?;
        self.log = Arc::from(path.display().to_string());
        self.reader = Some(reader);
        self.next_file += 1;
        Ok(true)
    }
}

impl Source for McapSourceNode {
    fn produce(&mut self, out: &mut Emitter) -> Result<Produced, BoxError> {
        loop {
            if self.reader.is_none() && !self.open_next()? {
                return Ok(Produced::Done);
            }
            let Some(reader) = self.reader.as_mut() else {
                continue;
            };
            let Some(read) = reader.next() else {
                self.reader = None;
                continue;
            };
            let read = read?;
            let (topic, log_time) = (read.topic.clone(), read.log_time_nanos);
            match self.frames(read) {
                Ok(frames) => {
                    for (port, frame) in frames {
                        out.emit(port, frame)?;
                    }
                }
                Err(detail) => {
                    let error = McapSourceError::BadMessage {
                        log: self.log.to_string(),
                        topic: topic.to_string(),
                        log_time_nanos: log_time,
                        detail,
                    };
                    match self.config.on_bad_message {
                        OnBadMessage::Fail => return Err(error.into()),
                        OnBadMessage::Skip => out.skip("bad-message", || error.to_string()),
                    }
                }
            }
            return Ok(Produced::More);
        }
    }

    fn expected_items(&self) -> Option<u64> {
        self.expected
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codecs::RawImageMsg;

    #[test]
    fn port_indices_name_the_declared_ports() {
        crate::operator::assert_port_indices(
            McapSource::OUTPUTS,
            &[
                (IMAGES, "images"),
                (RAW, "raw"),
                (POSES, "poses"),
                (CALIBRATION, "calibration"),
                (DEPTH, "depth"),
                (DEPTH_CALIBRATION, "depth_calibration"),
            ],
        );
    }

    fn node() -> McapSourceNode {
        let config: McapSourceConfig = toml::from_str("paths = []").unwrap();
        McapSourceNode {
            config,
            paths: Vec::new(),
            next_file: 0,
            reader: None,
            log: Arc::from("t.mcap"),
            expected: None,
        }
    }

    fn raw(width: u32, height: u32, step: u32, len: usize) -> ReadMessage {
        ReadMessage {
            topic: Arc::from("/raw"),
            channel_id: 1,
            sequence: 0,
            log_time_nanos: 5,
            publish_time_nanos: 5,
            message: Ok(Message::RawImage(RawImageMsg {
                stamp_nanos: 0,
                frame_id: "cam".into(),
                width,
                height,
                encoding: "rgb8".into(),
                is_bigendian: false,
                step,
                data: vec![7; len],
            })),
        }
    }

    #[test]
    fn malformed_raw_images_are_errors_not_panics() {
        let n = node();
        let error = |m| n.frames(m).unwrap_err().to_string();
        assert!(error(raw(0, 0, 0, 0)).contains("no pixels"));
        assert!(error(raw(2, 2, 5, 12)).contains("needs rows of 6 bytes"));
        assert!(n.frames(raw(2, 2, 6, 11)).is_err());
        assert!(n.frames(raw(2, 2, u32::MAX, 12)).is_err());
        // Padded rows are packed.
        let frames = n.frames(raw(2, 2, 8, 16)).unwrap();
        let Frame::Image(image) = &frames[0].1 else {
            panic!()
        };
        assert_eq!(image.pixels.len(), 12);
        assert_eq!(image.origin.stamp_nanos, 5, "no header stamp: the log time");
    }

    #[test]
    fn the_depth_topic_goes_to_the_depth_output_in_metres_and_bad_depth_is_named() {
        let mut n = node();
        n.config.depth_topic = Some("/raw".into());
        let mut m = raw(2, 1, 4, 4);
        if let Ok(Message::RawImage(r)) = &mut m.message {
            r.encoding = "16UC1".into();
            r.data = vec![0xE8, 0x03, 0x00, 0x00];
        }
        let frames = n.frames(m).unwrap();
        let [(DEPTH, Frame::Depth(d))] = &frames[..] else {
            panic!("{frames:?}")
        };
        assert_eq!(&d.metres[..], &[1.0, 0.0]);
        assert_eq!((d.width, d.height, d.origin.stamp_nanos), (2, 1, 5));
        // rgb8 on the depth topic is not depth.
        let e = n.frames(raw(2, 2, 6, 12)).unwrap_err().to_string();
        assert!(e.contains("depth encoding `rgb8`"), "{e}");
    }
}
