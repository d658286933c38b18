//! `synthesize`: makes the image of every view. Real views pass through (the same pixels,
//! no copy); perturbed views come from a synthesizer: `warp` reprojects the source image to
//! the perturbed camera through a plane (the diffusion synthesizer plugs into the same
//! slot). Batches are spread over worker threads and emitted in order, so the output is the
//! same whatever the thread count.

use std::sync::Arc;

use bytes::Bytes;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use std::path::PathBuf;

use crate::augment::perturb::sample_rng;
use crate::augment::warp::{self, Plane};
use crate::frame::{Frame, FrameKind, Image, Perturbation, PixelFormat, SynthesizedView};
use crate::models::diffusion::{Diffusion, DiffusionOptions, DiffusionPaths, Request, SamplerKind};
use crate::models::runtime::Device;
use crate::operator::{
    BoxError, Built, NodeContext, Operator, OperatorKind, ParamProblem, PortSpec,
};
use crate::ops::perturb_sample::log_name;
use crate::transport::Emitter;

pub struct Synthesize;

/// Which synthesizer makes perturbed views.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Synthesizer {
    /// Reproject through a plane (a homography): exact for planar scenes.
    #[default]
    Warp,
    /// A view-synthesis diffusion model: encoder, conditioned score network, decoder.
    Diffuse,
}

/// Parameters of `synthesize`.
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SynthesizeConfig {
    #[serde(default)]
    pub synthesizer: Synthesizer,
    /// warp: the scene plane in world coordinates [a, b, c, d] (a x + b y + c z + d = 0);
    /// default the table z = 0. Needs metric world poses.
    #[serde(default)]
    pub world_plane: Option<[f64; 4]>,
    /// warp: instead, a plane facing each source camera at this depth (metres, or trajectory
    /// units for unknown-scale poses).
    #[serde(default)]
    pub depth: Option<f64>,
    /// Threads for synthesis; 0 uses every core.
    #[serde(default)]
    pub workers: usize,
    /// Views per batch handed to the workers (warp) or to the networks (diffuse).
    #[serde(default = "default_batch")]
    pub batch: usize,
    /// diffuse: the encoder model (image to latent).
    #[serde(default)]
    pub encoder: Option<PathBuf>,
    /// diffuse: the score network conditioned on the source latent and rays.
    #[serde(default)]
    pub score: Option<PathBuf>,
    /// diffuse: the decoder model (latent to image).
    #[serde(default)]
    pub decoder: Option<PathBuf>,
    /// diffuse: the sampler.
    #[serde(default)]
    pub sampler: SamplerKind,
    /// diffuse: sampler steps (the reference: 500 predictor-corrector steps).
    #[serde(default = "default_steps")]
    pub steps: usize,
    /// diffuse: the corrector's signal-to-noise ratio.
    #[serde(default = "default_snr")]
    pub snr: f64,
    /// diffuse: where the networks run.
    #[serde(default)]
    pub device: Device,
    /// diffuse: ONNX Runtime intra-op threads (0: its default). Batches run one after
    /// another; the networks use the cores.
    #[serde(default)]
    pub threads: usize,
}

fn default_steps() -> usize {
    500
}

fn default_snr() -> f64 {
    0.075
}

impl SynthesizeConfig {
    fn open_diffusion(&self, ctx: &NodeContext) -> Result<Diffusion, String> {
        let path = |p: &Option<PathBuf>, name: &str| {
            p.as_ref()
                .map(|p| ctx.resolve(p))
                .ok_or_else(|| format!("synthesizer = \"diffuse\" needs `{name}`"))
        };
        let paths = DiffusionPaths {
            encoder: path(&self.encoder, "encoder")?,
            score: path(&self.score, "score")?,
            decoder: path(&self.decoder, "decoder")?,
        };
        let options = DiffusionOptions {
            sampler: self.sampler,
            steps: self.steps,
            snr: self.snr,
            device: self.device,
            threads: self.threads,
        };
        Diffusion::open(&paths, &options).map_err(|e| e.to_string())
    }
}

fn default_batch() -> usize {
    16
}

impl OperatorKind for Synthesize {
    type Config = SynthesizeConfig;
    const NAME: &'static str = "synthesize";
    const SUMMARY: &'static str = "Makes the image of every view: real views pass through, perturbed ones come from the synthesizer (warp).";
    const INPUTS: &'static [PortSpec] = &[PortSpec::input(
        "views",
        FrameKind::Perturbation,
        "views to make",
    )];
    const OUTPUTS: &'static [PortSpec] = &[PortSpec::output(
        "images",
        FrameKind::SynthesizedView,
        "view images with validity masks, in input order",
    )];

    fn check(config: &Self::Config, ctx: &NodeContext) -> Vec<ParamProblem> {
        let mut problems = Vec::new();
        if config.world_plane.is_some() && config.depth.is_some() {
            problems.push(ParamProblem::new(
                "depth",
                "give either world_plane or depth, not both",
            ));
        }
        if let Some(p) = config.world_plane
            && Plane::from_coefficients(p).is_none()
        {
            problems.push(ParamProblem::new(
                "world_plane",
                "needs a non-zero normal (a, b, c)",
            ));
        }
        if let Some(d) = config.depth
            && !(d.is_finite() && d > 0.0)
        {
            problems.push(ParamProblem::new("depth", "must be a finite number > 0"));
        }
        if config.batch == 0 {
            problems.push(ParamProblem::new("batch", "must be at least 1"));
        }
        if config.synthesizer == Synthesizer::Diffuse {
            if config.steps == 0 {
                problems.push(ParamProblem::new("steps", "must be at least 1"));
            }
            // Opening the models here makes a wrong or missing one fail at graph start.
            if let Err(e) = config.open_diffusion(ctx) {
                problems.push(ParamProblem::new("score", e));
            }
        }
        problems
    }

    fn build(config: Self::Config, ctx: &NodeContext) -> Result<Built, BoxError> {
        let workers = if config.workers == 0 {
            std::thread::available_parallelism().map_or(1, |n| n.get())
        } else {
            config.workers
        };
        let plane = match config.depth {
            Some(d) => PlaneChoice::FacingCamera(d),
            // Invariant: check() validated the coefficients.
            None => PlaneChoice::World(
                Plane::from_coefficients(config.world_plane.unwrap_or([0.0, 0.0, 1.0, 0.0]))
                    .expect("checked plane"),
            ),
        };
        let diffuse = (config.synthesizer == Synthesizer::Diffuse).then(|| DiffuseSetup {
            config: config.clone(),
            ctx: ctx.clone(),
        });
        Ok(Built::Operator(Box::new(SynthesizeNode {
            plane,
            workers,
            batch: config.batch,
            pending: Vec::new(),
            diffuse,
            diffusion: None,
            seed: ctx.seed,
        })))
    }
}

#[derive(Debug, Clone, Copy)]
enum PlaneChoice {
    World(Plane),
    FacingCamera(f64),
}

#[derive(Debug, thiserror::Error)]
pub enum SynthesizeError {
    #[error(
        "{log} frame {sequence}: warp needs an RGB8 image of {kw}x{kh} (its intrinsics), found {w}x{h} {format:?}"
    )]
    Shape {
        log: String,
        sequence: u64,
        kw: u32,
        kh: u32,
        w: u32,
        h: u32,
        format: PixelFormat,
    },
}

struct DiffuseSetup {
    config: SynthesizeConfig,
    ctx: NodeContext,
}

struct SynthesizeNode {
    plane: PlaneChoice,
    workers: usize,
    batch: usize,
    pending: Vec<Arc<Perturbation>>,
    diffuse: Option<DiffuseSetup>,
    diffusion: Option<Diffusion>,
    seed: u64,
}

/// Keeps the diffusion noise apart from the perturbation draws of the same (log, frame, index).
const DIFFUSION_STREAM: u64 = 0x6469_6666_7573_6500;

/// Makes one view's image.
fn make_view(
    view: &Arc<Perturbation>,
    plane: PlaneChoice,
) -> Result<SynthesizedView, SynthesizeError> {
    let source = &view.source;
    let Some(t_from_tilde) = view.t_from_tilde else {
        return Ok(SynthesizedView {
            perturbation: view.clone(),
            image: source.image.clone(),
            valid_mask: None,
            valid_fraction: 1.0,
        });
    };
    let image = &source.image;
    let k = source.intrinsics;
    if image.format != PixelFormat::Rgb8 || image.width != k.width || image.height != k.height {
        return Err(SynthesizeError::Shape {
            log: image.origin.log.to_string(),
            sequence: image.origin.sequence,
            kw: k.width,
            kh: k.height,
            w: image.width,
            h: image.height,
            format: image.format,
        });
    }
    let plane_in_t = match plane {
        PlaneChoice::World(p) => p.in_frame(&source.world_from_camera),
        PlaneChoice::FacingCamera(d) => Plane::fronto_parallel(d),
    };
    let warped = warp::warp(&image.pixels, &k, &t_from_tilde, &plane_in_t);
    let total = warped.valid.len().max(1);
    let out = Image {
        origin: image.origin.clone(),
        frame_id: image.frame_id.clone(),
        width: image.width,
        height: image.height,
        format: PixelFormat::Rgb8,
        pixels: Bytes::from(warped.rgb),
        from_recorded: image.from_recorded,
        rectified_to: image.rectified_to,
    };
    Ok(SynthesizedView {
        perturbation: view.clone(),
        image: Arc::new(out),
        valid_mask: Some(Bytes::from(warped.valid)),
        valid_fraction: warped.valid_count as f64 / total as f64,
    })
}

impl SynthesizeNode {
    /// Diffuse: real views pass through; perturbed ones go through the networks together.
    fn run_diffusion_batch(
        &mut self,
        batch: Vec<Arc<Perturbation>>,
        out: &mut Emitter,
    ) -> Result<(), BoxError> {
        let diffusion = self
            .diffusion
            .as_mut()
            .ok_or("synthesize used before start")?;
        let mut requests = Vec::new();
        for view in batch.iter() {
            let Some(t_from_tilde) = view.t_from_tilde else {
                continue;
            };
            let image = &view.source.image;
            let name = log_name(&image.origin.log);
            requests.push(Request {
                source_rgb: &image.pixels,
                intrinsics: view.source.intrinsics,
                source_from_target: t_from_tilde,
                rng: sample_rng(
                    self.seed ^ DIFFUSION_STREAM,
                    name,
                    image.origin.sequence,
                    view.sample_index,
                ),
            });
        }
        let (images, network) = if requests.is_empty() {
            (Vec::new(), std::time::Duration::ZERO)
        } else {
            diffusion.synthesize(requests)?
        };
        out.add_time("network", network);
        let mut images = images.into_iter();
        for view in batch {
            let made = match view.t_from_tilde {
                None => SynthesizedView {
                    perturbation: view.clone(),
                    image: view.source.image.clone(),
                    valid_mask: None,
                    valid_fraction: 1.0,
                },
                Some(_) => {
                    // Invariant: one image came back per perturbed view, in order.
                    let rgb = images.next().expect("an image per perturbed view");
                    let source = &view.source.image;
                    let image = Image {
                        origin: source.origin.clone(),
                        frame_id: source.frame_id.clone(),
                        width: source.width,
                        height: source.height,
                        format: PixelFormat::Rgb8,
                        pixels: Bytes::from(rgb),
                        from_recorded: source.from_recorded,
                        rectified_to: source.rectified_to,
                    };
                    SynthesizedView {
                        perturbation: view.clone(),
                        image: Arc::new(image),
                        valid_mask: None,
                        valid_fraction: 1.0,
                    }
                }
            };
            out.emit(0, Frame::SynthesizedView(Arc::new(made)))?;
        }
        Ok(())
    }

    fn run_batch(&mut self, out: &mut Emitter) -> Result<(), BoxError> {
        let batch = std::mem::take(&mut self.pending);
        if batch.is_empty() {
            return Ok(());
        }
        if self.diffuse.is_some() {
            return self.run_diffusion_batch(batch, out);
        }
        let plane = self.plane;
        let chunk = batch.len().div_ceil(self.workers.max(1));
        let results: Vec<Result<SynthesizedView, SynthesizeError>> =
            if self.workers <= 1 || batch.len() == 1 {
                batch.iter().map(|v| make_view(v, plane)).collect()
            } else {
                std::thread::scope(|scope| {
                    let handles: Vec<_> = batch
                        .chunks(chunk)
                        .map(|views| {
                            scope.spawn(move || {
                                views
                                    .iter()
                                    .map(|v| make_view(v, plane))
                                    .collect::<Vec<_>>()
                            })
                        })
                        .collect();
                    // A worker only panics on a bug; carry the panic on rather than hide it.
                    handles
                        .into_iter()
                        .flat_map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
                        .collect()
                })
            };
        for result in results {
            out.emit(0, Frame::SynthesizedView(Arc::new(result?)))?;
        }
        Ok(())
    }
}

impl Operator for SynthesizeNode {
    fn start(&mut self) -> Result<(), BoxError> {
        if let Some(setup) = &self.diffuse {
            self.diffusion = Some(setup.config.open_diffusion(&setup.ctx)?);
        }
        Ok(())
    }

    fn process(&mut self, _port: usize, frame: Frame, out: &mut Emitter) -> Result<(), BoxError> {
        let Frame::Perturbation(view) = frame else {
            // Invariant: the validator wires only perturbation edges here.
            unreachable!("synthesize got a {} frame", frame.kind())
        };
        self.pending.push(view);
        if self.pending.len() >= self.batch {
            self.run_batch(out)?;
        }
        Ok(())
    }

    fn flush(&mut self, out: &mut Emitter) -> Result<(), BoxError> {
        self.run_batch(out)
    }
}
