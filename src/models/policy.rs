//! The policy model: preprocessing a camera image into its input (centre-square crop, resize
//! to 224x224, ImageNet normalisation, NCHW float32, as `schemas/models.md` declares), and
//! running a batch through ONNX Runtime.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use ort::session::Session;
use ort::value::TensorRef;
use serde::{Deserialize, Serialize};

use super::contract;
use super::runtime::{self, Device};
use crate::frame::pixels;

/// The input side of a model that does not declare its own preprocessing.
pub const INPUT_SIZE: u32 = 224;
/// ImageNet statistics the ResNet-18 backbone was trained with.
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];
/// The ONNX metadata key that carries a model's [`Preprocess`] as JSON.
pub const PREPROCESS_KEY: &str = "dmdflow.preprocess";
/// The only crop there is: the largest centred square.
pub const CROP_CENTRE_SQUARE: &str = "centre-square";
/// The only resize filter there is.
pub const RESIZE_BILINEAR: &str = "bilinear";

/// The policy's errors are the models' errors.
pub type PolicyError = super::ModelError;

/// How a camera image becomes the policy's input; the trainer writes it into the model
/// (metadata `dmdflow.preprocess`) so that training and inference agree by construction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Preprocess {
    /// Always [`CROP_CENTRE_SQUARE`].
    pub crop: String,
    /// Always [`RESIZE_BILINEAR`] (`frame::pixels::resize_rgb8`: the `image` crate's triangle
    /// filter's conventions, within one grey level of it).
    pub resize: String,
    /// The square's side after resizing, in pixels.
    pub side: u32,
    /// `(rgb / 255 - mean) / std`, per channel.
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

impl Default for Preprocess {
    /// What a model without metadata gets: ImageNet statistics at 224x224.
    fn default() -> Self {
        Preprocess::imagenet(INPUT_SIZE)
    }
}

impl Preprocess {
    /// Centre-square crop, bilinear resize to `side`, ImageNet normalisation.
    pub fn imagenet(side: u32) -> Preprocess {
        Preprocess {
            crop: CROP_CENTRE_SQUARE.to_owned(),
            resize: RESIZE_BILINEAR.to_owned(),
            side,
            mean: MEAN,
            std: STD,
        }
    }

    /// The largest centred square of an RGB8 image, resized to `side` x `side` (RGB8 bytes).
    pub fn square_pixels(
        &self,
        rgb: &[u8],
        width: u32,
        height: u32,
    ) -> Result<Vec<u8>, PolicyError> {
        let expected = width as usize * height as usize * 3;
        if rgb.len() != expected {
            return Err(PolicyError::ImageSize {
                width,
                height,
                found: rgb.len(),
                expected,
            });
        }
        let side = width.min(height);
        let (x0, y0) = pixels::centred_origin(width, height, side, side);
        let square = pixels::crop_rgb8(rgb, width, x0, y0, side, side);
        if side == self.side {
            return Ok(square);
        }
        pixels::resize_rgb8(&square, side, side, self.side, self.side).map_err(|e| {
            PolicyError::Resize {
                width,
                height,
                side: self.side,
                detail: e.to_string(),
            }
        })
    }

    /// Appends the normalised NCHW planes of `side` x `side` RGB8 pixels to `out`.
    pub fn normalise_into(&self, square: &[u8], out: &mut Vec<f32>) {
        let plane = square.len() / 3;
        let start = out.len();
        out.resize(start + 3 * plane, 0.0);
        for (i, p) in square.chunks_exact(3).enumerate() {
            for c in 0..3 {
                out[start + c * plane + i] = (f32::from(p[c]) / 255.0 - self.mean[c]) / self.std[c];
            }
        }
    }

    /// Appends the normalised NCHW input for one RGB8 image of any size to `out`.
    pub fn apply(
        &self,
        rgb: &[u8],
        width: u32,
        height: u32,
        out: &mut Vec<f32>,
    ) -> Result<(), PolicyError> {
        let square = self.square_pixels(rgb, width, height)?;
        self.normalise_into(&square, out);
        Ok(())
    }
}

/// One prediction.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyOutput {
    pub translation: [f32; 3],
    pub rotation: Option<[f32; 3]>,
    pub gripper: Option<f32>,
}

/// Appends the normalised NCHW input for one RGB8 image to `out`, as a model without
/// preprocessing metadata expects it (224x224, ImageNet statistics).
pub fn preprocess(
    rgb: &[u8],
    width: u32,
    height: u32,
    out: &mut Vec<f32>,
) -> Result<(), PolicyError> {
    Preprocess::default().apply(rgb, width, height, out)
}

/// A policy session that has passed its contract check.
pub struct Policy {
    path: PathBuf,
    session: Session,
    preprocess: Preprocess,
    has_rotation: bool,
    has_gripper: bool,
}

impl Policy {
    pub fn open(
        path: &Path,
        device: Device,
        threads: usize,
        idle: runtime::IdleThreads,
    ) -> Result<Policy, PolicyError> {
        let session = runtime::open_session(path, device, threads, idle)?;
        contract::check(&session, &contract::POLICY, path)?;
        let preprocess = read_preprocess(&session, path)?;
        let has = |name: &str| session.outputs().iter().any(|o| o.name() == name);
        Ok(Policy {
            path: path.to_path_buf(),
            preprocess,
            has_rotation: has("rotation"),
            has_gripper: has("gripper"),
            session,
        })
    }

    /// How this model wants its images prepared.
    pub fn preprocessing(&self) -> &Preprocess {
        &self.preprocess
    }

    /// Runs the network once on a grey image and discards the result: ONNX Runtime's first
    /// run of a session allocates and plans (several periods of a 10 Hz loop on a busy CPU),
    /// which a live loop pays before its first frame rather than as a missed deadline.
    pub fn warm_up(&mut self) -> Result<Duration, PolicyError> {
        let side = self.preprocess.side as usize;
        let grey = vec![0.0f32; 3 * side * side];
        self.run(&grey, 1).map(|(_, network)| network)
    }

    /// Runs a batch of preprocessed inputs (`batch` images, concatenated); returns the
    /// predictions and the time spent inside ONNX Runtime.
    pub fn run(
        &mut self,
        input: &[f32],
        batch: usize,
    ) -> Result<(Vec<PolicyOutput>, Duration), PolicyError> {
        let side = self.preprocess.side as usize;
        let fail = |e: ort::Error| PolicyError::Run {
            path: self.path.clone(),
            detail: e.to_string(),
        };
        let tensor = TensorRef::from_array_view(([batch, 3, side, side], input)).map_err(fail)?;
        let started = Instant::now();
        let outputs = self
            .session
            .run(ort::inputs!["image" => tensor])
            .map_err(|e| PolicyError::Run {
                path: self.path.clone(),
                detail: e.to_string(),
            })?;
        let network = started.elapsed();
        let read = |name: &'static str, width: usize| -> Result<Vec<f32>, PolicyError> {
            let (_, values) =
                outputs[name]
                    .try_extract_tensor::<f32>()
                    .map_err(|e| PolicyError::Run {
                        path: self.path.clone(),
                        detail: e.to_string(),
                    })?;
            if values.len() != batch * width {
                return Err(PolicyError::OutputSize {
                    path: self.path.clone(),
                    name,
                    found: values.len(),
                    batch,
                    expected: batch * width,
                });
            }
            Ok(values.to_vec())
        };
        let translation = read("translation", 3)?;
        let rotation = if self.has_rotation {
            Some(read("rotation", 3)?)
        } else {
            None
        };
        let gripper = if self.has_gripper {
            Some(read("gripper", 1)?)
        } else {
            None
        };
        let predictions = (0..batch)
            .map(|i| PolicyOutput {
                translation: [
                    translation[3 * i],
                    translation[3 * i + 1],
                    translation[3 * i + 2],
                ],
                rotation: rotation
                    .as_ref()
                    .map(|r| [r[3 * i], r[3 * i + 1], r[3 * i + 2]]),
                gripper: gripper.as_ref().map(|g| g[i]),
            })
            .collect();
        Ok((predictions, network))
    }
}

/// The model's preprocessing: its metadata record where it has one (checked against the
/// input's declared side), else ImageNet statistics at the input's side.
fn read_preprocess(session: &Session, path: &Path) -> Result<Preprocess, PolicyError> {
    // Invariant: the contract check passed, so `image` exists with a static square-able shape.
    let side = session
        .inputs()
        .iter()
        .find(|i| i.name() == "image")
        .and_then(|i| i.dtype().tensor_shape().map(|s| s.to_vec()))
        .unwrap_or_default();
    let (height, width) = match side.as_slice() {
        [_, _, h, w] => (*h, *w),
        _ => (i64::from(INPUT_SIZE), i64::from(INPUT_SIZE)),
    };
    if height != width {
        return Err(PolicyError::NotSquare {
            path: path.to_path_buf(),
            height,
            width,
        });
    }
    let metadata = session.metadata().map_err(|e| PolicyError::Metadata {
        path: path.to_path_buf(),
        detail: e.to_string(),
    })?;
    let Some(text) = metadata.custom(PREPROCESS_KEY) else {
        // Invariant: the contract's `Side` dimension is at least 16 and fits in u32.
        return Ok(Preprocess::imagenet(
            u32::try_from(width).unwrap_or(INPUT_SIZE),
        ));
    };
    let spec: Preprocess = serde_json::from_str(&text).map_err(|e| PolicyError::Metadata {
        path: path.to_path_buf(),
        detail: e.to_string(),
    })?;
    let mismatch = |what, declared: String, found: String| PolicyError::Disagrees {
        path: path.to_path_buf(),
        what,
        declared,
        found,
    };
    if i64::from(spec.side) != width {
        return Err(mismatch(
            "side",
            spec.side.to_string(),
            format!("the `image` input is {height}x{width}"),
        ));
    }
    if spec.crop != CROP_CENTRE_SQUARE {
        return Err(mismatch(
            "crop",
            spec.crop.clone(),
            format!("only `{CROP_CENTRE_SQUARE}` exists"),
        ));
    }
    if spec.resize != RESIZE_BILINEAR {
        return Err(mismatch(
            "resize",
            spec.resize.clone(),
            format!("only `{RESIZE_BILINEAR}` exists"),
        ));
    }
    if spec.std.iter().any(|s| !s.is_finite() || *s <= 0.0)
        || spec.mean.iter().any(|m| !m.is_finite())
    {
        return Err(mismatch(
            "mean/std",
            format!("{:?}/{:?}", spec.mean, spec.std),
            "std must be positive and both finite".to_owned(),
        ));
    }
    Ok(spec)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mcapio::testing::{fixture_frames, triangle};

    /// The preprocessing the trained policies before `fast_image_resize` saw: the image
    /// crate's crop and `Triangle` resize. The new one (training and inference alike) stays
    /// within one grey level of it, and a square of the input's own side is the crop itself.
    #[test]
    fn square_pixels_is_within_one_grey_level_of_the_image_crates_crop_and_triangle() {
        let frames = fixture_frames();
        for side in [224, 64, 240] {
            let pre = Preprocess::imagenet(side);
            for frame in frames.iter().step_by(7) {
                let (w, h) = frame.dimensions();
                let now = pre.square_pixels(frame.as_raw(), w, h).unwrap();
                let square = image::imageops::crop_imm(frame, (w - h) / 2, 0, h, h).to_image();
                let before = if side == h {
                    square.into_raw()
                } else {
                    triangle(&square, side, side)
                };
                assert_eq!(now.len(), (side * side * 3) as usize);
                let worst = now.iter().zip(&before).map(|(a, b)| a.abs_diff(*b)).max();
                assert!(worst <= Some(1), "side {side}: {worst:?} grey levels off");
                if side == h {
                    assert_eq!(now, before);
                }
            }
        }
    }

    #[test]
    fn an_image_of_the_wrong_length_is_refused_with_its_sizes() {
        let err = Preprocess::imagenet(64)
            .square_pixels(&[0; 10], 2, 2)
            .unwrap_err();
        assert!(matches!(
            err,
            PolicyError::ImageSize {
                found: 10,
                expected: 12,
                ..
            }
        ));
    }
}
