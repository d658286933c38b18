//! `nvs-pairs`: fine-tuning triples (I_a, I_b, a_from_b) for the view-synthesis model, drawn
//! from each trajectory by the reference's pairing rules: frames at least 15 apart and at most
//! 45 more (play data: 100 more), with the same gripper state; any two frames for COLMAP data.

use std::sync::Arc;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::augment::perturb::sample_rng;
use crate::frame::{Frame, FrameKind, PosedImage, ViewPair};
use crate::operator::{
    BoxError, Built, NodeContext, Operator, OperatorKind, ParamProblem, PortSpec,
};
use crate::ops::perturb_sample::log_name;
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

/// Parameters of `nvs-pairs`.
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct NvsPairsConfig {
    #[serde(default)]
    pub pairing: Pairing,
    /// Pairs drawn per frame a (partners b chosen at random among the allowed frames).
    #[serde(default = "default_pairs")]
    pub pairs_per_frame: u32,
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
        if config.pairs_per_frame == 0 {
            vec![ParamProblem::new("pairs_per_frame", "must be at least 1")]
        } else {
            Vec::new()
        }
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

impl NvsPairsNode {
    fn emit_trajectory(&mut self, out: &mut Emitter) -> Result<(), BoxError> {
        let frames = std::mem::take(&mut self.frames);
        let Some(first) = frames.first() else {
            return Ok(());
        };
        let name = log_name(&first.image.origin.log).to_owned();
        for a in &frames {
            let partners: Vec<&Arc<PosedImage>> = frames
                .iter()
                .filter(|b| allowed(self.config.pairing, a, b))
                .collect();
            if partners.is_empty() {
                continue;
            }
            for draw in 0..self.config.pairs_per_frame {
                // Seeded per (log, frame, draw), like perturbations: independent of the rest.
                let mut rng = sample_rng(
                    self.seed ^ 0x6e76_7370,
                    &name,
                    a.image.origin.sequence,
                    draw,
                );
                let pick =
                    ((rng.next_f64() * partners.len() as f64) as usize).min(partners.len() - 1);
                let b = partners[pick];
                let a_from_b = a.world_from_camera.inverse() * b.world_from_camera;
                out.emit(
                    0,
                    Frame::ViewPair(Arc::new(ViewPair {
                        a: a.clone(),
                        b: b.clone(),
                        a_from_b,
                    })),
                )?;
            }
        }
        Ok(())
    }
}

impl Operator for NvsPairsNode {
    fn process(&mut self, _port: usize, frame: Frame, out: &mut Emitter) -> Result<(), BoxError> {
        let Frame::PosedImage(posed) = frame else {
            // Invariant: the validator wires only posed-image edges here.
            unreachable!("nvs-pairs got a {} frame", frame.kind())
        };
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
