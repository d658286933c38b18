//! Errors of the simulator (`SimError`), each variant carrying the values that were wrong.

use thiserror::Error;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum SimError {
    #[error("RGB buffer for {width}x{height} must hold {expected} bytes, got {actual}")]
    BufferSize {
        width: u32,
        height: u32,
        expected: usize,
        actual: usize,
    },
    #[error("JPEG quality must be in 1..=100, got {quality}")]
    JpegQuality { quality: u8 },
    #[error("JPEG encoding of a {width}x{height} image failed: {message}")]
    Jpeg {
        width: u32,
        height: u32,
        message: String,
    },
    #[error("expert option {name} = {value} is invalid: {requirement}")]
    InvalidOption {
        name: &'static str,
        value: f64,
        requirement: &'static str,
    },
}
