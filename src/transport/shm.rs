//! Frames between processes over iceoryx2 shared memory. A publisher writes a frame once into
//! a loaned shared-memory sample: a 128-byte header (timestamps, sequence, size, encoding,
//! camera pose), then the pixels or compressed bytes. A subscriber hands the received sample on as `Bytes`
//! that point into the shared memory itself, so the engine reads the pixels in place.
//!
//! A process that dies leaves its ports behind in shared memory; every process that opens a
//! port here first reclaims what dead processes left ([`reclaim_stale`]), so restarting after a
//! crash needs no manual clean-up, and a subscriber can tell that its publisher died
//! ([`ShmSubscriber::publisher_alive`]). Wire layouts: schemas/live.md.

pub mod edge;
pub mod peer_watch;

use std::time::Duration;

use bytes::Bytes;
use iceoryx2::prelude::*;

pub use crate::codecs::action_record::{
    ACTION_BYTES, ActionRecord, ActionRecordError, decode_action, encode_action, hold_code,
    hold_name, hold_reason,
};

/// Thread-safe ports: samples travel between the engine's threads inside frames.
type Service = ipc_threadsafe::Service;

/// Bytes before the payload in every sample.
pub const HEADER_BYTES: usize = 128;
const MAGIC: &[u8; 4] = b"DMDF";
const VERSION: u32 = 2;
/// Header flag: the camera pose at capture follows.
const HAS_POSE: u32 = 1;
/// Header flag: the stream on this service ended (a graph edge's producer finished); the
/// sample has no payload. Peers that do not know the flag never see it: only graph edges send it.
const END_OF_STREAM: u32 = 2;
/// Where a graph edge's sample says how many bytes of frame description follow its payload
/// (u64; 0 in every other sample, whose writers zero the whole header).
const DESCRIPTION_LEN_AT: usize = 120;

/// Samples a subscriber may hold at once (frames in flight in the engine).
const MAX_BORROWED: usize = 8;

/// How the payload is encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ShmEncoding {
    Rgb8,
    Bgr8,
    Rgba8,
    Mono8,
    Jpeg,
    Png,
    /// An action record (`ACTION_BYTES`), see [`encode_action`].
    Action,
    /// A pose alone (the header's `world_from_camera`), with the robot's own time, the
    /// gripper and the extrinsics in the payload ([`POSE_PAYLOAD_BYTES`], see
    /// [`encode_pose_payload`]): the arm's camera pose from `dmdflow franka`.
    Pose,
}

/// The payload of a pose sample (little-endian): the robot's time of the state in
/// nanoseconds since the bridge's first state (u64); the gripper's opening width in metres
/// and its state (0 open, 1 closed, -1 closing, -2 opening) as two f64, NaN where the arm has
/// no gripper read; and the extrinsics `ee_from_camera` the camera pose was made with
/// (x, y, z, qx, qy, qz, qw as f64), so a recording keeps its calibration.
pub const POSE_PAYLOAD_BYTES: usize = 8 + 2 * 8 + 7 * 8;

/// What a pose sample carries besides the camera pose in its header.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PosePayload {
    pub robot_nanos: u64,
    pub gripper: Option<crate::frame::GripperReading>,
    pub ee_from_camera: nalgebra::Isometry3<f64>,
}

/// The payload of a pose sample.
pub fn encode_pose_payload(payload: &PosePayload) -> [u8; POSE_PAYLOAD_BYTES] {
    let mut out = [0u8; POSE_PAYLOAD_BYTES];
    out[..8].copy_from_slice(&payload.robot_nanos.to_le_bytes());
    let (width, state) = payload
        .gripper
        .map_or((f64::NAN, f64::NAN), |g| (g.width_m, f64::from(g.state)));
    let numbers = [width, state]
        .into_iter()
        .chain(pose_to_wire(&payload.ee_from_camera));
    for (chunk, value) in out[8..].chunks_exact_mut(8).zip(numbers) {
        chunk.copy_from_slice(&value.to_le_bytes());
    }
    out
}

/// Why a pose sample's payload is not one.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PosePayloadError {
    #[error("the payload is {0} bytes, expected {POSE_PAYLOAD_BYTES}")]
    Length(usize),
    #[error(
        "the gripper reading (width {width} m, state {state}) is not a width >= 0 and a state of 0, 1, -1 or -2"
    )]
    Gripper { width: f64, state: f64 },
    #[error("the extrinsics ee_from_camera {0:?} are not a finite rigid pose")]
    Extrinsics([f64; 7]),
}

/// What a pose sample's payload says.
pub fn decode_pose_payload(payload: &[u8]) -> Result<PosePayload, PosePayloadError> {
    if payload.len() != POSE_PAYLOAD_BYTES {
        return Err(PosePayloadError::Length(payload.len()));
    }
    let mut numbers = [0f64; 9];
    for (value, chunk) in numbers.iter_mut().zip(payload[8..].chunks_exact(8)) {
        *value = f64::from_le_bytes(chunk.try_into().expect("8-byte chunks"));
    }
    let robot_nanos = u64::from_le_bytes(payload[..8].try_into().expect("8 bytes"));
    let [width, state, wire @ ..] = numbers;
    let gripper = if width.is_nan() && state.is_nan() {
        None
    } else if width >= 0.0 && width.is_finite() && [0.0, 1.0, -1.0, -2.0].contains(&state) {
        Some(crate::frame::GripperReading {
            width_m: width,
            state: state as i8,
        })
    } else {
        return Err(PosePayloadError::Gripper { width, state });
    };
    let ee_from_camera = pose_from_wire(&wire).ok_or(PosePayloadError::Extrinsics(wire))?;
    Ok(PosePayload {
        robot_nanos,
        gripper,
        ee_from_camera,
    })
}

impl ShmEncoding {
    fn code(self) -> u32 {
        match self {
            ShmEncoding::Rgb8 => 0,
            ShmEncoding::Bgr8 => 1,
            ShmEncoding::Rgba8 => 2,
            ShmEncoding::Mono8 => 3,
            ShmEncoding::Jpeg => 16,
            ShmEncoding::Png => 17,
            ShmEncoding::Action => 32,
            ShmEncoding::Pose => 48,
        }
    }

    fn from_code(code: u32) -> Option<ShmEncoding> {
        Some(match code {
            0 => ShmEncoding::Rgb8,
            1 => ShmEncoding::Bgr8,
            2 => ShmEncoding::Rgba8,
            3 => ShmEncoding::Mono8,
            16 => ShmEncoding::Jpeg,
            17 => ShmEncoding::Png,
            32 => ShmEncoding::Action,
            48 => ShmEncoding::Pose,
            _ => return None,
        })
    }
}

/// A pose as it travels in a header: translation (m), then the unit quaternion (x, y, z, w).
pub fn pose_to_wire(pose: &nalgebra::Isometry3<f64>) -> [f64; 7] {
    let t = pose.translation.vector;
    let q = pose.rotation.coords;
    [t.x, t.y, t.z, q.x, q.y, q.z, q.w]
}

/// The pose a header carries; None where the numbers are not a finite pose or the quaternion
/// is not (close to) unit length. Read exactly as a pose message in a log is, so a frame gives
/// the same pose live and replayed.
pub fn pose_from_wire(wire: &[f64; 7]) -> Option<nalgebra::Isometry3<f64>> {
    let norm = (wire[3..].iter().map(|v| v * v).sum::<f64>()).sqrt();
    if (norm - 1.0).abs() > 1e-6 {
        return None;
    }
    crate::geometry::isometry_from_xyz_quat_xyzw(
        [wire[0], wire[1], wire[2]],
        [wire[3], wire[4], wire[5], wire[6]],
    )
}

/// The facts in front of every frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShmHeader {
    /// Capture time, nanoseconds since the Unix epoch.
    pub stamp_nanos: u64,
    /// When the publisher sent it, nanoseconds since the Unix epoch (for latency); set by
    /// [`ShmPublisher::publish`] just before sending.
    pub sent_nanos: u64,
    pub sequence: u64,
    pub width: u32,
    pub height: u32,
    pub encoding: ShmEncoding,
    pub payload_len: u64,
    /// The camera pose when the frame was captured, `world_from_camera` as translation (m)
    /// then unit quaternion (x, y, z, w), where the publisher knows it (a robot does).
    pub world_from_camera: Option<[f64; 7]>,
}

#[derive(Debug, thiserror::Error)]
pub enum ShmError {
    #[error("shared-memory service `{service}`: {action}: {detail}")]
    Port {
        service: String,
        action: &'static str,
        detail: String,
    },
    #[error(
        "service `{service}`: frame of {len} bytes exceeds the declared largest frame of {max} bytes"
    )]
    TooLarge {
        service: String,
        len: usize,
        max: usize,
    },
    #[error(
        "graph `{}`, edge {} (service `{}`): the peer process has {} `{}`, this process expects `{}`; run every process of a graph from the same graph file and the same dmdflow build",
        .0.graph, .0.edge, .0.service, .0.what, .0.found, .0.expected
    )]
    PeerMismatch(Box<edge::PeerMismatch>),
    #[error(
        "graph `{graph}`, edge {edge} (service `{service}`): a live process of another run of this graph already holds its {end}; one run of a graph at a time per machine (stop the other `dmdflow up` or `dmdflow run --process`)"
    )]
    EdgeTaken {
        graph: String,
        edge: String,
        service: String,
        end: &'static str,
    },
    #[error("service `{service}`: malformed frame: {detail}")]
    Malformed {
        service: String,
        detail: MalformedFrame,
    },
}

/// What is wrong with a frame on the wire: its header, or its payload for the header.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MalformedFrame {
    #[error("{found} bytes, shorter than the {HEADER_BYTES}-byte header")]
    Short { found: usize },
    #[error("no DMDF magic: not a dmdflow frame")]
    NoMagic,
    #[error("header version {found}, expected {VERSION}")]
    Version { found: u32 },
    #[error("unknown encoding code {code}")]
    Encoding { code: u32 },
    #[error("payload of {declared} bytes declared, {present} present")]
    Payload { declared: u64, present: usize },
    #[error(
        "frame {sequence}: a {width}x{height} image of {bytes_per_pixel} bytes per pixel has no valid size"
    )]
    Size {
        sequence: u64,
        width: u32,
        height: u32,
        bytes_per_pixel: usize,
    },
    #[error("frame {sequence}: {width}x{height} {format:?} needs {expected} bytes, found {found}")]
    RawLength {
        sequence: u64,
        width: u32,
        height: u32,
        format: crate::frame::PixelFormat,
        expected: usize,
        found: usize,
    },
    #[error("frame {sequence}: the header's camera pose {pose:?} is not a finite rigid pose")]
    Pose { sequence: u64, pose: [f64; 7] },
    #[error("frame {sequence}: an action record on a camera service")]
    Action { sequence: u64 },
    #[error("frame {sequence}: a pose sample without a pose")]
    PoseSampleWithoutPose { sequence: u64 },
    #[error("{0}")]
    Description(edge::DescriptionError),
    #[error("frame {sequence}: a pose sample's payload: {error}")]
    PoseSamplePayload {
        sequence: u64,
        error: PosePayloadError,
    },
}

impl ShmHeader {
    /// Writes the header into the first [`HEADER_BYTES`] of `out`, which must be that long.
    pub fn write(&self, out: &mut [u8]) {
        out[..HEADER_BYTES].fill(0);
        out[0..4].copy_from_slice(MAGIC);
        out[4..8].copy_from_slice(&VERSION.to_le_bytes());
        out[8..16].copy_from_slice(&self.stamp_nanos.to_le_bytes());
        out[16..24].copy_from_slice(&self.sent_nanos.to_le_bytes());
        out[24..32].copy_from_slice(&self.sequence.to_le_bytes());
        out[32..36].copy_from_slice(&self.width.to_le_bytes());
        out[36..40].copy_from_slice(&self.height.to_le_bytes());
        out[40..44].copy_from_slice(&self.encoding.code().to_le_bytes());
        out[44..52].copy_from_slice(&self.payload_len.to_le_bytes());
        if let Some(pose) = &self.world_from_camera {
            out[52..56].copy_from_slice(&HAS_POSE.to_le_bytes());
            for (i, v) in pose.iter().enumerate() {
                out[56 + i * 8..64 + i * 8].copy_from_slice(&v.to_le_bytes());
            }
        }
    }

    /// Reads a header, checking it against the sample's size; Err says what is wrong.
    pub fn read(bytes: &[u8]) -> Result<ShmHeader, MalformedFrame> {
        if bytes.len() < HEADER_BYTES {
            return Err(MalformedFrame::Short { found: bytes.len() });
        }
        if &bytes[0..4] != MAGIC {
            return Err(MalformedFrame::NoMagic);
        }
        let u32_at =
            |i: usize| u32::from_le_bytes([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]]);
        let u64_at = |i: usize| {
            let mut b = [0u8; 8];
            b.copy_from_slice(&bytes[i..i + 8]);
            u64::from_le_bytes(b)
        };
        if u32_at(4) != VERSION {
            return Err(MalformedFrame::Version { found: u32_at(4) });
        }
        let encoding = ShmEncoding::from_code(u32_at(40))
            .ok_or(MalformedFrame::Encoding { code: u32_at(40) })?;
        let world_from_camera = (u32_at(52) & HAS_POSE != 0)
            .then(|| std::array::from_fn(|i| f64::from_bits(u64_at(56 + i * 8))));
        let header = ShmHeader {
            stamp_nanos: u64_at(8),
            sent_nanos: u64_at(16),
            sequence: u64_at(24),
            width: u32_at(32),
            height: u32_at(36),
            encoding,
            payload_len: u64_at(44),
            world_from_camera,
        };
        if header.payload_len > (bytes.len() - HEADER_BYTES) as u64 {
            return Err(MalformedFrame::Payload {
                declared: header.payload_len,
                present: bytes.len() - HEADER_BYTES,
            });
        }
        Ok(header)
    }
}

/// The payload bytes a raw image of the header's size needs at `bytes_per_pixel`; Err when
/// the header's size is zero or cannot be a real image (the product overflows).
pub fn raw_payload_len(
    header: &ShmHeader,
    bytes_per_pixel: usize,
) -> Result<usize, MalformedFrame> {
    (header.width as usize)
        .checked_mul(header.height as usize)
        .and_then(|n| n.checked_mul(bytes_per_pixel))
        .filter(|n| *n > 0)
        .ok_or(MalformedFrame::Size {
            sequence: header.sequence,
            width: header.width,
            height: header.height,
            bytes_per_pixel,
        })
}

/// Checks that a raw image's payload is as long as the header's size needs in `format`: Err
/// when the size is zero or cannot be a real image (the product overflows), or when the
/// payload is another length. The one check of both the hand-made and the graph's edges.
pub fn check_raw_payload(
    header: &ShmHeader,
    format: crate::frame::PixelFormat,
    found: usize,
) -> Result<(), MalformedFrame> {
    let expected = raw_payload_len(header, format.bytes_per_pixel())?;
    if found != expected {
        return Err(MalformedFrame::RawLength {
            sequence: header.sequence,
            width: header.width,
            height: header.height,
            format,
            expected,
            found,
        });
    }
    Ok(())
}

fn port_error(service: &str, action: &'static str, e: impl std::fmt::Display) -> ShmError {
    ShmError::Port {
        service: service.to_owned(),
        action,
        detail: e.to_string(),
    }
}

type Factory = iceoryx2::service::port_factory::publish_subscribe::PortFactory<Service, [u8], ()>;

fn open_service(node: &Node<Service>, name: &str) -> Result<Factory, ShmError> {
    let service_name = ServiceName::new(name)
        .map_err(|e| port_error(name, "invalid service name", format!("{e:?}")))?;
    node.service_builder(&service_name)
        .publish_subscribe::<[u8]>()
        // Live control keeps the latest frame: a full queue overwrites its oldest entry.
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(2)
        .subscriber_max_borrowed_samples(MAX_BORROWED)
        .open_or_create()
        .map_err(|e| port_error(name, "open or create", format!("{e:?}")))
}

fn new_node(name: &str) -> Result<Node<Service>, ShmError> {
    // iceoryx2 warns on stderr that it runs on its built-in defaults; that is intended here.
    static QUIET: std::sync::Once = std::sync::Once::new();
    QUIET.call_once(|| set_log_level(LogLevel::Error));
    let node = NodeBuilder::new()
        .create::<Service>()
        .map_err(|e| port_error(name, "create the node", format!("{e:?}")))?;
    reclaim_stale(&node);
    Ok(node)
}

/// A service's event beside its samples, named `<service>/<what>`: `wake` (the publisher
/// notifies after each sample, so a subscriber waits in the kernel instead of polling) and a
/// `block` edge's `room` (its subscriber notifies after taking a sample, so a publisher with
/// a full queue waits for room instead of retrying).
type EventFactory = iceoryx2::service::port_factory::event::PortFactory<Service>;

fn open_event(node: &Node<Service>, service: &str, what: &str) -> Result<EventFactory, ShmError> {
    let name = format!("{service}/{what}");
    let service_name = ServiceName::new(&name)
        .map_err(|e| port_error(&name, "invalid service name", format!("{e:?}")))?;
    node.service_builder(&service_name)
        .event()
        .open_or_create()
        .map_err(|e| port_error(&name, "open or create the event", format!("{e:?}")))
}

fn wake_notifier(
    node: &Node<Service>,
    service: &str,
) -> Result<iceoryx2::port::notifier::Notifier<Service>, ShmError> {
    open_event(node, service, "wake")?
        .notifier_builder()
        .create()
        .map_err(|e| port_error(service, "create the wake-up notifier", format!("{e:?}")))
}

/// The subscriber's end of `<service>/wake`.
struct Wake {
    factory: EventFactory,
    listener: iceoryx2::port::listener::Listener<Service>,
}

impl Wake {
    fn open(node: &Node<Service>, service: &str) -> Result<Wake, ShmError> {
        let factory = open_event(node, service, "wake")?;
        let listener = factory
            .listener_builder()
            .create()
            .map_err(|e| port_error(service, "create the wake-up listener", format!("{e:?}")))?;
        Ok(Wake { factory, listener })
    }

    /// Whether a publisher notifies: ours always do; another program writing this wire
    /// format may not, and its subscriber then looks again after a short poll.
    fn notified(&self) -> bool {
        self.factory.dynamic_config().number_of_notifiers() > 0
    }

    fn descriptor(&self) -> i32 {
        // SAFETY: the descriptor is only polled, never closed or read here; the listener owns it.
        unsafe { self.listener.file_descriptor().native_handle() }
    }

    /// Takes every pending notification, so the descriptor is quiet until the next one.
    fn drain(&self) {
        // Notifications only say "look": a failed read costs a look that finds nothing.
        let _ = self.listener.try_wait(|_| {});
    }
}

/// How long a subscriber whose publisher does not notify sleeps before it looks again.
const UNNOTIFIED_POLL: Duration = Duration::from_micros(200);

/// Removes the ports and memory of processes that died without closing them (killed, or
/// crashed), so a restarted process opens its services as if nothing had happened. Returns
/// how many dead processes were cleaned up.
pub fn reclaim_stale(node: &Node<Service>) -> u64 {
    node.try_cleanup_dead_nodes().cleanups
}

/// Whether the registry holds one of `nodes` as dead (its process gone without closing it);
/// `None` when the registry cannot be listed.
fn any_node_dead(
    node: &Node<Service>,
    nodes: &[iceoryx2::identifiers::UniqueNodeId],
) -> Option<bool> {
    let mut dead = false;
    Node::<Service>::list(node.config(), |state| {
        if let NodeState::Dead(view) = state
            && nodes.contains(iceoryx2::node::NodeView::id(&view))
        {
            dead = true;
            return CallbackProgression::Stop;
        }
        CallbackProgression::Continue
    })
    .ok()?;
    Some(dead)
}

/// The sending end (a camera process, or an engine sink).
pub struct ShmPublisher {
    service: String,
    max_frame_bytes: usize,
    publisher: iceoryx2::port::publisher::Publisher<Service, [u8], ()>,
    factory: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Service, [u8], ()>,
    /// The subscribers' wake-up, notified after each sample sent.
    wake: iceoryx2::port::notifier::Notifier<Service>,
    node: Node<Service>,
}

impl ShmPublisher {
    /// `max_frame_bytes` is the largest payload this publisher will ever send.
    pub fn open(service: &str, max_frame_bytes: usize) -> Result<ShmPublisher, ShmError> {
        let node = new_node(service)?;
        let factory = open_service(&node, service)?;
        let publisher = factory
            .publisher_builder()
            .initial_max_slice_len(HEADER_BYTES + max_frame_bytes)
            .create()
            .map_err(|e| port_error(service, "create the publisher", format!("{e:?}")))?;
        let wake = wake_notifier(&node, service)?;
        Ok(ShmPublisher {
            service: service.to_owned(),
            max_frame_bytes,
            publisher,
            factory,
            wake,
            node,
        })
    }

    /// Subscribers connected whose processes are alive (dead ones are reclaimed first). Scans
    /// the node registry: for waiting on a consumer, not for every frame.
    pub fn subscribers(&self) -> usize {
        reclaim_stale(&self.node);
        self.factory.dynamic_config().number_of_subscribers()
    }

    /// Tells the subscribers a sample is there. A lost notification costs a subscriber one
    /// wait's timeout, not the frame: it looks for samples whenever its wait ends.
    fn notify(&self) {
        let _ = self.wake.notify();
    }

    /// Writes `payload` once, straight into a loaned shared-memory sample, behind the header,
    /// and sends it. The only copy is this one write of the producer's bytes.
    pub fn publish(&self, header: &ShmHeader, payload: &[u8]) -> Result<(), ShmError> {
        self.write(header, payload)?.send()
    }

    /// The first half of [`publish`](Self::publish): the frame written into a loaned sample,
    /// not yet sent (benchmarks time the transport apart from the write).
    pub fn write(&self, header: &ShmHeader, payload: &[u8]) -> Result<WrittenFrame<'_>, ShmError> {
        let len = payload.len();
        if len > self.max_frame_bytes {
            return Err(ShmError::TooLarge {
                service: self.service.clone(),
                len,
                max: self.max_frame_bytes,
            });
        }
        let mut sample = self
            .publisher
            .loan_slice_uninit(HEADER_BYTES + len)
            .map_err(|e| port_error(&self.service, "loan a sample", format!("{e:?}")))?;
        let memory = sample.payload_mut();
        write_bytes(&mut memory[HEADER_BYTES..], payload);
        // The header is written at send time; zero it now so every byte is initialised.
        write_bytes(&mut memory[..HEADER_BYTES], &[0u8; HEADER_BYTES]);
        // SAFETY: the sample is HEADER_BYTES + len bytes and both parts were written in full
        // just above, so every byte is initialised.
        let sample = unsafe { sample.assume_init() };
        Ok(WrittenFrame {
            publisher: self,
            header: ShmHeader {
                payload_len: len as u64,
                ..*header
            },
            sample,
        })
    }
}

/// A frame written into shared memory, waiting to be sent.
pub struct WrittenFrame<'a> {
    publisher: &'a ShmPublisher,
    header: ShmHeader,
    sample: iceoryx2::sample_mut::SampleMut<Service, [u8], ()>,
}

impl WrittenFrame<'_> {
    /// Writes the header, stamped now (so receive minus send is the transport alone), and
    /// sends the frame.
    pub fn send(mut self) -> Result<(), ShmError> {
        let header = ShmHeader {
            sent_nanos: crate::clock::wall_clock_nanos(),
            ..self.header
        };
        header.write(self.sample.payload_mut());
        self.sample
            .send()
            .map_err(|e| port_error(&self.publisher.service, "send", format!("{e:?}")))?;
        self.publisher.notify();
        Ok(())
    }
}

/// Copies `from` into the uninitialised `to` (same length).
fn write_bytes(to: &mut [std::mem::MaybeUninit<u8>], from: &[u8]) {
    debug_assert_eq!(to.len(), from.len());
    for (to, from) in to.iter_mut().zip(from) {
        to.write(*from);
    }
}

/// A received sample kept alive by the `Bytes` that point into it.
struct SamplePayload {
    sample: iceoryx2::sample::Sample<Service, [u8], ()>,
    len: usize,
}

/// Payload address ranges of the samples held in this process, so the runtime can count the
/// items that still read another process's memory in place (the zero-copy evidence in the
/// metrics). A handful of entries at a time: a linear scan is the fastest lookup.
static HELD: std::sync::Mutex<Vec<(usize, usize)>> = std::sync::Mutex::new(Vec::new());

fn held() -> std::sync::MutexGuard<'static, Vec<(usize, usize)>> {
    // A panic while holding this lock leaves the list itself consistent.
    HELD.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Whether `address` lies in the payload of a shared-memory sample this process holds.
pub fn is_received_sample(address: *const u8) -> bool {
    let address = address as usize;
    held()
        .iter()
        .any(|&(start, len)| (start..start + len.max(1)).contains(&address))
}

impl SamplePayload {
    fn new(sample: iceoryx2::sample::Sample<Service, [u8], ()>, len: usize) -> SamplePayload {
        let payload = SamplePayload { sample, len };
        held().push((payload.as_ref().as_ptr() as usize, len));
        payload
    }
}

impl Drop for SamplePayload {
    fn drop(&mut self) {
        let start = self.as_ref().as_ptr() as usize;
        let mut held = held();
        if let Some(i) = held.iter().position(|&(s, _)| s == start) {
            held.swap_remove(i);
        }
    }
}

impl AsRef<[u8]> for SamplePayload {
    fn as_ref(&self) -> &[u8] {
        &self.sample.payload()[HEADER_BYTES..HEADER_BYTES + self.len]
    }
}

/// What a subscriber knows of its publishers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PublisherState {
    Alive,
    /// None connected: not started yet, or closed cleanly.
    None,
    /// The last ones died without closing (killed, crashed); their ports were reclaimed.
    Died,
}

/// The receiving end.
pub struct ShmSubscriber {
    service: String,
    subscriber: iceoryx2::port::subscriber::Subscriber<Service, [u8], ()>,
    factory: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Service, [u8], ()>,
    /// The publisher's wake-up, waited on while no sample is there.
    wake: Wake,
    /// A `block` edge's room: notified after each sample taken, for a publisher that waits.
    room: Option<iceoryx2::port::notifier::Notifier<Service>>,
    node: Node<Service>,
}

impl ShmSubscriber {
    pub fn open(service: &str) -> Result<ShmSubscriber, ShmError> {
        let node = new_node(service)?;
        let factory = open_service(&node, service)?;
        let subscriber = factory
            .subscriber_builder()
            .create()
            .map_err(|e| port_error(service, "create the subscriber", format!("{e:?}")))?;
        let wake = Wake::open(&node, service)?;
        Ok(ShmSubscriber {
            service: service.to_owned(),
            subscriber,
            factory,
            wake,
            room: None,
            node,
        })
    }

    /// Waits up to `timeout` for the publisher to send (returns at once if it sent since the
    /// last wait); then look with `receive` or `receive_frame`. Where no publisher notifies
    /// (another program writing this wire format), sleeps a short poll instead.
    pub fn wait_for_frame(&self, timeout: Duration) -> Result<(), ShmError> {
        if !self.wake.notified() {
            std::thread::sleep(timeout.min(UNNOTIFIED_POLL));
            return Ok(());
        }
        self.wake
            .listener
            .timed_wait(|_| {}, timeout)
            .map(|_| ())
            .map_err(|e| port_error(&self.service, "wait for a frame", format!("{e:?}")))
    }

    /// Waits up to `timeout` until any of `subscribers` has been sent a frame, on all of their
    /// wake-ups at once (poll(2) on the listeners' descriptors, as iceoryx2's WaitSet does).
    pub fn wait_for_any(subscribers: &[&ShmSubscriber], timeout: Duration) -> Result<(), ShmError> {
        match subscribers {
            [] => {
                std::thread::sleep(timeout);
                return Ok(());
            }
            [only] => return only.wait_for_frame(timeout),
            _ => {}
        }
        if subscribers.iter().any(|s| !s.wake.notified()) {
            std::thread::sleep(timeout.min(UNNOTIFIED_POLL));
            return Ok(());
        }
        let mut fds: Vec<libc::pollfd> = subscribers
            .iter()
            .map(|s| libc::pollfd {
                fd: s.wake.descriptor(),
                events: libc::POLLIN,
                revents: 0,
            })
            .collect();
        // Rounded up, so a short timeout still waits rather than spinning.
        let millis = timeout.as_micros().div_ceil(1000).min(i32::MAX as u128) as i32;
        // SAFETY: `fds` is a valid array of `fds.len()` pollfd entries for the whole call.
        let ready = unsafe { libc::poll(fds.as_mut_ptr(), fds.len() as libc::nfds_t, millis) };
        if ready < 0 {
            let error = std::io::Error::last_os_error();
            if error.kind() != std::io::ErrorKind::Interrupted {
                let services: Vec<&str> = subscribers.iter().map(|s| s.service.as_str()).collect();
                return Err(port_error(
                    &services.join(", "),
                    "wait for a frame on any of these services",
                    error.to_string(),
                ));
            }
        }
        for (subscriber, fd) in subscribers.iter().zip(&fds) {
            if fd.revents != 0 {
                subscriber.wake.drain();
            }
        }
        Ok(())
    }

    /// Whether the publishers are there, left cleanly, or died. A killed publisher stays
    /// registered until someone reclaims its ports, which this does; it died when the registry
    /// held its node as dead before the reclaim. Costs two scans of the node registry, 13 ms
    /// median with a placed live graph's nodes (see `peer_watch`), so call it when a stream
    /// falls silent, as [`peer_watch::PeerWatch`] says, never per frame.
    pub fn publishers(&self) -> PublisherState {
        let mut nodes = Vec::new();
        self.factory.dynamic_config().list_publishers(|publisher| {
            nodes.push(publisher.node_id);
            CallbackProgression::Continue
        });
        // Counting publishers before and after the reclaim is not enough: one that closes
        // cleanly between the counts would read as a death. Where the registry cannot be
        // listed, that count is the answer still: a clean close reported as a loss is better
        // than a loss not reported.
        let died = !nodes.is_empty() && any_node_dead(&self.node, &nodes).unwrap_or(true);
        reclaim_stale(&self.node);
        match self.factory.dynamic_config().number_of_publishers() {
            1.. => PublisherState::Alive,
            0 if died => PublisherState::Died,
            0 => PublisherState::None,
        }
    }

    /// The next sample if one is waiting (a hand-made service's frame, or a graph edge's).
    fn next_sample(&self) -> Result<Option<iceoryx2::sample::Sample<Service, [u8], ()>>, ShmError> {
        let sample = self
            .subscriber
            .receive()
            .map_err(|e| port_error(&self.service, "receive", format!("{e:?}")))?;
        if let Some(room) = self.room.as_ref().filter(|_| sample.is_some()) {
            // A lost notification costs the waiting publisher one slice, then it looks again.
            let _ = room.notify();
        }
        Ok(sample)
    }

    /// The next frame if one is waiting: its header and its payload, in shared memory.
    pub fn receive(&self) -> Result<Option<(ShmHeader, Bytes)>, ShmError> {
        let Some(sample) = self.next_sample()? else {
            return Ok(None);
        };
        let header = ShmHeader::read(sample.payload()).map_err(|detail| ShmError::Malformed {
            service: self.service.clone(),
            detail,
        })?;
        let len = header.payload_len as usize;
        Ok(Some((
            header,
            Bytes::from_owner(SamplePayload::new(sample, len)),
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pose_payload_round_trips_and_a_bad_one_says_what_is_wrong() {
        let payload = PosePayload {
            robot_nanos: 12_000_000,
            gripper: Some(crate::frame::GripperReading {
                width_m: 0.042,
                state: -2,
            }),
            ee_from_camera: nalgebra::Isometry3::translation(0.0, 0.05, 0.1),
        };
        let bytes = encode_pose_payload(&payload);
        assert_eq!(decode_pose_payload(&bytes), Ok(payload));
        let without = PosePayload {
            gripper: None,
            ..payload
        };
        assert_eq!(
            decode_pose_payload(&encode_pose_payload(&without)),
            Ok(without)
        );
        assert_eq!(
            decode_pose_payload(&bytes[..8]),
            Err(PosePayloadError::Length(8))
        );
        let mut bad = bytes;
        bad[16..24].copy_from_slice(&3.0f64.to_le_bytes());
        assert!(matches!(
            decode_pose_payload(&bad),
            Err(PosePayloadError::Gripper { state, .. }) if state == 3.0
        ));
    }

    #[test]
    fn header_round_trips_and_rejects_garbage() {
        let h = ShmHeader {
            stamp_nanos: 1,
            sent_nanos: 2,
            sequence: 3,
            width: 4,
            height: 5,
            encoding: ShmEncoding::Jpeg,
            payload_len: 6,
            world_from_camera: Some([0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0]),
        };
        let mut bytes = vec![0u8; HEADER_BYTES + 6];
        h.write(&mut bytes);
        assert_eq!(ShmHeader::read(&bytes).unwrap(), h);
        assert_eq!(
            ShmHeader::read(&bytes[..HEADER_BYTES + 5]).unwrap_err(),
            MalformedFrame::Payload {
                declared: 6,
                present: 5
            }
        );
        bytes[0] = b'X';
        assert_eq!(
            ShmHeader::read(&bytes).unwrap_err(),
            MalformedFrame::NoMagic
        );
        assert!(ShmHeader::read(&bytes[..10]).is_err());
    }

    #[test]
    fn a_publisher_closing_while_it_is_checked_reads_as_closed_never_as_died() {
        // The check used to count publishers before and after reclaiming dead ones, so a
        // clean close between the counts read as a death (a lockstep eval lost its last frame
        // to it on a busy machine). Close publishers while the subscriber checks.
        let service = format!("dmdflow/test/clean-close/{}", std::process::id());
        let subscriber = ShmSubscriber::open(&service).unwrap();
        for round in 0..40 {
            let publisher = ShmPublisher::open(&service, 64).unwrap();
            assert_eq!(
                subscriber.publishers(),
                PublisherState::Alive,
                "round {round}"
            );
            let closer = std::thread::Builder::new()
                .name("closer".into())
                .spawn(move || drop(publisher))
                .unwrap();
            let mut state = PublisherState::Alive;
            while state == PublisherState::Alive {
                state = subscriber.publishers();
            }
            closer.join().unwrap();
            assert_eq!(state, PublisherState::None, "round {round}");
        }
    }

    /// The line of /proc/self/maps whose range holds `address`.
    fn mapping_of(address: usize) -> Option<String> {
        let maps = std::fs::read_to_string("/proc/self/maps").ok()?;
        maps.lines()
            .find(|line| {
                let range = line.split_whitespace().next().unwrap_or("");
                let (lo, hi) = range.split_once('-').unwrap_or(("0", "0"));
                let (lo, hi) = (
                    usize::from_str_radix(lo, 16).unwrap_or(0),
                    usize::from_str_radix(hi, 16).unwrap_or(0),
                );
                (lo..hi).contains(&address)
            })
            .map(str::to_owned)
    }

    #[test]
    fn received_pixels_are_the_shared_memory_itself() {
        let service = format!("dmdflow/test/zero-copy/{}", std::process::id());
        let publisher = ShmPublisher::open(&service, 1 << 20).unwrap();
        let subscriber = ShmSubscriber::open(&service).unwrap();
        let header = ShmHeader {
            stamp_nanos: 10,
            sent_nanos: 11,
            sequence: 0,
            width: 512,
            height: 512,
            encoding: ShmEncoding::Mono8,
            payload_len: 512 * 512,
            world_from_camera: None,
        };
        let pixels: Vec<u8> = (0..512 * 512).map(|i| (i % 251) as u8).collect();
        publisher.publish(&header, &pixels).unwrap();
        let (got, bytes) = subscriber.receive().unwrap().expect("a frame");
        // The send time is stamped by publish itself.
        assert!(got.sent_nanos > 0);
        assert_eq!(
            got,
            ShmHeader {
                sent_nanos: got.sent_nanos,
                ..header
            }
        );
        assert!(bytes.iter().enumerate().all(|(i, b)| *b == (i % 251) as u8));
        // A clone (fan-out) and a slice share the same memory: nothing was copied.
        let clone = bytes.clone();
        assert_eq!(clone.as_ptr(), bytes.as_ptr());
        // The payload lies in a shared-memory mapping of this process, not on its heap.
        let mapping = mapping_of(bytes.as_ptr() as usize).expect("the payload address is mapped");
        assert!(
            mapping.contains("/dev/shm/"),
            "payload at {:p} is in `{mapping}`",
            bytes.as_ptr()
        );
        assert!(matches!(
            publisher.publish(&header, &vec![0u8; 2 << 20]),
            Err(ShmError::TooLarge { .. })
        ));
    }
}
