//! The Franka bridge's 1 kHz loop timing against the franky-sim FR3: period jitter (|period -
//! 1 ms|, wall clock between robot states) p99 and max, for our loop (interpolator, target
//! transform, limit check) and, in the same run, two baselines: franka-rs's own loop echoing
//! the commanded pose with none of our work, and a bare 1 kHz sleep loop with no robot.
//!
//! `cargo bench --bench franka_loop` (FRANKA_BENCH_SECS, default 8 s per loop).

#[path = "../tests/it/support/franka_sim.rs"]
mod franka_sim;

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use dmdflow::franka::bridge::{self, BridgeInput, BridgeOptions};
use dmdflow::franka::target::{ActionMode, TargetOptions, WorkspaceBox};
use dmdflow::transport::shm::ActionRecord;

struct Jitter {
    p99_us: f64,
    max_us: f64,
    cycles: usize,
}

fn jitter(periods_us: &mut [f64]) -> Jitter {
    let mut j: Vec<f64> = periods_us.iter().map(|p| (p - 1000.0).abs()).collect();
    j.sort_by(f64::total_cmp);
    let p99 = j[((j.len() as f64 * 0.99).ceil() as usize).clamp(1, j.len()) - 1];
    Jitter {
        p99_us: p99,
        max_us: *j.last().unwrap_or(&0.0),
        cycles: j.len(),
    }
}

fn sleep_loop(cycles: usize) -> Jitter {
    let mut periods = Vec::with_capacity(cycles);
    let start = Instant::now();
    let mut last = start;
    for k in 1..=cycles {
        let deadline = start + Duration::from_micros(1000 * k as u64);
        let now = Instant::now();
        if deadline > now {
            std::thread::sleep(deadline - now);
        }
        let now = Instant::now();
        periods.push((now - last).as_secs_f64() * 1e6);
        last = now;
    }
    jitter(&mut periods)
}

fn franka_rs_loop(address: &str, cycles: usize) -> Jitter {
    let robot = franka::Robot::new(address, franka::RealtimeConfig::Ignore).expect("connect");
    let mut motion = robot
        .start_cartesian_pose_control(franka::MoveControllerMode::CartesianImpedance)
        .expect("start a motion");
    let (state, _) = motion.read_once().expect("first state");
    let pose = state.O_T_EE_c;
    let mut periods = Vec::with_capacity(cycles);
    let mut last = Instant::now();
    for k in 0..cycles {
        let mut command = franka::CartesianPose::new(pose);
        command.motion_finished = k + 1 == cycles;
        motion.write_once(&command, None).expect("write");
        if command.motion_finished {
            break;
        }
        motion.read_once().expect("read");
        let now = Instant::now();
        periods.push((now - last).as_secs_f64() * 1e6);
        last = now;
    }
    jitter(&mut periods)
}

fn main() {
    let secs: f64 = std::env::var("FRANKA_BENCH_SECS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(8.0);
    let cycles = (secs * 1000.0) as usize;
    let python = std::env::var("DMDFLOW_PYTHON").map_or_else(
        |_| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python"),
        PathBuf::from,
    );
    let sim = match franka_sim::start(&python) {
        Ok(sim) => sim,
        Err(e) => {
            println!("SKIPPED franka_loop: no simulator ({e:?})");
            return;
        }
    };

    let sleep = sleep_loop(cycles);
    let bare = franka_rs_loop(&sim.address, cycles);

    let (tx, rx) = crossbeam_channel::bounded(64);
    let mut options = BridgeOptions::new(TargetOptions {
        mode: ActionMode::Direction { step_m: 0.01 },
        ee_from_camera: nalgebra::Isometry3::identity(),
        workspace: WorkspaceBox {
            min: [0.15, -0.6, 0.05],
            max: [0.85, 0.6, 0.9],
        },
        max_step_m: 0.05,
        max_step_rad: 0.35,
    });
    options.max_secs = Some(secs);
    options.engine_timeout_secs = 10.0;
    // A 10 Hz policy stepping 1 cm back and forth along the optical axis, until the bridge
    // has stopped (at max_secs of robot time) and dropped its end of the channel.
    let feeder = std::thread::Builder::new()
        .name("feeder".into())
        .spawn(move || {
            for k in 0.. {
                let z = if (k / 10) % 2 == 0 { 1.0 } else { -1.0 };
                let action = BridgeInput::Action {
                    record: ActionRecord {
                        translation: [0.0, 0.0, z],
                        rotation: None,
                        gripper: None,
                        hold: 0,
                        ..Default::default()
                    },
                    stamp_nanos: 0,
                };
                if tx.send(action).is_err() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(100));
            }
        })
        .expect("spawn the feeder thread");
    let stop = Arc::new(AtomicBool::new(false));
    let report = bridge::run(
        &sim.address,
        franka::RealtimeConfig::Ignore,
        &rx,
        &options,
        &stop,
    )
    .expect("the bridge connects");
    drop(rx);
    let _ = feeder.join();
    let t = &report.timing;

    println!("franka_loop: {secs} s per loop against franky-sim (1 kHz, Python + MuJoCo)");
    println!(
        "  bare sleep loop (no robot):      jitter p99 {:7.1} us  max {:8.1} us  ({} cycles)",
        sleep.p99_us, sleep.max_us, sleep.cycles
    );
    println!(
        "  franka-rs loop, echo (no work):  jitter p99 {:7.1} us  max {:8.1} us  ({} cycles)",
        bare.p99_us, bare.max_us, bare.cycles
    );
    println!(
        "  dmdflow bridge (interp + check): jitter p99 {:7.1} us  max {:8.1} us  ({} cycles, {} targets, {} late by robot time, longest {:.1} ms, {} limit violations)",
        t.jitter_p99_us,
        t.jitter_max_us,
        t.cycles,
        report.targets.len(),
        report.late_cycles,
        report.longest_robot_period_secs * 1e3,
        report.limits.violating_commands
    );
    println!(
        "  bridge / franka-rs echo: p99 {:.2}x, max {:.2}x; our work per cycle p99 {:.1} us, max {:.1} us",
        t.jitter_p99_us / bare.p99_us.max(1e-9),
        t.jitter_max_us / bare.max_us.max(1e-9),
        t.compute_p99_us,
        t.compute_max_us
    );
}
