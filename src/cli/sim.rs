//! `dmdflow sim`: the synthetic push scene's commands: record a demonstration, publish it as
//! a live camera, run it as a live robot, evaluate a policy in it, and the experiment.

use std::path::PathBuf;

use clap::Subcommand;

use super::{experiment, live};
use crate::exit;

#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// The scene as a live robot: publishes camera frames (with the camera pose) over shared
    /// memory at a set rate, applies the actions it receives with the push dynamics, records
    /// each episode to MCAP and reports success, deadline misses and latency.
    Robot(live::RobotArgs),
    /// Start the engine on a live graph and run N robot episodes from randomized starts
    /// against it; prints the success rate (with --report, a JSON report).
    Eval(live::EvalArgs),
    /// The learning loop end to end, in R replicates: record teleoperator-like expert demos
    /// (successful ones kept), augment them (warp and render), train BC, BC with image
    /// augmentation and DMD policies with the same budget, evaluate each (and two untrained
    /// floors) in lockstep on held-out seeds, and write results.md, results.json, results.png
    /// and training.json with paired tests over replicates.
    Experiment(Box<experiment::ExperimentArgs>),
    /// Record a demonstration (a scripted expert pushing the puck to the target, or play
    /// data) as an MCAP log with JPEG images, ground-truth poses and calibration.
    Record {
        /// The MCAP file to write.
        #[arg(long)]
        out: PathBuf,
        /// Seeds the scene layout, the start pose and the motion.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 320)]
        width: u32,
        #[arg(long, default_value_t = 240)]
        height: u32,
        #[arg(long, default_value_t = 90)]
        jpeg_quality: u8,
        /// Control (and camera) rate of the episode.
        #[arg(long, default_value_t = 10.0)]
        rate_hz: f64,
        /// Record this many steps of random play around the puck instead of an expert push.
        #[arg(long)]
        play_steps: Option<usize>,
        /// Start where the task is observable: near the hover pose behind the puck, facing
        /// the target, offsets up to SCALE times the demos' (1 for demonstrations), puck and
        /// target in view. Without it the start is anywhere over the table (schemas/sim.md).
        #[arg(long, value_name = "SCALE")]
        start_scale: Option<f64>,
        /// The world: push-flat (the 2 cm puck on the table) or push-3d (a 4-6 cm box to
        /// push and 2-4 static objects 5-15 cm tall beside its path; schemas/sim.md).
        #[arg(long, value_enum, default_value_t = crate::sim::SceneKind::PushFlat)]
        scene: crate::sim::SceneKind,
        /// Also write each frame's depth on /camera/depth (16UC1 millimetres, 0 for no
        /// reading, aligned to the colour image; schemas/conventions.md, "Depth").
        #[arg(long)]
        depth: bool,
    },
    /// Publish the scene's camera frames over iceoryx2 shared memory at a set rate, as a live
    /// camera process does (RGB8, the expert's episode, stamped with the wall clock).
    Camera {
        /// The iceoryx2 service to publish on.
        #[arg(long, default_value = "dmdflow/camera")]
        service: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 320)]
        width: u32,
        #[arg(long, default_value_t = 240)]
        height: u32,
        #[arg(long, default_value_t = 30.0)]
        rate_hz: f64,
        /// Frames to publish (the episode repeats); 0 for no end.
        #[arg(long, default_value_t = 0)]
        frames: u64,
    },
}

/// `dmdflow sim ...`.
pub(super) fn run(command: &SimCommand, quiet: bool) -> anyhow::Result<u8> {
    match command {
        SimCommand::Camera {
            service,
            seed,
            width,
            height,
            rate_hz,
            frames,
        } => {
            crate::sim::camera::publish(&crate::sim::camera::CameraOptions {
                service: service.clone(),
                seed: *seed,
                width: *width,
                height: *height,
                rate_hz: *rate_hz,
                frames: *frames,
            })?;
            Ok(exit::OK)
        }
        SimCommand::Robot(args) => live::sim_robot(args),
        SimCommand::Eval(args) => live::sim_eval(args),
        SimCommand::Experiment(args) => experiment::run(args, quiet),
        SimCommand::Record {
            out,
            seed,
            width,
            height,
            jpeg_quality,
            rate_hz,
            play_steps,
            start_scale,
            scene,
            depth,
        } => {
            let options = crate::sim::record::RecordOptions {
                out: out.clone(),
                seed: *seed,
                width: *width,
                height: *height,
                jpeg_quality: *jpeg_quality,
                play_steps: *play_steps,
                expert: crate::sim::ExpertOptions {
                    rate_hz: *rate_hz,
                    start: start_scale.map_or(crate::sim::StartSpread::Anywhere, |scale| {
                        crate::sim::StartSpread::Observable { scale }
                    }),
                    ..crate::sim::ExpertOptions::default()
                },
                scene: *scene,
                depth: *depth,
            };
            sim_record(&options, quiet)
        }
    }
}

/// `dmdflow sim record`.
fn sim_record(options: &crate::sim::record::RecordOptions, quiet: bool) -> anyhow::Result<u8> {
    let summary = crate::sim::record::record(options)?;
    if !quiet {
        println!(
            "wrote {}: {} frames, {} bytes, expert {}",
            summary.path.display(),
            summary.frames,
            summary.bytes,
            if summary.success {
                "succeeded"
            } else {
                "did not reach the target"
            }
        );
    }
    Ok(exit::OK)
}
