//! The operators, one module each. Each declares its ports and parameters (an
//! [`OperatorKind`](crate::operator::OperatorKind)) and implements its runtime trait.

pub mod action_guard;
pub mod decode;
pub mod discard;
pub mod frame_log;
pub mod gst_source;
pub mod image_files;
pub mod label;
pub mod lerobot_write;
pub mod mcap_sink;
pub mod mcap_source;
pub mod nvs_pairs;
pub mod perturb_sample;
pub mod policy_infer;
pub mod pose_join;
pub mod registry;
pub mod shard_write;
pub mod shm_sink;
pub mod shm_source;
pub mod synthesize;
pub mod test_pattern;
