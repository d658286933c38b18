//! `test-pattern`: a source of synthetic RGB frames (a moving gradient), at a set rate or as
//! fast as consumers take them; for trying graphs and measuring the engine without a log.

use std::sync::Arc;
use std::time::{Duration, Instant};

use bytes::Bytes;
use schemars::JsonSchema;
use serde::Deserialize;

use crate::clock::wall_clock_nanos;
use crate::frame::{Frame, FrameKind, FrameOrigin, Image, PixelFormat, PixelMap};
use crate::operator::{
    BoxError, Built, NodeContext, OperatorKind, ParamProblem, PortSpec, Produced, Source,
};
use crate::transport::Emitter;

pub struct TestPattern;

/// Parameters of `test-pattern`.
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct TestPatternConfig {
    /// Number of frames to emit.
    pub count: u64,
    pub width: u32,
    pub height: u32,
    /// Frames per second; 0 emits as fast as the consumers take them.
    pub rate_hz: f64,
    /// Stamp frames with the wall clock at emission (as a live camera does) instead of
    /// `sequence / rate`; for latency measurements.
    pub wall_clock: bool,
}

impl Default for TestPatternConfig {
    fn default() -> Self {
        TestPatternConfig {
            count: 100,
            width: 320,
            height: 240,
            rate_hz: 0.0,
            wall_clock: false,
        }
    }
}

impl OperatorKind for TestPattern {
    type Config = TestPatternConfig;
    const NAME: &'static str = "test-pattern";
    const SUMMARY: &'static str = "Emits synthetic RGB frames (a moving gradient) at a set rate.";
    const INPUTS: &'static [PortSpec] = &[];
    const OUTPUTS: &'static [PortSpec] = &[PortSpec::output(
        "image",
        FrameKind::Image,
        "RGB8 frames, sequence from 0",
    )];

    fn check(config: &Self::Config, _ctx: &NodeContext) -> Vec<ParamProblem> {
        let mut problems = Vec::new();
        let side = 1..=crate::frame::pixels::MAX_SIDE;
        if !(side.contains(&config.width) && side.contains(&config.height)) {
            problems.push(ParamProblem::new(
                "width",
                format!(
                    "width and height must be 1 to {}",
                    crate::frame::pixels::MAX_SIDE
                ),
            ));
        }
        if !(config.rate_hz.is_finite() && config.rate_hz >= 0.0) {
            problems.push(ParamProblem::new("rate_hz", "must be a finite number >= 0"));
        }
        problems
    }

    fn build(config: Self::Config, ctx: &NodeContext) -> Result<Built, BoxError> {
        Ok(Built::Source(Box::new(TestPatternSource {
            config,
            log: Arc::from(format!("test-pattern:{}", ctx.node)),
            topic: Arc::from("image"),
            next: 0,
            started: None,
        })))
    }
}

struct TestPatternSource {
    config: TestPatternConfig,
    log: Arc<str>,
    topic: Arc<str>,
    next: u64,
    started: Option<Instant>,
}

/// The pixels of frame `index`: deterministic, different every frame.
pub fn pattern(width: u32, height: u32, index: u64) -> Vec<u8> {
    let mut pixels = Vec::with_capacity(width as usize * height as usize * 3);
    let shift = (index % 256) as u32;
    for y in 0..height {
        for x in 0..width {
            pixels.push(((x + shift) % 256) as u8);
            pixels.push(((y + shift) % 256) as u8);
            pixels.push(((x ^ y) % 256) as u8);
        }
    }
    pixels
}

impl Source for TestPatternSource {
    fn produce(&mut self, out: &mut Emitter) -> Result<Produced, BoxError> {
        if self.next >= self.config.count {
            return Ok(Produced::Done);
        }
        let period_nanos = if self.config.rate_hz > 0.0 {
            (1e9 / self.config.rate_hz) as u64
        } else {
            0
        };
        if period_nanos > 0 {
            let started = *self.started.get_or_insert_with(Instant::now);
            let due = started + Duration::from_nanos(period_nanos * self.next);
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
        }
        let (w, h) = (self.config.width, self.config.height);
        let image = Image {
            origin: FrameOrigin {
                log: self.log.clone(),
                topic: self.topic.clone(),
                sequence: self.next,
                stamp_nanos: if self.config.wall_clock {
                    wall_clock_nanos()
                } else {
                    self.next * period_nanos.max(1)
                },
            },
            frame_id: Arc::from("camera"),
            width: w,
            height: h,
            format: PixelFormat::Rgb8,
            pixels: Bytes::from(pattern(w, h, self.next)),
            from_recorded: PixelMap::IDENTITY,
            rectified_to: None,
            encoded: None,
        };
        out.emit(0, Frame::Image(Arc::new(image)))?;
        self.next += 1;
        Ok(Produced::More)
    }

    fn expected_items(&self) -> Option<u64> {
        Some(self.config.count)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::operator::test_context;

    #[test]
    fn emits_count_frames_numbered_from_zero() {
        let config = TestPatternConfig {
            count: 3,
            width: 4,
            height: 2,
            ..TestPatternConfig::default()
        };
        let Ok(Built::Source(mut source)) =
            TestPattern::build(config, &test_context("cam", vec![]))
        else {
            panic!("test-pattern builds a source");
        };
        assert_eq!(source.expected_items(), Some(3));
        let (mut out, outputs, _) = Emitter::capture(1);
        while source.produce(&mut out).unwrap() == Produced::More {}
        let frames: Vec<Frame> = outputs[0].try_iter().collect();
        assert_eq!(frames.len(), 3);
        for (i, frame) in frames.into_iter().enumerate() {
            let image = frame.into_image().unwrap();
            assert_eq!(image.origin.sequence, i as u64);
            assert_eq!(&*image.origin.log, "test-pattern:cam");
            assert_eq!(image.pixels.as_ref(), pattern(4, 2, i as u64).as_slice());
        }
    }

    #[test]
    fn frames_differ_from_one_to_the_next() {
        assert_ne!(pattern(8, 8, 0), pattern(8, 8, 1));
        assert_eq!(pattern(8, 8, 3), pattern(8, 8, 3 + 256));
    }
}
