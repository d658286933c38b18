//! `policy-infer`: the trained policy on camera frames through ONNX Runtime, one frame at a
//! time for the lowest latency (or batched for offline evaluation), giving an action per
//! frame that carries the frame's origin and timestamp.

use std::path::PathBuf;
use std::sync::Arc;

use schemars::JsonSchema;
use serde::Deserialize;

use crate::frame::{Action, Frame, FrameKind, HoldReason, Image, PixelFormat};
use crate::models::policy::Policy;
use crate::models::runtime::{Device, IdleThreads};
use crate::operator::{
    BoxError, Built, Mode, NodeContext, Operator, OperatorKind, ParamProblem, PortSpec, Running,
};
use crate::transport::Emitter;

pub struct PolicyInfer;

/// Parameters of `policy-infer`.
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PolicyInferConfig {
    /// The policy ONNX model (contract in schemas/models.md), relative to the graph file.
    pub model: PathBuf,
    #[serde(default)]
    pub device: Device,
    /// ONNX Runtime intra-op threads; 0 lets ONNX Runtime choose.
    #[serde(default)]
    pub threads: usize,
    /// Frames per inference call: 1 for the lowest latency (online), more for throughput.
    #[serde(default = "default_batch")]
    pub batch: usize,
}

fn default_batch() -> usize {
    1
}

/// Online the policy runs once a frame beside the loop's other stages: its threads sleep
/// between frames instead of spinning on the cores those stages need.
fn idle_threads(mode: Mode) -> IdleThreads {
    match mode {
        Mode::Online => IdleThreads::Sleep,
        Mode::Offline => IdleThreads::Spin,
    }
}

impl OperatorKind for PolicyInfer {
    type Config = PolicyInferConfig;
    const NAME: &'static str = "policy-infer";
    const SUMMARY: &'static str = "Runs the policy (ONNX Runtime) on each frame: an action per frame, stamped with the frame it came from.";
    const INPUTS: &'static [PortSpec] = &[PortSpec::input(
        "images",
        FrameKind::Image,
        "RGB8 camera frames",
    )];
    const OUTPUTS: &'static [PortSpec] = &[PortSpec::output(
        "actions",
        FrameKind::Action,
        "relative actions in the camera frame, in input order",
    )];

    fn check(config: &Self::Config, ctx: &NodeContext) -> Vec<ParamProblem> {
        let mut problems = Vec::new();
        if config.batch == 0 {
            problems.push(ParamProblem::new("batch", "must be at least 1"));
        }
        // Opening the model here makes a wrong or missing model fail at graph start.
        if let Err(e) = Policy::open(
            &ctx.resolve(&config.model),
            config.device,
            config.threads,
            idle_threads(ctx.mode),
        ) {
            problems.push(ParamProblem::new("model", e.to_string()));
        }
        problems
    }

    fn build(config: Self::Config, ctx: &NodeContext) -> Result<Built, BoxError> {
        let path = ctx.resolve(&config.model);
        let idle = idle_threads(ctx.mode);
        let online = ctx.mode == Mode::Online;
        Ok(Built::unstarted(move || {
            let mut policy = Policy::open(&path, config.device, config.threads, idle)?;
            // Online the first frame has a deadline: the session's first run happens here.
            if online {
                policy.warm_up()?;
            }
            Ok(Running::Operator(Box::new(PolicyInferNode {
                policy,
                batch: config.batch,
                pending: Vec::new(),
                input: Vec::new(),
            })))
        }))
    }
}

/// A started `policy-infer`: the model loaded.
struct PolicyInferNode {
    policy: Policy,
    batch: usize,
    pending: Vec<Arc<Image>>,
    input: Vec<f32>,
}

#[derive(Debug, thiserror::Error)]
pub enum PolicyInferError {
    #[error(
        "{log} frame {sequence}: policy-infer needs RGB8 frames, found {format:?} (put `decode` before it)"
    )]
    Format {
        log: String,
        sequence: u64,
        format: PixelFormat,
    },
}

impl PolicyInferNode {
    fn run_batch(&mut self, out: &mut Emitter) -> Result<(), BoxError> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let policy = &mut self.policy;
        self.input.clear();
        let preprocess = policy.preprocessing();
        for image in &self.pending {
            preprocess.apply(&image.pixels, image.width, image.height, &mut self.input)?;
        }
        let (predictions, network) = policy.run(&self.input, self.pending.len())?;
        out.add_time("network", network);
        for (image, p) in std::mem::take(&mut self.pending)
            .into_iter()
            .zip(predictions)
        {
            let finite = p
                .translation
                .iter()
                .chain(p.rotation.iter().flatten())
                .chain(p.gripper.iter())
                .all(|v| v.is_finite());
            let action = if finite {
                Action {
                    origin: image.origin.clone(),
                    translation: p.translation.map(f64::from),
                    rotation: p.rotation.map(|r| r.map(f64::from)),
                    gripper: p.gripper.map(f64::from),
                    hold: None,
                    target: None,
                    limited: Default::default(),
                }
            } else {
                // A NaN or infinity is never sent on: the robot holds, and the run reports it.
                out.skip("non-finite-output", || {
                    format!(
                        "{} frame {}: the policy output {p:?}",
                        image.origin.log, image.origin.sequence
                    )
                });
                Action::hold(image.origin.clone(), HoldReason::NonFiniteOutput)
            };
            out.emit(0, Frame::Action(Arc::new(action)))?;
        }
        Ok(())
    }
}

impl Operator for PolicyInferNode {
    fn process(&mut self, _port: usize, frame: Frame, out: &mut Emitter) -> Result<(), BoxError> {
        let image = frame.into_image()?;
        if image.format != PixelFormat::Rgb8 {
            return Err(PolicyInferError::Format {
                log: image.origin.log.to_string(),
                sequence: image.origin.sequence,
                format: image.format,
            }
            .into());
        }
        self.pending.push(image);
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

    /// A model that is not there and a batch of 0 are both found by `dmdflow check`, each
    /// on its parameter, before any frame moves.
    #[test]
    fn a_missing_model_and_a_batch_of_zero_are_refused_on_their_parameters() {
        let config: PolicyInferConfig =
            toml::from_str("model = \"no/such/policy.onnx\"\nbatch = 0\n").unwrap();
        let ctx = crate::operator::test_context("policy", vec!["images"]);
        let problems = PolicyInfer::check(&config, &ctx);
        let on = |param: &str| {
            problems
                .iter()
                .find(|p| p.param.as_deref() == Some(param))
                .map(|p| p.message.clone())
        };
        assert!(
            on("batch").is_some_and(|m| m.contains("at least 1")),
            "{problems:?}"
        );
        // Either the file is named as missing, or ONNX Runtime itself is (no venv here).
        let model = on("model").unwrap_or_else(|| panic!("no problem on model: {problems:?}"));
        assert!(
            model.contains("no/such/policy.onnx") || model.contains("ONNX Runtime"),
            "{model}"
        );
    }

    #[test]
    fn online_the_policy_threads_sleep_and_offline_they_spin() {
        assert_eq!(idle_threads(Mode::Online), IdleThreads::Sleep);
        assert_eq!(idle_threads(Mode::Offline), IdleThreads::Spin);
    }
}
