//! The training loop: seeded shuffles, batches whose gradient is the fixed-order sum of
//! per-sample gradients (computed on worker threads, so the thread count changes the speed
//! and never the result), Adam, validation and a checkpoint at every epoch's end.

use std::time::Instant;

use super::augment;
use super::checkpoint::{self, CheckpointState, Fingerprint, Vectors};
use super::dataset::{Dataset, Example};
use super::network::{self, Head, Layout, Targets};
use super::{CHECKPOINT_DIR, EpochRecord, TrainError, TrainOptions};
use crate::models::policy::Preprocess;
use crate::rng::SplitMix64;

/// Samples whose gradients one worker sums before handing the sum back; the batch's gradient
/// is the sum of these partial sums in batch order.
const GROUP: usize = 4;
const BETA1: f32 = 0.9;
const BETA2: f32 = 0.999;
const EPSILON: f32 = 1e-8;

/// The network after training, with what the report needs of the run.
pub struct Fitted {
    pub params: Vec<f32>,
    pub state: CheckpointState,
    pub resumed_after_epoch: Option<usize>,
    pub samples_per_second: f64,
}

/// Adam (no weight decay), its moments kept beside the parameters.
struct Adam {
    moment1: Vec<f32>,
    moment2: Vec<f32>,
    learning_rate: f32,
}

impl Adam {
    /// One update with the gradient of step `step` (1-based: bias correction uses it).
    fn update(&mut self, params: &mut [f32], grad: &[f32], step: u64) {
        let t = step as i32;
        let correction1 = 1.0 - BETA1.powi(t);
        let correction2 = 1.0 - BETA2.powi(t);
        for (((p, g), m), v) in params
            .iter_mut()
            .zip(grad)
            .zip(&mut self.moment1)
            .zip(&mut self.moment2)
        {
            *m = BETA1 * *m + (1.0 - BETA1) * g;
            *v = BETA2 * *v + (1.0 - BETA2) * g * g;
            let m_hat = *m / correction1;
            let v_hat = *v / correction2;
            *p -= self.learning_rate * m_hat / (v_hat.sqrt() + EPSILON);
        }
    }
}

/// Which augmentation draw a training sample gets: the run's seed, the optimiser step and the
/// sample's position in its batch (so the draw does not depend on which thread computes it).
#[derive(Debug, Clone, Copy)]
struct Draw {
    seed: u64,
    step: u64,
    position: usize,
}

/// A sample's normalised image (augmented when `draw` is given) and labels, head by head.
fn prepared(
    example: &Example,
    layout: &Layout,
    preprocess: &Preprocess,
    draw: Option<Draw>,
) -> (Vec<f32>, Targets) {
    let mut image = Vec::new();
    match draw {
        Some(d) => {
            let mut rng = augment::sample_rng(d.seed, d.step, d.position);
            let side = preprocess.side as usize;
            let pixels = augment::augmented(&example.pixels, side, &mut rng);
            preprocess.normalise_into(&pixels, &mut image);
        }
        None => preprocess.normalise_into(&example.pixels, &mut image),
    }
    let targets = layout
        .heads
        .iter()
        .map(|(head, _, _)| match head {
            Head::Translation => example.translation.to_vec(),
            Head::Rotation => example.rotation.unwrap_or_default().to_vec(),
            Head::Gripper => vec![example.gripper.unwrap_or_default()],
        })
        .collect();
    (image, targets)
}

/// The batch's mean loss; `grad` becomes its gradient. `augment` is the seed and step of the
/// batch's augmentation draws, when the run augments.
#[expect(
    clippy::too_many_arguments,
    reason = "the loop's state, passed once per step"
)]
fn batch_gradient(
    layout: &Layout,
    params: &[f32],
    batch: &[&Example],
    preprocess: &Preprocess,
    augment: Option<(u64, u64)>,
    threads: usize,
    partials: &mut Vec<Vec<f32>>,
    grad: &mut [f32],
) -> Result<f64, TrainError> {
    let groups: Vec<&[&Example]> = batch.chunks(GROUP).collect();
    partials.resize_with(groups.len(), || vec![0.0; layout.parameters]);
    let mut losses = vec![0.0f64; groups.len()];
    let workers = threads.min(groups.len()).max(1);
    let work = |index: usize, partial: &mut Vec<f32>| -> f64 {
        partial.fill(0.0);
        let mut loss = 0.0;
        for (j, example) in groups[index].iter().enumerate() {
            let draw = augment.map(|(seed, step)| Draw {
                seed,
                step,
                position: index * GROUP + j,
            });
            let (image, targets) = prepared(example, layout, preprocess, draw);
            loss += network::gradient(layout, params, &image, &targets, batch.len(), partial);
        }
        loss
    };
    std::thread::scope(|scope| -> Result<(), TrainError> {
        // Worker w takes groups w, w + workers, ...: which thread computes a group does not
        // change what it computes.
        let mut slots: Vec<Vec<(usize, &mut Vec<f32>, &mut f64)>> =
            (0..workers).map(|_| Vec::new()).collect();
        for (i, (partial, loss)) in partials.iter_mut().zip(losses.iter_mut()).enumerate() {
            slots[i % workers].push((i, partial, loss));
        }
        let mut handles = Vec::new();
        for (w, slot) in slots.into_iter().enumerate() {
            let work = &work;
            let handle = std::thread::Builder::new()
                .name(format!("train-{w}"))
                .spawn_scoped(scope, move || {
                    for (i, partial, loss) in slot {
                        *loss = work(i, partial);
                    }
                })
                .map_err(TrainError::Thread)?;
            handles.push(handle);
        }
        for handle in handles {
            // A worker panics only on a bug; carry the panic on rather than hide it.
            if let Err(panic) = handle.join() {
                std::panic::resume_unwind(panic);
            }
        }
        Ok(())
    })?;
    grad.fill(0.0);
    for partial in partials.iter().take(groups.len()) {
        for (g, p) in grad.iter_mut().zip(partial) {
            *g += p;
        }
    }
    Ok(losses.iter().sum::<f64>() / batch.len() as f64)
}

/// A seeded Fisher-Yates permutation of `0..n` for one epoch.
fn permutation(n: usize, seed: u64, epoch: u64) -> Vec<usize> {
    let mut rng = SplitMix64::derive(seed, 0x5348_0000 + epoch);
    let mut order: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        order.swap(i, j);
    }
    order
}

/// The per-sample mean loss over `examples`, or `None` when there are none.
fn mean_loss(
    layout: &Layout,
    params: &[f32],
    examples: &[Example],
    preprocess: &Preprocess,
) -> Option<f64> {
    if examples.is_empty() {
        return None;
    }
    let total: f64 = examples
        .iter()
        .map(|e| {
            let (image, targets) = prepared(e, layout, preprocess, None);
            network::loss(layout, params, &image, &targets)
        })
        .sum();
    Some(total / examples.len() as f64)
}

/// Trains until the step budget is spent, from scratch or from the checkpoint.
pub fn fit(
    options: &TrainOptions,
    data: &Dataset,
    layout: &Layout,
    preprocess: &Preprocess,
    fingerprint: Fingerprint,
    threads: usize,
) -> Result<Fitted, TrainError> {
    let checkpoint_dir = options.out.join(CHECKPOINT_DIR);
    let (vectors, mut state, resumed_after_epoch) = if options.resume {
        let (vectors, state) = checkpoint::load(&checkpoint_dir, &fingerprint, layout.parameters)?;
        let after = state.epochs.last().map(|e| e.epoch);
        (vectors, state, after)
    } else {
        let vectors = Vectors {
            params: layout.init(options.seed),
            moment1: vec![0.0; layout.parameters],
            moment2: vec![0.0; layout.parameters],
        };
        let state = CheckpointState {
            fingerprint,
            epochs: Vec::new(),
            step_loss: Vec::new(),
            step: 0,
        };
        (vectors, state, None)
    };
    let mut params = vectors.params;
    let mut adam = Adam {
        moment1: vectors.moment1,
        moment2: vectors.moment2,
        learning_rate: options.learning_rate as f32,
    };
    let batches_per_epoch = data.train.len().div_ceil(options.batch) as u64;
    let total_steps = options
        .steps
        .unwrap_or(batches_per_epoch * options.epochs as u64);
    let progress = Progress::new(options.progress, total_steps, state.step);
    let started = Instant::now();
    let mut samples_this_run = 0usize;
    let mut grad = vec![0.0f32; layout.parameters];
    let mut partials = Vec::new();
    let mut epoch = state.epochs.last().map_or(0, |e| e.epoch + 1);
    while state.step < total_steps {
        let epoch_started = Instant::now();
        let order = permutation(data.train.len(), options.seed, epoch as u64);
        let (mut loss_sum, mut seen) = (0.0, 0usize);
        for chunk in order.chunks(options.batch) {
            if state.step >= total_steps {
                break;
            }
            let batch: Vec<&Example> = chunk.iter().map(|&i| &data.train[i]).collect();
            let loss = batch_gradient(
                layout,
                &params,
                &batch,
                preprocess,
                options
                    .augment_images
                    .then_some((options.seed, state.step + 1)),
                threads,
                &mut partials,
                &mut grad,
            )?;
            if !loss.is_finite() || grad.iter().any(|g| !g.is_finite()) {
                return Err(TrainError::Diverged {
                    step: state.step + 1,
                    loss,
                });
            }
            state.step += 1;
            adam.update(&mut params, &grad, state.step);
            state.step_loss.push(loss);
            loss_sum += loss * batch.len() as f64;
            seen += batch.len();
            samples_this_run += batch.len();
            progress.step(state.step, loss, samples_this_run, started);
        }
        let record = EpochRecord {
            epoch,
            step: state.step,
            train_loss: loss_sum / seen.max(1) as f64,
            val_loss: mean_loss(layout, &params, &data.validation, preprocess),
            samples_per_second: seen as f64 / epoch_started.elapsed().as_secs_f64().max(1e-9),
        };
        progress.epoch(&record);
        state.epochs.push(record);
        let vectors = Vectors {
            params,
            moment1: std::mem::take(&mut adam.moment1),
            moment2: std::mem::take(&mut adam.moment2),
        };
        checkpoint::save(&checkpoint_dir, &vectors, &state)?;
        params = vectors.params;
        adam.moment1 = vectors.moment1;
        adam.moment2 = vectors.moment2;
        epoch += 1;
    }
    progress.finish();
    Ok(Fitted {
        params,
        state,
        resumed_after_epoch,
        samples_per_second: samples_this_run as f64 / started.elapsed().as_secs_f64().max(1e-9),
    })
}

/// The progress bar (terminal) or nothing, and one line per epoch.
struct Progress {
    bar: Option<indicatif::ProgressBar>,
    lines: bool,
}

impl Progress {
    fn new(enabled: bool, total: u64, done: u64) -> Progress {
        use std::io::IsTerminal;
        let bar = (enabled && std::io::stderr().is_terminal()).then(|| {
            let bar = indicatif::ProgressBar::new(total);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} steps {msg}",
                )
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            bar.set_position(done);
            bar
        });
        Progress {
            bar,
            lines: enabled,
        }
    }

    fn step(&self, step: u64, loss: f64, samples: usize, started: Instant) {
        if let Some(bar) = &self.bar {
            bar.set_position(step);
            let rate = samples as f64 / started.elapsed().as_secs_f64().max(1e-9);
            bar.set_message(format!("loss {loss:.4}, {rate:.0} samples/s"));
        }
    }

    fn epoch(&self, record: &EpochRecord) {
        if !self.lines {
            return;
        }
        let val = record
            .val_loss
            .map_or("-".to_owned(), |v| format!("{v:.4}"));
        let line = format!(
            "epoch {}: step {}, train loss {:.4}, val loss {val}, {:.0} samples/s",
            record.epoch, record.step, record.train_loss, record.samples_per_second
        );
        match &self.bar {
            Some(bar) => bar.println(line),
            None => eprintln!("{line}"),
        }
    }

    fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}
