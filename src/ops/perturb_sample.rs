//! `perturb-sample`: buffers each trajectory (one log's posed frames), then emits, for every
//! frame, its real view and, for every n-th frame, m perturbed views `t_from_tilde`, each
//! carrying the whole trajectory so `label` can look ahead to frame t+k. Where every view it
//! emits goes through `synthesize` into `label` and nowhere else, it leaves out (and counts)
//! the views `label` would drop, by label's own rule (`augment::label::LabelRule::target`), so
//! none is synthesized to be thrown away.

use std::collections::BTreeMap;
use std::sync::Arc;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::augment::label::{DROPPED, LabelConfig, LabelRule};
use crate::augment::perturb::{
    self, METRIC_MAGNITUDE_M, PerturbationRanges, RELATIVE_MAGNITUDE, TaskPreset,
};
use crate::augment::sample::log_name;
use crate::augment::trajectory::{FrameClock, max_step_per_frame};
use crate::augment::{LABEL_OPERATOR, SYNTHESIZE_OPERATOR};
use crate::frame::{Frame, FrameKind, Perturbation, PosedImage, Trajectory};
use crate::operator::wiring::Wiring;
use crate::operator::{
    BoxError, Built, FilterReason, NodeContext, Operator, OperatorKind, ParamProblem, PortSpec,
};
use crate::transport::Emitter;

pub struct PerturbSample;

/// How perturbation magnitudes are given.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum MagnitudeScale {
    /// `magnitude` is in metres (metric trajectories: ORB-SLAM3, the recorder).
    #[default]
    Metric,
    /// `magnitude` is in units of the trajectory's largest adjacent-frame step s (unknown
    /// scale: COLMAP).
    Relative,
}

/// Parameters of `perturb-sample`.
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PerturbSampleConfig {
    /// Task preset for the ranges (push, stack, pour, hang); explicit ranges override it.
    #[serde(default)]
    pub preset: Option<TaskPreset>,
    /// Perturb every n-th frame (frames whose sequence is a multiple of n).
    #[serde(default = "default_every")]
    pub every_n: u64,
    /// Perturbed views per perturbed frame.
    #[serde(default = "default_samples")]
    pub samples: u32,
    /// Metric or relative magnitudes; default the preset's (push relative, the others
    /// metric), metric without a preset.
    #[serde(default)]
    pub scale: Option<MagnitudeScale>,
    /// Translation magnitude range [min, max]: metres (metric) or steps of s (relative);
    /// defaults [0.02, 0.04] metric, [0.2, 1.0] relative.
    #[serde(default)]
    pub magnitude: Option<[f64; 2]>,
    /// Rotation ranges in degrees about camera x, y, z: [[xmin, xmax], [ymin, ymax], [zmin, zmax]]
    /// (extrinsic xyz, R = Rz Ry Rx); default from the preset, none for push.
    #[serde(default)]
    pub rotation_deg: Option<[[f64; 2]; 3]>,
    /// Also emit the real view of every frame (labeled as recorded).
    #[serde(default = "default_true")]
    pub include_real: bool,
}

fn default_every() -> u64 {
    10
}
fn default_samples() -> u32 {
    3
}
fn default_true() -> bool {
    true
}

impl PerturbSampleConfig {
    fn ranges(&self) -> PerturbationRanges {
        let preset_relative = self.preset.is_some_and(|p| p.magnitude().1);
        let relative = match self.scale {
            Some(scale) => scale == MagnitudeScale::Relative,
            None => preset_relative,
        };
        let magnitude = self.magnitude.unwrap_or(if relative {
            RELATIVE_MAGNITUDE
        } else {
            METRIC_MAGNITUDE_M
        });
        let rotation_deg = self
            .rotation_deg
            .or_else(|| self.preset.and_then(TaskPreset::rotation_deg));
        PerturbationRanges {
            magnitude,
            relative,
            rotation_deg,
        }
    }
}

impl OperatorKind for PerturbSample {
    type Config = PerturbSampleConfig;
    const NAME: &'static str = "perturb-sample";
    const SUMMARY: &'static str = "Samples camera perturbations t_from_tilde around frames of each trajectory (seeded per log, frame and sample).";
    const INPUTS: &'static [PortSpec] = &[PortSpec::input(
        "posed",
        FrameKind::PosedImage,
        "the frames of one or more trajectories, each log's in order",
    )];
    const OUTPUTS: &'static [PortSpec] = &[PortSpec::output(
        "views",
        FrameKind::Perturbation,
        "real and perturbed views to make, in (log, frame, sample) order",
    )];

    /// Its own, and label's for the views it leaves out for label.
    const FILTERS: &'static [FilterReason] = &[
        FilterReason {
            reason: "gripper-moving",
            hint: "the frames to perturb were taken while the gripper opened or closed (a negative gripper state): no views are synthesized of them, as in the reference; check the gripper states (pose-join.gripper_states)",
        },
        FilterReason {
            reason: DROPPED[0].0,
            hint: DROPPED[0].1,
        },
        FilterReason {
            reason: DROPPED[1].0,
            hint: DROPPED[1].1,
        },
    ];

    fn check(config: &Self::Config, _ctx: &NodeContext) -> Vec<ParamProblem> {
        let mut problems = Vec::new();
        if config.every_n == 0 {
            problems.push(ParamProblem::new("every_n", "must be at least 1"));
        }
        if let Some([lo, hi]) = config.magnitude
            && !(lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo <= hi)
        {
            problems.push(ParamProblem::new(
                "magnitude",
                format!("needs 0 <= min <= max, found [{lo}, {hi}]"),
            ));
        }
        if let Some(axes) = config.rotation_deg {
            for (axis, [lo, hi]) in ["x", "y", "z"].iter().zip(axes) {
                if !(lo <= hi && lo.abs() <= 90.0 && hi.abs() <= 90.0) {
                    problems.push(ParamProblem::new(
                        "rotation_deg",
                        format!(
                            "{axis} range [{lo}, {hi}] must be ordered and within [-90, 90] degrees"
                        ),
                    ));
                }
            }
        }
        if config.samples == 0 && !config.include_real {
            problems.push(ParamProblem::new(
                "samples",
                "with include_real = false, samples = 0 emits nothing",
            ));
        }
        problems
    }

    fn build(config: Self::Config, ctx: &NodeContext) -> Result<Built, BoxError> {
        Ok(Built::Operator(Box::new(PerturbSampleNode {
            ranges: config.ranges(),
            config,
            seed: ctx.seed,
            label: downstream_label(&ctx.wiring, &ctx.node),
            log: None,
            frames: Vec::new(),
        })))
    }
}

/// The rule of the `label` node every view of `node` ends in, where every consumer of its
/// views is a `synthesize` node whose images go to `label` nodes only, all with the same
/// parameters; None otherwise (a view that also goes anywhere else must be emitted).
fn downstream_label(wiring: &Wiring, node: &str) -> Option<LabelRule> {
    let synthesizers = wiring.consumers(node, PerturbSample::OUTPUTS[0].name);
    let mut rule: Option<LabelConfig> = None;
    for synth in &synthesizers {
        if synth.op.name != SYNTHESIZE_OPERATOR {
            return None;
        }
        let labels = wiring.consumers(&synth.name, synth.op.outputs.first()?.name);
        for l in &labels {
            if l.op.name != LABEL_OPERATOR {
                return None;
            }
            let config: LabelConfig = l.params.clone().try_into().ok()?;
            if rule.as_ref().is_some_and(|r| *r != config) {
                return None;
            }
            rule = Some(config);
        }
        if labels.is_empty() {
            return None;
        }
    }
    rule.map(LabelRule::new)
}

#[derive(Debug, thiserror::Error)]
pub enum PerturbSampleError {
    #[error(
        "{log}: frame {sequence} arrived after frame {previous}: frames of a log must come in order"
    )]
    OutOfOrder {
        log: String,
        sequence: u64,
        previous: u64,
    },
}

struct PerturbSampleNode {
    config: PerturbSampleConfig,
    ranges: PerturbationRanges,
    seed: u64,
    /// The rule of the `label` node all views end in, if they all do: views it would drop
    /// are counted here instead of emitted.
    label: Option<LabelRule>,
    /// The log being buffered.
    log: Option<Arc<str>>,
    frames: Vec<Arc<PosedImage>>,
}

impl PerturbSampleNode {
    /// Emits `view`, or counts it under label's reason where `label` would drop it.
    fn emit_unless_dropped(&self, view: Perturbation, out: &mut Emitter) -> Result<(), BoxError> {
        if let Some(rule) = &self.label
            && let Err(dropped) = rule.target(&view)?
        {
            out.filter(dropped.reason());
            return Ok(());
        }
        Ok(out.emit(0, Frame::Perturbation(Arc::new(view)))?)
    }

    /// The whole trajectory is in: emit its views.
    fn emit_trajectory(&mut self, out: &mut Emitter) -> Result<(), BoxError> {
        let frames = std::mem::take(&mut self.frames);
        let Some(log) = self.log.take() else {
            return Ok(());
        };
        let trajectory = Arc::new(trajectory_of(log.clone(), &frames));
        let max_step = trajectory.max_step;
        let name = log_name(&log).to_owned();
        for frame in frames {
            let sequence = frame.image.origin.sequence;
            if self.config.include_real {
                let real = Perturbation {
                    source: frame.clone(),
                    t_from_tilde: None,
                    sample_index: 0,
                    trajectory: trajectory.clone(),
                };
                self.emit_unless_dropped(real, out)?;
            }
            if sequence % self.config.every_n != 0 {
                continue;
            }
            if frame.gripper.is_some_and(|g| g < 0.0) {
                // The reference synthesizes no views of a frame taken while the gripper opens
                // or closes; the frame itself stays in the trajectory and its real view.
                out.filter("gripper-moving");
                continue;
            }
            for index in 0..self.config.samples {
                let mut rng = perturb::sample_rng(self.seed, &name, sequence, index);
                let t_from_tilde = perturb::sample(&self.ranges, max_step, &mut rng);
                let view = Perturbation {
                    source: frame.clone(),
                    t_from_tilde: Some(t_from_tilde),
                    sample_index: index,
                    trajectory: trajectory.clone(),
                };
                self.emit_unless_dropped(view, out)?;
            }
        }
        Ok(())
    }
}

/// One log's frames as a trajectory: poses and gripper states by sequence, frame numbers
/// from the stamps, and the step size s per frame of gap.
pub fn trajectory_of(log: Arc<str>, frames: &[Arc<PosedImage>]) -> Trajectory {
    let world_from_camera: BTreeMap<u64, _> = frames
        .iter()
        .map(|f| (f.image.origin.sequence, f.world_from_camera))
        .collect();
    let gripper = frames
        .iter()
        .filter_map(|f| Some((f.image.origin.sequence, f.gripper?)))
        .collect();
    let stamps: Vec<(u64, u64)> = frames
        .iter()
        .map(|f| (f.image.origin.sequence, f.image.origin.stamp_nanos))
        .collect();
    let clock = FrameClock::from_stamps(&stamps);
    let max_step = max_step_per_frame(&clock, &world_from_camera);
    Trajectory {
        log,
        world_from_camera,
        gripper,
        clock,
        max_step,
    }
}

impl Operator for PerturbSampleNode {
    fn process(&mut self, _port: usize, frame: Frame, out: &mut Emitter) -> Result<(), BoxError> {
        let posed = frame.into_posed_image()?;
        let log = posed.image.origin.log.clone();
        if self.log.as_ref() != Some(&log) {
            // Sources emit logs one after another: a new log ends the previous trajectory.
            self.emit_trajectory(out)?;
            self.log = Some(log.clone());
        }
        if let Some(last) = self.frames.last()
            && last.image.origin.sequence >= posed.image.origin.sequence
        {
            return Err(PerturbSampleError::OutOfOrder {
                log: log.to_string(),
                sequence: posed.image.origin.sequence,
                previous: last.image.origin.sequence,
            }
            .into());
        }
        self.frames.push(posed);
        Ok(())
    }

    fn flush(&mut self, out: &mut Emitter) -> Result<(), BoxError> {
        self.emit_trajectory(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::operator::wiring::WiredNode;

    fn node(name: &str, op: &str, params: &str) -> WiredNode {
        WiredNode {
            name: name.to_owned(),
            op: crate::ops::registry::find(op).expect("a registered operator"),
            params: toml::from_str(params).unwrap(),
        }
    }

    /// perturb -> synth -> label, and `extra` more nodes reading the synthesized images.
    fn wiring(extra: &[(&str, &str)]) -> Wiring {
        let mut nodes = vec![
            node("perturb", "perturb-sample", ""),
            node("synth", SYNTHESIZE_OPERATOR, ""),
            node("label", LABEL_OPERATOR, "k = 3"),
        ];
        let mut edges = vec![(0, "views", 1), (1, "images", 2)];
        for (name, op) in extra {
            nodes.push(node(name, op, "path = \"x.jsonl\""));
            edges.push((1, "images", nodes.len() - 1));
        }
        Wiring::new(nodes, edges)
    }

    #[test]
    fn views_that_all_end_in_one_label_get_its_rule() {
        assert!(downstream_label(&wiring(&[]), "perturb").is_some());
    }

    #[test]
    fn views_that_also_go_elsewhere_get_no_rule_so_none_is_left_out() {
        // The synthesized images are also logged: every view must be made.
        let also_logged = wiring(&[("log", "frame-log")]);
        assert!(downstream_label(&also_logged, "perturb").is_none());
    }

    #[test]
    fn the_augment_graph_s_ports_are_the_ones_the_plan_follows() {
        assert_eq!(PerturbSample::OUTPUTS[0].name, "views");
        let synth = crate::ops::registry::find(SYNTHESIZE_OPERATOR).unwrap();
        assert_eq!(synth.outputs.first().map(|p| p.name), Some("images"));
    }
}
