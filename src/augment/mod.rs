//! The method's own computations, free of the engine: sampling camera perturbations,
//! reprojecting an image to a perturbed camera, computing action labels, and writing and
//! previewing training shards. Operators in `ops` wrap these.

/// The operators an augmentation chains after perturb-sample, by name: their declarations
/// and perturb-sample's plan (`ops::perturb_sample`) read these, so neither names the other.
pub const SYNTHESIZE_OPERATOR: &str = "synthesize";
pub const LABEL_OPERATOR: &str = "label";

pub mod depth_warp;
pub mod label;
pub mod perturb;
pub mod preview;
pub mod rectify;
pub mod sample;
pub mod shard;
pub mod shard_read;
pub mod trajectory;
pub mod warp;
