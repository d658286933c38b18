//! MCAP file I/O for the engine: an indexed, chunk-by-chunk reader ([`LogReader`]), an atomic
//! writer ([`LogWriter`]), a file inspector ([`inspect()`]) and the one error type they share.

mod error;
pub mod inspect;
pub mod reader;
mod scan;
#[cfg(test)]
pub(crate) mod testing;
pub mod writer;

pub use error::McapIoError;
pub use inspect::{ChannelReport, InspectReport, inspect};
pub use reader::{
    LINEAR_FALLBACK_LIMIT_BYTES, LogReader, ReadMessage, ReadOptions, read_metadata, read_raw_topic,
};
pub use writer::{LogWriter, WriteSummary};
