//! `dmdflow import`: recordings in other layouts (the reference's trajectory folders, TUM)
//! written as MCAP logs the graphs read.

use std::path::PathBuf;

use clap::Subcommand;

use crate::exit;
use crate::runtime;

#[derive(Debug, Subcommand)]
pub enum ImportCommand {
    /// Reference-layout trajectory folders (images/%05d.jpg; raw_labels.json,
    /// camera_trajectory.csv or sparse/0/images.txt; optional gripper_state.json): one MCAP log
    /// each, OUT/<folder>.mcap. raw_labels.json gives the poses where present, stamped from a
    /// camera_trajectory.csv beside it (which must hold the same poses) or at --rate-hz.
    Reference {
        /// Trajectory folders.
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// The folder the logs go to.
        #[arg(long)]
        out: PathBuf,
        /// Pinhole intrinsics of the images: FX,FY,CX,CY in pixels, as OpenCV calibrates
        /// them (pixel centres at integers).
        #[arg(long, value_name = "FX,FY,CX,CY")]
        intrinsics: String,
        /// Frame rate, for stamps where the poses have no times (COLMAP, raw_labels.json
        /// alone; the reference's GoPro logs are 59.94). Such a folder is refused without it
        /// (exit 2): the task horizons are in seconds, so a guessed rate would change them.
        #[arg(long)]
        rate_hz: Option<f64>,
        /// Quality gate: a demonstration with more lost frames (no valid pose) is not
        /// written (the reference's 10).
        #[arg(long, default_value_t = 10)]
        max_lost: u64,
        /// Quality gate: a demonstration with fewer valid frames is not written (the
        /// reference's 60).
        #[arg(long, default_value_t = 60)]
        min_valid: u64,
        /// The camera is a fisheye (Kannala-Brandt / OpenCV fisheye, as UMI's GoPro) with
        /// these coefficients; `--intrinsics` is then its K. The calibration says so, for
        /// `decode`'s `fisheye_calibration` to rectify the images.
        #[arg(long, value_name = "K1,K2,K3,K4")]
        fisheye: Option<String>,
    },
    /// A plain image folder with a TUM trajectory (timestamp tx ty tz qx qy qz qw).
    Tum {
        /// The image folder: files named by their time in seconds (1305031102.175304.png) or
        /// by frame number (00012.jpg, stamped at --rate-hz).
        images: PathBuf,
        /// The TUM trajectory file.
        #[arg(long)]
        trajectory: PathBuf,
        /// The MCAP log to write.
        #[arg(long)]
        out: PathBuf,
        /// Pinhole intrinsics of the images: FX,FY,CX,CY in pixels, as OpenCV calibrates
        /// them (pixel centres at integers).
        #[arg(long, value_name = "FX,FY,CX,CY")]
        intrinsics: String,
        #[arg(long, default_value_t = 10.0)]
        rate_hz: f64,
    },
}

pub(super) fn import(command: &ImportCommand, quiet: bool) -> anyhow::Result<u8> {
    use crate::import::{self, ImportOptions};
    let (intrinsics, rate_hz) = match command {
        ImportCommand::Reference {
            intrinsics,
            rate_hz,
            ..
        } => (intrinsics, *rate_hz),
        ImportCommand::Tum {
            intrinsics,
            rate_hz,
            ..
        } => (intrinsics, Some(*rate_hz)),
    };
    let intrinsics = match import::parse_intrinsics(intrinsics) {
        Ok(k) => k,
        Err(e) => {
            eprintln!("error: --intrinsics {e}");
            return Ok(exit::INVALID);
        }
    };
    let gates = match command {
        ImportCommand::Reference {
            max_lost,
            min_valid,
            ..
        } => import::DemoGates {
            max_lost_frames: *max_lost,
            min_valid_frames: *min_valid,
        },
        // A TUM trajectory has no lost frames to count; every image in its span is kept.
        ImportCommand::Tum { .. } => import::DemoGates {
            max_lost_frames: u64::MAX,
            min_valid_frames: 0,
        },
    };
    let fisheye = match command {
        ImportCommand::Reference {
            fisheye: Some(text),
            ..
        } => match import::parse_fisheye(text) {
            Ok(d) => Some(d),
            Err(e) => {
                eprintln!("error: --fisheye {e}");
                return Ok(exit::INVALID);
            }
        },
        _ => None,
    };
    let options = ImportOptions {
        intrinsics,
        rate_hz,
        gates,
        fisheye,
    };
    let mut code = exit::OK;
    let mut report = |result: Result<import::ImportSummary, import::ImportError>| match result {
        Ok(s) => {
            if !quiet {
                println!("{s}");
            }
            if s.dropped > 0 {
                code = code.max(exit::DATA_LOST);
            }
        }
        // A folder refused for want of --rate-hz is a usage error: nothing was lost.
        Err(e @ import::ImportError::RateNeeded { .. }) => {
            eprintln!("error: {}", runtime::error_chain(&e));
            code = code.max(exit::INVALID);
        }
        Err(e) => {
            eprintln!("error: {}", runtime::error_chain(&e));
            code = exit::DATA_LOST;
        }
    };
    match command {
        ImportCommand::Reference { dirs, out, .. } => {
            for dir in dirs {
                report(import::reference::import(dir, out, &options));
            }
        }
        ImportCommand::Tum {
            images,
            trajectory,
            out,
            ..
        } => report(import::tum::import(images, trajectory, out, &options)),
    }
    Ok(code)
}
