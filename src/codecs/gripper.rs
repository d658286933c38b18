//! The gripper state message: one per image on `/gripper`, plain JSON with its own JSON
//! Schema (`dmdflow.GripperState`), as `dmdflow import` writes it and `pose-join` reads it;
//! and the `gripper_state.json` file of recordings in the reference layout.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// The topic gripper states are written on.
pub const GRIPPER_TOPIC: &str = "/gripper";
/// The schema name of [`GripperStateMsg`].
pub const GRIPPER_SCHEMA_NAME: &str = "dmdflow.GripperState";
/// The JSON Schema registered with the channel.
pub const GRIPPER_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"dmdflow.GripperState","description":"The gripper state at the image of the same stamp: 0 open, 1 closed, -1 closing, -2 opening","type":"object","properties":{"stamp_nanos":{"type":"integer","minimum":0,"description":"stamp of the image this state belongs to, ns"},"frame":{"type":"integer","minimum":0,"description":"frame number in the source recording"},"state":{"type":"integer","enum":[0,1,-1,-2]},"width_m":{"type":"number","minimum":0,"description":"the opening between the fingers as the gripper reported it, m (recordings on the arm)"}},"required":["stamp_nanos","state"]}"#;

/// The gripper state of the image stamped `stamp_nanos`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GripperStateMsg {
    pub stamp_nanos: u64,
    /// The frame number in the recording it was imported from.
    #[serde(default)]
    pub frame: Option<u64>,
    /// 0 open, 1 closed, -1 closing, -2 opening.
    pub state: i8,
    /// The width the gripper reported, where the state was read from one (`dmdflow franka`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub width_m: Option<f64>,
}

impl GripperStateMsg {
    /// Parses one message; the error says what is wrong.
    pub fn decode(data: &[u8]) -> Result<GripperStateMsg, BadGripperMessage> {
        let msg: GripperStateMsg =
            serde_json::from_slice(data).map_err(|e| BadGripperMessage::NotJson(e.to_string()))?;
        if ![0, 1, -1, -2].contains(&msg.state) {
            return Err(BadGripperMessage::State(msg.state));
        }
        if let Some(w) = msg.width_m
            && w < 0.0
        {
            return Err(BadGripperMessage::Width(w.to_string()));
        }
        Ok(msg)
    }

    pub fn encode(&self) -> Vec<u8> {
        // A struct of integers and one finite width always serializes.
        serde_json::to_vec(self).unwrap_or_default()
    }
}

/// A `/gripper` message that is not one.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BadGripperMessage {
    #[error("not a {GRIPPER_SCHEMA_NAME}: {0}")]
    NotJson(String),
    #[error("state {0} is not 0 (open), 1 (closed), -1 (closing) or -2 (opening)")]
    State(i8),
    #[error("width_m {0} is negative")]
    Width(String),
}

/// A `gripper_state.json` that cannot be read: which file, which entry, what was found.
#[derive(Debug, thiserror::Error)]
pub enum GripperFileError {
    #[error("cannot read {}: {source}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: not JSON: {source}", path.display())]
    NotJson {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{}: entry {key}: expected 0, 1, -1 or -2, found {found}", path.display())]
    BadState {
        path: PathBuf,
        key: String,
        found: serde_json::Value,
    },
    #[error(
        "{}: key `{key}` is neither an image file name with its frame number (`00012.jpg`, as the reference writes) nor a frame index (`12`)",
        path.display()
    )]
    BadKey { path: PathBuf, key: String },
    #[error("{}: expected an array or an object of gripper states", path.display())]
    NotStates { path: PathBuf },
}

/// Reads a `gripper_state.json`: the reference's object keyed by image file name
/// (`{"00012.jpg": 0}`), an object keyed by frame index, or an array (state per frame index).
/// Errors say which entry is wrong.
pub fn read_gripper_states(path: &Path) -> Result<BTreeMap<u64, f64>, GripperFileError> {
    let text = std::fs::read_to_string(path).map_err(|source| GripperFileError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|source| GripperFileError::NotJson {
            path: path.to_path_buf(),
            source,
        })?;
    let state = |key: &str, v: &serde_json::Value| {
        v.as_f64()
            .filter(|s| [0.0, 1.0, -1.0, -2.0].contains(s))
            .ok_or_else(|| GripperFileError::BadState {
                path: path.to_path_buf(),
                key: key.to_owned(),
                found: v.clone(),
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
                let index = gripper_key_frame(k).ok_or_else(|| GripperFileError::BadKey {
                    path: path.to_path_buf(),
                    key: k.clone(),
                })?;
                Ok((index, state(k, v)?))
            })
            .collect(),
        _ => Err(GripperFileError::NotStates {
            path: path.to_path_buf(),
        }),
    }
}

/// The frame a `gripper_state.json` key names: the reference keys by image file name
/// (`"00012.jpg"`: frame 12, the number `images/%05d.jpg` gives it); a bare index is read too.
fn gripper_key_frame(key: &str) -> Option<u64> {
    if let Ok(index) = key.parse::<u64>() {
        return Some(index);
    }
    let path = Path::new(key);
    let ext = path.extension()?.to_str()?.to_ascii_lowercase();
    let is_image = matches!(ext.as_str(), "jpg" | "jpeg" | "png");
    let stem = path.file_stem()?.to_str()?;
    (is_image && !stem.is_empty() && stem.bytes().all(|b| b.is_ascii_digit()))
        .then(|| stem.parse().ok())
        .flatten()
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
            width_m: None,
        };
        assert_eq!(GripperStateMsg::decode(&m.encode()).unwrap(), m);
        let e = GripperStateMsg::decode(br#"{"stamp_nanos":1,"state":3}"#).unwrap_err();
        assert_eq!(e, BadGripperMessage::State(3));
        let measured = GripperStateMsg {
            width_m: Some(0.0425),
            ..m
        };
        assert_eq!(
            GripperStateMsg::decode(&measured.encode()).unwrap(),
            measured
        );
        let e = GripperStateMsg::decode(br#"{"stamp_nanos":1,"state":0,"width_m":-0.1}"#);
        assert_eq!(e.unwrap_err(), BadGripperMessage::Width("-0.1".into()));
        let schema: serde_json::Value = serde_json::from_str(GRIPPER_SCHEMA).unwrap();
        assert_eq!(schema["title"], GRIPPER_SCHEMA_NAME);
    }
}
