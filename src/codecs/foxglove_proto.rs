//! Foxglove well-known schemas in `protobuf` encoding: decoding, encoding, and the
//! `google.protobuf.FileDescriptorSet` schema data that MCAP readers need to decode what we write.

use prost::Message as _;
use prost_types::field_descriptor_proto::{Label, Type};
use prost_types::{DescriptorProto, FieldDescriptorProto, FileDescriptorProto, FileDescriptorSet};

use super::{
    CalibrationMsg, CodecError, CompressedImageMsg, Message, MessageKind, PoseMsg, RawImageMsg,
    TransformMsg, foxglove_schema_name, nanos_to_time, shared_pose_header, time_to_nanos,
    variant_name,
};

// Wire structs mirroring foxglove's .proto files. String fields are declared as `bytes` (the wire
// format is identical) so that invalid UTF-8 is reported with the field name instead of as an
// anonymous prost error.

#[derive(Clone, PartialEq, prost::Message)]
struct WireVector3 {
    #[prost(double, tag = "1")]
    x: f64,
    #[prost(double, tag = "2")]
    y: f64,
    #[prost(double, tag = "3")]
    z: f64,
}

#[derive(Clone, PartialEq, prost::Message)]
struct WireQuaternion {
    #[prost(double, tag = "1")]
    x: f64,
    #[prost(double, tag = "2")]
    y: f64,
    #[prost(double, tag = "3")]
    z: f64,
    #[prost(double, tag = "4")]
    w: f64,
}

#[derive(Clone, PartialEq, prost::Message)]
struct WirePose {
    #[prost(message, optional, tag = "1")]
    position: Option<WireVector3>,
    #[prost(message, optional, tag = "2")]
    orientation: Option<WireQuaternion>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct WireCompressedImage {
    #[prost(message, optional, tag = "1")]
    timestamp: Option<prost_types::Timestamp>,
    #[prost(bytes = "vec", tag = "4")]
    frame_id: Vec<u8>,
    #[prost(bytes = "vec", tag = "2")]
    data: Vec<u8>,
    #[prost(bytes = "vec", tag = "3")]
    format: Vec<u8>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct WireRawImage {
    #[prost(message, optional, tag = "1")]
    timestamp: Option<prost_types::Timestamp>,
    #[prost(bytes = "vec", tag = "7")]
    frame_id: Vec<u8>,
    #[prost(fixed32, tag = "2")]
    width: u32,
    #[prost(fixed32, tag = "3")]
    height: u32,
    #[prost(bytes = "vec", tag = "4")]
    encoding: Vec<u8>,
    #[prost(fixed32, tag = "5")]
    step: u32,
    #[prost(bytes = "vec", tag = "6")]
    data: Vec<u8>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct WirePoseInFrame {
    #[prost(message, optional, tag = "1")]
    timestamp: Option<prost_types::Timestamp>,
    #[prost(bytes = "vec", tag = "2")]
    frame_id: Vec<u8>,
    #[prost(message, optional, tag = "3")]
    pose: Option<WirePose>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct WirePosesInFrame {
    #[prost(message, optional, tag = "1")]
    timestamp: Option<prost_types::Timestamp>,
    #[prost(bytes = "vec", tag = "2")]
    frame_id: Vec<u8>,
    #[prost(message, repeated, tag = "3")]
    poses: Vec<WirePose>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct WireFrameTransform {
    #[prost(message, optional, tag = "1")]
    timestamp: Option<prost_types::Timestamp>,
    #[prost(bytes = "vec", tag = "2")]
    parent_frame_id: Vec<u8>,
    #[prost(bytes = "vec", tag = "3")]
    child_frame_id: Vec<u8>,
    #[prost(message, optional, tag = "4")]
    translation: Option<WireVector3>,
    #[prost(message, optional, tag = "5")]
    rotation: Option<WireQuaternion>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct WireCameraCalibration {
    #[prost(message, optional, tag = "1")]
    timestamp: Option<prost_types::Timestamp>,
    #[prost(bytes = "vec", tag = "9")]
    frame_id: Vec<u8>,
    #[prost(fixed32, tag = "2")]
    width: u32,
    #[prost(fixed32, tag = "3")]
    height: u32,
    #[prost(bytes = "vec", tag = "4")]
    distortion_model: Vec<u8>,
    #[prost(double, repeated, tag = "5")]
    d: Vec<f64>,
    #[prost(double, repeated, tag = "6")]
    k: Vec<f64>,
    #[prost(double, repeated, tag = "7")]
    r: Vec<f64>,
    #[prost(double, repeated, tag = "8")]
    p: Vec<f64>,
}

// ---------------------------------------------------------------------------------------------
// Decoding

/// Decodes a protobuf payload of the Foxglove schema that corresponds to `kind`.
///
/// Following proto3 semantics, absent fields take their defaults (time 0, empty strings, zero
/// vectors). The one exception is an absent orientation/rotation, which decodes as the identity
/// quaternion: an all-zero quaternion is not a rotation and would poison downstream maths.
pub fn decode(kind: MessageKind, data: &[u8]) -> Result<Message, CodecError> {
    let schema = foxglove_schema_name(kind);
    let bad_proto = |e: prost::DecodeError| CodecError::Protobuf {
        schema,
        detail: e.to_string(),
    };
    match kind {
        MessageKind::CompressedImage => {
            let wire = WireCompressedImage::decode(data).map_err(bad_proto)?;
            Ok(Message::CompressedImage(CompressedImageMsg {
                stamp_nanos: stamp(schema, wire.timestamp)?,
                frame_id: utf8(schema, "frame_id", wire.frame_id)?,
                format: utf8(schema, "format", wire.format)?,
                data: wire.data,
            }))
        }
        MessageKind::RawImage => {
            let wire = WireRawImage::decode(data).map_err(bad_proto)?;
            Ok(Message::RawImage(RawImageMsg {
                stamp_nanos: stamp(schema, wire.timestamp)?,
                frame_id: utf8(schema, "frame_id", wire.frame_id)?,
                width: wire.width,
                height: wire.height,
                encoding: utf8(schema, "encoding", wire.encoding)?,
                is_bigendian: false,
                step: wire.step,
                data: wire.data,
            }))
        }
        MessageKind::Pose => {
            let wire = WirePoseInFrame::decode(data).map_err(bad_proto)?;
            let (translation, rotation_xyzw) = pose_parts(wire.pose.as_ref());
            Ok(Message::Pose(PoseMsg {
                stamp_nanos: stamp(schema, wire.timestamp)?,
                frame_id: utf8(schema, "frame_id", wire.frame_id)?,
                translation,
                rotation_xyzw,
            }))
        }
        MessageKind::Poses => {
            let wire = WirePosesInFrame::decode(data).map_err(bad_proto)?;
            let stamp_nanos = stamp(schema, wire.timestamp)?;
            let frame_id = utf8(schema, "frame_id", wire.frame_id)?;
            let poses = wire
                .poses
                .iter()
                .map(|pose| {
                    let (translation, rotation_xyzw) = pose_parts(Some(pose));
                    PoseMsg {
                        stamp_nanos,
                        frame_id: frame_id.clone(),
                        translation,
                        rotation_xyzw,
                    }
                })
                .collect();
            Ok(Message::Poses(poses))
        }
        MessageKind::Transforms => {
            let wire = WireFrameTransform::decode(data).map_err(bad_proto)?;
            Ok(Message::Transforms(vec![TransformMsg {
                stamp_nanos: stamp(schema, wire.timestamp)?,
                parent_frame_id: utf8(schema, "parent_frame_id", wire.parent_frame_id)?,
                child_frame_id: utf8(schema, "child_frame_id", wire.child_frame_id)?,
                translation: vector(wire.translation.as_ref()),
                rotation_xyzw: quaternion(wire.rotation.as_ref()),
            }]))
        }
        MessageKind::Calibration => {
            let wire = WireCameraCalibration::decode(data).map_err(bad_proto)?;
            Ok(Message::Calibration(CalibrationMsg {
                stamp_nanos: stamp(schema, wire.timestamp)?,
                frame_id: utf8(schema, "frame_id", wire.frame_id)?,
                width: wire.width,
                height: wire.height,
                distortion_model: utf8(schema, "distortion_model", wire.distortion_model)?,
                d: wire.d,
                k: fixed_array(schema, "K", wire.k)?,
                r: fixed_array(schema, "R", wire.r)?,
                p: fixed_array(schema, "P", wire.p)?,
            }))
        }
    }
}

fn stamp(
    schema: &'static str,
    timestamp: Option<prost_types::Timestamp>,
) -> Result<u64, CodecError> {
    let timestamp = timestamp.unwrap_or_default();
    time_to_nanos(
        schema,
        "timestamp",
        timestamp.seconds,
        i64::from(timestamp.nanos),
    )
}

fn utf8(schema: &'static str, field: &'static str, bytes: Vec<u8>) -> Result<String, CodecError> {
    String::from_utf8(bytes).map_err(|_| CodecError::InvalidUtf8 { schema, field })
}

fn fixed_array<const N: usize>(
    schema: &'static str,
    field: &'static str,
    values: Vec<f64>,
) -> Result<[f64; N], CodecError> {
    let found = values.len();
    values.try_into().map_err(|_| CodecError::WrongLength {
        schema,
        field,
        expected: N,
        found,
    })
}

fn vector(v: Option<&WireVector3>) -> [f64; 3] {
    v.map_or([0.0; 3], |v| [v.x, v.y, v.z])
}

fn quaternion(q: Option<&WireQuaternion>) -> [f64; 4] {
    q.map_or([0.0, 0.0, 0.0, 1.0], |q| [q.x, q.y, q.z, q.w])
}

fn pose_parts(pose: Option<&WirePose>) -> ([f64; 3], [f64; 4]) {
    (
        vector(pose.and_then(|p| p.position.as_ref())),
        quaternion(pose.and_then(|p| p.orientation.as_ref())),
    )
}

// ---------------------------------------------------------------------------------------------
// Encoding

/// Encodes a message as the protobuf payload of its Foxglove schema (see [`schema`]).
///
/// Fails for `Transforms` holding other than exactly one transform (`foxglove.FrameTransform` is
/// singular) and for `Poses` whose poses disagree on stamp or frame.
pub fn encode(msg: &Message) -> Result<Vec<u8>, CodecError> {
    let schema = foxglove_schema_name(msg.kind());
    let bytes = match msg {
        Message::CompressedImage(m) => WireCompressedImage {
            timestamp: Some(timestamp(m.stamp_nanos)),
            frame_id: m.frame_id.clone().into_bytes(),
            data: m.data.clone(),
            format: m.format.clone().into_bytes(),
        }
        .encode_to_vec(),
        Message::RawImage(m) => WireRawImage {
            timestamp: Some(timestamp(m.stamp_nanos)),
            frame_id: m.frame_id.clone().into_bytes(),
            width: m.width,
            height: m.height,
            encoding: m.encoding.clone().into_bytes(),
            step: m.step,
            data: m.data.clone(),
        }
        .encode_to_vec(),
        Message::Pose(m) => WirePoseInFrame {
            timestamp: Some(timestamp(m.stamp_nanos)),
            frame_id: m.frame_id.clone().into_bytes(),
            pose: Some(wire_pose(m.translation, m.rotation_xyzw)),
        }
        .encode_to_vec(),
        Message::Poses(poses) => {
            let (stamp_nanos, frame_id) = shared_pose_header(schema, poses)?;
            WirePosesInFrame {
                timestamp: Some(timestamp(stamp_nanos)),
                frame_id: frame_id.as_bytes().to_vec(),
                poses: poses
                    .iter()
                    .map(|p| wire_pose(p.translation, p.rotation_xyzw))
                    .collect(),
            }
            .encode_to_vec()
        }
        Message::Transforms(transforms) => match transforms.as_slice() {
            [t] => WireFrameTransform {
                timestamp: Some(timestamp(t.stamp_nanos)),
                parent_frame_id: t.parent_frame_id.clone().into_bytes(),
                child_frame_id: t.child_frame_id.clone().into_bytes(),
                translation: Some(wire_vector(t.translation)),
                rotation: Some(wire_quaternion(t.rotation_xyzw)),
            }
            .encode_to_vec(),
            _ => {
                return Err(CodecError::Unencodable {
                    schema,
                    found: variant_name(msg),
                    detail: format!(
                        "{schema} holds exactly one transform, got {}",
                        transforms.len()
                    ),
                });
            }
        },
        Message::Calibration(m) => WireCameraCalibration {
            timestamp: Some(timestamp(m.stamp_nanos)),
            frame_id: m.frame_id.clone().into_bytes(),
            width: m.width,
            height: m.height,
            distortion_model: m.distortion_model.clone().into_bytes(),
            d: m.d.clone(),
            k: m.k.to_vec(),
            r: m.r.to_vec(),
            p: m.p.to_vec(),
        }
        .encode_to_vec(),
    };
    Ok(bytes)
}

fn timestamp(stamp_nanos: u64) -> prost_types::Timestamp {
    let (sec, nsec) = nanos_to_time(stamp_nanos);
    prost_types::Timestamp {
        // u64::MAX / 1e9 is about 1.8e10, far inside i64; nsec < 1e9 fits i32.
        seconds: i64::try_from(sec).unwrap_or(i64::MAX),
        nanos: i32::try_from(nsec).unwrap_or(0),
    }
}

fn wire_vector([x, y, z]: [f64; 3]) -> WireVector3 {
    WireVector3 { x, y, z }
}

fn wire_quaternion([x, y, z, w]: [f64; 4]) -> WireQuaternion {
    WireQuaternion { x, y, z, w }
}

fn wire_pose(translation: [f64; 3], rotation_xyzw: [f64; 4]) -> WirePose {
    WirePose {
        position: Some(wire_vector(translation)),
        orientation: Some(wire_quaternion(rotation_xyzw)),
    }
}

// ---------------------------------------------------------------------------------------------
// Schema (FileDescriptorSet)

/// The Foxglove schema name for `kind` and a serialized `google.protobuf.FileDescriptorSet`
/// holding its .proto file plus every file it imports, dependencies first (as
/// `protoc --include_imports` orders them), which is what MCAP's protobuf profile expects.
pub fn schema(kind: MessageKind) -> (&'static str, Vec<u8>) {
    let files = match kind {
        MessageKind::CompressedImage => vec![timestamp_file(), compressed_image_file()],
        MessageKind::RawImage => vec![timestamp_file(), raw_image_file()],
        MessageKind::Pose => vec![
            quaternion_file(),
            vector3_file(),
            pose_file(),
            timestamp_file(),
            pose_in_frame_file(),
        ],
        MessageKind::Poses => vec![
            quaternion_file(),
            vector3_file(),
            pose_file(),
            timestamp_file(),
            poses_in_frame_file(),
        ],
        MessageKind::Transforms => vec![
            quaternion_file(),
            timestamp_file(),
            vector3_file(),
            frame_transform_file(),
        ],
        MessageKind::Calibration => vec![timestamp_file(), camera_calibration_file()],
    };
    let set = FileDescriptorSet { file: files };
    (foxglove_schema_name(kind), set.encode_to_vec())
}

/// protoc's json_name: lowerCamelCase of the field name (underscores dropped, next letter upper).
fn json_name(name: &str) -> String {
    let mut out = String::with_capacity(name.len());
    let mut upper_next = false;
    for c in name.chars() {
        if c == '_' {
            upper_next = true;
        } else if upper_next {
            out.extend(c.to_uppercase());
            upper_next = false;
        } else {
            out.push(c);
        }
    }
    out
}

fn scalar(name: &str, number: i32, ty: Type) -> FieldDescriptorProto {
    FieldDescriptorProto {
        name: Some(name.to_string()),
        number: Some(number),
        label: Some(Label::Optional as i32),
        r#type: Some(ty as i32),
        json_name: Some(json_name(name)),
        ..Default::default()
    }
}

fn repeated(name: &str, number: i32, ty: Type) -> FieldDescriptorProto {
    FieldDescriptorProto {
        label: Some(Label::Repeated as i32),
        ..scalar(name, number, ty)
    }
}

fn message_field(name: &str, number: i32, type_name: &str) -> FieldDescriptorProto {
    FieldDescriptorProto {
        type_name: Some(type_name.to_string()),
        ..scalar(name, number, Type::Message)
    }
}

fn repeated_message(name: &str, number: i32, type_name: &str) -> FieldDescriptorProto {
    FieldDescriptorProto {
        label: Some(Label::Repeated as i32),
        ..message_field(name, number, type_name)
    }
}

fn proto3_file(
    path: &str,
    package: &str,
    imports: &[&str],
    message: &str,
    fields: Vec<FieldDescriptorProto>,
) -> FileDescriptorProto {
    FileDescriptorProto {
        name: Some(path.to_string()),
        package: Some(package.to_string()),
        dependency: imports.iter().map(|s| s.to_string()).collect(),
        message_type: vec![DescriptorProto {
            name: Some(message.to_string()),
            field: fields,
            ..Default::default()
        }],
        syntax: Some("proto3".to_string()),
        ..Default::default()
    }
}

const TIMESTAMP_PROTO: &str = "google/protobuf/timestamp.proto";
const TIMESTAMP_TYPE: &str = ".google.protobuf.Timestamp";

fn timestamp_file() -> FileDescriptorProto {
    proto3_file(
        TIMESTAMP_PROTO,
        "google.protobuf",
        &[],
        "Timestamp",
        vec![
            scalar("seconds", 1, Type::Int64),
            scalar("nanos", 2, Type::Int32),
        ],
    )
}

fn vector3_file() -> FileDescriptorProto {
    proto3_file(
        "foxglove/Vector3.proto",
        "foxglove",
        &[],
        "Vector3",
        vec![
            scalar("x", 1, Type::Double),
            scalar("y", 2, Type::Double),
            scalar("z", 3, Type::Double),
        ],
    )
}

fn quaternion_file() -> FileDescriptorProto {
    proto3_file(
        "foxglove/Quaternion.proto",
        "foxglove",
        &[],
        "Quaternion",
        vec![
            scalar("x", 1, Type::Double),
            scalar("y", 2, Type::Double),
            scalar("z", 3, Type::Double),
            scalar("w", 4, Type::Double),
        ],
    )
}

fn pose_file() -> FileDescriptorProto {
    proto3_file(
        "foxglove/Pose.proto",
        "foxglove",
        &["foxglove/Quaternion.proto", "foxglove/Vector3.proto"],
        "Pose",
        vec![
            message_field("position", 1, ".foxglove.Vector3"),
            message_field("orientation", 2, ".foxglove.Quaternion"),
        ],
    )
}

fn compressed_image_file() -> FileDescriptorProto {
    proto3_file(
        "foxglove/CompressedImage.proto",
        "foxglove",
        &[TIMESTAMP_PROTO],
        "CompressedImage",
        vec![
            message_field("timestamp", 1, TIMESTAMP_TYPE),
            scalar("frame_id", 4, Type::String),
            scalar("data", 2, Type::Bytes),
            scalar("format", 3, Type::String),
        ],
    )
}

fn raw_image_file() -> FileDescriptorProto {
    proto3_file(
        "foxglove/RawImage.proto",
        "foxglove",
        &[TIMESTAMP_PROTO],
        "RawImage",
        vec![
            message_field("timestamp", 1, TIMESTAMP_TYPE),
            scalar("frame_id", 7, Type::String),
            scalar("width", 2, Type::Fixed32),
            scalar("height", 3, Type::Fixed32),
            scalar("encoding", 4, Type::String),
            scalar("step", 5, Type::Fixed32),
            scalar("data", 6, Type::Bytes),
        ],
    )
}

fn pose_in_frame_file() -> FileDescriptorProto {
    proto3_file(
        "foxglove/PoseInFrame.proto",
        "foxglove",
        &["foxglove/Pose.proto", TIMESTAMP_PROTO],
        "PoseInFrame",
        vec![
            message_field("timestamp", 1, TIMESTAMP_TYPE),
            scalar("frame_id", 2, Type::String),
            message_field("pose", 3, ".foxglove.Pose"),
        ],
    )
}

fn poses_in_frame_file() -> FileDescriptorProto {
    proto3_file(
        "foxglove/PosesInFrame.proto",
        "foxglove",
        &["foxglove/Pose.proto", TIMESTAMP_PROTO],
        "PosesInFrame",
        vec![
            message_field("timestamp", 1, TIMESTAMP_TYPE),
            scalar("frame_id", 2, Type::String),
            repeated_message("poses", 3, ".foxglove.Pose"),
        ],
    )
}

fn frame_transform_file() -> FileDescriptorProto {
    proto3_file(
        "foxglove/FrameTransform.proto",
        "foxglove",
        &[
            "foxglove/Quaternion.proto",
            TIMESTAMP_PROTO,
            "foxglove/Vector3.proto",
        ],
        "FrameTransform",
        vec![
            message_field("timestamp", 1, TIMESTAMP_TYPE),
            scalar("parent_frame_id", 2, Type::String),
            scalar("child_frame_id", 3, Type::String),
            message_field("translation", 4, ".foxglove.Vector3"),
            message_field("rotation", 5, ".foxglove.Quaternion"),
        ],
    )
}

fn camera_calibration_file() -> FileDescriptorProto {
    proto3_file(
        "foxglove/CameraCalibration.proto",
        "foxglove",
        &[TIMESTAMP_PROTO],
        "CameraCalibration",
        vec![
            message_field("timestamp", 1, TIMESTAMP_TYPE),
            scalar("frame_id", 9, Type::String),
            scalar("width", 2, Type::Fixed32),
            scalar("height", 3, Type::Fixed32),
            scalar("distortion_model", 4, Type::String),
            repeated("D", 5, Type::Double),
            repeated("K", 6, Type::Double),
            repeated("R", 7, Type::Double),
            repeated("P", 8, Type::Double),
        ],
    )
}

#[cfg(test)]
mod tests {
    use super::super::test_fixtures::{assert_never_panics, sample};
    use super::*;

    #[test]
    fn round_trips_every_kind() {
        for kind in MessageKind::ALL {
            let msg = sample(kind);
            let bytes = encode(&msg).expect("encodes");
            assert_eq!(decode(kind, &bytes), Ok(msg), "{kind:?}");
        }
    }

    #[test]
    fn empty_poses_round_trip() {
        let bytes = encode(&Message::Poses(vec![])).expect("encodes");
        assert_eq!(
            decode(MessageKind::Poses, &bytes),
            Ok(Message::Poses(vec![]))
        );
    }

    /// Hand-assembled from the protobuf wire format: tag byte = field_number << 3 | wire_type.
    #[test]
    fn compressed_image_golden_bytes() {
        #[rustfmt::skip]
        let golden: &[u8] = &[
            0x0A, 0x04,             // field 1 (timestamp), LEN, 4 bytes
            0x08, 0x01,             //   seconds = 1 (varint)
            0x10, 0x02,             //   nanos = 2 (varint)
            0x12, 0x02, 0xAA, 0xBB, // field 2 (data), LEN 2
            0x1A, 0x04, b'j', b'p', b'e', b'g', // field 3 (format)
            0x22, 0x03, b'c', b'a', b'm',       // field 4 (frame_id)
        ];
        let msg = Message::CompressedImage(CompressedImageMsg {
            stamp_nanos: 1_000_000_002,
            frame_id: "cam".into(),
            format: "jpeg".into(),
            data: vec![0xAA, 0xBB],
        });
        assert_eq!(encode(&msg).expect("encodes"), golden);
        assert_eq!(decode(MessageKind::CompressedImage, golden), Ok(msg));
    }

    #[test]
    fn raw_image_uses_fixed32_dimensions() {
        #[rustfmt::skip]
        let golden: &[u8] = &[
            0x15, 0x02, 0x00, 0x00, 0x00, // field 2 (width), I32 fixed32 = 2
            0x1D, 0x01, 0x00, 0x00, 0x00, // field 3 (height), I32 fixed32 = 1
            0x22, 0x04, b'm', b'o', b'n', b'o', // field 4 (encoding) "mono"
            0x2D, 0x02, 0x00, 0x00, 0x00, // field 5 (step), I32 fixed32 = 2
            0x32, 0x02, 0x07, 0x09,       // field 6 (data)
            0x3A, 0x01, b'c',             // field 7 (frame_id)
        ];
        let expected = Message::RawImage(RawImageMsg {
            stamp_nanos: 0,
            frame_id: "c".into(),
            width: 2,
            height: 1,
            encoding: "mono".into(),
            is_bigendian: false,
            step: 2,
            data: vec![7, 9],
        });
        assert_eq!(decode(MessageKind::RawImage, golden), Ok(expected));
    }

    #[test]
    fn missing_rotation_decodes_as_identity() {
        // FrameTransform with only child_frame_id = "b" (field 3).
        let bytes = [0x1A, 0x01, b'b'];
        let Ok(Message::Transforms(t)) = decode(MessageKind::Transforms, &bytes) else {
            panic!("expected transforms");
        };
        assert_eq!(t[0].rotation_xyzw, [0.0, 0.0, 0.0, 1.0]);
        assert_eq!(t[0].translation, [0.0; 3]);
    }

    #[test]
    fn errors_name_schema_and_field() {
        // frame_id (field 4) holding invalid UTF-8.
        let err = decode(MessageKind::CompressedImage, &[0x22, 0x01, 0xFF]).unwrap_err();
        assert_eq!(
            err.to_string(),
            "string field `frame_id` of foxglove.CompressedImage is not UTF-8"
        );
        // K with 2 elements (packed doubles, field 6).
        let mut bytes = vec![0x32, 16];
        bytes.extend_from_slice(&1.0f64.to_le_bytes());
        bytes.extend_from_slice(&2.0f64.to_le_bytes());
        let err = decode(MessageKind::Calibration, &bytes).unwrap_err();
        assert_eq!(
            err,
            CodecError::WrongLength {
                schema: "foxglove.CameraCalibration",
                field: "K",
                expected: 9,
                found: 2
            }
        );
        // timestamp.seconds = -1 (varint of two's complement, 10 bytes).
        let mut bytes = vec![0x0A, 11, 0x08];
        bytes.extend_from_slice(&[0xFF; 9]);
        bytes.push(0x01);
        let err = decode(MessageKind::Pose, &bytes).unwrap_err();
        assert!(
            matches!(
                err,
                CodecError::InvalidTime {
                    field: "timestamp",
                    ..
                }
            ),
            "{err}"
        );
        // Truncated length-delimited field.
        let err = decode(MessageKind::RawImage, &[0x32, 0x05, 0x01]).unwrap_err();
        assert!(matches!(
            err,
            CodecError::Protobuf {
                schema: "foxglove.RawImage",
                ..
            }
        ));
    }

    #[test]
    fn transforms_must_hold_exactly_one() {
        let Message::Transforms(one) = sample(MessageKind::Transforms) else {
            unreachable!()
        };
        let two = Message::Transforms([one.clone(), one].concat());
        assert!(matches!(encode(&two), Err(CodecError::Unencodable { .. })));
        assert!(matches!(
            encode(&Message::Transforms(vec![])),
            Err(CodecError::Unencodable { .. })
        ));
    }

    #[test]
    fn poses_with_different_frames_are_unencodable() {
        let Message::Poses(mut poses) = sample(MessageKind::Poses) else {
            unreachable!()
        };
        poses[1].frame_id = "elsewhere".into();
        assert!(matches!(
            encode(&Message::Poses(poses)),
            Err(CodecError::Unencodable { .. })
        ));
    }

    fn field_numbers(file: &FileDescriptorProto) -> Vec<(String, i32, i32)> {
        file.message_type[0]
            .field
            .iter()
            .map(|f| (f.name().to_string(), f.number(), f.r#type))
            .map(|(n, num, ty)| (n, num, ty.unwrap_or(0)))
            .collect()
    }

    #[test]
    #[expect(
        clippy::too_many_lines,
        reason = "one check per Foxglove schema, read top to bottom like the schemas"
    )]
    fn descriptor_sets_decode_and_hold_expected_fields() {
        use std::collections::HashSet;
        type ExpectedFields = &'static [(&'static str, i32, Type)];
        let expected: [(MessageKind, &str, ExpectedFields); 6] = [
            (
                MessageKind::CompressedImage,
                "foxglove/CompressedImage.proto",
                &[
                    ("timestamp", 1, Type::Message),
                    ("frame_id", 4, Type::String),
                    ("data", 2, Type::Bytes),
                    ("format", 3, Type::String),
                ],
            ),
            (
                MessageKind::RawImage,
                "foxglove/RawImage.proto",
                &[
                    ("timestamp", 1, Type::Message),
                    ("frame_id", 7, Type::String),
                    ("width", 2, Type::Fixed32),
                    ("height", 3, Type::Fixed32),
                    ("encoding", 4, Type::String),
                    ("step", 5, Type::Fixed32),
                    ("data", 6, Type::Bytes),
                ],
            ),
            (
                MessageKind::Pose,
                "foxglove/PoseInFrame.proto",
                &[
                    ("timestamp", 1, Type::Message),
                    ("frame_id", 2, Type::String),
                    ("pose", 3, Type::Message),
                ],
            ),
            (
                MessageKind::Poses,
                "foxglove/PosesInFrame.proto",
                &[
                    ("timestamp", 1, Type::Message),
                    ("frame_id", 2, Type::String),
                    ("poses", 3, Type::Message),
                ],
            ),
            (
                MessageKind::Transforms,
                "foxglove/FrameTransform.proto",
                &[
                    ("timestamp", 1, Type::Message),
                    ("parent_frame_id", 2, Type::String),
                    ("child_frame_id", 3, Type::String),
                    ("translation", 4, Type::Message),
                    ("rotation", 5, Type::Message),
                ],
            ),
            (
                MessageKind::Calibration,
                "foxglove/CameraCalibration.proto",
                &[
                    ("timestamp", 1, Type::Message),
                    ("frame_id", 9, Type::String),
                    ("width", 2, Type::Fixed32),
                    ("height", 3, Type::Fixed32),
                    ("distortion_model", 4, Type::String),
                    ("D", 5, Type::Double),
                    ("K", 6, Type::Double),
                    ("R", 7, Type::Double),
                    ("P", 8, Type::Double),
                ],
            ),
        ];
        for (kind, path, fields) in expected {
            let (name, bytes) = schema(kind);
            let set = FileDescriptorSet::decode(bytes.as_slice()).expect("valid descriptor set");
            let main = set.file.last().expect("main file last");
            assert_eq!(main.name(), path);
            assert_eq!(main.package(), "foxglove");
            assert_eq!(main.syntax(), "proto3");
            assert_eq!(
                format!("{}.{}", main.package(), main.message_type[0].name()),
                name
            );
            let want: Vec<(String, i32, i32)> = fields
                .iter()
                .map(|(n, num, ty)| (n.to_string(), *num, *ty as i32))
                .collect();
            assert_eq!(field_numbers(main), want, "{name}");

            // Every import is present, and appears before the file that imports it.
            let mut seen = HashSet::new();
            for file in &set.file {
                for dep in &file.dependency {
                    assert!(seen.contains(dep.as_str()), "{} before {dep}", file.name());
                }
                seen.insert(file.name());
            }
            // Every referenced message type is defined by some file in the set.
            let defined: HashSet<String> = set
                .file
                .iter()
                .flat_map(|f| {
                    f.message_type
                        .iter()
                        .map(move |m| format!(".{}.{}", f.package(), m.name()))
                })
                .collect();
            for file in &set.file {
                for field in &file.message_type[0].field {
                    if let Some(type_name) = &field.type_name {
                        assert!(defined.contains(type_name), "{type_name} undefined");
                    }
                }
            }
        }
        let (_, bytes) = schema(MessageKind::Pose);
        let set = FileDescriptorSet::decode(bytes.as_slice()).expect("valid");
        let vector3 = set
            .file
            .iter()
            .find(|f| f.name() == "foxglove/Vector3.proto")
            .expect("Vector3 included");
        assert_eq!(
            field_numbers(vector3),
            vec![
                ("x".to_string(), 1, Type::Double as i32),
                ("y".to_string(), 2, Type::Double as i32),
                ("z".to_string(), 3, Type::Double as i32)
            ]
        );
        let timestamp = set
            .file
            .iter()
            .find(|f| f.name() == TIMESTAMP_PROTO)
            .expect("timestamp included");
        assert_eq!(timestamp.package(), "google.protobuf");
        assert_eq!(
            field_numbers(timestamp),
            vec![
                ("seconds".to_string(), 1, Type::Int64 as i32),
                ("nanos".to_string(), 2, Type::Int32 as i32)
            ]
        );
    }

    #[test]
    fn garbage_never_panics() {
        for kind in MessageKind::ALL {
            let valid = encode(&sample(kind)).expect("encodes");
            assert_never_panics(&valid, |b| decode(kind, b));
        }
    }
}
