//! `dmdflow train`: the command line of the policy trainer (`crate::train`).

use std::path::PathBuf;

use super::exit;
use crate::train::{self, TrainError, TrainOptions};

/// Train a policy on shards written by shard-write (or a bulk run's output) and write it as
/// an ONNX model that policy-infer runs, with a JSON report and a loss plot.
#[derive(Debug, clap::Args)]
#[command(after_help = "\
Writes OUT/policy.onnx (the contract of schemas/models.md; its preprocessing travels in its
metadata), OUT/report.json (loss per step and epoch, sample counts by kind, the command, the
shards' manifest SHA-256s, ONNX-vs-trainer difference), OUT/loss.png and OUT/checkpoint/
(saved at every epoch's end; --resume continues from it). Same shards, options, seed and
(any --threads): the same policy.onnx bytes.

Example (behaviour cloning, then DMD, on the same shards):
  dmdflow train out/bulk --real-only --out out/policy-bc
  dmdflow train out/bulk --out out/policy-dmd")]
pub struct TrainArgs {
    /// Shard folders (with a manifest.json), or folders whose subfolders are (a bulk run's --out).
    #[arg(required = true, value_name = "SHARDS")]
    inputs: Vec<PathBuf>,
    /// The output folder.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Train on real views only (the behaviour-cloning baseline); synthesized ones are counted
    /// and left out.
    #[arg(long)]
    real_only: bool,
    /// Passes over the training set.
    #[arg(long, default_value_t = 10, value_name = "N")]
    epochs: usize,
    /// Total optimiser steps instead of --epochs (the same budget whatever the set's size).
    #[arg(long, value_name = "N")]
    steps: Option<u64>,
    /// Samples per step.
    #[arg(long, default_value_t = 32, value_name = "N")]
    batch: usize,
    /// The policy's input side in pixels (centre square of the view, resized).
    #[arg(long, default_value_t = 64, value_name = "PX")]
    input_size: u32,
    /// Adam's learning rate.
    #[arg(long = "lr", default_value_t = 1e-4, value_name = "RATE")]
    learning_rate: f64,
    /// Seeds the weights, the shuffling and the validation split.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Share of source frames (with their synthesized views) held out for validation.
    #[arg(long, default_value_t = 0.1, value_name = "FRACTION")]
    val_fraction: f64,
    /// Worker threads for the gradients, each taking whole chunks of 8 samples of a batch
    /// (so more than --batch / 8 do not help); 0 = every core (the model does not depend on it).
    #[arg(long, default_value_t = 0, value_name = "N")]
    threads: usize,
    /// Standard image augmentation, drawn afresh for every sample of every step from --seed:
    /// shifts of up to 1/16 of the input side (edges replicated) and brightness, contrast and
    /// saturation each scaled by 0.8-1.2. Validation and the exported model see plain images.
    #[arg(long)]
    augment_images: bool,
    /// Continue from OUT/checkpoint (same shards and options).
    #[arg(long)]
    resume: bool,
}

pub fn run(args: &TrainArgs, quiet: bool) -> u8 {
    let options = TrainOptions {
        inputs: args.inputs.clone(),
        out: args.out.clone(),
        real_only: args.real_only,
        epochs: args.epochs,
        steps: args.steps,
        batch: args.batch,
        input_size: args.input_size,
        seed: args.seed,
        learning_rate: args.learning_rate,
        val_fraction: args.val_fraction,
        augment_images: args.augment_images,
        threads: args.threads,
        resume: args.resume,
        progress: !quiet,
    };
    match train::train(&options, std::env::args().collect()) {
        Ok(report) => {
            if !quiet {
                let last = report.epochs.last();
                eprintln!(
                    "trained {} steps on {} real + {} synthesized samples ({} left out), {:.0} samples/s; final train loss {}, val loss {}",
                    report.steps,
                    report.train_samples.real,
                    report.train_samples.synthesized,
                    report.left_out_synthesized,
                    report.samples_per_second,
                    last.map_or("-".to_owned(), |e| format!("{:.4}", e.train_loss)),
                    last.and_then(|e| e.val_loss)
                        .map_or("-".to_owned(), |v| format!("{v:.4}")),
                );
                eprintln!(
                    "wrote {} (ONNX Runtime matches the trainer to {:.1e}), {}, {}",
                    args.out.join(train::MODEL_FILE).display(),
                    report.model.onnx_max_abs_diff,
                    args.out.join(train::REPORT_FILE).display(),
                    args.out.join(train::PLOT_FILE).display(),
                );
            }
            exit::OK
        }
        Err(e) => {
            eprintln!("error: {e}");
            match e {
                TrainError::Option { .. }
                | TrainError::NoCheckpoint { .. }
                | TrainError::ResumeMismatch { .. } => exit::INVALID,
                _ => exit::ERROR,
            }
        }
    }
}
