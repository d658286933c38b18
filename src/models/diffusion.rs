//! The diffusion synthesizer's models and its pipeline: encode the source view to a latent,
//! sample the target view's latent with a score network conditioned on the source latent, the
//! relative pose and the focal length (score contract v2: the network builds its own ray
//! conditioning, as the reference's does), decode it. Contracts in `schemas/models.md`.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use nalgebra::Isometry3;
use ort::session::Session;
use ort::value::TensorRef;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::contract::{self, Contract, Dim, TensorSpec};
use super::runtime::{self, Device};
use super::sampler::{self, CorrectorNorm, PcOptions, PcOrder, PcStep, VeSchedule};
use super::source_view::SourceResize;
use crate::frame::Intrinsics;
use crate::geometry::opencv_to_opengl;
use crate::rng::SplitMix64;

/// Image side the models take (owned by `source_view`, which makes their input views).
pub use super::source_view::IMAGE_SIZE;
/// The latent grid the image side maps to.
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

/// The score of the noisy target latent for the VE SDE, given the source latent, the pose of
/// the target camera in the source camera (4x4, the model's OpenGL axes, translation in the
/// model's units) and `focal_y = fy / height`: score contract v2.
pub const CONDITIONED_SCORE: Contract = Contract {
    kind: "view-synthesis VE score (contract v2: x, sigma, cond, pose, focal_y)",
    inputs: &[
        t("x", &[Batch, Fixed(4), Fixed(32), Fixed(32)]),
        t("sigma", &[Batch]),
        t("cond", &[Batch, Fixed(4), Fixed(32), Fixed(32)]),
        t("pose", &[Batch, Fixed(4), Fixed(4)]),
        t("focal_y", &[Batch]),
    ],
    outputs: &[t("score", &[Batch, Fixed(4), Fixed(32), Fixed(32)])],
};

/// The noise of the target latent for a variance-preserving model, with the same
/// conditioning as [`CONDITIONED_SCORE`] (sampled with DDIM).
pub const CONDITIONED_EPS: Contract = Contract {
    kind: "view-synthesis VP epsilon (contract v2: x, alpha_bar, cond, pose, focal_y)",
    inputs: &[
        t("x", &[Batch, Fixed(4), Fixed(32), Fixed(32)]),
        t("alpha_bar", &[Batch]),
        t("cond", &[Batch, Fixed(4), Fixed(32), Fixed(32)]),
        t("pose", &[Batch, Fixed(4), Fixed(4)]),
        t("focal_y", &[Batch]),
    ],
    outputs: &[t("eps", &[Batch, Fixed(4), Fixed(32), Fixed(32)])],
};

/// Which sampler draws the target latent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum SamplerKind {
    /// The reference's predictor-corrector: per step the predictor, then one Langevin
    /// corrector step; the corrector's mean is decoded (2 network calls per step).
    #[default]
    PredictorCorrector,
    /// score_sde's order of the same two updates: corrector, then predictor; the predictor's
    /// mean is decoded.
    CorrectorPredictor,
    /// Euler steps of the probability-flow ODE (1 call per step): few-step.
    Euler,
    /// Deterministic DDIM for variance-preserving (epsilon) models: linear betas 1e-4 to
    /// 0.02 over 1000 steps, `steps` evenly spaced.
    Ddim,
}

/// The units a score network takes its pose's translation in, which the graph must give it
/// (`synthesize`'s `pose_units`) and the model records (metadata [`POSE_UNITS_KEY`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum PoseUnits {
    /// The poses' own units, passed as they are: metres for metric trajectories (ORB-SLAM3
    /// with an IMU, the recorder). The reference's `SlamDataset` trains so.
    #[default]
    Metric,
    /// Unknown-scale poses (COLMAP): units of the trajectory's largest adjacent-frame step s,
    /// as the reference's COLMAP dataset trains and its sampler samples.
    TrajectoryScale,
}

impl PoseUnits {
    /// The name a graph and a model's metadata give it.
    pub fn name(self) -> &'static str {
        match self {
            PoseUnits::Metric => "metric",
            PoseUnits::TrajectoryScale => "trajectory-scale",
        }
    }

    fn from_name(name: &str) -> Option<PoseUnits> {
        [PoseUnits::Metric, PoseUnits::TrajectoryScale]
            .into_iter()
            .find(|u| u.name() == name)
    }
}

impl std::fmt::Display for PoseUnits {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The score model's metadata key naming the [`PoseUnits`] it was trained with
/// (`tools/export_reference.py` writes it).
pub const POSE_UNITS_KEY: &str = "dmdflow.pose_units";
/// The score model's metadata key saying, in words, what one unit of its pose's translation
/// was in training (shown in messages; not interpreted).
pub const POSE_SCALE_KEY: &str = "dmdflow.pose_scale";

/// What a score model records about the pose units it was trained with.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TrainedPoseUnits {
    pub units: PoseUnits,
    /// [`POSE_SCALE_KEY`], where the model has it.
    pub scale: Option<String>,
}

/// The synthesizer's errors are the models' errors.
pub type DiffusionError = super::ModelError;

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
        let session = runtime::open_session(path, device, threads, runtime::IdleThreads::Spin)?;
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
    /// The source view, RGB8 of `intrinsics`' size; brought to 256x256 by the options'
    /// [`SourceResize`].
    pub source_rgb: &'a [u8],
    pub intrinsics: Intrinsics,
    /// The target camera's pose in the source camera (OpenCV axes): `t_from_tilde`.
    pub source_from_target: Isometry3<f64>,
    /// The model's unit of length in the pose's units: the translation is divided by it (1
    /// for metric poses, the trajectory scale s for relative ones, as the reference does).
    pub length_unit: f64,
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
    /// Whose norms set the predictor-corrector samplers' Langevin step.
    pub corrector_norm: CorrectorNorm,
    /// How a view that is not 256x256 becomes the encoder's input.
    pub resize: SourceResize,
    pub device: Device,
    pub threads: usize,
}

/// The three models and the sampler settings.
pub struct Diffusion {
    encoder: Model,
    score: Model,
    decoder: Model,
    /// What the score model's metadata says of its pose units; None where it says nothing.
    trained_pose_units: Option<TrainedPoseUnits>,
    sampler: SamplerKind,
    steps: usize,
    snr: f64,
    corrector_norm: CorrectorNorm,
    resize: SourceResize,
}

/// The score model's [`POSE_UNITS_KEY`] and [`POSE_SCALE_KEY`]; a units value that is not a
/// [`PoseUnits`] name is an error naming the model, the key and the value.
fn read_pose_units(
    session: &Session,
    path: &Path,
) -> Result<Option<TrainedPoseUnits>, DiffusionError> {
    let metadata = session.metadata().map_err(|e| DiffusionError::Run {
        path: path.to_path_buf(),
        detail: format!("reading the model's metadata: {e}"),
    })?;
    let Some(name) = metadata.custom(POSE_UNITS_KEY) else {
        return Ok(None);
    };
    let units = PoseUnits::from_name(&name).ok_or_else(|| DiffusionError::PoseUnitsMetadata {
        path: path.to_path_buf(),
        found: name.clone(),
    })?;
    Ok(Some(TrainedPoseUnits {
        units,
        scale: metadata.custom(POSE_SCALE_KEY),
    }))
}

/// The score network's pose input: `source_from_target` in the model's OpenGL/Blender axes
/// (`P T P`, `P = diag(1, -1, -1, 1)`), its translation divided by `length_unit`; 4x4 row-major.
pub fn model_pose(source_from_target: &Isometry3<f64>, length_unit: f64) -> [f32; 16] {
    let mut gl = opencv_to_opengl(source_from_target);
    gl.translation.vector /= length_unit;
    let m = gl.to_homogeneous();
    let mut out = [0.0f32; 16];
    for r in 0..4 {
        for c in 0..4 {
            out[r * 4 + c] = m[(r, c)] as f32;
        }
    }
    out
}

/// The model's only intrinsic, as PCNVS defines it: the focal length over the image height.
pub fn focal_y(k: &Intrinsics) -> f32 {
    (k.fy / f64::from(k.height.max(1))) as f32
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

/// [-1, 1] CHW to RGB8 HWC, quantised as the reference's sampler does: `(v + 1) * 127.5`
/// clipped to [0, 255] and truncated.
fn from_model(chw: &[f32]) -> Vec<u8> {
    let plane = IMAGE_SIZE * IMAGE_SIZE;
    let mut rgb = vec![0u8; 3 * plane];
    for p in 0..plane {
        for c in 0..3 {
            // `as u8` truncates toward zero, like the reference's `.type(torch.uint8)`.
            rgb[p * 3 + c] = ((chw[c * plane + p] + 1.0) * 127.5).clamp(0.0, 255.0) as u8;
        }
    }
    rgb
}

/// A batch's network inputs, view after view, and its noise streams.
struct Inputs {
    images: Vec<f32>,
    poses: Vec<f32>,
    focals: Vec<f32>,
    rngs: Vec<SplitMix64>,
}

impl Diffusion {
    /// Brings every view to the models' input (`resize`), its pose to the model's axes and
    /// units and its focal length to `focal_y` of the part of the view the input spans.
    fn inputs(&self, requests: Vec<Request<'_>>) -> Result<Inputs, DiffusionError> {
        let batch = requests.len();
        let mut inputs = Inputs {
            images: Vec::with_capacity(batch * 3 * IMAGE_SIZE * IMAGE_SIZE),
            poses: Vec::with_capacity(batch * 16),
            focals: Vec::with_capacity(batch),
            rngs: Vec::with_capacity(batch),
        };
        for (index, r) in requests.into_iter().enumerate() {
            let k = r.intrinsics;
            let view = self
                .resize
                .apply(r.source_rgb, k.width, k.height)
                .map_err(|source| DiffusionError::SourceView { index, source })?;
            if !(r.length_unit.is_finite() && r.length_unit > 0.0) {
                return Err(DiffusionError::LengthUnit {
                    unit: r.length_unit,
                });
            }
            to_model(&view.rgb, &mut inputs.images);
            inputs
                .poses
                .extend(model_pose(&r.source_from_target, r.length_unit));
            inputs.focals.push(focal_y(&Intrinsics {
                height: view.span_height,
                ..k
            }));
            inputs.rngs.push(r.rng);
        }
        Ok(inputs)
    }
}

impl Diffusion {
    pub fn open(
        paths: &DiffusionPaths,
        options: &DiffusionOptions,
    ) -> Result<Diffusion, DiffusionError> {
        let (device, threads) = (options.device, options.threads);
        let score = Model::open(
            &paths.score,
            if options.sampler == SamplerKind::Ddim {
                &CONDITIONED_EPS
            } else {
                &CONDITIONED_SCORE
            },
            device,
            threads,
        )?;
        let trained_pose_units = read_pose_units(&score.session, &paths.score)?;
        Ok(Diffusion {
            encoder: Model::open(&paths.encoder, &ENCODER, device, threads)?,
            score,
            decoder: Model::open(&paths.decoder, &DECODER, device, threads)?,
            trained_pose_units,
            sampler: options.sampler,
            steps: options.steps,
            snr: options.snr,
            corrector_norm: options.corrector_norm,
            resize: options.resize,
        })
    }

    /// The pose units the score model says it was trained with; None where it does not say.
    pub fn trained_pose_units(&self) -> Option<&TrainedPoseUnits> {
        self.trained_pose_units.as_ref()
    }

    /// Synthesizes a batch of views; returns RGB8 images and the time spent in the networks.
    pub fn synthesize(
        &mut self,
        requests: Vec<Request<'_>>,
    ) -> Result<(Vec<Vec<u8>>, Duration), DiffusionError> {
        self.synthesize_traced(requests, None)
    }

    /// As [`Diffusion::synthesize`]; with a predictor-corrector sampler, `trace` gets every
    /// step's latents (for checks against the reference's own sampler).
    pub fn synthesize_traced(
        &mut self,
        requests: Vec<Request<'_>>,
        trace: Option<&mut Vec<PcStep>>,
    ) -> Result<(Vec<Vec<u8>>, Duration), DiffusionError> {
        let batch = requests.len();
        let Inputs {
            images,
            poses,
            focals,
            mut rngs,
        } = self.inputs(requests)?;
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
                    ("pose", vec![batch, 4, 4], &poses),
                    ("focal_y", vec![batch], &focals),
                ],
                output,
            )?;
            score_time += started.elapsed();
            Ok(out.into_iter().map(f64::from).collect())
        };
        let pc = |order| PcOptions {
            steps: self.steps,
            snr: self.snr,
            order,
            corrector_norm: self.corrector_norm,
            ..PcOptions::default()
        };
        let latent = match self.sampler {
            SamplerKind::PredictorCorrector => sampler::predictor_corrector(
                LATENT_LEN,
                &pc(PcOrder::Reference),
                &mut rngs,
                &mut score,
                trace,
            )?,
            SamplerKind::CorrectorPredictor => sampler::predictor_corrector(
                LATENT_LEN,
                &pc(PcOrder::ScoreSde),
                &mut rngs,
                &mut score,
                trace,
            )?,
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

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    #[test]
    fn the_model_pose_is_p_t_p_with_the_translation_in_model_units() {
        let t = Isometry3::from_parts(
            Translation3::new(0.2, -0.4, 0.6),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.1, 0.2, -0.3)),
        );
        let pose = model_pose(&t, 2.0);
        let p = nalgebra::Matrix4::from_diagonal(&nalgebra::Vector4::new(1.0, -1.0, -1.0, 1.0));
        let want = p * t.to_homogeneous() * p;
        for r in 0..4 {
            for c in 0..4 {
                let w = if c == 3 && r < 3 {
                    want[(r, c)] / 2.0
                } else {
                    want[(r, c)]
                };
                assert!((f64::from(pose[r * 4 + c]) - w).abs() < 1e-6, "({r}, {c})");
            }
        }
        // Row-major: the translation is the last column of the first three rows.
        assert!((f64::from(pose[3]) - 0.1).abs() < 1e-7);
        assert!((f64::from(pose[7]) - 0.2).abs() < 1e-7);
        assert!((f64::from(pose[11]) + 0.3).abs() < 1e-7);
    }

    #[test]
    fn views_are_quantised_by_truncation_like_the_reference() {
        let mut chw = vec![0.0f32; 3 * IMAGE_SIZE * IMAGE_SIZE];
        chw[0] = 0.999; // 254.87 -> 254
        chw[1] = -1.5; // clipped to 0
        chw[2] = 1.5; // clipped to 255
        let rgb = from_model(&chw);
        assert_eq!((rgb[0], rgb[3], rgb[6]), (254, 0, 255));
    }
}
