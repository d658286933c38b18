//! Which inputs a bulk run takes: a glob pattern or a list file expanded, sorted, named for
//! their outputs, and sliced with `--shard i/n`.

use std::fmt;
use std::path::{Component, Path, PathBuf};
use std::str::FromStr;

use crate::operator::normalize;

/// One input of a bulk run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Input {
    /// Absolute path of the file.
    pub path: PathBuf,
    /// Its path below the deepest folder common to all inputs, with `/` separators: the
    /// order of the run and the name of its output.
    pub name: String,
}

#[derive(Debug, thiserror::Error)]
pub enum InputsError {
    #[error("--inputs `{pattern}`: not a valid glob pattern: {source}")]
    Pattern {
        pattern: String,
        source: glob::PatternError,
    },
    #[error("--inputs `{pattern}`: cannot read {}: {source}", path.display())]
    Walk {
        pattern: String,
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot read the list file {}: {source}", path.display())]
    List {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}:{line}: {} is not a file", list.display(), path.display())]
    ListEntry {
        list: PathBuf,
        line: usize,
        path: PathBuf,
    },
    #[error("--inputs `{spec}` matches no file")]
    Empty { spec: String },
    #[error("inputs {first} and {second} would write the same output `{output}`: rename one")]
    SameOutput {
        first: String,
        second: String,
        output: String,
    },
    #[error("cannot find the current folder: {0}")]
    Cwd(std::io::Error),
}

/// Expands `--inputs`: `@FILE` is a list file (one path a line, relative to the list's
/// folder; blank lines and `#` comments ignored), anything else a glob pattern (`**`
/// crosses folders) relative to the current folder. Only files are taken; the result is
/// sorted by name and has no duplicates.
pub fn expand(spec: &str) -> Result<Vec<Input>, InputsError> {
    let cwd = std::env::current_dir().map_err(InputsError::Cwd)?;
    let mut paths = match spec.strip_prefix('@') {
        Some(list) => read_list(&cwd.join(list))?,
        None => glob_files(spec, &cwd)?,
    };
    paths.sort();
    paths.dedup();
    if paths.is_empty() {
        return Err(InputsError::Empty {
            spec: spec.to_owned(),
        });
    }
    let base = common_folder(&paths);
    let mut inputs: Vec<Input> = paths
        .into_iter()
        .map(|path| {
            let name = slash_path(path.strip_prefix(&base).unwrap_or(&path));
            Input { path, name }
        })
        .collect();
    inputs.sort_by(|a, b| a.name.cmp(&b.name));
    for pair in inputs.windows(2) {
        if output_name(&pair[0].name) == output_name(&pair[1].name) {
            return Err(InputsError::SameOutput {
                first: pair[0].name.clone(),
                second: pair[1].name.clone(),
                output: output_name(&pair[0].name),
            });
        }
    }
    Ok(inputs)
}

/// The name an input's output takes: its name without the extension (`day1/ep3.mcap` is
/// `day1/ep3`).
pub fn output_name(name: &str) -> String {
    let (folder, file) = name.rsplit_once('/').unwrap_or(("", name));
    let stem = match file.rsplit_once('.') {
        Some((stem, _)) if !stem.is_empty() => stem,
        _ => file,
    };
    if folder.is_empty() {
        stem.to_owned()
    } else {
        format!("{folder}/{stem}")
    }
}

fn glob_files(pattern: &str, cwd: &Path) -> Result<Vec<PathBuf>, InputsError> {
    let absolute = if Path::new(pattern).is_absolute() {
        pattern.to_owned()
    } else {
        // Escaped so that brackets or stars in the current folder's own name match literally.
        format!(
            "{}/{pattern}",
            glob::Pattern::escape(&cwd.to_string_lossy())
        )
    };
    let entries = glob::glob(&absolute).map_err(|source| InputsError::Pattern {
        pattern: pattern.to_owned(),
        source,
    })?;
    let mut paths = Vec::new();
    for entry in entries {
        let path = entry.map_err(|e| InputsError::Walk {
            pattern: pattern.to_owned(),
            path: e.path().to_path_buf(),
            source: e.into(),
        })?;
        if path.is_file() {
            paths.push(normalize(&path));
        }
    }
    Ok(paths)
}

fn read_list(list: &Path) -> Result<Vec<PathBuf>, InputsError> {
    let text = std::fs::read_to_string(list).map_err(|source| InputsError::List {
        path: list.to_path_buf(),
        source,
    })?;
    let folder = list.parent().unwrap_or(Path::new("/"));
    let mut paths = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let path = normalize(&folder.join(line));
        if !path.is_file() {
            return Err(InputsError::ListEntry {
                list: list.to_path_buf(),
                line: i + 1,
                path,
            });
        }
        paths.push(path);
    }
    Ok(paths)
}

/// The deepest folder holding every path (paths are absolute and normalized).
fn common_folder(paths: &[PathBuf]) -> PathBuf {
    let mut base: Vec<Component> = match paths.first().and_then(|p| p.parent()) {
        Some(parent) => parent.components().collect(),
        None => return PathBuf::from("/"),
    };
    for path in &paths[1..] {
        let parent: Vec<Component> = path
            .parent()
            .map_or(Vec::new(), |p| p.components().collect());
        let same = base.iter().zip(&parent).take_while(|(a, b)| a == b).count();
        base.truncate(same);
    }
    base.iter().collect()
}

fn slash_path(path: &Path) -> String {
    path.components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect::<Vec<_>>()
        .join("/")
}

/// `--shard i/n`: the i-th of n slices (0-based, as Slurm array and Kubernetes indexed-job
/// indices are).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ShardSpec {
    pub index: usize,
    pub count: usize,
}

impl ShardSpec {
    pub const WHOLE: ShardSpec = ShardSpec { index: 0, count: 1 };

    /// The inputs of this slice: every n-th of the sorted inputs, starting at the i-th.
    /// Round-robin rather than contiguous, so slices stay balanced when sizes follow names.
    pub fn slice(&self, inputs: &[Input]) -> Vec<Input> {
        inputs
            .iter()
            .enumerate()
            .filter(|(k, _)| k % self.count == self.index)
            .map(|(_, input)| input.clone())
            .collect()
    }
}

impl fmt::Display for ShardSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl FromStr for ShardSpec {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        let bad = || format!("`{text}`: expected I/N with 0 <= I < N, e.g. 0/4");
        let (i, n) = text.split_once('/').ok_or_else(bad)?;
        let index: usize = i.trim().parse().map_err(|_| bad())?;
        let count: usize = n.trim().parse().map_err(|_| bad())?;
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(ShardSpec { index, count })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn touch(path: &Path) {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, b"x").unwrap();
    }

    #[test]
    fn globs_sort_and_name_below_the_common_folder() {
        let tmp = tempfile::tempdir().unwrap();
        for name in [
            "logs/b/2.mcap",
            "logs/a/1.mcap",
            "logs/a/0.mcap",
            "logs/x.txt",
        ] {
            touch(&tmp.path().join(name));
        }
        let pattern = format!("{}/logs/**/*.mcap", tmp.path().display());
        let inputs = expand(&pattern).unwrap();
        let names: Vec<&str> = inputs.iter().map(|i| i.name.as_str()).collect();
        assert_eq!(names, ["a/0.mcap", "a/1.mcap", "b/2.mcap"]);
        assert_eq!(output_name(&inputs[2].name), "b/2");
        assert!(inputs[0].path.is_absolute());
    }

    #[test]
    fn list_files_resolve_against_their_folder_and_name_bad_lines() {
        let tmp = tempfile::tempdir().unwrap();
        touch(&tmp.path().join("d/one.mcap"));
        touch(&tmp.path().join("d/two.mcap"));
        let list = tmp.path().join("list.txt");
        std::fs::write(&list, "# demos\nd/two.mcap\n\nd/one.mcap\n").unwrap();
        let inputs = expand(&format!("@{}", list.display())).unwrap();
        let names: Vec<&str> = inputs.iter().map(|i| i.name.as_str()).collect();
        assert_eq!(names, ["one.mcap", "two.mcap"]);
        std::fs::write(&list, "d/one.mcap\nd/missing.mcap\n").unwrap();
        let e = expand(&format!("@{}", list.display()))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("list.txt:2") && e.contains("missing.mcap"),
            "{e}"
        );
    }

    #[test]
    fn empty_matches_and_clashing_outputs_are_errors() {
        let tmp = tempfile::tempdir().unwrap();
        let e = expand(&format!("{}/*.mcap", tmp.path().display())).unwrap_err();
        assert!(matches!(e, InputsError::Empty { .. }));
        touch(&tmp.path().join("a.mcap"));
        touch(&tmp.path().join("a.bag"));
        let e = expand(&format!("{}/a.*", tmp.path().display())).unwrap_err();
        assert!(e.to_string().contains("same output `a`"), "{e}");
    }

    #[test]
    fn shards_partition_the_inputs() {
        let inputs: Vec<Input> = (0..7)
            .map(|k| Input {
                path: PathBuf::from(format!("/{k}.mcap")),
                name: format!("{k}.mcap"),
            })
            .collect();
        for n in 1..=4 {
            let mut all: Vec<Input> = (0..n)
                .flat_map(|i| ShardSpec { index: i, count: n }.slice(&inputs))
                .collect();
            all.sort_by(|a, b| a.name.cmp(&b.name));
            assert_eq!(all, inputs, "{n} shards");
        }
        assert_eq!(
            "1/3".parse::<ShardSpec>().unwrap(),
            ShardSpec { index: 1, count: 3 }
        );
        for bad in ["3/3", "1", "a/2", "0/0", "-1/2"] {
            assert!(bad.parse::<ShardSpec>().is_err(), "{bad}");
        }
    }
}
