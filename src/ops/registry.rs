//! The operators the engine knows, by name: the one list that `dmdflow check`, `run` and
//! `ops` all read.

use std::sync::LazyLock;

use crate::operator::OpSpec;
use crate::ops;

static REGISTRY: LazyLock<Vec<OpSpec>> = LazyLock::new(|| {
    let mut specs = vec![
        OpSpec::of::<ops::test_pattern::TestPattern>(),
        OpSpec::of::<ops::image_files::ImageFiles>(),
        OpSpec::of::<ops::decode::Decode>(),
        OpSpec::of::<ops::frame_log::FrameLog>(),
        OpSpec::of::<ops::discard::Discard>(),
        OpSpec::of::<ops::pose_join::PoseJoin>(),
        OpSpec::of::<ops::mcap_source::McapSource>(),
        OpSpec::of::<ops::mcap_sink::McapSink>(),
        OpSpec::of::<ops::perturb_sample::PerturbSample>(),
        OpSpec::of::<ops::synthesize::Synthesize>(),
        OpSpec::of::<ops::label::Label>(),
        OpSpec::of::<ops::shard_write::ShardWrite>(),
        OpSpec::of::<ops::lerobot_write::LeRobotWrite>(),
        OpSpec::of::<ops::nvs_pairs::NvsPairs>(),
        OpSpec::of::<ops::policy_infer::PolicyInfer>(),
        OpSpec::of::<ops::shm_source::ShmSource>(),
        OpSpec::of::<ops::gst_source::GstSource>(),
        OpSpec::of::<ops::shm_sink::ShmSink>(),
        OpSpec::of::<ops::action_guard::ActionGuard>(),
    ];
    specs.sort_by_key(|s| s.name);
    specs
});

/// Every operator, sorted by name.
pub fn all() -> &'static [OpSpec] {
    &REGISTRY
}

pub fn find(name: &str) -> Option<&'static OpSpec> {
    all().iter().find(|s| s.name == name)
}
