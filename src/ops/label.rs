//! `label`: the action for every view toward frame t+k of its trajectory, 3-DoF or 6-DoF, in
//! metric, unit or scaled translation units. Horizons count frames of the original recording
//! (lost frames leave gaps) or seconds, with real views on their own horizon; presets set
//! them as the reference does. Views of frames with no t+k, and synthesized views of
//! near-static frames, are filtered and counted. Which views are kept is decided by
//! `augment::label::LabelRule::target`, which `perturb-sample` asks too, so it never emits a
//! view `label` would drop.

use std::sync::Arc;

use crate::augment::label::{
    DROPPED, LabelRule, Target, rotation_vector, translation_label, view_from_target,
};
pub use crate::augment::label::{Dof, LabelConfig};
use crate::frame::{Frame, FrameKind, LabeledSample, TranslationUnits};
use crate::operator::{
    BoxError, Built, FilterReason, NodeContext, OperatorKind, ParamProblem, PerFrame, PerFrameNode,
    PortSpec,
};
use crate::transport::Emitter;

pub struct Label;

/// Why `label` leaves views out, with what to change ([`DROPPED`]); `perturb-sample` counts
/// the views it leaves out for label under the same reasons.
pub const FILTERS: &[FilterReason] = &[
    FilterReason {
        reason: DROPPED[0].0,
        hint: DROPPED[0].1,
    },
    FilterReason {
        reason: DROPPED[1].0,
        hint: DROPPED[1].1,
    },
];

impl OperatorKind for Label {
    type Config = LabelConfig;
    const NAME: &'static str = crate::augment::LABEL_OPERATOR;
    const SUMMARY: &'static str = "Labels every view with the action toward frame t+k: tilde_from_(t+k) = inv(t_from_tilde) * t_from_(t+k).";
    const INPUTS: &'static [PortSpec] = &[PortSpec::input(
        "views",
        FrameKind::SynthesizedView,
        "view images",
    )];
    const OUTPUTS: &'static [PortSpec] = &[PortSpec::output(
        "samples",
        FrameKind::LabeledSample,
        "labeled samples, in input order",
    )];

    const FILTERS: &'static [FilterReason] = FILTERS;

    fn check(config: &Self::Config, _ctx: &NodeContext) -> Vec<ParamProblem> {
        let mut problems = Vec::new();
        for (name, k, secs) in [
            ("k", config.k, config.horizon_secs),
            ("k_real", config.k_real, config.horizon_real_secs),
        ] {
            if k == Some(0) {
                problems.push(ParamProblem::new(name, "must be at least 1"));
            }
            if k.is_some() && secs.is_some() {
                problems.push(ParamProblem::new(
                    name,
                    format!("give the horizon in steps ({name}) or in seconds, not both"),
                ));
            }
            if let Some(s) = secs
                && !(s.is_finite() && s > 0.0)
            {
                problems.push(ParamProblem::new(
                    name,
                    format!("the horizon in seconds must be a finite number > 0, found {s}"),
                ));
            }
        }
        if config.stride == 0 {
            problems.push(ParamProblem::new("stride", "must be at least 1"));
        }
        let units = config.resolved().units;
        match (units, config.scale_factor) {
            (TranslationUnits::FixedScale, None) => problems.push(ParamProblem::new(
                "scale_factor",
                "units = \"fixed-scale\" needs scale_factor",
            )),
            (TranslationUnits::FixedScale, Some(s)) if !(s.is_finite() && s > 0.0) => problems
                .push(ParamProblem::new(
                    "scale_factor",
                    "must be a finite number > 0",
                )),
            (units, Some(_)) if units != TranslationUnits::FixedScale => problems.push(
                ParamProblem::new("scale_factor", "is used only with units = \"fixed-scale\""),
            ),
            _ => {}
        }
        if !(config.min_motion >= 0.0 && config.min_motion_deg >= 0.0) {
            problems.push(ParamProblem::new("min_motion", "thresholds must be >= 0"));
        }
        problems
    }

    fn build(config: Self::Config, _ctx: &NodeContext) -> Result<Built, BoxError> {
        Ok(Built::PerFrame(PerFrameNode::new(LabelNode {
            rule: LabelRule::new(config),
        })))
    }
}

struct LabelNode {
    rule: LabelRule,
}

/// Per-frame: a view's label needs only the view and the trajectory it carries.
impl PerFrame for LabelNode {
    type Prepared = ();

    fn process(&self, _port: usize, frame: Frame, out: &mut Emitter) -> Result<(), BoxError> {
        let view = frame.into_synthesized_view()?;
        let Target {
            k,
            sequence: target,
            t_from_target,
        } = match self.rule.target(&view.perturbation)? {
            Ok(found) => found,
            Err(dropped) => {
                out.filter(dropped.reason());
                return Ok(());
            }
        };
        let p = &view.perturbation;
        let t = p.source.image.origin.sequence;
        let label = view_from_target(&t_from_target, p.t_from_tilde.as_ref());
        let units = self.rule.settings.units;
        let scale = match units {
            TranslationUnits::Metric | TranslationUnits::Unit => 1.0,
            TranslationUnits::TrajectoryScale => p.trajectory.max_step,
            TranslationUnits::FixedScale => self.rule.config.scale_factor.unwrap_or(1.0),
        };
        let sample = LabeledSample {
            k,
            target_sequence: target,
            translation: translation_label(&label, units, scale),
            units,
            rotation: (self.rule.settings.dof == Dof::Full).then(|| rotation_vector(&label)),
            gripper: p.trajectory.gripper.get(&t).copied(),
            view_from_target: label,
            view,
        };
        out.emit(0, Frame::LabeledSample(Arc::new(sample)))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn problems(text: &str) -> Vec<(Option<String>, String)> {
        let config: LabelConfig = toml::from_str(text).unwrap();
        let ctx = crate::operator::test_context("label", vec!["views"]);
        Label::check(&config, &ctx)
            .into_iter()
            .map(|p| (p.param, p.message))
            .collect()
    }

    #[test]
    fn fixed_scale_units_need_a_positive_scale_factor_and_others_refuse_one() {
        let needs = problems("k = 3\nunits = \"fixed-scale\"\n");
        assert_eq!(needs.len(), 1, "{needs:?}");
        assert_eq!(needs[0].0.as_deref(), Some("scale_factor"));
        assert!(needs[0].1.contains("needs scale_factor"), "{needs:?}");
        let bad = problems("k = 3\nunits = \"fixed-scale\"\nscale_factor = -2.0\n");
        assert_eq!(bad[0].0.as_deref(), Some("scale_factor"), "{bad:?}");
        let unused = problems("k = 3\nunits = \"unit\"\nscale_factor = 2.0\n");
        assert!(
            unused[0].1.contains("only with units = \"fixed-scale\""),
            "{unused:?}"
        );
        assert!(problems("k = 3\nunits = \"fixed-scale\"\nscale_factor = 0.02\n").is_empty());
    }

    #[test]
    fn a_stride_of_zero_is_refused() {
        let found = problems("k = 3\nstride = 0\n");
        assert!(
            found.iter().any(|(p, _)| p.as_deref() == Some("stride")),
            "{found:?}"
        );
    }
}
