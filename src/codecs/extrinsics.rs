//! The extrinsics message: the camera's pose on the end effector (`ee_from_camera`) that a
//! recording on the arm made its camera poses with (`world_from_camera = O_T_EE *
//! ee_from_camera`), on `PREFIX/extrinsics` as plain JSON with its own JSON Schema
//! (`dmdflow.Extrinsics`). A `dmdflow.` schema: `mcap-source` leaves it out unless named, so it
//! is never mistaken for a camera pose.

use serde::{Deserialize, Serialize};

/// The schema name of [`ExtrinsicsMsg`].
pub const EXTRINSICS_SCHEMA_NAME: &str = "dmdflow.Extrinsics";
/// The JSON Schema registered with the channel.
pub const EXTRINSICS_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"dmdflow.Extrinsics","description":"The camera's pose in the end-effector frame (ee_from_camera: a point in camera axes, OpenCV, maps to the end-effector frame of O_T_EE), with which this log's camera poses were made: world_from_camera = O_T_EE * ee_from_camera","type":"object","properties":{"stamp_nanos":{"type":"integer","minimum":0},"parent_frame_id":{"type":"string"},"child_frame_id":{"type":"string"},"translation":{"type":"array","items":{"type":"number"},"minItems":3,"maxItems":3,"description":"m"},"rotation_xyzw":{"type":"array","items":{"type":"number"},"minItems":4,"maxItems":4}},"required":["stamp_nanos","parent_frame_id","child_frame_id","translation","rotation_xyzw"]}"#;

/// The end-effector frame `O_T_EE` ends in, as the parent of the camera.
pub const EE_FRAME: &str = "ee";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExtrinsicsMsg {
    /// The first frame these extrinsics hold from.
    pub stamp_nanos: u64,
    pub parent_frame_id: String,
    pub child_frame_id: String,
    pub translation: [f64; 3],
    pub rotation_xyzw: [f64; 4],
}

impl ExtrinsicsMsg {
    pub fn new(
        stamp_nanos: u64,
        camera_frame: &str,
        ee_from_camera: &nalgebra::Isometry3<f64>,
    ) -> Self {
        let t = ee_from_camera.translation.vector;
        let q = ee_from_camera.rotation.coords;
        ExtrinsicsMsg {
            stamp_nanos,
            parent_frame_id: EE_FRAME.to_owned(),
            child_frame_id: camera_frame.to_owned(),
            translation: [t.x, t.y, t.z],
            rotation_xyzw: [q.x, q.y, q.z, q.w],
        }
    }

    pub fn encode(&self) -> Vec<u8> {
        // Finite numbers and strings always serialize.
        serde_json::to_vec(self).unwrap_or_default()
    }

    /// Parses one message and checks it is a rigid pose.
    pub fn decode(data: &[u8]) -> Result<nalgebra::Isometry3<f64>, BadExtrinsics> {
        let msg: ExtrinsicsMsg =
            serde_json::from_slice(data).map_err(|e| BadExtrinsics::NotJson(e.to_string()))?;
        crate::geometry::isometry_from_xyz_quat_xyzw(msg.translation, msg.rotation_xyzw)
            .ok_or(BadExtrinsics::NotRigid(msg.translation, msg.rotation_xyzw))
    }
}

/// An extrinsics message that is not one.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BadExtrinsics {
    #[error("not a {EXTRINSICS_SCHEMA_NAME}: {0}")]
    NotJson(String),
    #[error("translation {0:?} and rotation {1:?} are not a finite rigid pose")]
    NotRigid([f64; 3], [f64; 4]),
}
