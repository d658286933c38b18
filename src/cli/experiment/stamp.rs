//! A stage of `sim experiment` and its stamp: the file `<stage>-command.txt` beside the
//! stage's output that says which command made it, from which inputs, by which program. This
//! module owns running a stage, deciding whether an earlier run's output can be kept, and
//! writing the stamp (through `output`, after the stage succeeded, so a stamp is whole or
//! absent and a killed run never leaves one that vouches for a half-made output).
//!
//! The stamp's first line is the command as it ran, for a person to rerun; what is compared is
//! the rest: the command's key (the command with the words that only name this run's own
//! shared-memory services masked, since they differ from run to run and do not change what
//! the stage computes), the inputs' SHA-256 lines and the program's identity.

use std::path::PathBuf;
use std::process::Command;

use anyhow::Context;

use crate::output;

/// What stands in a stamp's key for a word that only names this run.
const MASK: &str = "RUN";

/// One stage to run (or keep): the command, where its output goes and what it depends on.
pub struct StageRun {
    /// `train` or `eval`: names the stamp and the progress lines.
    pub name: &'static str,
    pub command: Command,
    /// Texts in the command's words that name only this run (its services).
    pub run_names: Vec<String>,
    /// What the output is made from besides the command: `hash path` lines.
    pub inputs: String,
    /// The folder of the stage's output and stamp.
    pub dir: PathBuf,
    /// The output's file name in `dir`.
    pub output: &'static str,
}

impl StageRun {
    fn stamp_path(&self) -> PathBuf {
        self.dir.join(format!("{}-command.txt", self.name))
    }

    /// The command as a person would type it.
    pub fn command_line(&self) -> String {
        command_line(&self.command)
    }

    /// What the stamp vouches for: the command with this run's names masked, the inputs and
    /// the program (`program::identity`, so a rebuilt dmdflow redoes every stage).
    fn key(&self) -> String {
        let mut masked = self.command_line();
        for name in &self.run_names {
            masked = masked.replace(name.as_str(), MASK);
        }
        format!(
            "key {masked}\n{}program {}\n",
            self.inputs,
            crate::program::identity()
        )
    }

    /// Whether `dir` holds the output made by this very command from these inputs by this
    /// program.
    pub fn is_done(&self) -> bool {
        self.dir.join(self.output).is_file()
            && std::fs::read_to_string(self.stamp_path()).is_ok_and(|stamp| {
                stamp
                    .split_once('\n')
                    .is_some_and(|(_, vouched)| vouched == self.key())
            })
    }

    /// Runs the stage unless its output is kept; stamps it after it succeeded. A policy
    /// trained anew makes its old evaluation stale, so `stale` stamps are removed first.
    pub fn run(self, stale: &[&str]) -> anyhow::Result<()> {
        if self.is_done() {
            eprintln!(
                "[{}] done before, kept: {}",
                self.name,
                self.dir.join(self.output).display()
            );
            return Ok(());
        }
        std::fs::create_dir_all(&self.dir)
            .with_context(|| format!("cannot create the folder {}", self.dir.display()))?;
        for stage in stale {
            let path = self.dir.join(format!("{stage}-command.txt"));
            if path.exists() {
                std::fs::remove_file(&path)
                    .with_context(|| format!("removing the stale {}", path.display()))?;
            }
        }
        let stamp = format!("{}\n{}", self.command_line(), self.key());
        let path = self.stamp_path();
        run_command(self.command, self.name)?;
        output::write_atomic(&path, stamp.as_bytes())?;
        Ok(())
    }
}

/// The command as a person would type it.
fn command_line(command: &Command) -> String {
    std::iter::once(command.get_program())
        .chain(command.get_args())
        .map(|a| a.to_string_lossy().into_owned())
        .collect::<Vec<_>>()
        .join(" ")
}

/// Runs `command`; fails naming the stage and the command unless it exits 0.
pub fn run_command(mut command: Command, stage: &str) -> anyhow::Result<()> {
    let line = command_line(&command);
    eprintln!("[{stage}] {line}");
    let status = command
        .status()
        .with_context(|| format!("{stage}: starting `{line}`"))?;
    anyhow::ensure!(
        status.success(),
        "{stage}: `{line}` exited with {}",
        status
            .code()
            .map_or_else(|| "a signal".to_owned(), |c| format!("code {c}"))
    );
    Ok(())
}

/// SHA-256 of each file, one `hash path` line each (read in pieces: policies and manifests
/// are hashed as `output` hashes every file it writes).
pub fn files_digest(files: &[PathBuf]) -> anyhow::Result<String> {
    let mut out = String::new();
    for file in files {
        let (hex, _) =
            output::sha256_file(file).with_context(|| format!("reading {}", file.display()))?;
        out.push_str(&format!("{hex} {}\n", file.display()));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn digest_line(hex: &str, path: &Path) -> String {
        format!("{hex} {}\n", path.display())
    }

    fn stage(dir: &Path, service: &str) -> StageRun {
        let mut command = Command::new("true");
        command.arg(format!("--camera-service={service}/camera"));
        StageRun {
            name: "eval",
            command,
            run_names: vec![service.to_owned()],
            inputs: digest_line(&"0".repeat(64), Path::new("policy.onnx")),
            dir: dir.to_path_buf(),
            output: "eval.json",
        }
    }

    #[test]
    fn a_stage_is_kept_across_runs_whose_service_names_differ_and_redone_for_other_inputs() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("eval.json"), "{}").unwrap();
        stage(dir.path(), "dmdflow/experiment/11").run(&[]).unwrap();
        let stamp = std::fs::read_to_string(dir.path().join("eval-command.txt")).unwrap();
        assert!(
            stamp.starts_with("true --camera-service=dmdflow/experiment/11/camera\nkey true --camera-service=RUN/camera\n"),
            "{stamp}"
        );
        assert!(stage(dir.path(), "dmdflow/experiment/12").is_done());
        let mut other = stage(dir.path(), "dmdflow/experiment/12");
        other.inputs = digest_line(&"1".repeat(64), Path::new("policy.onnx"));
        assert!(!other.is_done(), "other inputs");
        let mut other = stage(dir.path(), "dmdflow/experiment/12");
        other.command.arg("--episodes=3");
        assert!(!other.is_done(), "another command");
        std::fs::remove_file(dir.path().join("eval.json")).unwrap();
        assert!(
            !stage(dir.path(), "dmdflow/experiment/12").is_done(),
            "no output"
        );
    }

    #[test]
    fn a_failed_stage_leaves_no_stamp_and_names_its_command() {
        let dir = tempfile::tempdir().unwrap();
        let mut failing = stage(dir.path(), "s");
        failing.command = Command::new("false");
        let err = failing.run(&[]).unwrap_err().to_string();
        assert!(err.contains("eval: `false` exited with code 1"), "{err}");
        assert!(!dir.path().join("eval-command.txt").exists());
    }
}
