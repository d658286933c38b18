//! Samplers written around a network: the reference's predictor-corrector for the
//! variance-exploding SDE, DDIM for variance-preserving models, and a few-step Euler sampler
//! of the probability-flow ODE. Arithmetic is float64; the network is a closure, so the same
//! code runs on an ONNX session or on a closed-form score in tests.
//!
//! Conventions (recorded numbers in `fixtures/models/reference_sampler.json` come from an
//! independent numpy implementation of exactly this):
//! - VE: `sigma(t) = sigma_min * (sigma_max / sigma_min)^t`, `t_i = linspace(1, eps, N)`.
//! - Each step: one Langevin corrector step, then the reverse-diffusion predictor with
//!   `G = sqrt(sigma(t_i)^2 - sigma(t_(i+1))^2)` (`sigma(t_N) = 0`); the output is the last
//!   predictor mean. The corrector's step size uses norms per batch item (score_sde averages
//!   over the batch; per item keeps a sample independent of what it is batched with).
//! - Noise: standard normals in C order, batch-major: the initial noise, then per step the
//!   corrector's and the predictor's (also drawn on the last step).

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

/// Predictor-corrector settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PcOptions {
    pub steps: usize,
    pub snr: f64,
    pub eps: f64,
    pub schedule: VeSchedule,
}

impl Default for PcOptions {
    /// DMD's settings: 500 steps (1000 network evaluations), SNR 0.075.
    fn default() -> Self {
        PcOptions {
            steps: 500,
            snr: 0.075,
            eps: 1e-5,
            schedule: VeSchedule::PCNVS,
        }
    }
}

/// What one step did, for tests against recorded numbers.
#[derive(Debug, Clone, PartialEq)]
pub struct PcStep {
    pub sigma: f64,
    pub g: f64,
    pub corrector_step: Vec<f64>,
    pub corrector_x: Vec<f64>,
    pub x_mean: Vec<f64>,
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|a| a * a).sum::<f64>().sqrt()
}

/// Runs the predictor-corrector sampler on a batch of `batch` items of equal size; `score`
/// is the score network. Returns the final mean and, if `trace`, every step.
pub fn predictor_corrector<E>(
    item_len: usize,
    options: &PcOptions,
    rngs: &mut [SplitMix64],
    score: &mut Network<'_, E>,
    mut trace: Option<&mut Vec<PcStep>>,
) -> Result<Vec<f64>, E> {
    let batch = rngs.len();
    let n = batch * item_len;
    let sigma_max = options.schedule.sigma_max;
    let mut x: Vec<f64> = normals(rngs, item_len)
        .into_iter()
        .map(|z| z * sigma_max)
        .collect();
    let times = linspace(1.0, options.eps, options.steps);
    let mut x_mean = x.clone();
    for (i, &t) in times.iter().enumerate() {
        let sigma = options.schedule.sigma(t);
        // Corrector: one Langevin step at the target signal-to-noise ratio.
        let g = score(&x, sigma)?;
        let z = normals(rngs, item_len);
        let mut steps = Vec::with_capacity(batch);
        for b in 0..batch {
            let range = b * item_len..(b + 1) * item_len;
            let (g_norm, z_norm) = (norm(&g[range.clone()]), norm(&z[range.clone()]));
            let step = if g_norm > 0.0 {
                2.0 * (options.snr * z_norm / g_norm).powi(2)
            } else {
                0.0
            };
            let noise = (2.0 * step).sqrt();
            for k in range {
                x[k] = x[k] + step * g[k] + noise * z[k];
            }
            steps.push(step);
        }
        let corrector_x = trace.is_some().then(|| x.clone());
        // Predictor: reverse diffusion to the next noise level.
        let next = times
            .get(i + 1)
            .map_or(0.0, |&t1| options.schedule.sigma(t1));
        let big_g = (sigma * sigma - next * next).sqrt();
        let g = score(&x, sigma)?;
        let z = normals(rngs, item_len);
        for k in 0..n {
            x_mean[k] = x[k] + big_g * big_g * g[k];
            x[k] = x_mean[k] + big_g * z[k];
        }
        if let Some(trace) = trace.as_deref_mut() {
            trace.push(PcStep {
                sigma,
                g: big_g,
                corrector_step: steps,
                corrector_x: corrector_x.unwrap_or_default(),
                x_mean: x_mean.clone(),
            });
        }
    }
    Ok(x_mean)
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
