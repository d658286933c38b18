//! An output file that looks complete only when the run is: written under `NAME.partial`,
//! renamed to `NAME` when the run completes, kept as `.partial` when interrupted, removed
//! when the run failed.

use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::operator::{Outcome, Written};

#[derive(Debug, thiserror::Error)]
pub enum OutputFileError {
    #[error("cannot create {}: {source}", path.display())]
    Create { path: PathBuf, source: io::Error },
    #[error("cannot write {}: {source}", path.display())]
    Write { path: PathBuf, source: io::Error },
    #[error("cannot rename {} to {}: {source}", from.display(), to.display())]
    Rename {
        from: PathBuf,
        to: PathBuf,
        source: io::Error,
    },
}

pub struct OutputFile {
    path: PathBuf,
    partial: PathBuf,
    writer: Option<BufWriter<File>>,
    pub items: u64,
    pub bytes: u64,
}

pub fn partial_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".partial");
    path.with_file_name(name)
}

impl OutputFile {
    /// Creates the `.partial` file (and its folder); the final name is untouched until commit.
    pub fn create(path: &Path) -> Result<OutputFile, OutputFileError> {
        let partial = partial_path(path);
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|source| OutputFileError::Create {
                path: dir.to_path_buf(),
                source,
            })?;
        }
        let file = File::create(&partial).map_err(|source| OutputFileError::Create {
            path: partial.clone(),
            source,
        })?;
        Ok(OutputFile {
            path: path.to_path_buf(),
            partial,
            writer: Some(BufWriter::new(file)),
            items: 0,
            bytes: 0,
        })
    }

    pub fn write_item(&mut self, data: &[u8]) -> Result<(), OutputFileError> {
        let writer = self.writer.as_mut().ok_or_else(|| OutputFileError::Write {
            path: self.partial.clone(),
            source: io::Error::other("already finished"),
        })?;
        writer
            .write_all(data)
            .map_err(|source| OutputFileError::Write {
                path: self.partial.clone(),
                source,
            })?;
        self.items += 1;
        self.bytes += data.len() as u64;
        Ok(())
    }

    /// Finishes according to how the run ended; returns what is left on disk.
    pub fn finish(&mut self, outcome: Outcome) -> Result<Vec<Written>, OutputFileError> {
        let Some(writer) = self.writer.take() else {
            return Ok(Vec::new());
        };
        if outcome == Outcome::Failed {
            drop(writer);
            // Best effort: a failed run must not leave a file that could be taken as output.
            let _ = std::fs::remove_file(&self.partial);
            return Ok(Vec::new());
        }
        let file = writer.into_inner().map_err(|e| OutputFileError::Write {
            path: self.partial.clone(),
            source: e.into_error(),
        })?;
        file.sync_all().map_err(|source| OutputFileError::Write {
            path: self.partial.clone(),
            source,
        })?;
        let (path, complete) = if outcome == Outcome::Complete {
            std::fs::rename(&self.partial, &self.path).map_err(|source| {
                OutputFileError::Rename {
                    from: self.partial.clone(),
                    to: self.path.clone(),
                    source,
                }
            })?;
            (self.path.clone(), true)
        } else {
            (self.partial.clone(), false)
        };
        Ok(vec![Written {
            path,
            items: self.items,
            bytes: self.bytes,
            complete,
        }])
    }
}

impl Drop for OutputFile {
    fn drop(&mut self) {
        // A node that never reached `finish` (its thread died) must not leave a partial file
        // that looks like output.
        if self.writer.take().is_some() {
            let _ = std::fs::remove_file(&self.partial);
        }
    }
}
