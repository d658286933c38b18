//! `synthesize`: makes the image of every view. Real views pass through (the same pixels,
//! no copy); perturbed views come from a synthesizer: `warp` reprojects the source image to
//! the perturbed camera through a plane, `depth` through each frame's measured depth (RGB-D
//! logs), `diffuse` runs the view-synthesis networks, and
//! `render` ray-casts the recorded scene of a simulated log (exact: the upper bound that
//! isolates the method from synthesis error). `warp`, `depth` and `render` are per-frame (the runtime
//! spreads views over the node's workers and keeps their order); `diffuse` batches views
//! through the networks, which use the cores themselves.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Arc, PoisonError, RwLock};

use bytes::Bytes;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use std::path::PathBuf;

use crate::augment::depth_warp;
use crate::augment::perturb::sample_rng;
use crate::augment::sample::log_name;
use crate::augment::warp::{self, Plane};
use crate::frame::{Frame, FrameKind, Image, Perturbation, PixelFormat, SynthesizedView};
use crate::models::diffusion::{
    Diffusion, DiffusionOptions, DiffusionPaths, IMAGE_SIZE, POSE_UNITS_KEY, PoseUnits, Request,
    SamplerKind, TrainedPoseUnits,
};
use crate::models::runtime::Device;
use crate::models::sampler::CorrectorNorm;
use crate::models::source_view::SourceResize;
use crate::operator::{
    BoxError, Built, NodeContext, Operator, OperatorKind, ParamProblem, PerFrame, PerFrameNode,
    PortSpec, Running,
};
use crate::sim::record::{RecordedScene, RecordedSceneError, SCENE_METADATA};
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
    /// Ray-cast the scene a `dmdflow sim record` log was made from (its `dmdflow.scene`
    /// metadata, the puck where `/scene/puck` has it at the frame) at the perturbed camera,
    /// at the view's size and intrinsics. Exact; refused for logs without a scene.
    Render,
    /// Reproject the source image through its own depth (`augment::depth_warp`): a depth
    /// mesh cut at depth jumps, z-buffered; pixels nothing reaches are invalid. Needs depth
    /// on every source frame (an RGB-D log: mcap-source's `depth_topic` into pose-join's
    /// `depth`); a frame without it is an error naming the node, log and frame.
    Depth,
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
    /// diffuse: views per batch handed to the networks. (warp and render are per-frame: the
    /// node's `workers` setting spreads them.)
    #[serde(default = "default_batch")]
    pub batch: usize,
    /// diffuse: the encoder model (image to latent).
    #[serde(default)]
    pub encoder: Option<PathBuf>,
    /// diffuse: the score network (contract v2: conditioned on the source latent, the
    /// relative pose and focal_y).
    #[serde(default)]
    pub score: Option<PathBuf>,
    /// diffuse: the decoder model (latent to image).
    #[serde(default)]
    pub decoder: Option<PathBuf>,
    /// diffuse: the sampler.
    #[serde(default)]
    pub sampler: SamplerKind,
    /// diffuse: the units of the perturbations' translations, so the model sees the
    /// reference's: `metric` (metres, passed as they are) or `trajectory-scale` (relative
    /// perturbations of unknown-scale poses: divided by the trajectory's scale s). Must be
    /// the units the score model records it was trained with (metadata `dmdflow.pose_units`).
    #[serde(default)]
    pub pose_units: PoseUnits,
    /// diffuse: sampler steps (the reference: 500 predictor-corrector steps).
    #[serde(default = "default_steps")]
    pub steps: usize,
    /// diffuse: the corrector's signal-to-noise ratio.
    #[serde(default = "default_snr")]
    pub snr: f64,
    /// diffuse: whose norms set the Langevin corrector's step (predictor-corrector samplers):
    /// `batch` (the default, the reference's: the batch's mean norms, one step for all its
    /// views, so a view depends on its batch) or `per-view` (each view its own, so a view is
    /// the same whatever `batch`).
    #[serde(default)]
    pub corrector_norm: CorrectorNorm,
    /// diffuse: how a view that is not 256x256 becomes the model's input (the synthesized
    /// image is 256x256): `reference-bicubic` (the default, the reference's
    /// `crop_like_dataset`: Pillow bicubic to height 360, the middle 360 columns, bicubic to
    /// 256) or `centre-bilinear` (the centre square, bilinear, as `decode`'s `crop_square`
    /// and `resize` make it). A 256x256 view passes unchanged either way.
    #[serde(default)]
    pub resize: SourceResize,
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
    fn open_diffusion(&self, ctx: &NodeContext) -> Result<Diffusion, SynthesizeError> {
        let path = |p: &Option<PathBuf>, name: &'static str| {
            p.as_ref()
                .map(|p| ctx.resolve(p))
                .ok_or(SynthesizeError::MissingModel { param: name })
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
            corrector_norm: self.corrector_norm,
            resize: self.resize,
            device: self.device,
            threads: self.threads,
        };
        let diffusion = Diffusion::open(&paths, &options)?;
        check_pose_units(
            self.pose_units,
            &paths.score,
            diffusion.trained_pose_units(),
        )?;
        Ok(diffusion)
    }
}

/// Refuses a graph whose `pose_units` are not the ones the score model was trained with, and
/// a model that does not say: either way the network would be conditioned on translations it
/// reads in other units, and its views would silently be of the wrong place.
fn check_pose_units(
    graph: PoseUnits,
    score: &Path,
    trained: Option<&TrainedPoseUnits>,
) -> Result<(), SynthesizeError> {
    let Some(trained) = trained else {
        return Err(SynthesizeError::PoseUnitsUnrecorded {
            graph,
            score: score.to_path_buf(),
        });
    };
    if trained.units == graph {
        return Ok(());
    }
    Err(SynthesizeError::PoseUnitsDisagree {
        graph,
        model: trained.units,
        scale: trained
            .scale
            .as_ref()
            .map_or_else(String::new, |s| format!("; one unit: {s}")),
        score: score.to_path_buf(),
    })
}

fn default_batch() -> usize {
    16
}

impl OperatorKind for Synthesize {
    type Config = SynthesizeConfig;
    const NAME: &'static str = crate::augment::SYNTHESIZE_OPERATOR;
    const SUMMARY: &'static str = "Makes the image of every view: real views pass through, perturbed ones come from the synthesizer (warp, diffuse, depth for RGB-D logs, or render for simulated logs).";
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
        if config.synthesizer == Synthesizer::Depth {
            for (param, given) in [
                ("world_plane", config.world_plane.is_some()),
                ("depth", config.depth.is_some()),
            ] {
                if given {
                    problems.push(ParamProblem::new(
                        param,
                        "a plane for warp: synthesizer = \"depth\" uses each frame's measured depth",
                    ));
                }
            }
        }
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
            // Opening the models here makes a wrong or missing one, or one trained with other
            // pose units, fail when the graph is checked.
            if let Err(e) = config.open_diffusion(ctx) {
                let param = match e {
                    SynthesizeError::PoseUnitsDisagree { .. } => "pose_units",
                    _ => "score",
                };
                problems.push(ParamProblem::new(param, e.to_string()));
            }
        }
        problems
    }

    fn build(config: Self::Config, ctx: &NodeContext) -> Result<Built, BoxError> {
        if config.synthesizer == Synthesizer::Diffuse {
            let ctx = ctx.clone();
            return Ok(Built::unstarted(move || {
                Ok(Running::Operator(Box::new(DiffuseNode {
                    diffusion: config.open_diffusion(&ctx)?,
                    batch: config.batch,
                    pending: Vec::new(),
                    pose_units: config.pose_units,
                    resize: config.resize,
                    seed: ctx.seed,
                })))
            }));
        }
        let plane = match config.depth {
            Some(d) => PlaneChoice::FacingCamera(d),
            // Invariant: check() validated the coefficients.
            None => PlaneChoice::World(
                Plane::from_coefficients(config.world_plane.unwrap_or([0.0, 0.0, 1.0, 0.0]))
                    .expect("checked plane"),
            ),
        };
        Ok(Built::PerFrame(PerFrameNode::new(ViewMaker {
            plane,
            synthesizer: config.synthesizer,
            scenes: RwLock::new(BTreeMap::new()),
            node: ctx.node.clone(),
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
    #[error("synthesizer = \"diffuse\" needs `{param}`")]
    MissingModel { param: &'static str },
    #[error(transparent)]
    Diffusion(#[from] crate::models::diffusion::DiffusionError),
    #[error(
        "pose_units = \"{graph}\", but the score model was trained with pose_units = \"{model}\" (its metadata `{POSE_UNITS_KEY}`{scale}): it would read every perturbation's translation in the wrong units. Give the graph the model's units if the logs' poses are in them (\"trajectory-scale\" with perturb-sample's scale = \"relative\" for unknown-scale poses), or use a model trained in \"{graph}\" units: {}",
        score.display()
    )]
    PoseUnitsDisagree {
        graph: PoseUnits,
        model: PoseUnits,
        /// `"; one unit: ..."` from the model's `dmdflow.pose_scale`, or empty.
        scale: String,
        score: PathBuf,
    },
    #[error(
        "the score model does not say which pose units it was trained with (no metadata `{POSE_UNITS_KEY}`), so pose_units = \"{graph}\" cannot be checked against it. Export it again with tools/export_reference.py --pose-units (metric for a model fine-tuned on raw_labels.json, as the reference's SlamDataset trains; trajectory-scale for its COLMAP dataset), or record the key as schemas/models.md shows: {}",
        score.display()
    )]
    PoseUnitsUnrecorded { graph: PoseUnits, score: PathBuf },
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
    #[error(
        "node `{node}`: synthesizer = \"render\" needs a log recorded by `dmdflow sim record` (metadata `{SCENE_METADATA}`); {log} has none"
    )]
    NoScene { node: String, log: String },
    #[error("node `{node}`: synthesizer = \"render\": {source}")]
    Scene {
        node: String,
        #[source]
        source: RecordedSceneError,
    },
    #[error(
        "node `{node}`: {log} frame {sequence} (stamp {stamp_nanos} ns): synthesizer = \"depth\" needs the frame's depth, and it has none: give mcap-source a depth_topic and connect its `depth` output to pose-join's `depth` input"
    )]
    NoDepth {
        node: String,
        log: String,
        sequence: u64,
        stamp_nanos: u64,
    },
    #[error("node `{node}`: {log} frame {sequence}: synthesizer = \"depth\": {source}")]
    DepthWarp {
        node: String,
        log: String,
        sequence: u64,
        #[source]
        source: crate::augment::depth_warp::DepthWarpError,
    },
    #[error(
        "{log} frame {sequence}: synthesizer = \"render\" needs the puck's pose at the frame's stamp {stamp_nanos} ns on /scene/puck, found none"
    )]
    NoPuck {
        log: String,
        sequence: u64,
        stamp_nanos: u64,
    },
}

/// `warp` and `render`: one view at a time, on any of the node's workers.
struct ViewMaker {
    plane: PlaneChoice,
    /// Warp, render or depth (diffuse is `DiffuseNode`).
    synthesizer: Synthesizer,
    /// Render: the recorded scene of every log seen so far, by the log's path; workers read
    /// it together, the first view of a new log loads its scene alone.
    scenes: RwLock<Scenes>,
    node: String,
}

type Scenes = BTreeMap<Arc<str>, Arc<RecordedScene>>;

/// `diffuse`: views in batches through the networks, opened when the node started.
struct DiffuseNode {
    diffusion: Diffusion,
    batch: usize,
    pending: Vec<Arc<Perturbation>>,
    pose_units: PoseUnits,
    /// How a source view became the model's input: the synthesized view's pixels map back
    /// through it.
    resize: SourceResize,
    seed: u64,
}

/// How perturbed views are made by the workers.
#[derive(Clone, Copy)]
enum Method<'a> {
    Warp(PlaneChoice),
    Render(&'a BTreeMap<Arc<str>, Arc<RecordedScene>>),
    /// Through the frame's depth; the node's name for the error of a frame without one.
    Depth(&'a str),
}

/// Keeps the diffusion noise apart from the perturbation draws of the same (log, frame, index).
const DIFFUSION_STREAM: u64 = 0x6469_6666_7573_6500;

/// Makes one view's image.
fn make_view(view: &Arc<Perturbation>, method: Method) -> Result<SynthesizedView, SynthesizeError> {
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
    let plane = match method {
        Method::Warp(plane) => plane,
        Method::Render(scenes) => return render_view(view, &t_from_tilde, scenes),
        Method::Depth(node) => return depth_view(view, &t_from_tilde, node),
    };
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
    Ok(warped_view(view, warped))
}

/// A view from a reprojection (warp or depth): its pixels at the source's size and pixel
/// geometry, the mask from what the reprojection reached.
fn warped_view(view: &Arc<Perturbation>, warped: warp::Warped) -> SynthesizedView {
    let image = &view.source.image;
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
        encoded: None,
    };
    SynthesizedView {
        perturbation: view.clone(),
        image: Arc::new(out),
        valid_mask: Some(Bytes::from(warped.valid)),
        valid_fraction: warped.valid_count as f64 / total as f64,
    }
}

/// Depth: the source image reprojected through its own depth (pose-join made it the image's
/// size, in its pixels).
fn depth_view(
    view: &Arc<Perturbation>,
    t_from_tilde: &nalgebra::Isometry3<f64>,
    node: &str,
) -> Result<SynthesizedView, SynthesizeError> {
    let source = &view.source;
    let origin = &source.image.origin;
    let Some(depth) = &source.depth else {
        return Err(SynthesizeError::NoDepth {
            node: node.to_owned(),
            log: origin.log.to_string(),
            sequence: origin.sequence,
            stamp_nanos: origin.stamp_nanos,
        });
    };
    let warped = depth_warp::reproject(
        &source.image.pixels,
        &depth.metres,
        &source.intrinsics,
        t_from_tilde,
    )
    .map_err(|source| SynthesizeError::DepthWarp {
        node: node.to_owned(),
        log: origin.log.to_string(),
        sequence: origin.sequence,
        source,
    })?;
    Ok(warped_view(view, warped))
}

/// Render: the recorded world at the source frame (the puck where it was then), seen from
/// the perturbed camera `world_from_camera * t_from_tilde` with the view's intrinsics, so
/// the image has the size and pixel geometry decode gave the real view.
fn render_view(
    view: &Arc<Perturbation>,
    t_from_tilde: &nalgebra::Isometry3<f64>,
    scenes: &BTreeMap<Arc<str>, Arc<RecordedScene>>,
) -> Result<SynthesizedView, SynthesizeError> {
    let source = &view.source;
    let image = &source.image;
    let origin = &image.origin;
    let no_puck = || SynthesizeError::NoPuck {
        log: origin.log.to_string(),
        sequence: origin.sequence,
        stamp_nanos: origin.stamp_nanos,
    };
    // Invariant: process() loaded the scene of every log before its views reach a batch.
    let recorded = scenes.get(&origin.log).ok_or_else(no_puck)?;
    let world = recorded.at(origin.stamp_nanos).ok_or_else(no_puck)?;
    let k = source.intrinsics;
    let rgb = crate::sim::render(&world, &(source.world_from_camera * t_from_tilde), &k);
    let out = Image {
        origin: origin.clone(),
        frame_id: image.frame_id.clone(),
        width: k.width,
        height: k.height,
        format: PixelFormat::Rgb8,
        pixels: Bytes::from(rgb),
        from_recorded: image.from_recorded,
        rectified_to: image.rectified_to,
        encoded: None,
    };
    Ok(SynthesizedView {
        perturbation: view.clone(),
        image: Arc::new(out),
        valid_mask: None,
        valid_fraction: 1.0,
    })
}

impl ViewMaker {
    /// Render: reads the scene of a log the first time one of its views comes; a log without
    /// one is refused, naming the log and the node.
    fn load_scene(&self, log: &Arc<str>) -> Result<(), SynthesizeError> {
        let read = |s: &Self| {
            s.scenes
                .read()
                .unwrap_or_else(PoisonError::into_inner)
                .contains_key(log)
        };
        if read(self) {
            return Ok(());
        }
        let mut scenes = self.scenes.write().unwrap_or_else(PoisonError::into_inner);
        if scenes.contains_key(log) {
            return Ok(());
        }
        let recorded = RecordedScene::read(Path::new(log.as_ref()))
            .map_err(|source| SynthesizeError::Scene {
                node: self.node.clone(),
                source,
            })?
            .ok_or_else(|| SynthesizeError::NoScene {
                node: self.node.clone(),
                log: log.to_string(),
            })?;
        scenes.insert(log.clone(), Arc::new(recorded));
        Ok(())
    }
}

/// Per-frame: a warped or rendered view needs only its own perturbation (and its log's scene).
impl PerFrame for ViewMaker {
    type Prepared = ();

    fn process(&self, _port: usize, frame: Frame, out: &mut Emitter) -> Result<(), BoxError> {
        let view = frame.into_perturbation()?;
        let made = match self.synthesizer {
            Synthesizer::Render => {
                self.load_scene(&view.source.image.origin.log)?;
                let scenes = self.scenes.read().unwrap_or_else(PoisonError::into_inner);
                make_view(&view, Method::Render(&scenes))?
            }
            Synthesizer::Depth => make_view(&view, Method::Depth(&self.node))?,
            Synthesizer::Warp | Synthesizer::Diffuse => make_view(&view, Method::Warp(self.plane))?,
        };
        out.emit(0, Frame::SynthesizedView(Arc::new(made)))?;
        Ok(())
    }
}

impl DiffuseNode {
    /// Diffuse: real views pass through; perturbed ones go through the networks together.
    fn run_batch(&mut self, out: &mut Emitter) -> Result<(), BoxError> {
        let batch = std::mem::take(&mut self.pending);
        if batch.is_empty() {
            return Ok(());
        }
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
                length_unit: match self.pose_units {
                    PoseUnits::Metric => 1.0,
                    PoseUnits::TrajectoryScale => view.trajectory.max_step,
                },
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
            self.diffusion.synthesize(requests)?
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
                    // The model's view, as the reference writes it: 256x256 whatever the
                    // source's size (`resize` says how the source was brought to it).
                    let side = IMAGE_SIZE as u32;
                    let image = Image {
                        origin: source.origin.clone(),
                        frame_id: source.frame_id.clone(),
                        width: side,
                        height: side,
                        format: PixelFormat::Rgb8,
                        pixels: Bytes::from(rgb),
                        from_recorded: source
                            .from_recorded
                            .then(self.resize.model_pixels(source.width, source.height)),
                        rectified_to: source.rectified_to,
                        encoded: None,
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
}

impl Operator for DiffuseNode {
    fn process(&mut self, _port: usize, frame: Frame, out: &mut Emitter) -> Result<(), BoxError> {
        let view = frame.into_perturbation()?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{FrameOrigin, Intrinsics, PixelMap, PosedImage, Trajectory};
    use crate::sim::{Scene, camera_pose, render};
    use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

    /// A view of frame 0 (stamped 500 ns) of a one-frame "log", at 96x96, from a camera
    /// 0.12 m behind `look_at` and 0.2 m up, looking down at it.
    fn view(
        t_from_tilde: Option<Isometry3<f64>>,
        look_at: [f64; 2],
    ) -> (Arc<Perturbation>, Isometry3<f64>) {
        let eye = Point3::new(look_at[0] - 0.12, look_at[1], 0.2);
        let world_from_camera = camera_pose(&eye, 0.0, 1.0);
        let k = Intrinsics {
            fx: 104.0,
            fy: 104.0,
            cx: 48.0,
            cy: 48.0,
            width: 96,
            height: 96,
        };
        let origin = FrameOrigin {
            log: Arc::from("scene.mcap"),
            topic: Arc::from("/camera/image"),
            sequence: 0,
            stamp_nanos: 500,
        };
        let image = Image {
            origin,
            frame_id: Arc::from("camera"),
            width: 96,
            height: 96,
            format: PixelFormat::Rgb8,
            pixels: Bytes::from(vec![0u8; 96 * 96 * 3]),
            from_recorded: PixelMap::IDENTITY,
            rectified_to: None,
            encoded: None,
        };
        let source = Arc::new(PosedImage {
            image: Arc::new(image),
            world_from_camera,
            intrinsics: k,
            gripper: None,
            arm: None,
            depth: None,
        });
        let trajectory = Arc::new(Trajectory {
            log: Arc::from("scene.mcap"),
            world_from_camera: [(0, world_from_camera)].into_iter().collect(),
            gripper: BTreeMap::new(),
            clock: crate::augment::trajectory::FrameClock::from_stamps(&[(0, 500)]),
            max_step: 0.01,
        });
        let view = Arc::new(Perturbation {
            source,
            t_from_tilde,
            sample_index: 1,
            trajectory,
        });
        (view, world_from_camera)
    }

    fn scenes(scene: &Scene, puck_xy: [f64; 2]) -> BTreeMap<Arc<str>, Arc<RecordedScene>> {
        let recorded = RecordedScene {
            scene: scene.clone(),
            puck_xy_by_stamp: [(500, puck_xy)].into_iter().collect(),
        };
        [(Arc::from("scene.mcap"), Arc::new(recorded))]
            .into_iter()
            .collect()
    }

    #[test]
    fn render_draws_the_recorded_world_at_the_perturbed_camera() {
        let scene = Scene::new_push(4);
        let puck_xy = [scene.puck.center_xy[0] + 0.01, scene.puck.center_xy[1]];
        let t_from_tilde = Isometry3::from_parts(
            Translation3::new(0.02, -0.01, 0.015),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.05, 0.02)),
        );
        let (v, world_from_camera) = view(Some(t_from_tilde), scene.puck.center_xy);
        let scenes = scenes(&scene, puck_xy);
        let made = make_view(&v, Method::Render(&scenes)).expect("renders");
        let mut world = scene.clone();
        world.puck.center_xy = puck_xy;
        let direct = render(
            &world,
            &(world_from_camera * t_from_tilde),
            &v.source.intrinsics,
        );
        assert!(made.image.pixels.as_ref() == direct.as_slice());
        assert_eq!((made.image.width, made.image.height), (96, 96));
        assert!(made.valid_mask.is_none() && made.valid_fraction == 1.0);
        // The frame's own puck position, not the scene's start position.
        let at_start = render(
            &scene,
            &(world_from_camera * t_from_tilde),
            &v.source.intrinsics,
        );
        assert!(made.image.pixels.as_ref() != at_start.as_slice());
        assert!(
            direct.chunks(3).any(|p| p == crate::sim::PUCK_COLOUR),
            "the puck in view"
        );
    }

    #[test]
    fn pose_units_the_model_was_not_trained_with_are_refused_naming_both() {
        let score = Path::new("models/score.onnx");
        let trained = |units, scale: Option<&str>| TrainedPoseUnits {
            units,
            scale: scale.map(str::to_owned),
        };
        let metric = trained(PoseUnits::Metric, None);
        assert!(check_pose_units(PoseUnits::Metric, score, Some(&metric)).is_ok());
        let colmap = trained(
            PoseUnits::TrajectoryScale,
            Some("the trajectory's largest adjacent-frame step s"),
        );
        let e = check_pose_units(PoseUnits::Metric, score, Some(&colmap))
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with(
                "pose_units = \"metric\", but the score model was trained with pose_units = \"trajectory-scale\" (its metadata `dmdflow.pose_units`; one unit: the trajectory's largest adjacent-frame step s)"
            ),
            "{e}"
        );
        assert!(e.ends_with(": models/score.onnx"), "{e}");
        let e = check_pose_units(PoseUnits::TrajectoryScale, score, Some(&metric))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("pose_units = \"trajectory-scale\", but the score model was trained with pose_units = \"metric\" (its metadata `dmdflow.pose_units`)"),
            "{e}"
        );
        let e = check_pose_units(PoseUnits::Metric, score, None)
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("the score model does not say which pose units it was trained with (no metadata `dmdflow.pose_units`)")
                && e.contains("pose_units = \"metric\" cannot be checked")
                && e.contains("tools/export_reference.py --pose-units")
                && e.ends_with(": models/score.onnx"),
            "{e}"
        );
    }

    #[test]
    fn render_without_the_frames_puck_pose_is_an_error_naming_the_frame() {
        let scene = Scene::new_push(4);
        let (v, _) = view(Some(Isometry3::identity()), scene.puck.center_xy);
        let mut scenes = scenes(&scene, [0.0, 0.0]);
        Arc::make_mut(scenes.get_mut("scene.mcap").expect("inserted"))
            .puck_xy_by_stamp
            .clear();
        let e = make_view(&v, Method::Render(&scenes))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("scene.mcap frame 0") && e.contains("500 ns"),
            "{e}"
        );
        // Real views pass through untouched, with or without a scene.
        let (real, _) = view(None, scene.puck.center_xy);
        let made = make_view(&real, Method::Render(&BTreeMap::new())).expect("passes");
        assert!(Arc::ptr_eq(&made.image, &real.source.image));
    }

    #[test]
    fn depth_views_reproject_through_the_frames_depth_and_a_frame_without_is_an_error() {
        let t_from_tilde = Isometry3::translation(0.01, 0.0, 0.0);
        let (v, _) = view(Some(t_from_tilde), [0.0, 0.0]);
        let e = make_view(&v, Method::Depth("synth"))
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("node `synth`: scene.mcap frame 0 (stamp 500 ns): synthesizer = \"depth\" needs the frame's depth"),
            "{e}"
        );
        // With depth: exactly what the reprojection core makes, its mask the view's.
        let mut source = (*v.source).clone();
        let image = source.image.clone();
        source.depth = Some(Arc::new(crate::frame::DepthImage {
            origin: image.origin.clone(),
            frame_id: image.frame_id.clone(),
            width: 96,
            height: 96,
            metres: vec![0.5f32; 96 * 96].into(),
            from_recorded: PixelMap::IDENTITY,
        }));
        let with_depth = Arc::new(Perturbation {
            source: Arc::new(source),
            ..(*v).clone()
        });
        let made = make_view(&with_depth, Method::Depth("synth")).unwrap();
        let core = depth_warp::reproject(
            &image.pixels,
            &[0.5f32; 96 * 96],
            &with_depth.source.intrinsics,
            &t_from_tilde,
        )
        .unwrap();
        assert_eq!(made.image.pixels.as_ref(), core.rgb.as_slice());
        assert_eq!(made.valid_mask.as_deref(), Some(core.valid.as_slice()));
        assert!(made.valid_fraction > 0.8 && made.valid_fraction < 1.0);
    }
}
