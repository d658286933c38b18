//! `image-files`: a source that reads a folder of JPEG or PNG files in file-name order as
//! compressed images (the reference layout keeps frames as `images/%05d.jpg`).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use bytes::Bytes;
use schemars::JsonSchema;
use serde::Deserialize;

use crate::frame::{CompressedImage, Frame, FrameKind, FrameOrigin, ImageFormat};
use crate::operator::{
    BoxError, Built, NodeContext, OperatorKind, ParamProblem, PortSpec, Produced, Running, Source,
};
use crate::transport::Emitter;

pub struct ImageFiles;

/// Parameters of `image-files`.
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ImageFilesConfig {
    /// The folder of `.jpg`, `.jpeg` or `.png` files (relative to the graph file's folder).
    pub dir: PathBuf,
    /// Frame rate the files were captured at; frame i gets the stamp i / rate_hz seconds.
    #[serde(default = "default_rate")]
    pub rate_hz: f64,
}

fn default_rate() -> f64 {
    30.0
}

#[derive(Debug, thiserror::Error)]
pub enum ImageFilesError {
    #[error("cannot list {}: {source}", dir.display())]
    List {
        dir: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot read {}: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
}

fn image_format(path: &Path) -> Option<ImageFormat> {
    let ext = path.extension()?.to_str()?.to_ascii_lowercase();
    match ext.as_str() {
        "jpg" | "jpeg" => Some(ImageFormat::Jpeg),
        "png" => Some(ImageFormat::Png),
        _ => None,
    }
}

/// The image files of a folder, sorted by name.
pub fn list_images(dir: &Path) -> Result<Vec<(PathBuf, ImageFormat)>, ImageFilesError> {
    let entries = std::fs::read_dir(dir).map_err(|source| ImageFilesError::List {
        dir: dir.to_path_buf(),
        source,
    })?;
    let mut files = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|source| ImageFilesError::List {
            dir: dir.to_path_buf(),
            source,
        })?;
        let path = entry.path();
        if let Some(format) = image_format(&path) {
            files.push((path, format));
        }
    }
    files.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(files)
}

impl OperatorKind for ImageFiles {
    type Config = ImageFilesConfig;
    const NAME: &'static str = "image-files";
    const SUMMARY: &'static str =
        "Reads a folder of JPEG/PNG files in name order as compressed images.";
    const INPUTS: &'static [PortSpec] = &[];
    const OUTPUTS: &'static [PortSpec] = &[PortSpec::output(
        "images",
        FrameKind::CompressedImage,
        "one per file, in name order",
    )];

    fn check(config: &Self::Config, ctx: &NodeContext) -> Vec<ParamProblem> {
        let mut problems = Vec::new();
        if !(config.rate_hz.is_finite() && config.rate_hz > 0.0) {
            problems.push(ParamProblem::new("rate_hz", "must be a finite number > 0"));
        }
        let dir = ctx.resolve(&config.dir);
        match list_images(&dir) {
            Ok(files) if files.is_empty() => problems.push(ParamProblem::new(
                "dir",
                format!("{} holds no .jpg, .jpeg or .png files", dir.display()),
            )),
            Ok(_) => {}
            Err(e) => problems.push(ParamProblem::new("dir", e.to_string())),
        }
        problems
    }

    fn build(config: Self::Config, ctx: &NodeContext) -> Result<Built, BoxError> {
        let dir = ctx.resolve(&config.dir);
        let period_nanos = (1e9 / config.rate_hz) as u64;
        Ok(Built::unstarted(move || {
            Ok(Running::Source(Box::new(ImageFilesSource {
                files: list_images(&dir)?,
                log: Arc::from(dir.display().to_string()),
                period_nanos,
                next: 0,
            })))
        }))
    }
}

/// A started `image-files`: the folder listed.
struct ImageFilesSource {
    log: Arc<str>,
    period_nanos: u64,
    files: Vec<(PathBuf, ImageFormat)>,
    next: usize,
}

impl Source for ImageFilesSource {
    fn produce(&mut self, out: &mut Emitter) -> Result<Produced, BoxError> {
        let Some((path, format)) = self.files.get(self.next) else {
            return Ok(Produced::Done);
        };
        let data = std::fs::read(path).map_err(|source| ImageFilesError::Read {
            path: path.clone(),
            source,
        })?;
        let topic: Arc<str> = Arc::from(
            path.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
        );
        let frame = CompressedImage {
            origin: FrameOrigin {
                log: self.log.clone(),
                topic,
                sequence: self.next as u64,
                stamp_nanos: self.next as u64 * self.period_nanos,
            },
            frame_id: Arc::from("camera"),
            format: *format,
            data: Bytes::from(data),
        };
        out.emit(0, Frame::CompressedImage(Arc::new(frame)))?;
        self.next += 1;
        Ok(Produced::More)
    }

    fn expected_items(&self) -> Option<u64> {
        Some(self.files.len() as u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Files come in file-name order whatever order they were written in, each stamped at
    /// i / rate_hz, with its bytes as they are on disk; other files are left alone.
    #[test]
    fn files_come_in_name_order_stamped_by_the_rate_and_byte_for_byte() {
        let dir = tempfile::tempdir().unwrap();
        for (name, bytes) in [
            ("00002.png", &b"png two"[..]),
            ("00000.jpg", &b"jpeg zero"[..]),
            ("00001.JPEG", &b"jpeg one"[..]),
            ("notes.txt", &b"not an image"[..]),
        ] {
            std::fs::write(dir.path().join(name), bytes).unwrap();
        }
        let mut ctx = crate::operator::test_context("frames", vec![]);
        ctx.graph_dir = dir.path().to_path_buf();
        let config = ImageFilesConfig {
            dir: PathBuf::from("."),
            rate_hz: 10.0,
        };
        assert!(ImageFiles::check(&config, &ctx).is_empty());
        let Ok(Running::Source(mut source)) = ImageFiles::build(config, &ctx).unwrap().start()
        else {
            panic!("image-files starts as a source");
        };
        let (mut out, outputs, _counters) = Emitter::capture(1);
        while let Produced::More = source.produce(&mut out).unwrap() {}
        let frames: Vec<(u64, u64, ImageFormat, Vec<u8>)> = outputs[0]
            .try_iter()
            .map(|f| match f {
                Frame::CompressedImage(c) => (
                    c.origin.sequence,
                    c.origin.stamp_nanos,
                    c.format,
                    c.data.to_vec(),
                ),
                other => panic!("a {:?} frame", other.kind()),
            })
            .collect();
        assert_eq!(
            frames,
            [
                (0, 0, ImageFormat::Jpeg, b"jpeg zero".to_vec()),
                (1, 100_000_000, ImageFormat::Jpeg, b"jpeg one".to_vec()),
                (2, 200_000_000, ImageFormat::Png, b"png two".to_vec()),
            ]
        );
    }

    #[test]
    fn a_folder_without_images_and_a_rate_of_zero_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut ctx = crate::operator::test_context("frames", vec![]);
        ctx.graph_dir = dir.path().to_path_buf();
        let config = ImageFilesConfig {
            dir: PathBuf::from("."),
            rate_hz: 0.0,
        };
        let params: Vec<Option<String>> = ImageFiles::check(&config, &ctx)
            .into_iter()
            .map(|p| p.param)
            .collect();
        assert_eq!(params, [Some("rate_hz".to_owned()), Some("dir".to_owned())]);
    }
}
