//! `shard-write`: training shards a PyTorch trainer reads directly (WebDataset tar files: per
//! sample an image, its validity mask and a JSON record with the label), with an index and a
//! manifest (counts, checksums, the graph and its parameters); or an MCAP log of the samples
//! for viewing. A folder under its final name is always a complete run. Images are encoded
//! per frame, on the node's workers; the files are written in input order.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use nalgebra::Isometry3;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::augment::sample::{key_stem, log_stem, pose_json, sample_json};
use crate::augment::shard::{SHARD_FOLDER, ShardOptions, ShardSample, ShardWriter};
use crate::codecs::image_data::encode;
use crate::codecs::{CompressedImageMsg, Message, PoseMsg};
use crate::frame::{Frame, FrameKind, Image, ImageFormat, LabeledSample, ViewPair};
use crate::mcapio::LogWriter;
use crate::operator::{
    BoxError, Built, InOrder, NodeContext, OperatorKind, Outcome, ParamProblem, PerFrame,
    PerFrameNode, PortSpec, Running, Written,
};
use crate::output::PartialDir;
use crate::transport::Emitter;

pub struct ShardWrite;

/// What to write.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum ShardFormat {
    /// WebDataset tar shards in the folder `path`.
    #[default]
    Webdataset,
    /// One MCAP log at `path`: sample images and labels as Foxglove messages, for viewing.
    Mcap,
}

/// How images are stored in shards.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum ShardImage {
    #[default]
    Jpg,
    Png,
}

/// Parameters of `shard-write`.
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ShardWriteConfig {
    /// The shard folder (webdataset) or the MCAP file (mcap), relative to the graph file's
    /// folder. A previous run's folder there is replaced only when this run completes.
    pub path: PathBuf,
    #[serde(default)]
    pub format: ShardFormat,
    #[serde(default = "default_per_shard")]
    pub samples_per_shard: usize,
    #[serde(default)]
    pub image: ShardImage,
    #[serde(default = "default_quality")]
    pub jpeg_quality: u8,
}

fn default_per_shard() -> usize {
    1000
}
fn default_quality() -> u8 {
    95
}

impl OperatorKind for ShardWrite {
    type Config = ShardWriteConfig;
    const NAME: &'static str = "shard-write";
    const SUMMARY: &'static str = "Writes labeled samples or view pairs as WebDataset shards with a manifest (or as an MCAP log for viewing).";
    const INPUTS: &'static [PortSpec] = &[
        PortSpec::optional_input("samples", FrameKind::LabeledSample, "labeled samples"),
        PortSpec::optional_input(
            "pairs",
            FrameKind::ViewPair,
            "view-synthesis fine-tuning pairs",
        ),
    ];
    const OUTPUTS: &'static [PortSpec] = &[];

    fn check(config: &Self::Config, ctx: &NodeContext) -> Vec<ParamProblem> {
        let mut problems = Vec::new();
        if config.samples_per_shard == 0 {
            problems.push(ParamProblem::new("samples_per_shard", "must be at least 1"));
        }
        if !(1..=100).contains(&config.jpeg_quality) {
            problems.push(ParamProblem::new(
                "jpeg_quality",
                format!("must be 1 to 100, found {}", config.jpeg_quality),
            ));
        }
        if ctx.is_connected("samples") && ctx.is_connected("pairs") {
            problems.push(ParamProblem {
                param: None,
                message:
                    "connect either `samples` or `pairs`: one shard set holds one kind of sample"
                        .into(),
            });
        }
        let path = ctx.resolve(&config.path);
        if config.format == ShardFormat::Webdataset
            && let Err(refused) = SHARD_FOLDER.check_replaceable(&path)
        {
            problems.push(ParamProblem::new("path", refused.to_string()));
        }
        problems
    }

    fn build(config: Self::Config, ctx: &NodeContext) -> Result<Built, BoxError> {
        let path = ctx.resolve(&config.path);
        let graph = ctx.graph.clone();
        Ok(Built::unstarted(move || {
            let writer = ShardWriteNode {
                target: Target::create(&path, config.format, config.samples_per_shard)?,
                graph,
                counts: BTreeMap::new(),
            };
            Ok(Running::PerFrame(PerFrameNode::with_in_order(
                ShardEncoder { config },
                writer,
            )))
        }))
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ShardWriteError {
    #[error("cannot encode {key} as an image: {source}")]
    Encode {
        key: String,
        source: image::ImageError,
    },
}

enum Target {
    /// The shard writer and the staged folder it writes in.
    Shards(Box<ShardWriter>, PartialDir),
    Mcap(Box<LogWriter>),
}

impl Target {
    /// Stages the folder (or the log) at `path`; the final name is untouched until commit.
    fn create(
        path: &Path,
        format: ShardFormat,
        samples_per_shard: usize,
    ) -> Result<Self, BoxError> {
        Ok(match format {
            ShardFormat::Webdataset => {
                let folder = PartialDir::create(path, SHARD_FOLDER)?;
                let mut options = ShardOptions::new(folder.partial_path(), samples_per_shard);
                options.prefix = "shard".into();
                Target::Shards(Box::new(ShardWriter::create(options)?), folder)
            }
            ShardFormat::Mcap => {
                crate::output::create_parent_dir(path)?;
                Target::Mcap(Box::new(LogWriter::create(path)?))
            }
        })
    }
}

/// The per-frame half: a sample's files (images encoded), on any of the node's workers.
struct ShardEncoder {
    config: ShardWriteConfig,
}

/// The in-order half: the files appended to the shards (or the log) in input order, made
/// with its target staged when the node starts.
struct ShardWriteNode {
    target: Target,
    graph: Arc<serde_json::Value>,
    counts: BTreeMap<&'static str, u64>,
}

/// What the encoder made of one item for the writer.
struct Encoded {
    /// The count it adds to: real, synthesized or pairs.
    kind: &'static str,
    item: EncodedItem,
}

enum EncodedItem {
    Shard(ShardSample),
    /// A labeled sample for the MCAP log, its image already JPEG; pairs have no MCAP form.
    Mcap(Option<(Arc<LabeledSample>, Vec<u8>)>),
}

impl ShardEncoder {
    fn encode(&self, key: &str, image: &Image) -> Result<(String, Vec<u8>), ShardWriteError> {
        let (format, ext) = match self.config.image {
            ShardImage::Jpg => (ImageFormat::Jpeg, "jpg"),
            ShardImage::Png => (ImageFormat::Png, "png"),
        };
        let data = encode(
            &image.pixels,
            image.width,
            image.height,
            format,
            self.config.jpeg_quality,
            false,
        )
        .map_err(|source| ShardWriteError::Encode {
            key: key.to_owned(),
            source,
        })?;
        Ok((ext.to_owned(), data))
    }

    fn mask_png(
        &self,
        key: &str,
        mask: &[u8],
        width: u32,
        height: u32,
    ) -> Result<Vec<u8>, ShardWriteError> {
        let grey: Vec<u8> = mask.iter().map(|&v| if v > 0 { 255 } else { 0 }).collect();
        encode(&grey, width, height, ImageFormat::Png, 0, true).map_err(|source| {
            ShardWriteError::Encode {
                key: key.to_owned(),
                source,
            }
        })
    }

    fn sample_files(&self, sample: &LabeledSample) -> Result<ShardSample, BoxError> {
        let record = sample_json(sample);
        let key = record["key"].as_str().unwrap_or_default().to_owned();
        let image = &sample.view.image;
        let (ext, data) = self.encode(&key, image)?;
        let mut files = vec![(ext, data)];
        if let Some(mask) = &sample.view.valid_mask {
            files.push((
                "mask.png".to_owned(),
                self.mask_png(&key, mask, image.width, image.height)?,
            ));
        }
        let index_entry =
            json!({"kind": record["kind"], "frame": record["frame"], "label": record["label"]});
        files.push(("json".to_owned(), serde_json::to_vec(&record)?));
        Ok(ShardSample {
            key,
            files,
            index_entry,
        })
    }

    fn pair_files(&self, pair: &ViewPair) -> Result<ShardSample, BoxError> {
        let (a, b) = (&pair.a.image.origin, &pair.b.image.origin);
        let stem = key_stem(&a.log);
        let key = format!("{stem}-{:06}-{:06}", a.sequence, b.sequence);
        let (ext, image_a) = self.encode(&key, &pair.a.image)?;
        let (_, image_b) = self.encode(&key, &pair.b.image)?;
        let k = pair.a.intrinsics;
        let record = json!({
            "key": key,
            "log": log_stem(&a.log),
            "frame_a": a.sequence,
            "frame_b": b.sequence,
            // In the model's units (translation over `length_unit`), as the reference's
            // fine-tuning conditions on it; `length_unit` gives the raw translation back.
            "a_from_b": pose_json(&scaled(&pair.a_from_b, pair.length_unit)),
            "length_unit": pair.length_unit,
            "camera_convention": "opencv",
            "intrinsics": k,
            "focal_y": k.fy / f64::from(k.height.max(1)),
        });
        let index_entry = json!({"frame_a": a.sequence, "frame_b": b.sequence});
        Ok(ShardSample {
            key,
            files: vec![
                (format!("a.{ext}"), image_a),
                (format!("b.{ext}"), image_b),
                ("json".to_owned(), serde_json::to_vec(&record)?),
            ],
            index_entry,
        })
    }

    /// A labeled sample's image as the MCAP log shows it.
    fn mcap_jpeg(sample: &LabeledSample) -> Result<Vec<u8>, BoxError> {
        let image = &sample.view.image;
        Ok(encode(
            &image.pixels,
            image.width,
            image.height,
            ImageFormat::Jpeg,
            90,
            false,
        )?)
    }
}

/// Per-frame: encoding one sample's images needs nothing from any other sample.
impl PerFrame for ShardEncoder {
    type Prepared = Encoded;

    fn process(&self, _port: usize, frame: Frame, _out: &mut Emitter) -> Result<Encoded, BoxError> {
        let kind = match &frame {
            Frame::LabeledSample(s) if s.is_real() => "real",
            Frame::LabeledSample(_) => "synthesized",
            Frame::ViewPair(_) => "pairs",
            other => return Err(other.wrong_kind("labeled-sample or view-pair").into()),
        };
        let item = match (frame, self.config.format) {
            (Frame::LabeledSample(s), ShardFormat::Mcap) => {
                let jpeg = Self::mcap_jpeg(&s)?;
                EncodedItem::Mcap(Some((s, jpeg)))
            }
            (_, ShardFormat::Mcap) => EncodedItem::Mcap(None),
            (Frame::LabeledSample(s), _) => EncodedItem::Shard(self.sample_files(&s)?),
            (Frame::ViewPair(p), _) => EncodedItem::Shard(self.pair_files(&p)?),
            (other, _) => return Err(other.wrong_kind("labeled-sample or view-pair").into()),
        };
        Ok(Encoded { kind, item })
    }
}

impl ShardWriteNode {
    fn write_mcap(
        writer: &mut LogWriter,
        sample: &LabeledSample,
        jpeg: Vec<u8>,
    ) -> Result<(), BoxError> {
        let stamp = sample.source().image.origin.stamp_nanos;
        let group = if sample.is_real() {
            "real".to_owned()
        } else {
            format!("synthesized/{}", sample.view.perturbation.sample_index)
        };
        writer.write(
            &format!("/samples/{group}/image"),
            &Message::CompressedImage(CompressedImageMsg {
                stamp_nanos: stamp,
                frame_id: "view".into(),
                format: "jpeg".into(),
                data: jpeg,
            }),
            stamp,
            stamp,
        )?;
        // The label as the pose of the target camera in the view's frame: Foxglove draws it.
        let label = Message::Pose(PoseMsg::from_isometry(
            stamp,
            "view",
            &sample.view_from_target,
        ));
        writer.write(&format!("/samples/{group}/label"), &label, stamp, stamp)?;
        Ok(())
    }

    fn manifest_extra(&self) -> serde_json::Value {
        json!({"graph": *self.graph, "counts": self.counts})
    }
}

impl InOrder for ShardWriteNode {
    type Prepared = Encoded;

    fn take(&mut self, encoded: Encoded, _out: &mut Emitter) -> Result<(), BoxError> {
        match (&mut self.target, encoded.item) {
            (Target::Shards(w, _), EncodedItem::Shard(sample)) => w.write(&sample)?,
            (Target::Mcap(w), EncodedItem::Mcap(Some((sample, jpeg)))) => {
                Self::write_mcap(w, &sample, jpeg)?
            }
            (Target::Mcap(_), EncodedItem::Mcap(None)) => {}
            // Invariant: the encoder and the target are made from the same `format`.
            (Target::Shards(..), EncodedItem::Mcap(_))
            | (Target::Mcap(_), EncodedItem::Shard(_)) => {
                return Err("shard-write: an item encoded for the other format".into());
            }
        }
        *self.counts.entry(encoded.kind).or_insert(0) += 1;
        Ok(())
    }

    fn finish(self, outcome: Outcome) -> Result<Vec<Written>, BoxError> {
        let extra = self.manifest_extra();
        match (self.target, outcome) {
            (Target::Shards(w, folder), Outcome::Failed) => {
                w.abort()?;
                folder.remove()?;
                Ok(Vec::new())
            }
            (Target::Shards(w, folder), outcome) => {
                let manifest = if outcome == Outcome::Complete {
                    w.commit(extra)?
                } else {
                    w.finish_partial(extra)?
                };
                let Some(path) = folder.close(outcome)? else {
                    return Ok(Vec::new());
                };
                Ok(vec![Written {
                    path,
                    items: manifest.samples,
                    bytes: manifest.shards.iter().map(|s| s.bytes).sum(),
                    complete: outcome == Outcome::Complete,
                }])
            }
            (Target::Mcap(w), Outcome::Failed) => {
                w.abort()?;
                Ok(Vec::new())
            }
            (Target::Mcap(w), Outcome::Interrupted) => {
                let s = w.finish_partial()?;
                Ok(vec![Written {
                    path: s.path,
                    items: s.messages,
                    bytes: s.bytes,
                    complete: false,
                }])
            }
            (Target::Mcap(w), Outcome::Complete) => {
                let s = w.commit()?;
                Ok(vec![Written {
                    path: s.path,
                    items: s.messages,
                    bytes: s.bytes,
                    complete: true,
                }])
            }
        }
    }
}

/// `pose` with its translation divided by `unit`.
fn scaled(pose: &Isometry3<f64>, unit: f64) -> Isometry3<f64> {
    let mut pose = *pose;
    pose.translation.vector /= unit;
    pose
}

#[cfg(test)]
mod tests {
    use super::*;

    fn problems(text: &str, connected: Vec<&'static str>) -> Vec<(Option<String>, String)> {
        let config: ShardWriteConfig = toml::from_str(text).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let mut ctx = crate::operator::test_context("shards", connected);
        ctx.graph_dir = dir.path().to_path_buf();
        ShardWrite::check(&config, &ctx)
            .into_iter()
            .map(|p| (p.param, p.message))
            .collect()
    }

    #[test]
    fn an_empty_shard_and_a_jpeg_quality_outside_1_to_100_are_refused() {
        let found = problems(
            "path = \"out\"\nsamples_per_shard = 0\njpeg_quality = 0\n",
            vec!["samples"],
        );
        let params: Vec<Option<&str>> = found.iter().map(|(p, _)| p.as_deref()).collect();
        assert_eq!(
            params,
            [Some("samples_per_shard"), Some("jpeg_quality")],
            "{found:?}"
        );
        assert!(problems("path = \"out\"\n", vec!["samples"]).is_empty());
    }

    #[test]
    fn one_shard_set_holds_one_kind_of_sample() {
        let found = problems("path = \"out\"\n", vec!["samples", "pairs"]);
        assert_eq!(found.len(), 1, "{found:?}");
        assert_eq!(found[0].0, None, "the node as a whole");
        assert!(
            found[0].1.contains("either `samples` or `pairs`"),
            "{found:?}"
        );
    }
}
