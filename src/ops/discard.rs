//! `discard`: a sink that takes any frame and drops it, optionally holding each one for a
//! while to play a slow consumer (for measuring throughput and checking backpressure).

use std::time::Duration;

use schemars::JsonSchema;
use serde::Deserialize;

use crate::frame::Frame;
use crate::operator::{
    BoxError, Built, NodeContext, Operator, OperatorKind, ParamProblem, PortSpec,
};
use crate::transport::Emitter;

pub struct Discard;

/// Parameters of `discard`.
#[derive(Debug, Clone, Default, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct DiscardConfig {
    /// Seconds to hold each frame before taking the next (a slow consumer).
    pub delay_secs: f64,
}

impl OperatorKind for Discard {
    type Config = DiscardConfig;
    const NAME: &'static str = "discard";
    const SUMMARY: &'static str = "Takes any frame and drops it, optionally slowly.";
    const INPUTS: &'static [PortSpec] = &[PortSpec::any_input("frames", "frames of any kind")];
    const OUTPUTS: &'static [PortSpec] = &[];

    fn check(config: &Self::Config, _ctx: &NodeContext) -> Vec<ParamProblem> {
        if config.delay_secs.is_finite() && config.delay_secs >= 0.0 {
            Vec::new()
        } else {
            vec![ParamProblem::new(
                "delay_secs",
                "must be a finite number >= 0",
            )]
        }
    }

    fn build(config: Self::Config, _ctx: &NodeContext) -> Result<Built, BoxError> {
        Ok(Built::Operator(Box::new(DiscardSink {
            delay: Duration::from_secs_f64(config.delay_secs),
        })))
    }
}

struct DiscardSink {
    delay: Duration,
}

impl Operator for DiscardSink {
    fn process(&mut self, _port: usize, _frame: Frame, _out: &mut Emitter) -> Result<(), BoxError> {
        if !self.delay.is_zero() {
            std::thread::sleep(self.delay);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::operator::test_context;

    #[test]
    fn takes_any_frame_and_emits_nothing() {
        let Ok(Built::Operator(mut sink)) =
            Discard::build(DiscardConfig::default(), &test_context("d", vec!["frames"]))
        else {
            panic!("discard builds an operator");
        };
        let (mut out, _, counters) = Emitter::capture(0);
        let origin = crate::frame::FrameOrigin {
            log: "log".into(),
            topic: "/pose".into(),
            sequence: 0,
            stamp_nanos: 5,
        };
        let pose = crate::frame::Pose {
            origin,
            world_from_camera: nalgebra::Isometry3::identity(),
            arm: None,
        };
        sink.process(0, Frame::Pose(std::sync::Arc::new(pose)), &mut out)
            .unwrap();
        sink.flush(&mut out).unwrap();
        assert_eq!(
            counters
                .items_out
                .load(std::sync::atomic::Ordering::Relaxed),
            0
        );
    }

    #[test]
    fn a_negative_or_endless_delay_is_refused() {
        let ctx = test_context("d", vec![]);
        for delay_secs in [-1.0, f64::INFINITY, f64::NAN] {
            let problems = Discard::check(&DiscardConfig { delay_secs }, &ctx);
            assert_eq!(problems.len(), 1, "{delay_secs}");
            assert_eq!(problems[0].param.as_deref(), Some("delay_secs"));
        }
        assert!(Discard::check(&DiscardConfig { delay_secs: 0.5 }, &ctx).is_empty());
    }
}
