//! The commit cycle of every file dmdflow writes: a file is written as `NAME.partial`,
//! hashed (SHA-256) and counted while it is written, and when the run ends it is renamed to
//! `NAME` (complete), kept as `NAME.partial` (interrupted) or removed (failed). A reader, or
//! a rerun after a kill, sees a whole file under its final name or none.
//!
//! Every writer goes through [`PartialFile`]: the MCAP writer, the shard writer, `frame-log`
//! (through [`OutputFile`]), bulk markers and reports ([`write_atomic`]) and the merge; a
//! file whole under a working name takes its earned one through [`commit_as`].
//! Folders have the same cycle in [`PartialDir`] (`NAME.partial/`): `shard-write`'s shard
//! folder, `lerobot-write`'s dataset and the bulk merge's `lerobot/`.

use std::fs::{File, OpenOptions};
use std::io::{self, BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use serde::Serialize;
use sha2::{Digest, Sha256};

/// Suffix of files that are still being written, or were left by an interrupted run.
pub const PARTIAL_SUFFIX: &str = ".partial";

/// How a run ended, told to every node so outputs are committed only for complete runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Outcome {
    /// Every input ended and every node flushed: commit outputs under their final names.
    Complete,
    /// Stopped by the user: keep what was written under a name that says it is partial.
    Interrupted,
    /// A node failed: remove partial outputs.
    Failed,
}

/// A file an operator left behind, for the end-of-run report.
#[derive(Debug, Clone, Serialize)]
pub struct Written {
    pub path: PathBuf,
    pub items: u64,
    pub bytes: u64,
    /// False where the file holds a partial run (interrupted).
    pub complete: bool,
}

/// Why a file could not be written, kept or removed.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("could not {action} {}: {source}", path.display())]
    Io {
        action: &'static str,
        path: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error("{} already exists: refusing to replace a file this run did not make", path.display())]
    Exists { path: PathBuf },
    #[error("{} exists and is not {what}: refusing to replace it", path.display())]
    NotOurs { path: PathBuf, what: &'static str },
}

impl OutputError {
    /// The file the error is about.
    pub fn path(&self) -> &Path {
        match self {
            OutputError::Io { path, .. }
            | OutputError::Exists { path }
            | OutputError::NotOurs { path, .. } => path,
        }
    }
}

fn io_error<'a>(
    action: &'static str,
    path: &'a Path,
) -> impl FnOnce(io::Error) -> OutputError + 'a {
    move |source| OutputError::Io {
        action,
        path: path.to_path_buf(),
        source,
    }
}

/// `PATH.partial`: where `PATH` is written until it is complete.
pub fn partial_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(PARTIAL_SUFFIX);
    path.with_file_name(name)
}

/// Creates the folder `path` goes into, if it has one and it is missing.
pub fn create_parent_dir(path: &Path) -> Result<(), OutputError> {
    match path.parent().filter(|d| !d.as_os_str().is_empty()) {
        Some(dir) => std::fs::create_dir_all(dir).map_err(io_error("create the folder", dir)),
        None => Ok(()),
    }
}

/// Lower-case hex of a digest.
pub fn hex(digest: &[u8]) -> String {
    const DIGITS: &[u8; 16] = b"0123456789abcdef";
    let mut out = String::with_capacity(digest.len() * 2);
    for byte in digest {
        out.push(DIGITS[usize::from(byte >> 4)] as char);
        out.push(DIGITS[usize::from(byte & 0x0f)] as char);
    }
    out
}

/// Lower-case hex SHA-256 of a file and its size, read in blocks so any size takes constant
/// memory (for files this run did not write).
pub fn sha256_file(path: &Path) -> io::Result<(String, u64)> {
    use std::io::Read;
    let mut file = File::open(path)?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    let mut bytes = 0u64;
    loop {
        let n = file.read(&mut buf)?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
        bytes += n as u64;
    }
    Ok((hex(&hasher.finalize()), bytes))
}

/// Writes `bytes` to `path` through `path.partial`, synced and renamed, so a reader (or a
/// rerun after a kill) sees the whole file or none of it.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<Closed, OutputError> {
    let mut file = PartialFile::create(path)?;
    file.write_all(bytes)
        .map_err(io_error("write", file.partial_path()))?;
    file.commit()
}

/// Gives a file that is already whole (committed by its own writer) the name only known once
/// it is done, the one of two it earns: the experiment's demo gate keeps a recorded demo or
/// rejects it by what the recorder reports. One rename, so a reader sees the file under one
/// name or the other, never both or half; an existing file there is not replaced.
pub fn commit_as(finished: &Path, name: &Path) -> Result<(), OutputError> {
    if name.exists() {
        return Err(OutputError::Exists {
            path: name.to_path_buf(),
        });
    }
    create_parent_dir(name)?;
    std::fs::rename(finished, name).map_err(io_error("rename", finished))
}

/// What a closed file left on disk.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Closed {
    /// Where the file lies: its final name when committed, `NAME.partial` when kept.
    pub path: PathBuf,
    pub bytes: u64,
    /// Lower-case hex SHA-256 of the whole file; None where the writer seeked back and
    /// rewrote bytes (the MCAP writer patches chunk headers), so no running hash holds.
    pub sha256: Option<String>,
    /// False where it was kept as `.partial`.
    pub complete: bool,
}

impl Closed {
    /// The SHA-256, for writers that only append (tar shards, indexes, manifests); an error
    /// names the file where the writer rewrote bytes in place.
    pub fn digest(&self) -> Result<String, OutputError> {
        self.sha256.clone().ok_or_else(|| OutputError::Io {
            action: "hash",
            path: self.path.clone(),
            source: io::Error::other("the file was rewritten in place, so no running hash holds"),
        })
    }
}

/// A file being written as `NAME.partial`, hashed and counted as it goes. Dropping it without
/// closing it removes the partial file: a writer that never finished leaves nothing that
/// could be taken for output.
pub struct PartialFile {
    path: PathBuf,
    partial: PathBuf,
    out: Option<BufWriter<File>>,
    /// None once a write landed anywhere but at the end.
    hasher: Option<Sha256>,
    position: u64,
    end: u64,
    /// Whether commit may replace a file already at the final name.
    replace: bool,
}

impl PartialFile {
    /// Starts `path` as `path.partial`, overwriting a stale partial file (it was never
    /// committed); commit replaces a file at `path`. The folder must exist
    /// ([`create_parent_dir`]).
    pub fn create(path: &Path) -> Result<PartialFile, OutputError> {
        let partial = partial_path(path);
        let file = File::create(&partial).map_err(io_error("create", &partial))?;
        Ok(PartialFile::new(path, partial, file, true))
    }

    /// Starts `path` as `path.partial` where neither exists yet, and commit will refuse to
    /// replace a file that appears at `path` meanwhile: for runs that must not mix with
    /// another's files.
    pub fn create_new(path: &Path) -> Result<PartialFile, OutputError> {
        if path.exists() {
            return Err(OutputError::Exists {
                path: path.to_path_buf(),
            });
        }
        let partial = partial_path(path);
        let file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&partial)
            .map_err(|source| {
                if source.kind() == io::ErrorKind::AlreadyExists {
                    OutputError::Exists {
                        path: partial.clone(),
                    }
                } else {
                    io_error("create", &partial)(source)
                }
            })?;
        Ok(PartialFile::new(path, partial, file, false))
    }

    fn new(path: &Path, partial: PathBuf, file: File, replace: bool) -> PartialFile {
        PartialFile {
            path: path.to_path_buf(),
            partial,
            out: Some(BufWriter::new(file)),
            hasher: Some(Sha256::new()),
            position: 0,
            end: 0,
            replace,
        }
    }

    /// The final name.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The name the file has until it is committed.
    pub fn partial_path(&self) -> &Path {
        &self.partial
    }

    /// Bytes in the file so far.
    pub fn bytes(&self) -> u64 {
        self.end
    }

    /// Closes the file as the run's outcome says: committed, kept as partial or removed
    /// (None).
    pub fn close(self, outcome: Outcome) -> Result<Option<Closed>, OutputError> {
        match outcome {
            Outcome::Complete => self.commit().map(Some),
            Outcome::Interrupted => self.keep_partial().map(Some),
            Outcome::Failed => self.remove().map(|()| None),
        }
    }

    /// Flushes and syncs the file, then renames it to its final name.
    pub fn commit(mut self) -> Result<Closed, OutputError> {
        let (bytes, sha256) = self.sync()?;
        if !self.replace && self.path.exists() {
            return Err(OutputError::Exists {
                path: self.path.clone(),
            });
        }
        std::fs::rename(&self.partial, &self.path).map_err(|source| OutputError::Io {
            action: "rename into place",
            path: self.partial.clone(),
            source,
        })?;
        Ok(Closed {
            path: self.path.clone(),
            bytes,
            sha256,
            complete: true,
        })
    }

    /// Flushes and syncs the file and leaves it as `NAME.partial`: whole, but from a run
    /// that did not complete.
    pub fn keep_partial(mut self) -> Result<Closed, OutputError> {
        let (bytes, sha256) = self.sync()?;
        Ok(Closed {
            path: self.partial.clone(),
            bytes,
            sha256,
            complete: false,
        })
    }

    /// Removes the partial file.
    pub fn remove(mut self) -> Result<(), OutputError> {
        drop(self.out.take());
        std::fs::remove_file(&self.partial).map_err(io_error("remove", &self.partial))
    }

    /// Flushes and syncs (data must be on disk before a rename publishes it); a file that
    /// cannot be flushed is worthless and removed.
    fn sync(&mut self) -> Result<(u64, Option<String>), OutputError> {
        let out = self.out.take().ok_or_else(|| OutputError::Io {
            action: "finish",
            path: self.partial.clone(),
            source: io::Error::other("already closed"),
        })?;
        let synced = out
            .into_inner()
            .map_err(|e| io_error("flush", &self.partial)(e.into_error()))
            .and_then(|file| file.sync_all().map_err(io_error("sync", &self.partial)));
        if let Err(error) = synced {
            let _ = std::fs::remove_file(&self.partial);
            return Err(error);
        }
        let sha256 = self.hasher.take().map(|h| hex(&h.finalize()));
        Ok((self.end, sha256))
    }

    fn out(&mut self) -> io::Result<&mut BufWriter<File>> {
        self.out
            .as_mut()
            .ok_or_else(|| io::Error::other("the file was already closed"))
    }
}

impl Write for PartialFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.out()?.write(buf)?;
        // `n <= buf.len()` by the `Write` contract; `get` keeps a broken writer from panicking us.
        let written = buf.get(..n).unwrap_or(buf);
        if self.position != self.end {
            self.hasher = None;
        }
        if let Some(hasher) = &mut self.hasher {
            hasher.update(written);
        }
        self.position += written.len() as u64;
        self.end = self.end.max(self.position);
        Ok(n)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.out()?.flush()
    }
}

impl Seek for PartialFile {
    fn seek(&mut self, pos: SeekFrom) -> io::Result<u64> {
        self.position = self.out()?.seek(pos)?;
        Ok(self.position)
    }
}

impl Drop for PartialFile {
    fn drop(&mut self) {
        if self.out.take().is_some() {
            // Best effort: this runs on error paths, where the first error is the one to tell.
            let _ = std::fs::remove_file(&self.partial);
        }
    }
}

/// What a staged folder may replace: a folder a previous run of ours left at the final name,
/// recognised by the files only we write there (a shard folder's manifest, a dataset's
/// `meta/dmdflow.json`), so a run never deletes a folder someone else made.
#[derive(Debug, Clone, Copy)]
pub struct FolderKind {
    /// What such a folder is, for messages ("a shard folder of a previous run (it has no
    /// manifest.json)").
    pub what: &'static str,
    /// Whether `path` is a complete folder of this kind.
    pub is_ours: fn(&Path) -> bool,
}

impl FolderKind {
    /// Ok where nothing is at `path` or a folder of ours is; the refusal otherwise.
    pub fn check_replaceable(&self, path: &Path) -> Result<(), OutputError> {
        if path.exists() && !(self.is_ours)(path) {
            return Err(OutputError::NotOurs {
                path: path.to_path_buf(),
                what: self.what,
            });
        }
        Ok(())
    }
}

/// A folder being written as `NAME.partial/`, the folder counterpart of [`PartialFile`]:
/// renamed to `NAME` when the run completes (replacing only a previous folder of ours, and
/// only then, so a failed run never loses it), kept as `NAME.partial/` when interrupted,
/// removed when the run failed or the folder was dropped unclosed.
pub struct PartialDir {
    path: PathBuf,
    partial: PathBuf,
    kind: FolderKind,
    /// False once closed: dropping it then leaves the folder alone.
    open: bool,
}

impl PartialDir {
    /// Starts `path` as an empty `path.partial/` (with its parent folders). A staging folder
    /// left by an interrupted or killed run was never output and is removed; a folder at
    /// `path` that is not one of ours is refused now, before anything is written.
    pub fn create(path: &Path, kind: FolderKind) -> Result<PartialDir, OutputError> {
        kind.check_replaceable(path)?;
        let partial = partial_path(path);
        if std::fs::symlink_metadata(&partial).is_ok() {
            remove_any(&partial).map_err(io_error("remove the stale", &partial))?;
        }
        std::fs::create_dir_all(&partial).map_err(io_error("create", &partial))?;
        Ok(PartialDir {
            path: path.to_path_buf(),
            partial,
            kind,
            open: true,
        })
    }

    /// The final name.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The folder's name until it is committed: where its files are written.
    pub fn partial_path(&self) -> &Path {
        &self.partial
    }

    /// Closes the folder as the run's outcome says: committed, kept as partial or removed
    /// (None). Returns where it lies.
    pub fn close(self, outcome: Outcome) -> Result<Option<PathBuf>, OutputError> {
        match outcome {
            Outcome::Complete => self.commit().map(Some),
            Outcome::Interrupted => Ok(Some(self.keep_partial())),
            Outcome::Failed => self.remove().map(|()| None),
        }
    }

    /// Renames the folder to its final name, replacing a previous folder of ours (checked
    /// again: one may have appeared since the start). A reader sees the old folder, then
    /// none, then the new one; never a mix.
    pub fn commit(mut self) -> Result<PathBuf, OutputError> {
        self.kind.check_replaceable(&self.path)?;
        if self.path.exists() {
            remove_any(&self.path).map_err(io_error("replace", &self.path))?;
        }
        std::fs::rename(&self.partial, &self.path)
            .map_err(io_error("rename into place", &self.partial))?;
        self.open = false;
        Ok(self.path.clone())
    }

    /// Leaves the folder as `NAME.partial/`: what an interrupted run wrote.
    pub fn keep_partial(mut self) -> PathBuf {
        self.open = false;
        self.partial.clone()
    }

    /// Removes the staging folder and everything in it.
    pub fn remove(mut self) -> Result<(), OutputError> {
        self.open = false;
        remove_any(&self.partial).map_err(io_error("remove", &self.partial))
    }
}

impl Drop for PartialDir {
    fn drop(&mut self) {
        if self.open {
            // Best effort: this runs on error paths, where the first error is the one to tell.
            let _ = remove_any(&self.partial);
        }
    }
}

/// Removes a file or a folder (not following a link); a path that is not there is fine.
pub fn remove_any(path: &Path) -> io::Result<()> {
    let result = match std::fs::symlink_metadata(path) {
        Ok(m) if m.is_dir() => std::fs::remove_dir_all(path),
        Ok(_) => std::fs::remove_file(path),
        Err(e) => Err(e),
    };
    match result {
        Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(()),
        other => other,
    }
}

/// An output file of items (records, lines) whose fate is the run's outcome: the file of a
/// sink such as `frame-log`.
pub struct OutputFile {
    partial: PathBuf,
    file: Option<PartialFile>,
    pub items: u64,
    pub bytes: u64,
}

impl OutputFile {
    /// Creates the `.partial` file (and its folder); the final name is untouched until commit.
    pub fn create(path: &Path) -> Result<OutputFile, OutputError> {
        create_parent_dir(path)?;
        let file = PartialFile::create(path)?;
        Ok(OutputFile {
            partial: file.partial_path().to_path_buf(),
            file: Some(file),
            items: 0,
            bytes: 0,
        })
    }

    pub fn write_item(&mut self, data: &[u8]) -> Result<(), OutputError> {
        let file = self.file.as_mut().ok_or_else(|| OutputError::Io {
            action: "write",
            path: self.partial.clone(),
            source: io::Error::other("already finished"),
        })?;
        file.write_all(data)
            .map_err(io_error("write", &self.partial))?;
        self.items += 1;
        self.bytes += data.len() as u64;
        Ok(())
    }

    /// Finishes according to how the run ended; returns what is left on disk.
    pub fn finish(&mut self, outcome: Outcome) -> Result<Vec<Written>, OutputError> {
        let Some(file) = self.file.take() else {
            return Ok(Vec::new());
        };
        Ok(file
            .close(outcome)?
            .map(|closed| Written {
                path: closed.path,
                items: self.items,
                bytes: closed.bytes,
                complete: closed.complete,
            })
            .into_iter()
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(path: &Path, data: &[u8]) -> PartialFile {
        let mut file = PartialFile::create(path).unwrap();
        file.write_all(data).unwrap();
        file
    }

    #[test]
    fn commit_renames_and_hashes_what_was_written() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.bin");
        let file = write(&path, b"hello");
        assert!(dir.path().join("a.bin.partial").exists() && !path.exists());
        let closed = file.commit().unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"hello");
        assert!(!dir.path().join("a.bin.partial").exists());
        let (sha, bytes) = sha256_file(&path).unwrap();
        assert_eq!(closed.sha256.as_deref(), Some(sha.as_str()));
        assert_eq!((closed.bytes, bytes, closed.complete), (5, 5, true));
    }

    #[test]
    fn outcome_decides_keep_or_remove() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("b.bin");
        let kept = write(&path, b"x")
            .close(Outcome::Interrupted)
            .unwrap()
            .unwrap();
        assert_eq!(kept.path, dir.path().join("b.bin.partial"));
        assert!(!kept.complete && !path.exists());
        assert!(write(&path, b"y").close(Outcome::Failed).unwrap().is_none());
        assert!(!dir.path().join("b.bin.partial").exists() && !path.exists());
    }

    #[test]
    fn dropping_an_unclosed_file_removes_it() {
        let dir = tempfile::tempdir().unwrap();
        drop(write(&dir.path().join("c.bin"), b"z"));
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    #[test]
    fn create_new_refuses_existing_files() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.bin");
        std::fs::write(&path, b"theirs").unwrap();
        assert!(matches!(
            PartialFile::create_new(&path),
            Err(OutputError::Exists { .. })
        ));
        let other = dir.path().join("e.bin");
        let file = PartialFile::create_new(&other).unwrap();
        std::fs::write(&other, b"theirs").unwrap();
        assert!(matches!(file.commit(), Err(OutputError::Exists { .. })));
        assert_eq!(std::fs::read(&other).unwrap(), b"theirs");
    }

    #[test]
    fn a_seek_back_and_rewrite_drops_the_running_hash() {
        let dir = tempfile::tempdir().unwrap();
        let mut file = write(&dir.path().join("f.bin"), b"abcd");
        file.seek(SeekFrom::Start(1)).unwrap();
        file.write_all(b"X").unwrap();
        file.seek(SeekFrom::End(0)).unwrap();
        let closed = file.commit().unwrap();
        assert_eq!(std::fs::read(&closed.path).unwrap(), b"aXcd");
        assert_eq!((closed.sha256, closed.bytes), (None, 4));
    }

    fn has_marker(dir: &Path) -> bool {
        dir.join("ours").is_file()
    }

    const OURS: FolderKind = FolderKind {
        what: "a test folder (no `ours`)",
        is_ours: has_marker,
    };

    fn staged(path: &Path, text: &[u8]) -> PartialDir {
        let dir = PartialDir::create(path, OURS).unwrap();
        std::fs::write(dir.partial_path().join("ours"), text).unwrap();
        dir
    }

    #[test]
    fn a_staged_folder_is_renamed_on_commit_replacing_only_ours() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("set");
        let dir = staged(&path, b"1");
        assert_eq!(dir.partial_path(), tmp.path().join("set.partial"));
        assert!(!path.exists());
        assert_eq!(dir.commit().unwrap(), path);
        assert_eq!(std::fs::read(path.join("ours")).unwrap(), b"1");
        // A second run replaces the first one's folder, only when it completes.
        let second = staged(&path, b"2");
        assert_eq!(std::fs::read(path.join("ours")).unwrap(), b"1");
        second.commit().unwrap();
        assert_eq!(std::fs::read(path.join("ours")).unwrap(), b"2");
        assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 1);
        // A folder someone else made is refused at the start and at commit.
        let theirs = tmp.path().join("theirs");
        std::fs::create_dir(&theirs).unwrap();
        assert!(matches!(
            PartialDir::create(&theirs, OURS),
            Err(OutputError::NotOurs { .. })
        ));
        let late = tmp.path().join("late");
        let dir = staged(&late, b"3");
        std::fs::create_dir(&late).unwrap();
        assert!(matches!(dir.commit(), Err(OutputError::NotOurs { .. })));
        assert!(late.is_dir() && !late.join("ours").exists());
    }

    #[test]
    fn a_staged_folder_is_kept_when_interrupted_and_removed_when_failed_or_dropped() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("set");
        let kept = staged(&path, b"x").close(Outcome::Interrupted).unwrap();
        assert_eq!(kept, Some(tmp.path().join("set.partial")));
        assert!(tmp.path().join("set.partial/ours").is_file() && !path.exists());
        // The next run starts over: the interrupted folder was never output.
        let dir = PartialDir::create(&path, OURS).unwrap();
        assert_eq!(std::fs::read_dir(dir.partial_path()).unwrap().count(), 0);
        drop(dir);
        assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 0);
        assert!(
            staged(&path, b"y")
                .close(Outcome::Failed)
                .unwrap()
                .is_none()
        );
        assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 0);
    }

    #[test]
    fn write_atomic_leaves_only_the_final_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.json");
        write_atomic(&path, b"{}").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"{}");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn commit_as_moves_a_whole_file_to_its_earned_name_and_never_over_another() {
        let dir = tempfile::tempdir().unwrap();
        let working = dir.path().join("unchecked-1.mcap");
        write_atomic(&working, b"log").unwrap();
        let kept = dir.path().join("kept/demo-1.mcap");
        commit_as(&working, &kept).unwrap();
        assert_eq!(std::fs::read(&kept).unwrap(), b"log");
        assert!(!working.exists());
        write_atomic(&working, b"other").unwrap();
        let refused = commit_as(&working, &kept).unwrap_err();
        assert!(matches!(refused, OutputError::Exists { .. }), "{refused}");
        assert_eq!(std::fs::read(&kept).unwrap(), b"log");
        assert_eq!(std::fs::read(&working).unwrap(), b"other");
    }
}
