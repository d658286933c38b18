//! `nvs-pairs`: fine-tuning triples (I_a, I_b, a_from_b) for the view-synthesis model, drawn
//! from each trajectory by the reference's pairing rules: frames at least 15 apart and at most
//! 45 more (play data: 100 more), with the same gripper state; any two frames for COLMAP data.
//! Either every allowed pair, or seeded draws per frame; unknown-scale poses carry the
//! trajectory scale s, so the pose is written over s as the reference's fine-tuning sees it.

use std::sync::Arc;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::augment::perturb::sample_rng;
use crate::augment::sample::log_name;
use crate::augment::trajectory::{FrameClock, max_step_per_frame};
use crate::frame::{Frame, FrameKind, PosedImage, ViewPair};
use crate::operator::{
    BoxError, Built, NodeContext, Operator, OperatorKind, ParamProblem, PortSpec,
};
use crate::transport::Emitter;

pub struct NvsPairs;

/// Which pairing rule applies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Pairing {
    /// Demonstrations with SLAM poses: 15 to 60 frames apart, same gripper state.
    #[default]
    Demo,
    /// Play data: 15 to 115 frames apart, same gripper state.
    Play,
    /// COLMAP reconstructions: any two frames.
    Colmap,
}

impl Pairing {
    /// (least, most) frames apart.
    fn gap(self) -> (u64, u64) {
        match self {
            Pairing::Demo => (15, 15 + 45),
            Pairing::Play => (15, 15 + 100),
            Pairing::Colmap => (1, u64::MAX),
        }
    }
}

/// Which of the allowed pairs are emitted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Selection {
    /// `pairs_per_frame` seeded draws of a partner b for every frame a.
    #[default]
    Draw,
    /// Every allowed ordered pair (a, b), a != b: what the reference's fine-tuning samples
    /// from, one fresh pair at a time.
    All,
}

/// The units `a_from_b` is written in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum PairUnits {
    /// The poses' own units (metric SLAM poses).
    Metric,
    /// Units of the trajectory's largest adjacent-frame step s (unknown-scale COLMAP poses),
    /// as the reference's COLMAP dataset divides them.
    TrajectoryScale,
}

/// Parameters of `nvs-pairs`.
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct NvsPairsConfig {
    #[serde(default)]
    pub pairing: Pairing,
    /// `draw` (seeded partners per frame) or `all` (every allowed pair).
    #[serde(default)]
    pub selection: Selection,
    /// draw: pairs drawn per frame a (partners b chosen at random among the allowed frames).
    #[serde(default = "default_pairs")]
    pub pairs_per_frame: u32,
    /// draw: epochs of draws; each epoch draws afresh (seeded by log, frame, epoch, draw).
    #[serde(default = "default_epochs")]
    pub epochs: u32,
    /// Units of the written `a_from_b`; default `trajectory-scale` for `colmap` pairing,
    /// `metric` otherwise (the reference's COLMAP and SLAM datasets).
    #[serde(default)]
    pub units: Option<PairUnits>,
}

fn default_epochs() -> u32 {
    1
}

impl NvsPairsConfig {
    fn units(&self) -> PairUnits {
        self.units.unwrap_or(if self.pairing == Pairing::Colmap {
            PairUnits::TrajectoryScale
        } else {
            PairUnits::Metric
        })
    }
}

fn default_pairs() -> u32 {
    1
}

impl OperatorKind for NvsPairs {
    type Config = NvsPairsConfig;
    const NAME: &'static str = "nvs-pairs";
    const SUMMARY: &'static str = "Draws (I_a, I_b, a_from_b) view-synthesis fine-tuning pairs from each trajectory by the reference's pairing rules.";
    const INPUTS: &'static [PortSpec] = &[PortSpec::input(
        "posed",
        FrameKind::PosedImage,
        "the frames of one or more trajectories, each log's in order",
    )];
    const OUTPUTS: &'static [PortSpec] = &[PortSpec::output(
        "pairs",
        FrameKind::ViewPair,
        "pairs, in (log, frame a, draw) order",
    )];

    fn check(config: &Self::Config, _ctx: &NodeContext) -> Vec<ParamProblem> {
        let mut problems = Vec::new();
        if config.pairs_per_frame == 0 {
            problems.push(ParamProblem::new("pairs_per_frame", "must be at least 1"));
        }
        if config.epochs == 0 {
            problems.push(ParamProblem::new("epochs", "must be at least 1"));
        }
        problems
    }

    fn build(config: Self::Config, ctx: &NodeContext) -> Result<Built, BoxError> {
        Ok(Built::Operator(Box::new(NvsPairsNode {
            config,
            seed: ctx.seed,
            frames: Vec::new(),
        })))
    }
}

struct NvsPairsNode {
    config: NvsPairsConfig,
    seed: u64,
    frames: Vec<Arc<PosedImage>>,
}

/// Whether frames a and b may form a pair under `pairing`.
pub fn allowed(pairing: Pairing, a: &PosedImage, b: &PosedImage) -> bool {
    let (least, most) = pairing.gap();
    let gap = a.image.origin.sequence.abs_diff(b.image.origin.sequence);
    // A moving gripper (a negative state) pairs with nothing: the reference leaves such
    // frames out of the view-synthesis model's training.
    let moving = |g: Option<f64>| g.is_some_and(|g| g < 0.0);
    if moving(a.gripper) || moving(b.gripper) {
        return false;
    }
    let same_gripper = pairing == Pairing::Colmap || a.gripper == b.gripper;
    gap >= least && gap <= most && same_gripper
}

/// A trajectory with no motion has no scale to divide by.
#[derive(Debug, thiserror::Error)]
#[error(
    "nvs-pairs: log {log}: units = \"trajectory-scale\" needs camera motion, but no frame moves from the one before"
)]
pub struct NoScale {
    log: String,
}

/// The trajectory's step size s, per frame of gap in original frame numbers (as
/// `perturb-sample` measures it), so lost frames do not stretch the length unit.
fn trajectory_step(frames: &[Arc<PosedImage>]) -> f64 {
    let stamps: Vec<(u64, u64)> = frames
        .iter()
        .map(|f| (f.image.origin.sequence, f.image.origin.stamp_nanos))
        .collect();
    let poses: std::collections::BTreeMap<u64, _> = frames
        .iter()
        .map(|f| (f.image.origin.sequence, f.world_from_camera))
        .collect();
    max_step_per_frame(&FrameClock::from_stamps(&stamps), &poses)
}

impl NvsPairsNode {
    fn emit_trajectory(&mut self, out: &mut Emitter) -> Result<(), BoxError> {
        let frames = std::mem::take(&mut self.frames);
        let Some(first) = frames.first() else {
            return Ok(());
        };
        let name = log_name(&first.image.origin.log).to_owned();
        let length_unit = match self.config.units() {
            PairUnits::Metric => 1.0,
            PairUnits::TrajectoryScale => {
                let s = trajectory_step(&frames);
                if !(s.is_finite() && s > 0.0) {
                    return Err(Box::new(NoScale { log: name }));
                }
                s
            }
        };
        let pair = |a: &Arc<PosedImage>, b: &Arc<PosedImage>| {
            Frame::ViewPair(Arc::new(ViewPair {
                a: a.clone(),
                b: b.clone(),
                a_from_b: a.world_from_camera.inverse() * b.world_from_camera,
                length_unit,
            }))
        };
        for a in &frames {
            let partners: Vec<&Arc<PosedImage>> = frames
                .iter()
                .filter(|b| allowed(self.config.pairing, a, b))
                .collect();
            if partners.is_empty() {
                continue;
            }
            if self.config.selection == Selection::All {
                for b in partners {
                    out.emit(0, pair(a, b))?;
                }
                continue;
            }
            for epoch in 0..self.config.epochs {
                for draw in 0..self.config.pairs_per_frame {
                    // Seeded per (log, frame, epoch, draw), like perturbations: independent of
                    // the rest; epoch 0 draws what a single-epoch run draws.
                    let index = epoch
                        .saturating_mul(self.config.pairs_per_frame)
                        .saturating_add(draw);
                    let mut rng = sample_rng(
                        self.seed ^ 0x6e76_7370,
                        &name,
                        a.image.origin.sequence,
                        index,
                    );
                    let pick =
                        ((rng.next_f64() * partners.len() as f64) as usize).min(partners.len() - 1);
                    out.emit(0, pair(a, partners[pick]))?;
                }
            }
        }
        Ok(())
    }
}

impl Operator for NvsPairsNode {
    fn process(&mut self, _port: usize, frame: Frame, out: &mut Emitter) -> Result<(), BoxError> {
        let posed = frame.into_posed_image()?;
        if self
            .frames
            .first()
            .is_some_and(|f| f.image.origin.log != posed.image.origin.log)
        {
            self.emit_trajectory(out)?;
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

    #[test]
    fn zero_pairs_per_frame_and_zero_epochs_are_refused_on_their_names() {
        let config: NvsPairsConfig = toml::from_str("pairs_per_frame = 0\nepochs = 0\n").unwrap();
        let ctx = crate::operator::test_context("pairs", vec!["posed"]);
        let params: Vec<Option<String>> = NvsPairs::check(&config, &ctx)
            .into_iter()
            .map(|p| p.param)
            .collect();
        assert_eq!(
            params,
            [
                Some("pairs_per_frame".to_owned()),
                Some("epochs".to_owned())
            ]
        );
        let defaults: NvsPairsConfig = toml::from_str("").unwrap();
        assert!(NvsPairs::check(&defaults, &ctx).is_empty());
    }
}
