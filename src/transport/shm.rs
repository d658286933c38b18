//! Frames between processes over iceoryx2 shared memory. A publisher writes a frame once into
//! a loaned shared-memory sample: a 64-byte header (timestamps, sequence, size, encoding),
//! then the pixels or compressed bytes. A subscriber hands the received sample on as `Bytes`
//! that point into the shared memory itself, so the engine reads the pixels in place.

use bytes::Bytes;
use iceoryx2::prelude::*;

/// Thread-safe ports: samples travel between the engine's threads inside frames.
type Service = ipc_threadsafe::Service;

/// Bytes before the payload in every sample.
pub const HEADER_BYTES: usize = 64;
const MAGIC: &[u8; 4] = b"DMDF";
const VERSION: u32 = 1;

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
            _ => return None,
        })
    }
}

/// The facts in front of every frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ShmHeader {
    /// Capture time, nanoseconds since the Unix epoch.
    pub stamp_nanos: u64,
    /// When the publisher sent it, nanoseconds since the Unix epoch (for latency).
    pub sent_nanos: u64,
    pub sequence: u64,
    pub width: u32,
    pub height: u32,
    pub encoding: ShmEncoding,
    pub payload_len: u64,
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
    #[error("service `{service}`: malformed frame: {detail}")]
    Malformed { service: String, detail: String },
}

impl ShmHeader {
    fn write(&self, out: &mut [u8]) {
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
    }

    /// Reads a header, checking it against the sample's size; Err says what is wrong.
    pub fn read(bytes: &[u8]) -> Result<ShmHeader, String> {
        if bytes.len() < HEADER_BYTES {
            return Err(format!(
                "{} bytes, shorter than the {HEADER_BYTES}-byte header",
                bytes.len()
            ));
        }
        if &bytes[0..4] != MAGIC {
            return Err("no DMDF magic: not a dmdflow frame".into());
        }
        let u32_at =
            |i: usize| u32::from_le_bytes([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]]);
        let u64_at = |i: usize| {
            let mut b = [0u8; 8];
            b.copy_from_slice(&bytes[i..i + 8]);
            u64::from_le_bytes(b)
        };
        if u32_at(4) != VERSION {
            return Err(format!("header version {}, expected {VERSION}", u32_at(4)));
        }
        let encoding = ShmEncoding::from_code(u32_at(40))
            .ok_or_else(|| format!("unknown encoding code {}", u32_at(40)))?;
        let header = ShmHeader {
            stamp_nanos: u64_at(8),
            sent_nanos: u64_at(16),
            sequence: u64_at(24),
            width: u32_at(32),
            height: u32_at(36),
            encoding,
            payload_len: u64_at(44),
        };
        if header.payload_len > (bytes.len() - HEADER_BYTES) as u64 {
            return Err(format!(
                "payload of {} bytes declared, {} present",
                header.payload_len,
                bytes.len() - HEADER_BYTES
            ));
        }
        Ok(header)
    }
}

fn port_error(service: &str, action: &'static str, e: impl std::fmt::Display) -> ShmError {
    ShmError::Port {
        service: service.to_owned(),
        action,
        detail: e.to_string(),
    }
}

fn open_service(
    node: &Node<Service>,
    name: &str,
) -> Result<
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Service, [u8], ()>,
    ShmError,
> {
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
    NodeBuilder::new()
        .create::<Service>()
        .map_err(|e| port_error(name, "create the node", format!("{e:?}")))
}

/// The sending end (a camera process, or an engine sink).
pub struct ShmPublisher {
    service: String,
    max_frame_bytes: usize,
    publisher: iceoryx2::port::publisher::Publisher<Service, [u8], ()>,
    _node: Node<Service>,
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
        Ok(ShmPublisher {
            service: service.to_owned(),
            max_frame_bytes,
            publisher,
            _node: node,
        })
    }

    /// Writes the payload straight into a loaned sample with `fill` and sends it.
    pub fn publish(
        &self,
        header: &ShmHeader,
        fill: impl FnOnce(&mut [u8]),
    ) -> Result<(), ShmError> {
        let len = header.payload_len as usize;
        if len > self.max_frame_bytes {
            return Err(ShmError::TooLarge {
                service: self.service.clone(),
                len,
                max: self.max_frame_bytes,
            });
        }
        let sample = self
            .publisher
            .loan_slice_uninit(HEADER_BYTES + len)
            .map_err(|e| port_error(&self.service, "loan a sample", format!("{e:?}")))?;
        // Zero the memory once so it is initialised, then write header and payload in place.
        let mut sample = sample.write_from_fn(|_| 0u8);
        let bytes = sample.payload_mut();
        header.write(bytes);
        fill(&mut bytes[HEADER_BYTES..HEADER_BYTES + len]);
        sample
            .send()
            .map_err(|e| port_error(&self.service, "send", format!("{e:?}")))?;
        Ok(())
    }
}

/// Bytes of an action record: translation (3 x f64), rotation (3 x f64), gripper (f64),
/// flags (u32: bit 0 rotation present, bit 1 gripper present), hold reason (u32: 0 none).
pub const ACTION_BYTES: usize = 64;

/// An action as it crosses to the robot process.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActionRecord {
    pub translation: [f64; 3],
    pub rotation: Option<[f64; 3]>,
    pub gripper: Option<f64>,
    /// 0 for a move; otherwise the hold reason's code (see `hold_code`).
    pub hold: u32,
}

pub fn encode_action(action: &ActionRecord, out: &mut [u8]) {
    out[..ACTION_BYTES].fill(0);
    let mut put = |i: usize, v: f64| out[i * 8..i * 8 + 8].copy_from_slice(&v.to_le_bytes());
    for (i, v) in action.translation.iter().enumerate() {
        put(i, *v);
    }
    for (i, v) in action.rotation.unwrap_or_default().iter().enumerate() {
        put(3 + i, *v);
    }
    put(6, action.gripper.unwrap_or_default());
    let flags = u32::from(action.rotation.is_some()) | (u32::from(action.gripper.is_some()) << 1);
    out[56..60].copy_from_slice(&flags.to_le_bytes());
    out[60..64].copy_from_slice(&action.hold.to_le_bytes());
}

pub fn decode_action(bytes: &[u8]) -> Result<ActionRecord, String> {
    if bytes.len() != ACTION_BYTES {
        return Err(format!(
            "action record of {} bytes, expected {ACTION_BYTES}",
            bytes.len()
        ));
    }
    let f = |i: usize| {
        let mut b = [0u8; 8];
        b.copy_from_slice(&bytes[i * 8..i * 8 + 8]);
        f64::from_le_bytes(b)
    };
    let u = |i: usize| u32::from_le_bytes([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]]);
    let flags = u(56);
    Ok(ActionRecord {
        translation: [f(0), f(1), f(2)],
        rotation: (flags & 1 != 0).then(|| [f(3), f(4), f(5)]),
        gripper: (flags & 2 != 0).then(|| f(6)),
        hold: u(60),
    })
}

/// A received sample kept alive by the `Bytes` that point into it.
struct SamplePayload {
    sample: iceoryx2::sample::Sample<Service, [u8], ()>,
    len: usize,
}

impl AsRef<[u8]> for SamplePayload {
    fn as_ref(&self) -> &[u8] {
        &self.sample.payload()[HEADER_BYTES..HEADER_BYTES + self.len]
    }
}

/// The receiving end.
pub struct ShmSubscriber {
    service: String,
    subscriber: iceoryx2::port::subscriber::Subscriber<Service, [u8], ()>,
    _node: Node<Service>,
}

impl ShmSubscriber {
    pub fn open(service: &str) -> Result<ShmSubscriber, ShmError> {
        let node = new_node(service)?;
        let factory = open_service(&node, service)?;
        let subscriber = factory
            .subscriber_builder()
            .create()
            .map_err(|e| port_error(service, "create the subscriber", format!("{e:?}")))?;
        Ok(ShmSubscriber {
            service: service.to_owned(),
            subscriber,
            _node: node,
        })
    }

    /// The next frame if one is waiting: its header and its payload, in shared memory.
    pub fn receive(&self) -> Result<Option<(ShmHeader, Bytes)>, ShmError> {
        let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| port_error(&self.service, "receive", format!("{e:?}")))?
        else {
            return Ok(None);
        };
        let header = ShmHeader::read(sample.payload()).map_err(|detail| ShmError::Malformed {
            service: self.service.clone(),
            detail,
        })?;
        let len = header.payload_len as usize;
        Ok(Some((
            header,
            Bytes::from_owner(SamplePayload { sample, len }),
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_records_round_trip() {
        let a = ActionRecord {
            translation: [0.01, -0.02, 0.5],
            rotation: None,
            gripper: Some(1.0),
            hold: 0,
        };
        let mut bytes = [0u8; ACTION_BYTES];
        encode_action(&a, &mut bytes);
        assert_eq!(decode_action(&bytes).unwrap(), a);
        assert!(decode_action(&bytes[..10]).is_err());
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
        };
        let mut bytes = vec![0u8; HEADER_BYTES + 6];
        h.write(&mut bytes);
        assert_eq!(ShmHeader::read(&bytes).unwrap(), h);
        assert!(
            ShmHeader::read(&bytes[..HEADER_BYTES + 5])
                .unwrap_err()
                .contains("declared")
        );
        bytes[0] = b'X';
        assert!(ShmHeader::read(&bytes).unwrap_err().contains("magic"));
        assert!(ShmHeader::read(&bytes[..10]).is_err());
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
        };
        publisher
            .publish(&header, |out| {
                out.iter_mut()
                    .enumerate()
                    .for_each(|(i, b)| *b = (i % 251) as u8)
            })
            .unwrap();
        let (got, bytes) = subscriber.receive().unwrap().expect("a frame");
        assert_eq!(got, header);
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
        let too_big = ShmHeader {
            payload_len: 2 << 20,
            ..header
        };
        assert!(matches!(
            publisher.publish(&too_big, |_| {}),
            Err(ShmError::TooLarge { .. })
        ));
    }
}
