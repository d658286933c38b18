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

/// Why a live simulation (`sim camera`, `sim robot`) could not start or go on.
#[derive(Debug, Error)]
pub enum LiveSimError {
    #[error("{option} must be {expected}, found {found}")]
    Option {
        option: &'static str,
        expected: &'static str,
        found: String,
    },
    #[error("the expert's episode has no frames")]
    EmptyEpisode,
    #[error(
        "no engine subscribed to `{service}` within {wait_secs} s (start `dmdflow run` with a live graph)"
    )]
    NoEngine { service: String, wait_secs: f64 },
    #[error(
        "lockstep: no action for frame {sequence} on `{service}` within {timeout_secs} s (is the engine running?)"
    )]
    NoAnswer {
        sequence: u64,
        service: String,
        timeout_secs: f64,
    },
    #[error("service `{service}`: expected action records, found {found:?}")]
    NotActions {
        service: String,
        found: crate::transport::shm::ShmEncoding,
    },
    #[error("service `{service}`: {source}")]
    Action {
        service: String,
        #[source]
        source: crate::codecs::action_record::ActionRecordError,
    },
    #[error("cannot create the folder {}: {source}", dir.display())]
    Folder {
        dir: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Shm(#[from] crate::transport::shm::ShmError),
    #[error(transparent)]
    Sim(#[from] SimError),
    /// Boxed: the MCAP error is large, and this one travels by value on every call.
    #[error(transparent)]
    Mcap(Box<crate::mcapio::McapIoError>),
}

impl From<crate::mcapio::McapIoError> for LiveSimError {
    fn from(error: crate::mcapio::McapIoError) -> Self {
        LiveSimError::Mcap(Box::new(error))
    }
}
