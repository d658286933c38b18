//! The pace live tests run at on this machine, from the test policy's inference time
//! measured first (shared by the simulated-robot loop and the Franka loop).

use std::time::{Duration, Instant};

/// The rate and guard deadline a live test runs at here, from the test policy's inference
/// time measured on this machine first: the loop's behaviour is what the tests check, and a
/// 30 Hz loop around a policy that takes 80 ms a call (a slow 2-core machine) only holds.
#[derive(Debug, Clone, Copy)]
pub struct LivePace {
    pub rate_hz: f64,
    pub deadline_ms: f64,
}

impl LivePace {
    pub fn period(self) -> Duration {
        Duration::from_secs_f64(1.0 / self.rate_hz)
    }

    /// A window long enough for `frames` frames at this pace, and never under `at_least`.
    pub fn window(self, frames: u32, at_least: Duration) -> Duration {
        (self.period() * frames).max(at_least)
    }
}

pub fn live_pace() -> LivePace {
    static PACE: std::sync::OnceLock<LivePace> = std::sync::OnceLock::new();
    *PACE.get_or_init(|| {
        use dmdflow::models::policy::Policy;
        use dmdflow::models::runtime::{Device, IdleThreads};
        let model = super::models_dir().join("policy_resnet18.onnx");
        // The same two threads graphs/live.toml gives the policy.
        let mut policy =
            Policy::open(&model, Device::Cpu, 2, IdleThreads::Sleep).expect("open the test policy");
        let side = policy.preprocessing().side as usize;
        let input = vec![0.25_f32; 3 * side * side];
        let mut slowest = Duration::ZERO;
        for call in 0..8 {
            let started = Instant::now();
            policy.run(&input, 1).expect("run the test policy");
            if call >= 2 {
                slowest = slowest.max(started.elapsed());
            }
        }
        let slowest_ms = slowest.as_secs_f64() * 1e3;
        // Decode, the guard and the robot's renderer share the cores with the policy: a
        // period of twice the slowest call leaves room for them, and a deadline of three
        // calls and 50 ms more lets an on-time frame through on a loaded machine.
        let pace = LivePace {
            rate_hz: f64::min(30.0, 1e3 / (2.0 * slowest_ms)),
            deadline_ms: f64::max(100.0, 3.0 * slowest_ms + 50.0),
        };
        eprintln!(
            "live pace: the test ResNet-18 takes up to {slowest_ms:.1} ms a call here, so the live \
             tests run at {:.1} Hz with a {:.0} ms guard deadline",
            pace.rate_hz, pace.deadline_ms
        );
        pace
    })
}
