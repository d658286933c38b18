//! `mcap-sink`: writes frames to an MCAP log (zstd chunks, full summary and indexes) in the
//! Foxglove well-known schemas, so the output opens in Foxglove and any MCAP reader. The file
//! is written as `.partial` and renamed only when the run completes.

use std::collections::VecDeque;
use std::path::PathBuf;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::codecs::action_json::{self, LoggedAction};
use crate::codecs::image_data::encode;
use crate::codecs::{CalibrationMsg, CompressedImageMsg, Message, PoseMsg, RawImageMsg};
use crate::frame::{Frame, FrameKind, Image, ImageFormat, Intrinsics, PixelFormat};
use crate::mcapio::LogWriter;
use crate::operator::{
    BoxError, Built, NodeContext, Operator, OperatorKind, Outcome, ParamProblem, PortSpec, Running,
    UnknownPort, Written,
};
use crate::transport::Emitter;

pub struct McapSink;

/// How images are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum ImageEncoding {
    /// foxglove.CompressedImage, JPEG at `jpeg_quality`.
    #[default]
    Jpeg,
    /// foxglove.CompressedImage, PNG (lossless).
    Png,
    /// foxglove.RawImage, rgb8.
    Raw,
    /// The camera's own bytes (JPEG or PNG, as the source delivered them) wherever `decode`
    /// changed no pixel, so a recording loses no generation of quality and spends no encode
    /// per frame; a frame whose pixels were changed (rectified, cropped, resized) or that came
    /// raw is encoded as JPEG at `jpeg_quality`.
    Camera,
}

/// Parameters of `mcap-sink`.
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct McapSinkConfig {
    /// The MCAP file to write (relative to the graph file's folder).
    pub path: PathBuf,
    #[serde(default)]
    pub image_encoding: ImageEncoding,
    #[serde(default = "default_quality")]
    pub jpeg_quality: u8,
    /// Topics are PREFIX/image (or PREFIX/image_raw), PREFIX/pose, PREFIX/calibration.
    #[serde(default = "default_prefix")]
    pub topic_prefix: String,
}

fn default_quality() -> u8 {
    90
}

fn default_prefix() -> String {
    "/camera".to_owned()
}

const PORTS: usize = 5;

impl OperatorKind for McapSink {
    type Config = McapSinkConfig;
    const NAME: &'static str = "mcap-sink";
    const SUMMARY: &'static str =
        "Writes frames to an MCAP log in Foxglove schemas (zstd chunks, indexed), atomically.";
    const INPUTS: &'static [PortSpec] = &[
        PortSpec::optional_input(
            "posed",
            FrameKind::PosedImage,
            "image, pose and calibration",
        ),
        PortSpec::optional_input("images", FrameKind::Image, "images"),
        PortSpec::optional_input(
            "compressed",
            FrameKind::CompressedImage,
            "compressed images, written as they are",
        ),
        PortSpec::optional_input("poses", FrameKind::Pose, "camera poses"),
        PortSpec::optional_input(
            "actions",
            FrameKind::Action,
            "actions, as dmdflow.Action JSON on /actions",
        ),
    ];
    const OUTPUTS: &'static [PortSpec] = &[];

    fn check(config: &Self::Config, _ctx: &NodeContext) -> Vec<ParamProblem> {
        let mut problems = Vec::new();
        if !(1..=100).contains(&config.jpeg_quality) {
            problems.push(ParamProblem::new(
                "jpeg_quality",
                format!("must be 1 to 100, found {}", config.jpeg_quality),
            ));
        }
        if !config.topic_prefix.starts_with('/') {
            problems.push(ParamProblem::new("topic_prefix", "must start with `/`"));
        }
        problems
    }

    fn build(config: Self::Config, ctx: &NodeContext) -> Result<Built, BoxError> {
        let path = ctx.resolve(&config.path);
        // Unconnected inputs never deliver: they count as ended from the start.
        let ended = std::array::from_fn(|p| !ctx.is_connected(Self::INPUTS[p].name));
        Ok(Built::unstarted(move || {
            crate::output::create_parent_dir(&path)?;
            Ok(Running::Operator(Box::new(McapSinkNode {
                writer: LogWriter::create(&path)?,
                config,
                queues: Default::default(),
                ended,
                last_intrinsics: None,
                last_extrinsics: None,
            })))
        }))
    }
}

/// A started `mcap-sink`: its `.partial` file open.
struct McapSinkNode {
    config: McapSinkConfig,
    writer: LogWriter,
    /// Frames waiting, per input, so inputs are merged in time order whatever the thread
    /// timing: the file is the same bytes on every run.
    queues: [VecDeque<Frame>; PORTS],
    ended: [bool; PORTS],
    last_intrinsics: Option<Intrinsics>,
    /// The arm's extrinsics last written (a recording on the arm writes them once, and again
    /// only if they change).
    last_extrinsics: Option<nalgebra::Isometry3<f64>>,
}

/// A message in one of dmdflow's own JSON schemas.
struct JsonMessage {
    topic: String,
    schema_name: &'static str,
    schema: &'static str,
    data: Vec<u8>,
}

#[derive(Debug, thiserror::Error)]
pub enum McapSinkError {
    #[error(
        "cannot encode {} frame {} ({}x{}) as {what}: {source}",
        log,
        sequence,
        width,
        height
    )]
    Encode {
        log: String,
        sequence: u64,
        width: u32,
        height: u32,
        what: &'static str,
        source: image::ImageError,
    },
    #[error("{log} frame {sequence}: gripper state {state} is not 0, 1, -1 or -2")]
    GripperState {
        log: String,
        sequence: u64,
        state: f64,
    },
}

/// The foxglove.CompressedImage `format` of compressed bytes.
fn format_name(format: ImageFormat) -> &'static str {
    match format {
        ImageFormat::Jpeg => "jpeg",
        ImageFormat::Png => "png",
    }
}

impl McapSinkNode {
    fn topic(&self, leaf: &str) -> String {
        format!("{}/{leaf}", self.config.topic_prefix.trim_end_matches('/'))
    }

    fn image_message(&self, image: &Image) -> Result<(String, Message), McapSinkError> {
        if self.config.image_encoding == ImageEncoding::Camera
            && let Some(camera) = &image.encoded
        {
            return Ok((
                self.topic("image"),
                Message::CompressedImage(CompressedImageMsg {
                    stamp_nanos: image.origin.stamp_nanos,
                    frame_id: image.frame_id.to_string(),
                    format: format_name(camera.format).into(),
                    data: camera.data.to_vec(),
                }),
            ));
        }
        let rgb = match image.format {
            PixelFormat::Rgb8 => image.pixels.clone(),
            // Decode converts everything to RGB8; other layouts reach here only from a source.
            _ => crate::frame::pixels::to_rgb8(image).map_err(|e| McapSinkError::Encode {
                log: image.origin.log.to_string(),
                sequence: image.origin.sequence,
                width: image.width,
                height: image.height,
                what: "rgb8",
                source: image::ImageError::IoError(std::io::Error::other(e.to_string())),
            })?,
        };
        let stamp_nanos = image.origin.stamp_nanos;
        let frame_id = image.frame_id.to_string();
        let encode_error = |what, source| McapSinkError::Encode {
            log: image.origin.log.to_string(),
            sequence: image.origin.sequence,
            width: image.width,
            height: image.height,
            what,
            source,
        };
        let (format, name) = match self.config.image_encoding {
            ImageEncoding::Raw => {
                let msg = RawImageMsg {
                    stamp_nanos,
                    frame_id,
                    width: image.width,
                    height: image.height,
                    encoding: "rgb8".into(),
                    is_bigendian: false,
                    step: image.width * 3,
                    data: rgb.to_vec(),
                };
                return Ok((self.topic("image_raw"), Message::RawImage(msg)));
            }
            ImageEncoding::Jpeg | ImageEncoding::Camera => (ImageFormat::Jpeg, "jpeg"),
            ImageEncoding::Png => (ImageFormat::Png, "png"),
        };
        let data = encode(
            &rgb,
            image.width,
            image.height,
            format,
            self.config.jpeg_quality,
            false,
        )
        .map_err(|e| encode_error(name, e))?;
        let format = name;
        Ok((
            self.topic("image"),
            Message::CompressedImage(CompressedImageMsg {
                stamp_nanos,
                frame_id,
                format: format.into(),
                data,
            }),
        ))
    }

    fn write(&mut self, frame: &Frame) -> Result<(), BoxError> {
        let stamp = frame.origin().stamp_nanos;
        let mut messages: Vec<(String, Message)> = Vec::new();
        let mut json: Vec<JsonMessage> = Vec::new();
        let pose_message = |stamp_nanos, pose: &nalgebra::Isometry3<f64>| {
            Message::Pose(PoseMsg::from_isometry(stamp_nanos, "world", pose))
        };
        match frame {
            Frame::PosedImage(p) => {
                if self.last_intrinsics != Some(p.intrinsics) {
                    let k = p.intrinsics;
                    self.last_intrinsics = Some(k);
                    messages.push((
                        self.topic("calibration"),
                        // Foxglove's CameraCalibration puts pixel centres at integers.
                        Message::Calibration(CalibrationMsg::pinhole(
                            stamp,
                            &p.image.frame_id,
                            &k.to_integer_centred(),
                        )),
                    ));
                }
                messages.push(self.image_message(&p.image)?);
                messages.push((
                    self.topic("pose"),
                    pose_message(stamp, &p.world_from_camera),
                ));
                json.extend(self.arm_messages(p)?);
            }
            Frame::Image(i) => messages.push(self.image_message(i)?),
            Frame::CompressedImage(c) => {
                let format = format_name(c.format);
                messages.push((
                    self.topic("image"),
                    Message::CompressedImage(CompressedImageMsg {
                        stamp_nanos: stamp,
                        frame_id: c.frame_id.to_string(),
                        format: format.into(),
                        data: c.data.to_vec(),
                    }),
                ));
            }
            Frame::Pose(p) => messages.push((
                self.topic("pose"),
                pose_message(stamp, &p.world_from_camera),
            )),
            Frame::Action(a) => {
                let logged = LoggedAction::new(
                    stamp,
                    a.origin.sequence,
                    &crate::transport::shm::ActionRecord::of(a),
                );
                self.writer.write_json(
                    action_json::TOPIC,
                    action_json::SCHEMA_NAME,
                    action_json::SCHEMA.as_bytes(),
                    &logged.to_json(),
                    stamp,
                )?;
            }
            other => {
                return Err(other
                    .wrong_kind("compressed-image, image, pose, calibration or action")
                    .into());
            }
        }
        let writer = &mut self.writer;
        for (topic, message) in messages {
            writer.write(&topic, &message, stamp, stamp)?;
        }
        for m in json {
            writer.write_json(&m.topic, m.schema_name, m.schema.as_bytes(), &m.data, stamp)?;
        }
        Ok(())
    }

    /// The gripper state of a posed image (with the arm's width, where it came from the arm)
    /// on `/gripper`, and the arm's extrinsics when they are new.
    fn arm_messages(
        &mut self,
        p: &crate::frame::PosedImage,
    ) -> Result<Vec<JsonMessage>, McapSinkError> {
        use crate::codecs::extrinsics::{EXTRINSICS_SCHEMA, EXTRINSICS_SCHEMA_NAME, ExtrinsicsMsg};
        use crate::codecs::gripper::{GRIPPER_SCHEMA, GRIPPER_SCHEMA_NAME, GRIPPER_TOPIC};
        let stamp = p.image.origin.stamp_nanos;
        let mut out = Vec::new();
        if let Some(arm) = &p.arm
            && self.last_extrinsics != Some(arm.ee_from_camera)
        {
            self.last_extrinsics = Some(arm.ee_from_camera);
            let msg = ExtrinsicsMsg::new(stamp, &p.image.frame_id, &arm.ee_from_camera);
            out.push(JsonMessage {
                topic: self.topic("extrinsics"),
                schema_name: EXTRINSICS_SCHEMA_NAME,
                schema: EXTRINSICS_SCHEMA,
                data: msg.encode(),
            });
        }
        if let Some(state) = p.gripper {
            let valid = [0.0, 1.0, -1.0, -2.0].contains(&state);
            if !valid {
                return Err(McapSinkError::GripperState {
                    log: p.image.origin.log.to_string(),
                    sequence: p.image.origin.sequence,
                    state,
                });
            }
            let msg = crate::codecs::gripper::GripperStateMsg {
                stamp_nanos: stamp,
                frame: Some(p.image.origin.sequence),
                state: state as i8,
                width_m: p.arm.and_then(|a| a.gripper_width_m),
            };
            out.push(JsonMessage {
                topic: GRIPPER_TOPIC.to_owned(),
                schema_name: GRIPPER_SCHEMA_NAME,
                schema: GRIPPER_SCHEMA,
                data: msg.encode(),
            });
        }
        Ok(out)
    }

    /// Writes queued frames in (time, input port, sequence) order as far as every open input
    /// allows.
    fn drain(&mut self) -> Result<(), BoxError> {
        loop {
            let waiting_on_open_input = self
                .queues
                .iter()
                .zip(&self.ended)
                .any(|(queue, ended)| queue.is_empty() && !ended);
            if waiting_on_open_input {
                return Ok(());
            }
            let next = self
                .queues
                .iter_mut()
                .enumerate()
                .filter_map(|(p, queue)| {
                    let key = queue
                        .front()
                        .map(|f| (f.origin().stamp_nanos, p, f.origin().sequence))?;
                    Some((key, queue))
                })
                .min_by_key(|(key, _)| *key)
                .and_then(|(_, queue)| queue.pop_front());
            let Some(frame) = next else { return Ok(()) };
            self.write(&frame)?;
        }
    }
}

impl Operator for McapSinkNode {
    fn process(&mut self, port: usize, frame: Frame, _out: &mut Emitter) -> Result<(), BoxError> {
        let Some(queue) = self.queues.get_mut(port) else {
            return Err(UnknownPort::of::<McapSink>(port).into());
        };
        queue.push_back(frame);
        self.drain()
    }

    fn input_ended(&mut self, port: usize, _out: &mut Emitter) -> Result<(), BoxError> {
        let Some(ended) = self.ended.get_mut(port) else {
            return Err(UnknownPort::of::<McapSink>(port).into());
        };
        *ended = true;
        self.drain()
    }

    fn flush(&mut self, _out: &mut Emitter) -> Result<(), BoxError> {
        self.ended = [true; PORTS];
        self.drain()
    }

    fn finish(self: Box<Self>, outcome: Outcome) -> Result<Vec<Written>, BoxError> {
        let writer = self.writer;
        let (summary, complete) = match outcome {
            Outcome::Complete => (writer.commit()?, true),
            Outcome::Interrupted => (writer.finish_partial()?, false),
            Outcome::Failed => {
                writer.abort()?;
                return Ok(Vec::new());
            }
        };
        Ok(vec![Written {
            path: summary.path,
            items: summary.messages,
            bytes: summary.bytes,
            complete,
        }])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_declared_input_has_a_queue() {
        assert_eq!(McapSink::INPUTS.len(), PORTS);
    }
}
