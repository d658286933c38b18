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
