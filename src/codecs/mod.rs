//! Message codecs: the neutral message structs the engine works with, and the decoders/encoders that
//! map them to and from Foxglove protobuf, Foxglove JSON and ROS 2 CDR payloads found in MCAP files,
//! and the strict decoder of the compressed images they carry (`image_data`).

pub mod action_json;
pub mod action_record;
pub mod depth;
pub mod extrinsics;
pub mod foxglove_json;
pub mod foxglove_proto;
pub mod gripper;
pub mod image_data;
pub mod ros2_cdr;
pub mod topics;

/// A compressed image (JPEG, PNG, ...) as carried by `foxglove.CompressedImage` or
/// `sensor_msgs/msg/CompressedImage`.
#[derive(Debug, Clone, PartialEq)]
pub struct CompressedImageMsg {
    pub stamp_nanos: u64,
    pub frame_id: String,
    pub format: String,
    pub data: Vec<u8>,
}

/// An uncompressed image as carried by `foxglove.RawImage` or `sensor_msgs/msg/Image`.
#[derive(Debug, Clone, PartialEq)]
pub struct RawImageMsg {
    pub stamp_nanos: u64,
    pub frame_id: String,
    pub width: u32,
    pub height: u32,
    pub encoding: String,
    /// Multi-byte pixel words (16UC1, 32FC1) in `data` are big-endian: `sensor_msgs/Image`'s
    /// `is_bigendian`; `foxglove.RawImage` has no such field and is little-endian.
    pub is_bigendian: bool,
    pub step: u32,
    pub data: Vec<u8>,
}

/// A timestamped pose in a named frame.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseMsg {
    pub stamp_nanos: u64,
    pub frame_id: String,
    pub translation: [f64; 3],
    pub rotation_xyzw: [f64; 4],
}

/// A timestamped transform from `parent_frame_id` to `child_frame_id`.
#[derive(Debug, Clone, PartialEq)]
pub struct TransformMsg {
    pub stamp_nanos: u64,
    pub parent_frame_id: String,
    pub child_frame_id: String,
    pub translation: [f64; 3],
    pub rotation_xyzw: [f64; 4],
}

/// Pinhole camera intrinsics, ROS `CameraInfo` conventions (row-major K, R, P), pixel centres
/// at integers as ROS and Foxglove define them: the numbers as the message carries them.
/// Into dmdflow's pixel coordinates with [`CalibrationMsg::integer_centred`] and
/// `Intrinsics::from_integer_centred`.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationMsg {
    pub stamp_nanos: u64,
    pub frame_id: String,
    pub width: u32,
    pub height: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
}

impl PoseMsg {
    /// A pose message from a transform (`frame_id` names the frame the pose is in).
    pub fn from_isometry(
        stamp_nanos: u64,
        frame_id: &str,
        pose: &nalgebra::Isometry3<f64>,
    ) -> PoseMsg {
        let t = pose.translation.vector;
        let q = pose.rotation.coords; // (i, j, k, w)
        PoseMsg {
            stamp_nanos,
            frame_id: frame_id.to_owned(),
            translation: [t.x, t.y, t.z],
            rotation_xyzw: [q.x, q.y, q.z, q.w],
        }
    }
}

impl CalibrationMsg {
    /// A distortion-free pinhole calibration (`plumb_bob` with zero coefficients). `k` is
    /// integer-centred as the message is (`Intrinsics::to_integer_centred` for ours).
    pub fn pinhole(
        stamp_nanos: u64,
        frame_id: &str,
        k: &crate::frame::IntegerCentred,
    ) -> CalibrationMsg {
        CalibrationMsg {
            stamp_nanos,
            frame_id: frame_id.to_owned(),
            width: k.width,
            height: k.height,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k: [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
        }
    }

    /// The camera matrix K and the image size, as the message carries them (integer-centred).
    pub fn integer_centred(&self) -> crate::frame::IntegerCentred {
        let [fx, _, cx, _, fy, cy, ..] = self.k;
        crate::frame::IntegerCentred {
            fx,
            fy,
            cx,
            cy,
            width: self.width,
            height: self.height,
        }
    }
}

/// One decoded message, whatever encoding it came from.
#[expect(
    clippy::large_enum_variant,
    reason = "Calibration's fixed matrices make it the largest variant; boxing it would complicate every match for a saving that does not matter next to image payloads"
)]
#[derive(Debug, Clone, PartialEq)]
pub enum Message {
    CompressedImage(CompressedImageMsg),
    RawImage(RawImageMsg),
    Pose(PoseMsg),
    Poses(Vec<PoseMsg>),
    Transforms(Vec<TransformMsg>),
    Calibration(CalibrationMsg),
}

impl Message {
    /// Which kind of message this is, independent of encoding.
    pub fn kind(&self) -> MessageKind {
        match self {
            Message::CompressedImage(_) => MessageKind::CompressedImage,
            Message::RawImage(_) => MessageKind::RawImage,
            Message::Pose(_) => MessageKind::Pose,
            Message::Poses(_) => MessageKind::Poses,
            Message::Transforms(_) => MessageKind::Transforms,
            Message::Calibration(_) => MessageKind::Calibration,
        }
    }
}

/// The shape of a decoded [`Message`], without its payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum MessageKind {
    CompressedImage,
    RawImage,
    Pose,
    Poses,
    Transforms,
    Calibration,
}

impl MessageKind {
    /// Every kind, in declaration order; handy for tests and for listing what is supported.
    pub const ALL: [MessageKind; 6] = [
        MessageKind::CompressedImage,
        MessageKind::RawImage,
        MessageKind::Pose,
        MessageKind::Poses,
        MessageKind::Transforms,
        MessageKind::Calibration,
    ];
}

/// Everything that can go wrong decoding (or encoding) a message. Each variant names the schema
/// and, where one is involved, the field, so a user can tell which topic and which bytes are bad.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CodecError {
    #[error(
        "truncated at byte {offset} reading field `{field}` of {schema}: need {needed} bytes, {remaining} left"
    )]
    Truncated {
        schema: &'static str,
        field: &'static str,
        offset: usize,
        needed: usize,
        remaining: usize,
    },
    #[error("string field `{field}` of {schema} is not UTF-8")]
    InvalidUtf8 {
        schema: &'static str,
        field: &'static str,
    },
    #[error("invalid base64 in field `{field}` of {schema}: {detail}")]
    InvalidBase64 {
        schema: &'static str,
        field: &'static str,
        detail: String,
    },
    #[error("field `{field}` of {schema} holds an unrepresentable time: {detail}")]
    InvalidTime {
        schema: &'static str,
        field: &'static str,
        detail: String,
    },
    #[error("field `{field}` of {schema} must have {expected} elements, found {found}")]
    WrongLength {
        schema: &'static str,
        field: &'static str,
        expected: usize,
        found: usize,
    },
    #[error(
        "{schema}: unsupported CDR encapsulation kind 0x{found:04x} (expected 0x0000 CDR_BE or 0x0001 CDR_LE)"
    )]
    UnsupportedEncapsulation { schema: &'static str, found: u16 },
    #[error("invalid protobuf for {schema}: {detail}")]
    Protobuf {
        schema: &'static str,
        detail: String,
    },
    #[error("invalid JSON for {schema}: {detail}")]
    Json {
        schema: &'static str,
        detail: String,
    },
    #[error("cannot encode {found} as {schema}: {detail}")]
    Unencodable {
        schema: &'static str,
        found: &'static str,
        detail: String,
    },
}

/// The wire formats this module understands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum WireFormat {
    FoxgloveProtobuf,
    FoxgloveJson,
    Ros2Cdr,
}

/// A resolved decoder for one MCAP channel's (schema, encoding) triple. Cheap to copy so the engine
/// can resolve it once per channel and keep it next to the channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Codec {
    format: WireFormat,
    kind: MessageKind,
    schema_name: &'static str,
}

impl Codec {
    /// Decodes one message payload.
    pub fn decode(&self, data: &[u8]) -> Result<Message, CodecError> {
        match self.format {
            WireFormat::FoxgloveProtobuf => foxglove_proto::decode(self.kind, data),
            WireFormat::FoxgloveJson => foxglove_json::decode(self.kind, data),
            WireFormat::Ros2Cdr => ros2_cdr::decode(self.kind, data),
        }
    }

    /// What the decoded messages will be.
    pub fn kind(&self) -> MessageKind {
        self.kind
    }

    /// The canonical schema name (`foxglove.CompressedImage`, `sensor_msgs/msg/Image`, ...), even
    /// when the MCAP file spelled it `sensor_msgs/Image`.
    pub fn schema_name(&self) -> &'static str {
        self.schema_name
    }
}

/// Foxglove schema names and what they decode to; shared by the protobuf and JSON codecs.
const FOXGLOVE_SCHEMAS: [(&str, MessageKind); 6] = [
    ("foxglove.CompressedImage", MessageKind::CompressedImage),
    ("foxglove.RawImage", MessageKind::RawImage),
    ("foxglove.PoseInFrame", MessageKind::Pose),
    ("foxglove.PosesInFrame", MessageKind::Poses),
    ("foxglove.FrameTransform", MessageKind::Transforms),
    ("foxglove.CameraCalibration", MessageKind::Calibration),
];

/// ROS 2 schema names (canonical `pkg/msg/Type` spelling) and what they decode to.
const ROS2_SCHEMAS: [(&str, MessageKind); 6] = [
    (
        "sensor_msgs/msg/CompressedImage",
        MessageKind::CompressedImage,
    ),
    ("sensor_msgs/msg/Image", MessageKind::RawImage),
    ("geometry_msgs/msg/PoseStamped", MessageKind::Pose),
    ("geometry_msgs/msg/PoseArray", MessageKind::Poses),
    ("tf2_msgs/msg/TFMessage", MessageKind::Transforms),
    ("sensor_msgs/msg/CameraInfo", MessageKind::Calibration),
];

/// The Foxglove schema name written for a kind.
fn foxglove_schema_name(kind: MessageKind) -> &'static str {
    FOXGLOVE_SCHEMAS
        .iter()
        .find(|(_, k)| *k == kind)
        .map_or("foxglove.Unknown", |(name, _)| name)
}

/// The canonical ROS 2 schema name written for a kind.
fn ros2_schema_name(kind: MessageKind) -> &'static str {
    ROS2_SCHEMAS
        .iter()
        .find(|(_, k)| *k == kind)
        .map_or("unknown_msgs/msg/Unknown", |(name, _)| name)
}

/// Matches `pkg/msg/Type` and the older `pkg/Type` spelling against a canonical `pkg/msg/Type`.
fn ros2_name_matches(canonical: &str, given: &str) -> bool {
    if canonical == given {
        return true;
    }
    match (canonical.split_once("/msg/"), given.split_once('/')) {
        (Some((pkg, ty)), Some((given_pkg, given_ty))) => pkg == given_pkg && ty == given_ty,
        _ => false,
    }
}

/// What a (schema name, schema encoding, message encoding) triple decodes to; None if unsupported.
pub fn codec_for(
    schema_name: &str,
    schema_encoding: &str,
    message_encoding: &str,
) -> Option<Codec> {
    let (format, table): (WireFormat, &[(&'static str, MessageKind)]) =
        match (schema_encoding, message_encoding) {
            ("protobuf", "protobuf") => (WireFormat::FoxgloveProtobuf, &FOXGLOVE_SCHEMAS),
            ("jsonschema", "json") => (WireFormat::FoxgloveJson, &FOXGLOVE_SCHEMAS),
            ("ros2msg", "cdr") => (WireFormat::Ros2Cdr, &ROS2_SCHEMAS),
            _ => return None,
        };
    table
        .iter()
        .find(|(name, _)| match format {
            WireFormat::Ros2Cdr => ros2_name_matches(name, schema_name),
            _ => *name == schema_name,
        })
        .map(|&(name, kind)| Codec {
            format,
            kind,
            schema_name: name,
        })
}

/// Every supported (schema name, message encoding) pair, sorted, for "supported are: ..." messages.
pub fn supported() -> Vec<(&'static str, &'static str)> {
    let mut all: Vec<(&'static str, &'static str)> = FOXGLOVE_SCHEMAS
        .iter()
        .flat_map(|(name, _)| [(*name, "json"), (*name, "protobuf")])
        .chain(ROS2_SCHEMAS.iter().map(|(name, _)| (*name, "cdr")))
        .collect();
    all.sort_unstable();
    all
}

/// Human name of a message variant, for error messages.
fn variant_name(msg: &Message) -> &'static str {
    match msg.kind() {
        MessageKind::CompressedImage => "CompressedImage",
        MessageKind::RawImage => "RawImage",
        MessageKind::Pose => "Pose",
        MessageKind::Poses => "Poses",
        MessageKind::Transforms => "Transforms",
        MessageKind::Calibration => "Calibration",
    }
}

/// The single (stamp, frame_id) that a list of poses shares: Foxglove `PosesInFrame` and ROS
/// `PoseArray` carry one header for all poses, so poses that disagree cannot be encoded faithfully.
/// An empty list encodes with time 0 and an empty frame.
fn shared_pose_header<'a>(
    schema: &'static str,
    poses: &'a [PoseMsg],
) -> Result<(u64, &'a str), CodecError> {
    let Some(first) = poses.first() else {
        return Ok((0, ""));
    };
    match poses
        .iter()
        .find(|p| p.stamp_nanos != first.stamp_nanos || p.frame_id != first.frame_id)
    {
        None => Ok((first.stamp_nanos, first.frame_id.as_str())),
        Some(other) => Err(CodecError::Unencodable {
            schema,
            found: "Poses",
            detail: format!(
                "all poses must share one stamp and frame_id, found ({}, {:?}) and ({}, {:?})",
                first.stamp_nanos, first.frame_id, other.stamp_nanos, other.frame_id
            ),
        }),
    }
}

const NANOS_PER_SEC: u64 = 1_000_000_000;

/// Combines a (seconds, nanoseconds) pair into nanoseconds since the epoch, rejecting negative,
/// denormalised and overflowing values rather than wrapping them into a plausible-looking time.
fn time_to_nanos(
    schema: &'static str,
    field: &'static str,
    sec: i64,
    nsec: i64,
) -> Result<u64, CodecError> {
    let invalid = |detail: String| CodecError::InvalidTime {
        schema,
        field,
        detail,
    };
    let sec = u64::try_from(sec).map_err(|_| invalid(format!("negative seconds {sec}")))?;
    let nsec = u64::try_from(nsec)
        .ok()
        .filter(|n| *n < NANOS_PER_SEC)
        .ok_or_else(|| invalid(format!("nanoseconds {nsec} outside [0, 999999999]")))?;
    sec.checked_mul(NANOS_PER_SEC)
        .and_then(|n| n.checked_add(nsec))
        .ok_or_else(|| invalid(format!("{sec} s overflows u64 nanoseconds")))
}

/// Splits nanoseconds since the epoch into (seconds, nanoseconds).
fn nanos_to_time(stamp_nanos: u64) -> (u64, u32) {
    // The remainder is below 1e9, so it always fits in u32.
    let nsec = u32::try_from(stamp_nanos % NANOS_PER_SEC).unwrap_or(0);
    (stamp_nanos / NANOS_PER_SEC, nsec)
}

#[cfg(test)]
pub(crate) mod test_fixtures {
    //! One sample of every message kind, shared by the per-encoding round-trip tests.
    use super::*;
    use std::f64::consts::FRAC_1_SQRT_2;

    pub fn sample(kind: MessageKind) -> Message {
        let stamp_nanos = 1_700_000_000_123_456_789;
        match kind {
            MessageKind::CompressedImage => Message::CompressedImage(CompressedImageMsg {
                stamp_nanos,
                frame_id: "camera_optical".into(),
                format: "jpeg".into(),
                data: vec![0xFF, 0xD8, 0x00, 0x01, 0x02, 0xFF, 0xD9],
            }),
            MessageKind::RawImage => Message::RawImage(RawImageMsg {
                stamp_nanos,
                frame_id: "cam".into(),
                width: 2,
                height: 3,
                encoding: "rgb8".into(),
                is_bigendian: false,
                step: 6,
                data: (0u8..18).collect(),
            }),
            MessageKind::Pose => Message::Pose(PoseMsg {
                stamp_nanos,
                frame_id: "map".into(),
                translation: [1.5, -2.25, 3.0],
                rotation_xyzw: [0.0, 0.0, FRAC_1_SQRT_2, FRAC_1_SQRT_2],
            }),
            MessageKind::Poses => Message::Poses(vec![
                PoseMsg {
                    stamp_nanos,
                    frame_id: "odom".into(),
                    translation: [1.0, 2.0, 3.0],
                    rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
                },
                PoseMsg {
                    stamp_nanos,
                    frame_id: "odom".into(),
                    translation: [-1.0, 0.5, 0.25],
                    rotation_xyzw: [0.5, 0.5, 0.5, 0.5],
                },
            ]),
            MessageKind::Transforms => Message::Transforms(vec![TransformMsg {
                stamp_nanos,
                parent_frame_id: "world".into(),
                child_frame_id: "base_link".into(),
                translation: [0.1, 0.2, 0.3],
                rotation_xyzw: [0.0, 1.0, 0.0, 0.0],
            }]),
            MessageKind::Calibration => Message::Calibration(CalibrationMsg {
                stamp_nanos,
                frame_id: "cam".into(),
                width: 640,
                height: 480,
                distortion_model: "plumb_bob".into(),
                d: vec![0.1, -0.2, 0.001, 0.002, 0.0],
                k: [500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0],
                r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                p: [
                    500.0, 0.0, 320.0, 0.0, 0.0, 500.0, 240.0, 0.0, 0.0, 0.0, 1.0, 0.0,
                ],
            }),
        }
    }

    /// Feeds every prefix of `valid` plus deterministic pseudo-random garbage to `decode`; the
    /// test passes if nothing panics (any Ok/Err is acceptable).
    pub fn assert_never_panics(
        valid: &[u8],
        decode: impl Fn(&[u8]) -> Result<Message, CodecError>,
    ) {
        for len in 0..valid.len() {
            let _ = decode(valid.get(..len).unwrap_or_default());
        }
        // xorshift: deterministic, no dependency on a rand crate.
        let mut state: u64 = 0x9E37_79B9_7F4A_7C15;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for round in 0..2000 {
            let len = (next() % 96) as usize;
            let mut bytes: Vec<u8> = (0..len).map(|_| next() as u8).collect();
            // Half the time keep a valid prefix so decoders get past their first checks.
            if round % 2 == 0 {
                let keep = (next() as usize) % (valid.len() + 1);
                let mut mixed = valid.get(..keep).unwrap_or_default().to_vec();
                mixed.append(&mut bytes);
                bytes = mixed;
            }
            let _ = decode(&bytes);
            // And single-byte corruptions of the valid message.
            if !valid.is_empty() {
                let mut flipped = valid.to_vec();
                let at = (next() as usize) % flipped.len();
                if let Some(b) = flipped.get_mut(at) {
                    *b ^= next() as u8 | 1;
                }
                let _ = decode(&flipped);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ros_names_accept_both_spellings() {
        for (canonical, kind) in ROS2_SCHEMAS {
            let short = canonical.replacen("/msg/", "/", 1);
            for name in [canonical.to_string(), short] {
                let codec = codec_for(&name, "ros2msg", "cdr").expect("supported");
                assert_eq!(codec.kind(), kind);
                assert_eq!(codec.schema_name(), canonical);
            }
        }
        assert!(codec_for("sensor_msgs/srv/Image", "ros2msg", "cdr").is_none());
        assert!(codec_for("other_msgs/Image", "ros2msg", "cdr").is_none());
        assert!(codec_for("sensor_msgs/msg/Image", "ros2msg", "json").is_none());
    }

    #[test]
    fn foxglove_names_need_matching_encodings() {
        for (name, kind) in FOXGLOVE_SCHEMAS {
            assert_eq!(
                codec_for(name, "protobuf", "protobuf").map(|c| c.kind()),
                Some(kind)
            );
            assert_eq!(
                codec_for(name, "jsonschema", "json").map(|c| c.kind()),
                Some(kind)
            );
            assert!(codec_for(name, "protobuf", "json").is_none());
            assert!(codec_for(name, "ros2msg", "cdr").is_none());
        }
        assert!(codec_for("foxglove.Log", "protobuf", "protobuf").is_none());
    }

    #[test]
    fn supported_is_sorted_and_complete() {
        let list = supported();
        assert_eq!(list.len(), 18);
        assert!(list.windows(2).all(|w| w[0] < w[1]));
        assert!(list.contains(&("sensor_msgs/msg/CameraInfo", "cdr")));
        assert!(list.contains(&("foxglove.RawImage", "json")));
    }

    #[test]
    fn dispatcher_decodes_through_each_format() {
        for kind in MessageKind::ALL {
            let msg = test_fixtures::sample(kind);
            let (name, _) = foxglove_proto::schema(kind);
            let proto = foxglove_proto::encode(&msg).expect("encodes");
            let codec = codec_for(name, "protobuf", "protobuf").expect("supported");
            assert_eq!(codec.decode(&proto), Ok(msg.clone()));

            let json = foxglove_json::encode(&msg).expect("encodes");
            let codec = codec_for(name, "jsonschema", "json").expect("supported");
            assert_eq!(codec.decode(&json), Ok(msg.clone()));

            let (ros_name, _) = ros2_cdr::schema(kind);
            let cdr = ros2_cdr::encode(&msg).expect("encodes");
            let codec = codec_for(ros_name, "ros2msg", "cdr").expect("supported");
            let decoded = codec.decode(&cdr).expect("decodes");
            assert_eq!(decoded, msg, "{ros_name}");
        }
    }

    #[test]
    fn time_conversion_rejects_bad_values() {
        assert_eq!(time_to_nanos("s", "f", 1, 2), Ok(1_000_000_002));
        assert!(time_to_nanos("s", "f", -1, 0).is_err());
        assert!(time_to_nanos("s", "f", 0, -1).is_err());
        assert!(time_to_nanos("s", "f", 0, 1_000_000_000).is_err());
        assert!(time_to_nanos("s", "f", i64::MAX, 0).is_err());
        assert_eq!(
            time_to_nanos("s", "f", 18_446_744_073, 709_551_615),
            Ok(u64::MAX)
        );
        assert!(time_to_nanos("s", "f", 18_446_744_073, 709_551_616).is_err());
        assert_eq!(nanos_to_time(u64::MAX), (18_446_744_073, 709_551_615));
    }
}
