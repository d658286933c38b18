//! The action record as it crosses to the robot process: a fixed 96-byte little-endian
//! layout (schemas/live.md) and the wire codes of hold reasons. The shared-memory transport
//! carries it; the action log, the sim robot and the Franka bridge read it.

use crate::frame::{Action, HoldReason};

/// Bytes of an action record (layout in schemas/live.md): translation, rotation, gripper and
/// target (f64s), flags and the hold code (u32s).
pub const ACTION_BYTES: usize = 96;

const ACTION_ROTATION: u32 = 1;
const ACTION_GRIPPER: u32 = 1 << 1;
const ACTION_TARGET: u32 = 1 << 2;
const ACTION_STEP_CLIPPED: u32 = 1 << 3;
const ACTION_WORKSPACE_CLIPPED: u32 = 1 << 4;

/// An action as it crosses to the robot process. The default is a move of zero.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct ActionRecord {
    /// The step in the camera frame of the action's frame (m), after the guard's clipping.
    pub translation: [f64; 3],
    pub rotation: Option<[f64; 3]>,
    pub gripper: Option<f64>,
    /// The camera centre to move to, in the world frame, where the engine knew the pose.
    pub target: Option<[f64; 3]>,
    pub step_clipped: bool,
    pub workspace_clipped: bool,
    /// 0 for a move; otherwise the hold reason's code (see [`hold_code`]).
    pub hold: u32,
}

/// The wire code of a hold reason (0 is a move).
pub fn hold_code(hold: Option<HoldReason>) -> u32 {
    match hold {
        None => 0,
        Some(HoldReason::LateFrame) => 1,
        Some(HoldReason::MissingFrame) => 2,
        Some(HoldReason::MalformedFrame) => 3,
        Some(HoldReason::NonFiniteOutput) => 4,
        Some(HoldReason::PeerLost) => 5,
        Some(HoldReason::MissingPose) => 6,
    }
}

/// The hold reason of a wire code; None for 0 (a move) and for codes this build does not know.
pub fn hold_reason(code: u32) -> Option<HoldReason> {
    Some(match code {
        1 => HoldReason::LateFrame,
        2 => HoldReason::MissingFrame,
        3 => HoldReason::MalformedFrame,
        4 => HoldReason::NonFiniteOutput,
        5 => HoldReason::PeerLost,
        6 => HoldReason::MissingPose,
        _ => return None,
    })
}

/// The name of a hold code as reports print it (`late-frame`, ...); a code this build does
/// not know reads `hold-code-N` (and still holds).
pub fn hold_name(code: u32) -> String {
    match hold_reason(code) {
        Some(reason) => reason.name().to_owned(),
        None => format!("hold-code-{code}"),
    }
}

impl ActionRecord {
    pub fn of(action: &Action) -> ActionRecord {
        ActionRecord {
            translation: action.translation,
            rotation: action.rotation,
            gripper: action.gripper,
            target: action.target,
            step_clipped: action.limited.step_clipped,
            workspace_clipped: action.limited.workspace_clipped,
            hold: hold_code(action.hold),
        }
    }

    /// Whether the robot must hold rather than move. An unknown code holds too.
    pub fn is_hold(&self) -> bool {
        self.hold != 0
    }
}

pub fn encode_action(action: &ActionRecord, out: &mut [u8]) {
    out[..ACTION_BYTES].fill(0);
    let mut put = |i: usize, v: f64| out[i * 8..i * 8 + 8].copy_from_slice(&v.to_le_bytes());
    for (i, v) in action.translation.iter().enumerate() {
        put(i, *v);
    }
    for (i, v) in action.rotation.unwrap_or_default().iter().enumerate() {
        put(3 + i, *v);
    }
    put(6, action.gripper.unwrap_or_default());
    for (i, v) in action.target.unwrap_or_default().iter().enumerate() {
        put(7 + i, *v);
    }
    let flag = |on: bool, bit: u32| if on { bit } else { 0 };
    let flags = flag(action.rotation.is_some(), ACTION_ROTATION)
        | flag(action.gripper.is_some(), ACTION_GRIPPER)
        | flag(action.target.is_some(), ACTION_TARGET)
        | flag(action.step_clipped, ACTION_STEP_CLIPPED)
        | flag(action.workspace_clipped, ACTION_WORKSPACE_CLIPPED);
    out[80..84].copy_from_slice(&flags.to_le_bytes());
    out[84..88].copy_from_slice(&action.hold.to_le_bytes());
}

/// A sample that is not an action record.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("action record of {found} bytes, expected {ACTION_BYTES}")]
pub struct ActionRecordError {
    pub found: usize,
}

pub fn decode_action(bytes: &[u8]) -> Result<ActionRecord, ActionRecordError> {
    if bytes.len() != ACTION_BYTES {
        return Err(ActionRecordError { found: bytes.len() });
    }
    let f = |i: usize| {
        let mut b = [0u8; 8];
        b.copy_from_slice(&bytes[i * 8..i * 8 + 8]);
        f64::from_le_bytes(b)
    };
    let u = |i: usize| u32::from_le_bytes([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]]);
    let flags = u(80);
    Ok(ActionRecord {
        translation: [f(0), f(1), f(2)],
        rotation: (flags & ACTION_ROTATION != 0).then(|| [f(3), f(4), f(5)]),
        gripper: (flags & ACTION_GRIPPER != 0).then(|| f(6)),
        target: (flags & ACTION_TARGET != 0).then(|| [f(7), f(8), f(9)]),
        step_clipped: flags & ACTION_STEP_CLIPPED != 0,
        workspace_clipped: flags & ACTION_WORKSPACE_CLIPPED != 0,
        hold: u(84),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_records_round_trip() {
        let a = ActionRecord {
            translation: [0.01, -0.02, 0.5],
            rotation: None,
            gripper: Some(1.0),
            target: Some([1.0, 2.0, 3.0]),
            step_clipped: true,
            workspace_clipped: false,
            hold: 0,
        };
        let mut bytes = [0u8; ACTION_BYTES];
        encode_action(&a, &mut bytes);
        assert_eq!(decode_action(&bytes).unwrap(), a);
        assert!(decode_action(&bytes[..10]).is_err());
    }

    #[test]
    fn hold_codes_round_trip_with_their_names() {
        use HoldReason::*;
        for reason in [
            LateFrame,
            MissingFrame,
            MalformedFrame,
            NonFiniteOutput,
            PeerLost,
            MissingPose,
        ] {
            let code = hold_code(Some(reason));
            assert_ne!(code, 0);
            assert_eq!(hold_reason(code), Some(reason));
            let serialized = serde_json::to_value(reason).unwrap();
            assert_eq!(hold_name(code), serialized.as_str().unwrap());
        }
        assert_eq!(hold_code(None), 0);
        assert_eq!(hold_name(99), "hold-code-99");
    }
}
