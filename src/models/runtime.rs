//! Finding and loading the real ONNX Runtime: the shared library shipped inside the PyPI
//! `onnxruntime` wheel, loaded once per process, and sessions opened on it with the execution
//! provider a graph asks for.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::environment::Environment;
use ort::session::Session;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// The ONNX Runtime release the project is built and tested against.
pub const ORT_VERSION: &str = "1.31.1";

const INSTALL_HINT: &str = "install it with `python3 -m venv .venv && .venv/bin/pip install onnxruntime==1.31.1` (from the repository root), or set ORT_DYLIB_PATH to a libonnxruntime.so";

#[derive(Debug, Clone, thiserror::Error)]
pub enum RuntimeError {
    #[error("ONNX Runtime not found (looked at {looked}); {INSTALL_HINT}")]
    NotFound { looked: String },
    #[error("cannot load ONNX Runtime from {}: {detail}; {INSTALL_HINT}", path.display())]
    Load { path: PathBuf, detail: String },
    #[error("cannot open model {}: {detail}", path.display())]
    Session { path: PathBuf, detail: String },
    #[error("execution provider {provider} is not available in this build: {detail}")]
    Provider {
        provider: &'static str,
        detail: String,
    },
}

/// Where models run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Device {
    /// ONNX Runtime's CPU execution provider.
    #[default]
    Cpu,
    /// The CUDA execution provider (needs the GPU build of ONNX Runtime, `onnxruntime-gpu`).
    Cuda,
    /// The TensorRT execution provider (needs the GPU build with TensorRT).
    Tensorrt,
}

/// Where the library is looked for: `ORT_DYLIB_PATH`, then a `.venv` in the working
/// directory, beside the executable, or in the source tree, or any folder above them.
struct Search {
    /// Whether `ORT_DYLIB_PATH` named a file (the first of `files`).
    from_env: bool,
    /// Candidate library paths, most specific first.
    files: Vec<PathBuf>,
    /// The folders whose `.venv/lib/python*` was looked in.
    roots: Vec<PathBuf>,
}

impl Search {
    fn new() -> Search {
        let mut files: Vec<PathBuf> = std::env::var_os("ORT_DYLIB_PATH")
            .map(PathBuf::from)
            .into_iter()
            .collect();
        let from_env = !files.is_empty();
        let mut roots: Vec<PathBuf> = Vec::new();
        if let Ok(cwd) = std::env::current_dir() {
            roots.extend(cwd.ancestors().map(Path::to_path_buf));
        }
        if let Ok(exe) = std::env::current_exe() {
            roots.extend(exe.ancestors().skip(1).map(Path::to_path_buf));
        }
        roots.push(PathBuf::from(env!("CARGO_MANIFEST_DIR")));
        let mut seen = std::collections::HashSet::new();
        roots.retain(|root| seen.insert(root.clone()));
        for root in &roots {
            let Ok(entries) = std::fs::read_dir(root.join(".venv/lib")) else {
                continue;
            };
            let mut pythons: Vec<PathBuf> =
                entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
            pythons.sort();
            for python in pythons {
                files.push(python.join(format!(
                    "site-packages/onnxruntime/capi/libonnxruntime.so.{ORT_VERSION}"
                )));
            }
        }
        Search {
            from_env,
            files,
            roots,
        }
    }

    /// What was looked at, for the error: the candidates, or where a `.venv` was looked for.
    fn looked(&self) -> String {
        let env = if self.from_env {
            ""
        } else {
            "ORT_DYLIB_PATH unset; "
        };
        if self.files.is_empty() {
            format!("{env}no .venv/lib/python* in {}", first_six(&self.roots))
        } else {
            format!("{env}{}", first_six(&self.files))
        }
    }
}

/// Up to six paths, comma-separated, with ", ..." when there are more.
fn first_six(paths: &[PathBuf]) -> String {
    let shown: Vec<String> = paths
        .iter()
        .take(6)
        .map(|p| p.display().to_string())
        .collect();
    let more = if paths.len() > 6 { ", ..." } else { "" };
    format!("{}{more}", shown.join(", "))
}

/// The process's ONNX Runtime environment, loaded on first use.
pub fn environment() -> Result<&'static Environment, RuntimeError> {
    static ENV: OnceLock<Result<Environment, RuntimeError>> = OnceLock::new();
    ENV.get_or_init(|| {
        let search = Search::new();
        let path = search
            .files
            .iter()
            .find(|p| p.is_file())
            .cloned()
            .ok_or_else(|| RuntimeError::NotFound {
                looked: search.looked(),
            })?;
        let builder = ort::init_from(&path).map_err(|e| RuntimeError::Load {
            path: path.clone(),
            detail: e.to_string(),
        })?;
        builder
            .with_name("dmdflow")
            .build()
            .map_err(|e| RuntimeError::Load {
                path,
                detail: e.to_string(),
            })
    })
    .as_ref()
    .map_err(Clone::clone)
}

/// What ONNX Runtime's intra-op threads do between runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IdleThreads {
    /// Spin a while for the next piece of work (ONNX Runtime's default): the fastest for a
    /// model run back to back, offline.
    Spin,
    /// Sleep at once: a live policy runs once a frame, and its spinning threads would keep
    /// the cores from the other stages of the loop. Measured with `dmdflow bench live` on
    /// the three-process live graph at 30 Hz (2 cores, 2 threads): p99 6.5 ms spinning
    /// against 2.3 ms with one thread, the one-process graph's 2.2 ms.
    Sleep,
}

/// Opens a model on the chosen device with `threads` intra-op threads (0: ONNX Runtime's
/// default).
pub fn open_session(
    path: &Path,
    device: Device,
    threads: usize,
    idle: IdleThreads,
) -> Result<Session, RuntimeError> {
    let env = environment()?;
    if !path.is_file() {
        return Err(RuntimeError::Session {
            path: path.to_path_buf(),
            detail: "no such file".into(),
        });
    }
    let fail = |e: ort::Error| RuntimeError::Session {
        path: path.to_path_buf(),
        detail: e.to_string(),
    };
    let mut builder = Session::builder(env).map_err(fail)?;
    let setting = |e: ort::Error<ort::session::builder::SessionBuilder>| RuntimeError::Session {
        path: path.to_path_buf(),
        detail: e.to_string(),
    };
    if idle == IdleThreads::Sleep {
        builder = builder.with_intra_op_spinning(false).map_err(setting)?;
    }
    if threads > 0 {
        builder = builder.with_intra_threads(threads).map_err(setting)?;
    }
    let provider = match device {
        Device::Cpu => None,
        Device::Cuda => Some(("CUDA", ort::ep::CUDA::default().build().error_on_failure())),
        Device::Tensorrt => Some((
            "TensorRT",
            ort::ep::TensorRT::default().build().error_on_failure(),
        )),
    };
    if let Some((name, dispatch)) = provider {
        // With the CPU-only wheel this fails: say what to install instead of falling back.
        builder = builder.with_execution_providers([dispatch]).map_err(|e| RuntimeError::Provider {
            provider: name,
            detail: format!("{e}; it needs the GPU build of ONNX Runtime (`pip install onnxruntime-gpu=={ORT_VERSION}`, with CUDA and cuDNN{}) found through ORT_DYLIB_PATH", if name == "TensorRT" { " and TensorRT" } else { "" }),
        })?;
    }
    builder.commit_from_file(path).map_err(fail)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn not_finding_a_venv_says_where_it_looked() {
        let search = Search {
            from_env: false,
            files: Vec::new(),
            roots: vec![
                PathBuf::from("/work/clone/out"),
                PathBuf::from("/work/clone"),
            ],
        };
        let looked = search.looked();
        assert_eq!(
            looked,
            "ORT_DYLIB_PATH unset; no .venv/lib/python* in /work/clone/out, /work/clone"
        );
        let search = Search {
            from_env: false,
            files: vec![PathBuf::from(
                "/x/.venv/lib/python3.11/site-packages/onnxruntime/capi/libonnxruntime.so.1.31.1",
            )],
            roots: vec![PathBuf::from("/x")],
        };
        assert_eq!(
            search.looked(),
            "ORT_DYLIB_PATH unset; /x/.venv/lib/python3.11/site-packages/onnxruntime/capi/libonnxruntime.so.1.31.1"
        );
    }
}
