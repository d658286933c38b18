//! `dmdflow bench`: measurements of the live path.

use clap::Subcommand;

use super::live;

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Latency of the live loop (needs the policy model; see docs/live.md).
    Live(live::BenchLiveArgs),
}
