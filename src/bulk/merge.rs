//! `dmdflow merge OUT`: one manifest and one index over every input of every shard of a bulk
//! run, in input-name order, so the result is the same however the work was split.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::marker::{self, DoneMarker};
use super::report::{BulkReport, InputStatus};
use crate::augment::shard::{FileEntry, INDEX_NAME, MANIFEST_NAME, ShardEntry, ShardManifest};
use crate::ops::lerobot_write::DATASET_FOLDER;
use crate::output::{OutputError, PartialDir, PartialFile};

/// Value of [`MergedManifest::format`].
pub const MERGED_FORMAT: &str = "dmdflow-bulk";

#[derive(Debug, thiserror::Error)]
pub enum MergeError {
    #[error("cannot read {}: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot write {}: {source}", path.display())]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Output(#[from] OutputError),
    #[error("{}: not a bulk report: {source}", path.display())]
    BadReport {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{}: no bulk-report-shard-*-of-*.json: run `dmdflow run GRAPH --inputs ... --out` into it first", dir.display())]
    NoReports { dir: PathBuf },
    #[error("{}: reports of different splits ({counts}): remove the stale reports of the old split", dir.display())]
    MixedSplits { dir: PathBuf, counts: String },
    #[error("{}: shards {missing} of {count} have not reported yet: run them (or wait for them) before merging", dir.display())]
    MissingShards {
        dir: PathBuf,
        missing: String,
        count: usize,
    },
    #[error("input {input}: reported done, but its marker {} is missing or unreadable: rerun its shard", path.display())]
    NoMarker { input: String, path: PathBuf },
    #[error("{}: not a shard manifest: {source}", path.display())]
    BadManifest {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{}:{line}: not a JSON object", path.display())]
    BadIndexLine { path: PathBuf, line: usize },
    #[error(
        "inputs were made by different graphs ({first} and {second}): rerun the stale shards with the same graph"
    )]
    MixedGraphs { first: String, second: String },
    #[error(
        "input {input}: its output is named {LEROBOT_MERGED}, the name of the merged LeRobot dataset: rename the log"
    )]
    NameTaken { input: String },
    #[error("merging the LeRobot datasets into {}: {source}", path.display())]
    LeRobot {
        path: PathBuf,
        source: crate::lerobot::LeRobotError,
    },
}

/// `OUT/lerobot`: the one dataset a bulk run of a `lerobot-write` graph merges into.
pub const LEROBOT_MERGED: &str = "lerobot";

/// One input in the merged manifest.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MergedInput {
    pub input: String,
    pub input_sha256: String,
    pub output: String,
    /// Samples (a shard folder) or items written.
    pub samples: u64,
    pub lost: Option<String>,
    /// The output's own bytes and digest, where it is one file (an MCAP log).
    pub file: Option<FileEntry>,
}

/// `OUT/manifest.json` after a merge.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MergedManifest {
    pub format: String,
    pub graph: String,
    pub graph_sha256: String,
    pub samples: u64,
    pub inputs: Vec<MergedInput>,
    /// Every shard of every input, in input order; names relative to `OUT`.
    pub shards: Vec<ShardEntry>,
    /// `OUT/index.jsonl`: every sample of every input in shard order, each line with its
    /// `input` and its shard's path relative to `OUT`.
    pub index: Option<FileEntry>,
    /// Inputs of the run with no output (failed or interrupted), by name.
    pub missing: Vec<String>,
    /// The merged LeRobot dataset (relative to `OUT`), where the inputs' outputs are ones.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lerobot: Option<String>,
}

#[derive(Debug, Clone)]
pub struct MergeSummary {
    pub manifest: PathBuf,
    pub inputs: usize,
    pub samples: u64,
    /// Inputs with no output, with the reason their shard reported.
    pub missing: Vec<(String, String)>,
}

/// Merges what the shard reports in `dir` say is done into `dir/manifest.json` and
/// `dir/index.jsonl` (both written through `.partial`).
pub fn merge(dir: &Path) -> Result<MergeSummary, MergeError> {
    let reports = read_reports(dir)?;
    let graph = reports.first().map(|r| r.graph.clone()).unwrap_or_default();
    let mut inputs: BTreeMap<String, (InputStatus, Option<String>)> = BTreeMap::new();
    for r in &reports {
        for i in &r.inputs {
            inputs.insert(i.input.clone(), (i.status, i.reason.clone()));
        }
    }
    let mut index = PartialFile::create(&dir.join(INDEX_NAME))?;
    let mut merged = Merged::default();
    for (name, (status, reason)) in &inputs {
        if !matches!(status, InputStatus::Done | InputStatus::Skipped) {
            merged
                .missing
                .push((name.clone(), reason.clone().unwrap_or_default()));
            continue;
        }
        let marker = find_marker(dir, name, &reports)?;
        merged.add(dir, name, &marker, &mut index)?;
    }
    let index_entry = if merged.shards.is_empty() {
        index.remove()?;
        None
    } else {
        let closed = index.commit()?;
        Some(FileEntry {
            name: INDEX_NAME.to_owned(),
            bytes: closed.bytes,
            sha256: closed.digest()?,
        })
    };
    let lerobot = if merged.datasets.is_empty() {
        None
    } else {
        merge_lerobot(dir, &merged.datasets)?;
        Some(LEROBOT_MERGED.to_owned())
    };
    let manifest = MergedManifest {
        format: MERGED_FORMAT.to_owned(),
        graph,
        graph_sha256: merged.graph_sha256.unwrap_or_default(),
        samples: merged.samples,
        inputs: merged.inputs,
        shards: merged.shards,
        index: index_entry,
        missing: merged.missing.iter().map(|(n, _)| n.clone()).collect(),
        lerobot,
    };
    let path = dir.join(MANIFEST_NAME);
    let mut text = serde_json::to_vec_pretty(&manifest).unwrap_or_default();
    text.push(b'\n');
    crate::output::write_atomic(&path, &text)?;
    Ok(MergeSummary {
        manifest: path,
        inputs: manifest.inputs.len(),
        samples: manifest.samples,
        missing: merged.missing,
    })
}

/// What the merge gathered from the inputs so far, in input order.
#[derive(Default)]
struct Merged {
    inputs: Vec<MergedInput>,
    shards: Vec<ShardEntry>,
    missing: Vec<(String, String)>,
    /// The fingerprint every input's marker must share.
    graph_sha256: Option<String>,
    samples: u64,
    /// The inputs' LeRobot datasets, merged into one at the end.
    datasets: Vec<PathBuf>,
}

impl Merged {
    /// Adds one done input: its shards and index lines, its dataset or its one file.
    fn add(
        &mut self,
        dir: &Path,
        name: &str,
        m: &DoneMarker,
        index: &mut PartialFile,
    ) -> Result<(), MergeError> {
        match &self.graph_sha256 {
            Some(g) if *g != m.graph_sha256 => {
                return Err(MergeError::MixedGraphs {
                    first: g.clone(),
                    second: m.graph_sha256.clone(),
                });
            }
            _ => self.graph_sha256 = Some(m.graph_sha256.clone()),
        }
        let output = dir.join(&m.output);
        let shard_manifest = output.join(MANIFEST_NAME);
        let (count, file) = if crate::lerobot::layout::is_dmdflow_dataset(&output) {
            if m.output == LEROBOT_MERGED {
                return Err(MergeError::NameTaken {
                    input: name.to_owned(),
                });
            }
            self.datasets.push(output.clone());
            (m.items, None)
        } else if shard_manifest.is_file() {
            (
                self.add_shards(&output, &shard_manifest, name, m, index)?,
                None,
            )
        } else {
            let (sha256, bytes) =
                crate::output::sha256_file(&output).map_err(|source| MergeError::Read {
                    path: output.clone(),
                    source,
                })?;
            let file = FileEntry {
                name: m.output.clone(),
                bytes,
                sha256,
            };
            (m.items, Some(file))
        };
        self.samples += count;
        self.inputs.push(MergedInput {
            input: name.to_owned(),
            input_sha256: m.input_sha256.clone(),
            output: m.output.clone(),
            samples: count,
            lost: m.lost.clone(),
            file,
        });
        Ok(())
    }

    /// One input's shard folder: its shards named below `dir`, its index lines copied.
    /// Returns its samples.
    fn add_shards(
        &mut self,
        output: &Path,
        shard_manifest: &Path,
        name: &str,
        m: &DoneMarker,
        index: &mut PartialFile,
    ) -> Result<u64, MergeError> {
        let bytes = std::fs::read(shard_manifest).map_err(|source| MergeError::Read {
            path: shard_manifest.to_path_buf(),
            source,
        })?;
        let manifest: ShardManifest =
            serde_json::from_slice(&bytes).map_err(|source| MergeError::BadManifest {
                path: shard_manifest.to_path_buf(),
                source,
            })?;
        for s in &manifest.shards {
            self.shards.push(ShardEntry {
                name: format!("{}/{}", m.output, s.name),
                ..s.clone()
            });
        }
        copy_index(&output.join(&manifest.index.name), name, &m.output, index)?;
        Ok(manifest.samples)
    }
}

/// Merges the inputs' LeRobot datasets into `dir/lerobot` through a staged folder: the
/// previous merge is replaced only by a complete one.
fn merge_lerobot(dir: &Path, datasets: &[PathBuf]) -> Result<(), MergeError> {
    let path = dir.join(LEROBOT_MERGED);
    let folder = PartialDir::create(&path, DATASET_FOLDER)?;
    crate::lerobot::merge_datasets(datasets, folder.partial_path()).map_err(|source| {
        MergeError::LeRobot {
            path: path.clone(),
            source,
        }
    })?;
    folder.commit()?;
    Ok(())
}

/// The shard reports of one split, all of them, in shard order.
fn read_reports(dir: &Path) -> Result<Vec<BulkReport>, MergeError> {
    let entries = std::fs::read_dir(dir).map_err(|source| MergeError::Read {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut found: BTreeMap<usize, BTreeMap<usize, PathBuf>> = BTreeMap::new();
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(spec) = name
            .strip_prefix("bulk-report-shard-")
            .and_then(|n| n.strip_suffix(".json"))
        else {
            continue;
        };
        let Some((i, n)) = spec.split_once("-of-") else {
            continue;
        };
        if let (Ok(i), Ok(n)) = (i.parse::<usize>(), n.parse::<usize>()) {
            found.entry(n).or_default().insert(i, entry.path());
        }
    }
    let Some((&count, paths)) = found.iter().next() else {
        return Err(MergeError::NoReports {
            dir: dir.to_path_buf(),
        });
    };
    if found.len() > 1 {
        return Err(MergeError::MixedSplits {
            dir: dir.to_path_buf(),
            counts: found
                .keys()
                .map(|n| format!("{n} shards"))
                .collect::<Vec<_>>()
                .join(", "),
        });
    }
    let missing: Vec<String> = (0..count)
        .filter(|i| !paths.contains_key(i))
        .map(|i| i.to_string())
        .collect();
    if !missing.is_empty() {
        return Err(MergeError::MissingShards {
            dir: dir.to_path_buf(),
            missing: missing.join(", "),
            count,
        });
    }
    paths
        .values()
        .map(|path| {
            let bytes = std::fs::read(path).map_err(|source| MergeError::Read {
                path: path.clone(),
                source,
            })?;
            serde_json::from_slice(&bytes).map_err(|source| MergeError::BadReport {
                path: path.clone(),
                source,
            })
        })
        .collect()
}

fn find_marker(dir: &Path, input: &str, reports: &[BulkReport]) -> Result<DoneMarker, MergeError> {
    let output = reports
        .iter()
        .flat_map(|r| &r.inputs)
        .find(|i| i.input == input)
        .map(|i| i.output.clone())
        .unwrap_or_default();
    let path = marker::marker_path(&dir.join(output));
    marker::read(&path).ok_or_else(|| MergeError::NoMarker {
        input: input.to_owned(),
        path,
    })
}

/// Appends one input's `index.jsonl` to the merged index, each line given its input and its
/// shard's path relative to the output folder. Line by line: memory stays flat.
fn copy_index(
    path: &Path,
    input: &str,
    output: &str,
    to: &mut PartialFile,
) -> Result<(), MergeError> {
    let file = File::open(path).map_err(|source| MergeError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    for (n, line) in BufReader::new(file).lines().enumerate() {
        let line = line.map_err(|source| MergeError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let bad = || MergeError::BadIndexLine {
            path: path.to_path_buf(),
            line: n + 1,
        };
        let mut value: serde_json::Value = serde_json::from_str(&line).map_err(|_| bad())?;
        let object = value.as_object_mut().ok_or_else(bad)?;
        let shard = object
            .get("shard")
            .and_then(|s| s.as_str())
            .map(|s| format!("{output}/{s}"));
        if let Some(shard) = shard {
            object.insert("shard".into(), shard.into());
        }
        object.insert("input".into(), input.into());
        let mut text = serde_json::to_vec(&value).map_err(|_| bad())?;
        text.push(b'\n');
        to.write_all(&text).map_err(|source| MergeError::Write {
            path: to.partial_path().to_path_buf(),
            source,
        })?;
    }
    Ok(())
}
