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

/// The source the program was built from, as `build.rs` found the checkout at build time:
/// the commit, and whether `src/`, `graphs/` or `Cargo.*` differed from it (the executable
/// was built from uncommitted code). Recorded in the executable, so it names the code that
/// made it wherever it runs and whatever the checkout did since.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct SourceState {
    /// The commit (hex); None when built outside a git checkout, then `unknown` says why.
    pub commit: Option<&'static str>,
    pub dirty: Option<bool>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub unknown: Option<&'static str>,
}

/// See [`SourceState`].
pub fn built_from() -> SourceState {
    match option_env!("DMDFLOW_SOURCE_COMMIT") {
        Some(commit) => SourceState {
            commit: Some(commit),
            dirty: Some(option_env!("DMDFLOW_SOURCE_DIRTY") != Some("false")),
            unknown: None,
        },
        None => SourceState {
            commit: None,
            dirty: None,
            unknown: Some(
                option_env!("DMDFLOW_SOURCE_UNKNOWN").unwrap_or("the build recorded no commit"),
            ),
        },
    }
}

/// The source in words, for reports: `commit X`, with a note when built from uncommitted
/// code, or why no commit is known.
pub fn built_from_text() -> String {
    let source = built_from();
    match (source.commit, source.unknown) {
        (Some(commit), _) => format!(
            "commit {commit}{}",
            if source.dirty == Some(false) {
                ""
            } else {
                " with uncommitted changes under src/, graphs/ or Cargo.*"
            }
        ),
        (None, why) => format!("unknown ({})", why.unwrap_or("no commit recorded")),
    }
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

    /// Built in a checkout (as every test build is), the executable names the commit the
    /// checkout is at, which a build after each commit keeps true.
    #[test]
    fn the_build_records_the_commit_it_was_built_from() {
        let source = built_from();
        let head = std::process::Command::new("git")
            .arg("-C")
            .arg(env!("CARGO_MANIFEST_DIR"))
            .args(["rev-parse", "HEAD"])
            .output()
            .expect("git");
        assert!(head.status.success(), "the tests build in a git checkout");
        let head = String::from_utf8_lossy(&head.stdout).trim().to_owned();
        assert_eq!(source.commit, Some(head.as_str()), "{source:?}");
        assert!(
            source.dirty.is_some() && source.unknown.is_none(),
            "{source:?}"
        );
        assert!(built_from_text().starts_with(&format!("commit {head}")));
    }
}
