//! `dmdflow sim camera`: the recorder's scene as a live camera process, publishing rendered
//! frames of the expert's episode over iceoryx2 shared memory at a set rate.

use std::time::{Duration, Instant};

use super::{ExpertOptions, Scene, push_demo, render};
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

pub fn publish(options: &CameraOptions) -> anyhow::Result<()> {
    anyhow::ensure!(
        options.rate_hz > 0.0 && options.rate_hz.is_finite(),
        "--rate-hz must be > 0"
    );
    anyhow::ensure!(
        (16..=4096).contains(&options.width) && (16..=4096).contains(&options.height),
        "image sides must be 16 to 4096"
    );
    let scene = Scene::new_push(options.seed);
    let demo = push_demo(&scene, &ExpertOptions::default(), options.seed)?;
    anyhow::ensure!(
        !demo.frames.is_empty(),
        "the expert's episode has no frames"
    );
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
