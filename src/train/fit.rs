//! The training loop: seeded shuffles, batches cut into chunks of a fixed size whose
//! gradients (each one batched pass over its samples, on a worker thread) are summed in
//! batch order, so the thread count changes the speed and never the result; Adam,
//! validation and a checkpoint at every epoch's end.

use std::time::Instant;

use super::augment;
use super::checkpoint::{self, CheckpointState, Fingerprint, Vectors};
use super::dataset::{Dataset, Example};
use super::network::{self, Head, Layout, Targets};
use super::{CHECKPOINT_DIR, EpochRecord, TrainError, TrainOptions};
use crate::models::policy::Preprocess;
use crate::rng::SplitMix64;

/// Samples one forward and backward pass carries together (the last chunk of a batch may be
/// smaller). Fixed here, never from the thread count: which samples share a chunk sets the
/// order of the sums inside its GEMMs, so it is part of the result; the threads only decide
/// which worker computes which chunk. 8 gives the default batch of 32 four chunks (a worker
/// each on up to 4 cores) and the last convolution's GEMM 128 columns at 64 px; 4 and 16
/// ran at the same rate per CPU-second here (one thread, 64 px, 2026-12-25, a loaded
/// machine: within its noise of about 15%).
const CHUNK: usize = 8;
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

/// The normalised images of `examples` one after the other (each augmented when `augment`,
/// the run's seed and the step, is given; `first` is the first example's position in its
/// batch) and their labels.
fn prepared_chunk(
    examples: &[&Example],
    first: usize,
    layout: &Layout,
    preprocess: &Preprocess,
    augment: Option<(u64, u64)>,
    images: &mut Vec<f32>,
) -> Vec<Targets> {
    images.clear();
    let mut targets = Vec::with_capacity(examples.len());
    for (j, example) in examples.iter().enumerate() {
        let draw = augment.map(|(seed, step)| Draw {
            seed,
            step,
            position: first + j,
        });
        let (image, t) = prepared(example, layout, preprocess, draw);
        images.extend_from_slice(&image);
        targets.push(t);
    }
    targets
}

/// What one worker thread keeps from step to step.
#[derive(Default)]
struct Worker {
    network: network::Workspace,
    images: Vec<f32>,
}

/// Runs `work(chunk, slot, worker)` for every slot on up to `threads` threads: worker `w`
/// takes slots `w`, `w + workers`, ... in turn, so which thread fills a slot (and what its
/// workspace held before) does not change what it computes.
fn on_workers<S: Send>(
    threads: usize,
    slots: &mut [S],
    workers: &mut Vec<Worker>,
    work: impl Fn(usize, &mut S, &mut Worker) + Sync,
) -> Result<(), TrainError> {
    let count = threads.min(slots.len()).max(1);
    if workers.len() < count {
        workers.resize_with(count, Worker::default);
    }
    if count == 1 {
        for (i, slot) in slots.iter_mut().enumerate() {
            work(i, slot, &mut workers[0]);
        }
        return Ok(());
    }
    std::thread::scope(|scope| -> Result<(), TrainError> {
        let mut shares: Vec<Vec<(usize, &mut S)>> = (0..count).map(|_| Vec::new()).collect();
        for (i, slot) in slots.iter_mut().enumerate() {
            shares[i % count].push((i, slot));
        }
        let mut handles = Vec::new();
        for (w, (share, worker)) in shares.into_iter().zip(workers.iter_mut()).enumerate() {
            let work = &work;
            let handle = std::thread::Builder::new()
                .name(format!("train-{w}"))
                .spawn_scoped(scope, move || {
                    for (i, slot) in share {
                        work(i, slot, worker);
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
    })
}

/// A chunk's gradient and summed loss.
#[derive(Default)]
struct Partial {
    grad: Vec<f32>,
    loss: f64,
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
    state: &mut StepState,
    grad: &mut [f32],
) -> Result<f64, TrainError> {
    let chunks: Vec<&[&Example]> = batch.chunks(CHUNK).collect();
    state.partials.resize_with(chunks.len(), Partial::default);
    let partials = &mut state.partials[..chunks.len()];
    on_workers(
        threads,
        partials,
        &mut state.workers,
        |index, partial, worker| {
            let targets = prepared_chunk(
                chunks[index],
                index * CHUNK,
                layout,
                preprocess,
                augment,
                &mut worker.images,
            );
            partial.grad.clear();
            partial.grad.resize(layout.parameters, 0.0);
            partial.loss = network::chunk_gradient(
                layout,
                params,
                &worker.images,
                &targets,
                batch.len(),
                &mut worker.network,
                &mut partial.grad,
            );
        },
    )?;
    // The chunks' sums in batch order: the same additions whatever the thread count.
    grad.fill(0.0);
    let mut loss = 0.0;
    for partial in partials.iter() {
        for (g, p) in grad.iter_mut().zip(&partial.grad) {
            *g += p;
        }
        loss += partial.loss;
    }
    Ok(loss / batch.len() as f64)
}

/// The buffers the loop reuses from step to step.
#[derive(Default)]
struct StepState {
    partials: Vec<Partial>,
    workers: Vec<Worker>,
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

/// The per-sample mean loss over `examples`, or `None` when there are none: chunk by chunk
/// on the workers, the chunks' sums added in order.
fn mean_loss(
    layout: &Layout,
    params: &[f32],
    examples: &[Example],
    preprocess: &Preprocess,
    threads: usize,
    workers: &mut Vec<Worker>,
) -> Result<Option<f64>, TrainError> {
    if examples.is_empty() {
        return Ok(None);
    }
    let all: Vec<&Example> = examples.iter().collect();
    let chunks: Vec<&[&Example]> = all.chunks(CHUNK).collect();
    let mut sums = vec![0.0f64; chunks.len()];
    on_workers(threads, &mut sums, workers, |index, sum, worker| {
        let targets = prepared_chunk(
            chunks[index],
            index * CHUNK,
            layout,
            preprocess,
            None,
            &mut worker.images,
        );
        *sum = network::chunk_loss(
            layout,
            params,
            &worker.images,
            &targets,
            &mut worker.network,
        );
    })?;
    Ok(Some(sums.iter().sum::<f64>() / examples.len() as f64))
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
    let mut step_state = StepState::default();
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
                &mut step_state,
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
        let (validation, workers) = (&data.validation, &mut step_state.workers);
        let val_loss = mean_loss(layout, &params, validation, preprocess, threads, workers)?;
        let record = EpochRecord {
            epoch,
            step: state.step,
            train_loss: loss_sum / seen.max(1) as f64,
            val_loss,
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::dataset::Kind;
    use crate::train::network::Heads;

    fn examples(side: usize, n: usize) -> Vec<Example> {
        let mut rng = SplitMix64::new(11);
        (0..n)
            .map(|i| Example {
                key: format!("sample-{i}"),
                kind: Kind::Real,
                pixels: (0..3 * side * side).map(|_| rng.next_u64() as u8).collect(),
                translation: [0.01 * i as f32, -0.02, 0.03],
                rotation: Some([0.1, 0.0, -0.1]),
                gripper: Some((i % 2) as f32),
            })
            .collect()
    }

    /// The gradient and loss of a batch, as bits, for 1 to 5 threads: a batch of 21 is
    /// chunks of 8, 8 and 5, so the threads share them evenly, unevenly and with threads to
    /// spare; with augmentation, so the per-position draws are covered too. And the
    /// validation loss over the same examples.
    #[test]
    fn the_thread_count_changes_no_bit_of_a_batch_gradient_or_a_validation_loss() {
        let side = 24;
        let layout = Layout::new(
            side,
            Heads {
                rotation: true,
                gripper: true,
            },
        );
        let params = layout.init(4);
        let preprocess = Preprocess::imagenet(side as u32);
        let data = examples(side, 21);
        let batch: Vec<&Example> = data.iter().collect();
        let run = |threads: usize| {
            let mut state = StepState::default();
            let mut grad = vec![0.0f32; layout.parameters];
            let loss = batch_gradient(
                &layout,
                &params,
                &batch,
                &preprocess,
                Some((9, 3)),
                threads,
                &mut state,
                &mut grad,
            )
            .unwrap();
            let val = mean_loss(
                &layout,
                &params,
                &data,
                &preprocess,
                threads,
                &mut state.workers,
            )
            .unwrap()
            .unwrap();
            let bits: Vec<u32> = grad.iter().map(|g| g.to_bits()).collect();
            (loss.to_bits(), val.to_bits(), bits)
        };
        let one = run(1);
        assert!(one.2.iter().any(|&b| b != 0), "a gradient at all");
        for threads in 2..=5 {
            assert!(run(threads) == one, "{threads} threads differ from 1");
        }
    }
}
