//! WebDataset shard writer: owns shard naming, the deterministic tar layout, `index.jsonl`,
//! `manifest.json`, and the `.partial` + rename lifecycle of every file it creates.
//!
//! Layout of an output directory after [`ShardWriter::commit`]:
//!
//! ```text
//! shard-000000.tar   samples 0..n        (ustar, entries `{key}.{ext}` in write order)
//! shard-000001.tar   ...
//! index.jsonl        one line per sample: {"key":..,"shard":..,<index_entry fields>}
//! manifest.json      ShardManifest, pretty JSON, written last
//! ```
//!
//! `manifest.json` is written last, so its presence is the marker of a complete run; every
//! other file only ever appears under its final name once it is complete.

use std::collections::HashSet;
use std::fs;
use std::io::{self, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::output::{Closed, FolderKind, OutputError, PartialFile};

/// Name of the manifest of a committed run.
pub const MANIFEST_NAME: &str = "manifest.json";
/// Name of the per-sample index of a committed run.
pub const INDEX_NAME: &str = "index.jsonl";
pub use crate::output::PARTIAL_SUFFIX;
/// Value of [`ShardManifest::format`].
pub const FORMAT: &str = "webdataset";
/// A ustar header holds a name of at most 100 bytes without a `/` to split at; names that
/// long would need GNU or pax extensions, which are exactly what makes tars non-portable.
pub const MAX_ENTRY_NAME_BYTES: usize = 100;

/// Where and how to write shards.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ShardOptions {
    /// Output directory; created if missing.
    pub dir: PathBuf,
    /// Shard file prefix, `[A-Za-z0-9_-]`, usually `"shard"`.
    pub prefix: String,
    /// Samples per shard (at least 1); the last shard may hold fewer.
    pub samples_per_shard: usize,
}

impl ShardOptions {
    /// Options with the conventional `"shard"` prefix.
    pub fn new(dir: impl Into<PathBuf>, samples_per_shard: usize) -> Self {
        Self {
            dir: dir.into(),
            prefix: "shard".to_owned(),
            samples_per_shard,
        }
    }
}

/// One training sample: a key (no dots, no slashes: WebDataset splits the file name at the
/// first dot) and its files.
#[derive(Debug, Clone, PartialEq)]
pub struct ShardSample {
    /// `[A-Za-z0-9_-]+`, unique within the run.
    pub key: String,
    /// `(extension, bytes)`, e.g. `("jpg", ..)`, `("json", ..)`, `("a.jpg", ..)`; written in
    /// this order as `{key}.{extension}`.
    pub files: Vec<(String, Vec<u8>)>,
    /// A JSON object (or null for none) whose fields follow `key` and `shard` in this
    /// sample's `index.jsonl` line.
    pub index_entry: serde_json::Value,
}

/// A shard folder a previous run wrote, the one kind of folder `shard-write` replaces.
pub const SHARD_FOLDER: FolderKind = FolderKind {
    what: "a shard folder of a previous run (it has no manifest.json)",
    is_ours: is_shard_folder,
};

/// Whether `path` is a folder with a committed `manifest.json`.
pub fn is_shard_folder(path: &Path) -> bool {
    path.is_dir() && path.join(MANIFEST_NAME).is_file()
}

/// What a run wrote; serialised as `manifest.json` (or `manifest.json.partial`).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct ShardManifest {
    /// Always `"webdataset"`.
    pub format: String,
    /// Samples over all shards.
    pub samples: u64,
    /// Shards in order; names are relative to the manifest's directory.
    pub shards: Vec<ShardEntry>,
    /// The `index.jsonl` file (`index.jsonl.partial` in an interrupted run's manifest).
    pub index: FileEntry,
    /// Caller-supplied metadata, stored as given.
    pub extra: serde_json::Value,
}

/// One shard file.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Eq)]
pub struct ShardEntry {
    pub name: String,
    pub samples: u64,
    pub bytes: u64,
    /// Lower-case hex SHA-256 of the whole file.
    pub sha256: String,
}

/// One non-shard file.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Eq)]
pub struct FileEntry {
    pub name: String,
    pub bytes: u64,
    /// Lower-case hex SHA-256 of the whole file.
    pub sha256: String,
}

/// Why a shard run could not go on.
#[derive(Debug, thiserror::Error)]
pub enum ShardError {
    #[error("could not {action} {path}: {source}")]
    Io {
        action: &'static str,
        path: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error(
        "{path} already exists: the directory holds a committed shard run; refusing to mix runs (choose another directory or remove it)"
    )]
    ManifestExists { path: PathBuf },
    #[error(
        "{path} already exists: the directory holds an interrupted shard run; refusing to mix runs (choose another directory or remove it)"
    )]
    InterruptedRunExists { path: PathBuf },
    #[error(
        "{path} already exists: another run is writing here or left this file behind; refusing to overwrite it"
    )]
    FileExists { path: PathBuf },
    #[error("invalid shard option {field} = {value:?}: expected {expected}")]
    InvalidOptions {
        field: &'static str,
        value: String,
        expected: &'static str,
    },
    #[error("invalid sample key {key:?}: {reason}")]
    InvalidKey { key: String, reason: &'static str },
    #[error("duplicate sample key {key:?}: keys must be unique within a run")]
    DuplicateKey { key: String },
    #[error("sample {key:?} has no files: expected at least one (extension, bytes) pair")]
    EmptySample { key: String },
    #[error("sample {key:?} has invalid file extension {extension:?}: {reason}")]
    InvalidExtension {
        key: String,
        extension: String,
        reason: &'static str,
    },
    #[error("sample {key:?} has extension {extension:?} twice")]
    DuplicateExtension { key: String, extension: String },
    #[error(
        "tar entry name {name:?} of sample {key:?} is {bytes} bytes: ustar allows at most {max}"
    )]
    NameTooLong {
        key: String,
        name: String,
        bytes: usize,
        max: usize,
    },
    #[error("index entry of sample {key:?} is {found}: expected a JSON object or null")]
    IndexEntryNotObject { key: String, found: &'static str },
    #[error(
        "index entry of sample {key:?} has field {field:?}, which the writer sets itself (\"key\" and \"shard\" are reserved)"
    )]
    ReservedIndexField { key: String, field: String },
    #[error("could not serialise {what}: {source}")]
    Json {
        what: &'static str,
        #[source]
        source: serde_json::Error,
    },
    #[error("the shard writer stopped after an earlier failure ({reason}); only abort is possible")]
    Poisoned { reason: String },
}

fn io_err<'a>(action: &'static str, path: &'a Path) -> impl FnOnce(io::Error) -> ShardError + 'a {
    move |source| ShardError::Io {
        action,
        path: path.to_path_buf(),
        source,
    }
}

impl From<OutputError> for ShardError {
    fn from(error: OutputError) -> Self {
        match error {
            OutputError::Exists { path } | OutputError::NotOurs { path, .. } => {
                ShardError::FileExists { path }
            }
            OutputError::Io {
                action,
                path,
                source,
            } => ShardError::Io {
                action,
                path,
                source,
            },
        }
    }
}

fn is_name_char(c: char) -> bool {
    c.is_ascii_alphanumeric() || c == '_' || c == '-'
}

fn validate_key(key: &str) -> Result<(), ShardError> {
    let reason = if key.is_empty() {
        "it is empty"
    } else if key.contains('.') {
        "it contains '.', where WebDataset splits key from extension"
    } else if key.contains('/') || key.contains('\\') {
        "it contains a path separator"
    } else if !key.chars().all(is_name_char) {
        "expected only [A-Za-z0-9_-]"
    } else {
        return Ok(());
    };
    Err(ShardError::InvalidKey {
        key: key.to_owned(),
        reason,
    })
}

fn validate_extension(key: &str, extension: &str) -> Result<(), ShardError> {
    let reason = if extension.is_empty() {
        "it is empty"
    } else if extension.starts_with('.') || extension.ends_with('.') || extension.contains("..") {
        "expected dot-separated non-empty parts such as \"jpg\" or \"a.jpg\""
    } else if !extension.chars().all(|c| is_name_char(c) || c == '.') {
        "expected only [A-Za-z0-9_.-]"
    } else {
        return Ok(());
    };
    Err(ShardError::InvalidExtension {
        key: key.to_owned(),
        extension: extension.to_owned(),
        reason,
    })
}

fn json_kind(value: &serde_json::Value) -> &'static str {
    match value {
        serde_json::Value::Null => "null",
        serde_json::Value::Bool(_) => "a boolean",
        serde_json::Value::Number(_) => "a number",
        serde_json::Value::String(_) => "a string",
        serde_json::Value::Array(_) => "an array",
        serde_json::Value::Object(_) => "an object",
    }
}

fn to_json<T: Serialize + ?Sized>(value: &T, what: &'static str) -> Result<String, ShardError> {
    serde_json::to_string(value).map_err(|source| ShardError::Json { what, source })
}

/// Builds the `index.jsonl` line by hand so that `key` and `shard` come first whatever
/// map ordering serde_json was built with.
fn index_line(key: &str, shard: &str, entry: &serde_json::Value) -> Result<String, ShardError> {
    let fields = match entry {
        serde_json::Value::Null => None,
        serde_json::Value::Object(map) => Some(map),
        other => {
            return Err(ShardError::IndexEntryNotObject {
                key: key.to_owned(),
                found: json_kind(other),
            });
        }
    };
    let mut line = format!(
        "{{\"key\":{},\"shard\":{}",
        to_json(key, "sample key")?,
        to_json(shard, "shard name")?
    );
    for (field, value) in fields.into_iter().flatten() {
        if field == "key" || field == "shard" {
            return Err(ShardError::ReservedIndexField {
                key: key.to_owned(),
                field: field.clone(),
            });
        }
        line.push(',');
        line.push_str(&to_json(field, "index entry field name")?);
        line.push(':');
        line.push_str(&to_json(value, "index entry value")?);
    }
    line.push_str("}\n");
    Ok(line)
}

/// A ustar header that depends only on the entry's name and size, so equal samples give
/// byte-identical shards.
fn entry_header(name: &str, size: u64) -> io::Result<tar::Header> {
    let mut header = tar::Header::new_ustar();
    header.set_path(name)?;
    header.set_size(size);
    header.set_mode(0o644);
    header.set_mtime(0);
    header.set_uid(0);
    header.set_gid(0);
    header.set_username("")?;
    header.set_groupname("")?;
    header.set_device_major(0)?;
    header.set_device_minor(0)?;
    header.set_entry_type(tar::EntryType::Regular);
    header.set_cksum();
    Ok(header)
}

struct OpenShard {
    /// Final name, e.g. `shard-000002.tar`.
    name: String,
    partial: PathBuf,
    builder: tar::Builder<PartialFile>,
    samples: u64,
}

/// Streams samples into WebDataset tar shards. See the module docs for the layout.
///
/// Dropping a writer without [`commit`](Self::commit), [`finish_partial`](Self::finish_partial)
/// or [`abort`](Self::abort) aborts it: a run that did not finish leaves no output behind.
pub struct ShardWriter {
    options: ShardOptions,
    /// Whether `create` made the directory, so that abort may remove it again.
    created_dir: bool,
    current: Option<OpenShard>,
    completed: Vec<ShardEntry>,
    /// Every file this writer created that currently exists, under its current name.
    created: Vec<PathBuf>,
    index: Option<PartialFile>,
    index_partial: PathBuf,
    keys: HashSet<String>,
    samples: u64,
    /// Set by a failed I/O step; the on-disk state is then unknown, so only abort is allowed.
    poisoned: Option<String>,
    finished: bool,
}

impl ShardWriter {
    /// Creates the directory if needed and starts a run. Fails if the directory already holds
    /// a committed (`manifest.json`) or interrupted (`manifest.json.partial`) run, or a file
    /// this run would create.
    pub fn create(options: ShardOptions) -> Result<Self, ShardError> {
        if options.samples_per_shard == 0 {
            return Err(ShardError::InvalidOptions {
                field: "samples_per_shard",
                value: "0".to_owned(),
                expected: "at least 1",
            });
        }
        if options.prefix.is_empty() || !options.prefix.chars().all(is_name_char) {
            return Err(ShardError::InvalidOptions {
                field: "prefix",
                value: options.prefix.clone(),
                expected: "a non-empty name of [A-Za-z0-9_-]",
            });
        }
        let dir = &options.dir;
        let existed = dir.exists();
        fs::create_dir_all(dir).map_err(io_err("create directory", dir))?;
        if !dir.is_dir() {
            return Err(ShardError::Io {
                action: "use as a directory",
                path: dir.clone(),
                source: io::Error::other("not a directory"),
            });
        }
        let manifest = dir.join(MANIFEST_NAME);
        if manifest.exists() {
            return Err(ShardError::ManifestExists { path: manifest });
        }
        let manifest_partial = crate::output::partial_path(&manifest);
        if manifest_partial.exists() {
            return Err(ShardError::InterruptedRunExists {
                path: manifest_partial,
            });
        }
        let index_final = dir.join(INDEX_NAME);
        if index_final.exists() {
            return Err(ShardError::FileExists { path: index_final });
        }
        let index_file = PartialFile::create_new(&index_final)?;
        let index_partial = index_file.partial_path().to_path_buf();
        Ok(Self {
            created_dir: !existed,
            current: None,
            completed: Vec::new(),
            created: vec![index_partial.clone()],
            index: Some(index_file),
            index_partial,
            keys: HashSet::new(),
            samples: 0,
            poisoned: None,
            finished: false,
            options,
        })
    }

    /// Samples written so far.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// Appends one sample to the current shard, starting a shard if none is open and
    /// publishing it under its final name once it holds `samples_per_shard` samples.
    ///
    /// Validation errors (key, extensions, index entry) leave the writer usable; an I/O
    /// error poisons it.
    pub fn write(&mut self, sample: &ShardSample) -> Result<(), ShardError> {
        self.check_usable()?;
        let key = sample.key.as_str();
        validate_key(key)?;
        if self.keys.contains(key) {
            return Err(ShardError::DuplicateKey {
                key: key.to_owned(),
            });
        }
        if sample.files.is_empty() {
            return Err(ShardError::EmptySample {
                key: key.to_owned(),
            });
        }
        let mut names = Vec::with_capacity(sample.files.len());
        for (extension, _) in &sample.files {
            validate_extension(key, extension)?;
            let name = format!("{key}.{extension}");
            if names.contains(&name) {
                return Err(ShardError::DuplicateExtension {
                    key: key.to_owned(),
                    extension: extension.clone(),
                });
            }
            if name.len() > MAX_ENTRY_NAME_BYTES {
                return Err(ShardError::NameTooLong {
                    key: key.to_owned(),
                    bytes: name.len(),
                    name,
                    max: MAX_ENTRY_NAME_BYTES,
                });
            }
            names.push(name);
        }
        let shard_name = match &self.current {
            Some(open) => open.name.clone(),
            None => self.shard_name(self.completed.len()),
        };
        let line = index_line(key, &shard_name, &sample.index_entry)?;

        // Everything was validated; from here a failure leaves unknown bytes on disk.
        let result = self.write_validated(&names, sample, &line);
        if let Err(error) = &result {
            self.poisoned = Some(error.to_string());
        } else {
            self.keys.insert(key.to_owned());
            self.samples += 1;
        }
        result
    }

    fn write_validated(
        &mut self,
        names: &[String],
        sample: &ShardSample,
        line: &str,
    ) -> Result<(), ShardError> {
        if self.current.is_none() {
            self.current = Some(self.open_shard()?);
        }
        let dir = self.options.dir.clone();
        let Some(open) = self.current.as_mut() else {
            // Invariant: just opened above.
            return Err(ShardError::Poisoned {
                reason: "no open shard".to_owned(),
            });
        };
        for (name, (_, data)) in names.iter().zip(&sample.files) {
            let header =
                entry_header(name, data.len() as u64).map_err(|source| ShardError::Io {
                    action: "build tar header for",
                    path: dir.join(name),
                    source,
                })?;
            open.builder
                .append(&header, data.as_slice())
                .map_err(io_err("write", &open.partial))?;
        }
        open.samples += 1;
        let full = open.samples >= self.options.samples_per_shard as u64;
        match self.index.as_mut() {
            Some(index) => index
                .write_all(line.as_bytes())
                .map_err(io_err("write", &self.index_partial))?,
            None => {
                return Err(ShardError::Poisoned {
                    reason: "index already closed".to_owned(),
                });
            }
        }
        if full {
            self.close_current(true)?;
        }
        Ok(())
    }

    /// Finishes the last shard, then writes `index.jsonl` and finally `manifest.json`.
    /// On error everything this writer created is removed.
    pub fn commit(
        mut self,
        manifest_extra: serde_json::Value,
    ) -> Result<ShardManifest, ShardError> {
        self.check_usable()?;
        self.close_current(true)?;
        let index = self.close_index(true)?;
        let manifest = self.manifest(index, manifest_extra);
        self.write_manifest(&manifest, true)?;
        self.finished = true;
        Ok(manifest)
    }

    /// For an interrupted run: closes the current shard but keeps its `.partial` name, keeps
    /// `index.jsonl.partial`, and writes `manifest.json.partial` naming the files as they lie
    /// on disk. Index lines name each shard by its final name. Shards already complete keep
    /// their final names.
    pub fn finish_partial(
        mut self,
        manifest_extra: serde_json::Value,
    ) -> Result<ShardManifest, ShardError> {
        self.check_usable()?;
        self.close_current(false)?;
        let index = self.close_index(false)?;
        let manifest = self.manifest(index, manifest_extra);
        self.write_manifest(&manifest, false)?;
        self.finished = true;
        Ok(manifest)
    }

    /// For a failed run: removes every file this writer created, complete shards included,
    /// and the directory if `create` made it and it is now empty.
    pub fn abort(mut self) -> Result<(), ShardError> {
        self.remove_created()
    }

    fn check_usable(&self) -> Result<(), ShardError> {
        match &self.poisoned {
            Some(reason) => Err(ShardError::Poisoned {
                reason: reason.clone(),
            }),
            None => Ok(()),
        }
    }

    fn shard_name(&self, number: usize) -> String {
        format!("{}-{number:06}.tar", self.options.prefix)
    }

    fn open_shard(&mut self) -> Result<OpenShard, ShardError> {
        let name = self.shard_name(self.completed.len());
        let final_path = self.options.dir.join(&name);
        if final_path.exists() {
            return Err(ShardError::FileExists { path: final_path });
        }
        let file = PartialFile::create_new(&final_path)?;
        let partial = file.partial_path().to_path_buf();
        self.created.push(partial.clone());
        let mut builder = tar::Builder::new(file);
        // Only `append` with our own headers is used, but keep the builder from ever
        // following or reading anything from the file system.
        builder.mode(tar::HeaderMode::Deterministic);
        builder.follow_symlinks(false);
        Ok(OpenShard {
            name,
            partial,
            builder,
            samples: 0,
        })
    }

    /// Writes the tar trailer and records the shard; renames it to its final name if
    /// `publish`. Does nothing when no shard is open.
    fn close_current(&mut self, publish: bool) -> Result<(), ShardError> {
        let Some(open) = self.current.take() else {
            return Ok(());
        };
        let OpenShard {
            name,
            partial,
            builder,
            samples,
        } = open;
        let file = builder.into_inner().map_err(io_err("finish", &partial))?;
        let closed = self.close_file(file, publish)?;
        let name = if publish {
            name
        } else {
            format!("{name}{PARTIAL_SUFFIX}")
        };
        self.completed.push(ShardEntry {
            name,
            samples,
            bytes: closed.bytes,
            sha256: closed.digest()?,
        });
        Ok(())
    }

    fn close_index(&mut self, publish: bool) -> Result<FileEntry, ShardError> {
        let Some(writer) = self.index.take() else {
            return Err(ShardError::Poisoned {
                reason: "index already closed".to_owned(),
            });
        };
        let closed = self.close_file(writer, publish)?;
        let name = if publish {
            INDEX_NAME.to_owned()
        } else {
            format!("{INDEX_NAME}{PARTIAL_SUFFIX}")
        };
        Ok(FileEntry {
            name,
            bytes: closed.bytes,
            sha256: closed.digest()?,
        })
    }

    /// Closes a file this writer created: renamed to its final name if `publish` (refusing
    /// to replace a file someone else made), else kept as `.partial`; `created` follows it.
    fn close_file(&mut self, file: PartialFile, publish: bool) -> Result<Closed, ShardError> {
        let partial = file.partial_path().to_path_buf();
        let closed = if publish {
            file.commit()?
        } else {
            file.keep_partial()?
        };
        for path in &mut self.created {
            if *path == partial {
                *path = closed.path.clone();
            }
        }
        Ok(closed)
    }

    fn manifest(&self, index: FileEntry, extra: serde_json::Value) -> ShardManifest {
        ShardManifest {
            format: FORMAT.to_owned(),
            samples: self.samples,
            shards: self.completed.clone(),
            index,
            extra,
        }
    }

    /// Writes `manifest.json.partial`, and renames it to `manifest.json` if `publish`, so that
    /// `manifest.json` is never seen half written.
    fn write_manifest(
        &mut self,
        manifest: &ShardManifest,
        publish: bool,
    ) -> Result<(), ShardError> {
        let mut text = serde_json::to_vec_pretty(manifest).map_err(|source| ShardError::Json {
            what: "manifest",
            source,
        })?;
        text.push(b'\n');
        let mut file = PartialFile::create_new(&self.options.dir.join(MANIFEST_NAME))?;
        let partial = file.partial_path().to_path_buf();
        self.created.push(partial.clone());
        file.write_all(&text).map_err(io_err("write", &partial))?;
        self.close_file(file, publish)?;
        Ok(())
    }

    fn remove_created(&mut self) -> Result<(), ShardError> {
        self.finished = true;
        // Close handles first; what they flush is deleted right after.
        self.current = None;
        self.index = None;
        let mut first_error = None;
        for path in std::mem::take(&mut self.created) {
            match fs::remove_file(&path) {
                Ok(()) => {}
                Err(e) if e.kind() == io::ErrorKind::NotFound => {}
                Err(source) => {
                    first_error.get_or_insert(ShardError::Io {
                        action: "remove",
                        path,
                        source,
                    });
                }
            }
        }
        if self.created_dir {
            // Fails harmlessly if someone else put files there meanwhile; theirs stay.
            let _ = fs::remove_dir(&self.options.dir);
        }
        match first_error {
            Some(error) => Err(error),
            None => Ok(()),
        }
    }
}

impl Drop for ShardWriter {
    fn drop(&mut self) {
        if !self.finished {
            // Errors cannot be reported from drop; abort is the explicit form that reports them.
            let _ = self.remove_created();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;
    use std::fs::File;

    fn sample(i: usize) -> ShardSample {
        let key = format!("log-{i:06}-s0");
        let meta =
            json!({"key": key, "frame": i, "label": {"translation": [i as f64 * 0.01, 0.0, 0.0]}});
        ShardSample {
            key: key.clone(),
            files: vec![
                ("jpg".to_owned(), vec![i as u8; 100 + i * 7]),
                ("json".to_owned(), serde_json::to_vec(&meta).unwrap()),
                ("a.jpg".to_owned(), vec![0xAB; i]),
            ],
            index_entry: json!({"frame": i, "kind": "real"}),
        }
    }

    fn write_run(dir: &Path, n: usize, per: usize) -> ShardManifest {
        let mut writer = ShardWriter::create(ShardOptions::new(dir, per)).unwrap();
        for i in 0..n {
            writer.write(&sample(i)).unwrap();
        }
        writer.commit(json!({"run": "test"})).unwrap()
    }

    fn files_in(dir: &Path) -> Vec<String> {
        let mut names: Vec<String> = fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        names.sort();
        names
    }

    /// Independent of the writer's streaming hasher: digest of the file as read back.
    fn sha256_file(path: &Path) -> String {
        use sha2::{Digest, Sha256};
        let data = fs::read(path).unwrap();
        crate::output::hex(&Sha256::digest(&data))
    }

    #[test]
    fn writes_three_shards_with_index_and_manifest() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("out");
        let manifest = write_run(&dir, 25, 10);

        assert_eq!(
            files_in(&dir),
            [
                "index.jsonl",
                "manifest.json",
                "shard-000000.tar",
                "shard-000001.tar",
                "shard-000002.tar"
            ]
        );
        assert_eq!(manifest.format, "webdataset");
        assert_eq!(manifest.samples, 25);
        let counts: Vec<u64> = manifest.shards.iter().map(|s| s.samples).collect();
        assert_eq!(counts, [10, 10, 5]);
        for shard in &manifest.shards {
            let path = dir.join(&shard.name);
            assert_eq!(fs::metadata(&path).unwrap().len(), shard.bytes);
            assert_eq!(sha256_file(&path), shard.sha256);
        }
        assert_eq!(sha256_file(&dir.join("index.jsonl")), manifest.index.sha256);
        assert_eq!(manifest.extra, json!({"run": "test"}));

        let on_disk: ShardManifest =
            serde_json::from_slice(&fs::read(dir.join("manifest.json")).unwrap()).unwrap();
        assert_eq!(on_disk, manifest);
        let text = fs::read_to_string(dir.join("manifest.json")).unwrap();
        assert!(
            !text.contains(&*tmp.path().to_string_lossy()),
            "no absolute paths"
        );

        let index = fs::read_to_string(dir.join("index.jsonl")).unwrap();
        let lines: Vec<&str> = index.lines().collect();
        assert_eq!(lines.len(), 25);
        assert!(lines[0].starts_with(r#"{"key":"log-000000-s0","shard":"shard-000000.tar""#));
        for (i, line) in lines.iter().enumerate() {
            let v: serde_json::Value = serde_json::from_str(line).unwrap();
            assert_eq!(v["key"], format!("log-{i:06}-s0"));
            assert_eq!(v["shard"], format!("shard-{:06}.tar", i / 10));
            assert_eq!(v["frame"], i);
            assert_eq!(v["kind"], "real");
        }
    }

    #[test]
    fn tar_entries_are_ordered_ustar_and_deterministic() {
        let tmp = tempfile::tempdir().unwrap();
        write_run(tmp.path(), 3, 10);
        let file = File::open(tmp.path().join("shard-000000.tar")).unwrap();
        let mut archive = tar::Archive::new(file);
        let mut names = Vec::new();
        for entry in archive.entries().unwrap() {
            let entry = entry.unwrap();
            let header = entry.header();
            assert!(header.as_ustar().is_some(), "ustar header");
            assert_eq!(header.mtime().unwrap(), 0);
            assert_eq!(header.uid().unwrap(), 0);
            assert_eq!(header.gid().unwrap(), 0);
            assert_eq!(header.mode().unwrap(), 0o644);
            assert_eq!(header.username().unwrap(), Some(""));
            assert_eq!(header.groupname().unwrap(), Some(""));
            assert_eq!(header.entry_type(), tar::EntryType::Regular);
            names.push(entry.path().unwrap().to_string_lossy().into_owned());
        }
        assert_eq!(
            names[..4],
            [
                "log-000000-s0.jpg",
                "log-000000-s0.json",
                "log-000000-s0.a.jpg",
                "log-000001-s0.jpg"
            ]
        );
        assert_eq!(names.len(), 9);
    }

    #[test]
    fn two_runs_are_byte_identical() {
        let a = tempfile::tempdir().unwrap();
        let b = tempfile::tempdir().unwrap();
        let ma = write_run(a.path(), 25, 10);
        let mb = write_run(&b.path().join("nested/dir"), 25, 10);
        assert_eq!(ma, mb);
        let bdir = b.path().join("nested/dir");
        for name in files_in(a.path()) {
            assert_eq!(
                fs::read(a.path().join(&name)).unwrap(),
                fs::read(bdir.join(&name)).unwrap(),
                "{name} differs"
            );
        }
    }

    #[test]
    fn key_validation_names_the_key() {
        let tmp = tempfile::tempdir().unwrap();
        let mut writer = ShardWriter::create(ShardOptions::new(tmp.path(), 10)).unwrap();
        for bad in ["", "a.b", "a/b", "ä", "a b"] {
            let mut s = sample(0);
            s.key = bad.to_owned();
            let err = writer.write(&s).unwrap_err();
            assert!(
                matches!(&err, ShardError::InvalidKey { key, .. } if key == bad),
                "{err}"
            );
            assert!(err.to_string().contains(&format!("{bad:?}")));
        }
        writer.write(&sample(1)).unwrap();
        let err = writer.write(&sample(1)).unwrap_err();
        assert!(matches!(&err, ShardError::DuplicateKey { key } if key == "log-000001-s0"));
        assert!(err.to_string().contains("log-000001-s0"));

        let mut s = sample(2);
        s.files.push(("jpg".to_owned(), vec![]));
        assert!(matches!(
            writer.write(&s),
            Err(ShardError::DuplicateExtension { .. })
        ));
        let mut s = sample(2);
        s.files[0].0 = ".jpg".to_owned();
        assert!(matches!(
            writer.write(&s),
            Err(ShardError::InvalidExtension { .. })
        ));
        let mut s = sample(2);
        s.files.clear();
        assert!(matches!(
            writer.write(&s),
            Err(ShardError::EmptySample { .. })
        ));
        let mut s = sample(2);
        s.key = "k".repeat(98);
        assert!(matches!(
            writer.write(&s),
            Err(ShardError::NameTooLong { .. })
        ));
        let mut s = sample(2);
        s.index_entry = json!([1]);
        assert!(matches!(
            writer.write(&s),
            Err(ShardError::IndexEntryNotObject { .. })
        ));
        let mut s = sample(2);
        s.index_entry = json!({"shard": 3});
        assert!(matches!(
            writer.write(&s),
            Err(ShardError::ReservedIndexField { .. })
        ));

        // Validation failures leave the writer usable and write nothing.
        writer.write(&sample(2)).unwrap();
        let manifest = writer.commit(serde_json::Value::Null).unwrap();
        assert_eq!(manifest.samples, 2);
    }

    #[test]
    fn bad_options_are_rejected() {
        let tmp = tempfile::tempdir().unwrap();
        let err = ShardWriter::create(ShardOptions::new(tmp.path(), 0))
            .err()
            .unwrap();
        assert!(matches!(
            err,
            ShardError::InvalidOptions {
                field: "samples_per_shard",
                ..
            }
        ));
        let mut options = ShardOptions::new(tmp.path(), 1);
        options.prefix = "a/b".to_owned();
        assert!(matches!(
            ShardWriter::create(options),
            Err(ShardError::InvalidOptions {
                field: "prefix",
                ..
            })
        ));
    }

    #[test]
    fn abort_removes_everything() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("out");
        let mut writer = ShardWriter::create(ShardOptions::new(&dir, 10)).unwrap();
        for i in 0..25 {
            writer.write(&sample(i)).unwrap();
        }
        assert!(dir.join("shard-000001.tar").exists());
        writer.abort().unwrap();
        assert!(!dir.exists(), "created directory removed too");

        // An existing directory and its foreign files stay.
        fs::create_dir(&dir).unwrap();
        fs::write(dir.join("keep.txt"), b"x").unwrap();
        let mut writer = ShardWriter::create(ShardOptions::new(&dir, 10)).unwrap();
        for i in 0..12 {
            writer.write(&sample(i)).unwrap();
        }
        drop(writer); // drop = abort
        assert_eq!(files_in(&dir), ["keep.txt"]);
    }

    #[test]
    fn finish_partial_keeps_partial_names() {
        let tmp = tempfile::tempdir().unwrap();
        let mut writer = ShardWriter::create(ShardOptions::new(tmp.path(), 10)).unwrap();
        for i in 0..15 {
            writer.write(&sample(i)).unwrap();
        }
        let manifest = writer.finish_partial(json!({"interrupted": true})).unwrap();
        assert_eq!(
            files_in(tmp.path()),
            [
                "index.jsonl.partial",
                "manifest.json.partial",
                "shard-000000.tar",
                "shard-000001.tar.partial"
            ]
        );
        assert_eq!(manifest.samples, 15);
        assert_eq!(manifest.shards[1].name, "shard-000001.tar.partial");
        assert_eq!(manifest.shards[1].samples, 5);
        assert_eq!(manifest.index.name, "index.jsonl.partial");
        let partial = tmp.path().join("shard-000001.tar.partial");
        assert_eq!(sha256_file(&partial), manifest.shards[1].sha256);
        // The partial shard is a complete, readable tar.
        let mut archive = tar::Archive::new(File::open(partial).unwrap());
        assert_eq!(archive.entries().unwrap().count(), 15);
        let on_disk: ShardManifest =
            serde_json::from_slice(&fs::read(tmp.path().join("manifest.json.partial")).unwrap())
                .unwrap();
        assert_eq!(on_disk, manifest);

        // A new run refuses to mix with the interrupted one.
        let err = ShardWriter::create(ShardOptions::new(tmp.path(), 10))
            .err()
            .unwrap();
        assert!(
            matches!(err, ShardError::InterruptedRunExists { .. }),
            "{err}"
        );
    }

    #[test]
    fn refuses_directory_with_manifest() {
        let tmp = tempfile::tempdir().unwrap();
        write_run(tmp.path(), 3, 10);
        let before = files_in(tmp.path());
        let err = ShardWriter::create(ShardOptions::new(tmp.path(), 10))
            .err()
            .unwrap();
        assert!(matches!(err, ShardError::ManifestExists { .. }));
        let message = err.to_string();
        assert!(message.contains("manifest.json") && message.contains("refusing to mix runs"));
        assert_eq!(files_in(tmp.path()), before, "nothing touched");
    }

    #[test]
    fn refuses_to_overwrite_stray_shard() {
        let tmp = tempfile::tempdir().unwrap();
        fs::write(tmp.path().join("shard-000000.tar"), b"old").unwrap();
        let mut writer = ShardWriter::create(ShardOptions::new(tmp.path(), 10)).unwrap();
        let err = writer.write(&sample(0)).unwrap_err();
        assert!(matches!(err, ShardError::FileExists { .. }), "{err}");
        assert!(matches!(
            writer.write(&sample(1)),
            Err(ShardError::Poisoned { .. })
        ));
        writer.abort().unwrap();
        assert_eq!(files_in(tmp.path()), ["shard-000000.tar"]);
        assert_eq!(
            fs::read(tmp.path().join("shard-000000.tar")).unwrap(),
            b"old"
        );
    }

    #[test]
    fn empty_run_commits() {
        let tmp = tempfile::tempdir().unwrap();
        let writer = ShardWriter::create(ShardOptions::new(tmp.path(), 10)).unwrap();
        let manifest = writer.commit(json!({})).unwrap();
        assert_eq!(manifest.samples, 0);
        assert!(manifest.shards.is_empty());
        assert_eq!(manifest.index.bytes, 0);
    }

    #[test]
    fn exact_multiple_leaves_no_empty_shard() {
        let tmp = tempfile::tempdir().unwrap();
        let manifest = write_run(tmp.path(), 20, 10);
        assert_eq!(manifest.shards.len(), 2);
    }
}
