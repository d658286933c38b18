//! `gst-source`: camera frames from a GStreamer pipeline that ends in an appsink (a UVC
//! camera through `v4l2src`, a capture card, `rtspsrc`, a file, a test source). JPEG and PNG
//! go out as compressed images, raw RGB/BGR/RGBA/GRAY8 as images, the kinds `shm-source`
//! emits, each stamped with its capture time on the wall clock (the buffer's timestamp
//! through the pipeline's clock and base time, not the time it was taken). Online the newest
//! frame wins and the ones it replaced are counted (filtered, or with `keep_every_frame`, as
//! a recording sets it, skipped: frames lost, exit 3); offline every frame comes, in order.
//!
//! GStreamer is linked only with the `gstreamer` cargo feature (off by default, so the offline
//! job builds on a machine without the system's GStreamer): without it the operator is still
//! declared, so `dmdflow ops` lists it and `dmdflow check` fails on a graph that uses it with
//! what to build and install (`unavailable`).

use schemars::JsonSchema;
use serde::Deserialize;

use crate::frame::FrameKind;
use crate::operator::stream_end::StreamEnd;
use crate::operator::{
    BoxError, BuildFeature, Built, FilterReason, NodeContext, OperatorKind, ParamProblem, PortSpec,
};
pub mod frames;
#[cfg(feature = "gstreamer")]
mod pipeline;

pub struct GstSource;

/// Parameters of `gst-source`.
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct GstSourceConfig {
    /// A pipeline in `gst-launch-1.0` syntax ending in an appsink, e.g. `v4l2src
    /// device=/dev/video0 ! image/jpeg,width=640,height=480,framerate=30/1 ! appsink`. An
    /// appsink without caps of its own is given those the graph takes (JPEG, PNG, or raw
    /// RGB, BGR, RGBA, GRAY8).
    pub pipeline: String,
    /// The appsink to read (its `name=`), where the pipeline has several.
    #[serde(default)]
    pub appsink: Option<String>,
    /// Let the appsink wait for each frame's time on the pipeline clock (plays a file at its
    /// frame rate); off, a live camera's frames are taken the moment they arrive.
    #[serde(default)]
    pub sync: bool,
    /// End the stream when no frame has come for this long (seconds); 0 waits forever.
    #[serde(default = "default_idle")]
    pub idle_secs: f64,
    /// How long to wait for the first frame (seconds), for cameras slow to start; 0 waits
    /// forever.
    #[serde(default = "default_first_frame")]
    pub first_frame_secs: f64,
    /// End the stream after this many frames; 0 for no limit.
    #[serde(default)]
    pub max_frames: u64,
    /// Every frame matters (a recording): online, a frame replaced before the graph took it
    /// is then a frame lost, counted as a skip (`superseded`, exit 3, said in the report),
    /// not filtered. Off (live control), the newest frame winning is the point.
    #[serde(default)]
    pub keep_every_frame: bool,
}

impl GstSourceConfig {
    /// When the stream ends, by the rule every live source shares.
    pub fn stream_end(&self) -> StreamEnd {
        StreamEnd {
            idle_secs: self.idle_secs,
            first_frame_secs: self.first_frame_secs,
            max_frames: self.max_frames,
        }
    }
}

fn default_idle() -> f64 {
    2.0
}

fn default_first_frame() -> f64 {
    30.0
}
/// The reason online frames replaced before the graph took them are counted under.
pub const SUPERSEDED: &str = "superseded";
/// What camera capture needs at build time, for `dmdflow ops` and the error without it.
pub const FEATURE: BuildFeature = BuildFeature {
    feature: "gstreamer",
    enabled: cfg!(feature = "gstreamer"),
    packages: "libgstreamer1.0-dev libgstreamer-plugins-base1.0-dev gstreamer1.0-plugins-base gstreamer1.0-plugins-good",
};

pub const FILTERS: &[FilterReason] = &[FilterReason {
    reason: SUPERSEDED,
    hint: "online the newest camera frame replaces one the graph had not taken yet: the graph is slower than the camera; lower the camera's frame rate in the pipeline or lighten the graph",
}];
impl OperatorKind for GstSource {
    type Config = GstSourceConfig;
    const NAME: &'static str = "gst-source";
    const SUMMARY: &'static str = "Reads camera frames from a GStreamer pipeline ending in an appsink (v4l2src, rtspsrc, files, test sources), stamped at capture.";
    const INPUTS: &'static [PortSpec] = &[];
    const OUTPUTS: &'static [PortSpec] = &[
        PortSpec::output(
            "raw",
            FrameKind::Image,
            "raw frames (RGB, BGR, RGBA, GRAY8)",
        ),
        PortSpec::output(
            "compressed",
            FrameKind::CompressedImage,
            "JPEG or PNG frames",
        ),
        PortSpec::output(
            "holds",
            FrameKind::Action,
            "a hold for each malformed frame and when the pipeline fails (a camera gone)",
        ),
    ];
    const FILTERS: &'static [FilterReason] = FILTERS;
    const NEEDS: Option<BuildFeature> = Some(FEATURE);

    fn check(config: &Self::Config, _ctx: &NodeContext) -> Vec<ParamProblem> {
        let mut problems = Vec::new();
        problems.extend(config.stream_end().problems());
        problems.extend(pipeline_problem(config));
        problems
    }

    fn build(config: Self::Config, ctx: &NodeContext) -> Result<Built, BoxError> {
        build_node(config, ctx)
    }
}

/// Parsing builds the elements without opening a device, so a typo in an element or property
/// name is found by `dmdflow check`, not by the first run on the robot.
#[cfg(feature = "gstreamer")]
fn pipeline_problem(config: &GstSourceConfig) -> Option<ParamProblem> {
    pipeline::parse_problem(config).map(|detail| ParamProblem::new("pipeline", detail))
}

#[cfg(not(feature = "gstreamer"))]
fn pipeline_problem(_config: &GstSourceConfig) -> Option<ParamProblem> {
    Some(ParamProblem {
        param: None,
        message: FEATURE.missing_message(GstSource::NAME),
    })
}

#[cfg(feature = "gstreamer")]
fn build_node(config: GstSourceConfig, ctx: &NodeContext) -> Result<Built, BoxError> {
    Ok(pipeline::unstarted(config, ctx))
}

#[cfg(not(feature = "gstreamer"))]
fn build_node(_config: GstSourceConfig, _ctx: &NodeContext) -> Result<Built, BoxError> {
    Err(FEATURE.missing_message(GstSource::NAME).into())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(pipeline: &str) -> GstSourceConfig {
        GstSourceConfig {
            pipeline: pipeline.to_owned(),
            appsink: None,
            sync: false,
            idle_secs: 2.0,
            first_frame_secs: 30.0,
            max_frames: 0,
            keep_every_frame: false,
        }
    }

    #[test]
    fn without_the_feature_check_and_build_say_what_to_build_and_install() {
        if cfg!(feature = "gstreamer") {
            return;
        }
        let ctx = crate::operator::test_context("camera", vec![]);
        let problems = GstSource::check(&config("videotestsrc ! appsink"), &ctx);
        assert_eq!(problems.len(), 1, "{problems:?}");
        assert_eq!(problems[0].param, None, "the node as a whole is at fault");
        for needed in [
            "`gstreamer` cargo feature",
            "libgstreamer1.0-dev",
            "--features gstreamer",
        ] {
            assert!(
                problems[0].message.contains(needed),
                "{}",
                problems[0].message
            );
        }
        let Err(e) = GstSource::build(config("videotestsrc ! appsink"), &ctx) else {
            panic!("gst-source built without GStreamer");
        };
        assert_eq!(e.to_string(), problems[0].message);
    }

    #[test]
    fn the_idle_limits_must_be_finite_and_not_negative() {
        let ctx = crate::operator::test_context("camera", vec![]);
        let mut bad = config("videotestsrc ! appsink");
        bad.idle_secs = -1.0;
        bad.first_frame_secs = f64::NAN;
        let named: Vec<Option<String>> = GstSource::check(&bad, &ctx)
            .into_iter()
            .map(|p| p.param)
            .filter(|p| p.is_some())
            .collect();
        assert_eq!(
            named,
            [
                Some("idle_secs".to_owned()),
                Some("first_frame_secs".to_owned())
            ]
        );
    }
}
