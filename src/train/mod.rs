//! `dmdflow train`: fits a policy to the samples `shard-write` wrote and writes it as an ONNX
//! model that `policy-infer` runs. The method's recipe (image in, an MLP head per output, L1
//! loss to the labels, Adam), on the CPU, with a network whose forward and backward passes
//! are written here over `matrixmultiply`'s GEMM. Why not a framework: ARCHITECTURE.md,
//! "Training".
//!
//! - [`augment`]: the standard image augmentation (`--augment-images`);
//! - [`dataset`]: reading and preparing the shards, the validation split;
//! - [`network`]: the layers, their gradients, the parameter layout;
//! - [`export`]: the ONNX model in the contract, with the preprocessing in its metadata;
//! - [`plot`]: the loss curves as PNG.
//!
//! The output folder (`--out`): `policy.onnx`, `report.json`, `loss.png` and `checkpoint/`
//! (written at every epoch's end; `--resume` continues from it). Same shards, options and
//! seed give the same model bytes, whatever the thread count: a batch is cut into chunks of
//! a fixed size, each chunk's gradient is one batched pass computed on one thread, and the
//! chunks' gradients are summed in batch order.

pub mod augment;
pub mod checkpoint;
pub mod dataset;
pub mod export;
mod fit;
pub mod network;
pub mod plot;

use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::output;

use crate::models::policy::{Policy, PolicyError, PolicyOutput, Preprocess};
use crate::models::runtime::Device as OrtDevice;
use checkpoint::Fingerprint;
use dataset::{Counts, Dataset, DatasetError, DatasetOptions, Example, SourceFolder};
use fit::Fitted;
use network::{Heads, Layout};

/// File names inside the output folder.
pub const MODEL_FILE: &str = "policy.onnx";
pub const REPORT_FILE: &str = "report.json";
pub const PLOT_FILE: &str = "loss.png";
pub const CHECKPOINT_DIR: &str = "checkpoint";

/// The largest ONNX-versus-trainer difference an exported policy may show on real inputs
/// before the export is refused (the tests hold it to 1e-4; the two only differ in the order
/// their kernels sum in).
pub const PARITY_LIMIT: f32 = 1e-3;

/// Everything `dmdflow train` is told.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TrainOptions {
    /// Shard folders, or folders whose subfolders are (a bulk run's output).
    pub inputs: Vec<PathBuf>,
    pub out: PathBuf,
    /// Train on real views only: the behaviour-cloning baseline.
    pub real_only: bool,
    /// Passes over the training set (ignored when `steps` is given).
    pub epochs: usize,
    /// Total optimiser steps, overriding `epochs`.
    pub steps: Option<u64>,
    pub batch: usize,
    /// The policy's input side in pixels.
    pub input_size: u32,
    pub seed: u64,
    pub learning_rate: f64,
    pub val_fraction: f64,
    /// Standard image augmentation on the fly (`augment`: colour jitter, small shifts), drawn
    /// per sample and step from `seed`.
    #[serde(default)]
    pub augment_images: bool,
    /// Worker threads for the gradients (each computes whole chunks of a batch); 0 = every
    /// core. The result does not depend on it.
    pub threads: usize,
    /// Continue from `out/checkpoint` instead of starting afresh.
    pub resume: bool,
    /// Show a progress bar and per-epoch lines.
    pub progress: bool,
}

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error("{what} must be {expected}, got {found}")]
    Option {
        what: &'static str,
        expected: &'static str,
        found: String,
    },
    #[error("could not {action} {}: {source}", path.display())]
    Io {
        action: &'static str,
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: {detail}", path.display())]
    Checkpoint { path: PathBuf, detail: String },
    #[error("--resume: {} holds no checkpoint (train without --resume first)", path.display())]
    NoCheckpoint { path: PathBuf },
    #[error(
        "--resume: the checkpoint in {} was made with {field} = {saved}, this run has {now}; resume with the same options or start afresh without --resume",
        path.display()
    )]
    ResumeMismatch {
        path: PathBuf,
        field: &'static str,
        saved: String,
        now: String,
    },
    #[error("the loss became {loss} at step {step}: lower --lr, or check the labels")]
    Diverged { step: u64, loss: f64 },
    #[error("the exported policy {} does not run in ONNX Runtime: {source}", path.display())]
    Runtime {
        path: PathBuf,
        source: Box<PolicyError>,
    },
    #[error(
        "the exported policy differs from the trained network by {diff:e} on `{key}` (limit {PARITY_LIMIT:e}): the export is wrong, not written"
    )]
    Parity { key: String, diff: f32 },
    #[error("could not draw the loss plot: {0}")]
    Plot(Box<image::ImageError>),
    #[error(transparent)]
    Output(Box<output::OutputError>),
    #[error("could not start a training thread: {0}")]
    Thread(std::io::Error),
}

/// One epoch's line in the report.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EpochRecord {
    pub epoch: usize,
    /// Optimiser steps taken when the epoch ended.
    pub step: u64,
    pub train_loss: f64,
    /// Null when there is no validation split.
    pub val_loss: Option<f64>,
    pub samples_per_second: f64,
}

/// What `report.json` holds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainReport {
    /// The command line, as given.
    pub command: Vec<String>,
    pub options: TrainOptions,
    pub threads: usize,
    pub heads: Heads,
    pub translation_units: String,
    pub preprocess: Preprocess,
    pub folders: Vec<SourceFolder>,
    pub train_samples: Counts,
    pub validation_samples: Counts,
    /// Synthesized samples in the shards that `--real-only` left out.
    pub left_out_synthesized: usize,
    pub parameters: usize,
    pub epochs: Vec<EpochRecord>,
    /// Training loss of every step (batch mean).
    pub step_loss: Vec<f64>,
    pub steps: u64,
    /// Epoch this run resumed after, if it resumed.
    pub resumed_after_epoch: Option<usize>,
    /// Training samples per second of this run's loop.
    pub samples_per_second: f64,
    pub model: ModelRecord,
}

/// The written model.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModelRecord {
    pub file: String,
    pub bytes: u64,
    pub sha256: String,
    /// Largest |ONNX Runtime - trainer| over every output of the checked examples.
    pub onnx_max_abs_diff: f32,
    pub onnx_checked_examples: usize,
}

impl TrainOptions {
    fn validate(&self) -> Result<(), TrainError> {
        let bad = |what, expected, found: String| {
            Err(TrainError::Option {
                what,
                expected,
                found,
            })
        };
        if self.batch == 0 {
            return bad("--batch", "at least 1", self.batch.to_string());
        }
        if self.epochs == 0 && self.steps.is_none() {
            return bad("--epochs", "at least 1", "0".to_owned());
        }
        if self.steps == Some(0) {
            return bad("--steps", "at least 1", "0".to_owned());
        }
        if (self.input_size as usize) < network::MIN_INPUT || self.input_size > 512 {
            return bad(
                "--input-size",
                "between 16 (the network's total stride) and 512",
                self.input_size.to_string(),
            );
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return bad("--lr", "a positive number", self.learning_rate.to_string());
        }
        if !(0.0..1.0).contains(&self.val_fraction) {
            return bad("--val-fraction", "in [0, 1)", self.val_fraction.to_string());
        }
        if self.inputs.is_empty() {
            return bad("the shard folders", "at least one", "none".to_owned());
        }
        Ok(())
    }
}

/// Trains, exports and writes the output folder; returns the report it wrote.
pub fn train(options: &TrainOptions, command: Vec<String>) -> Result<TrainReport, TrainError> {
    options.validate()?;
    let threads = match options.threads {
        0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
        n => n,
    };
    let preprocess = Preprocess::imagenet(options.input_size);
    let data = dataset::load(&DatasetOptions {
        paths: options.inputs.clone(),
        real_only: options.real_only,
        val_fraction: options.val_fraction,
        seed: options.seed,
        preprocess: preprocess.clone(),
    })?;
    let heads = Heads {
        rotation: data.rotation,
        gripper: data.gripper,
    };
    let layout = Layout::new(options.input_size as usize, heads);
    let fingerprint = Fingerprint::of(options, &data);
    create_dir(&options.out)?;
    let fitted = fit::fit(options, &data, &layout, &preprocess, fingerprint, threads)?;
    let model = write_model(options, &data, &layout, &fitted, &preprocess)?;
    let report = TrainReport {
        command,
        options: options.clone(),
        threads,
        heads,
        translation_units: data.translation_units.clone(),
        preprocess,
        folders: data.folders.clone(),
        train_samples: data.train_counts(),
        validation_samples: data.validation_counts(),
        left_out_synthesized: data.left_out_synthesized,
        parameters: layout.parameters,
        epochs: fitted.state.epochs.clone(),
        step_loss: fitted.state.step_loss.clone(),
        steps: fitted.state.step,
        resumed_after_epoch: fitted.resumed_after_epoch,
        samples_per_second: fitted.samples_per_second,
        model,
    };
    write_report(&options.out, &report)?;
    Ok(report)
}

/// Writes the ONNX model through the `output` commit cycle, checks the staged file in ONNX
/// Runtime against the trainer's own forward pass and only then commits it; a model that is
/// not the trained network is removed, never left behind.
fn write_model(
    options: &TrainOptions,
    data: &Dataset,
    layout: &Layout,
    fitted: &Fitted,
    preprocess: &Preprocess,
) -> Result<ModelRecord, TrainError> {
    let heads: Vec<&str> = layout.heads.iter().map(|(h, _, _)| h.name()).collect();
    let facts = serde_json::json!({
        "architecture": "convnet",
        "heads": heads,
        "translation_units": data.translation_units,
        "trained_by": format!("dmdflow {}", env!("CARGO_PKG_VERSION")),
        "real_only": options.real_only,
        "augment_images": options.augment_images,
        "steps": fitted.state.step,
        "seed": options.seed,
    });
    let onnx = export::onnx_bytes(layout, &fitted.params, preprocess, &facts);
    let model_path = options.out.join(MODEL_FILE);
    let output_error = |e: output::OutputError| TrainError::Output(Box::new(e));
    let mut staged = output::PartialFile::create(&model_path).map_err(output_error)?;
    // Flushed, not committed: ONNX Runtime reads the staged file by its `.partial` name.
    let written = staged.write_all(&onnx).and_then(|()| staged.flush());
    if let Err(source) = written {
        let _ = staged.remove();
        return Err(TrainError::Io {
            action: "write",
            path: model_path,
            source,
        });
    }
    let checked = parity_examples(data);
    let parity = check_parity(
        staged.partial_path(),
        layout,
        &fitted.params,
        &checked,
        preprocess,
    );
    let diff = match parity {
        Ok(diff) => diff,
        Err(e) => {
            let _ = staged.remove();
            return Err(e);
        }
    };
    let committed = staged.commit().map_err(output_error)?;
    Ok(ModelRecord {
        file: MODEL_FILE.to_owned(),
        bytes: committed.bytes,
        sha256: committed.digest().map_err(output_error)?,
        onnx_max_abs_diff: diff,
        onnx_checked_examples: checked.len(),
    })
}

/// The examples whose ONNX outputs are compared with the trainer's: the first few of the
/// validation split (or of the training split when there is none).
fn parity_examples(data: &Dataset) -> Vec<&Example> {
    let pool = if data.validation.is_empty() {
        &data.train
    } else {
        &data.validation
    };
    pool.iter().take(8).collect()
}

/// Runs the model at `path` in ONNX Runtime on `examples`; returns the largest absolute
/// difference from `network::forward` over every output.
fn check_parity(
    path: &Path,
    layout: &Layout,
    params: &[f32],
    examples: &[&Example],
    preprocess: &Preprocess,
) -> Result<f32, TrainError> {
    let runtime = |source| TrainError::Runtime {
        path: path.to_path_buf(),
        source: Box::new(source),
    };
    let mut policy = Policy::open(
        path,
        OrtDevice::Cpu,
        1,
        crate::models::runtime::IdleThreads::Spin,
    )
    .map_err(runtime)?;
    let mut worst = 0.0f32;
    for example in examples {
        let mut input = Vec::new();
        preprocess.normalise_into(&example.pixels, &mut input);
        let (onnx, _) = policy.run(&input, 1).map_err(runtime)?;
        let ours = to_policy_output(layout, network::forward(layout, params, &input));
        let diff = max_difference(&ours, &onnx[0]);
        if diff.is_nan() || diff > PARITY_LIMIT {
            return Err(TrainError::Parity {
                key: example.key.clone(),
                diff,
            });
        }
        worst = worst.max(diff);
    }
    Ok(worst)
}

/// The largest absolute difference between two predictions (NaN if either has one).
pub fn max_difference(a: &PolicyOutput, b: &PolicyOutput) -> f32 {
    let mut pairs: Vec<(f32, f32)> = a.translation.iter().copied().zip(b.translation).collect();
    if let (Some(x), Some(y)) = (a.rotation, b.rotation) {
        pairs.extend(x.into_iter().zip(y));
    }
    if let (Some(x), Some(y)) = (a.gripper, b.gripper) {
        pairs.push((x, y));
    }
    pairs
        .into_iter()
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, |m, d| {
            if d.is_nan() || m.is_nan() {
                f32::NAN
            } else {
                m.max(d)
            }
        })
}

fn to_policy_output(layout: &Layout, outputs: network::Outputs) -> PolicyOutput {
    let mut prediction = PolicyOutput {
        translation: [0.0; 3],
        rotation: None,
        gripper: None,
    };
    for ((head, _, _), values) in layout.heads.iter().zip(outputs) {
        match head {
            network::Head::Translation => {
                prediction.translation = [values[0], values[1], values[2]]
            }
            network::Head::Rotation => {
                prediction.rotation = Some([values[0], values[1], values[2]])
            }
            network::Head::Gripper => prediction.gripper = Some(values[0]),
        }
    }
    prediction
}

/// `report.json` and `loss.png`, each written whole and renamed into place.
fn write_report(out: &Path, report: &TrainReport) -> Result<(), TrainError> {
    let train_points: Vec<(u64, f64)> = report
        .epochs
        .iter()
        .map(|e| (e.step, e.train_loss))
        .collect();
    let val_points: Vec<(u64, f64)> = report
        .epochs
        .iter()
        .filter_map(|e| e.val_loss.map(|v| (e.step, v)))
        .collect();
    let png = plot::loss_png(&plot::Curves {
        step_loss: &report.step_loss,
        train: &train_points,
        validation: &val_points,
    })
    .map_err(|e| TrainError::Plot(Box::new(e)))?;
    let plot_path = out.join(PLOT_FILE);
    publish(&plot_path, &png)?;
    let report_path = out.join(REPORT_FILE);
    // Invariant: the report is plain data.
    let json = serde_json::to_vec_pretty(report).expect("serialisable report");
    publish(&report_path, &json)
}

/// A trained network as the trainer holds it, loaded from an output folder's checkpoint:
/// what the ONNX model is checked against.
pub struct Trained {
    layout: Layout,
    params: Vec<f32>,
    preprocess: Preprocess,
}

impl Trained {
    /// Loads `out/checkpoint`'s weights with the layout `out/report.json` names.
    pub fn load(out: &Path) -> Result<Trained, TrainError> {
        let report_path = out.join(REPORT_FILE);
        let bytes = std::fs::read(&report_path).map_err(|source| TrainError::Io {
            action: "read",
            path: report_path.clone(),
            source,
        })?;
        let report: TrainReport =
            serde_json::from_slice(&bytes).map_err(|e| TrainError::Checkpoint {
                path: report_path.clone(),
                detail: format!("not a training report: {e}"),
            })?;
        let layout = Layout::new(report.preprocess.side as usize, report.heads);
        let params = checkpoint::load_params(&out.join(CHECKPOINT_DIR), layout.parameters)?;
        Ok(Trained {
            layout,
            params,
            preprocess: report.preprocess,
        })
    }

    /// The network's prediction for one RGB8 image, prepared as the model's metadata says.
    pub fn predict(
        &self,
        rgb: &[u8],
        width: u32,
        height: u32,
    ) -> Result<PolicyOutput, PolicyError> {
        let mut input = Vec::new();
        self.preprocess.apply(rgb, width, height, &mut input)?;
        Ok(to_policy_output(
            &self.layout,
            network::forward(&self.layout, &self.params, &input),
        ))
    }
}

/// Writes a whole file through the `output` commit cycle (`.partial`, then renamed).
fn publish(path: &Path, bytes: &[u8]) -> Result<(), TrainError> {
    output::write_atomic(path, bytes)
        .map(drop)
        .map_err(|e| TrainError::Output(Box::new(e)))
}

fn create_dir(dir: &Path) -> Result<(), TrainError> {
    std::fs::create_dir_all(dir).map_err(|source| TrainError::Io {
        action: "create",
        path: dir.to_path_buf(),
        source,
    })
}
