//! ROS 2 messages in `cdr` encoding as rosbag2 records them (XCDR1 plain CDR behind a 4-byte
//! encapsulation header, either byte order), plus the `ros2msg` schema text rosbag2 writes.

use super::{
    CalibrationMsg, CodecError, CompressedImageMsg, Message, MessageKind, PoseMsg, RawImageMsg,
    TransformMsg, nanos_to_time, ros2_schema_name, shared_pose_header, time_to_nanos,
};

/// Length of the encapsulation header; CDR alignment is measured from its end, not from byte 0.
const HEADER_LEN: usize = 4;
/// Encapsulation kinds (big-endian u16 in bytes 0..2) for plain XCDR1 CDR.
const CDR_BE: u16 = 0x0000;
const CDR_LE: u16 = 0x0001;

/// Zero bytes needed before a primitive of `size` bytes (1, 4 or 8) starting at absolute byte
/// `pos`, so that it sits on a multiple of `size` counted from the end of the header.
fn padding_before(pos: usize, size: usize) -> usize {
    let relative = pos.saturating_sub(HEADER_LEN);
    // `relative % size < size`, so the subtraction cannot underflow; sizes are non-zero constants.
    (size - relative % size) % size
}

// ---------------------------------------------------------------------------------------------
// Reading

/// Bounds-checked cursor over a CDR payload; every read reports the field it was reading.
struct CdrReader<'a> {
    data: &'a [u8],
    pos: usize,
    big_endian: bool,
    schema: &'static str,
}

impl<'a> CdrReader<'a> {
    fn new(schema: &'static str, data: &'a [u8]) -> Result<Self, CodecError> {
        let mut reader = CdrReader {
            data,
            pos: 0,
            big_endian: false,
            schema,
        };
        let header = reader.take("encapsulation header", HEADER_LEN)?;
        let kind = match header {
            [a, b, _, _] => u16::from_be_bytes([*a, *b]),
            _ => u16::MAX,
        };
        reader.big_endian = match kind {
            CDR_BE => true,
            CDR_LE => false,
            found => return Err(CodecError::UnsupportedEncapsulation { schema, found }),
        };
        Ok(reader)
    }

    fn remaining(&self) -> usize {
        self.data.len().saturating_sub(self.pos)
    }

    fn take(&mut self, field: &'static str, len: usize) -> Result<&'a [u8], CodecError> {
        let truncated = CodecError::Truncated {
            schema: self.schema,
            field,
            offset: self.pos,
            needed: len,
            remaining: self.remaining(),
        };
        let end = self.pos.checked_add(len).ok_or(truncated.clone())?;
        let bytes = self.data.get(self.pos..end).ok_or(truncated)?;
        self.pos = end;
        Ok(bytes)
    }

    /// Skips the padding that puts the next `size`-byte primitive on a multiple of `size`
    /// counted from the end of the encapsulation header, then takes `size * count` bytes.
    fn take_aligned(
        &mut self,
        field: &'static str,
        size: usize,
        count: usize,
    ) -> Result<&'a [u8], CodecError> {
        let padding = padding_before(self.pos, size);
        let body = size.checked_mul(count).ok_or(CodecError::Truncated {
            schema: self.schema,
            field,
            offset: self.pos,
            needed: usize::MAX,
            remaining: self.remaining(),
        })?;
        if padding.saturating_add(body) > self.remaining() {
            // Report the need including padding, since that is what the bytes must hold.
            return Err(CodecError::Truncated {
                schema: self.schema,
                field,
                offset: self.pos,
                needed: padding.saturating_add(body),
                remaining: self.remaining(),
            });
        }
        self.take(field, padding)?;
        self.take(field, body)
    }

    fn array<const N: usize>(&mut self, field: &'static str) -> Result<[u8; N], CodecError> {
        let bytes = self.take_aligned(field, N, 1)?;
        let mut out = [0u8; N];
        out.copy_from_slice(bytes);
        Ok(out)
    }

    fn u8(&mut self, field: &'static str) -> Result<u8, CodecError> {
        let [b] = self.array::<1>(field)?;
        Ok(b)
    }

    fn u32(&mut self, field: &'static str) -> Result<u32, CodecError> {
        let bytes = self.array::<4>(field)?;
        Ok(if self.big_endian {
            u32::from_be_bytes(bytes)
        } else {
            u32::from_le_bytes(bytes)
        })
    }

    fn i32(&mut self, field: &'static str) -> Result<i32, CodecError> {
        let bytes = self.array::<4>(field)?;
        Ok(if self.big_endian {
            i32::from_be_bytes(bytes)
        } else {
            i32::from_le_bytes(bytes)
        })
    }

    /// Sequence/string length prefix, as usize.
    fn length(&mut self, field: &'static str) -> Result<usize, CodecError> {
        // u32 always fits usize on the 32- and 64-bit targets we build for.
        Ok(usize::try_from(self.u32(field)?).unwrap_or(usize::MAX))
    }

    /// CDR string: u32 length counting the NUL terminator, the bytes, then NUL.
    fn string(&mut self, field: &'static str) -> Result<String, CodecError> {
        let len = self.length(field)?;
        let bytes = self.take(field, len)?;
        // Length 0 (no terminator) is out of spec but written by some tools for "".
        let text = bytes.strip_suffix(&[0]).unwrap_or(bytes);
        String::from_utf8(text.to_vec()).map_err(|_| CodecError::InvalidUtf8 {
            schema: self.schema,
            field,
        })
    }

    fn byte_sequence(&mut self, field: &'static str) -> Result<Vec<u8>, CodecError> {
        let len = self.length(field)?;
        Ok(self.take(field, len)?.to_vec())
    }

    fn f64_sequence(&mut self, field: &'static str) -> Result<Vec<f64>, CodecError> {
        let count = self.length(field)?;
        if count == 0 {
            return Ok(Vec::new());
        }
        // Checking the whole extent first keeps a garbage count from driving a huge allocation.
        let bytes = self.take_aligned(field, 8, count)?;
        Ok(bytes.chunks_exact(8).map(|c| self.f64_from(c)).collect())
    }

    fn f64_array<const N: usize>(&mut self, field: &'static str) -> Result<[f64; N], CodecError> {
        let bytes = self.take_aligned(field, 8, N)?;
        let mut out = [0.0; N];
        for (slot, chunk) in out.iter_mut().zip(bytes.chunks_exact(8)) {
            *slot = self.f64_from(chunk);
        }
        Ok(out)
    }

    fn f64_from(&self, chunk: &[u8]) -> f64 {
        let mut bytes = [0u8; 8];
        bytes.copy_from_slice(chunk);
        if self.big_endian {
            f64::from_be_bytes(bytes)
        } else {
            f64::from_le_bytes(bytes)
        }
    }

    /// std_msgs/Header: (stamp nanos, frame_id).
    fn header(&mut self) -> Result<(u64, String), CodecError> {
        let sec = self.i32("header.stamp.sec")?;
        let nanosec = self.u32("header.stamp.nanosec")?;
        let stamp = time_to_nanos(
            self.schema,
            "header.stamp",
            i64::from(sec),
            i64::from(nanosec),
        )?;
        Ok((stamp, self.string("header.frame_id")?))
    }

    fn vector3(&mut self, field: &'static str) -> Result<[f64; 3], CodecError> {
        self.f64_array::<3>(field)
    }

    fn quaternion(&mut self, field: &'static str) -> Result<[f64; 4], CodecError> {
        self.f64_array::<4>(field)
    }
}

/// `sensor_msgs/msg/Image`'s fields after the encapsulation.
fn raw_image(r: &mut CdrReader) -> Result<Message, CodecError> {
    let (stamp_nanos, frame_id) = r.header()?;
    let height = r.u32("height")?;
    let width = r.u32("width")?;
    let encoding = r.string("encoding")?;
    // Describes the pixel words inside `data` (depth), not the CDR encapsulation.
    let is_bigendian = r.u8("is_bigendian")? != 0;
    let step = r.u32("step")?;
    Ok(Message::RawImage(RawImageMsg {
        stamp_nanos,
        frame_id,
        width,
        height,
        encoding,
        is_bigendian,
        step,
        data: r.byte_sequence("data")?,
    }))
}

/// Decodes a CDR payload of the ROS 2 message type that corresponds to `kind`. Bytes after the
/// last field are ignored (writers may leave alignment padding there).
pub fn decode(kind: MessageKind, data: &[u8]) -> Result<Message, CodecError> {
    let schema = ros2_schema_name(kind);
    let mut r = CdrReader::new(schema, data)?;
    match kind {
        MessageKind::CompressedImage => {
            let (stamp_nanos, frame_id) = r.header()?;
            Ok(Message::CompressedImage(CompressedImageMsg {
                stamp_nanos,
                frame_id,
                format: r.string("format")?,
                data: r.byte_sequence("data")?,
            }))
        }
        MessageKind::RawImage => raw_image(&mut r),
        MessageKind::Pose => {
            let (stamp_nanos, frame_id) = r.header()?;
            Ok(Message::Pose(PoseMsg {
                stamp_nanos,
                frame_id,
                translation: r.vector3("pose.position")?,
                rotation_xyzw: r.quaternion("pose.orientation")?,
            }))
        }
        MessageKind::Poses => {
            let (stamp_nanos, frame_id) = r.header()?;
            let count = r.length("poses")?;
            let mut poses = Vec::new();
            for _ in 0..count {
                poses.push(PoseMsg {
                    stamp_nanos,
                    frame_id: frame_id.clone(),
                    translation: r.vector3("poses[].position")?,
                    rotation_xyzw: r.quaternion("poses[].orientation")?,
                });
            }
            Ok(Message::Poses(poses))
        }
        MessageKind::Transforms => {
            let count = r.length("transforms")?;
            let mut transforms = Vec::new();
            for _ in 0..count {
                let (stamp_nanos, parent_frame_id) = r.header()?;
                transforms.push(TransformMsg {
                    stamp_nanos,
                    parent_frame_id,
                    child_frame_id: r.string("transforms[].child_frame_id")?,
                    translation: r.vector3("transforms[].transform.translation")?,
                    rotation_xyzw: r.quaternion("transforms[].transform.rotation")?,
                });
            }
            Ok(Message::Transforms(transforms))
        }
        MessageKind::Calibration => {
            let (stamp_nanos, frame_id) = r.header()?;
            let height = r.u32("height")?;
            let width = r.u32("width")?;
            let distortion_model = r.string("distortion_model")?;
            let d = r.f64_sequence("d")?;
            let k = r.f64_array::<9>("k")?;
            let rect = r.f64_array::<9>("r")?;
            let p = r.f64_array::<12>("p")?;
            // Read (and so validate the presence of) the trailing fields we do not model.
            for field in [
                "binning_x",
                "binning_y",
                "roi.x_offset",
                "roi.y_offset",
                "roi.height",
                "roi.width",
            ] {
                r.u32(field)?;
            }
            r.u8("roi.do_rectify")?;
            Ok(Message::Calibration(CalibrationMsg {
                stamp_nanos,
                frame_id,
                width,
                height,
                distortion_model,
                d,
                k,
                r: rect,
                p,
            }))
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Writing

/// CDR payload builder; alignment, like the reader's, is relative to the end of the header.
struct CdrWriter {
    buf: Vec<u8>,
    big_endian: bool,
}

impl CdrWriter {
    fn new(big_endian: bool) -> Self {
        let kind = if big_endian { CDR_BE } else { CDR_LE };
        let mut buf = Vec::with_capacity(64);
        buf.extend_from_slice(&kind.to_be_bytes());
        // Options: zero, as rosbag2 writes.
        buf.extend_from_slice(&[0, 0]);
        CdrWriter { buf, big_endian }
    }

    fn align(&mut self, size: usize) {
        let padded_len = self.buf.len() + padding_before(self.buf.len(), size);
        self.buf.resize(padded_len, 0);
    }

    fn u8(&mut self, value: u8) {
        self.buf.push(value);
    }

    fn u32(&mut self, value: u32) {
        self.align(4);
        let bytes = if self.big_endian {
            value.to_be_bytes()
        } else {
            value.to_le_bytes()
        };
        self.buf.extend_from_slice(&bytes);
    }

    fn i32(&mut self, value: i32) {
        self.u32(u32::from_ne_bytes(value.to_ne_bytes()));
    }

    fn f64(&mut self, value: f64) {
        self.align(8);
        let bytes = if self.big_endian {
            value.to_be_bytes()
        } else {
            value.to_le_bytes()
        };
        self.buf.extend_from_slice(&bytes);
    }

    fn f64s(&mut self, values: &[f64]) {
        for v in values {
            self.f64(*v);
        }
    }

    /// Sequence lengths are u32 on the wire; larger payloads cannot be expressed in CDR.
    fn length(&mut self, schema: &'static str, field: &str, len: usize) -> Result<(), CodecError> {
        let len = u32::try_from(len).map_err(|_| CodecError::Unencodable {
            schema,
            found: "sequence",
            detail: format!("field `{field}` has {len} elements, more than CDR's u32 length"),
        })?;
        self.u32(len);
        Ok(())
    }

    fn string(&mut self, schema: &'static str, field: &str, text: &str) -> Result<(), CodecError> {
        self.length(schema, field, text.len().saturating_add(1))?;
        self.buf.extend_from_slice(text.as_bytes());
        self.buf.push(0);
        Ok(())
    }

    fn bytes(&mut self, schema: &'static str, field: &str, data: &[u8]) -> Result<(), CodecError> {
        self.length(schema, field, data.len())?;
        self.buf.extend_from_slice(data);
        Ok(())
    }

    fn header(
        &mut self,
        schema: &'static str,
        stamp_nanos: u64,
        frame_id: &str,
    ) -> Result<(), CodecError> {
        let (sec, nanosec) = nanos_to_time(stamp_nanos);
        // builtin_interfaces/Time has int32 seconds: stamps past 2038-01-19 do not fit.
        let sec = i32::try_from(sec).map_err(|_| CodecError::InvalidTime {
            schema,
            field: "header.stamp",
            detail: format!("{sec} s does not fit builtin_interfaces/Time's int32 sec"),
        })?;
        self.i32(sec);
        self.u32(nanosec);
        self.string(schema, "header.frame_id", frame_id)
    }
}

/// Encodes a message as a little-endian CDR payload of its ROS 2 type (see [`schema`]).
/// `Poses` becomes `geometry_msgs/msg/PoseArray`, so its poses must share stamp and frame.
pub fn encode(msg: &Message) -> Result<Vec<u8>, CodecError> {
    encode_with_byte_order(msg, false)
}

fn encode_with_byte_order(msg: &Message, big_endian: bool) -> Result<Vec<u8>, CodecError> {
    let schema = ros2_schema_name(msg.kind());
    let mut w = CdrWriter::new(big_endian);
    match msg {
        Message::CompressedImage(m) => {
            w.header(schema, m.stamp_nanos, &m.frame_id)?;
            w.string(schema, "format", &m.format)?;
            w.bytes(schema, "data", &m.data)?;
        }
        Message::RawImage(m) => {
            w.header(schema, m.stamp_nanos, &m.frame_id)?;
            w.u32(m.height);
            w.u32(m.width);
            w.string(schema, "encoding", &m.encoding)?;
            w.u8(u8::from(m.is_bigendian));
            w.u32(m.step);
            w.bytes(schema, "data", &m.data)?;
        }
        Message::Pose(m) => {
            w.header(schema, m.stamp_nanos, &m.frame_id)?;
            w.f64s(&m.translation);
            w.f64s(&m.rotation_xyzw);
        }
        Message::Poses(poses) => {
            let (stamp_nanos, frame_id) = shared_pose_header(schema, poses)?;
            w.header(schema, stamp_nanos, frame_id)?;
            w.length(schema, "poses", poses.len())?;
            for pose in poses {
                w.f64s(&pose.translation);
                w.f64s(&pose.rotation_xyzw);
            }
        }
        Message::Transforms(transforms) => {
            w.length(schema, "transforms", transforms.len())?;
            for t in transforms {
                w.header(schema, t.stamp_nanos, &t.parent_frame_id)?;
                w.string(schema, "child_frame_id", &t.child_frame_id)?;
                w.f64s(&t.translation);
                w.f64s(&t.rotation_xyzw);
            }
        }
        Message::Calibration(m) => {
            w.header(schema, m.stamp_nanos, &m.frame_id)?;
            w.u32(m.height);
            w.u32(m.width);
            w.string(schema, "distortion_model", &m.distortion_model)?;
            w.length(schema, "d", m.d.len())?;
            w.f64s(&m.d);
            w.f64s(&m.k);
            w.f64s(&m.r);
            w.f64s(&m.p);
            // binning_x, binning_y, roi {x_offset, y_offset, height, width}: not modelled.
            for _ in 0..6 {
                w.u32(0);
            }
            w.u8(0); // roi.do_rectify = false
        }
    }
    Ok(w.buf)
}

// ---------------------------------------------------------------------------------------------
// Schema (ros2msg text)

const TIME_MSG: &str = "int32 sec\nuint32 nanosec";
const HEADER_MSG: &str = "builtin_interfaces/Time stamp\nstring frame_id";
const POINT_MSG: &str = "float64 x\nfloat64 y\nfloat64 z";
const VECTOR3_MSG: &str = "float64 x\nfloat64 y\nfloat64 z";
// ROS 2's Quaternion.msg declares identity defaults.
const QUATERNION_MSG: &str = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1";
const POSE_MSG: &str = "Point position\nQuaternion orientation";
const TRANSFORM_MSG: &str = "Vector3 translation\nQuaternion rotation";
const TRANSFORM_STAMPED_MSG: &str =
    "std_msgs/Header header\nstring child_frame_id\nTransform transform";
const ROI_MSG: &str =
    "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify";

const COMPRESSED_IMAGE_MSG: &str = "std_msgs/Header header\nstring format\nuint8[] data";
const IMAGE_MSG: &str = "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data";
const POSE_STAMPED_MSG: &str = "std_msgs/Header header\nPose pose";
const POSE_ARRAY_MSG: &str = "std_msgs/Header header\nPose[] poses";
const TF_MESSAGE_MSG: &str = "geometry_msgs/TransformStamped[] transforms";
const CAMERA_INFO_MSG: &str = "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nRegionOfInterest roi";

const HEADER_DEPS: [(&str, &str); 2] = [
    ("std_msgs/Header", HEADER_MSG),
    ("builtin_interfaces/Time", TIME_MSG),
];
const POSE_DEPS: [(&str, &str); 3] = [
    ("geometry_msgs/Pose", POSE_MSG),
    ("geometry_msgs/Point", POINT_MSG),
    ("geometry_msgs/Quaternion", QUATERNION_MSG),
];

/// PoseStamped and PoseArray both reference Header first, then Pose.
fn header_then_pose_deps() -> Vec<(&'static str, &'static str)> {
    HEADER_DEPS
        .iter()
        .chain(POSE_DEPS.iter())
        .copied()
        .collect()
}

/// The 80 `=` characters rosbag2 puts between concatenated definitions.
const SEPARATOR: &str =
    "================================================================================";

/// Joins a main definition and its dependencies (depth-first, each once) the way rosbag2 does.
fn concatenate(main: &str, deps: &[(&str, &str)]) -> Vec<u8> {
    let mut text = main.to_string();
    for (name, definition) in deps {
        text.push_str(&format!("\n{SEPARATOR}\nMSG: {name}\n{definition}"));
    }
    text.push('\n');
    text.into_bytes()
}

/// The canonical ROS 2 type name for `kind` and its `ros2msg` schema text, with dependent
/// definitions appended after separator lines and `MSG: pkg/Type` headers, comments omitted.
pub fn schema(kind: MessageKind) -> (&'static str, Vec<u8>) {
    let text = match kind {
        MessageKind::CompressedImage => concatenate(COMPRESSED_IMAGE_MSG, &HEADER_DEPS),
        MessageKind::RawImage => concatenate(IMAGE_MSG, &HEADER_DEPS),
        MessageKind::Pose => concatenate(POSE_STAMPED_MSG, &header_then_pose_deps()),
        MessageKind::Poses => concatenate(POSE_ARRAY_MSG, &header_then_pose_deps()),
        MessageKind::Transforms => concatenate(
            TF_MESSAGE_MSG,
            &[
                ("geometry_msgs/TransformStamped", TRANSFORM_STAMPED_MSG),
                ("std_msgs/Header", HEADER_MSG),
                ("builtin_interfaces/Time", TIME_MSG),
                ("geometry_msgs/Transform", TRANSFORM_MSG),
                ("geometry_msgs/Vector3", VECTOR3_MSG),
                ("geometry_msgs/Quaternion", QUATERNION_MSG),
            ],
        ),
        MessageKind::Calibration => concatenate(
            CAMERA_INFO_MSG,
            &[
                ("std_msgs/Header", HEADER_MSG),
                ("builtin_interfaces/Time", TIME_MSG),
                ("sensor_msgs/RegionOfInterest", ROI_MSG),
            ],
        ),
    };
    (ros2_schema_name(kind), text)
}

#[cfg(test)]
mod tests {
    use super::super::test_fixtures::{assert_never_panics, sample};
    use super::super::{codec_for, ros2_name_matches};
    use super::*;

    #[test]
    fn round_trips_every_kind_in_both_byte_orders() {
        for kind in MessageKind::ALL {
            let msg = sample(kind);
            let le = encode(&msg).expect("encodes");
            assert_eq!(le.get(..4), Some(&[0x00, 0x01, 0x00, 0x00][..]));
            assert_eq!(decode(kind, &le), Ok(msg.clone()), "{kind:?} LE");
            let be = encode_with_byte_order(&msg, true).expect("encodes");
            assert_eq!(be.get(..4), Some(&[0x00, 0x00, 0x00, 0x00][..]));
            assert_eq!(decode(kind, &be), Ok(msg), "{kind:?} BE");
        }
    }

    #[test]
    fn several_transforms_round_trip() {
        let Message::Transforms(one) = sample(MessageKind::Transforms) else {
            unreachable!()
        };
        let mut second = one[0].clone();
        second.child_frame_id = "camera".into();
        second.stamp_nanos = 42;
        let msg = Message::Transforms(vec![one[0].clone(), second]);
        let bytes = encode(&msg).expect("encodes");
        assert_eq!(decode(MessageKind::Transforms, &bytes), Ok(msg));
    }

    /// geometry_msgs/PoseStamped worked out by hand: a 5-byte string forces 7 padding bytes
    /// before the first float64, whose offset must be a multiple of 8 counted from byte 4.
    #[test]
    fn pose_stamped_golden_bytes_little_endian() {
        #[rustfmt::skip]
        let golden: Vec<u8> = [
            &[0x00, 0x01, 0x00, 0x00][..],          // CDR_LE, options 0
            &[0x01, 0x00, 0x00, 0x00],              // rel 0: stamp.sec = 1
            &[0x02, 0x00, 0x00, 0x00],              // rel 4: stamp.nanosec = 2
            &[0x05, 0x00, 0x00, 0x00],              // rel 8: frame_id length 5 (with NUL)
            b"base\0",                              // rel 12..17
            &[0; 7],                                // rel 17..24: pad to 8
            &[0, 0, 0, 0, 0, 0, 0xF0, 0x3F],        // rel 24: position.x = 1.0
            &[0, 0, 0, 0, 0, 0, 0x00, 0x40],        // position.y = 2.0
            &[0, 0, 0, 0, 0, 0, 0x08, 0x40],        // position.z = 3.0
            &[0; 24],                               // orientation x, y, z = 0.0
            &[0, 0, 0, 0, 0, 0, 0xF0, 0x3F],        // orientation.w = 1.0
        ]
        .concat();
        let msg = Message::Pose(PoseMsg {
            stamp_nanos: 1_000_000_002,
            frame_id: "base".into(),
            translation: [1.0, 2.0, 3.0],
            rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
        });
        assert_eq!(golden.len(), 84);
        assert_eq!(encode(&msg).expect("encodes"), golden);
        assert_eq!(decode(MessageKind::Pose, &golden), Ok(msg));
    }

    #[test]
    fn compressed_image_golden_bytes_big_endian() {
        #[rustfmt::skip]
        let golden: Vec<u8> = [
            &[0x00, 0x00, 0x00, 0x00][..],  // CDR_BE
            &[0x00, 0x00, 0x00, 0x07],      // stamp.sec = 7
            &[0x00, 0x00, 0x01, 0x00],      // stamp.nanosec = 256
            &[0x00, 0x00, 0x00, 0x02],      // frame_id length 2
            b"c\0",                         // rel 12..14
            &[0, 0],                        // pad to 4
            &[0x00, 0x00, 0x00, 0x04],      // rel 16: format length 4
            b"png\0",
            &[0x00, 0x00, 0x00, 0x03],      // rel 24: data length 3
            &[0x01, 0x02, 0x03],
        ]
        .concat();
        let expected = Message::CompressedImage(CompressedImageMsg {
            stamp_nanos: 7_000_000_256,
            frame_id: "c".into(),
            format: "png".into(),
            data: vec![1, 2, 3],
        });
        assert_eq!(
            decode(MessageKind::CompressedImage, &golden),
            Ok(expected.clone())
        );
        assert_eq!(
            encode_with_byte_order(&expected, true).expect("encodes"),
            golden
        );
    }

    #[test]
    fn camera_info_layout_is_aligned() {
        // Empty d and an odd-length distortion model exercise padding before k.
        let Message::Calibration(mut cal) = sample(MessageKind::Calibration) else {
            unreachable!()
        };
        cal.d.clear();
        cal.distortion_model = "ab".into();
        cal.frame_id = "x".into();
        let bytes = encode(&Message::Calibration(cal.clone())).expect("encodes");
        // rel: sec 0, nsec 4, frame len 8, "x\0" 12..14, pad, height 16, width 20,
        // model len 24, "ab\0" 28..31, pad, d len 32, k at 40 (8-aligned) .. 112,
        // r 112..184, p 184..280, 6 x u32 280..304, do_rectify 304 → 305 relative.
        assert_eq!(bytes.len(), HEADER_LEN + 305);
        assert_eq!(bytes.get(4 + 40..4 + 48), Some(&500.0f64.to_le_bytes()[..]));
        assert_eq!(
            decode(MessageKind::Calibration, &bytes),
            Ok(Message::Calibration(cal))
        );
    }

    #[test]
    fn truncation_error_states_facts() {
        let bytes = encode(&sample(MessageKind::RawImage)).expect("encodes");
        // Cut inside the `step` field; find it: header(8) + frame "cam"(4+4) + h,w (8)
        // + "rgb8"(4+5) + is_bigendian(1) → rel 34, step aligned at rel 36 = byte 40.
        let cut = bytes.get(..42).expect("long enough");
        assert_eq!(
            decode(MessageKind::RawImage, cut).unwrap_err().to_string(),
            "truncated at byte 38 reading field `step` of sensor_msgs/msg/Image: need 6 bytes, 4 left"
        );
        let err = decode(MessageKind::RawImage, &[0x00, 0x01]).unwrap_err();
        assert!(matches!(
            err,
            CodecError::Truncated {
                field: "encapsulation header",
                needed: 4,
                remaining: 2,
                ..
            }
        ));
    }

    #[test]
    fn rejects_bad_encapsulation_and_times_and_utf8() {
        let err = decode(MessageKind::Pose, &[0x00, 0x03, 0, 0]).unwrap_err();
        assert_eq!(
            err,
            CodecError::UnsupportedEncapsulation {
                schema: "geometry_msgs/msg/PoseStamped",
                found: 3
            }
        );
        let mut negative = vec![0x00, 0x01, 0, 0];
        negative.extend_from_slice(&(-5i32).to_le_bytes());
        negative.extend_from_slice(&[0; 4]);
        let err = decode(MessageKind::Pose, &negative).unwrap_err();
        assert!(
            matches!(
                err,
                CodecError::InvalidTime {
                    field: "header.stamp",
                    ..
                }
            ),
            "{err}"
        );

        let mut bad_utf8 = vec![0x00, 0x01, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0];
        bad_utf8.extend_from_slice(&2u32.to_le_bytes());
        bad_utf8.extend_from_slice(&[0xC3, 0x00]);
        let err = decode(MessageKind::CompressedImage, &bad_utf8).unwrap_err();
        assert_eq!(
            err.to_string(),
            "string field `header.frame_id` of sensor_msgs/msg/CompressedImage is not UTF-8"
        );

        // A time past 2038 cannot be written as int32 seconds.
        let Message::Pose(mut pose) = sample(MessageKind::Pose) else {
            unreachable!()
        };
        pose.stamp_nanos = 3_000_000_000 * 1_000_000_000;
        assert!(matches!(
            encode(&Message::Pose(pose)),
            Err(CodecError::InvalidTime { .. })
        ));
    }

    #[test]
    fn huge_sequence_counts_fail_without_allocating() {
        let mut bytes = vec![0x00, 0x01, 0, 0];
        bytes.extend_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(
            decode(MessageKind::Transforms, &bytes),
            Err(CodecError::Truncated { .. })
        ));
        let Message::Calibration(cal) = sample(MessageKind::Calibration) else {
            unreachable!()
        };
        let mut bytes = encode(&Message::Calibration(cal)).expect("encodes");
        // d's length sits after header(8) + "cam"(8) + h,w(8) + "plumb_bob"(14) + pad(2) = rel 40.
        if let Some(len) = bytes.get_mut(44..48) {
            len.copy_from_slice(&0x4000_0000u32.to_le_bytes());
        }
        assert!(matches!(
            decode(MessageKind::Calibration, &bytes),
            Err(CodecError::Truncated { field: "d", .. })
        ));
    }

    #[test]
    fn schema_names_both_spellings_resolve() {
        for kind in MessageKind::ALL {
            let (name, _) = schema(kind);
            let short = name.replacen("/msg/", "/", 1);
            assert!(ros2_name_matches(name, &short));
            assert_eq!(
                codec_for(&short, "ros2msg", "cdr").map(|c| c.kind()),
                Some(kind)
            );
            assert_eq!(
                codec_for(name, "ros2msg", "cdr").map(|c| c.kind()),
                Some(kind)
            );
        }
    }

    /// Splits schema text into (type name, definition) sections the way a ros2msg parser does.
    fn sections(text: &str) -> Vec<(String, String)> {
        text.split(&format!("\n{SEPARATOR}\n"))
            .enumerate()
            .map(|(i, section)| match section.strip_prefix("MSG: ") {
                Some(rest) => {
                    let (name, body) = rest.split_once('\n').unwrap_or((rest, ""));
                    (name.to_string(), body.to_string())
                }
                None => (
                    if i == 0 { "<main>" } else { "<bad>" }.to_string(),
                    section.into(),
                ),
            })
            .collect()
    }

    #[test]
    fn schema_texts_define_every_referenced_type() {
        const PRIMITIVES: [&str; 6] = ["int32", "uint32", "uint8", "float64", "string", "bool"];
        for kind in MessageKind::ALL {
            let (name, bytes) = schema(kind);
            let text = String::from_utf8(bytes).expect("UTF-8");
            let sections = sections(&text);
            assert_eq!(sections[0].0, "<main>");
            let package = |n: &str| n.split('/').next().unwrap_or_default().to_string();
            let defined: Vec<&str> = sections.iter().skip(1).map(|(n, _)| n.as_str()).collect();
            for (section_name, body) in &sections {
                let pkg = if section_name == "<main>" {
                    package(name)
                } else {
                    package(section_name)
                };
                for line in body.lines().filter(|l| !l.trim().is_empty()) {
                    let ty = line.split_whitespace().next().unwrap_or_default();
                    let base = ty.split('[').next().unwrap_or_default();
                    if PRIMITIVES.contains(&base) {
                        continue;
                    }
                    let full = if base.contains('/') {
                        base.to_string()
                    } else {
                        format!("{pkg}/{base}")
                    };
                    assert!(defined.contains(&full.as_str()), "{name}: {full} undefined");
                }
            }
        }
        let (_, bytes) = schema(MessageKind::CompressedImage);
        assert_eq!(
            String::from_utf8(bytes).expect("UTF-8"),
            format!(
                "std_msgs/Header header\nstring format\nuint8[] data\n{SEPARATOR}\nMSG: std_msgs/Header\n\
                 builtin_interfaces/Time stamp\nstring frame_id\n{SEPARATOR}\nMSG: builtin_interfaces/Time\n\
                 int32 sec\nuint32 nanosec\n"
            )
        );
    }

    #[test]
    fn garbage_never_panics() {
        for kind in MessageKind::ALL {
            let valid = encode(&sample(kind)).expect("encodes");
            assert_never_panics(&valid, |b| decode(kind, b));
            let valid_be = encode_with_byte_order(&sample(kind), true).expect("encodes");
            assert_never_panics(&valid_be, |b| decode(kind, b));
        }
    }
}
