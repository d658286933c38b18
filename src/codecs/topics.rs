//! The topic names dmdflow writes and its graphs read: the recorder, the importers and the
//! live robot agree on them through here.

pub use super::action_json::TOPIC as ACTION_TOPIC;
pub use super::gripper::GRIPPER_TOPIC;

pub const IMAGE_TOPIC: &str = "/camera/image";
pub const POSE_TOPIC: &str = "/camera/pose";
pub const CALIBRATION_TOPIC: &str = "/camera/calibration";
/// The simulated puck's pose (ground truth the recorder logs beside the camera).
pub const PUCK_TOPIC: &str = "/scene/puck";
