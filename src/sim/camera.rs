//! `dmdflow sim camera`: the recorder's scene as a live camera process, publishing rendered
//! frames of the expert's episode over iceoryx2 shared memory at a set rate.

use std::time::{Duration, Instant};

use super::{ExpertOptions, LiveSimError, Scene, push_demo, render};
use crate::clock::wall_clock_nanos;
use crate::transport::shm::{ShmEncoding, ShmHeader, ShmPublisher, pose_to_wire};

#[derive(Debug, Clone)]
pub struct CameraOptions {
    pub service: String,
    pub seed: u64,
    pub width: u32,
    pub height: u32,
    pub rate_hz: f64,
    /// 0 publishes until killed.
    pub frames: u64,
}

pub fn publish(options: &CameraOptions) -> Result<(), LiveSimError> {
    check_rate_and_size(options.rate_hz, options.width, options.height)?;
    let scene = Scene::new_push(options.seed);
    let demo = push_demo(&scene, &ExpertOptions::default(), options.seed)?;
    if demo.frames.is_empty() {
        return Err(LiveSimError::EmptyEpisode);
    }
    let k = super::record::intrinsics(options.width, options.height);
    let len = options.width as usize * options.height as usize * 3;
    let publisher = ShmPublisher::open(&options.service, len)?;
    let period = Duration::from_secs_f64(1.0 / options.rate_hz);
    let started = Instant::now();
    let mut world = scene.clone();
    let mut sequence = 0u64;
    while options.frames == 0 || sequence < options.frames {
        let frame = &demo.frames[sequence as usize % demo.frames.len()];
        world.puck.center_xy = frame.puck_xy;
        let rgb = render(&world, &frame.world_from_camera, &k);
        if let Some(wait) =
            (started + period.mul_f64(sequence as f64)).checked_duration_since(Instant::now())
        {
            std::thread::sleep(wait);
        }
        let now = wall_clock_nanos();
        let header = ShmHeader {
            stamp_nanos: now,
            sent_nanos: now,
            sequence,
            width: options.width,
            height: options.height,
            encoding: ShmEncoding::Rgb8,
            payload_len: len as u64,
            world_from_camera: Some(pose_to_wire(&frame.world_from_camera)),
        };
        publisher.publish(&header, &rgb)?;
        sequence += 1;
    }
    Ok(())
}

/// The rate and image size a live simulation accepts: a positive rate, sides of 16 to 4096.
pub(crate) fn check_rate_and_size(
    rate_hz: f64,
    width: u32,
    height: u32,
) -> Result<(), LiveSimError> {
    if !(rate_hz > 0.0 && rate_hz.is_finite()) {
        return Err(LiveSimError::Option {
            option: "--rate-hz",
            expected: "> 0",
            found: rate_hz.to_string(),
        });
    }
    if !((16..=4096).contains(&width) && (16..=4096).contains(&height)) {
        return Err(LiveSimError::Option {
            option: "image sides",
            expected: "16 to 4096",
            found: format!("{width}x{height}"),
        });
    }
    Ok(())
}
