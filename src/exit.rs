//! Process exit codes, as documented in the README and `dmdflow --help`. They live at the
//! bottom of the module order because bulk runs compute them as well as the command line.

pub const OK: u8 = 0;
pub const ERROR: u8 = 1;
pub const INVALID: u8 = 2;
pub const DATA_LOST: u8 = 3;
/// Finished, but every output is empty: not a success.
pub const NOTHING_WRITTEN: u8 = 4;
pub const INTERRUPTED: u8 = 130;
