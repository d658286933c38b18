//! The decode node's resize, 320x240 -> 256x256 RGB8 over the fixture's frames: the
//! `fast_image_resize` bilinear it uses now against the image crate's `Triangle` filter it
//! used before (kept here as the baseline), in one run, as a ratio.
//!
//! Run: `cargo bench --bench resize`.

use std::path::Path;
use std::time::Instant;

use dmdflow::codecs::Message;
use dmdflow::frame::pixels::resize_rgb8;
use dmdflow::mcapio::{LogReader, ReadOptions};
use image::imageops::{self, FilterType};

const PASSES: usize = 20;
const TO: (u32, u32) = (256, 256);

fn frames() -> Vec<image::RgbImage> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/push_demo.mcap");
    let options = ReadOptions {
        topics: vec!["/camera/image".into()],
        ..ReadOptions::default()
    };
    LogReader::open(&path, &options)
        .expect("fixture")
        .filter_map(|m| match m.expect("read").message {
            Ok(Message::CompressedImage(c)) => {
                Some(image::load_from_memory(&c.data).expect("jpeg").into_rgb8())
            }
            _ => None,
        })
        .collect()
}

/// Frames per second of `resize` over every frame, `PASSES` times.
fn rate(frames: &[image::RgbImage], resize: impl Fn(&image::RgbImage) -> Vec<u8>) -> f64 {
    let started = Instant::now();
    for _ in 0..PASSES {
        for f in frames {
            std::hint::black_box(resize(f));
        }
    }
    (PASSES * frames.len()) as f64 / started.elapsed().as_secs_f64()
}

fn main() {
    let frames = frames();
    let (w, h) = frames[0].dimensions();
    let old =
        |f: &image::RgbImage| imageops::resize(f, TO.0, TO.1, FilterType::Triangle).into_raw();
    let new = |f: &image::RgbImage| resize_rgb8(f.as_raw(), w, h, TO.0, TO.1).expect("resize");
    // Warm both (page cache, allocator, the resizer's buffers).
    let _ = (rate(&frames[..10], old), rate(&frames[..10], new));
    let before = rate(&frames, old);
    let now = rate(&frames, new);
    println!(
        "resize {w}x{h} -> {}x{} RGB8, {} fixture frames x {PASSES}, one thread, one run:",
        TO.0,
        TO.1,
        frames.len()
    );
    println!(
        "  image crate Triangle (before): {before:8.0} frames/s  ({:.3} ms a frame)",
        1e3 / before
    );
    println!(
        "  fast_image_resize bilinear:    {now:8.0} frames/s  ({:.3} ms a frame)   now/before = {:.1}x",
        1e3 / now,
        now / before
    );
}
