//! `shm-sink`: actions to the robot process over iceoryx2 shared memory, each stamped with the
//! frame it came from (and the time it was sent), hold actions included.

use schemars::JsonSchema;
use serde::Deserialize;

use crate::clock::wall_clock_nanos;
use crate::frame::{Frame, FrameKind};
use crate::operator::{
    BoxError, Built, NodeContext, Operator, OperatorKind, ParamProblem, PortSpec, Running,
};
use crate::transport::Emitter;
use crate::transport::shm::{
    ACTION_BYTES, ActionRecord, ShmEncoding, ShmHeader, ShmPublisher, encode_action,
};

pub struct ShmSink;

/// Parameters of `shm-sink`.
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ShmSinkConfig {
    /// The iceoryx2 service the robot process subscribes to.
    pub service: String,
}

impl OperatorKind for ShmSink {
    type Config = ShmSinkConfig;
    const NAME: &'static str = "shm-sink";
    const SUMMARY: &'static str = "Publishes actions to another process over iceoryx2 shared memory, stamped with their frame.";
    const INPUTS: &'static [PortSpec] = &[PortSpec::input(
        "actions",
        FrameKind::Action,
        "actions, in order",
    )];
    const OUTPUTS: &'static [PortSpec] = &[];

    fn check(config: &Self::Config, _ctx: &NodeContext) -> Vec<ParamProblem> {
        if config.service.is_empty() || config.service.starts_with('/') {
            vec![ParamProblem::new(
                "service",
                "a service name like \"robot/actions\" (not empty, no leading /)",
            )]
        } else {
            Vec::new()
        }
    }

    fn build(config: Self::Config, _ctx: &NodeContext) -> Result<Built, BoxError> {
        Ok(Built::unstarted(move || {
            let publisher = ShmPublisher::open(&config.service, ACTION_BYTES)?;
            Ok(Running::Operator(Box::new(ShmSinkNode { publisher })))
        }))
    }
}

/// A started `shm-sink`: its service open.
struct ShmSinkNode {
    publisher: ShmPublisher,
}

impl Operator for ShmSinkNode {
    fn process(&mut self, _port: usize, frame: Frame, _out: &mut Emitter) -> Result<(), BoxError> {
        let action = frame.into_action()?;
        let record = ActionRecord::of(&action);
        let header = ShmHeader {
            stamp_nanos: action.origin.stamp_nanos,
            sent_nanos: wall_clock_nanos(),
            sequence: action.origin.sequence,
            width: 0,
            height: 0,
            encoding: ShmEncoding::Action,
            payload_len: ACTION_BYTES as u64,
            world_from_camera: None,
        };
        let mut bytes = [0u8; ACTION_BYTES];
        encode_action(&record, &mut bytes);
        self.publisher.publish(&header, &bytes)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{Action, FrameOrigin, HoldReason};
    use crate::transport::shm::{ShmSubscriber, decode_action};

    #[test]
    fn a_service_name_must_be_given_without_a_leading_slash() {
        let ctx = crate::operator::test_context("robot", vec!["actions"]);
        for bad in ["", "/robot/actions"] {
            let config = ShmSinkConfig {
                service: bad.to_owned(),
            };
            let problems = ShmSink::check(&config, &ctx);
            assert_eq!(problems.len(), 1, "{bad:?}: {problems:?}");
            assert_eq!(problems[0].param.as_deref(), Some("service"));
        }
        let good = ShmSinkConfig {
            service: "robot/actions".to_owned(),
        };
        assert!(ShmSink::check(&good, &ctx).is_empty());
    }

    /// An action goes out as the robot reads it: its frame's stamp and sequence in the
    /// header, the record (a hold with its reason here) as the payload.
    #[test]
    fn an_action_reaches_a_subscriber_with_its_frames_stamp_and_hold_reason() {
        let service = format!("dmdflow/test/shm-sink-unit/{}", std::process::id());
        let robot = ShmSubscriber::open(&service).unwrap();
        let ctx = crate::operator::test_context("robot", vec!["actions"]);
        let config = ShmSinkConfig {
            service: service.clone(),
        };
        let Ok(Running::Operator(mut sink)) = ShmSink::build(config, &ctx).unwrap().start() else {
            panic!("shm-sink starts as an operator");
        };
        let origin = FrameOrigin {
            log: "shm:camera".into(),
            topic: "camera".into(),
            sequence: 41,
            stamp_nanos: 1_234_567,
        };
        let (mut out, _outputs, _counters) = Emitter::capture(0);
        sink.process(
            0,
            Frame::Action(std::sync::Arc::new(Action::hold(
                origin,
                HoldReason::MissingFrame,
            ))),
            &mut out,
        )
        .unwrap();
        robot
            .wait_for_frame(std::time::Duration::from_secs(2))
            .unwrap();
        let (header, payload) = robot.receive().unwrap().expect("the action arrived");
        assert_eq!(header.encoding, ShmEncoding::Action);
        assert_eq!((header.sequence, header.stamp_nanos), (41, 1_234_567));
        let record = decode_action(&payload).unwrap();
        assert!(record.is_hold());
        assert_eq!(
            crate::transport::shm::hold_reason(record.hold),
            Some(HoldReason::MissingFrame)
        );
    }
}
