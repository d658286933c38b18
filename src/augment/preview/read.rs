//! Reading a shard folder back: its manifest, the samples' metadata (pass 1, small) and
//! their grouping by source frame; every tar entry bounded in size.

use super::*;

/// The shard files `dir/manifest.json` lists, each checked to lie inside `dir`.
pub(super) fn read_shard_paths(dir: &Path) -> Result<Vec<PathBuf>, PreviewError> {
    let manifest_path = dir.join(MANIFEST_NAME);
    let text = std::fs::read(&manifest_path).map_err(|source| PreviewError::Io {
        action: "read",
        path: manifest_path.clone(),
        source,
    })?;
    let manifest: ShardManifest =
        serde_json::from_slice(&text).map_err(|source| PreviewError::Manifest {
            path: manifest_path.clone(),
            source,
        })?;
    manifest
        .shards
        .iter()
        .map(|s| shard_path(dir, &s.name))
        .collect()
}

impl SampleIndex {
    pub(super) fn read(shards: &[PathBuf]) -> Result<SampleIndex, PreviewError> {
        let mut index = SampleIndex {
            metas: HashMap::new(),
            image_entries: HashMap::new(),
            seen_keys: HashSet::new(),
        };
        for (shard_index, shard) in shards.iter().enumerate() {
            for_each_entry(shard, |key, extension, entry| {
                index.seen_keys.insert(key.to_owned());
                if extension == "json" {
                    let data = read_entry(entry, shard, key, extension, MAX_JSON_BYTES)?;
                    let value: Value =
                        serde_json::from_slice(&data).map_err(|source| PreviewError::Json {
                            shard: shard.clone(),
                            entry: format!("{key}.{extension}"),
                            source,
                        })?;
                    if let Some(meta) = SampleMeta::from_json(&value) {
                        index.metas.insert(key.to_owned(), meta);
                    }
                } else if let Some(rank) = image_rank(extension) {
                    let better = match index.image_entries.get(key) {
                        Some((_, existing)) => image_rank(existing).is_none_or(|r| rank < r),
                        None => true,
                    };
                    if better {
                        index
                            .image_entries
                            .insert(key.to_owned(), (shard_index, extension.to_owned()));
                    }
                }
                Ok(())
            })?;
        }
        Ok(index)
    }

    pub(super) fn samples(&self) -> u64 {
        self.metas.len() as u64
    }

    pub(super) fn skipped(&self) -> u64 {
        (self.seen_keys.len() as u64).saturating_sub(self.samples())
    }
}

/// Real and synthesized views of each (log, frame), in key order.
pub(super) fn group_by_frame(
    metas: &HashMap<String, SampleMeta>,
) -> BTreeMap<(String, u64), Group> {
    let mut groups: BTreeMap<(String, u64), Group> = BTreeMap::new();
    let mut keys: Vec<&String> = metas.keys().collect();
    keys.sort(); // HashMap order must not decide which duplicate real view wins.
    for key in keys {
        // Invariant: `key` was taken from `metas` just above.
        let meta = &metas[key];
        let group = groups.entry((meta.log.clone(), meta.frame)).or_default();
        match meta.kind {
            SampleKind::Real => {
                if group.real.is_none() {
                    group.real = Some(key.clone());
                }
            }
            SampleKind::Synthesized => group
                .synthesized
                .push((meta.sample_index.unwrap_or(u64::MAX), key.clone())),
        }
    }
    groups
}

impl SampleMeta {
    pub(super) fn from_json(value: &Value) -> Option<Self> {
        let kind = match value.get("kind")?.as_str()? {
            "real" => SampleKind::Real,
            "synthesized" => SampleKind::Synthesized,
            _ => return None,
        };
        let translation = value
            .get("label")
            .and_then(|l| l.get("translation"))
            .and_then(Value::as_array)
            .and_then(|a| match a.as_slice() {
                [x, y, z] => Some([x.as_f64()?, y.as_f64()?, z.as_f64()?]),
                _ => None,
            })
            .filter(|t| t.iter().all(|v| v.is_finite()));
        Some(Self {
            log: value.get("log")?.as_str()?.to_owned(),
            frame: value.get("frame")?.as_u64()?,
            kind,
            sample_index: value.get("sample_index").and_then(Value::as_u64),
            translation,
        })
    }
}

/// Shard names come from a file we did not write ourselves; keep reads inside `dir`.
pub(super) fn shard_path(dir: &Path, name: &str) -> Result<PathBuf, PreviewError> {
    let plain = !name.is_empty()
        && name != "."
        && name != ".."
        && !name.contains('/')
        && !name.contains('\\');
    if plain {
        Ok(dir.join(name))
    } else {
        Err(PreviewError::UnsafeShardName {
            name: name.to_owned(),
        })
    }
}

/// Lower is preferred: the plain image extensions over variants such as `a.jpg`.
pub(super) fn image_rank(extension: &str) -> Option<u8> {
    match extension {
        "jpg" | "jpeg" | "png" => Some(0),
        e if e.ends_with(".jpg") || e.ends_with(".jpeg") || e.ends_with(".png") => Some(1),
        _ => None,
    }
}

/// Calls `f(key, extension, entry)` for each regular file in the tar at `shard`, splitting
/// the name at the first dot of its last path component as WebDataset does.
pub(super) fn for_each_entry(
    shard: &Path,
    mut f: impl FnMut(&str, &str, &mut tar::Entry<BufReader<File>>) -> Result<(), PreviewError>,
) -> Result<(), PreviewError> {
    let tar_err = |source| PreviewError::Io {
        action: "read tar",
        path: shard.to_path_buf(),
        source,
    };
    let file = File::open(shard).map_err(|source| PreviewError::Io {
        action: "open",
        path: shard.to_path_buf(),
        source,
    })?;
    let mut archive = tar::Archive::new(BufReader::new(file));
    for entry in archive.entries().map_err(tar_err)? {
        let mut entry = entry.map_err(tar_err)?;
        if entry.header().entry_type() != tar::EntryType::Regular {
            continue;
        }
        let Some(name) = entry
            .path()
            .ok()
            .and_then(|p| p.to_str().map(str::to_owned))
        else {
            continue;
        };
        let base_start = name.rfind('/').map_or(0, |i| i + 1);
        let Some(dot) = name[base_start..].find('.').map(|d| base_start + d) else {
            continue;
        };
        let (key, extension) = (&name[..dot], &name[dot + 1..]);
        f(key, extension, &mut entry)?;
    }
    Ok(())
}

pub(super) fn read_entry(
    entry: &mut impl Read,
    shard: &Path,
    key: &str,
    extension: &str,
    limit: u64,
) -> Result<Vec<u8>, PreviewError> {
    let mut data = Vec::new();
    // Read one byte past the limit to tell "exactly at the limit" from "over it".
    let read = entry
        .take(limit + 1)
        .read_to_end(&mut data)
        .map_err(|source| PreviewError::Io {
            action: "read tar entry of",
            path: shard.to_path_buf(),
            source,
        })?;
    if read as u64 > limit {
        return Err(PreviewError::EntryTooLarge {
            shard: shard.to_path_buf(),
            entry: format!("{key}.{extension}"),
            bytes: read as u64,
            limit,
        });
    }
    Ok(data)
}
