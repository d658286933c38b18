//! dmdflow: a streaming dataflow engine over MCAP robot logs that implements Diffusion Meets
//! DAgger. See ARCHITECTURE.md for the module map.

pub mod augment;
pub mod bulk;
pub mod cli;
pub mod clock;
pub mod codecs;
pub mod exit;
pub mod frame;
pub mod franka;
pub mod geometry;
pub mod graph;
pub mod hint;
pub mod import;
pub mod lerobot;
pub mod mcapio;
pub mod models;
pub mod operator;
pub mod ops;
pub mod output;
pub mod program;
pub mod raster;
pub mod rng;
pub mod runtime;
pub mod sim;
pub mod spanned;
pub mod train;
pub mod transport;
