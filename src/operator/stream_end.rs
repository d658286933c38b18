//! What the live sources (`shm-source`, `gst-source`) share. When a stream ends: after
//! `max_frames` frames, or when no frame has come for `idle_secs` (before the first,
//! `first_frame_secs`; 0 waits forever); both take these three parameters under the same
//! names and end their streams by this one rule. And the hold they raise for a frame gone
//! wrong or a camera gone ([`hold_now`]).

use std::sync::Arc;
use std::time::Duration;

use super::ParamProblem;
use crate::frame::{Action, Frame, FrameOrigin, HoldReason};

/// A hold stamped now on the wall clock, named after the source's latest frame `sequence`.
pub fn hold_now(log: &Arc<str>, topic: &Arc<str>, sequence: u64, reason: HoldReason) -> Frame {
    let origin = FrameOrigin {
        log: log.clone(),
        topic: topic.clone(),
        sequence,
        stamp_nanos: crate::clock::wall_clock_nanos(),
    };
    Frame::Action(Arc::new(Action::hold(origin, reason)))
}

/// A live source's end-of-stream parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StreamEnd {
    pub idle_secs: f64,
    pub first_frame_secs: f64,
    pub max_frames: u64,
}

impl StreamEnd {
    /// The parameters that cannot be used, each on its name.
    pub fn problems(&self) -> Vec<ParamProblem> {
        [
            ("idle_secs", self.idle_secs),
            ("first_frame_secs", self.first_frame_secs),
        ]
        .into_iter()
        .filter(|(_, value)| !(value.is_finite() && *value >= 0.0))
        .map(|(name, _)| ParamProblem::new(name, "must be a finite number >= 0"))
        .collect()
    }

    /// Whether the source has given all the frames it was asked for.
    pub fn all_taken(&self, received: u64) -> bool {
        self.max_frames > 0 && received >= self.max_frames
    }

    /// Whether a silence this long, after `received` frames, ends the stream.
    pub fn silent_too_long(&self, received: u64, silence: Duration) -> bool {
        let limit = if received == 0 {
            self.first_frame_secs
        } else {
            self.idle_secs
        };
        limit > 0.0 && silence.as_secs_f64() > limit
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const END: StreamEnd = StreamEnd {
        idle_secs: 2.0,
        first_frame_secs: 30.0,
        max_frames: 5,
    };

    #[test]
    fn the_first_frame_is_waited_for_longer_than_a_silence_between_frames() {
        let ten = Duration::from_secs(10);
        assert!(!END.silent_too_long(0, ten), "before the first frame: 30 s");
        assert!(END.silent_too_long(1, ten), "after a frame: 2 s");
        let forever = StreamEnd {
            idle_secs: 0.0,
            ..END
        };
        assert!(!forever.silent_too_long(1, Duration::from_secs(3600)));
    }

    #[test]
    fn max_frames_ends_the_stream_and_zero_means_no_limit() {
        assert!(!END.all_taken(4));
        assert!(END.all_taken(5));
        assert!(
            !StreamEnd {
                max_frames: 0,
                ..END
            }
            .all_taken(u64::MAX)
        );
    }

    #[test]
    fn negative_or_nan_limits_are_refused_on_their_names() {
        let bad = StreamEnd {
            idle_secs: -1.0,
            first_frame_secs: f64::NAN,
            max_frames: 0,
        };
        let names: Vec<Option<String>> = bad.problems().into_iter().map(|p| p.param).collect();
        assert_eq!(
            names,
            [
                Some("idle_secs".to_owned()),
                Some("first_frame_secs".to_owned())
            ]
        );
        assert!(END.problems().is_empty());
    }
}
