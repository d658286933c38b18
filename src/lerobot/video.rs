//! Episode videos through the system's `ffmpeg`: raw RGB frames go to its standard input
//! as they arrive (memory stays one frame deep) and come out as an mp4 with LeRobot's
//! settings. Bit-exact flags keep the file free of version strings and dates, so a rerun
//! gives the same bytes.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::thread::JoinHandle;

use super::LeRobotError;
use super::layout::{VideoCodec, VideoOptions};

/// The program run; `DMDFLOW_FFMPEG` names another one.
pub fn ffmpeg_program() -> String {
    std::env::var("DMDFLOW_FFMPEG").unwrap_or_else(|_| "ffmpeg".into())
}

/// Whether the encoder takes frames of this size: yuv420p needs even sides, and SVT-AV1
/// (the one in Debian 12) refuses frames smaller than 64 x 64.
pub fn check_size(
    key: &str,
    width: u32,
    height: u32,
    options: &VideoOptions,
) -> Result<(), LeRobotError> {
    let small = options.codec == VideoCodec::Av1 && (width < 64 || height < 64);
    if width.is_multiple_of(2) && height.is_multiple_of(2) && !small {
        return Ok(());
    }
    Err(LeRobotError::Shape {
        key: key.to_owned(),
        expected: format!(
            "even sides{} for {} video",
            if options.codec == VideoCodec::Av1 {
                " of at least 64 pixels"
            } else {
                ""
            },
            options.codec.codec_name()
        ),
        found: format!(
            "{width}x{height}: resize in decode, use video_codec = \"h264\" or write images = \"image\""
        ),
    })
}

/// One video being encoded.
pub struct VideoEncoder {
    key: String,
    path: PathBuf,
    frame_bytes: usize,
    child: Child,
    stdin: Option<ChildStdin>,
    stderr: Option<JoinHandle<Vec<u8>>>,
    pub frames: u64,
}

impl VideoEncoder {
    /// Starts ffmpeg writing `path` from `width` x `height` RGB frames at `fps`.
    pub fn start(
        key: &str,
        path: &Path,
        width: u32,
        height: u32,
        fps: u32,
        options: &VideoOptions,
    ) -> Result<VideoEncoder, LeRobotError> {
        check_size(key, width, height, options)?;
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(LeRobotError::io("create", dir))?;
        }
        let mut command = Command::new(ffmpeg_program());
        command
            .args(["-hide_banner", "-nostdin", "-loglevel", "error", "-y"])
            .args(["-f", "rawvideo", "-pix_fmt", "rgb24"])
            .args(["-s", &format!("{width}x{height}"), "-r", &fps.to_string()])
            .args(["-i", "-", "-an"])
            .args(["-c:v", options.codec.encoder(), "-pix_fmt", "yuv420p"])
            .args([
                "-g",
                &options.gop.to_string(),
                "-crf",
                &options.crf.to_string(),
            ])
            .args(["-preset", &options.preset_for_codec()]);
        if options.codec == VideoCodec::H264 {
            // One thread: x264's output is the same for any thread count only when told so.
            command.args(["-threads", "1"]);
        }
        command
            .args([
                "-map_metadata",
                "-1",
                "-fflags",
                "+bitexact",
                "-flags:v",
                "+bitexact",
            ])
            .args(["-f", "mp4"])
            .arg(path)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped());
        let mut child = command.spawn().map_err(|source| LeRobotError::NoFfmpeg {
            key: key.to_owned(),
            source,
        })?;
        let stdin = child.stdin.take();
        // SVT-AV1 prints its banner whatever the log level: drain it so ffmpeg never blocks.
        let stderr = child.stderr.take().and_then(|mut pipe| {
            std::thread::Builder::new()
                .name(format!("ffmpeg-stderr:{key}"))
                .spawn(move || {
                    let mut text = Vec::new();
                    let _ = pipe.read_to_end(&mut text);
                    text
                })
                .ok()
        });
        Ok(VideoEncoder {
            key: key.to_owned(),
            path: path.to_path_buf(),
            frame_bytes: width as usize * height as usize * 3,
            child,
            stdin,
            stderr,
            frames: 0,
        })
    }

    pub fn push(&mut self, rgb: &[u8]) -> Result<(), LeRobotError> {
        if rgb.len() != self.frame_bytes {
            return Err(LeRobotError::Shape {
                key: self.key.clone(),
                expected: format!("{} bytes of RGB", self.frame_bytes),
                found: format!("{} bytes", rgb.len()),
            });
        }
        let stdin = self.stdin.as_mut().ok_or(LeRobotError::Closed)?;
        if let Err(e) = stdin.write_all(rgb) {
            // ffmpeg stopped reading: its own message says why.
            return Err(self.failure(Some(e)));
        }
        self.frames += 1;
        Ok(())
    }

    /// Waits for ffmpeg to write the file.
    pub fn finish(mut self) -> Result<PathBuf, LeRobotError> {
        drop(self.stdin.take());
        let status = self
            .child
            .wait()
            .map_err(LeRobotError::io("wait for ffmpeg writing", &self.path))?;
        let stderr = self
            .stderr
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default();
        if !status.success() {
            return Err(LeRobotError::Ffmpeg {
                path: self.path.clone(),
                status: status.to_string(),
                stderr: last_lines(&stderr),
            });
        }
        Ok(self.path.clone())
    }

    fn failure(&mut self, write_error: Option<std::io::Error>) -> LeRobotError {
        drop(self.stdin.take());
        let status = self
            .child
            .wait()
            .map(|s| s.to_string())
            .unwrap_or_else(|e| e.to_string());
        let stderr = self
            .stderr
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default();
        let mut text = last_lines(&stderr);
        if let Some(e) = write_error {
            text = format!("{text} (writing frames: {e})");
        }
        LeRobotError::Ffmpeg {
            path: self.path.clone(),
            status,
            stderr: text,
        }
    }
}

impl Drop for VideoEncoder {
    fn drop(&mut self) {
        // An encoder abandoned mid-episode (a failed run) must not leave ffmpeg running.
        if self.stdin.take().is_some() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// The lines of ffmpeg's output that say what went wrong (its banner left out).
fn last_lines(stderr: &[u8]) -> String {
    let text = String::from_utf8_lossy(stderr);
    let lines: Vec<&str> = text
        .lines()
        .filter(|l| !l.starts_with("Svt[info]"))
        .collect();
    lines[lines.len().saturating_sub(5)..].join(" | ")
}
