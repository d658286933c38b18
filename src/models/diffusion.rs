//! The diffusion synthesizer's models and its pipeline: encode the source view to a latent,
//! sample the target view's latent with a score network conditioned on the source latent and
//! a ray map of the relative pose, decode it. Contracts in `schemas/models.md`.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Vector3};
use ort::session::Session;
use ort::value::TensorRef;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::contract::{self, Contract, ContractError, Dim, TensorSpec};
use super::runtime::{self, Device, RuntimeError};
use super::sampler::{self, PcOptions, VeSchedule};
use crate::frame::Intrinsics;
use crate::geometry::opencv_to_opengl;
use crate::rng::SplitMix64;

/// Image side the models take, and the latent grid it maps to.
pub const IMAGE_SIZE: usize = 256;
pub const LATENT_SIZE: usize = 32;
pub const LATENT_CHANNELS: usize = 4;
const LATENT_LEN: usize = LATENT_CHANNELS * LATENT_SIZE * LATENT_SIZE;

use Dim::{Batch, Fixed};

const fn t(name: &'static str, shape: &'static [Dim]) -> TensorSpec {
    TensorSpec {
        name,
        shape,
        optional: false,
    }
}

/// Image in [-1, 1] to latent.
pub const ENCODER: Contract = Contract {
    kind: "encoder",
    inputs: &[t("image", &[Batch, Fixed(3), Fixed(256), Fixed(256)])],
    outputs: &[t("latent", &[Batch, Fixed(4), Fixed(32), Fixed(32)])],
};

/// Latent to image in [-1, 1].
pub const DECODER: Contract = Contract {
    kind: "decoder",
    inputs: &[t("latent", &[Batch, Fixed(4), Fixed(32), Fixed(32)])],
    outputs: &[t("image", &[Batch, Fixed(3), Fixed(256), Fixed(256)])],
};

/// The score of the noisy target latent for the VE SDE, given the source latent and rays.
pub const CONDITIONED_SCORE: Contract = Contract {
    kind: "conditioned VE score",
    inputs: &[
        t("x", &[Batch, Fixed(4), Fixed(32), Fixed(32)]),
        t("sigma", &[Batch]),
        t("cond", &[Batch, Fixed(4), Fixed(32), Fixed(32)]),
        t("rays", &[Batch, Fixed(6), Fixed(32), Fixed(32)]),
    ],
    outputs: &[t("score", &[Batch, Fixed(4), Fixed(32), Fixed(32)])],
};

/// The noise of the target latent for a variance-preserving model, given the source latent
/// and rays (sampled with DDIM).
pub const CONDITIONED_EPS: Contract = Contract {
    kind: "conditioned VP epsilon",
    inputs: &[
        t("x", &[Batch, Fixed(4), Fixed(32), Fixed(32)]),
        t("alpha_bar", &[Batch]),
        t("cond", &[Batch, Fixed(4), Fixed(32), Fixed(32)]),
        t("rays", &[Batch, Fixed(6), Fixed(32), Fixed(32)]),
    ],
    outputs: &[t("eps", &[Batch, Fixed(4), Fixed(32), Fixed(32)])],
};

/// Which sampler draws the target latent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum SamplerKind {
    /// The reference's predictor-corrector (2 network calls per step).
    #[default]
    PredictorCorrector,
    /// Euler steps of the probability-flow ODE (1 call per step): few-step.
    Euler,
    /// Deterministic DDIM for variance-preserving (epsilon) models: linear betas 1e-4 to
    /// 0.02 over 1000 steps, `steps` evenly spaced.
    Ddim,
}

#[derive(Debug, Clone, thiserror::Error)]
pub enum DiffusionError {
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    #[error(transparent)]
    Contract(#[from] ContractError),
    #[error("{}: inference failed: {detail}", path.display())]
    Run { path: PathBuf, detail: String },
    #[error(
        "the diffusion synthesizer takes {IMAGE_SIZE}x{IMAGE_SIZE} RGB8 views, found {width}x{height}"
    )]
    Size { width: u32, height: u32 },
}

struct Model {
    path: PathBuf,
    session: Session,
}

impl Model {
    fn open(
        path: &Path,
        contract: &Contract,
        device: Device,
        threads: usize,
    ) -> Result<Model, DiffusionError> {
        let session = runtime::open_session(path, device, threads)?;
        contract::check(&session, contract, path)?;
        Ok(Model {
            path: path.to_path_buf(),
            session,
        })
    }

    /// Runs with float32 inputs `(name, shape, data)`; returns output `output`.
    fn run(
        &mut self,
        inputs: &[(&'static str, Vec<usize>, &[f32])],
        output: &str,
    ) -> Result<Vec<f32>, DiffusionError> {
        let fail = |e: ort::Error| DiffusionError::Run {
            path: self.path.clone(),
            detail: e.to_string(),
        };
        let mut values = Vec::with_capacity(inputs.len());
        for (name, shape, data) in inputs {
            values.push((
                std::borrow::Cow::Borrowed(*name),
                ort::session::SessionInputValue::from(
                    TensorRef::from_array_view((shape.clone(), *data)).map_err(fail)?,
                ),
            ));
        }
        let outputs = self.session.run(values).map_err(|e| DiffusionError::Run {
            path: self.path.clone(),
            detail: e.to_string(),
        })?;
        let (_, data) =
            outputs[output]
                .try_extract_tensor::<f32>()
                .map_err(|e| DiffusionError::Run {
                    path: self.path.clone(),
                    detail: e.to_string(),
                })?;
        Ok(data.to_vec())
    }
}

/// One view to synthesize.
pub struct Request<'a> {
    /// The source view, RGB8, 256x256.
    pub source_rgb: &'a [u8],
    pub intrinsics: Intrinsics,
    /// The target camera's pose in the source camera (OpenCV axes): `t_from_tilde`.
    pub source_from_target: Isometry3<f64>,
    /// The view's own noise stream.
    pub rng: SplitMix64,
}

/// Where the three models are.
#[derive(Debug, Clone)]
pub struct DiffusionPaths {
    pub encoder: PathBuf,
    pub score: PathBuf,
    pub decoder: PathBuf,
}

/// How the synthesizer samples and where it runs.
#[derive(Debug, Clone, Copy)]
pub struct DiffusionOptions {
    pub sampler: SamplerKind,
    pub steps: usize,
    pub snr: f64,
    pub device: Device,
    pub threads: usize,
}

/// The three models and the sampler settings.
pub struct Diffusion {
    encoder: Model,
    score: Model,
    decoder: Model,
    sampler: SamplerKind,
    steps: usize,
    snr: f64,
}

/// Per-pixel rays of the target camera on the latent grid, in the source camera's frame and
/// the model's OpenGL axes: direction (unit) then camera centre, `[6, 32, 32]`.
pub fn ray_map(k: &Intrinsics, source_from_target: &Isometry3<f64>) -> Vec<f32> {
    let gl = opencv_to_opengl(source_from_target);
    let centre = gl.translation.vector;
    let cell_w = f64::from(k.width) / LATENT_SIZE as f64;
    let cell_h = f64::from(k.height) / LATENT_SIZE as f64;
    let plane = LATENT_SIZE * LATENT_SIZE;
    let mut rays = vec![0.0f32; 6 * plane];
    for j in 0..LATENT_SIZE {
        for i in 0..LATENT_SIZE {
            let u = (i as f64 + 0.5) * cell_w;
            let v = (j as f64 + 0.5) * cell_h;
            // The pixel's ray in the target camera: OpenCV axes, then flipped to OpenGL's.
            let cv = Vector3::new((u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0);
            let direction = (gl.rotation * Vector3::new(cv.x, -cv.y, -cv.z)).normalize();
            let p = j * LATENT_SIZE + i;
            for c in 0..3 {
                rays[c * plane + p] = direction[c] as f32;
                rays[(3 + c) * plane + p] = centre[c] as f32;
            }
        }
    }
    rays
}

/// RGB8 HWC to [-1, 1] CHW.
fn to_model(rgb: &[u8], out: &mut Vec<f32>) {
    let plane = IMAGE_SIZE * IMAGE_SIZE;
    let start = out.len();
    out.resize(start + 3 * plane, 0.0);
    for (p, px) in rgb.chunks_exact(3).enumerate() {
        for c in 0..3 {
            out[start + c * plane + p] = f32::from(px[c]) / 127.5 - 1.0;
        }
    }
}

/// [-1, 1] CHW to RGB8 HWC.
fn from_model(chw: &[f32]) -> Vec<u8> {
    let plane = IMAGE_SIZE * IMAGE_SIZE;
    let mut rgb = vec![0u8; 3 * plane];
    for p in 0..plane {
        for c in 0..3 {
            rgb[p * 3 + c] = ((chw[c * plane + p] + 1.0) * 127.5)
                .round()
                .clamp(0.0, 255.0) as u8;
        }
    }
    rgb
}

impl Diffusion {
    pub fn open(
        paths: &DiffusionPaths,
        options: &DiffusionOptions,
    ) -> Result<Diffusion, DiffusionError> {
        let (device, threads) = (options.device, options.threads);
        Ok(Diffusion {
            encoder: Model::open(&paths.encoder, &ENCODER, device, threads)?,
            score: Model::open(
                &paths.score,
                if options.sampler == SamplerKind::Ddim {
                    &CONDITIONED_EPS
                } else {
                    &CONDITIONED_SCORE
                },
                device,
                threads,
            )?,
            decoder: Model::open(&paths.decoder, &DECODER, device, threads)?,
            sampler: options.sampler,
            steps: options.steps,
            snr: options.snr,
        })
    }

    /// Synthesizes a batch of views; returns RGB8 images and the time spent in the networks.
    pub fn synthesize(
        &mut self,
        requests: Vec<Request<'_>>,
    ) -> Result<(Vec<Vec<u8>>, Duration), DiffusionError> {
        let batch = requests.len();
        let mut images = Vec::with_capacity(batch * 3 * IMAGE_SIZE * IMAGE_SIZE);
        let mut rays = Vec::with_capacity(batch * 6 * LATENT_SIZE * LATENT_SIZE);
        let mut rngs = Vec::with_capacity(batch);
        for r in requests {
            if r.source_rgb.len() != 3 * IMAGE_SIZE * IMAGE_SIZE {
                return Err(DiffusionError::Size {
                    width: r.intrinsics.width,
                    height: r.intrinsics.height,
                });
            }
            to_model(r.source_rgb, &mut images);
            rays.extend(ray_map(&r.intrinsics, &r.source_from_target));
            rngs.push(r.rng);
        }
        let mut network = Duration::ZERO;
        let started = Instant::now();
        let cond = self.encoder.run(
            &[("image", vec![batch, 3, IMAGE_SIZE, IMAGE_SIZE], &images)],
            "latent",
        )?;
        network += started.elapsed();
        let latent_shape = vec![batch, LATENT_CHANNELS, LATENT_SIZE, LATENT_SIZE];
        let score_model = &mut self.score;
        let mut score_time = Duration::ZERO;
        // VE networks take the noise level sigma and give the score; VP networks take
        // alpha_bar and give the noise.
        let (level_input, output) = if self.sampler == SamplerKind::Ddim {
            ("alpha_bar", "eps")
        } else {
            ("sigma", "score")
        };
        let mut score = |x: &[f64], level: f64| -> Result<Vec<f64>, DiffusionError> {
            let x32: Vec<f32> = x.iter().map(|&v| v as f32).collect();
            let levels = vec![level as f32; batch];
            let started = Instant::now();
            let out = score_model.run(
                &[
                    ("x", latent_shape.clone(), &x32),
                    (level_input, vec![batch], &levels),
                    ("cond", latent_shape.clone(), &cond),
                    ("rays", vec![batch, 6, LATENT_SIZE, LATENT_SIZE], &rays),
                ],
                output,
            )?;
            score_time += started.elapsed();
            Ok(out.into_iter().map(f64::from).collect())
        };
        let latent = match self.sampler {
            SamplerKind::PredictorCorrector => {
                let options = PcOptions {
                    steps: self.steps,
                    snr: self.snr,
                    ..PcOptions::default()
                };
                sampler::predictor_corrector(LATENT_LEN, &options, &mut rngs, &mut score, None)?
            }
            SamplerKind::Euler => sampler::euler_ode(
                LATENT_LEN,
                &VeSchedule::PCNVS,
                self.steps,
                &mut rngs,
                &mut score,
            )?,
            SamplerKind::Ddim => {
                let alpha_bar = sampler::vp_alpha_bar(1e-4, 0.02, 1000);
                sampler::ddim(LATENT_LEN, &alpha_bar, self.steps, &mut rngs, &mut score)?
            }
        };
        network += score_time;
        let latent32: Vec<f32> = latent.iter().map(|&v| v as f32).collect();
        let started = Instant::now();
        let decoded = self
            .decoder
            .run(&[("latent", latent_shape, &latent32)], "image")?;
        network += started.elapsed();
        let images = decoded
            .chunks(3 * IMAGE_SIZE * IMAGE_SIZE)
            .map(from_model)
            .collect();
        Ok((images, network))
    }
}
