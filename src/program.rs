//! The identity of the running program: the SHA-256 of its own executable, so that what a
//! cached stage or a bulk done-marker vouches for changes whenever the code that made it does
//! (a version number does not: it stays put while the code under it changes).

use std::sync::OnceLock;

use sha2::{Digest, Sha256};

/// SHA-256 (hex) of the running executable's bytes, computed once per process; `unknown:`
/// and the reason when the executable cannot be read, which never matches a real hash, so a
/// stage keyed on it is redone rather than wrongly kept.
pub fn identity() -> &'static str {
    static IDENTITY: OnceLock<String> = OnceLock::new();
    IDENTITY.get_or_init(|| match executable_sha256() {
        Ok(hash) => hash,
        Err(e) => format!("unknown: {e}"),
    })
}

fn executable_sha256() -> std::io::Result<String> {
    use std::io::Read;
    let path = std::env::current_exe()?;
    let mut file = std::fs::File::open(path)?;
    let mut hasher = Sha256::new();
    let mut buffer = vec![0u8; 1 << 20];
    loop {
        let n = file.read(&mut buffer)?;
        if n == 0 {
            break;
        }
        hasher.update(&buffer[..n]);
    }
    Ok(crate::output::hex(&hasher.finalize()))
}

/// The source the program was run from, as git sees the working folder: the commit and
/// whether `src/`, `graphs/` or `Cargo.*` differ from it. None where git or a repository is
/// missing (a copied binary); the executable's hash is the identity either way.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct SourceState {
    pub commit: String,
    /// Uncommitted changes under src/, graphs/, Cargo.toml or Cargo.lock.
    pub dirty: bool,
}

/// See [`SourceState`]; `dir` is a folder inside the repository.
pub fn source_state(dir: &std::path::Path) -> Option<SourceState> {
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .arg("-C")
            .arg(dir)
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_owned())
    };
    let commit = git(&["rev-parse", "HEAD"])?;
    let changes = git(&[
        "status",
        "--porcelain",
        "--",
        "src",
        "graphs",
        "Cargo.toml",
        "Cargo.lock",
    ])?;
    Some(SourceState {
        commit,
        dirty: !changes.is_empty(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_identity_is_the_executables_hash_and_stable() {
        let id = identity();
        assert_eq!(id.len(), 64, "{id}");
        assert!(id.bytes().all(|b| b.is_ascii_hexdigit()));
        assert_eq!(identity(), id);
        let bytes = std::fs::read(std::env::current_exe().unwrap()).unwrap();
        assert_eq!(crate::output::hex(&Sha256::digest(&bytes)), id);
    }
}
