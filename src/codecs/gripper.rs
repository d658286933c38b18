//! The gripper state message: one per image on `/gripper`, plain JSON with its own JSON
//! Schema (`dmdflow.GripperState`), as `dmdflow import` writes it and `pose-join` reads it;
//! and the `gripper_state.json` file of recordings in the reference layout.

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

/// Reads a `gripper_state.json`: a JSON array (state per frame index) or an object whose keys
/// are frame indices. Errors say which entry is wrong.
pub fn read_gripper_states(
    path: &std::path::Path,
) -> Result<std::collections::BTreeMap<u64, f64>, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| format!("{}: not JSON: {e}", path.display()))?;
    let state = |key: &str, v: &serde_json::Value| {
        v.as_f64()
            .filter(|s| [0.0, 1.0, -1.0, -2.0].contains(s))
            .ok_or_else(|| {
                format!(
                    "{}: entry {key}: expected 0, 1, -1 or -2, found {v}",
                    path.display()
                )
            })
    };
    match value {
        serde_json::Value::Array(items) => items
            .iter()
            .enumerate()
            .map(|(i, v)| Ok((i as u64, state(&i.to_string(), v)?)))
            .collect(),
        serde_json::Value::Object(map) => map
            .iter()
            .map(|(k, v)| {
                let index = k
                    .parse::<u64>()
                    .map_err(|_| format!("{}: key `{k}` is not a frame index", path.display()))?;
                Ok((index, state(k, v)?))
            })
            .collect(),
        _ => Err(format!(
            "{}: expected an array or an object of gripper states",
            path.display()
        )),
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
