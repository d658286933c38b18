//! `frame-log`: a sink that writes one JSON line per frame (kind, origin, size, and the
//! facts of its kind), so a run can be checked item by item.

use std::path::PathBuf;

use schemars::JsonSchema;
use serde::Deserialize;
use serde_json::json;

use crate::frame::Frame;
use crate::operator::{
    BoxError, Built, NodeContext, Operator, OperatorKind, Outcome, PortSpec, Running, Written,
};
use crate::output::OutputFile;
use crate::transport::Emitter;

pub struct FrameLog;

/// Parameters of `frame-log`.
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FrameLogConfig {
    /// The JSON-lines file to write (relative to the graph file's folder).
    pub path: PathBuf,
    /// Add `logged_at_nanos`, the wall clock when the line was written (for latency).
    #[serde(default)]
    pub wall_clock: bool,
    /// Write every value (metres) of depth frames and of posed images' depth as
    /// `depth.metres`: for tests and small logs (a 640x480 depth image is 300k numbers).
    #[serde(default)]
    pub depth_values: bool,
}

impl OperatorKind for FrameLog {
    type Config = FrameLogConfig;
    const NAME: &'static str = "frame-log";
    const SUMMARY: &'static str =
        "Writes one JSON line per frame: kind, origin, size and key facts.";
    const INPUTS: &'static [PortSpec] = &[PortSpec::any_input("frames", "frames of any kind")];
    const OUTPUTS: &'static [PortSpec] = &[];

    fn build(config: Self::Config, ctx: &NodeContext) -> Result<Built, BoxError> {
        let path = ctx.resolve(&config.path);
        Ok(Built::unstarted(move || {
            Ok(Running::Operator(Box::new(FrameLogSink {
                file: OutputFile::create(&path)?,
                wall_clock: config.wall_clock,
                depth_values: config.depth_values,
            })))
        }))
    }
}

/// A started `frame-log`: its `.partial` file open.
struct FrameLogSink {
    file: OutputFile,
    wall_clock: bool,
    depth_values: bool,
}

/// A depth image's facts (size, readings, median, pixel map) and, with `values`, its values.
fn describe_depth(depth: &crate::frame::DepthImage, values: bool) -> serde_json::Value {
    let readings = depth.readings();
    let mut line = json!({
        "topic": &*depth.origin.topic,
        "stamp_nanos": depth.origin.stamp_nanos,
        "width": depth.width,
        "height": depth.height,
        "readings": readings.count,
        "median_m": readings.median_m,
        "from_recorded": depth.from_recorded,
    });
    if values {
        line["metres"] = json!(&depth.metres[..]);
    }
    line
}

/// The JSON line describing one frame (a depth image's facts without its values).
pub fn describe(frame: &Frame) -> serde_json::Value {
    describe_with(frame, false)
}

/// The JSON line describing one frame; `depth_values`: with every depth value.
fn describe_with(frame: &Frame, depth_values: bool) -> serde_json::Value {
    if let Frame::LabeledSample(sample) = frame {
        let mut line = crate::augment::sample::sample_json(sample);
        line["kind"] = json!(frame.kind().name());
        line["view"] = json!(if sample.is_real() {
            "real"
        } else {
            "synthesized"
        });
        return line;
    }
    if let Frame::Action(a) = frame {
        return json!({
            "kind": "action",
            "log": &*a.origin.log,
            "topic": &*a.origin.topic,
            "sequence": a.origin.sequence,
            "stamp_nanos": a.origin.stamp_nanos,
            "translation": a.translation,
            "rotation": a.rotation,
            "gripper": a.gripper,
            "hold": a.hold,
        });
    }
    let origin = frame.origin();
    let mut line = json!({
        "kind": frame.kind().name(),
        "log": &*origin.log,
        "topic": &*origin.topic,
        "sequence": origin.sequence,
        "stamp_nanos": origin.stamp_nanos,
        "bytes": frame.payload_bytes().map_or(0, |b| b.len()),
    });
    let image = match frame {
        Frame::Image(i) => Some(i.as_ref()),
        Frame::PosedImage(p) => Some(p.image.as_ref()),
        Frame::SynthesizedView(s) => Some(s.image.as_ref()),
        Frame::LabeledSample(s) => Some(s.view.image.as_ref()),
        _ => None,
    };
    if let Some(image) = image {
        line["width"] = json!(image.width);
        line["height"] = json!(image.height);
        line["format"] = json!(image.format);
    }
    if let Frame::CompressedImage(c) = frame {
        line["format"] = json!(c.format);
    }
    let pose = match frame {
        Frame::Pose(p) => Some(&p.world_from_camera),
        Frame::PosedImage(p) => Some(&p.world_from_camera),
        _ => None,
    };
    if let Some(pose) = pose {
        let t = pose.translation.vector;
        let q = pose.rotation.coords;
        line["world_from_camera"] =
            json!({"translation": [t.x, t.y, t.z], "rotation_xyzw": [q.x, q.y, q.z, q.w]});
    }
    let intrinsics = match frame {
        Frame::Calibration(c) => Some(&c.intrinsics),
        Frame::PosedImage(p) => Some(&p.intrinsics),
        _ => None,
    };
    if let Some(k) = intrinsics {
        line["intrinsics"] = json!(k);
    }
    if let Frame::PosedImage(p) = frame {
        line["gripper"] = json!(p.gripper);
    }
    let depth = match frame {
        Frame::Depth(d) => Some(d.as_ref()),
        Frame::PosedImage(p) => p.depth.as_deref(),
        _ => None,
    };
    if let Some(depth) = depth {
        line["depth"] = describe_depth(depth, depth_values);
    }
    line
}

impl Operator for FrameLogSink {
    fn process(&mut self, _port: usize, frame: Frame, _out: &mut Emitter) -> Result<(), BoxError> {
        let mut record = describe_with(&frame, self.depth_values);
        if self.wall_clock {
            record["logged_at_nanos"] = json!(crate::clock::wall_clock_nanos());
        }
        let mut line = record.to_string();
        line.push('\n');
        Ok(self.file.write_item(line.as_bytes())?)
    }

    fn finish(mut self: Box<Self>, outcome: Outcome) -> Result<Vec<Written>, BoxError> {
        Ok(self.file.finish(outcome)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::operator::test_context;

    fn pose_frame(sequence: u64) -> Frame {
        Frame::Pose(std::sync::Arc::new(crate::frame::Pose {
            origin: crate::frame::FrameOrigin {
                log: "demo.mcap".into(),
                topic: "/camera/pose".into(),
                sequence,
                stamp_nanos: 100 * sequence,
            },
            world_from_camera: nalgebra::Isometry3::translation(1.0, 2.0, 3.0),
            arm: None,
        }))
    }

    fn started(path: &std::path::Path) -> Box<dyn Operator> {
        let config = FrameLogConfig {
            path: path.to_path_buf(),
            wall_clock: false,
            depth_values: false,
        };
        let built = FrameLog::build(config, &test_context("log", vec!["frames"])).unwrap();
        let folder = path.parent().unwrap();
        assert_eq!(
            std::fs::read_dir(folder).unwrap().count(),
            0,
            "building opens nothing"
        );
        match built.start() {
            Ok(Running::Operator(sink)) => sink,
            _ => panic!("frame-log starts as an operator"),
        }
    }

    #[test]
    fn writes_one_line_per_frame_and_commits_on_complete() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("frames.jsonl");
        let mut sink = started(&path);
        let (mut out, _, _) = Emitter::capture(0);
        for sequence in 0..2 {
            sink.process(0, pose_frame(sequence), &mut out).unwrap();
        }
        assert!(!path.exists(), "the final name appears only at commit");
        let written = sink.finish(Outcome::Complete).unwrap();
        assert_eq!(written.len(), 1);
        assert_eq!((written[0].items, written[0].complete), (2, true));
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<serde_json::Value> = text
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(lines.len(), 2);
        assert_eq!(lines[1]["kind"], "pose");
        assert_eq!(lines[1]["stamp_nanos"], 100);
        assert_eq!(
            lines[0]["world_from_camera"]["translation"],
            serde_json::json!([1.0, 2.0, 3.0])
        );
        assert_eq!(written[0].bytes, text.len() as u64);
    }

    #[test]
    fn a_failed_run_leaves_no_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("frames.jsonl");
        let mut sink = started(&path);
        let (mut out, _, _) = Emitter::capture(0);
        sink.process(0, pose_frame(0), &mut out).unwrap();
        assert!(sink.finish(Outcome::Failed).unwrap().is_empty());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }
}
