//! Foxglove well-known schemas in `jsonschema`/`json` encoding: decoding, encoding, and the JSON
//! Schema documents written as MCAP schema data. `bytes` fields travel as base64 strings, as
//! Foxglove's JSON convention requires.

use base64::Engine as _;
use base64::engine::general_purpose::STANDARD_PAD_INDIFFERENT as BASE64;
use serde::{Deserialize, Serialize, de::DeserializeOwned};
use serde_json::{Value, json};

use super::{
    CalibrationMsg, CodecError, CompressedImageMsg, Message, MessageKind, PoseMsg, RawImageMsg,
    TransformMsg, foxglove_schema_name, nanos_to_time, shared_pose_header, time_to_nanos,
    variant_name,
};

// Wire structs. Absent fields take defaults, matching the protobuf codec's proto3 semantics, so
// a message means the same whichever Foxglove encoding carried it.

#[derive(Serialize, Deserialize, Default)]
#[serde(default)]
struct JsonTime {
    // Signed so that negative values reach our range check and get a precise error.
    sec: i64,
    nsec: i64,
}

#[derive(Serialize, Deserialize, Default)]
#[serde(default)]
struct JsonVector3 {
    x: f64,
    y: f64,
    z: f64,
}

#[derive(Serialize, Deserialize)]
#[serde(default)]
struct JsonQuaternion {
    x: f64,
    y: f64,
    z: f64,
    w: f64,
}

impl Default for JsonQuaternion {
    /// Identity: an absent rotation must not turn into the non-rotation (0, 0, 0, 0).
    fn default() -> Self {
        JsonQuaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}

#[derive(Serialize, Deserialize, Default)]
#[serde(default)]
struct JsonPose {
    position: JsonVector3,
    orientation: JsonQuaternion,
}

#[derive(Serialize, Deserialize, Default)]
#[serde(default)]
struct JsonCompressedImage {
    timestamp: JsonTime,
    frame_id: String,
    data: String,
    format: String,
}

#[derive(Serialize, Deserialize, Default)]
#[serde(default)]
struct JsonRawImage {
    timestamp: JsonTime,
    frame_id: String,
    width: u32,
    height: u32,
    encoding: String,
    step: u32,
    data: String,
}

#[derive(Serialize, Deserialize, Default)]
#[serde(default)]
struct JsonPoseInFrame {
    timestamp: JsonTime,
    frame_id: String,
    pose: JsonPose,
}

#[derive(Serialize, Deserialize, Default)]
#[serde(default)]
struct JsonPosesInFrame {
    timestamp: JsonTime,
    frame_id: String,
    poses: Vec<JsonPose>,
}

#[derive(Serialize, Deserialize, Default)]
#[serde(default)]
struct JsonFrameTransform {
    timestamp: JsonTime,
    parent_frame_id: String,
    child_frame_id: String,
    translation: JsonVector3,
    rotation: JsonQuaternion,
}

#[derive(Serialize, Deserialize, Default)]
#[serde(default)]
struct JsonCameraCalibration {
    timestamp: JsonTime,
    frame_id: String,
    width: u32,
    height: u32,
    distortion_model: String,
    #[serde(rename = "D")]
    d: Vec<f64>,
    #[serde(rename = "K")]
    k: Vec<f64>,
    #[serde(rename = "R")]
    r: Vec<f64>,
    #[serde(rename = "P")]
    p: Vec<f64>,
}

// ---------------------------------------------------------------------------------------------
// Decoding

/// Decodes a JSON payload of the Foxglove schema that corresponds to `kind`.
pub fn decode(kind: MessageKind, data: &[u8]) -> Result<Message, CodecError> {
    let schema = foxglove_schema_name(kind);
    match kind {
        MessageKind::CompressedImage => {
            let wire: JsonCompressedImage = parse(schema, data)?;
            Ok(Message::CompressedImage(CompressedImageMsg {
                stamp_nanos: stamp(schema, &wire.timestamp)?,
                frame_id: wire.frame_id,
                format: wire.format,
                data: base64_field(schema, "data", &wire.data)?,
            }))
        }
        MessageKind::RawImage => {
            let wire: JsonRawImage = parse(schema, data)?;
            Ok(Message::RawImage(RawImageMsg {
                stamp_nanos: stamp(schema, &wire.timestamp)?,
                frame_id: wire.frame_id,
                width: wire.width,
                height: wire.height,
                encoding: wire.encoding,
                is_bigendian: false,
                step: wire.step,
                data: base64_field(schema, "data", &wire.data)?,
            }))
        }
        MessageKind::Pose => {
            let wire: JsonPoseInFrame = parse(schema, data)?;
            let (translation, rotation_xyzw) = pose_parts(&wire.pose);
            Ok(Message::Pose(PoseMsg {
                stamp_nanos: stamp(schema, &wire.timestamp)?,
                frame_id: wire.frame_id,
                translation,
                rotation_xyzw,
            }))
        }
        MessageKind::Poses => {
            let wire: JsonPosesInFrame = parse(schema, data)?;
            let stamp_nanos = stamp(schema, &wire.timestamp)?;
            let poses = wire
                .poses
                .iter()
                .map(|pose| {
                    let (translation, rotation_xyzw) = pose_parts(pose);
                    PoseMsg {
                        stamp_nanos,
                        frame_id: wire.frame_id.clone(),
                        translation,
                        rotation_xyzw,
                    }
                })
                .collect();
            Ok(Message::Poses(poses))
        }
        MessageKind::Transforms => {
            let wire: JsonFrameTransform = parse(schema, data)?;
            Ok(Message::Transforms(vec![TransformMsg {
                stamp_nanos: stamp(schema, &wire.timestamp)?,
                parent_frame_id: wire.parent_frame_id,
                child_frame_id: wire.child_frame_id,
                translation: vector(&wire.translation),
                rotation_xyzw: quaternion(&wire.rotation),
            }]))
        }
        MessageKind::Calibration => {
            let wire: JsonCameraCalibration = parse(schema, data)?;
            Ok(Message::Calibration(CalibrationMsg {
                stamp_nanos: stamp(schema, &wire.timestamp)?,
                frame_id: wire.frame_id,
                width: wire.width,
                height: wire.height,
                distortion_model: wire.distortion_model,
                d: wire.d,
                k: fixed_array(schema, "K", wire.k)?,
                r: fixed_array(schema, "R", wire.r)?,
                p: fixed_array(schema, "P", wire.p)?,
            }))
        }
    }
}

fn parse<T: DeserializeOwned>(schema: &'static str, data: &[u8]) -> Result<T, CodecError> {
    // serde_json's message names the offending field and position ("invalid type: string \"x\",
    // expected u32 at line 1 column 30"), which is the fact a user needs.
    serde_json::from_slice(data).map_err(|e| CodecError::Json {
        schema,
        detail: e.to_string(),
    })
}

fn stamp(schema: &'static str, time: &JsonTime) -> Result<u64, CodecError> {
    time_to_nanos(schema, "timestamp", time.sec, time.nsec)
}

fn base64_field(
    schema: &'static str,
    field: &'static str,
    text: &str,
) -> Result<Vec<u8>, CodecError> {
    BASE64.decode(text).map_err(|e| CodecError::InvalidBase64 {
        schema,
        field,
        detail: e.to_string(),
    })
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

fn vector(v: &JsonVector3) -> [f64; 3] {
    [v.x, v.y, v.z]
}

fn quaternion(q: &JsonQuaternion) -> [f64; 4] {
    [q.x, q.y, q.z, q.w]
}

fn pose_parts(pose: &JsonPose) -> ([f64; 3], [f64; 4]) {
    (vector(&pose.position), quaternion(&pose.orientation))
}

// ---------------------------------------------------------------------------------------------
// Encoding

/// Encodes a message as a JSON payload of its Foxglove schema (see [`schema`]).
///
/// Fails for `Transforms` holding other than exactly one transform and for `Poses` whose poses
/// disagree on stamp or frame, as in the protobuf codec. Non-finite floats have no JSON spelling;
/// serde_json writes them as `null`, which then fails to decode.
pub fn encode(msg: &Message) -> Result<Vec<u8>, CodecError> {
    let schema = foxglove_schema_name(msg.kind());
    let result = match msg {
        Message::CompressedImage(m) => serde_json::to_vec(&JsonCompressedImage {
            timestamp: json_time(m.stamp_nanos),
            frame_id: m.frame_id.clone(),
            data: BASE64.encode(&m.data),
            format: m.format.clone(),
        }),
        Message::RawImage(m) => serde_json::to_vec(&JsonRawImage {
            timestamp: json_time(m.stamp_nanos),
            frame_id: m.frame_id.clone(),
            width: m.width,
            height: m.height,
            encoding: m.encoding.clone(),
            step: m.step,
            data: BASE64.encode(&m.data),
        }),
        Message::Pose(m) => serde_json::to_vec(&JsonPoseInFrame {
            timestamp: json_time(m.stamp_nanos),
            frame_id: m.frame_id.clone(),
            pose: json_pose(m.translation, m.rotation_xyzw),
        }),
        Message::Poses(poses) => {
            let (stamp_nanos, frame_id) = shared_pose_header(schema, poses)?;
            serde_json::to_vec(&JsonPosesInFrame {
                timestamp: json_time(stamp_nanos),
                frame_id: frame_id.to_string(),
                poses: poses
                    .iter()
                    .map(|p| json_pose(p.translation, p.rotation_xyzw))
                    .collect(),
            })
        }
        Message::Transforms(transforms) => match transforms.as_slice() {
            [t] => serde_json::to_vec(&JsonFrameTransform {
                timestamp: json_time(t.stamp_nanos),
                parent_frame_id: t.parent_frame_id.clone(),
                child_frame_id: t.child_frame_id.clone(),
                translation: json_vector(t.translation),
                rotation: json_quaternion(t.rotation_xyzw),
            }),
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
        Message::Calibration(m) => serde_json::to_vec(&JsonCameraCalibration {
            timestamp: json_time(m.stamp_nanos),
            frame_id: m.frame_id.clone(),
            width: m.width,
            height: m.height,
            distortion_model: m.distortion_model.clone(),
            d: m.d.clone(),
            k: m.k.to_vec(),
            r: m.r.to_vec(),
            p: m.p.to_vec(),
        }),
    };
    // Serializing these plain structs to a Vec cannot fail, but report rather than panic.
    result.map_err(|e| CodecError::Json {
        schema,
        detail: e.to_string(),
    })
}

fn json_time(stamp_nanos: u64) -> JsonTime {
    let (sec, nsec) = nanos_to_time(stamp_nanos);
    JsonTime {
        // u64::MAX / 1e9 is about 1.8e10, far inside i64.
        sec: i64::try_from(sec).unwrap_or(i64::MAX),
        nsec: i64::from(nsec),
    }
}

fn json_vector([x, y, z]: [f64; 3]) -> JsonVector3 {
    JsonVector3 { x, y, z }
}

fn json_quaternion([x, y, z, w]: [f64; 4]) -> JsonQuaternion {
    JsonQuaternion { x, y, z, w }
}

fn json_pose(translation: [f64; 3], rotation_xyzw: [f64; 4]) -> JsonPose {
    JsonPose {
        position: json_vector(translation),
        orientation: json_quaternion(rotation_xyzw),
    }
}

// ---------------------------------------------------------------------------------------------
// Schema (JSON Schema documents)

/// The Foxglove schema name for `kind` and a JSON Schema document describing its JSON messages,
/// shaped like the ones Foxglove publishes (`title` = schema name, `timestamp` as `{sec, nsec}`,
/// `bytes` as base64 strings).
pub fn schema(kind: MessageKind) -> (&'static str, Vec<u8>) {
    let name = foxglove_schema_name(kind);
    let (description, properties) = match kind {
        MessageKind::CompressedImage => (
            "A compressed image",
            json!({
                "timestamp": time_schema("Timestamp of image"),
                "frame_id": string_schema("Frame of reference for the image. The origin of the frame is the optical center of the camera. +x points to the right in the image, +y points down, and +z points into the plane of the image."),
                "data": bytes_schema("Compressed image data"),
                "format": string_schema("Image format, e.g. `jpeg`, `png`, `webp`, `avif`"),
            }),
        ),
        MessageKind::RawImage => (
            "A raw image",
            json!({
                "timestamp": time_schema("Timestamp of image"),
                "frame_id": string_schema("Frame of reference for the image. The origin of the frame is the optical center of the camera. +x points to the right in the image, +y points down, and +z points into the plane of the image."),
                "width": integer_schema("Image width"),
                "height": integer_schema("Image height"),
                "encoding": string_schema("Encoding of the raw image data, e.g. `rgb8`, `mono16`"),
                "step": integer_schema("Byte length of a single row"),
                "data": bytes_schema("Raw image data"),
            }),
        ),
        MessageKind::Pose => (
            "A timestamped pose for an object or reference frame in 3D space",
            json!({
                "timestamp": time_schema("Timestamp of pose"),
                "frame_id": string_schema("Frame of reference for pose position and orientation"),
                "pose": pose_schema("Pose in 3D space"),
            }),
        ),
        MessageKind::Poses => (
            "An array of timestamped poses for an object or reference frame in 3D space",
            json!({
                "timestamp": time_schema("Timestamp of pose"),
                "frame_id": string_schema("Frame of reference for pose position and orientation"),
                "poses": {
                    "type": "array",
                    "items": pose_schema("Pose in 3D space"),
                    "description": "Poses in 3D space",
                },
            }),
        ),
        MessageKind::Transforms => (
            "A transform between two reference frames in 3D space",
            json!({
                "timestamp": time_schema("Timestamp of transform"),
                "parent_frame_id": string_schema("Name of the parent frame"),
                "child_frame_id": string_schema("Name of the child frame"),
                "translation": vector3_schema("Translation component of the transform"),
                "rotation": quaternion_schema("Rotation component of the transform"),
            }),
        ),
        MessageKind::Calibration => (
            "Camera calibration parameters",
            json!({
                "timestamp": time_schema("Timestamp of calibration data"),
                "frame_id": string_schema("Frame of reference for the camera. The origin of the frame is the optical center of the camera. +x points to the right in the image, +y points down, and +z points into the plane of the image."),
                "width": integer_schema("Image width"),
                "height": integer_schema("Image height"),
                "distortion_model": string_schema("Name of distortion model, e.g. `plumb_bob`, `rational_polynomial`, `kannala_brandt`"),
                "D": number_array_schema("Distortion parameters", None),
                "K": number_array_schema("Intrinsic camera matrix (3x3 row-major matrix)", Some(9)),
                "R": number_array_schema("Rectification matrix (stereo cameras only, 3x3 row-major matrix)", Some(9)),
                "P": number_array_schema("Projection/camera matrix (3x4 row-major matrix)", Some(12)),
            }),
        ),
    };
    let document = json!({
        "title": name,
        "description": description,
        "$comment": "Written by dmdflow after the published Foxglove schema",
        "type": "object",
        "properties": properties,
    });
    (name, document.to_string().into_bytes())
}

fn time_schema(description: &str) -> Value {
    json!({
        "type": "object",
        "title": "time",
        "properties": {
            "sec": { "type": "integer", "minimum": 0 },
            "nsec": { "type": "integer", "minimum": 0, "maximum": 999_999_999 },
        },
        "description": description,
    })
}

fn string_schema(description: &str) -> Value {
    json!({ "type": "string", "description": description })
}

fn bytes_schema(description: &str) -> Value {
    json!({ "type": "string", "contentEncoding": "base64", "description": description })
}

fn integer_schema(description: &str) -> Value {
    json!({ "type": "integer", "minimum": 0, "description": description })
}

fn number_schema(description: &str) -> Value {
    json!({ "type": "number", "description": description })
}

fn number_array_schema(description: &str, exact_len: Option<usize>) -> Value {
    let mut schema = json!({
        "type": "array",
        "items": { "type": "number" },
        "description": description,
    });
    if let (Some(len), Some(object)) = (exact_len, schema.as_object_mut()) {
        object.insert("minItems".into(), json!(len));
        object.insert("maxItems".into(), json!(len));
    }
    schema
}

fn vector3_schema(description: &str) -> Value {
    json!({
        "title": "foxglove.Vector3",
        "description": description,
        "type": "object",
        "properties": {
            "x": number_schema("x coordinate length"),
            "y": number_schema("y coordinate length"),
            "z": number_schema("z coordinate length"),
        },
    })
}

fn quaternion_schema(description: &str) -> Value {
    json!({
        "title": "foxglove.Quaternion",
        "description": description,
        "type": "object",
        "properties": {
            "x": number_schema("x value"),
            "y": number_schema("y value"),
            "z": number_schema("z value"),
            "w": number_schema("w value"),
        },
    })
}

fn pose_schema(description: &str) -> Value {
    json!({
        "title": "foxglove.Pose",
        "description": description,
        "type": "object",
        "properties": {
            "position": vector3_schema("Point denoting position in 3D space"),
            "orientation": quaternion_schema("Quaternion denoting orientation in 3D space"),
        },
    })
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
    fn compressed_image_wire_shape() {
        let msg = Message::CompressedImage(CompressedImageMsg {
            stamp_nanos: 5_000_000_007,
            frame_id: "cam".into(),
            format: "png".into(),
            data: b"hi!".to_vec(),
        });
        let value: Value =
            serde_json::from_slice(&encode(&msg).expect("encodes")).expect("valid JSON");
        assert_eq!(
            value,
            json!({
                "timestamp": { "sec": 5, "nsec": 7 },
                "frame_id": "cam",
                "data": "aGkh",
                "format": "png",
            })
        );
    }

    #[test]
    fn decodes_hand_written_json() {
        let text = br#"{"timestamp":{"sec":1,"nsec":500},"frame_id":"odom",
            "pose":{"position":{"x":1,"y":2,"z":3},"orientation":{"x":0,"y":0,"z":0,"w":1}}}"#;
        assert_eq!(
            decode(MessageKind::Pose, text),
            Ok(Message::Pose(PoseMsg {
                stamp_nanos: 1_000_000_500,
                frame_id: "odom".into(),
                translation: [1.0, 2.0, 3.0],
                rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
            }))
        );
        // Unpadded base64 is accepted too: some writers drop the padding.
        let text =
            br#"{"timestamp":{"sec":0,"nsec":0},"frame_id":"","format":"jpeg","data":"aGk"}"#;
        let Ok(Message::CompressedImage(img)) = decode(MessageKind::CompressedImage, text) else {
            panic!("expected image");
        };
        assert_eq!(img.data, b"hi");
    }

    #[test]
    fn errors_name_schema_and_field() {
        let text = br#"{"timestamp":{"sec":1,"nsec":0},"data":"not base64!!","format":"jpeg"}"#;
        let err = decode(MessageKind::CompressedImage, text).unwrap_err();
        assert!(
            err.to_string()
                .starts_with("invalid base64 in field `data` of foxglove.CompressedImage"),
            "{err}"
        );
        let text = br#"{"timestamp":{"sec":-3,"nsec":0}}"#;
        let err = decode(MessageKind::RawImage, text).unwrap_err();
        assert!(matches!(
            err,
            CodecError::InvalidTime {
                schema: "foxglove.RawImage",
                ..
            }
        ));
        let text = br#"{"timestamp":{"sec":1,"nsec":1000000000}}"#;
        assert!(matches!(
            decode(MessageKind::RawImage, text),
            Err(CodecError::InvalidTime { .. })
        ));
        let text = br#"{"width":-1}"#;
        let err = decode(MessageKind::RawImage, text).unwrap_err();
        assert!(matches!(err, CodecError::Json { .. }), "{err}");
        let text = br#"{"K":[1,2,3]}"#;
        assert_eq!(
            decode(MessageKind::Calibration, text),
            Err(CodecError::WrongLength {
                schema: "foxglove.CameraCalibration",
                field: "K",
                expected: 9,
                found: 3
            })
        );
    }

    #[test]
    fn schemas_are_json_schema_documents() {
        for kind in MessageKind::ALL {
            let (name, bytes) = schema(kind);
            let doc: Value = serde_json::from_slice(&bytes).expect("valid JSON");
            assert_eq!(doc["title"], name);
            assert_eq!(doc["type"], "object");
            assert_eq!(
                doc["properties"]["timestamp"]["properties"]["nsec"]["type"],
                "integer"
            );
            // Every top-level key we write is declared by the schema.
            let encoded: Value =
                serde_json::from_slice(&encode(&sample(kind)).expect("encodes")).expect("JSON");
            for key in encoded.as_object().expect("object").keys() {
                assert!(doc["properties"].get(key).is_some(), "{name} lacks {key}");
            }
        }
        let (_, bytes) = schema(MessageKind::CompressedImage);
        let doc: Value = serde_json::from_slice(&bytes).expect("valid JSON");
        assert_eq!(doc["properties"]["data"]["contentEncoding"], "base64");
    }

    #[test]
    fn garbage_never_panics() {
        for kind in MessageKind::ALL {
            let valid = encode(&sample(kind)).expect("encodes");
            assert_never_panics(&valid, |b| decode(kind, b));
        }
    }
}
