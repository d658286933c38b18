//! A graph's edge between two of its processes as an iceoryx2 service: named from the graph's
//! fingerprint and the edge, so two graphs never share one; its attributes (graph, edge,
//! fingerprint, frame layout) checked when either side opens it, so a peer of another graph or
//! another build is refused by name; `block` as a publisher that waits for room, `drop-oldest`
//! as a queue that overwrites its oldest sample; the end of the stream as a sample of its own;
//! and each frame's description (what the 128-byte header cannot hold: origin names, frame
//! id, pixel map, the exact pose and action) behind its payload, so a frame crosses a process
//! unchanged. The payload itself is written once into the loaned sample and read in place.

use std::sync::Arc;
use std::time::Duration;

use bytes::Bytes;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};

use super::{
    DESCRIPTION_LEN_AT, END_OF_STREAM, Factory, HEADER_BYTES, MalformedFrame, SamplePayload,
    Service, ShmEncoding, ShmError, ShmHeader, ShmPublisher, ShmSubscriber, VERSION, Wake,
    new_node, open_event, port_error, pose_to_wire, wake_notifier,
};
use crate::frame::{
    Action, ArmReading, CompressedImage, Frame, FrameKind, FrameOrigin, GripperReading, Image,
    ImageFormat, Intrinsics, Limited, PixelFormat, PixelMap, Pose,
};
use crate::transport::EdgePolicy;

/// Samples a subscriber of a graph edge may hold beyond the edge's capacity: frames the
/// consumer's process still reads (being processed, fanned out to its other nodes).
const HELD_BEYOND_CAPACITY: usize = 32;
/// How long a `block` publisher retries inside one send before it looks whether its
/// subscriber is still alive (and the run still going); then the frame is written again.
const BLOCK_SLICE: Duration = Duration::from_millis(100);
/// The first slice a graph edge's publisher allocates; larger frames grow it by powers of two.
const INITIAL_SLICE_BYTES: usize = 64 * 1024;

/// One edge of a graph between two of its processes, as both of them open it.
#[derive(Debug, Clone)]
pub struct EdgeService {
    /// The graph's name, for errors.
    pub graph: String,
    /// `producer.port -> consumer.port`.
    pub edge: String,
    /// The graph's fingerprint (hex SHA-256), the same in every process of one graph.
    pub fingerprint: String,
    pub policy: EdgePolicy,
    pub capacity: usize,
}

impl EdgeService {
    /// The service name: the fingerprint's first 16 hex digits (the full one is an attribute)
    /// and the edge, so runs of two graphs, even of one file with other parameters, never meet.
    pub fn service_name(&self) -> String {
        let short = self.fingerprint.get(..16).unwrap_or(&self.fingerprint);
        format!("dmdflow/graph/{short}/{}", self.edge.replace(' ', ""))
    }

    /// What both ends must agree on, in the order a mismatch is reported.
    fn attributes(&self) -> [(&'static str, String); 4] {
        [
            ("dmdflow/frame-layout", VERSION.to_string()),
            ("dmdflow/fingerprint", self.fingerprint.clone()),
            ("dmdflow/graph", self.graph.clone()),
            ("dmdflow/edge", self.edge.clone()),
        ]
    }
}

fn attribute_key(text: &str) -> Result<AttributeKey, String> {
    AttributeKey::try_from(text).map_err(|e| format!("attribute key `{text}`: {e:?}"))
}

fn attribute_value(text: &str) -> Result<AttributeValue, String> {
    AttributeValue::try_from(text).map_err(|e| format!("attribute value `{text}`: {e:?}"))
}

use iceoryx2::service::attribute::{AttributeKey, AttributeValue};

/// Opens (or creates) the edge's service, requiring the attributes of this graph and build.
fn open_edge_service(node: &Node<Service>, edge: &EdgeService) -> Result<Factory, ShmError> {
    let name = edge.service_name();
    let service_name = ServiceName::new(&name)
        .map_err(|e| port_error(&name, "invalid service name", format!("{e:?}")))?;
    let mut verifier = AttributeVerifier::new();
    for (key, value) in edge.attributes() {
        let key = attribute_key(key).map_err(|e| port_error(&name, "attributes", e))?;
        let value = attribute_value(&value).map_err(|e| port_error(&name, "attributes", e))?;
        verifier = verifier
            .require(&key, &value)
            .map_err(|e| port_error(&name, "attributes", format!("{e:?}")))?;
    }
    let opened = node
        .service_builder(&service_name)
        .publish_subscribe::<[u8]>()
        .enable_safe_overflow(edge.policy == EdgePolicy::DropOldest)
        .subscriber_max_buffer_size(2)
        .subscriber_max_borrowed_samples(edge.capacity.max(1) + HELD_BEYOND_CAPACITY)
        // One producer and one consumer per edge: a second run of the graph is refused by
        // name instead of mixing its frames in (dead ones are reclaimed before this).
        .max_publishers(1)
        .max_subscribers(1)
        .open_or_create_with_attributes(&verifier);
    match opened {
        Ok(factory) => Ok(factory),
        Err(PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
            PublishSubscribeOpenError::IncompatibleAttributes,
        )) => Err(mismatch(node, &service_name, edge)),
        Err(e) => Err(port_error(&name, "open or create", format!("{e:?}"))),
    }
}

/// The error for a peer whose attributes differ: the first that differs, both values.
fn mismatch(node: &Node<Service>, service_name: &ServiceName, edge: &EdgeService) -> ShmError {
    let existing = node
        .service_builder(service_name)
        .publish_subscribe::<[u8]>()
        .open()
        .ok();
    let peer_value = |key: &str| -> Option<String> {
        let factory = existing.as_ref()?;
        let key = attribute_key(key).ok()?;
        factory
            .attributes()
            .key_value(&key, 0)
            .map(|value| value.to_string())
    };
    for (key, expected) in edge.attributes() {
        let peer = peer_value(key);
        if peer.as_deref() != Some(expected.as_str()) {
            return ShmError::PeerMismatch(Box::new(PeerMismatch {
                graph: edge.graph.clone(),
                edge: edge.edge.clone(),
                service: edge.service_name(),
                what: key,
                expected,
                found: peer.unwrap_or_else(|| "nothing".into()),
            }));
        }
    }
    ShmError::PeerMismatch(Box::new(PeerMismatch {
        graph: edge.graph.clone(),
        edge: edge.edge.clone(),
        service: edge.service_name(),
        what: "attributes",
        expected: "the same attributes".into(),
        found: "other ones".into(),
    }))
}

/// What differs between this process and the peer on an edge.
#[derive(Debug)]
pub struct PeerMismatch {
    pub graph: String,
    pub edge: String,
    pub service: String,
    pub what: &'static str,
    pub expected: String,
    pub found: String,
}

fn taken(edge: &EdgeService, end: &'static str) -> ShmError {
    ShmError::EdgeTaken {
        graph: edge.graph.clone(),
        edge: edge.edge.clone(),
        service: edge.service_name(),
        end,
    }
}

/// Whether a frame reached the edge's subscribers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Delivery {
    /// Sent to this many subscribers (0: none is connected; the frame is gone).
    Sent(usize),
    /// A `block` edge's subscriber had no room for a whole [`BLOCK_SLICE`]; nothing was sent.
    Full,
}

impl ShmPublisher {
    /// The producing end of a graph edge. A `block` edge's sends wait (up to a slice at a
    /// time, see [`Delivery::Full`]) while the subscriber's queue is full.
    pub fn open_edge(edge: &EdgeService) -> Result<ShmPublisher, ShmError> {
        let service = edge.service_name();
        let node = new_node(&service)?;
        let factory = open_edge_service(&node, edge)?;
        let mut builder = factory
            .publisher_builder()
            .initial_max_slice_len(HEADER_BYTES + INITIAL_SLICE_BYTES)
            .allocation_strategy(AllocationStrategy::PowerOfTwo);
        if edge.policy == EdgePolicy::Block {
            // A full queue waits on the subscriber's `room` notification (sent after each
            // sample it takes), never a retry loop; a slice without room hands control back
            // (`Delivery::Full`) to look whether the subscriber still lives.
            let room = open_event(&node, &service, "room")?
                .listener_builder()
                .create()
                .map_err(|e| port_error(&service, "create the room listener", format!("{e:?}")))?;
            builder = builder
                .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
                .set_backpressure_handler(move |info: &BackpressureInfo| {
                    match BLOCK_SLICE.checked_sub(info.elapsed_time) {
                        Some(left) if !left.is_zero() => {
                            // Woken early or not at all, the send looks again either way.
                            let _ = room.timed_wait(|_| {}, left);
                            BackpressureAction::Retry
                        }
                        _ => BackpressureAction::DiscardDataAndFail,
                    }
                });
        }
        let publisher = builder.create().map_err(|e| match e {
            iceoryx2::port::publisher::PublisherCreateError::ExceedsMaxSupportedPublishers => {
                taken(edge, "publisher")
            }
            e => port_error(&service, "create the publisher", format!("{e:?}")),
        })?;
        let wake = wake_notifier(&node, &service)?;
        Ok(ShmPublisher {
            service,
            // Graph frames have no declared largest size: the slices grow as needed.
            max_frame_bytes: usize::MAX,
            publisher,
            factory,
            wake,
            node,
        })
    }

    /// Sends one frame of a graph edge: its payload written once into the sample, its
    /// description behind it.
    pub fn publish_frame(&self, wire: &WireFrame) -> Result<Delivery, ShmError> {
        let payload = wire.payload.as_ref();
        let total = HEADER_BYTES + payload.len() + wire.description.len();
        let mut sample = self
            .publisher
            .loan_slice_uninit(total)
            .map_err(|e| port_error(&self.service, "loan a sample", format!("{e:?}")))?;
        let memory = sample.payload_mut();
        let (head, rest) = memory.split_at_mut(HEADER_BYTES);
        let (body, description) = rest.split_at_mut(payload.len());
        super::write_bytes(body, payload);
        super::write_bytes(description, &wire.description);
        let mut bytes = [0u8; HEADER_BYTES];
        let header = ShmHeader {
            sent_nanos: crate::clock::wall_clock_nanos(),
            payload_len: payload.len() as u64,
            ..wire.header
        };
        header.write(&mut bytes);
        bytes[DESCRIPTION_LEN_AT..DESCRIPTION_LEN_AT + 8]
            .copy_from_slice(&(wire.description.len() as u64).to_le_bytes());
        super::write_bytes(head, &bytes);
        // SAFETY: the three parts cover the sample's `total` bytes and each was written in
        // full just above, so every byte is initialised.
        let sample = unsafe { sample.assume_init() };
        self.send_edge(sample)
    }

    /// Tells the subscribers that the stream ended (the producer finished).
    pub fn publish_end(&self) -> Result<Delivery, ShmError> {
        let mut sample = self
            .publisher
            .loan_slice_uninit(HEADER_BYTES)
            .map_err(|e| port_error(&self.service, "loan a sample", format!("{e:?}")))?;
        let mut bytes = [0u8; HEADER_BYTES];
        let header = ShmHeader {
            stamp_nanos: 0,
            sent_nanos: crate::clock::wall_clock_nanos(),
            sequence: 0,
            width: 0,
            height: 0,
            encoding: ShmEncoding::Action,
            payload_len: 0,
            world_from_camera: None,
        };
        header.write(&mut bytes);
        bytes[52..56].copy_from_slice(&END_OF_STREAM.to_le_bytes());
        super::write_bytes(sample.payload_mut(), &bytes);
        // SAFETY: the sample is HEADER_BYTES long and was written in full just above.
        let sample = unsafe { sample.assume_init() };
        self.send_edge(sample)
    }

    fn send_edge(
        &self,
        sample: iceoryx2::sample_mut::SampleMut<Service, [u8], ()>,
    ) -> Result<Delivery, ShmError> {
        match sample.send() {
            Ok(n) => {
                if n > 0 {
                    self.notify();
                }
                Ok(Delivery::Sent(n))
            }
            Err(iceoryx2::port::SendError::UnableToDeliver) => Ok(Delivery::Full),
            Err(e) => Err(port_error(&self.service, "send", format!("{e:?}"))),
        }
    }
}

/// What a graph edge's subscriber received.
pub enum EdgeSample {
    Frame(Frame),
    /// The producer finished its stream.
    End,
}

impl ShmSubscriber {
    /// The consuming end of a graph edge.
    pub fn open_edge(edge: &EdgeService) -> Result<ShmSubscriber, ShmError> {
        let service = edge.service_name();
        let node = new_node(&service)?;
        let factory = open_edge_service(&node, edge)?;
        // drop-oldest keeps only the latest in shared memory, as its in-process edge does.
        let buffer = if edge.policy == EdgePolicy::DropOldest {
            1
        } else {
            2
        };
        let subscriber = factory
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(|e| match e {
                iceoryx2::port::subscriber::SubscriberCreateError::ExceedsMaxSupportedSubscribers => {
                    taken(edge, "subscriber")
                }
                e => port_error(&service, "create the subscriber", format!("{e:?}")),
            })?;
        let wake = Wake::open(&node, &service)?;
        let room = match edge.policy {
            EdgePolicy::Block => Some(
                open_event(&node, &service, "room")?
                    .notifier_builder()
                    .create()
                    .map_err(|e| {
                        port_error(&service, "create the room notifier", format!("{e:?}"))
                    })?,
            ),
            EdgePolicy::DropOldest => None,
        };
        Ok(ShmSubscriber {
            service,
            subscriber,
            factory,
            wake,
            room,
            node,
        })
    }

    /// The next frame of a graph edge if one is waiting, with its edge sequence (for
    /// counting what an overwriting queue dropped); its payload stays in shared memory.
    pub fn receive_frame(&self) -> Result<Option<(u64, EdgeSample)>, ShmError> {
        Ok(self
            .receive_frame_sent()?
            .map(|(sequence, _, sample)| (sequence, sample)))
    }

    /// [`ShmSubscriber::receive_frame`] with the producer's send time (wall clock, ns: after
    /// the payload was written, just before the sample went), for timing the hand-over.
    pub fn receive_frame_sent(&self) -> Result<Option<(u64, u64, EdgeSample)>, ShmError> {
        let Some(sample) = self.next_sample()? else {
            return Ok(None);
        };
        let malformed = |detail| ShmError::Malformed {
            service: self.service.clone(),
            detail,
        };
        let bytes = sample.payload();
        let header = ShmHeader::read(bytes).map_err(malformed)?;
        let flags = u32::from_le_bytes([bytes[52], bytes[53], bytes[54], bytes[55]]);
        if flags & END_OF_STREAM != 0 {
            return Ok(Some((0, header.sent_nanos, EdgeSample::End)));
        }
        let mut len_bytes = [0u8; 8];
        len_bytes.copy_from_slice(&bytes[DESCRIPTION_LEN_AT..DESCRIPTION_LEN_AT + 8]);
        let description_len = u64::from_le_bytes(len_bytes);
        let payload_len = header.payload_len as usize;
        let present = bytes.len() - HEADER_BYTES - payload_len;
        if description_len > present as u64 {
            return Err(malformed(MalformedFrame::Description(
                DescriptionError::Short {
                    declared: description_len,
                    present,
                },
            )));
        }
        let start = HEADER_BYTES + payload_len;
        let description = bytes[start..start + description_len as usize].to_vec();
        let payload = Bytes::from_owner(SamplePayload::new(sample, payload_len));
        let (edge_sequence, frame) =
            decode_frame(&header, payload, &description).map_err(malformed)?;
        Ok(Some((
            edge_sequence,
            header.sent_nanos,
            EdgeSample::Frame(frame),
        )))
    }
}

/// A frame as a graph edge sends it: the header, the payload (pixels, bytes; an action's
/// record), and the description of everything else.
pub struct WireFrame {
    pub header: ShmHeader,
    pub payload: Bytes,
    pub description: Vec<u8>,
}

/// Why a frame's description does not read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DescriptionError {
    #[error("a frame description of {declared} bytes declared, {present} present")]
    Short { declared: u64, present: usize },
    #[error("the frame description ends inside its {what}")]
    Truncated { what: &'static str },
    #[error("the frame description's {what} has the unknown code {code}")]
    Code { what: &'static str, code: u32 },
    #[error("the frame description names kind {found}, but the header's encoding is {encoding:?}")]
    Kind {
        found: &'static str,
        encoding: ShmEncoding,
    },
    #[error("the frame description's {what} is not valid UTF-8")]
    Text { what: &'static str },
}

/// A frame of a kind a graph edge cannot carry (the validator refuses such edges; this is
/// for a caller that did not ask it).
#[derive(Debug, Clone, thiserror::Error)]
#[error("{0} frames have no shared-memory form")]
pub struct NoWireForm(pub FrameKind);

const KIND_IMAGE: u8 = 1;
const KIND_COMPRESSED: u8 = 2;
const KIND_POSE: u8 = 3;
const KIND_ACTION: u8 = 4;

/// The wire form of `frame`, numbered `edge_sequence` on its edge.
pub fn encode_frame(frame: &Frame, edge_sequence: u64) -> Result<WireFrame, NoWireForm> {
    let origin = frame.origin();
    let mut header = ShmHeader {
        stamp_nanos: origin.stamp_nanos,
        sent_nanos: 0,
        sequence: origin.sequence,
        width: 0,
        height: 0,
        encoding: ShmEncoding::Action,
        payload_len: 0,
        world_from_camera: None,
    };
    // What only this kind has, written after the part every kind shares.
    let mut own = Writer(Vec::with_capacity(96));
    let (kind, payload) = match frame {
        Frame::Image(image) => {
            header.width = image.width;
            header.height = image.height;
            header.encoding = match image.format {
                PixelFormat::Rgb8 => ShmEncoding::Rgb8,
                PixelFormat::Bgr8 => ShmEncoding::Bgr8,
                PixelFormat::Rgba8 => ShmEncoding::Rgba8,
                PixelFormat::Mono8 => ShmEncoding::Mono8,
            };
            own.text(&image.frame_id);
            let m = image.from_recorded;
            own.f64s(&[m.offset_x, m.offset_y, m.scale_x, m.scale_y]);
            match &image.rectified_to {
                Some(k) => {
                    own.u8(1);
                    own.f64s(&[k.fx, k.fy, k.cx, k.cy]);
                    own.u64(u64::from(k.width));
                    own.u64(u64::from(k.height));
                }
                None => own.u8(0),
            }
            (KIND_IMAGE, image.pixels.clone())
        }
        Frame::CompressedImage(c) => {
            header.encoding = match c.format {
                ImageFormat::Jpeg => ShmEncoding::Jpeg,
                ImageFormat::Png => ShmEncoding::Png,
            };
            own.text(&c.frame_id);
            (KIND_COMPRESSED, c.data.clone())
        }
        Frame::Pose(p) => {
            header.encoding = ShmEncoding::Pose;
            header.world_from_camera = Some(pose_to_wire(&p.world_from_camera));
            own.f64s(&pose_to_wire(&p.world_from_camera));
            match &p.arm {
                Some(arm) => {
                    own.u8(1);
                    own.f64s(&pose_to_wire(&arm.ee_from_camera));
                    match arm.gripper {
                        Some(g) => {
                            own.u8(1);
                            own.f64s(&[g.width_m]);
                            own.u8(g.state as u8);
                        }
                        None => own.u8(0),
                    }
                }
                None => own.u8(0),
            }
            (KIND_POSE, Bytes::new())
        }
        Frame::Action(a) => {
            header.encoding = ShmEncoding::Action;
            own.f64s(&a.translation);
            own.option3(a.rotation.as_ref());
            own.option1(a.gripper);
            own.option3(a.target.as_ref());
            own.u64(u64::from(crate::codecs::action_record::hold_code(a.hold)));
            own.u8(u8::from(a.limited.step_clipped) | (u8::from(a.limited.workspace_clipped) << 1));
            // The record a hand-made reader of the service understands.
            let mut record = [0u8; super::ACTION_BYTES];
            super::encode_action(&super::ActionRecord::of(a), &mut record);
            (KIND_ACTION, Bytes::copy_from_slice(&record))
        }
        other => return Err(NoWireForm(other.kind())),
    };
    let mut description = Writer(Vec::with_capacity(own.0.len() + 64));
    description.u8(kind);
    description.u64(edge_sequence);
    description.text(&origin.log);
    description.text(&origin.topic);
    description.0.extend_from_slice(&own.0);
    Ok(WireFrame {
        header,
        payload,
        description: description.0,
    })
}

/// The frame a graph edge's sample carries (its payload in place), and its edge sequence.
fn decode_frame(
    header: &ShmHeader,
    payload: Bytes,
    description: &[u8],
) -> Result<(u64, Frame), MalformedFrame> {
    let wrap = MalformedFrame::Description;
    let mut r = Reader(description);
    let kind = r.u8("kind").map_err(wrap)?;
    let edge_sequence = r.u64("edge sequence").map_err(wrap)?;
    let origin = FrameOrigin {
        log: Arc::from(r.text("log")?),
        topic: Arc::from(r.text("topic")?),
        sequence: header.sequence,
        stamp_nanos: header.stamp_nanos,
    };
    let wrong_kind = |found| {
        MalformedFrame::Description(DescriptionError::Kind {
            found,
            encoding: header.encoding,
        })
    };
    let frame = match kind {
        KIND_IMAGE => decode_image(header, payload, origin, &mut r)?,
        KIND_COMPRESSED => {
            let format = match header.encoding {
                ShmEncoding::Jpeg => ImageFormat::Jpeg,
                ShmEncoding::Png => ImageFormat::Png,
                _ => return Err(wrong_kind("compressed-image")),
            };
            Frame::CompressedImage(Arc::new(CompressedImage {
                origin,
                frame_id: Arc::from(r.text("frame id")?),
                format,
                data: payload,
            }))
        }
        KIND_POSE => {
            if header.encoding != ShmEncoding::Pose {
                return Err(wrong_kind("pose"));
            }
            let world_from_camera = exact_pose(r.f64s("pose").map_err(wrap)?);
            let arm = match r.u8("arm").map_err(wrap)? {
                0 => None,
                _ => {
                    let ee_from_camera = exact_pose(r.f64s("extrinsics").map_err(wrap)?);
                    let gripper = match r.u8("gripper").map_err(wrap)? {
                        0 => None,
                        _ => {
                            let [width_m] = r.f64s("gripper").map_err(wrap)?;
                            let state = r.u8("gripper").map_err(wrap)? as i8;
                            Some(GripperReading { width_m, state })
                        }
                    };
                    Some(ArmReading {
                        ee_from_camera,
                        gripper,
                    })
                }
            };
            Frame::Pose(Arc::new(Pose {
                origin,
                world_from_camera,
                arm,
            }))
        }
        KIND_ACTION => {
            if header.encoding != ShmEncoding::Action {
                return Err(wrong_kind("action"));
            }
            let translation = r.f64s("action").map_err(wrap)?;
            let rotation = r.option3("action rotation").map_err(wrap)?;
            let gripper = r.option1("action gripper").map_err(wrap)?;
            let target = r.option3("action target").map_err(wrap)?;
            let code = r.u64("hold").map_err(wrap)? as u32;
            let hold = crate::codecs::action_record::hold_reason(code);
            if code != 0 && hold.is_none() {
                return Err(wrap(DescriptionError::Code { what: "hold", code }));
            }
            let limited = r.u8("limits").map_err(wrap)?;
            Frame::Action(Arc::new(Action {
                origin,
                translation,
                rotation,
                gripper,
                hold,
                target,
                limited: Limited {
                    step_clipped: limited & 1 != 0,
                    workspace_clipped: limited & 2 != 0,
                },
            }))
        }
        code => {
            return Err(wrap(DescriptionError::Code {
                what: "kind",
                code: u32::from(code),
            }));
        }
    };
    Ok((edge_sequence, frame))
}

/// An image from its header, its pixels in place, and the rest of its description.
fn decode_image(
    header: &ShmHeader,
    payload: Bytes,
    origin: FrameOrigin,
    r: &mut Reader<'_>,
) -> Result<Frame, MalformedFrame> {
    let wrap = MalformedFrame::Description;
    let format = match header.encoding {
        ShmEncoding::Rgb8 => PixelFormat::Rgb8,
        ShmEncoding::Bgr8 => PixelFormat::Bgr8,
        ShmEncoding::Rgba8 => PixelFormat::Rgba8,
        ShmEncoding::Mono8 => PixelFormat::Mono8,
        _ => {
            return Err(wrap(DescriptionError::Kind {
                found: "image",
                encoding: header.encoding,
            }));
        }
    };
    super::check_raw_payload(header, format, payload.len())?;
    let frame_id = Arc::from(r.text("frame id")?);
    let [offset_x, offset_y, scale_x, scale_y] = r.f64s("pixel map").map_err(wrap)?;
    let rectified_to = match r.u8("rectification").map_err(wrap)? {
        0 => None,
        _ => {
            let [fx, fy, cx, cy] = r.f64s("rectification").map_err(wrap)?;
            Some(Intrinsics {
                fx,
                fy,
                cx,
                cy,
                width: r.u64("rectification").map_err(wrap)? as u32,
                height: r.u64("rectification").map_err(wrap)? as u32,
            })
        }
    };
    Ok(Frame::Image(Arc::new(Image {
        origin,
        frame_id,
        width: header.width,
        height: header.height,
        format,
        pixels: payload,
        from_recorded: PixelMap {
            offset_x,
            offset_y,
            scale_x,
            scale_y,
        },
        rectified_to,
        encoded: None,
    })))
}

/// The pose of exactly these numbers: the quaternion is taken as the sender's unit one, not
/// normalised again, so a pose crosses a process bit for bit.
fn exact_pose(wire: [f64; 7]) -> nalgebra::Isometry3<f64> {
    let [x, y, z, qx, qy, qz, qw] = wire;
    nalgebra::Isometry3::from_parts(
        nalgebra::Translation3::new(x, y, z),
        nalgebra::UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(qw, qx, qy, qz)),
    )
}

/// Little-endian writer of a frame description.
struct Writer(Vec<u8>);

impl Writer {
    fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f64s(&mut self, values: &[f64]) {
        for v in values {
            self.0.extend_from_slice(&v.to_bits().to_le_bytes());
        }
    }
    fn text(&mut self, text: &str) {
        self.u64(text.len() as u64);
        self.0.extend_from_slice(text.as_bytes());
    }
    fn option3(&mut self, v: Option<&[f64; 3]>) {
        match v {
            Some(v) => {
                self.u8(1);
                self.f64s(v);
            }
            None => self.u8(0),
        }
    }
    fn option1(&mut self, v: Option<f64>) {
        match v {
            Some(v) => {
                self.u8(1);
                self.f64s(&[v]);
            }
            None => self.u8(0),
        }
    }
}

/// The reading side of [`Writer`]; every read names what it reads, for the error.
struct Reader<'a>(&'a [u8]);

impl Reader<'_> {
    fn take(&mut self, n: usize, what: &'static str) -> Result<&[u8], DescriptionError> {
        if self.0.len() < n {
            return Err(DescriptionError::Truncated { what });
        }
        let (head, rest) = self.0.split_at(n);
        self.0 = rest;
        Ok(head)
    }
    fn u8(&mut self, what: &'static str) -> Result<u8, DescriptionError> {
        Ok(self.take(1, what)?[0])
    }
    fn u64(&mut self, what: &'static str) -> Result<u64, DescriptionError> {
        let mut b = [0u8; 8];
        b.copy_from_slice(self.take(8, what)?);
        Ok(u64::from_le_bytes(b))
    }
    fn f64s<const N: usize>(&mut self, what: &'static str) -> Result<[f64; N], DescriptionError> {
        let mut out = [0f64; N];
        for v in &mut out {
            *v = f64::from_bits(self.u64(what)?);
        }
        Ok(out)
    }
    fn text(&mut self, what: &'static str) -> Result<&str, MalformedFrame> {
        let len = self.u64(what).map_err(MalformedFrame::Description)?;
        let len = usize::try_from(len)
            .map_err(|_| MalformedFrame::Description(DescriptionError::Truncated { what }))?;
        let bytes = self.take(len, what).map_err(MalformedFrame::Description)?;
        std::str::from_utf8(bytes)
            .map_err(|_| MalformedFrame::Description(DescriptionError::Text { what }))
    }
    fn option3(&mut self, what: &'static str) -> Result<Option<[f64; 3]>, DescriptionError> {
        match self.u8(what)? {
            0 => Ok(None),
            _ => self.f64s(what).map(Some),
        }
    }
    fn option1(&mut self, what: &'static str) -> Result<Option<f64>, DescriptionError> {
        match self.u8(what)? {
            0 => Ok(None),
            _ => Ok(Some(self.f64s::<1>(what)?[0])),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn origin() -> FrameOrigin {
        FrameOrigin {
            log: Arc::from("test-pattern:camera"),
            topic: Arc::from("image"),
            sequence: 7,
            stamp_nanos: 123_456,
        }
    }

    fn edge(name: &str, policy: EdgePolicy) -> EdgeService {
        EdgeService {
            graph: "g".into(),
            edge: format!("camera.image -> {name}.frames"),
            fingerprint: format!("{:0>64}", std::process::id()),
            policy,
            capacity: 4,
        }
    }

    #[test]
    fn every_crossing_kind_arrives_as_it_left_with_its_pixels_in_the_sample() {
        let edge = edge("zero-copy", EdgePolicy::Block);
        let subscriber = ShmSubscriber::open_edge(&edge).unwrap();
        let publisher = ShmPublisher::open_edge(&edge).unwrap();
        let pixels: Vec<u8> = (0..64 * 48 * 3).map(|i| (i % 251) as u8).collect();
        let image = Frame::Image(Arc::new(Image {
            origin: origin(),
            frame_id: Arc::from("wrist"),
            width: 64,
            height: 48,
            format: PixelFormat::Rgb8,
            pixels: Bytes::from(pixels.clone()),
            from_recorded: PixelMap {
                offset_x: 1.5,
                offset_y: 2.0,
                scale_x: 0.3,
                scale_y: 0.1 + 0.2,
            },
            rectified_to: Some(Intrinsics::default_320x240()),
            encoded: None,
        }));
        let turn = nalgebra::UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3);
        let pose = Frame::Pose(Arc::new(Pose {
            origin: origin(),
            world_from_camera: nalgebra::Isometry3::from_parts(
                nalgebra::Translation3::new(0.1, 0.2, 0.3),
                turn,
            ),
            arm: Some(ArmReading {
                ee_from_camera: nalgebra::Isometry3::translation(0.0, 0.05, 0.1),
                gripper: Some(GripperReading {
                    width_m: 0.04,
                    state: -2,
                }),
            }),
        }));
        let mut action = Action::hold(origin(), crate::frame::HoldReason::PeerLost);
        action.translation = [0.01, -0.02, 0.03];
        action.target = Some([1.0, 2.0, 3.0]);
        action.limited.workspace_clipped = true;
        let action = Frame::Action(Arc::new(action));
        let frames = [image, pose, action];
        for (i, frame) in frames.iter().enumerate() {
            let wire = encode_frame(frame, i as u64).unwrap();
            assert_eq!(publisher.publish_frame(&wire).unwrap(), Delivery::Sent(1));
            let (sequence, EdgeSample::Frame(got)) = subscriber.receive_frame().unwrap().unwrap()
            else {
                panic!("a frame");
            };
            assert_eq!(sequence, i as u64);
            assert_eq!(format!("{got:?}"), format!("{frame:?}"), "frame {i}");
        }
        // The image's pixels were read in place: the consumer's bytes lie in a sample it holds.
        let wire = encode_frame(&frames[0], 3).unwrap();
        publisher.publish_frame(&wire).unwrap();
        let (_, EdgeSample::Frame(Frame::Image(got))) =
            subscriber.receive_frame().unwrap().unwrap()
        else {
            panic!("an image");
        };
        assert!(super::super::is_received_sample(got.pixels.as_ptr()));
        assert_eq!(&got.pixels[..], &pixels[..]);
        assert_eq!(publisher.publish_end().unwrap(), Delivery::Sent(1));
        assert!(matches!(
            subscriber.receive_frame().unwrap(),
            Some((_, EdgeSample::End))
        ));
    }

    #[test]
    fn a_second_run_of_the_graph_is_refused_by_name() {
        let edge = edge("twice", EdgePolicy::Block);
        let _first = ShmPublisher::open_edge(&edge).unwrap();
        let Err(error) = ShmPublisher::open_edge(&edge) else {
            panic!("a second producer on one edge must be refused");
        };
        assert!(
            matches!(
                &error,
                ShmError::EdgeTaken {
                    end: "publisher",
                    ..
                }
            ),
            "{error}"
        );
        assert!(
            error.to_string().contains("camera.image -> twice.frames"),
            "{error}"
        );
    }

    #[test]
    fn a_peer_of_another_graph_is_refused_by_name() {
        let ours = edge("layout", EdgePolicy::DropOldest);
        let _subscriber = ShmSubscriber::open_edge(&ours).unwrap();
        // The same service name, opened by a peer whose full fingerprint differs (a build
        // whose graph description matches in its first 16 digits only).
        let theirs = EdgeService {
            fingerprint: format!("{}ffff", &ours.fingerprint[..60]),
            ..ours.clone()
        };
        assert_eq!(theirs.service_name(), ours.service_name());
        let Err(error) = ShmPublisher::open_edge(&theirs) else {
            panic!("a peer of another graph must be refused");
        };
        let text = error.to_string();
        assert!(
            text.contains("graph `g`")
                && text.contains("camera.image -> layout.frames")
                && text.contains("dmdflow/fingerprint")
                && text.contains(&theirs.fingerprint)
                && text.contains(&ours.fingerprint),
            "{text}"
        );
    }
}
