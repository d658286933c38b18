//! The policy model: preprocessing a camera image into its input (centre-square crop, resize
//! to 224x224, ImageNet normalisation, NCHW float32, as `schemas/models.md` declares), and
//! running a batch through ONNX Runtime.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use image::imageops::FilterType;
use image::{ImageBuffer, Rgb};
use ort::session::Session;
use ort::value::TensorRef;

use super::contract;
use super::runtime::{self, Device};

/// The policy's input side, in pixels.
pub const INPUT_SIZE: u32 = 224;
/// ImageNet statistics the ResNet-18 backbone was trained with.
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];

/// The policy's errors are the models' errors.
pub type PolicyError = super::ModelError;

/// One prediction.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyOutput {
    pub translation: [f32; 3],
    pub rotation: Option<[f32; 3]>,
    pub gripper: Option<f32>,
}

/// Appends the normalised NCHW input for one RGB8 image to `out`.
pub fn preprocess(
    rgb: &[u8],
    width: u32,
    height: u32,
    out: &mut Vec<f32>,
) -> Result<(), PolicyError> {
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
    let (x0, y0) = ((width - side) / 2, (height - side) / 2);
    // Invariant: the length was checked above.
    let image = ImageBuffer::<Rgb<u8>, Vec<u8>>::from_raw(width, height, rgb.to_vec())
        .expect("checked size");
    let square = image::imageops::crop_imm(&image, x0, y0, side, side).to_image();
    let resized = if side == INPUT_SIZE {
        square
    } else {
        image::imageops::resize(&square, INPUT_SIZE, INPUT_SIZE, FilterType::Triangle)
    };
    let plane = (INPUT_SIZE * INPUT_SIZE) as usize;
    let start = out.len();
    out.resize(start + 3 * plane, 0.0);
    for (i, p) in resized.pixels().enumerate() {
        for c in 0..3 {
            out[start + c * plane + i] = (f32::from(p[c]) / 255.0 - MEAN[c]) / STD[c];
        }
    }
    Ok(())
}

/// A policy session that has passed its contract check.
pub struct Policy {
    path: PathBuf,
    session: Session,
    has_rotation: bool,
    has_gripper: bool,
}

impl Policy {
    pub fn open(path: &Path, device: Device, threads: usize) -> Result<Policy, PolicyError> {
        let session = runtime::open_session(path, device, threads)?;
        contract::check(&session, &contract::POLICY, path)?;
        let has = |name: &str| session.outputs().iter().any(|o| o.name() == name);
        Ok(Policy {
            path: path.to_path_buf(),
            has_rotation: has("rotation"),
            has_gripper: has("gripper"),
            session,
        })
    }

    /// Runs a batch of preprocessed inputs (`batch` images, concatenated); returns the
    /// predictions and the time spent inside ONNX Runtime.
    pub fn run(
        &mut self,
        input: &[f32],
        batch: usize,
    ) -> Result<(Vec<PolicyOutput>, Duration), PolicyError> {
        let side = INPUT_SIZE as usize;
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
