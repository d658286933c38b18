//! When a silent shared-memory peer is looked at. Whether a publisher lives is read from the
//! iceoryx2 node registry ([`super::ShmSubscriber::publishers`]), and that scan is dear: 13 ms
//! median and up to 38 ms of one core per look with the shipped live graph placed in three
//! processes (about 20 nodes; `dmdflow bench live` at 10 Hz on a 2-core machine, 2026-12-25).
//! Looking after every 50 ms of silence, as the consumers once did, made each 10 Hz frame gap
//! cost five scans, and frames waited behind them. So a stream is looked at only once it is
//! silent for longer than twice its last gap between frames (never sooner than
//! [`FIRST_LOOK`]), then at doubling intervals up to [`LONGEST_WAIT`] while the silence lasts.
//! A peer's death is still told within about two frame periods; the robot's safety never
//! waits for it (the action guard holds on its own deadline).

use std::time::{Duration, Instant};

/// The first look at a stream that has not sent yet, and the least silence looked at.
pub const FIRST_LOOK: Duration = Duration::from_millis(50);
/// The longest silence between two looks.
pub const LONGEST_WAIT: Duration = Duration::from_secs(1);

/// The silence of one stream, and when it is next looked at.
#[derive(Debug, Clone)]
pub struct PeerWatch {
    last_frame: Instant,
    /// Silence (since `last_frame`) at which the next look is due.
    next_look: Duration,
    /// What the silence grows by after each look.
    step: Duration,
}

impl PeerWatch {
    /// A stream that starts now, with no frame yet.
    pub fn new(now: Instant) -> PeerWatch {
        PeerWatch {
            last_frame: now,
            next_look: FIRST_LOOK,
            step: FIRST_LOOK,
        }
    }

    /// A frame came at `now`.
    pub fn frame(&mut self, now: Instant) {
        let gap = now.saturating_duration_since(self.last_frame);
        self.last_frame = now;
        self.step = (gap * 2).clamp(FIRST_LOOK, LONGEST_WAIT);
        self.next_look = self.step;
    }

    /// How long the stream has been silent at `now`.
    pub fn silence(&self, now: Instant) -> Duration {
        now.saturating_duration_since(self.last_frame)
    }

    /// Whether the peer is to be looked at now; a `true` counts as the look.
    pub fn look_due(&mut self, now: Instant) -> bool {
        let silence = self.silence(now);
        if silence < self.next_look {
            return false;
        }
        self.step = (self.step * 2).min(LONGEST_WAIT);
        self.next_look = silence + self.step;
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(v: u64) -> Duration {
        Duration::from_millis(v)
    }

    /// The silences (ms after the last frame) at which looks fall, stepping every 10 ms.
    fn looks(watch: &mut PeerWatch, from: Instant, until_ms: u64) -> Vec<u64> {
        (0..=until_ms / 10)
            .map(|i| i * 10)
            .filter(|&t| watch.look_due(from + ms(t)))
            .collect()
    }

    #[test]
    fn a_steady_stream_is_never_looked_at_between_its_frames() {
        let start = Instant::now();
        let mut watch = PeerWatch::new(start);
        watch.frame(start);
        watch.frame(start + ms(100));
        // 10 Hz: every gap of 100 ms is silence the old 50 ms look scanned in.
        for frame in 2..=50u64 {
            let at = start + ms(100 * frame);
            for t in (10..100).step_by(10) {
                assert!(
                    !watch.look_due(at - ms(100) + ms(t)),
                    "frame {frame} +{t} ms"
                );
            }
            watch.frame(at);
        }
    }

    #[test]
    fn a_stream_that_stops_is_looked_at_after_two_gaps_then_ever_less_often() {
        let start = Instant::now();
        let mut watch = PeerWatch::new(start);
        watch.frame(start + ms(100));
        let last = start + ms(200);
        watch.frame(last);
        assert_eq!(looks(&mut watch, last, 3000), [200, 600, 1400, 2400]);
    }

    #[test]
    fn before_the_first_frame_looks_start_at_fifty_ms_and_back_off_to_a_second() {
        let start = Instant::now();
        let mut watch = PeerWatch::new(start);
        assert_eq!(
            looks(&mut watch, start, 4000),
            [50, 150, 350, 750, 1550, 2550, 3550]
        );
    }

    #[test]
    fn a_fast_stream_is_looked_at_no_sooner_than_fifty_ms() {
        let start = Instant::now();
        let mut watch = PeerWatch::new(start);
        let last = start + ms(5);
        watch.frame(last);
        assert_eq!(looks(&mut watch, last, 200), [50, 150]);
    }
}
