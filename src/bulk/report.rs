//! The report of a bulk run: every input with what happened to it and why, the totals, the
//! exit code, and the file each shard's report is kept in.

use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use super::inputs::{Input, ShardSpec};

/// What happened to one input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InputStatus {
    /// Run now, to completion; its output and marker are written.
    Done,
    /// Done by an earlier run of the same graph over the same bytes: not run again.
    Skipped,
    /// Not done: the reason says why; no output is left for it.
    Failed,
    /// Stopped by Ctrl-C (or never started); a rerun does it.
    Interrupted,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InputReport {
    pub input: String,
    /// The output's path relative to the output folder.
    pub output: String,
    pub status: InputStatus,
    pub reason: Option<String>,
    /// Items the run wrote (samples of a shard folder).
    pub items: u64,
    /// Items out of the sources and into the sinks of the run (0 when not run now).
    pub frames: u64,
    pub samples: u64,
    /// What the run counted as lost (skipped or dropped), when anything.
    pub lost: Option<String>,
    pub elapsed_secs: f64,
}

impl InputReport {
    pub fn new(input: &Input, output: String, status: InputStatus, reason: Option<String>) -> Self {
        InputReport {
            input: input.name.clone(),
            output,
            status,
            reason,
            items: 0,
            frames: 0,
            samples: 0,
            lost: None,
            elapsed_secs: 0.0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BulkReport {
    pub graph: String,
    /// `i/n`.
    pub shard: String,
    pub interrupted: bool,
    pub elapsed_secs: f64,
    pub inputs: Vec<InputReport>,
}

impl BulkReport {
    /// Where a shard's report is kept in the output folder.
    pub fn file_name(&self, shard: ShardSpec) -> String {
        format!("bulk-report-shard-{}-of-{}.json", shard.index, shard.count)
    }

    pub fn count(&self, status: InputStatus) -> usize {
        self.inputs.iter().filter(|i| i.status == status).count()
    }

    /// Inputs whose output is there but lost data on the way.
    pub fn lost(&self) -> usize {
        self.inputs
            .iter()
            .filter(|i| matches!(i.status, InputStatus::Done | InputStatus::Skipped))
            .filter(|i| i.lost.is_some())
            .count()
    }

    /// Items in the outputs of this shard, done now or before.
    pub fn items(&self) -> u64 {
        self.inputs
            .iter()
            .filter(|i| matches!(i.status, InputStatus::Done | InputStatus::Skipped))
            .map(|i| i.items)
            .sum()
    }

    /// 130 when interrupted, 3 when an input failed or lost data, else 0.
    pub fn exit_code(&self) -> u8 {
        use crate::exit;
        if self.interrupted {
            exit::INTERRUPTED
        } else if self.count(InputStatus::Failed) > 0 || self.lost() > 0 {
            exit::DATA_LOST
        } else {
            exit::OK
        }
    }

    /// The end-of-run summary: totals, then one line for every input not plainly done.
    pub fn render(&self) -> String {
        let mut text = String::new();
        let _ = writeln!(
            text,
            "bulk run of {} (shard {}): {} inputs: {} done, {} skipped (done before), {} failed, {} interrupted; {} items written in {:.1} s",
            self.graph,
            self.shard,
            self.inputs.len(),
            self.count(InputStatus::Done),
            self.count(InputStatus::Skipped),
            self.count(InputStatus::Failed),
            self.count(InputStatus::Interrupted),
            self.items(),
            self.elapsed_secs
        );
        for i in &self.inputs {
            match (i.status, &i.lost) {
                (InputStatus::Failed | InputStatus::Interrupted, _) => {
                    let status = if i.status == InputStatus::Failed {
                        "failed"
                    } else {
                        "interrupted"
                    };
                    let _ = writeln!(
                        text,
                        "  {status}: {}: {}",
                        i.input,
                        i.reason.as_deref().unwrap_or("")
                    );
                }
                (_, Some(lost)) => {
                    let _ = writeln!(text, "  data lost: {}: {lost}", i.input);
                }
                _ => {}
            }
        }
        text
    }
}
