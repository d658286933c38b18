//! Synthetic eye-in-hand push world: scene, renderer, quasi-static dynamics and scripted expert.
//!
//! Deterministic by construction: every random draw comes from [`rng::SplitMix64`] and the
//! renderer uses only IEEE basic operations, `sqrt` and `floor`, so a seed reproduces the same
//! bytes on every machine.

pub mod camera;
pub mod dynamics;
pub mod error;
pub mod expert;
pub mod paired;
pub mod record;
pub mod render;
pub mod results;
/// The seeded RNG moved to the crate root (augment and models draw from it too).
pub use crate::rng;
pub mod robot;
pub mod scene;
pub mod synth_check;

pub use crate::rng::SplitMix64;
pub use dynamics::{
    SUCCESS_RADIUS_M, TIP_IN_CAMERA_M, TIP_RADIUS_M, camera_from_tip, step, success, world_from_tip,
};
pub use error::{LiveSimError, SimError};
pub use expert::{Demo, DemoFrame, ExpertOptions, StartSpread, play_demo, push_demo, start_pose};
pub use render::{SKY_COLOUR, encode_jpeg, render, render_with_depth, table_colour};
pub use scene::{
    Footprint, Intrinsics, PUCK_COLOUR, Puck, PuckShape, Scene, SceneKind, StaticObject,
    TARGET_COLOUR, TableTexture, camera_pose, camera_rotation, table_homography_b_from_a,
};
