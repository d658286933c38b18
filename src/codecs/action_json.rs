//! Actions in MCAP: dmdflow's own JSON record (schema `dmdflow.Action`), written by the offline
//! policy graph's `mcap-sink` and by `sim robot` for the actions it received, so the two can be
//! compared message by message. Field meanings: schemas/live.md.

use serde::{Deserialize, Serialize};

use super::action_record::ActionRecord;

pub const SCHEMA_NAME: &str = "dmdflow.Action";
/// The topic actions are logged on.
pub const TOPIC: &str = "/actions";

pub const SCHEMA: &str = r#"{
  "title": "dmdflow.Action",
  "type": "object",
  "properties": {
    "stamp_nanos": {"type": "integer", "description": "capture time of the frame the action came from (ns)"},
    "sequence": {"type": "integer", "description": "that frame's sequence number"},
    "translation": {"type": "array", "items": {"type": "number"}, "description": "step in the frame's camera axes (m)"},
    "rotation": {"type": ["array", "null"], "items": {"type": "number"}},
    "gripper": {"type": ["number", "null"]},
    "target": {"type": ["array", "null"], "items": {"type": "number"}, "description": "camera centre to reach, world frame (m)"},
    "step_clipped": {"type": "boolean"},
    "workspace_clipped": {"type": "boolean"},
    "hold": {"type": "integer", "description": "0 a move, otherwise the hold reason code"}
  },
  "required": ["stamp_nanos", "sequence", "translation", "hold"]
}"#;

/// One logged action: its frame's stamp and sequence, then the record's fields.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoggedAction {
    pub stamp_nanos: u64,
    pub sequence: u64,
    #[serde(flatten)]
    pub record: ActionRecord,
}

impl LoggedAction {
    pub fn new(stamp_nanos: u64, sequence: u64, record: &ActionRecord) -> LoggedAction {
        LoggedAction {
            stamp_nanos,
            sequence,
            record: *record,
        }
    }

    pub fn to_json(&self) -> Vec<u8> {
        // Plain numbers and booleans always serialize; non-finite numbers become null.
        serde_json::to_vec(self).unwrap_or_default()
    }
}
