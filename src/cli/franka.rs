//! `dmdflow franka`: the bridge process. Reads the engine's actions over shared memory and
//! drives a Franka Research 3 (or a simulator speaking FCI) until stopped; prints the report.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, bail};
use clap::{Args, ValueEnum};
use nalgebra::Isometry3;

use super::exit;
use crate::franka::bridge::{self, BridgeEnd, BridgeOptions, BridgeReport, StopReason};
use crate::franka::interpolate::InterpolatorOptions;
use crate::franka::limits::DerivativeLimits;
use crate::franka::target::{ActionMode, TargetOptions, WorkspaceBox};

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Mode {
    /// The translation is a direction: move --step-m along it (DMD's 1 cm step).
    Direction,
    /// Translation (m) and rotation vector (rad): a relative camera pose.
    Pose,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Gripper {
    /// The Franka Hand, read on the robot's host at its port 1338; its width and state go out
    /// with every camera pose (and into a recording's /gripper topic).
    Franka,
    /// No gripper read: poses go out without one.
    None,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Realtime {
    /// Require a realtime kernel and SCHED_FIFO (for a real robot).
    Enforce,
    /// Run without (for a simulator).
    Ignore,
}

#[derive(Debug, Args)]
pub struct FrankaArgs {
    /// The robot's address (HOST or HOST:PORT; FCI's port 1337 by default).
    #[arg(long)]
    robot: String,
    /// The iceoryx2 service the engine's shm-sink publishes actions on.
    #[arg(long, default_value = "dmdflow/actions")]
    actions: String,
    /// The hand camera's pose on the end effector, ee_from_camera, as x,y,z,qx,qy,qz,qw
    /// (metres; camera in OpenCV axes; see schemas/franka.md). No default: it is a calibration.
    #[arg(long, value_name = "X,Y,Z,QX,QY,QZ,QW", allow_hyphen_values = true)]
    ee_from_camera: String,
    /// The iceoryx2 service the hand camera's pose (`O_T_EE * ee_from_camera`, base frame) is
    /// published on, for the engine's `shm-source` and `pose-join` (schemas/franka.md).
    #[arg(long, default_value = "dmdflow/poses")]
    poses: String,
    /// How often the camera pose is published (Hz, at most 1000: one per robot state); 0
    /// publishes none.
    #[arg(long, default_value_t = 100.0)]
    pose_rate_hz: f64,
    /// The gripper whose width and state are published with the poses. A Franka Hand that
    /// cannot be reached is an error before anything moves.
    #[arg(long, value_enum, default_value = "franka")]
    gripper: Gripper,
    /// Record demonstrations instead of running a policy: put the arm in guiding mode (all six
    /// axes free, moved by hand with the pilot's enabling button), command nothing, and only
    /// publish the camera pose until Ctrl-C or --max-secs; with graphs/record-franka.toml.
    #[arg(long)]
    guiding: bool,
    /// How actions are read.
    #[arg(long, value_enum, default_value = "direction")]
    mode: Mode,
    /// The step length in direction mode (m).
    #[arg(long, default_value_t = 0.01)]
    step_m: f64,
    /// The largest end-effector displacement one action may ask for (m).
    #[arg(long, default_value_t = 0.05)]
    max_step_m: f64,
    /// The largest end-effector rotation one action may ask for (degrees).
    #[arg(long, default_value_t = 20.0)]
    max_step_deg: f64,
    /// The workspace box in the base frame, xmin,ymin,zmin,xmax,ymax,zmax (m).
    #[arg(
        long,
        default_value = "0.15,-0.6,0.05,0.85,0.6,0.9",
        allow_hyphen_values = true
    )]
    workspace: String,
    /// The interpolator's translation limits: velocity, acceleration, jerk (m/s, m/s^2, m/s^3).
    #[arg(long, default_value = "0.3,2,200")]
    translation_limits: String,
    /// The interpolator's rotation limits: velocity, acceleration, jerk (rad/s, ...).
    #[arg(long, default_value = "0.5,3,300")]
    rotation_limits: String,
    /// After an action, engine silence this long makes the arm hold (s).
    #[arg(long, default_value_t = 0.3)]
    engine_timeout_secs: f64,
    /// With no action for this long after the last one, stop and exit (s); without it the
    /// bridge holds until stopped.
    #[arg(long)]
    idle_exit_secs: Option<f64>,
    /// Stop and exit after this long (s).
    #[arg(long)]
    max_secs: Option<f64>,
    /// Realtime scheduling of the 1 kHz loop.
    #[arg(long, value_enum, default_value = "enforce")]
    realtime: Realtime,
    /// Write the full report as JSON to this file.
    #[arg(long, value_name = "FILE")]
    report: Option<PathBuf>,
}

fn numbers<const N: usize>(flag: &str, text: &str) -> anyhow::Result<[f64; N]> {
    let values: Vec<f64> = text
        .split(',')
        .map(|s| s.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("--{flag} {text:?}: expected {N} comma-separated numbers"))?;
    let Ok(values) = <[f64; N]>::try_from(values.as_slice()) else {
        bail!(
            "--{flag} {text:?}: expected {N} numbers, got {}",
            values.len()
        );
    };
    if values.iter().any(|v| !v.is_finite()) {
        bail!("--{flag} {text:?}: every number must be finite");
    }
    Ok(values)
}

fn limits(flag: &str, text: &str) -> anyhow::Result<DerivativeLimits> {
    let [velocity, acceleration, jerk] = numbers::<3>(flag, text)?;
    Ok(DerivativeLimits {
        velocity,
        acceleration,
        jerk,
    })
}

/// Options from the arguments; Err says which flag is wrong.
fn options(args: &FrankaArgs) -> anyhow::Result<BridgeOptions> {
    let [x, y, z, qx, qy, qz, qw] = numbers::<7>("ee-from-camera", &args.ee_from_camera)?;
    let ee_from_camera: Isometry3<f64> =
        crate::geometry::isometry_from_xyz_quat_xyzw([x, y, z], [qx, qy, qz, qw])
            .context("--ee-from-camera: the quaternion is zero")?;
    let [x0, y0, z0, x1, y1, z1] = numbers::<6>("workspace", &args.workspace)?;
    if !(x0 < x1 && y0 < y1 && z0 < z1) {
        bail!("--workspace: each minimum must be below its maximum");
    }
    let mode = match args.mode {
        Mode::Direction => ActionMode::Direction {
            step_m: args.step_m,
        },
        Mode::Pose => ActionMode::Pose,
    };
    if !(args.step_m > 0.0 && args.step_m <= args.max_step_m) {
        bail!(
            "--step-m {} must be positive and at most --max-step-m {}",
            args.step_m,
            args.max_step_m
        );
    }
    let mut interpolator = InterpolatorOptions::default();
    interpolator.limits.translation = limits("translation-limits", &args.translation_limits)?;
    interpolator.limits.rotation = limits("rotation-limits", &args.rotation_limits)?;
    interpolator
        .check()
        .context("the interpolator limits must stay inside the FR3's")?;
    let mut options = BridgeOptions::new(TargetOptions {
        mode,
        ee_from_camera,
        workspace: WorkspaceBox {
            min: [x0, y0, z0],
            max: [x1, y1, z1],
        },
        max_step_m: args.max_step_m,
        max_step_rad: args.max_step_deg.to_radians(),
    });
    options.interpolator = interpolator;
    options.engine_timeout_secs = args.engine_timeout_secs;
    options.idle_exit_secs = args.idle_exit_secs;
    options.max_secs = args.max_secs;
    Ok(options)
}

pub fn run(args: &FrankaArgs, quiet: bool) -> anyhow::Result<u8> {
    let options = match options(args) {
        Ok(o) => o,
        Err(e) => {
            eprintln!("error: {e:#}");
            return Ok(exit::INVALID);
        }
    };
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        if let Err(e) = ctrlc::set_handler(move || stop.store(true, Ordering::SeqCst)) {
            eprintln!("warning: cannot install the Ctrl-C handler: {e}");
        }
    }
    if args.guiding {
        return guide(args, &options, &stop, quiet);
    }
    // The loop takes everything each millisecond; 64 is far more than a policy sends in one.
    let (to_loop, from_reader) = crossbeam_channel::bounded(64);
    let reader = crate::franka::engine::spawn_reader(&args.actions, to_loop, stop.clone())
        .with_context(|| format!("subscribing to the action service {}", args.actions))?;
    let poses = pose_output(args, &options, &stop)?;
    let realtime = realtime_config(args);
    if !quiet {
        eprintln!(
            "franka: connecting to {}, actions from {}",
            args.robot, args.actions
        );
    }
    let (output, publisher) = match poses {
        Some((output, publisher)) => (Some(output), Some(publisher)),
        None => (None, None),
    };
    let result =
        bridge::run_publishing(&args.robot, realtime, &from_reader, &options, &stop, output);
    stop.store(true, Ordering::SeqCst);
    let reader = reader.join().unwrap_or_default();
    let (publisher, gripper) = match publisher.map(PoseThreads::join) {
        Some((p, g)) => (Some(p), g),
        None => (None, None),
    };
    let (report, poses_dropped) = result?;
    if let Some(path) = &args.report {
        let json = serde_json::json!({
            "bridge": report,
            "reader": reader,
            "poses": publisher,
            "gripper": gripper,
            "poses_dropped": poses_dropped,
            "options": options,
        });
        crate::output::write_atomic(path, serde_json::to_string_pretty(&json)?.as_bytes())
            .with_context(|| format!("writing the report to {}", path.display()))?;
    }
    print_summary(&report, quiet);
    warn_gripper(gripper.as_ref());
    if let Some(e) = &reader.error {
        eprintln!("warning: the action reader failed: {e}");
    }
    Ok(match report.end {
        // Only Ctrl-C requests a stop from the command line.
        BridgeEnd::Stopped {
            reason: StopReason::Requested,
            ..
        } => exit::INTERRUPTED,
        BridgeEnd::Stopped { .. } => exit::OK,
        BridgeEnd::Failed { .. } => exit::ERROR,
    })
}

fn realtime_config(args: &FrankaArgs) -> franka::RealtimeConfig {
    match args.realtime {
        Realtime::Enforce => franka::RealtimeConfig::Enforce,
        Realtime::Ignore => franka::RealtimeConfig::Ignore,
    }
}

/// `--guiding`: the arm moved by hand, its camera pose published, nothing commanded.
fn guide(
    args: &FrankaArgs,
    options: &BridgeOptions,
    stop: &Arc<AtomicBool>,
    quiet: bool,
) -> anyhow::Result<u8> {
    let Some((output, publisher)) = pose_output(args, options, stop)? else {
        bail!("--guiding publishes poses: --pose-rate-hz must be above 0");
    };
    if !quiet {
        eprintln!(
            "franka: guiding at {}, camera poses on {} at {} Hz; Ctrl-C ends",
            args.robot, args.poses, args.pose_rate_hz
        );
    }
    let result = crate::franka::guide::guide(
        &args.robot,
        realtime_config(args),
        &output.to_publisher,
        output.every_cycles,
        stop,
        args.max_secs,
    );
    // Set by Ctrl-C (not by --max-secs, which the read loop checks itself).
    let interrupted = stop.swap(true, Ordering::SeqCst);
    drop(output);
    let (publisher, gripper) = publisher.join();
    warn_gripper(gripper.as_ref());
    let report = result?;
    if let Some(path) = &args.report {
        let json = serde_json::json!({ "guide": report, "poses": publisher, "gripper": gripper });
        crate::output::write_atomic(path, serde_json::to_string_pretty(&json)?.as_bytes())
            .with_context(|| format!("writing the report to {}", path.display()))?;
    }
    if !quiet {
        eprintln!(
            "franka: {} states ({:.1} s robot time), {} poses published, {} dropped",
            report.states, report.robot_secs, publisher.published, report.dropped
        );
    }
    Ok(if interrupted {
        exit::INTERRUPTED
    } else {
        exit::OK
    })
}

/// The pose publisher's channel and thread, when poses are published at all.
type PosePublisher = (bridge::PoseOutput, PoseThreads);

/// The threads beside the loop that publish poses: their reports go into the bridge's.
struct PoseThreads {
    publisher: std::thread::JoinHandle<crate::franka::poses::PublisherReport>,
    gripper: Option<std::thread::JoinHandle<crate::franka::gripper::GripperReport>>,
}

impl PoseThreads {
    /// Waits for both (after `stop` is set) and gives their reports.
    fn join(
        self,
    ) -> (
        crate::franka::poses::PublisherReport,
        Option<crate::franka::gripper::GripperReport>,
    ) {
        (
            self.publisher.join().unwrap_or_default(),
            self.gripper.map(|g| g.join().unwrap_or_default()),
        )
    }
}

/// Always said: poses after a gripper failure went out (and were recorded) without one.
fn warn_gripper(report: Option<&crate::franka::gripper::GripperReport>) {
    if let Some(e) = report.and_then(|r| r.error.as_ref()) {
        eprintln!(
            "warning: the gripper stopped answering after {} readings ({e}); the poses after it carry no gripper",
            report.map_or(0, |r| r.readings)
        );
    }
}

/// The robot's host without a port: the gripper listens on its own port there.
fn robot_host(robot: &str) -> &str {
    match robot.rsplit_once(':') {
        Some((host, port)) if port.parse::<u16>().is_ok() => host,
        _ => robot,
    }
}

fn pose_output(
    args: &FrankaArgs,
    options: &BridgeOptions,
    stop: &Arc<AtomicBool>,
) -> anyhow::Result<Option<PosePublisher>> {
    if args.pose_rate_hz == 0.0 {
        return Ok(None);
    }
    if !(args.pose_rate_hz > 0.0 && args.pose_rate_hz <= 1000.0) {
        bail!(
            "--pose-rate-hz {}: expected a rate in (0, 1000] Hz, or 0 for none",
            args.pose_rate_hz
        );
    }
    let (latest, gripper) = match args.gripper {
        Gripper::None => (None, None),
        Gripper::Franka => {
            let latest = Arc::new(crate::franka::gripper::LatestGripper::default());
            let thread = crate::franka::gripper::spawn_reader(
                robot_host(&args.robot),
                Default::default(),
                latest.clone(),
                stop.clone(),
            )?;
            (Some(latest), Some(thread))
        }
    };
    // A few poses of slack: the publisher takes each at once, the loop never waits.
    let (to_publisher, from_loop) = crossbeam_channel::bounded(16);
    let extras = crate::franka::poses::PoseExtras {
        ee_from_camera: options.target.ee_from_camera,
        gripper: latest,
    };
    let publisher =
        crate::franka::poses::spawn_publisher(&args.poses, from_loop, extras, stop.clone())
            .with_context(|| format!("opening the pose service {}", args.poses))?;
    let output = bridge::PoseOutput {
        to_publisher,
        every_cycles: (1000.0 / args.pose_rate_hz).round() as u64,
    };
    Ok(Some((output, PoseThreads { publisher, gripper })))
}

fn print_summary(report: &BridgeReport, quiet: bool) {
    let limits = &report.limits;
    if !quiet {
        eprintln!(
            "franka: {} cycles ({:.1} s robot time), {} actions, {} targets, refused {:?}, holds {:?}, {} late cycles",
            report.cycles,
            report.robot_secs,
            report.actions,
            report.targets.len(),
            report.refused,
            report.holds,
            report.late_cycles
        );
        eprintln!(
            "franka: period p50 {:.0} us, jitter p99 {:.0} us, max {:.0} us; our work p99 {:.1} us",
            report.timing.period_p50_us,
            report.timing.jitter_p99_us,
            report.timing.jitter_max_us,
            report.timing.compute_p99_us
        );
    }
    // Always said: a command the real robot would have rejected.
    if limits.violating_commands > 0 {
        eprintln!(
            "franka: {} commands broke the FR3 limits; first: {}",
            limits.violating_commands,
            limits
                .first_violation
                .map(|v| v.to_string())
                .unwrap_or_default()
        );
    } else if !quiet {
        eprintln!(
            "franka: 0 of {} commands broke the FR3 limits",
            limits.commands
        );
    }
    match &report.end {
        BridgeEnd::Stopped { reason, settled } => {
            if !quiet {
                eprintln!(
                    "franka: stopped ({reason:?}){}",
                    if *settled {
                        ", settled"
                    } else {
                        ", not settled in time"
                    }
                );
            }
        }
        BridgeEnd::Failed { error } => eprintln!("error: franka: {error}"),
    }
}
