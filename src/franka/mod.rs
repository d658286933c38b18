//! The Franka bridge: relative end-effector actions from the engine to a Franka Research 3 over
//! FCI (`franka-rs`), interpolated at 1 kHz within limits and checked as the robot checks them.
//! Conventions: `schemas/franka.md`.

pub mod bridge;
pub mod engine;
pub mod gripper;
pub mod guide;
pub mod history;
pub mod interpolate;
pub mod limits;
pub mod link;
pub mod poses;
pub mod target;
