//! `dmdflow up GRAPH`: the supervisor of a placed graph. It starts one child `dmdflow run
//! GRAPH --process NAME` (this same executable) per process of the graph, ties their lives to
//! its own (each child gets SIGKILL when the supervisor dies, even by `kill -9`; on its own
//! exit it stops them), hears from each that it started (healthy), restarts a failed one by
//! its `[processes.NAME]` policy, and exits with the first final failure's code (0 when every
//! process exited 0). The children find each other by the graph's fingerprint, which the
//! supervisor hands them: a child whose graph file changed since refuses to run.

use std::io::Read;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::PathBuf;
use std::process::{Child, Command};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::exit;
use crate::graph::{self, Graph, Restart, Supervision};

/// The fingerprint `dmdflow up` started from, for its children to compare with theirs.
const FINGERPRINT_ENV: &str = "DMDFLOW_UP_FINGERPRINT";
/// The descriptor a child writes one byte to once its nodes are started.
const READY_FD_ENV: &str = "DMDFLOW_UP_READY_FD";
/// The descriptor number the ready pipe has in the child.
const READY_FD: i32 = 3;
/// How often the supervisor looks at its children.
const TICK: Duration = Duration::from_millis(20);
/// How long stopped children have to finish (flush, keep outputs) before they are killed.
const STOP_GRACE: Duration = Duration::from_secs(10);

#[derive(Debug, clap::Args)]
pub struct UpArgs {
    /// A graph whose nodes name their `process`, and what `run` takes beside it.
    #[command(flatten)]
    graph: super::graph_args::GraphArgs,
}

/// Where process `process` of `dmdflow up --metrics FILE` writes its metrics.
pub fn process_metrics_path(file: &std::path::Path, process: &str) -> PathBuf {
    let stem = file.file_stem().unwrap_or_default().to_string_lossy();
    let name = match file.extension() {
        Some(ext) => format!("{stem}.{process}.{}", ext.to_string_lossy()),
        None => format!("{stem}.{process}"),
    };
    file.with_file_name(name)
}

/// What `run --process` needs: the process, and whom to tell that it started.
pub struct ProcessRun {
    pub name: String,
    pub ready: Option<Box<dyn FnOnce() + Send>>,
}

/// Why a child of `dmdflow up` must not run.
#[derive(Debug, thiserror::Error)]
pub enum ChildError {
    #[error(transparent)]
    UnknownProcess(#[from] crate::runtime::process::UnknownProcess),
    #[error(
        "graph `{graph}` ({path}): this process (`{process}`) loaded a graph of fingerprint {found}, but `dmdflow up` started the others from fingerprint {expected}: the graph file or its --set changed since; restart `dmdflow up`"
    )]
    Changed {
        graph: String,
        path: String,
        process: String,
        expected: String,
        found: String,
    },
    #[error("{READY_FD_ENV}=`{0}` is not a descriptor number")]
    ReadyFd(String),
}

/// Checks `dmdflow run --process NAME` against the graph and, under `dmdflow up`, against
/// the graph the supervisor started from.
pub fn child_of_up(graph: &Graph, name: &str) -> Result<ProcessRun, ChildError> {
    crate::runtime::process::find_process(graph, name)?;
    if let Ok(expected) = std::env::var(FINGERPRINT_ENV) {
        let found = graph.fingerprint();
        if found != expected {
            return Err(ChildError::Changed {
                graph: graph.name.clone(),
                path: graph.path.display().to_string(),
                process: name.to_owned(),
                expected,
                found,
            });
        }
    }
    let ready = match std::env::var(READY_FD_ENV) {
        Ok(text) => {
            let fd: i32 = text
                .parse()
                .map_err(|_| ChildError::ReadyFd(text.clone()))?;
            let tell: Box<dyn FnOnce() + Send> = Box::new(move || {
                use std::os::fd::FromRawFd;
                // SAFETY: the supervisor opened this descriptor for us alone (the write end
                // of its ready pipe, placed at READY_FD before exec); nothing else in this
                // process owns it, and the File closes it after the one write.
                let mut file = unsafe { std::fs::File::from_raw_fd(fd) };
                // A supervisor that is gone cannot hear it; the run goes on regardless.
                let _ = std::io::Write::write_all(&mut file, b"r");
            });
            Some(tell)
        }
        Err(_) => None,
    };
    Ok(ProcessRun {
        name: name.to_owned(),
        ready,
    })
}

/// Where a supervised process stands.
enum State {
    /// Running; `ready` once it said its nodes started.
    Running {
        child: Child,
        since: Instant,
        ready: Arc<AtomicBool>,
        listener: Option<JoinHandle<()>>,
    },
    /// Waiting to be started again.
    Backoff { until: Instant },
    /// Exited for good (a failure's code is handed up when it happens).
    Done,
}

struct Supervised {
    name: String,
    supervision: Supervision,
    restarts: u64,
    state: State,
    /// The code it finished with: 0, or a finished run's warning (data lost, nothing
    /// written), which the graph's exit code carries.
    finished: u8,
}

/// `dmdflow up GRAPH`.
pub fn up(args: &UpArgs, quiet: bool) -> anyhow::Result<u8> {
    let Some(overrides) = super::console::parse_overrides(&args.graph.set)? else {
        return Ok(exit::INVALID);
    };
    let graph = match graph::load(&args.graph.file, &overrides) {
        Ok(g) => g,
        Err(report) => {
            super::console::print_report(&report);
            return Ok(exit::INVALID);
        }
    };
    let fingerprint = graph.fingerprint();
    let interrupt = super::console::interrupt_flag();
    let mut processes: Vec<Supervised> = Vec::new();
    for process in &graph.processes {
        let state = start(args, &process.name, &fingerprint, quiet)?;
        processes.push(Supervised {
            name: process.name.clone(),
            supervision: process.supervision.clone(),
            restarts: 0,
            state,
            finished: exit::OK,
        });
    }
    let mut failure: Option<u8> = None;
    loop {
        if interrupt.load(Ordering::SeqCst) {
            stop_all(&mut processes, libc::SIGINT);
            return Ok(exit::INTERRUPTED);
        }
        for p in &mut processes {
            if let Some(code) = watch(p, args, &fingerprint, quiet)? {
                failure.get_or_insert(code);
            }
        }
        if let Some(code) = failure {
            eprintln!("up: stopping the other processes of graph `{}`", graph.name);
            stop_all(&mut processes, libc::SIGINT);
            return Ok(code);
        }
        if processes.iter().all(|p| matches!(p.state, State::Done)) {
            let warning = processes
                .iter()
                .map(|p| p.finished)
                .find(|&c| c != exit::OK);
            if let Some(code) = warning {
                eprintln!(
                    "up: every process of graph `{}` finished; one reported a warning: exit code {code}",
                    graph.name
                );
                return Ok(code);
            }
            if !quiet {
                eprintln!("up: every process of graph `{}` exited 0", graph.name);
            }
            return Ok(exit::OK);
        }
        std::thread::sleep(TICK);
    }
}

/// One look at a process: reaps it, restarts it, or times its start out. Some(code) when
/// it failed for good.
fn watch(
    p: &mut Supervised,
    args: &UpArgs,
    fingerprint: &str,
    quiet: bool,
) -> anyhow::Result<Option<u8>> {
    match &mut p.state {
        State::Done => Ok(None),
        State::Backoff { until } => {
            if Instant::now() >= *until {
                p.state = start(args, &p.name, fingerprint, quiet)?;
            }
            Ok(None)
        }
        State::Running {
            child,
            since,
            ready,
            listener,
        } => {
            let pid = child.id();
            let Some(status) = child.try_wait()? else {
                let timeout = Duration::from_millis(p.supervision.health_timeout_ms);
                if !ready.load(Ordering::SeqCst) && since.elapsed() > timeout {
                    eprintln!(
                        "up: process `{}` (pid {pid}) did not start its nodes within health_timeout_ms = {}: killing it",
                        p.name, p.supervision.health_timeout_ms
                    );
                    // Reaped, and judged a failure, at the next look.
                    let _ = child.kill();
                    ready.store(true, Ordering::SeqCst);
                }
                return Ok(None);
            };
            if let Some(listener) = listener.take() {
                // The child's end of the pipe closed with it, so the listener has returned.
                let _ = listener.join();
            }
            let (code, how) = match (status.code(), status.signal()) {
                (Some(code), _) => (
                    u8::try_from(code).unwrap_or(exit::ERROR),
                    format!("exited with code {code}"),
                ),
                (None, Some(signal)) => (
                    u8::try_from(128 + signal).unwrap_or(exit::ERROR),
                    format!("was killed by signal {signal}"),
                ),
                (None, None) => (exit::ERROR, "ended".to_owned()),
            };
            if code == exit::OK {
                if !quiet {
                    eprintln!("up: process `{}` (pid {pid}) exited 0", p.name);
                }
                p.state = State::Done;
                return Ok(None);
            }
            // A run that reached its end, with a warning in its report: finished, not failed
            // (starting a finished source again would wait for a stream that is over).
            if code == exit::DATA_LOST || code == exit::NOTHING_WRITTEN {
                eprintln!(
                    "up: process `{}` (pid {pid}) finished with code {code} (see its report above); not restarted",
                    p.name
                );
                p.finished = code;
                p.state = State::Done;
                return Ok(None);
            }
            let may_restart = p.supervision.restart == Restart::OnFailure
                && p.restarts < p.supervision.max_restarts;
            if may_restart {
                // Doubling, bounded so a long-failing process is retried at least every minute.
                let backoff = p
                    .supervision
                    .backoff_ms
                    .saturating_mul(1u64 << p.restarts.min(16))
                    .min(60_000);
                p.restarts += 1;
                eprintln!(
                    "up: process `{}` (pid {pid}) {how}; restarting in {backoff} ms (restart {} of {})",
                    p.name, p.restarts, p.supervision.max_restarts
                );
                p.state = State::Backoff {
                    until: Instant::now() + Duration::from_millis(backoff),
                };
                return Ok(None);
            }
            let why = match p.supervision.restart {
                Restart::Never => "restart = \"never\"".to_owned(),
                Restart::OnFailure => format!(
                    "its {} restarts (max_restarts) are spent",
                    p.supervision.max_restarts
                ),
            };
            eprintln!(
                "up: process `{}` (pid {pid}) {how}; {why}: the graph fails with code {code}",
                p.name
            );
            p.state = State::Done;
            Ok(Some(code))
        }
    }
}

/// Starts `dmdflow run GRAPH --process NAME`, tied to this process's life.
fn start(args: &UpArgs, name: &str, fingerprint: &str, quiet: bool) -> anyhow::Result<State> {
    let exe = std::env::current_exe()?;
    let (mut reader, writer) = std::io::pipe()?;
    let writer_fd = std::os::fd::AsRawFd::as_raw_fd(&writer);
    let supervisor = std::process::id() as libc::pid_t;
    let mut command = Command::new(exe);
    command
        .arg("run")
        .arg(&args.graph.file)
        .arg("--process")
        .arg(name);
    for set in &args.graph.set {
        command.arg("--set").arg(set);
    }
    if quiet {
        command.arg("--quiet");
    }
    if let Some(metrics) = &args.graph.metrics {
        command
            .arg("--metrics")
            .arg(process_metrics_path(metrics, name));
        if args.graph.stamp_frames {
            command.arg("--stamp-frames");
        }
    }
    command
        .env(FINGERPRINT_ENV, fingerprint)
        .env(READY_FD_ENV, READY_FD.to_string());
    // SAFETY: only async-signal-safe calls between fork and exec (prctl, getppid, kill,
    // dup2, fcntl), touching no memory of the parent's but these integers.
    unsafe {
        command.pre_exec(move || {
            // The child dies with the thread that forked it: the supervisor's main thread,
            // which lives as long as the supervisor. Covers `kill -9` of the supervisor.
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL as libc::c_ulong) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // The supervisor died before the line above took effect: go now.
            if libc::getppid() != supervisor {
                libc::kill(libc::getpid(), libc::SIGKILL);
            }
            if writer_fd == READY_FD {
                // dup2 onto itself keeps close-on-exec; clear it instead.
                if libc::fcntl(READY_FD, libc::F_SETFD, 0) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
            } else if libc::dup2(writer_fd, READY_FD) < 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let child = command.spawn()?;
    // Only the child holds the write end now, so the pipe ends when the child does.
    drop(writer);
    let pid = child.id();
    if !quiet {
        eprintln!("up: process `{name}` started (pid {pid})");
    }
    let ready = Arc::new(AtomicBool::new(false));
    let listener = {
        let ready = ready.clone();
        let name = name.to_owned();
        std::thread::Builder::new()
            .name(format!("up:{name}"))
            .spawn(move || {
                let mut byte = [0u8; 1];
                let said = matches!(reader.read(&mut byte), Ok(1));
                // Closed before saying so, so a child that is up holds no descriptor here.
                drop(reader);
                if said {
                    ready.store(true, Ordering::SeqCst);
                    if !quiet {
                        eprintln!("up: process `{name}` is up (pid {pid})");
                    }
                }
            })?
    };
    Ok(State::Running {
        child,
        since: Instant::now(),
        ready,
        listener: Some(listener),
    })
}

/// Asks every running child to stop (`signal`), waits for them within the grace, then kills
/// what is left; every child is reaped.
fn stop_all(processes: &mut [Supervised], signal: libc::c_int) {
    for p in processes.iter_mut() {
        if let State::Running { child, .. } = &p.state {
            // SAFETY: kill(2) on the pid of a child not yet reaped (so not reused).
            unsafe {
                libc::kill(child.id() as libc::pid_t, signal);
            }
        }
    }
    let deadline = Instant::now() + STOP_GRACE;
    for p in processes.iter_mut() {
        if let State::Running {
            child, listener, ..
        } = &mut p.state
        {
            while matches!(child.try_wait(), Ok(None)) && Instant::now() < deadline {
                std::thread::sleep(TICK);
            }
            let _ = child.kill();
            let _ = child.wait();
            if let Some(listener) = listener.take() {
                let _ = listener.join();
            }
        }
        if !matches!(p.state, State::Done) {
            p.state = State::Done;
        }
    }
}
