//! The gripper state message: one per image on `/gripper`, plain JSON with its own JSON
//! Schema (`dmdflow.GripperState`), as `dmdflow import` writes it and `pose-join` reads it.

use serde::{Deserialize, Serialize};

/// The topic gripper states are written on.
pub const GRIPPER_TOPIC: &str = "/gripper";
/// The schema name of [`GripperStateMsg`].
pub const GRIPPER_SCHEMA_NAME: &str = "dmdflow.GripperState";
/// The JSON Schema registered with the channel.
pub const GRIPPER_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"dmdflow.GripperState","description":"The gripper state at the image of the same stamp: 0 open, 1 closed, -1 closing, -2 opening","type":"object","properties":{"stamp_nanos":{"type":"integer","minimum":0,"description":"stamp of the image this state belongs to, ns"},"frame":{"type":"integer","minimum":0,"description":"frame number in the source recording"},"state":{"type":"integer","enum":[0,1,-1,-2]}},"required":["stamp_nanos","state"]}"#;

/// The gripper state of the image stamped `stamp_nanos`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GripperStateMsg {
    pub stamp_nanos: u64,
    /// The frame number in the recording it was imported from.
    #[serde(default)]
    pub frame: Option<u64>,
    /// 0 open, 1 closed, -1 closing, -2 opening.
    pub state: i8,
}

impl GripperStateMsg {
    /// Parses one message; the error says what is wrong.
    pub fn decode(data: &[u8]) -> Result<GripperStateMsg, String> {
        let msg: GripperStateMsg = serde_json::from_slice(data)
            .map_err(|e| format!("not a {GRIPPER_SCHEMA_NAME}: {e}"))?;
        if ![0, 1, -1, -2].contains(&msg.state) {
            return Err(format!(
                "state {} is not 0 (open), 1 (closed), -1 (closing) or -2 (opening)",
                msg.state
            ));
        }
        Ok(msg)
    }

    pub fn encode(&self) -> Vec<u8> {
        // A struct of integers always serializes.
        serde_json::to_vec(self).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_rejects_unknown_states() {
        let m = GripperStateMsg {
            stamp_nanos: 5,
            frame: Some(2),
            state: -1,
        };
        assert_eq!(GripperStateMsg::decode(&m.encode()).unwrap(), m);
        let e = GripperStateMsg::decode(br#"{"stamp_nanos":1,"state":3}"#).unwrap_err();
        assert!(e.contains("state 3"), "{e}");
        let schema: serde_json::Value = serde_json::from_str(GRIPPER_SCHEMA).unwrap();
        assert_eq!(schema["title"], GRIPPER_SCHEMA_NAME);
    }
}
