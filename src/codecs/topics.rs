//! The topic names dmdflow writes and its graphs read: the recorder, the importers and the
//! live robot agree on them through here.

pub use super::action_json::TOPIC as ACTION_TOPIC;
pub use super::gripper::GRIPPER_TOPIC;

pub const IMAGE_TOPIC: &str = "/camera/image";
pub const POSE_TOPIC: &str = "/camera/pose";
pub const CALIBRATION_TOPIC: &str = "/camera/calibration";
/// Depth aligned to `IMAGE_TOPIC` (same stamps, frame and calibration): `foxglove.RawImage`,
/// `16UC1` little-endian millimetres of z along the optical axis, 0 for no reading
/// (`schemas/conventions.md`, "Depth").
pub const DEPTH_TOPIC: &str = "/camera/depth";
/// The simulated puck's pose (ground truth the recorder logs beside the camera).
pub const PUCK_TOPIC: &str = "/scene/puck";
