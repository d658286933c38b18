//! Samplers written around a network: the reference's predictor-corrector for the
//! variance-exploding SDE (and score_sde's order of the same two steps), DDIM for
//! variance-preserving models, and a few-step Euler sampler of the probability-flow ODE.
//! Arithmetic is float64; the network is a closure, so the same code runs on an ONNX session
//! or on a closed-form score in tests.
//!
//! Conventions (recorded numbers in `fixtures/models/reference_sampler.json` come from an
//! independent numpy implementation of exactly this):
//! - VE: `sigma(t) = sigma_min * (sigma_max / sigma_min)^t`, `t_i = linspace(1, eps, N)`; the
//!   network is evaluated at `sigma(t_i)`.
//! - The predictor (reverse diffusion, SMLD discretisation) takes its `G` from the discrete
//!   table `exp(linspace(ln sigma_min, ln sigma_max, N))` at index `N-1-i`:
//!   `G = sqrt(table[N-1-i]^2 - table[N-2-i]^2)` (0 below index 0), as the reference's
//!   `VESDE.discretize` does with `t_i` on that grid.
//! - [`PcOrder::Reference`] (the DMD/PCNVS sampler): per step the predictor, then one
//!   Langevin corrector step; the output is the last corrector mean.
//!   [`PcOrder::ScoreSde`] (score_sde's `get_pc_sampler`): corrector, then predictor; the
//!   output is the last predictor mean.
//! - The corrector's step size: [`CorrectorNorm::Batch`] (the reference's `langevin_corrector`)
//!   takes the score's and the noise's norms per item, averages each over the batch and gives
//!   every item the one step; [`CorrectorNorm::PerView`] gives each item its own, which keeps a
//!   view independent of what it is batched with. A batch of one is the same either way.
//! - Noise: standard normals in C order, batch-major: the initial noise, then per step one
//!   draw for each of the two updates in the order they run (also on the last step).

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::rng::SplitMix64;

/// The variance-exploding noise schedule.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VeSchedule {
    pub sigma_min: f64,
    pub sigma_max: f64,
}

impl VeSchedule {
    /// PCNVS: sigma from 0.01 to 378.
    pub const PCNVS: VeSchedule = VeSchedule {
        sigma_min: 0.01,
        sigma_max: 378.0,
    };

    pub fn sigma(&self, t: f64) -> f64 {
        self.sigma_min * (self.sigma_max / self.sigma_min).powf(t)
    }
}

/// numpy's `linspace(start, stop, n)`, value for value (the last one exactly `stop`).
pub fn linspace(start: f64, stop: f64, n: usize) -> Vec<f64> {
    match n {
        0 => Vec::new(),
        1 => vec![start],
        _ => {
            let step = (stop - start) / (n - 1) as f64;
            let mut v: Vec<f64> = (0..n).map(|i| i as f64 * step + start).collect();
            v[n - 1] = stop;
            v
        }
    }
}

/// The network, evaluated on a batch: `(x, noise level) -> output`, same length as `x`.
pub type Network<'a, E> = dyn FnMut(&[f64], f64) -> Result<Vec<f64>, E> + 'a;

/// Standard normals for a batch: `item_len` from each item's own generator, so an item's
/// noise does not depend on what it is batched with.
pub fn normals(rngs: &mut [SplitMix64], item_len: usize) -> Vec<f64> {
    rngs.iter_mut()
        .flat_map(|rng| {
            (0..item_len)
                .map(move |_| rng.normal())
                .collect::<Vec<f64>>()
        })
        .collect()
}

/// In which order the two updates of a predictor-corrector step run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PcOrder {
    /// The reference's (`sample-imgs-multi.py`, PCNVS): predictor, then corrector; the
    /// corrector's mean is the output.
    #[default]
    Reference,
    /// score_sde's `get_pc_sampler`: corrector, then predictor; the predictor's mean is the
    /// output.
    ScoreSde,
}

#[derive(Debug, Clone, Copy)]
enum Update {
    Predictor,
    Corrector,
}

impl PcOrder {
    fn updates(self) -> [Update; 2] {
        match self {
            PcOrder::Reference => [Update::Predictor, Update::Corrector],
            PcOrder::ScoreSde => [Update::Corrector, Update::Predictor],
        }
    }
}

/// Whose norms set the Langevin corrector's step size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum CorrectorNorm {
    /// The reference's: per-item norms of the score and the noise averaged over the batch, one
    /// step for every item (a view depends on what it is batched with).
    #[default]
    Batch,
    /// Each item's own norms and step (a view is the same whatever the batch).
    PerView,
}

/// Predictor-corrector settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PcOptions {
    pub steps: usize,
    pub snr: f64,
    pub eps: f64,
    pub schedule: VeSchedule,
    pub order: PcOrder,
    pub corrector_norm: CorrectorNorm,
}

impl Default for PcOptions {
    /// The reference's settings: 500 steps (1000 network evaluations), SNR 0.075, its order,
    /// its batch-averaged corrector step.
    fn default() -> Self {
        PcOptions {
            steps: 500,
            snr: 0.075,
            eps: 1e-5,
            schedule: VeSchedule::PCNVS,
            order: PcOrder::Reference,
            corrector_norm: CorrectorNorm::Batch,
        }
    }
}

/// What one step did, for tests against recorded numbers and the reference's own sampler.
#[derive(Debug, Clone, PartialEq)]
pub struct PcStep {
    /// The noise level the network is evaluated at, `sigma(t_i)`.
    pub sigma: f64,
    /// The predictor's `G`.
    pub g: f64,
    /// The corrector's step size, per batch item.
    pub corrector_step: Vec<f64>,
    pub predictor_mean: Vec<f64>,
    pub predictor_x: Vec<f64>,
    pub corrector_mean: Vec<f64>,
    pub corrector_x: Vec<f64>,
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|a| a * a).sum::<f64>().sqrt()
}

/// The predictor's `G` at step `i` of `steps`, from the discrete sigma table.
pub fn predictor_g(schedule: &VeSchedule, steps: usize, i: usize) -> f64 {
    let table = |k: usize| {
        let (lo, hi) = (schedule.sigma_min.ln(), schedule.sigma_max.ln());
        linspace(lo, hi, steps)[k].exp()
    };
    let index = steps - 1 - i;
    let sigma = table(index);
    let adjacent = if index == 0 { 0.0 } else { table(index - 1) };
    (sigma * sigma - adjacent * adjacent).sqrt()
}

/// Reverse diffusion: `x_mean = x + G^2 score`, `x = x_mean + G z`, in place; returns x_mean.
fn predict(x: &mut [f64], score: &[f64], z: &[f64], big_g: f64) -> Vec<f64> {
    let mut mean = vec![0.0; x.len()];
    for k in 0..x.len() {
        mean[k] = x[k] + big_g * big_g * score[k];
        x[k] = mean[k] + big_g * z[k];
    }
    mean
}

/// The Langevin step size `2 (snr |z| / |score|)^2` of every item: from the item's own norms,
/// or from their batch means (the reference's `langevin_corrector`).
fn corrector_steps(
    score: &[f64],
    z: &[f64],
    snr: f64,
    item_len: usize,
    norm_of: CorrectorNorm,
) -> Vec<f64> {
    let item_len = item_len.max(1);
    let norms: Vec<(f64, f64)> = score
        .chunks(item_len)
        .zip(z.chunks(item_len))
        .map(|(g, z)| (norm(g), norm(z)))
        .collect();
    // A zero score (already at the mode) gives no step, not a division by zero.
    let step = |(g_norm, z_norm): (f64, f64)| {
        if g_norm > 0.0 {
            2.0 * (snr * z_norm / g_norm).powi(2)
        } else {
            0.0
        }
    };
    match norm_of {
        CorrectorNorm::PerView => norms.into_iter().map(step).collect(),
        CorrectorNorm::Batch => {
            let items = norms.len().max(1) as f64;
            let (g_sum, z_sum) = norms
                .iter()
                .fold((0.0, 0.0), |(g, z), (gi, zi)| (g + gi, z + zi));
            vec![step((g_sum / items, z_sum / items)); norms.len()]
        }
    }
}

/// One Langevin step at `snr`, in place; returns x_mean and the step sizes, per item.
fn correct(
    x: &mut [f64],
    score: &[f64],
    z: &[f64],
    snr: f64,
    item_len: usize,
    norm_of: CorrectorNorm,
) -> (Vec<f64>, Vec<f64>) {
    let steps = corrector_steps(score, z, snr, item_len, norm_of);
    let mut mean = vec![0.0; x.len()];
    for (item, &step) in steps.iter().enumerate() {
        let noise = (2.0 * step).sqrt();
        for k in item * item_len..(item + 1) * item_len {
            mean[k] = x[k] + step * score[k];
            x[k] = mean[k] + noise * z[k];
        }
    }
    (mean, steps)
}

/// Runs the predictor-corrector sampler on a batch of `rngs.len()` items of `item_len`
/// values; `score` is the score network. Returns the final mean (the corrector's in the
/// reference order, the predictor's in score_sde's) and, if `trace`, every step.
pub fn predictor_corrector<E>(
    item_len: usize,
    options: &PcOptions,
    rngs: &mut [SplitMix64],
    score: &mut Network<'_, E>,
    mut trace: Option<&mut Vec<PcStep>>,
) -> Result<Vec<f64>, E> {
    let sigma_max = options.schedule.sigma_max;
    let mut x: Vec<f64> = normals(rngs, item_len)
        .into_iter()
        .map(|z| z * sigma_max)
        .collect();
    let times = linspace(1.0, options.eps, options.steps);
    let mut out = x.clone();
    for (i, &t) in times.iter().enumerate() {
        let sigma = options.schedule.sigma(t);
        let big_g = predictor_g(&options.schedule, options.steps, i);
        let mut step = PcStep {
            sigma,
            g: big_g,
            corrector_step: Vec::new(),
            predictor_mean: Vec::new(),
            predictor_x: Vec::new(),
            corrector_mean: Vec::new(),
            corrector_x: Vec::new(),
        };
        for update in options.order.updates() {
            let g = score(&x, sigma)?;
            let z = normals(rngs, item_len);
            match update {
                Update::Predictor => {
                    step.predictor_mean = predict(&mut x, &g, &z, big_g);
                    step.predictor_x.clone_from(&x);
                }
                Update::Corrector => {
                    let (mean, sizes) = correct(
                        &mut x,
                        &g,
                        &z,
                        options.snr,
                        item_len,
                        options.corrector_norm,
                    );
                    (step.corrector_mean, step.corrector_step) = (mean, sizes);
                    step.corrector_x.clone_from(&x);
                }
            }
        }
        out.clone_from(match options.order {
            PcOrder::Reference => &step.corrector_mean,
            PcOrder::ScoreSde => &step.predictor_mean,
        });
        if let Some(trace) = trace.as_deref_mut() {
            trace.push(step);
        }
    }
    Ok(out)
}

/// A linear-beta variance-preserving schedule: `alpha_bar = cumprod(1 - beta)`.
pub fn vp_alpha_bar(beta_start: f64, beta_end: f64, steps: usize) -> Vec<f64> {
    let mut product = 1.0;
    linspace(beta_start, beta_end, steps)
        .into_iter()
        .map(|beta| {
            product *= 1.0 - beta;
            product
        })
        .collect()
}

/// Deterministic DDIM (eta = 0) over `sample_steps` evenly spaced timesteps
/// (`0, T/n, 2T/n, ...` visited from the last); `eps_model` predicts the noise given
/// `alpha_bar`.
pub fn ddim<E>(
    item_len: usize,
    alpha_bar: &[f64],
    sample_steps: usize,
    rngs: &mut [SplitMix64],
    eps_model: &mut Network<'_, E>,
) -> Result<Vec<f64>, E> {
    let n = rngs.len() * item_len;
    let mut x = normals(rngs, item_len);
    let stride = (alpha_bar.len() / sample_steps.max(1)).max(1);
    let timesteps: Vec<usize> = (0..alpha_bar.len()).step_by(stride).collect();
    for (i, &t) in timesteps.iter().enumerate().rev() {
        let ab = alpha_bar[t];
        let ab_prev = if i == 0 {
            1.0
        } else {
            alpha_bar[timesteps[i - 1]]
        };
        let eps = eps_model(&x, ab)?;
        for k in 0..n {
            let x0 = (x[k] - (1.0 - ab).sqrt() * eps[k]) / ab.sqrt();
            x[k] = ab_prev.sqrt() * x0 + (1.0 - ab_prev).sqrt() * eps[k];
        }
    }
    Ok(x)
}

/// Euler steps of the probability-flow ODE `dx/dsigma = -sigma * score(x, sigma)` on a
/// geometric sigma grid from sigma_max to sigma_min: a few-step deterministic sampler.
pub fn euler_ode<E>(
    item_len: usize,
    schedule: &VeSchedule,
    steps: usize,
    rngs: &mut [SplitMix64],
    score: &mut Network<'_, E>,
) -> Result<Vec<f64>, E> {
    let n = rngs.len() * item_len;
    let mut x: Vec<f64> = normals(rngs, item_len)
        .into_iter()
        .map(|z| z * schedule.sigma_max)
        .collect();
    let sigmas: Vec<f64> = (0..=steps)
        .map(|k| {
            schedule.sigma_max
                * (schedule.sigma_min / schedule.sigma_max).powf(k as f64 / steps as f64)
        })
        .collect();
    for k in 0..steps {
        let (s, s_next) = (sigmas[k], sigmas[k + 1]);
        let g = score(&x, s)?;
        for j in 0..n {
            x[j] += (s_next - s) * (-s * g[j]);
        }
    }
    Ok(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_batch_corrector_gives_every_item_the_step_of_the_mean_norms() {
        // Item 0: |score| 5, |z| 1; item 1: |score| 1, |z| 3.
        let score = [3.0, 4.0, 1.0, 0.0];
        let z = [1.0, 0.0, 0.0, 3.0];
        let per_view = corrector_steps(&score, &z, 0.5, 2, CorrectorNorm::PerView);
        let want = |g: f64, n: f64| 2.0 * (0.5 * n / g).powi(2);
        assert_eq!(per_view, vec![want(5.0, 1.0), want(1.0, 3.0)]);
        let batch = corrector_steps(&score, &z, 0.5, 2, CorrectorNorm::Batch);
        assert_eq!(batch, vec![want(3.0, 2.0); 2]);
        // A batch of one is the same either way.
        let one = |n| corrector_steps(&score[..2], &z[..2], 0.5, 2, n);
        assert_eq!(one(CorrectorNorm::Batch), one(CorrectorNorm::PerView));
    }
}
