//! The arguments every command that runs a graph takes (`run`, `up`), declared once and
//! flattened into each, so `--set`, `--metrics` and `--stamp-frames` mean one thing.

use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct GraphArgs {
    /// The graph file.
    pub file: PathBuf,
    /// Override a parameter: NODE.PARAM=VALUE (or graph.SETTING=VALUE, e.g.
    /// graph.mode=online); under `up`, passed on to every process, so they all run the same
    /// graph.
    #[arg(long = "set", value_name = "NODE.PARAM=VALUE")]
    pub set: Vec<String>,
    /// Write per-node metrics as JSON to FILE. Under `up`, each process writes its own, its
    /// name before the extension (metrics.json: metrics.camera.json, metrics.policy.json,
    /// ...); a restarted process writes its own run's.
    #[arg(long, value_name = "FILE")]
    pub metrics: Option<PathBuf>,
    /// With --metrics: stamp every frame at every node (sequence, when taken, when sent on,
    /// wall clock, so a frame is followed across processes) into the metrics, to follow live
    /// frames stage by stage (`bench live`).
    #[arg(long, requires = "metrics")]
    pub stamp_frames: bool,
}
