//! `dmdflow bench`: measurements of the live path and of the depth synthesizer.

use clap::Subcommand;

use super::live;
use crate::exit;

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Latency of the live loop (needs the policy model; see docs/live.md).
    Live(live::BenchLiveArgs),
    /// The plane warp and the depth reprojection (exact and RealSense-like depth) against the
    /// exact render at the experiment's push perturbations, on push-flat and push-3d: PSNR,
    /// valid fraction, the pushed object's position error and time per view (docs/benchmarks.md).
    DepthWarp(DepthWarpBenchArgs),
}

#[derive(Debug, clap::Args)]
pub struct DepthWarpBenchArgs {
    /// Episode seeds 0..SEEDS, one expert demo each.
    #[arg(long, default_value_t = 20)]
    seeds: u64,
    #[arg(long, default_value_t = 320)]
    width: u32,
    #[arg(long, default_value_t = 240)]
    height: u32,
    /// Also run the forward splat beside the mesh (the comparison that chose the mesh).
    #[arg(long)]
    splat: bool,
}

/// `dmdflow bench depth-warp`: one table per scene and depth source, on stdout.
pub(super) fn depth_warp(args: &DepthWarpBenchArgs) -> anyhow::Result<u8> {
    use crate::augment::depth_warp::Method;
    use crate::sim::synth_check::{CheckOptions, DepthSource, Synth, check, table_markdown};
    let mut synths = vec![Synth::Warp, Synth::Depth(Method::Mesh)];
    if args.splat {
        synths.push(Synth::Depth(Method::Splat));
    }
    for scene in [
        crate::sim::SceneKind::Push3d,
        crate::sim::SceneKind::PushFlat,
    ] {
        for depth in [DepthSource::Exact, DepthSource::RealSense] {
            let options = CheckOptions {
                scene,
                seeds: (0..args.seeds).collect(),
                width: args.width,
                height: args.height,
                depth,
                synths: synths.clone(),
            };
            let results = check(&options)?;
            println!("{}", table_markdown(&options, &results));
        }
    }
    Ok(exit::OK)
}
