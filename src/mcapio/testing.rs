//! For unit tests: the fixture log's camera frames, decoded, and the resize `decode` used
//! before `fast_image_resize` (the image crate's `Triangle`), the convention the new one keeps.

use crate::codecs::Message;
use crate::mcapio::{LogReader, ReadOptions};
use image::imageops::{self, FilterType};

/// Every camera frame of the fixture log, decoded.
pub(crate) fn fixture_frames() -> Vec<image::RgbImage> {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/push_demo.mcap");
    let options = ReadOptions {
        topics: vec!["/camera/image".into()],
        ..ReadOptions::default()
    };
    LogReader::open(&path, &options)
        .unwrap()
        .filter_map(|m| match m.unwrap().message {
            Ok(Message::CompressedImage(c)) => {
                Some(image::load_from_memory(&c.data).unwrap().into_rgb8())
            }
            _ => None,
        })
        .collect()
}

/// The resize `decode` used before `fast_image_resize`: the image crate's
/// `Triangle` filter, the convention the new one keeps.
pub(crate) fn triangle(image: &image::RgbImage, w: u32, h: u32) -> Vec<u8> {
    imageops::resize(image, w, h, FilterType::Triangle).into_raw()
}
