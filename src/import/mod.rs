//! `dmdflow import`: recordings in other layouts turned into MCAP logs the graphs read
//! (JPEG or PNG images as recorded, camera poses, calibration, gripper state), one log per
//! trajectory. `reference` reads the reference layout (`raw_labels.json` or a camera
//! trajectory), `tum` an image folder with a TUM trajectory; both write through [`LogBuilder`].

pub mod reference;
pub mod tum;

use std::fmt;
use std::path::{Path, PathBuf};

use nalgebra::Isometry3;

use crate::codecs::gripper::{GRIPPER_SCHEMA, GRIPPER_SCHEMA_NAME, GRIPPER_TOPIC, GripperStateMsg};
use crate::codecs::topics::{CALIBRATION_TOPIC, IMAGE_TOPIC, POSE_TOPIC};
use crate::codecs::{CalibrationMsg, CompressedImageMsg, Message, PoseMsg};
use crate::frame::IntegerCentred;
use crate::geometry::trajectory::TrajectoryError;
use crate::mcapio::{LogWriter, McapIoError};

/// What every importer needs beyond its files.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImportOptions {
    /// `(fx, fy, cx, cy)` in pixels of the images, pixel centres at integers (OpenCV).
    pub intrinsics: (f64, f64, f64, f64),
    /// Stamps frames `frame / rate_hz` seconds where the files give no time. `None`: the
    /// reference layout refuses a folder whose poses have no times (raw_labels.json alone,
    /// COLMAP) rather than guess its rate, because the task horizons are set in seconds.
    pub rate_hz: Option<f64>,
    /// Which demonstrations are good enough to write (reference layout).
    pub gates: DemoGates,
    /// The camera is a fisheye (Kannala-Brandt / OpenCV fisheye) with these four
    /// coefficients: the calibration says so (`kannala_brandt`, D), for `decode` to rectify.
    pub fisheye: Option<[f64; 4]>,
}

/// The reference's quality gates for a demonstration: it drops one with more than 10 lost
/// frames or fewer than 60 valid ones.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DemoGates {
    pub max_lost_frames: u64,
    pub min_valid_frames: u64,
}

impl Default for DemoGates {
    fn default() -> Self {
        DemoGates {
            max_lost_frames: 10,
            min_valid_frames: 60,
        }
    }
}

impl DemoGates {
    /// Why a demonstration with `valid` posed frames and `lost` frames without a pose fails
    /// the gates, if it does.
    pub fn verdict(&self, valid: u64, lost: u64) -> Option<String> {
        if lost > self.max_lost_frames {
            Some(format!(
                "{lost} lost frames, more than --max-lost {}",
                self.max_lost_frames
            ))
        } else if valid < self.min_valid_frames {
            Some(format!(
                "{valid} valid frames, fewer than --min-valid {}",
                self.min_valid_frames
            ))
        } else {
            None
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    #[error("{}: no {expected}", dir.display())]
    Missing { dir: PathBuf, expected: String },
    #[error("cannot read {}: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Trajectory(#[from] TrajectoryError),
    #[error(transparent)]
    Gripper(#[from] crate::codecs::gripper::GripperFileError),
    #[error("{}: not a readable image ({expected}): {detail}", path.display())]
    Image {
        path: PathBuf,
        expected: &'static str,
        detail: String,
    },
    #[error("{}: the file name is neither a time in seconds (1305031102.175304.png) nor a frame number (00012.jpg)", path.display())]
    ImageName { path: PathBuf },
    #[error("{}: no image has a pose: every frame was lost or lies outside the trajectory", dir.display())]
    NothingToWrite { dir: PathBuf },
    #[error("{}: demonstration rejected by the quality gates: {why} ({valid} valid, {lost} lost); nothing written (lower the gates with --max-lost / --min-valid to keep it)", dir.display())]
    Rejected {
        dir: PathBuf,
        valid: u64,
        lost: u64,
        why: String,
    },
    #[error("{}: key `{key}` names no image in the folder's images/ (the reference's trainer opens images/KEY for every key)", path.display())]
    LabelWithoutImage { path: PathBuf, key: String },
    #[error(
        "{} and {} disagree on {count} image(s), the first {image}: {detail}. The poses are taken from the first and the stamps from the second only where both hold the same poses: remove the one that is wrong",
        labels.display(),
        trajectory.display()
    )]
    PoseFilesDisagree {
        labels: PathBuf,
        trajectory: PathBuf,
        image: String,
        detail: String,
        count: usize,
    },
    #[error("--rate-hz must be above 0, found {0}")]
    Rate(f64),
    #[error(
        "{}: the poses ({poses_from}) carry no times, so frames are stamped at a frame rate, and none was given: pass --rate-hz (the reference's GoPro logs are 59.94; its stack, pour and hang horizons are set in seconds, so a wrong rate silently changes them)",
        dir.display()
    )]
    RateNeeded { dir: PathBuf, poses_from: String },
    #[error(transparent)]
    Mcap(#[from] Box<McapIoError>),
}

/// What an import wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ImportSummary {
    pub path: PathBuf,
    pub frames: u64,
    pub poses: u64,
    pub gripper_states: u64,
    /// Images not written, and why (a lost pose, outside the trajectory).
    pub dropped: u64,
    pub dropped_reason: &'static str,
    pub bytes: u64,
    /// The quality gates the demonstration passed, where the importer applies them.
    pub gates: Option<DemoGates>,
    /// Which file gave the poses (and the stamps), where the importer had a choice.
    pub poses_from: Option<String>,
}

impl fmt::Display for ImportSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "wrote {}: {} frames, {} poses, {} gripper states, {} bytes",
            self.path.display(),
            self.frames,
            self.poses,
            self.gripper_states,
            self.bytes
        )?;
        if self.dropped > 0 {
            write!(
                f,
                "; {} images dropped ({})",
                self.dropped, self.dropped_reason
            )?;
        }
        if let Some(from) = &self.poses_from {
            write!(f, "; poses from {from}")?;
        }
        if let Some(g) = self.gates {
            write!(
                f,
                "; passes the quality gates ({} valid >= {}, {} lost <= {})",
                self.frames, g.min_valid_frames, self.dropped, g.max_lost_frames
            )?;
        }
        Ok(())
    }
}

/// A command-line list of four numbers that is not what it should be.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{text}`: expected {expected}")]
pub struct BadNumbers {
    pub text: String,
    pub expected: &'static str,
}

/// Four comma-separated numbers; None where there are not four or one is not a number.
fn four_numbers(text: &str) -> Option<[f64; 4]> {
    let values: Vec<f64> = text
        .split(',')
        .map(|v| v.trim().parse::<f64>().ok())
        .collect::<Option<_>>()?;
    values.try_into().ok()
}

/// Parses `K1,K2,K3,K4`, the four Kannala-Brandt coefficients.
pub fn parse_fisheye(text: &str) -> Result<[f64; 4], BadNumbers> {
    four_numbers(text)
        .filter(|k| k.iter().all(|v| v.is_finite()))
        .ok_or_else(|| BadNumbers {
            text: text.to_owned(),
            expected: "four finite numbers K1,K2,K3,K4",
        })
}

/// Parses `FX,FY,CX,CY`.
pub fn parse_intrinsics(text: &str) -> Result<(f64, f64, f64, f64), BadNumbers> {
    match four_numbers(text) {
        Some([fx, fy, cx, cy]) if fx > 0.0 && fy > 0.0 && cx.is_finite() && cy.is_finite() => {
            Ok((fx, fy, cx, cy))
        }
        _ => Err(BadNumbers {
            text: text.to_owned(),
            expected: "four numbers FX,FY,CX,CY with FX and FY above 0",
        }),
    }
}

/// Stamp of frame `n` at a fixed rate.
fn stamp_at_rate(frame: u64, rate_hz: f64) -> u64 {
    (frame as f64 * 1e9 / rate_hz).round() as u64
}

/// The image format of a file, from its extension.
pub fn image_format(path: &Path) -> Option<&'static str> {
    let ext = path.extension()?.to_str()?.to_ascii_lowercase();
    match ext.as_str() {
        "jpg" | "jpeg" => Some("jpeg"),
        "png" => Some("png"),
        _ => None,
    }
}

/// Image files of a folder (jpg, jpeg, png), sorted by name.
fn image_files(dir: &Path) -> Result<Vec<PathBuf>, ImportError> {
    let entries = std::fs::read_dir(dir).map_err(|source| ImportError::Read {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && image_format(p).is_some())
        .collect();
    files.sort();
    Ok(files)
}

/// Writes an imported log: calibration first, then per stamp the image, its pose and its
/// gripper state, with the recorder's topics so the shipped graphs read it as they are.
struct LogBuilder {
    writer: LogWriter,
    intrinsics: (f64, f64, f64, f64),
    fisheye: Option<[f64; 4]>,
    calibrated: bool,
    frames: u64,
    poses: u64,
    gripper_states: u64,
}

impl LogBuilder {
    fn create(path: &Path, options: &ImportOptions) -> Result<LogBuilder, ImportError> {
        if let Some(rate_hz) = options.rate_hz
            && !(rate_hz > 0.0 && rate_hz.is_finite())
        {
            return Err(ImportError::Rate(rate_hz));
        }
        if let Some(parent) = path.parent()
            && !parent.as_os_str().is_empty()
        {
            std::fs::create_dir_all(parent).map_err(|source| ImportError::Read {
                path: parent.to_path_buf(),
                source,
            })?;
        }
        Ok(LogBuilder {
            writer: LogWriter::create(path).map_err(Box::new)?,
            intrinsics: options.intrinsics,
            fisheye: options.fisheye,
            calibrated: false,
            frames: 0,
            poses: 0,
            gripper_states: 0,
        })
    }

    /// Writes one image file as recorded (its bytes unchanged), stamped `stamp_nanos`.
    fn image(&mut self, path: &Path, stamp_nanos: u64) -> Result<(), ImportError> {
        let format = image_format(path).unwrap_or("jpeg");
        let data = std::fs::read(path).map_err(|source| ImportError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        if !self.calibrated {
            let (width, height) = image_size(path, &data)?;
            let (fx, fy, cx, cy) = self.intrinsics;
            // `--intrinsics` is a calibration as OpenCV gives it, pixel centres at integers,
            // and so is the message: written as given, with no conversion to undo.
            let k = IntegerCentred {
                fx,
                fy,
                cx,
                cy,
                width,
                height,
            };
            let mut msg = CalibrationMsg::pinhole(stamp_nanos, "camera", &k);
            if let Some(d) = self.fisheye {
                msg.distortion_model = "kannala_brandt".into();
                msg.d = d.to_vec();
            }
            let calibration = Message::Calibration(msg);
            self.writer
                .write(CALIBRATION_TOPIC, &calibration, stamp_nanos, stamp_nanos)
                .map_err(Box::new)?;
            self.calibrated = true;
        }
        let image = Message::CompressedImage(CompressedImageMsg {
            stamp_nanos,
            frame_id: "camera".into(),
            format: format.into(),
            data,
        });
        self.writer
            .write(IMAGE_TOPIC, &image, stamp_nanos, stamp_nanos)
            .map_err(Box::new)?;
        self.frames += 1;
        Ok(())
    }

    fn pose(
        &mut self,
        stamp_nanos: u64,
        world_from_camera: &Isometry3<f64>,
    ) -> Result<(), ImportError> {
        let pose = Message::Pose(PoseMsg::from_isometry(
            stamp_nanos,
            "world",
            world_from_camera,
        ));
        self.writer
            .write(POSE_TOPIC, &pose, stamp_nanos, stamp_nanos)
            .map_err(Box::new)?;
        self.poses += 1;
        Ok(())
    }

    fn gripper(&mut self, stamp_nanos: u64, frame: u64, state: i8) -> Result<(), ImportError> {
        let msg = GripperStateMsg {
            stamp_nanos,
            frame: Some(frame),
            state,
            width_m: None,
        };
        self.writer
            .write_json(
                GRIPPER_TOPIC,
                GRIPPER_SCHEMA_NAME,
                GRIPPER_SCHEMA.as_bytes(),
                &msg.encode(),
                stamp_nanos,
            )
            .map_err(Box::new)?;
        self.gripper_states += 1;
        Ok(())
    }

    fn commit(
        self,
        dropped: u64,
        dropped_reason: &'static str,
    ) -> Result<ImportSummary, ImportError> {
        let summary = self.writer.commit().map_err(Box::new)?;
        Ok(ImportSummary {
            path: summary.path,
            frames: self.frames,
            poses: self.poses,
            gripper_states: self.gripper_states,
            dropped,
            dropped_reason,
            bytes: summary.bytes,
            gates: None,
            poses_from: None,
        })
    }
}

/// Width and height from the image header, without decoding the pixels.
fn image_size(path: &Path, data: &[u8]) -> Result<(u32, u32), ImportError> {
    let reader = image::ImageReader::new(std::io::Cursor::new(data))
        .with_guessed_format()
        .map_err(|e| ImportError::Image {
            path: path.to_path_buf(),
            expected: "JPEG or PNG",
            detail: e.to_string(),
        })?;
    reader.into_dimensions().map_err(|e| ImportError::Image {
        path: path.to_path_buf(),
        expected: "JPEG or PNG",
        detail: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intrinsics_parse_or_say_what_is_expected() {
        assert_eq!(
            parse_intrinsics("260,260,160,120").unwrap(),
            (260.0, 260.0, 160.0, 120.0)
        );
        for bad in ["260,260,160", "a,b,c,d", "0,260,160,120"] {
            assert!(
                parse_intrinsics(bad)
                    .unwrap_err()
                    .to_string()
                    .contains("FX,FY,CX,CY"),
                "{bad}"
            );
        }
    }
}
