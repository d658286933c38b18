//! Frame numbers in the original recording, recovered from stamps: frames lost before the
//! log was written (a SLAM that lost track, an import that dropped images) leave gaps
//! instead of shifting every later frame. Horizons ("t + k frames", "0.5 s ahead") count in
//! these numbers; a `Trajectory` carries its clock.

use std::collections::BTreeMap;

/// Frame numbers of one trajectory.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameClock {
    /// The median time between adjacent frames, per frame of sequence difference; 0 for a
    /// trajectory of fewer than two frames (or one whose stamps never advance).
    pub period_secs: f64,
    /// Sequence (position in the log's topic) to frame number.
    pub number_of: BTreeMap<u64, u64>,
    /// Frame number to sequence.
    pub sequence_at: BTreeMap<u64, u64>,
}

impl FrameClock {
    /// Numbers frames from `(sequence, stamp_nanos)` pairs in sequence order. The first frame
    /// is number 0; each next frame is `max(1, round(dt / period))` numbers after the one
    /// before, so stamp jitter below half a period never opens a gap and a lost frame
    /// (a gap near two periods or more) always does.
    pub fn from_stamps(frames: &[(u64, u64)]) -> FrameClock {
        let mut per_frame: Vec<f64> = frames
            .windows(2)
            .filter_map(|w| {
                let (dseq, dt) = (w[1].0.checked_sub(w[0].0)?, w[1].1.checked_sub(w[0].1)?);
                (dseq > 0 && dt > 0).then(|| dt as f64 / dseq as f64)
            })
            .collect();
        per_frame.sort_by(f64::total_cmp);
        // The lower median: with two steps, one across a lost frame, the regular one wins.
        let period_nanos = per_frame
            .get(per_frame.len().saturating_sub(1) / 2)
            .copied()
            .unwrap_or(0.0);
        let mut number_of = BTreeMap::new();
        let mut sequence_at = BTreeMap::new();
        let mut previous: Option<(u64, u64)> = None; // (stamp, number)
        for &(sequence, stamp) in frames {
            let number = match previous {
                None => 0,
                Some((last_stamp, last_number)) => {
                    let steps = if period_nanos > 0.0 {
                        (stamp.saturating_sub(last_stamp) as f64 / period_nanos).round() as u64
                    } else {
                        1
                    };
                    last_number + steps.max(1)
                }
            };
            number_of.insert(sequence, number);
            sequence_at.insert(number, sequence);
            previous = Some((stamp, number));
        }
        FrameClock {
            period_secs: period_nanos / 1e9,
            number_of,
            sequence_at,
        }
    }

    /// The sequence of the frame `frames_ahead` numbers after frame `sequence`, if the
    /// trajectory has it (it may have been lost).
    pub fn ahead(&self, sequence: u64, frames_ahead: u64) -> Option<u64> {
        let number = self.number_of.get(&sequence)?;
        self.sequence_at.get(&(number + frames_ahead)).copied()
    }

    /// Frames per second, 0 where unknown.
    pub fn rate_hz(&self) -> f64 {
        if self.period_secs > 0.0 {
            1.0 / self.period_secs
        } else {
            0.0
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn lost_frames_leave_gaps_in_the_numbers() {
        // 10 Hz; the frames at 300 ms and 400 ms were lost before the log was written, so the
        // log's sequences run on without them.
        let frames: Vec<(u64, u64)> = [0, 100, 200, 500, 600]
            .iter()
            .enumerate()
            .map(|(i, ms)| (i as u64, ms * MS))
            .collect();
        let clock = FrameClock::from_stamps(&frames);
        assert!((clock.period_secs - 0.1).abs() < 1e-12);
        let numbers: Vec<u64> = clock.number_of.values().copied().collect();
        assert_eq!(numbers, [0, 1, 2, 5, 6]);
        assert_eq!(clock.ahead(0, 2), Some(2));
        assert_eq!(clock.ahead(1, 2), None, "frame 3 was lost");
        assert_eq!(clock.ahead(2, 3), Some(3));
    }

    #[test]
    fn jitter_below_half_a_period_opens_no_gap() {
        let stamps = [0, 33, 70, 99, 131, 170];
        let frames: Vec<(u64, u64)> = stamps
            .iter()
            .enumerate()
            .map(|(i, ms)| (i as u64, ms * MS))
            .collect();
        let clock = FrameClock::from_stamps(&frames);
        let numbers: Vec<u64> = clock.number_of.values().copied().collect();
        assert_eq!(numbers, [0, 1, 2, 3, 4, 5]);
    }
}
