//! Reading what `shard-write` wrote: a folder's `manifest.json`, its shards checked against
//! the manifest's sizes and SHA-256, and each shard's files grouped into samples by key the
//! way WebDataset groups them (the name up to the first dot of its last path component).

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use super::shard::{FORMAT, MANIFEST_NAME, ShardManifest};

/// The largest file inside a shard that is read (a view or its record).
pub const MAX_ENTRY_BYTES: u64 = 64 << 20;

#[derive(Debug, thiserror::Error)]
pub enum ShardReadError {
    #[error("could not {action} {}: {source}", path.display())]
    Io {
        action: &'static str,
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: not a shard manifest: {source}", path.display())]
    Manifest {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{}: format `{found}`, expected `{FORMAT}`", path.display())]
    Format { path: PathBuf, found: String },
    #[error("{}: shard name `{name}` leaves the folder", manifest.display())]
    ShardName { manifest: PathBuf, name: String },
    #[error(
        "{}: {what} is {found}, the manifest says {expected}: the shard changed after it was written",
        path.display()
    )]
    Changed {
        path: PathBuf,
        what: &'static str,
        found: String,
        expected: String,
    },
    #[error("{}: entry `{entry}` is {bytes} bytes, over the {limit}-byte limit", shard.display())]
    EntryTooLarge {
        shard: PathBuf,
        entry: String,
        bytes: u64,
        limit: u64,
    },
}

/// A shard folder's manifest, with the SHA-256 of the manifest file itself (which names the
/// run's output as a whole: every shard's hash is inside it).
#[derive(Debug, Clone)]
pub struct ShardFolder {
    pub dir: PathBuf,
    pub manifest: ShardManifest,
    pub manifest_sha256: String,
}

/// One sample's files, by extension (`"jpg"`, `"json"`, `"mask.png"`, ...).
#[derive(Debug, Default, Clone)]
pub struct SampleFiles {
    pub key: String,
    pub files: BTreeMap<String, Vec<u8>>,
}

fn io<'a>(
    action: &'static str,
    path: &'a Path,
) -> impl FnOnce(std::io::Error) -> ShardReadError + 'a {
    move |source| ShardReadError::Io {
        action,
        path: path.to_path_buf(),
        source,
    }
}

impl ShardFolder {
    /// Reads and checks `dir/manifest.json`.
    pub fn open(dir: &Path) -> Result<ShardFolder, ShardReadError> {
        let path = dir.join(MANIFEST_NAME);
        let bytes = std::fs::read(&path).map_err(io("read", &path))?;
        let manifest: ShardManifest =
            serde_json::from_slice(&bytes).map_err(|source| ShardReadError::Manifest {
                path: path.clone(),
                source,
            })?;
        if manifest.format != FORMAT {
            return Err(ShardReadError::Format {
                path,
                found: manifest.format,
            });
        }
        for shard in &manifest.shards {
            let name = Path::new(&shard.name);
            if name.is_absolute() || name.components().any(|c| c.as_os_str() == "..") {
                return Err(ShardReadError::ShardName {
                    manifest: path,
                    name: shard.name.clone(),
                });
            }
        }
        Ok(ShardFolder {
            dir: dir.to_path_buf(),
            manifest,
            manifest_sha256: crate::output::hex(&Sha256::digest(&bytes)),
        })
    }

    /// Whether `dir` holds a shard manifest (of any format).
    pub fn is_shard_folder(dir: &Path) -> bool {
        dir.join(MANIFEST_NAME).is_file()
    }

    /// Calls `f` with every sample of every shard, in manifest order, after checking each
    /// shard's size and SHA-256 against the manifest.
    pub fn for_each_sample<E: From<ShardReadError>>(
        &self,
        mut f: impl FnMut(&Path, SampleFiles) -> Result<(), E>,
    ) -> Result<(), E> {
        for entry in &self.manifest.shards {
            let path = self.dir.join(&entry.name);
            let bytes = std::fs::read(&path).map_err(io("read", &path))?;
            if bytes.len() as u64 != entry.bytes {
                return Err(ShardReadError::Changed {
                    path,
                    what: "its size",
                    found: bytes.len().to_string(),
                    expected: entry.bytes.to_string(),
                }
                .into());
            }
            let sha = crate::output::hex(&Sha256::digest(&bytes));
            if sha != entry.sha256 {
                return Err(ShardReadError::Changed {
                    path,
                    what: "its SHA-256",
                    found: sha,
                    expected: entry.sha256.clone(),
                }
                .into());
            }
            read_samples(&path, &bytes, &mut f)?;
        }
        Ok(())
    }
}

/// Groups consecutive tar entries with the same key into one sample (shard-write writes a
/// sample's files together, as WebDataset expects).
fn read_samples<E: From<ShardReadError>>(
    shard: &Path,
    bytes: &[u8],
    f: &mut impl FnMut(&Path, SampleFiles) -> Result<(), E>,
) -> Result<(), E> {
    let tar_err = io("read tar", shard);
    let mut archive = tar::Archive::new(bytes);
    let mut current = SampleFiles::default();
    for entry in archive.entries().map_err(tar_err)? {
        let mut entry = entry.map_err(io("read tar", shard))?;
        if entry.header().entry_type() != tar::EntryType::Regular {
            continue;
        }
        let name = entry
            .path()
            .map_err(io("read tar entry name in", shard))?
            .to_string_lossy()
            .into_owned();
        let base_start = name.rfind('/').map_or(0, |i| i + 1);
        let Some(dot) = name[base_start..].find('.').map(|d| base_start + d) else {
            continue;
        };
        let (key, extension) = (&name[..dot], &name[dot + 1..]);
        let mut data = Vec::new();
        let read = entry
            .by_ref()
            .take(MAX_ENTRY_BYTES + 1)
            .read_to_end(&mut data)
            .map_err(io("read tar entry of", shard))?;
        if read as u64 > MAX_ENTRY_BYTES {
            return Err(ShardReadError::EntryTooLarge {
                shard: shard.to_path_buf(),
                entry: name.clone(),
                bytes: read as u64,
                limit: MAX_ENTRY_BYTES,
            }
            .into());
        }
        if key != current.key && !current.files.is_empty() {
            f(shard, std::mem::take(&mut current))?;
        }
        current.key = key.to_owned();
        current.files.insert(extension.to_owned(), data);
    }
    if !current.files.is_empty() {
        f(shard, current)?;
    }
    Ok(())
}
