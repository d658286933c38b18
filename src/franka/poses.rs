//! The arm's camera poses for the engine: a tap on the link hands every n-th robot state to a
//! named publisher thread, which sends the hand camera's pose (`O_T_EE * ee_from_camera`)
//! over shared memory, stamped on the wall clock when the state reached the bridge, with the
//! robot's own time, the extrinsics and the gripper's latest reading (`franka::gripper`)
//! beside it. The 1 kHz loop only ever does a `try_send`.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use crossbeam_channel::{Receiver, RecvTimeoutError, Sender, TrySendError};
use nalgebra::Isometry3;

use super::gripper::LatestGripper;
use super::link::{ArmLink, ArmState, LinkError};
use crate::clock::wall_clock_nanos;
use crate::transport::shm::{
    POSE_PAYLOAD_BYTES, PosePayload, ShmEncoding, ShmError, ShmHeader, ShmPublisher,
    encode_pose_payload, pose_to_wire,
};

/// One robot state as the publisher gets it.
#[derive(Debug, Clone, Copy)]
pub struct ArmPose {
    /// The wall clock when the state reached the bridge (ns since the epoch).
    pub wall_nanos: u64,
    /// The robot's time of the state, since the bridge's first state (ns).
    pub robot_nanos: u64,
    /// The measured end-effector pose `O_T_EE`.
    pub base_from_ee: Isometry3<f64>,
}

/// A link that hands every `every_cycles`-th state to the publisher, and is otherwise the
/// link it wraps.
pub struct PoseTap<'a> {
    link: &'a mut dyn ArmLink,
    to_publisher: Sender<ArmPose>,
    every_cycles: u64,
    cycle: u64,
    robot_nanos: u64,
    /// States the publisher had no room for.
    pub dropped: u64,
}

impl<'a> PoseTap<'a> {
    pub fn new(
        link: &'a mut dyn ArmLink,
        to_publisher: Sender<ArmPose>,
        every_cycles: u64,
    ) -> Self {
        PoseTap {
            link,
            to_publisher,
            every_cycles: every_cycles.max(1),
            cycle: 0,
            robot_nanos: 0,
            dropped: 0,
        }
    }
}

impl ArmLink for PoseTap<'_> {
    fn read(&mut self) -> Result<ArmState, LinkError> {
        let state = self.link.read()?;
        let wall_nanos = wall_clock_nanos();
        self.robot_nanos += (state.period_secs * 1e9).round() as u64;
        if self.cycle.is_multiple_of(self.every_cycles) {
            let pose = ArmPose {
                wall_nanos,
                robot_nanos: self.robot_nanos,
                base_from_ee: state.base_from_ee,
            };
            // Never wait in the loop: a publisher that falls behind loses poses, counted.
            if let Err(TrySendError::Full(_)) = self.to_publisher.try_send(pose) {
                self.dropped += 1;
            }
        }
        self.cycle += 1;
        Ok(state)
    }

    fn send(&mut self, base_from_ee: &Isometry3<f64>, finished: bool) -> Result<(), LinkError> {
        self.link.send(base_from_ee, finished)
    }
}

/// What the publisher did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct PublisherReport {
    pub published: u64,
    /// A failure of the publisher itself, which ends it (the engine's poses then go stale).
    pub error: Option<String>,
}

/// What goes out with every pose besides the arm's state.
pub struct PoseExtras {
    pub ee_from_camera: Isometry3<f64>,
    /// The gripper's latest reading, where one is read (`--gripper`).
    pub gripper: Option<Arc<LatestGripper>>,
}

/// Opens `service` now (so a bad name fails at once) and publishes the poses from the loop on
/// a thread until `stop` is set or the loop is gone.
pub fn spawn_publisher(
    service: &str,
    from_loop: Receiver<ArmPose>,
    extras: PoseExtras,
    stop: Arc<AtomicBool>,
) -> Result<JoinHandle<PublisherReport>, ShmError> {
    let publisher = ShmPublisher::open(service, POSE_PAYLOAD_BYTES)?;
    let thread = std::thread::Builder::new()
        .name("franka-poses".into())
        .spawn(move || publish(&publisher, &from_loop, &extras, &stop));
    thread.map_err(|e| ShmError::Port {
        service: service.to_owned(),
        action: "start the pose publisher thread",
        detail: e.to_string(),
    })
}

/// The header of one pose sample: the camera's pose in the base frame.
pub fn pose_header(pose: &ArmPose, ee_from_camera: &Isometry3<f64>, sequence: u64) -> ShmHeader {
    let base_from_camera = pose.base_from_ee * ee_from_camera;
    ShmHeader {
        stamp_nanos: pose.wall_nanos,
        sent_nanos: 0,
        sequence,
        width: 0,
        height: 0,
        encoding: ShmEncoding::Pose,
        payload_len: POSE_PAYLOAD_BYTES as u64,
        world_from_camera: Some(pose_to_wire(&base_from_camera)),
    }
}

fn publish(
    publisher: &ShmPublisher,
    from_loop: &Receiver<ArmPose>,
    extras: &PoseExtras,
    stop: &AtomicBool,
) -> PublisherReport {
    let mut report = PublisherReport::default();
    while !stop.load(Ordering::SeqCst) {
        let pose = match from_loop.recv_timeout(Duration::from_millis(50)) {
            Ok(pose) => pose,
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => break,
        };
        let header = pose_header(&pose, &extras.ee_from_camera, report.published);
        let payload = PosePayload {
            robot_nanos: pose.robot_nanos,
            gripper: extras.gripper.as_ref().and_then(|g| g.get()),
            ee_from_camera: extras.ee_from_camera,
        };
        if let Err(e) = publisher.publish(&header, &encode_pose_payload(&payload)) {
            report.error = Some(e.to_string());
            break;
        }
        report.published += 1;
    }
    report
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    struct Still(Isometry3<f64>);

    impl ArmLink for Still {
        fn read(&mut self) -> Result<ArmState, LinkError> {
            Ok(ArmState {
                base_from_ee: self.0,
                commanded: Some(self.0),
                period_secs: 0.001,
            })
        }
        fn send(&mut self, _: &Isometry3<f64>, _: bool) -> Result<(), LinkError> {
            Ok(())
        }
    }

    #[test]
    fn every_nth_state_is_tapped_with_robot_time_and_the_loop_never_waits() {
        let mut arm = Still(Isometry3::identity());
        let (tx, rx) = crossbeam_channel::bounded(3);
        let mut tap = PoseTap::new(&mut arm, tx, 10);
        for _ in 0..100 {
            tap.read().unwrap();
        }
        // States 0, 10, 20 fit; 30 .. 90 found the channel full.
        assert_eq!(tap.dropped, 7);
        let robot: Vec<u64> = rx.try_iter().map(|p| p.robot_nanos).collect();
        assert_eq!(robot, vec![1_000_000, 11_000_000, 21_000_000]);
    }

    #[test]
    fn the_header_carries_the_camera_pose_through_the_extrinsics() {
        let base_from_ee = Isometry3::from_parts(
            Translation3::new(0.5, 0.0, 0.4),
            UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
        );
        let ee_from_camera = Isometry3::translation(0.0, 0.05, 0.1);
        let pose = ArmPose {
            wall_nanos: 7,
            robot_nanos: 3,
            base_from_ee,
        };
        let header = pose_header(&pose, &ee_from_camera, 4);
        let wire = header.world_from_camera.unwrap();
        // Flipped about x: the camera's offset along y and z is mirrored in the base frame.
        assert!((wire[0] - 0.5).abs() < 1e-12);
        assert!((wire[1] + 0.05).abs() < 1e-12);
        assert!((wire[2] - 0.3).abs() < 1e-12);
        assert_eq!(
            (header.stamp_nanos, header.sequence, header.encoding),
            (7, 4, ShmEncoding::Pose)
        );
    }
}
