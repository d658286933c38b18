//! The learned models, run on the real ONNX Runtime: finding and loading the runtime,
//! model contracts checked when a session opens, and the samplers of the diffusion
//! synthesizer.

pub mod contract;
pub mod diffusion;
pub mod policy;
pub mod runtime;
pub mod sampler;
