//! Who trains the policies of `sim experiment`: `dmdflow train` (the built-in network) or the
//! paper's ResNet-18 in PyTorch (`tools/train_policy.py`). This module owns the one call to
//! each, the check that the chosen trainer is there before a policy needs it, what a train
//! stamp vouches for beyond the command line, and how results.json names the trainer.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use anyhow::Context;
use clap::ValueEnum;
use serde::Serialize;

use super::stamp::files_digest;
use super::{ExperimentArgs, Method, Replicate, Stage};

/// The trainer of every arm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Trainer {
    /// `dmdflow train`: the built-in convolutional network (src/train/).
    Dmdflow,
    /// `tools/train_policy.py train --arch resnet18`: the paper's ResNet-18 in PyTorch.
    Torch,
}

impl Trainer {
    pub fn name(self) -> &'static str {
        match self {
            Trainer::Dmdflow => "dmdflow",
            Trainer::Torch => "torch",
        }
    }

    /// The replicate's folder for this trainer's policies. Each trainer has its own, so a run
    /// resumed with the other trainer never finds (or overwrites) the first one's policies,
    /// and the built-in trainer's folder is where it always was.
    pub fn policies_folder(self) -> &'static str {
        match self {
            Trainer::Dmdflow => "policies",
            Trainer::Torch => "policies-torch",
        }
    }

    /// The learning rate when `--lr` is not given: 10x `dmdflow train`'s default for the
    /// built-in network (so that 1000 steps converge), the paper's Adam rate for ResNet-18.
    pub fn default_lr(self) -> f64 {
        match self {
            Trainer::Dmdflow => 1e-3,
            Trainer::Torch => 1e-4,
        }
    }
}

/// Where `--python` points when not given: the test venv of docs/testing.md, relative to
/// the current folder as `--graphs` is (the experiment runs from the repository's root).
pub const DEFAULT_PYTHON: &str = ".venv/bin/python";
/// Where `--torch-script` points when not given, relative to the current folder.
pub const DEFAULT_SCRIPT: &str = "tools/train_policy.py";
/// What `tools/train_policy.py train` imports on the way to a policy.onnx from shards
/// (tests/requirements-torch.txt): probed before the first policy so that a venv without them
/// fails once, naming the module, instead of once per policy.
const TORCH_MODULES: [&str; 6] = [
    "torch",
    "torchvision",
    "onnx",
    "onnxruntime",
    "onnxscript",
    "PIL",
];

impl ExperimentArgs {
    /// The learning rate every policy trains with.
    pub fn lr(&self) -> f64 {
        self.lr.unwrap_or_else(|| self.trainer.default_lr())
    }

    pub(super) fn python(&self) -> PathBuf {
        self.python
            .clone()
            .unwrap_or_else(|| PathBuf::from(DEFAULT_PYTHON))
    }

    pub(super) fn torch_script(&self) -> PathBuf {
        self.torch_script
            .clone()
            .unwrap_or_else(|| PathBuf::from(DEFAULT_SCRIPT))
    }
}

/// Refuses options of the other trainer, and, when policies are to be trained with PyTorch,
/// a missing interpreter, script or weights file: before any stage runs, not after minutes of
/// recording and augmenting.
pub fn check_options(args: &ExperimentArgs) -> anyhow::Result<()> {
    if args.trainer == Trainer::Dmdflow {
        let given = [
            ("--python", args.python.is_some()),
            ("--torch-script", args.torch_script.is_some()),
            ("--torch-weights", args.torch_weights.is_some()),
        ];
        if let Some((flag, _)) = given.iter().find(|(_, set)| *set) {
            anyhow::bail!("{flag} is for --trainer torch, and the trainer is dmdflow");
        }
        return Ok(());
    }
    if args.until < Stage::Train {
        return Ok(());
    }
    let cwd = std::env::current_dir().map_or_else(|_| "?".to_owned(), |d| d.display().to_string());
    let python = args.python();
    anyhow::ensure!(
        python.is_file(),
        "--trainer torch runs {} with a Python that has PyTorch, and there is no {} (--python{}, relative to the current folder {cwd}): make the venv as docs/testing.md says (.venv with tests/requirements-torch.txt) or name one with --python",
        args.torch_script().display(),
        python.display(),
        if args.python.is_none() {
            format!("'s default {DEFAULT_PYTHON}")
        } else {
            String::new()
        },
    );
    let script = args.torch_script();
    anyhow::ensure!(
        script.is_file(),
        "--trainer torch needs the PyTorch trainer, and there is no {} (--torch-script{}, relative to the current folder {cwd}): run from the repository's root or name it with --torch-script",
        script.display(),
        if args.torch_script.is_none() {
            format!("'s default {DEFAULT_SCRIPT}")
        } else {
            String::new()
        },
    );
    if let Some(weights) = &args.torch_weights {
        anyhow::ensure!(
            weights.is_file(),
            "--torch-weights: no such file {} (torchvision's ImageNet ResNet-18, resnet18-f37072fd.pth)",
            weights.display()
        );
    }
    Ok(())
}

/// Fails, saying what is missing, when the chosen trainer cannot run: a build without
/// `dmdflow train`, or a Python that cannot import what the PyTorch trainer needs.
pub fn require(args: &ExperimentArgs, exe: &Path) -> anyhow::Result<()> {
    match args.trainer {
        Trainer::Dmdflow => require_dmdflow_train(exe),
        Trainer::Torch => require_torch(&args.python()),
    }
}

/// Fails, saying so, when this build has no `dmdflow train` (the trainer of issue #12).
fn require_dmdflow_train(exe: &Path) -> anyhow::Result<()> {
    let probe = Command::new(exe)
        .args(["train", "--help"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .with_context(|| format!("starting {} train --help", exe.display()))?;
    anyhow::ensure!(
        probe.success(),
        "train: {} has no `train` command (`dmdflow train --help` exited with {:?}); the train stage needs the trainer",
        exe.display(),
        probe.code()
    );
    Ok(())
}

fn require_torch(python: &Path) -> anyhow::Result<()> {
    let imports = format!("import {}", TORCH_MODULES.join(", "));
    let probe = Command::new(python)
        .args(["-c", &imports])
        .output()
        .with_context(|| format!("train: starting {} -c '{imports}'", python.display()))?;
    if probe.status.success() {
        return Ok(());
    }
    let stderr = String::from_utf8_lossy(&probe.stderr);
    let last = stderr.lines().last().unwrap_or("no message");
    anyhow::bail!(
        "train: --trainer torch: {} cannot `{imports}` ({last}): install tests/requirements-torch.txt into it, or name another with --python",
        python.display()
    )
}

/// The train call of one policy, the one place each trainer is called: every method gets the
/// same steps, batch, input size, learning rate, seed and threads, whichever trainer.
pub fn command(
    args: &ExperimentArgs,
    exe: &Path,
    r: &Replicate,
    shard_dirs: &[PathBuf],
    out: &Path,
    method: Method,
    quiet: bool,
) -> Command {
    let mut command = match args.trainer {
        Trainer::Dmdflow => {
            let mut c = Command::new(exe);
            c.arg("train");
            c
        }
        Trainer::Torch => {
            let mut c = Command::new(args.python());
            c.arg(args.torch_script()).arg("train");
            c
        }
    };
    command.args(shard_dirs).arg("--out").arg(out);
    if args.trainer == Trainer::Torch {
        command.args(["--arch", "resnet18"]);
        if let Some(weights) = &args.torch_weights {
            command.arg("--weights").arg(weights);
        }
    }
    if method.real_only() {
        command.arg("--real-only");
    }
    if method.augment_images() {
        command.arg("--augment-images");
    }
    // Both trainers take the budget under the same names.
    command
        .arg("--steps")
        .arg(args.train_steps.to_string())
        .arg("--batch")
        .arg(args.batch.to_string())
        .arg("--input-size")
        .arg(args.input_size.to_string())
        .arg("--lr")
        .arg(args.lr().to_string())
        .arg("--seed")
        .arg(r.seed.to_string())
        .arg("--threads")
        .arg(args.threads.to_string());
    if args.trainer == Trainer::Torch {
        // CUDA where PyTorch sees it, the CPU otherwise (then deterministic for the seed).
        command.args(["--device", "auto"]);
    }
    if quiet {
        command.arg("--quiet");
    }
    command
}

/// What a train stamp vouches for besides the command line and the program: the shards'
/// manifests (`shard_inputs`), and for the PyTorch trainer its script's and weights' bytes,
/// so an edited trainer retrains. The built-in trainer's is the dmdflow program itself.
pub fn stamp_inputs(args: &ExperimentArgs, shard_inputs: String) -> anyhow::Result<String> {
    if args.trainer == Trainer::Dmdflow {
        return Ok(shard_inputs);
    }
    let mut files = vec![args.torch_script()];
    files.extend(args.torch_weights.clone());
    Ok(format!("{shard_inputs}{}", files_digest(&files)?))
}

/// The trainer as results.json names it; for PyTorch also the script's and weights' SHA-256
/// and the torch version and device every policy's report.json gives (one entry each).
pub fn describe(
    args: &ExperimentArgs,
    policy_dirs: &[PathBuf],
) -> anyhow::Result<serde_json::Value> {
    if args.trainer == Trainer::Dmdflow {
        return Ok(serde_json::json!({ "name": args.trainer.name(), "command": "dmdflow train" }));
    }
    let sha256 = |path: &Path| -> anyhow::Result<String> {
        let (hex, _) = crate::output::sha256_file(path)
            .with_context(|| format!("reading {}", path.display()))?;
        Ok(hex)
    };
    let script = args.torch_script();
    let weights = match &args.torch_weights {
        Some(path) => Some(sha256(path)?),
        None => None,
    };
    let mut ran_on = std::collections::BTreeSet::new();
    for dir in policy_dirs {
        let path = dir.join("report.json");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading the training report {}", path.display()))?;
        let report: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("{} is not JSON", path.display()))?;
        let field = |key: &str| {
            report[key].as_str().map(str::to_owned).with_context(|| {
                format!(
                    "{}: no text `{key}` (not train_policy.py's report)",
                    path.display()
                )
            })
        };
        ran_on.insert(format!("torch {} on {}", field("torch")?, field("device")?));
    }
    Ok(serde_json::json!({
        "name": args.trainer.name(),
        "command": format!("{} train --arch resnet18", script.display()),
        "script_sha256": sha256(&script)?,
        "imagenet_weights_sha256": weights,
        "ran_on": ran_on,
    }))
}

/// The trainer in words, for results.md.
pub fn words(args: &ExperimentArgs) -> &'static str {
    match (args.trainer, args.torch_weights.is_some()) {
        (Trainer::Dmdflow, _) => "`dmdflow train` (the built-in network)",
        (Trainer::Torch, false) => {
            "`tools/train_policy.py` (PyTorch ResNet-18, the paper's recipe, random initialisation)"
        }
        (Trainer::Torch, true) => {
            "`tools/train_policy.py` (PyTorch ResNet-18, the paper's recipe, from ImageNet weights)"
        }
    }
}
