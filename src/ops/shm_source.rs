//! `shm-source`: camera frames from another process over iceoryx2 shared memory, read in place:
//! raw frames go out as images whose pixels are the shared-memory sample itself, compressed
//! frames as compressed images. A frame whose header carries the camera pose also gives a
//! pose (same stamp) for `action-guard`. A malformed frame or the publisher's death gives a
//! hold action on `holds`, counted. A pose sample (the arm's camera pose from `dmdflow
//! franka`, on its own service) gives a pose alone. Runs until the publisher falls silent for
//! `idle_secs` (or `max_frames`), or the run is stopped.

use std::sync::Arc;
use std::time::{Duration, Instant};

use schemars::JsonSchema;
use serde::Deserialize;

use crate::frame::{
    ArmReading, CompressedImage, Frame, FrameKind, FrameOrigin, HoldReason, Image, ImageFormat,
    PixelFormat, PixelMap, Pose,
};
use crate::operator::stream_end::StreamEnd;
use crate::operator::{
    BoxError, Built, NodeContext, OperatorKind, ParamProblem, PortSpec, Produced, Running, Source,
};
use crate::transport::Emitter;
use crate::transport::shm::peer_watch::PeerWatch;
use crate::transport::shm::{
    MalformedFrame, PublisherState, ShmEncoding, ShmHeader, ShmSubscriber, pose_from_wire,
};

pub struct ShmSource;

/// Parameters of `shm-source`.
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ShmSourceConfig {
    /// The iceoryx2 service the camera publishes on.
    pub service: String,
    /// End the stream when no frame has come for this long (seconds); 0 waits forever.
    #[serde(default = "default_idle")]
    pub idle_secs: f64,
    /// How long to wait for the first frame (seconds), so the engine can start before the
    /// camera; 0 waits forever.
    #[serde(default = "default_first_frame")]
    pub first_frame_secs: f64,
    /// End the stream after this many frames; 0 for no limit.
    #[serde(default)]
    pub max_frames: u64,
}

impl ShmSourceConfig {
    /// When the stream ends, by the rule every live source shares.
    pub fn stream_end(&self) -> StreamEnd {
        StreamEnd {
            idle_secs: self.idle_secs,
            first_frame_secs: self.first_frame_secs,
            max_frames: self.max_frames,
        }
    }
}

fn default_idle() -> f64 {
    2.0
}

fn default_first_frame() -> f64 {
    30.0
}

const RAW: usize = 0;
const COMPRESSED: usize = 1;
const POSES: usize = 2;
const HOLDS: usize = 3;
/// How long one wait for the publisher's wake-up lasts before the idle and peer checks run; a
/// frame ends the wait at once.
const WAIT: Duration = Duration::from_millis(10);

impl OperatorKind for ShmSource {
    type Config = ShmSourceConfig;
    const NAME: &'static str = "shm-source";
    const SUMMARY: &'static str = "Reads camera frames from another process over iceoryx2 shared memory, in place (zero-copy).";
    const INPUTS: &'static [PortSpec] = &[];
    const OUTPUTS: &'static [PortSpec] = &[
        PortSpec::output(
            "raw",
            FrameKind::Image,
            "raw frames; pixels stay in shared memory",
        ),
        PortSpec::output(
            "compressed",
            FrameKind::CompressedImage,
            "JPEG or PNG frames",
        ),
        PortSpec::output(
            "poses",
            FrameKind::Pose,
            "the camera pose at capture, where the publisher sends one",
        ),
        PortSpec::output(
            "holds",
            FrameKind::Action,
            "a hold for each malformed frame and when the publisher dies",
        ),
    ];

    fn check(config: &Self::Config, _ctx: &NodeContext) -> Vec<ParamProblem> {
        let mut problems = Vec::new();
        if config.service.is_empty() || config.service.starts_with('/') {
            problems.push(ParamProblem::new(
                "service",
                "a service name like \"camera/wrist\" (not empty, no leading /)",
            ));
        }
        problems.extend(config.stream_end().problems());
        problems
    }

    fn build(config: Self::Config, ctx: &NodeContext) -> Result<Built, BoxError> {
        let topic = Arc::from(ctx.node.as_str());
        Ok(Built::unstarted(move || {
            Ok(Running::Source(Box::new(ShmSourceNode {
                subscriber: ShmSubscriber::open(&config.service)?,
                watch: PeerWatch::new(Instant::now()),
                log: Arc::from(format!("shm:{}", config.service)),
                topic,
                config,
                peer_alive: false,
                last_sequence: 0,
                received: 0,
            })))
        }))
    }
}

/// A started `shm-source`: subscribed to its service.
struct ShmSourceNode {
    config: ShmSourceConfig,
    log: Arc<str>,
    topic: Arc<str>,
    subscriber: ShmSubscriber,
    /// The silence since the last frame (before the first, since the node subscribed), and
    /// when the publisher is next looked at.
    watch: PeerWatch,
    /// Whether a live publisher was seen (and has not died since).
    peer_alive: bool,
    last_sequence: u64,
    received: u64,
}

impl ShmSourceNode {
    /// A hold stamped now, named after the latest frame.
    fn hold(&self, reason: HoldReason) -> Frame {
        crate::operator::stream_end::hold_now(&self.log, &self.topic, self.last_sequence, reason)
    }

    fn malformed(&mut self, detail: MalformedFrame, out: &mut Emitter) -> Result<(), BoxError> {
        // Counted, not fatal: the next frame may be fine. The robot holds meanwhile.
        out.skip("malformed-frame", || detail.to_string());
        out.emit(HOLDS, self.hold(HoldReason::MalformedFrame))?;
        Ok(())
    }

    /// The camera pose a sample's header carries, with the arm's reading from the payload of
    /// a pose sample (one whose payload does not decode is refused by `frame`).
    fn pose(&self, header: &ShmHeader, payload: &[u8]) -> Option<Frame> {
        let world_from_camera = pose_from_wire(header.world_from_camera.as_ref()?)?;
        let arm = (header.encoding == ShmEncoding::Pose)
            .then(|| crate::transport::shm::decode_pose_payload(payload).ok())
            .flatten()
            .map(|p| ArmReading {
                ee_from_camera: p.ee_from_camera,
                gripper: p.gripper,
            });
        Some(Frame::Pose(Arc::new(Pose {
            origin: self.origin(header),
            world_from_camera,
            arm,
        })))
    }

    fn origin(&self, header: &ShmHeader) -> FrameOrigin {
        FrameOrigin {
            log: self.log.clone(),
            topic: self.topic.clone(),
            sequence: header.sequence,
            stamp_nanos: header.stamp_nanos,
        }
    }

    /// What a sample makes: an image or a compressed image, or nothing more than its pose (a
    /// pose sample); Err says why it is malformed.
    fn frame(
        &self,
        header: ShmHeader,
        payload: bytes::Bytes,
    ) -> Result<Option<(usize, Frame)>, MalformedFrame> {
        if header.encoding == ShmEncoding::Pose {
            if header.world_from_camera.is_none() {
                return Err(MalformedFrame::PoseSampleWithoutPose {
                    sequence: header.sequence,
                });
            }
            if let Err(error) = crate::transport::shm::decode_pose_payload(&payload) {
                return Err(MalformedFrame::PoseSamplePayload {
                    sequence: header.sequence,
                    error,
                });
            }
        }
        self.image(header, payload)
    }

    fn image(
        &self,
        header: ShmHeader,
        payload: bytes::Bytes,
    ) -> Result<Option<(usize, Frame)>, MalformedFrame> {
        if let Some(pose) = header.world_from_camera
            && pose_from_wire(&pose).is_none()
        {
            return Err(MalformedFrame::Pose {
                sequence: header.sequence,
                pose,
            });
        }
        let origin = self.origin(&header);
        let raw = |format: PixelFormat| -> Result<Option<(usize, Frame)>, MalformedFrame> {
            // Checked: a damaged header's size must be an error, not an overflow.
            crate::transport::shm::check_raw_payload(&header, format, payload.len())?;
            let image = Image {
                origin: origin.clone(),
                frame_id: Arc::from("camera"),
                width: header.width,
                height: header.height,
                format,
                pixels: payload.clone(),
                from_recorded: PixelMap::IDENTITY,
                rectified_to: None,
                encoded: None,
            };
            Ok(Some((RAW, Frame::Image(Arc::new(image)))))
        };
        match header.encoding {
            ShmEncoding::Rgb8 => raw(PixelFormat::Rgb8),
            ShmEncoding::Bgr8 => raw(PixelFormat::Bgr8),
            ShmEncoding::Rgba8 => raw(PixelFormat::Rgba8),
            ShmEncoding::Mono8 => raw(PixelFormat::Mono8),
            ShmEncoding::Action => Err(MalformedFrame::Action {
                sequence: header.sequence,
            }),
            ShmEncoding::Pose => Ok(None),
            ShmEncoding::Jpeg | ShmEncoding::Png => {
                let format = if header.encoding == ShmEncoding::Jpeg {
                    ImageFormat::Jpeg
                } else {
                    ImageFormat::Png
                };
                let frame = CompressedImage {
                    origin,
                    frame_id: Arc::from("camera"),
                    format,
                    data: payload,
                };
                Ok(Some((COMPRESSED, Frame::CompressedImage(Arc::new(frame)))))
            }
        }
    }
}

impl Source for ShmSourceNode {
    fn produce(&mut self, out: &mut Emitter) -> Result<Produced, BoxError> {
        if self.config.stream_end().all_taken(self.received) {
            return Ok(Produced::Done);
        }
        match self.subscriber.receive() {
            Ok(Some((header, payload))) => {
                self.received += 1;
                self.peer_alive = true;
                self.watch.frame(Instant::now());
                self.last_sequence = header.sequence;
                let pose = self.pose(&header, &payload);
                match self.frame(header, payload) {
                    Ok(frame) => {
                        // The pose first: the guard waits for it, never the other way round.
                        if let Some(pose) = pose {
                            out.emit(POSES, pose)?;
                        }
                        if let Some((port, frame)) = frame {
                            out.emit(port, frame)?;
                        }
                    }
                    Err(detail) => self.malformed(detail, out)?,
                }
            }
            Ok(None) => {
                let now = Instant::now();
                let idle = self.watch.silence(now);
                if self
                    .config
                    .stream_end()
                    .silent_too_long(self.received, idle)
                {
                    return Ok(Produced::Done);
                }
                if self.watch.look_due(now) {
                    match self.subscriber.publishers() {
                        PublisherState::Died if self.peer_alive => {
                            self.peer_alive = false;
                            let service = self.config.service.clone();
                            let silent = idle.as_secs_f64();
                            out.skip("peer-lost", || {
                                format!("service `{service}`: the publisher died ({silent:.3} s after its last frame)")
                            });
                            out.emit(HOLDS, self.hold(HoldReason::PeerLost))?;
                        }
                        PublisherState::Alive => self.peer_alive = true,
                        // Closed cleanly (the stream ended), or died before it sent anything.
                        PublisherState::None | PublisherState::Died => self.peer_alive = false,
                    }
                }
                self.subscriber.wait_for_frame(WAIT)?;
            }
            Err(crate::transport::shm::ShmError::Malformed { detail, .. }) => {
                self.malformed(detail, out)?
            }
            Err(e) => return Err(e.into()),
        }
        Ok(Produced::More)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn port_indices_name_the_declared_ports() {
        crate::operator::assert_port_indices(
            ShmSource::OUTPUTS,
            &[
                (RAW, "raw"),
                (COMPRESSED, "compressed"),
                (POSES, "poses"),
                (HOLDS, "holds"),
            ],
        );
    }
}
