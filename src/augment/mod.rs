//! The method's own computations, free of the engine: sampling camera perturbations,
//! reprojecting an image to a perturbed camera, computing action labels, and writing and
//! previewing training shards. Operators in `ops` wrap these.

pub mod label;
pub mod perturb;
pub mod preview;
pub mod rectify;
pub mod sample;
pub mod shard;
pub mod shard_read;
pub mod trajectory;
pub mod warp;
