//! The items that flow along graph edges: frame kinds (the port types) and their payloads.
//!
//! Every payload sits behind an `Arc`, and pixel or compressed bytes are `bytes::Bytes`, so
//! cloning a `Frame` for fan-out or passing it through an operator never copies pixel data.

use std::fmt;
use std::sync::Arc;

use bytes::Bytes;
use nalgebra::{Isometry3, Matrix3, Point3, Vector3};
use serde::Serialize;

pub mod clock;
pub mod depth;
pub mod pixels;

pub use depth::DepthImage;

/// The type of a port: what kind of frame travels on an edge.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum FrameKind {
    /// Encoded image bytes (JPEG or PNG) as recorded.
    CompressedImage,
    /// Decoded pixels.
    Image,
    /// A camera pose `world_from_camera` at a time.
    Pose,
    /// Pinhole intrinsics of a camera.
    Calibration,
    /// A decoded image with its camera pose and intrinsics.
    PosedImage,
    /// A sampled camera perturbation `t_from_tilde` for a source frame.
    Perturbation,
    /// An image synthesized at a perturbed camera pose.
    SynthesizedView,
    /// An image with its action label, ready for a training shard.
    LabeledSample,
    /// An action for the robot.
    Action,
    /// Two views of a trajectory and their relative pose (view-synthesis fine-tuning).
    ViewPair,
    /// A depth image: z-depth along the optical axis in metres, 0 where there is no reading.
    Depth,
}

impl FrameKind {
    pub const ALL: [FrameKind; 11] = [
        FrameKind::CompressedImage,
        FrameKind::Image,
        FrameKind::Pose,
        FrameKind::Calibration,
        FrameKind::PosedImage,
        FrameKind::Perturbation,
        FrameKind::SynthesizedView,
        FrameKind::LabeledSample,
        FrameKind::Action,
        FrameKind::ViewPair,
        FrameKind::Depth,
    ];

    /// The name used in graph files, diagnostics and `dmdflow ops`.
    pub fn name(self) -> &'static str {
        match self {
            FrameKind::CompressedImage => "compressed-image",
            FrameKind::Image => "image",
            FrameKind::Pose => "pose",
            FrameKind::Calibration => "calibration",
            FrameKind::PosedImage => "posed-image",
            FrameKind::Perturbation => "perturbation",
            FrameKind::SynthesizedView => "synthesized-view",
            FrameKind::LabeledSample => "labeled-sample",
            FrameKind::Action => "action",
            FrameKind::ViewPair => "view-pair",
            FrameKind::Depth => "depth",
        }
    }
}

impl fmt::Display for FrameKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Where a frame came from: enough to name it in an error and to seed per-frame randomness.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize)]
pub struct FrameOrigin {
    /// The log (file name or stream name) the frame was read from.
    pub log: Arc<str>,
    /// The topic or channel within the log.
    pub topic: Arc<str>,
    /// The index of this frame within its topic, from 0.
    pub sequence: u64,
    /// Capture time in nanoseconds (MCAP `log_time`).
    pub stamp_nanos: u64,
}

/// How compressed image bytes are encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageFormat {
    Jpeg,
    Png,
}

#[derive(Debug, Clone)]
pub struct CompressedImage {
    pub origin: FrameOrigin,
    /// The camera's coordinate frame name, as recorded.
    pub frame_id: Arc<str>,
    pub format: ImageFormat,
    pub data: Bytes,
}

/// Pixel layouts the engine handles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum PixelFormat {
    Rgb8,
    Bgr8,
    Rgba8,
    Mono8,
}

impl PixelFormat {
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            PixelFormat::Rgb8 | PixelFormat::Bgr8 => 3,
            PixelFormat::Rgba8 => 4,
            PixelFormat::Mono8 => 1,
        }
    }
}

/// Decoded pixels, row-major, tightly packed (`stride == width * bytes_per_pixel`).
#[derive(Debug, Clone)]
pub struct Image {
    pub origin: FrameOrigin,
    pub frame_id: Arc<str>,
    pub width: u32,
    pub height: u32,
    pub format: PixelFormat,
    pub pixels: Bytes,
    /// How pixel coordinates of this image relate to those of the recorded image (crops and
    /// resizes), so intrinsics recorded for the camera can be carried over.
    pub from_recorded: PixelMap,
    /// Where `decode` rectified a fisheye image: the pinhole camera it made. `from_recorded`
    /// then maps from that camera's pixels, and these intrinsics replace the recorded
    /// (fisheye) calibration.
    pub rectified_to: Option<Intrinsics>,
    /// The camera's compressed bytes these pixels were decoded from, where `decode` changed
    /// nothing (no rectification, crop or resize): a recorder writes them as they came instead
    /// of encoding the pixels again (a generation of JPEG loss and an encode per frame).
    pub encoded: Option<Arc<CompressedImage>>,
}

/// A crop-and-scale of pixel coordinates: `u = (u_recorded - offset_x) * scale_x`, same for v.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PixelMap {
    pub offset_x: f64,
    pub offset_y: f64,
    pub scale_x: f64,
    pub scale_y: f64,
}

impl PixelMap {
    pub const IDENTITY: PixelMap = PixelMap {
        offset_x: 0.0,
        offset_y: 0.0,
        scale_x: 1.0,
        scale_y: 1.0,
    };

    /// This map followed by `then`.
    pub fn then(self, then: PixelMap) -> PixelMap {
        PixelMap {
            offset_x: self.offset_x + then.offset_x / self.scale_x,
            offset_y: self.offset_y + then.offset_y / self.scale_y,
            scale_x: self.scale_x * then.scale_x,
            scale_y: self.scale_y * then.scale_y,
        }
    }

    /// Intrinsics of the recorded camera carried into this image's pixels.
    pub fn apply(self, k: &Intrinsics, width: u32, height: u32) -> Intrinsics {
        Intrinsics {
            fx: k.fx * self.scale_x,
            fy: k.fy * self.scale_y,
            cx: (k.cx - self.offset_x) * self.scale_x,
            cy: (k.cy - self.offset_y) * self.scale_y,
            width,
            height,
        }
    }
}

/// Pinhole intrinsics in pixels, no distortion, OpenCV axes, in dmdflow's pixel coordinates:
/// the image's top-left corner is the origin, pixel (i, j) has its centre at (i + 0.5, j + 0.5)
/// and u = fx * x / z + cx (see `schemas/conventions.md`). Calibrations from outside (OpenCV,
/// ROS, Foxglove, flags and parameters) put pixel centres at integers: they enter through
/// [`Intrinsics::from_integer_centred`] and leave through [`Intrinsics::to_integer_centred`].
/// Serialized (sample JSON, frame logs, a recording's metadata) it is written, and read back,
/// integer-centred as well, so no file dmdflow writes holds our half-pixel convention.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
#[serde(into = "IntegerCentred", from = "IntegerCentred")]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
}

/// Pinhole intrinsics as every calibration outside dmdflow gives them (OpenCV, ROS
/// `CameraInfo`, Foxglove `CameraCalibration`): pixel (i, j) has its centre at (i, j). Only
/// for carrying numbers across a boundary; nothing projects with it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
pub struct IntegerCentred {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
}

impl From<IntegerCentred> for Intrinsics {
    fn from(k: IntegerCentred) -> Intrinsics {
        Intrinsics::from_integer_centred(k)
    }
}

impl From<Intrinsics> for IntegerCentred {
    fn from(k: Intrinsics) -> IntegerCentred {
        k.to_integer_centred()
    }
}

impl Intrinsics {
    /// A calibration that puts pixel centres at integers (OpenCV, ROS, Foxglove), in our
    /// pixel coordinates: the principal point moves by half a pixel
    /// (`geometry::principal_point_from_integer_centred`), the focal lengths stay.
    pub fn from_integer_centred(k: IntegerCentred) -> Intrinsics {
        let [cx, cy] = crate::geometry::principal_point_from_integer_centred([k.cx, k.cy]);
        Intrinsics {
            fx: k.fx,
            fy: k.fy,
            cx,
            cy,
            width: k.width,
            height: k.height,
        }
    }

    /// This camera as integer-centred calibrations (OpenCV, ROS, Foxglove) write it.
    pub fn to_integer_centred(&self) -> IntegerCentred {
        let [cx, cy] = crate::geometry::principal_point_to_integer_centred([self.cx, self.cy]);
        IntegerCentred {
            fx: self.fx,
            fy: self.fy,
            cx,
            cy,
            width: self.width,
            height: self.height,
        }
    }

    /// 320 x 240 with a focal length of 260 px (about 63 x 50 degrees field of view) and the
    /// principal point in the image centre.
    pub fn default_320x240() -> Self {
        Self {
            fx: 260.0,
            fy: 260.0,
            cx: 160.0,
            cy: 120.0,
            width: 320,
            height: 240,
        }
    }

    /// The calibration matrix K mapping camera rays to continuous pixel coordinates.
    pub fn k(&self) -> Matrix3<f64> {
        Matrix3::new(
            self.fx, 0.0, self.cx, //
            0.0, self.fy, self.cy, //
            0.0, 0.0, 1.0,
        )
    }

    /// Projects a point in camera coordinates; `None` when it is not in front of the camera.
    /// The result may lie outside the image.
    pub fn project(&self, p_camera: &Point3<f64>) -> Option<[f64; 2]> {
        if p_camera.z <= 0.0 {
            return None;
        }
        Some([
            self.fx * p_camera.x / p_camera.z + self.cx,
            self.fy * p_camera.y / p_camera.z + self.cy,
        ])
    }

    /// The camera-frame ray direction (z = 1) through continuous pixel coordinate (u, v).
    pub fn ray(&self, u: f64, v: f64) -> Vector3<f64> {
        Vector3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }
}

impl Default for Intrinsics {
    fn default() -> Self {
        Self::default_320x240()
    }
}

#[derive(Debug, Clone)]
pub struct Calibration {
    pub origin: FrameOrigin,
    pub frame_id: Arc<str>,
    pub intrinsics: Intrinsics,
}

/// A camera pose: maps points in the camera frame (OpenCV axes) into the world frame.
#[derive(Debug, Clone)]
pub struct Pose {
    pub origin: FrameOrigin,
    pub world_from_camera: Isometry3<f64>,
    /// What the arm reported with this pose, for poses from `dmdflow franka`.
    pub arm: Option<ArmReading>,
}

/// The arm's side of a camera pose from `dmdflow franka`: the extrinsics the pose was made
/// with (`world_from_camera = O_T_EE * ee_from_camera`) and the gripper at that robot state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmReading {
    pub ee_from_camera: Isometry3<f64>,
    pub gripper: Option<GripperReading>,
}

/// The gripper as the bridge read it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GripperReading {
    /// The opening between the fingers (m).
    pub width_m: f64,
    /// 0 open, 1 closed, -1 closing, -2 opening (the `/gripper` topic's states).
    pub state: i8,
}

#[derive(Debug, Clone)]
pub struct PosedImage {
    pub image: Arc<Image>,
    pub world_from_camera: Isometry3<f64>,
    pub intrinsics: Intrinsics,
    /// Gripper state at this frame where the log has one (0 open, 1 closed).
    pub gripper: Option<f64>,
    /// The arm's extrinsics and gripper width at this frame, where the poses came from the
    /// arm (`dmdflow franka`): what a recording writes beside the pose.
    pub arm: Option<ArmAtFrame>,
    /// Depth joined to this image by `pose-join` (graphs with a depth stream): registered to
    /// this camera and carried through decode's crop and resize, so it has `image`'s size and
    /// pixel grid (`depth.from_recorded == image.from_recorded`).
    pub depth: Option<Arc<DepthImage>>,
}

/// The arm at an image's capture time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmAtFrame {
    pub ee_from_camera: Isometry3<f64>,
    /// Interpolated between the bracketing poses' readings, where both had one.
    pub gripper_width_m: Option<f64>,
}

/// The camera poses (and gripper states) of one whole trajectory, by frame sequence number,
/// shared by every view made from it so labels can look ahead to frame t+k.
#[derive(Debug, Clone)]
pub struct Trajectory {
    pub log: Arc<str>,
    pub world_from_camera: std::collections::BTreeMap<u64, Isometry3<f64>>,
    pub gripper: std::collections::BTreeMap<u64, f64>,
    /// Frame numbers in the original recording (recovered from the stamps, so lost frames
    /// leave gaps) and the frame period: what horizons count in.
    pub clock: clock::FrameClock,
    /// The largest camera displacement between adjacent frames per frame of gap (`s` in the
    /// reference), the trajectory's own length scale.
    pub max_step: f64,
}

/// A view to make of a source frame t: the real view (no perturbation), or a virtual camera
/// `t_from_tilde` (the pose of the perturbed camera in camera t's frame).
#[derive(Debug, Clone)]
pub struct Perturbation {
    pub source: Arc<PosedImage>,
    /// None for the real view.
    pub t_from_tilde: Option<Isometry3<f64>>,
    /// Which of the samples drawn for this source frame, from 0 (0 for the real view).
    pub sample_index: u32,
    pub trajectory: Arc<Trajectory>,
}

/// An image of a view: synthesized at a perturbed pose, or the real image passed through.
#[derive(Debug, Clone)]
pub struct SynthesizedView {
    pub perturbation: Arc<Perturbation>,
    pub image: Arc<Image>,
    /// Per-pixel validity (1 valid, 0 no source), same width and height as `image`; None
    /// when every pixel is valid.
    pub valid_mask: Option<Bytes>,
    /// Fraction of valid pixels.
    pub valid_fraction: f64,
}

/// How a translation label is scaled: `label`'s `units` parameter and each labelled
/// sample's, one enum for both.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, Serialize, schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum TranslationUnits {
    /// As the poses give it (metres for metric trajectories).
    #[default]
    Metric,
    /// Normalised to unit length: a direction (the paper, for unknown scale).
    Unit,
    /// Divided by the trajectory's step size s (its largest per-frame step). The released
    /// code does not do this: it keeps raw trajectory units (`metric` here) and only scales
    /// its perturbations by s.
    TrajectoryScale,
    /// Divided by `scale_factor`.
    FixedScale,
}

/// A view with the action that leads from it toward frame t+k.
#[derive(Debug, Clone)]
pub struct LabeledSample {
    pub view: Arc<SynthesizedView>,
    /// Frames ahead of the view's frame (in original frame numbers) the target lies.
    pub k: u64,
    /// The target frame's sequence in the log.
    pub target_sequence: u64,
    /// The label `view_from_(t+k)`, full SE(3), in the trajectory's units.
    pub view_from_target: Isometry3<f64>,
    /// Translation label as trained on, in `units`.
    pub translation: [f64; 3],
    pub units: TranslationUnits,
    /// Rotation label as a rotation vector (axis times angle, radians), for 6-DoF tasks.
    pub rotation: Option<[f64; 3]>,
    pub gripper: Option<f64>,
}

impl LabeledSample {
    pub fn source(&self) -> &PosedImage {
        &self.view.perturbation.source
    }

    pub fn is_real(&self) -> bool {
        self.view.perturbation.t_from_tilde.is_none()
    }
}

/// Two views of one trajectory for fine-tuning the view-synthesis model: images a and b and
/// the pose of camera b in camera a.
#[derive(Debug, Clone)]
pub struct ViewPair {
    pub a: Arc<PosedImage>,
    pub b: Arc<PosedImage>,
    /// In the trajectory's own units.
    pub a_from_b: Isometry3<f64>,
    /// The model's unit of length in the trajectory's units: 1 for metric poses, the
    /// trajectory scale s for unknown-scale ones (the model takes translations over it).
    pub length_unit: f64,
}

/// Why an action holds the robot instead of moving it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum HoldReason {
    LateFrame,
    MissingFrame,
    MalformedFrame,
    NonFiniteOutput,
    PeerLost,
    /// The guard needs the frame's camera pose (for the workspace box) and none came.
    MissingPose,
}

impl HoldReason {
    /// The name reports and logs use (the serialized form).
    pub fn name(self) -> &'static str {
        match self {
            HoldReason::LateFrame => "late-frame",
            HoldReason::MissingFrame => "missing-frame",
            HoldReason::MalformedFrame => "malformed-frame",
            HoldReason::NonFiniteOutput => "non-finite-output",
            HoldReason::PeerLost => "peer-lost",
            HoldReason::MissingPose => "missing-pose",
        }
    }
}

/// What the action guard changed about an action so that it stays inside its bounds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Limited {
    /// The step was longer than the maximum and was shortened along its direction.
    pub step_clipped: bool,
    /// The target lay outside the workspace box and was moved onto it.
    pub workspace_clipped: bool,
}

/// A relative end-effector command in the camera frame of the frame it came from.
#[derive(Debug, Clone)]
pub struct Action {
    /// The frame this action was computed from (its stamp travels with the action).
    pub origin: FrameOrigin,
    pub translation: [f64; 3],
    pub rotation: Option<[f64; 3]>,
    pub gripper: Option<f64>,
    pub hold: Option<HoldReason>,
    /// The camera centre this action moves to, in the world frame, where the guard knew the
    /// frame's pose (`world_from_camera * translation`).
    pub target: Option<[f64; 3]>,
    pub limited: Limited,
}

impl Action {
    /// A hold for the frame `origin`: no motion, the reason recorded.
    pub fn hold(origin: FrameOrigin, reason: HoldReason) -> Action {
        Action {
            origin,
            translation: [0.0; 3],
            rotation: None,
            gripper: None,
            hold: Some(reason),
            target: None,
            limited: Limited::default(),
        }
    }
}

/// A frame of one kind arrived where another was expected: the validator wires only the
/// declared kinds to each port, so this names a bug in a graph's checks or an operator.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("expected a {expected} frame, got a {found} frame")]
pub struct WrongKind {
    /// The kind or kinds the port accepts, as `dmdflow ops` names them.
    pub expected: &'static str,
    pub found: FrameKind,
}

/// One item on an edge. Cloning is a reference-count increment.
#[derive(Debug, Clone)]
pub enum Frame {
    CompressedImage(Arc<CompressedImage>),
    Image(Arc<Image>),
    Pose(Arc<Pose>),
    Calibration(Arc<Calibration>),
    PosedImage(Arc<PosedImage>),
    Perturbation(Arc<Perturbation>),
    SynthesizedView(Arc<SynthesizedView>),
    LabeledSample(Arc<LabeledSample>),
    Action(Arc<Action>),
    ViewPair(Arc<ViewPair>),
    Depth(Arc<DepthImage>),
}

impl Frame {
    pub fn kind(&self) -> FrameKind {
        match self {
            Frame::CompressedImage(_) => FrameKind::CompressedImage,
            Frame::Image(_) => FrameKind::Image,
            Frame::Pose(_) => FrameKind::Pose,
            Frame::Calibration(_) => FrameKind::Calibration,
            Frame::PosedImage(_) => FrameKind::PosedImage,
            Frame::Perturbation(_) => FrameKind::Perturbation,
            Frame::SynthesizedView(_) => FrameKind::SynthesizedView,
            Frame::LabeledSample(_) => FrameKind::LabeledSample,
            Frame::Action(_) => FrameKind::Action,
            Frame::ViewPair(_) => FrameKind::ViewPair,
            Frame::Depth(_) => FrameKind::Depth,
        }
    }

    /// The error for this frame arriving where `expected` (a kind, or kinds joined by
    /// "or") was declared.
    pub fn wrong_kind(&self, expected: &'static str) -> WrongKind {
        WrongKind {
            expected,
            found: self.kind(),
        }
    }

    /// The origin of the recorded frame this item derives from.
    pub fn origin(&self) -> &FrameOrigin {
        match self {
            Frame::CompressedImage(f) => &f.origin,
            Frame::Image(f) => &f.origin,
            Frame::Pose(f) => &f.origin,
            Frame::Calibration(f) => &f.origin,
            Frame::PosedImage(f) => &f.image.origin,
            Frame::Perturbation(f) => &f.source.image.origin,
            Frame::SynthesizedView(f) => &f.image.origin,
            Frame::LabeledSample(f) => &f.view.image.origin,
            Frame::Action(f) => &f.origin,
            Frame::ViewPair(f) => &f.a.image.origin,
            Frame::Depth(f) => &f.origin,
        }
    }

    /// The pixel or compressed bytes this frame carries, if any (used by tests and metrics to
    /// show that fan-out shares memory).
    pub fn payload_bytes(&self) -> Option<&Bytes> {
        match self {
            Frame::CompressedImage(f) => Some(&f.data),
            Frame::Image(f) => Some(&f.pixels),
            Frame::PosedImage(f) => Some(&f.image.pixels),
            Frame::SynthesizedView(f) => Some(&f.image.pixels),
            Frame::LabeledSample(f) => Some(&f.view.image.pixels),
            Frame::ViewPair(f) => Some(&f.a.image.pixels),
            Frame::Pose(_)
            | Frame::Calibration(_)
            | Frame::Perturbation(_)
            | Frame::Action(_)
            | Frame::Depth(_) => None,
        }
    }
}

/// The typed accessors: `frame.into_image()` is the image, or a [`WrongKind`] error.
macro_rules! frame_accessors {
    ($($accessor:ident => $variant:ident),* $(,)?) => {
        impl Frame {
            $(
                #[doc = concat!("The `", stringify!($variant), "` payload, or which kind arrived instead.")]
                pub fn $accessor(self) -> Result<Arc<$variant>, WrongKind> {
                    match self {
                        Frame::$variant(f) => Ok(f),
                        other => Err(other.wrong_kind(FrameKind::$variant.name())),
                    }
                }
            )*
        }
    };
}

frame_accessors!(
    into_compressed_image => CompressedImage,
    into_image => Image,
    into_pose => Pose,
    into_calibration => Calibration,
    into_posed_image => PosedImage,
    into_perturbation => Perturbation,
    into_synthesized_view => SynthesizedView,
    into_labeled_sample => LabeledSample,
    into_action => Action,
    into_view_pair => ViewPair,
);

impl Frame {
    /// The `Depth` payload, or which kind arrived instead.
    pub fn into_depth(self) -> Result<Arc<DepthImage>, WrongKind> {
        match self {
            Frame::Depth(f) => Ok(f),
            other => Err(other.wrong_kind(FrameKind::Depth.name())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_opencv_calibration_of_a_centred_camera_is_centred_in_our_pixels() {
        // OpenCV's centre of a 320 x 240 image is (159.5, 119.5): pixel 159's centre is 159.
        let k = Intrinsics::from_integer_centred(IntegerCentred {
            fx: 260.0,
            fy: 250.0,
            cx: 159.5,
            cy: 119.5,
            width: 320,
            height: 240,
        });
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (260.0, 250.0, 160.0, 120.0));
        // The ray through that point is the optical axis, in our coordinates.
        assert_eq!(k.ray(160.0, 120.0), Vector3::new(0.0, 0.0, 1.0));
        assert_eq!(k.to_integer_centred().cx, 159.5);
    }

    #[test]
    fn intrinsics_are_written_and_read_integer_centred() {
        let k = Intrinsics::default_320x240();
        let json = serde_json::to_value(k).unwrap();
        assert_eq!(
            json,
            serde_json::json!({"fx": 260.0, "fy": 260.0, "cx": 159.5, "cy": 119.5, "width": 320, "height": 240})
        );
        let back: Intrinsics = serde_json::from_value(json).unwrap();
        assert_eq!(back, k);
    }
}
