//! One graph, many processes: `dmdflow run --process` and `dmdflow up` with real processes
//! and real shared memory. The tests here share iceoryx2's files and count them, so they
//! run one at a time (`SERIAL`), and should not run beside other shared-memory tests.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, RecvTimeoutError};

static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn dmdflow() -> Command {
    Command::new(env!("CARGO_BIN_EXE_dmdflow"))
}

/// An offline graph in two processes: a camera, and two sinks of its images.
fn offline_graph(dir: &Path) -> PathBuf {
    let path = dir.join("placed.toml");
    std::fs::write(
        &path,
        r#"
[graph]
name = "procs-offline"
[nodes.camera]
op = "test-pattern"
count = 40
width = 160
height = 120
process = "camera"
[nodes.log]
op = "frame-log"
path = "frames.jsonl"
inputs.frames = "camera.image"
process = "sink"
[nodes.mcap]
op = "mcap-sink"
path = "frames.mcap"
image_encoding = "raw"
inputs.images = "camera.image"
process = "sink"
"#,
    )
    .unwrap();
    path
}

/// An online graph of a camera that runs for `count` frames at `rate_hz` and a sink, both
/// restarted on failure.
fn online_graph(dir: &Path, count: u64, rate_hz: f64, max_restarts: u64) -> PathBuf {
    let path = dir.join("online.toml");
    std::fs::write(
        &path,
        format!(
            r#"
[graph]
name = "procs-online"
mode = "online"
[nodes.camera]
op = "test-pattern"
count = {count}
width = 64
height = 48
rate_hz = {rate_hz}
process = "camera"
[nodes.sink]
op = "discard"
inputs.frames = "camera.image"
process = "sink"
[processes.camera]
restart = "on-failure"
max_restarts = {max_restarts}
backoff_ms = 0
[processes.sink]
restart = "on-failure"
max_restarts = {max_restarts}
backoff_ms = 0
"#
        ),
    )
    .unwrap();
    path
}

/// A running `dmdflow up` whose stderr lines arrive on a channel.
struct Up {
    child: Child,
    lines: Receiver<String>,
    seen: Vec<String>,
    /// Per line of `seen`, whether a wait already returned it.
    taken: Vec<bool>,
}

impl Up {
    fn start(graph: &Path, sets: &[String]) -> Up {
        Up::start_in(graph, sets, None)
    }

    /// `start`, its processes working in `cwd` (where iceoryx2 reads its config from).
    fn start_in(graph: &Path, sets: &[String], cwd: Option<&Path>) -> Up {
        let mut command = dmdflow();
        if let Some(cwd) = cwd {
            command.current_dir(cwd);
        }
        command.arg("up").arg(graph);
        for set in sets {
            command.arg("--set").arg(set);
        }
        let mut child = command
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let stderr = child.stderr.take().unwrap();
        // Far more lines than a test makes (a few per restart): a full channel would stall
        // the supervisor on its stderr.
        let (tx, lines) = crossbeam_channel::bounded(1 << 16);
        std::thread::Builder::new()
            .name("up-stderr".into())
            .spawn(move || {
                for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                    if tx.send(line).is_err() {
                        break;
                    }
                }
            })
            .unwrap();
        Up {
            child,
            lines,
            seen: Vec::new(),
            taken: Vec::new(),
        }
    }

    /// The first line starting with `prefix` that no wait returned yet, waiting for it (a
    /// minute at most: a supervisor that says nothing for that long is stuck).
    fn wait_for(&mut self, prefix: &str) -> String {
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            if let Some(i) =
                (0..self.seen.len()).find(|&i| !self.taken[i] && self.seen[i].starts_with(prefix))
            {
                self.taken[i] = true;
                return self.seen[i].clone();
            }
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(line) => {
                    self.seen.push(line);
                    self.taken.push(false);
                }
                Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => {
                    panic!("no line `{prefix}...`; saw:\n{}", self.seen.join("\n"))
                }
            }
        }
    }

    /// The pid of process `name` once it says it is up.
    fn up_pid(&mut self, name: &str) -> u32 {
        let line = self.wait_for(&format!("up: process `{name}` is up (pid "));
        pid_in(&line)
    }

    fn wait(mut self) -> (Option<i32>, Vec<String>) {
        let status = self.child.wait().unwrap();
        // The reader thread ends with the pipe (when the last child is gone); take it all.
        while let Ok(line) = self.lines.recv_timeout(Duration::from_secs(20)) {
            self.seen.push(line);
        }
        (status.code(), std::mem::take(&mut self.seen))
    }
}

impl Drop for Up {
    /// A failing test leaves no supervisor behind (its children die with it).
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

fn pid_in(line: &str) -> u32 {
    let start = line.find("(pid ").expect("a pid") + 5;
    line[start..]
        .split(')')
        .next()
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no pid in `{line}`"))
}

fn kill(pid: u32, signal: &str) {
    let status = Command::new("kill")
        .args([signal, &pid.to_string()])
        .status()
        .unwrap();
    assert!(status.success(), "kill {signal} {pid}");
}

/// iceoryx2's files: its root folder and its shared-memory segments.
/// An iceoryx2 of this test's own: a folder whose `config/iceoryx2.toml` (read by every
/// process started there: iceoryx2's project-local config) puts its files under a root and
/// shared-memory names of their own, so tests running beside this one (any test using shared
/// memory) never add to what it counts.
struct OwnIceoryx2 {
    cwd: std::path::PathBuf,
    root: std::path::PathBuf,
    prefix: String,
}

impl OwnIceoryx2 {
    fn new(dir: &Path) -> OwnIceoryx2 {
        let cwd = dir.join("iceoryx2-cwd");
        let root = dir.join("iceoryx2-root");
        let prefix = format!("dmdt{}_", std::process::id());
        std::fs::create_dir_all(cwd.join("config")).unwrap();
        std::fs::write(
            cwd.join("config/iceoryx2.toml"),
            format!(
                "[global]\nroot-path = \"{}/\"\nprefix = \"{prefix}\"\n",
                root.display()
            ),
        )
        .unwrap();
        OwnIceoryx2 { cwd, root, prefix }
    }

    /// Its files: under its root and its shared-memory objects.
    fn files(&self) -> usize {
        files_under(&self.root, &self.prefix)
    }

    /// Their names, for a failure's message.
    fn list(&self) -> String {
        let mut names = Vec::new();
        let mut dirs = vec![self.root.clone()];
        while let Some(dir) = dirs.pop() {
            for entry in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
                if entry.path().is_dir() {
                    dirs.push(entry.path());
                } else {
                    names.push(entry.path().display().to_string());
                }
            }
        }
        for entry in std::fs::read_dir("/dev/shm")
            .into_iter()
            .flatten()
            .flatten()
        {
            let name = entry.file_name().to_string_lossy().into_owned();
            if name.starts_with(&self.prefix) {
                names.push(format!("/dev/shm/{name}"));
            }
        }
        names.join("\n")
    }
}

/// The iceoryx2 files under `root` and the objects in /dev/shm named with `prefix`.
fn files_under(root: &Path, prefix: &str) -> usize {
    fn count(dir: &Path) -> usize {
        std::fs::read_dir(dir).map_or(0, |entries| {
            entries
                .flatten()
                .map(|e| {
                    let path = e.path();
                    if path.is_dir() { count(&path) } else { 1 }
                })
                .sum()
        })
    }
    let shm = std::fs::read_dir("/dev/shm").map_or(0, |entries| {
        entries
            .flatten()
            .filter(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                // iceoryx2's one management segment per root and version, made by the first
                // node and kept for the next by design (the default one lies in every
                // machine's /dev/shm that ran iceoryx2): not a process's, so not a leak.
                name.starts_with(prefix) && !name.ends_with(".global_mgmt")
            })
            .count()
    });
    count(root) + shm
}

fn open_fds(pid: u32) -> usize {
    std::fs::read_dir(format!("/proc/{pid}/fd"))
        .unwrap()
        .count()
}

fn alive(pid: u32) -> bool {
    // A zombie still has its /proc entry; its state says it is gone.
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .is_ok_and(|stat| !stat.split(") ").nth(1).is_some_and(|s| s.starts_with('Z')))
}

#[test]
fn procs_offline_run_and_up_write_the_same_bytes() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let graph = offline_graph(dir.path());
    let one = dmdflow()
        .arg("run")
        .arg(&graph)
        .args(["--set", "log.path=one.jsonl", "--set", "mcap.path=one.mcap"])
        .output()
        .unwrap();
    assert!(
        one.status.success(),
        "{}",
        String::from_utf8_lossy(&one.stderr)
    );
    let sets = [
        "log.path=up.jsonl".to_owned(),
        "mcap.path=up.mcap".to_owned(),
    ];
    let (code, lines) = Up::start(&graph, &sets).wait();
    assert_eq!(code, Some(0), "{}", lines.join("\n"));
    for (a, b) in [("one.jsonl", "up.jsonl"), ("one.mcap", "up.mcap")] {
        let a = std::fs::read(dir.path().join(a)).unwrap();
        let b = std::fs::read(dir.path().join(b)).unwrap();
        assert!(!a.is_empty());
        assert!(a == b, "{} bytes offline, {} under up", a.len(), b.len());
    }
    let lines = std::fs::read_to_string(dir.path().join("up.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 40);
}

#[test]
fn procs_the_consumer_reads_the_producers_pixels_in_place_and_keeps_the_edge_counters() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let graph = offline_graph(dir.path());
    // Started by hand, consumer first: a block edge's producer waits for its subscriber.
    let sink = dmdflow()
        .arg("run")
        .arg(&graph)
        .args(["--process", "sink", "--metrics"])
        .arg(dir.path().join("sink.json"))
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let camera = dmdflow()
        .arg("run")
        .arg(&graph)
        .args(["--process", "camera", "--metrics"])
        .arg(dir.path().join("camera.json"))
        .output()
        .unwrap();
    assert!(
        camera.status.success(),
        "{}",
        String::from_utf8_lossy(&camera.stderr)
    );
    let sink = sink.wait_with_output().unwrap();
    assert!(
        sink.status.success(),
        "{}",
        String::from_utf8_lossy(&sink.stderr)
    );
    let metrics: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("sink.json")).unwrap()).unwrap();
    let nodes = metrics["nodes"].as_array().unwrap();
    let node = |name: &str| nodes.iter().find(|n| n["node"] == name).unwrap();
    // The camera is the sink process's proxy of the camera process: same name, same ports.
    assert_eq!(node("camera")["op"], "from-process");
    for sink in ["log", "mcap"] {
        let n = node(sink);
        assert_eq!(n["items_in"], 40, "{n}");
        // Every image's pixels lay in a shared-memory sample the process held: not a copy.
        assert_eq!(n["items_in_shared_memory"], 40, "{n}");
        let input = &n["inputs"][0];
        assert_eq!(input["from"], "camera.image");
        assert_eq!(input["policy"], "block");
        assert_eq!(input["capacity"], 16);
        assert_eq!(input["delivered"], 40);
        assert_eq!(input["dropped"], 0);
    }
    // The camera process publishes to proxies of the two sinks.
    let metrics: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("camera.json")).unwrap()).unwrap();
    let ops: Vec<(&str, &str)> = metrics["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| (n["node"].as_str().unwrap(), n["op"].as_str().unwrap()))
        .collect();
    assert_eq!(
        ops,
        [
            ("camera", "test-pattern"),
            ("log", "to-process"),
            ("mcap", "to-process")
        ]
    );
}

#[test]
fn procs_a_process_started_from_a_changed_graph_is_refused_by_name() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let graph = offline_graph(dir.path());
    let out = dmdflow()
        .arg("run")
        .arg(&graph)
        .args(["--process", "sink"])
        .env("DMDFLOW_UP_FINGERPRINT", "0".repeat(64))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("graph `procs-offline`")
            && stderr.contains("(`sink`)")
            && stderr.contains(&"0".repeat(64)),
        "{stderr}"
    );
    let out = dmdflow()
        .arg("run")
        .arg(&graph)
        .args(["--process", "policy"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("no process `policy`; its processes: camera, sink"),
        "{stderr}"
    );
}

#[test]
fn procs_a_killed_process_is_restarted_and_none_outlives_a_killed_supervisor() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    // Long enough that only the kills below end it.
    let graph = online_graph(dir.path(), 1_000_000, 100.0, 3);
    let mut up = Up::start(&graph, &[]);
    let camera = up.up_pid("camera");
    up.up_pid("sink");
    kill(camera, "-9");
    let line = up.wait_for("up: process `camera` (pid ");
    assert!(
        line.contains("was killed by signal 9; restarting in 0 ms (restart 1 of 3)"),
        "{line}"
    );
    let again = up.up_pid("camera");
    assert_ne!(again, camera);
    let sink = {
        // The sink kept running through the camera's death.
        let started: Vec<&String> = up
            .seen
            .iter()
            .filter(|l| l.starts_with("up: process `sink` is up"))
            .collect();
        assert_eq!(started.len(), 1, "{:?}", up.seen);
        pid_in(started[0])
    };
    // kill -9 of the supervisor: its children die with it.
    kill(up.child.id(), "-9");
    let (code, lines) = up.wait();
    assert_eq!(code, None, "killed by a signal");
    let deadline = Instant::now() + Duration::from_secs(20);
    while (alive(again) || alive(sink)) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        !alive(again) && !alive(sink),
        "children outlived the supervisor: {}",
        lines.join("\n")
    );
}

/// iceoryx2 files in flux at the moment a restarted process says it is up: the surviving
/// process connects to it when it next looks (a connection's files), and the dead node's
/// files (six) go when a process next reclaims. Measured by hand: after each kill settles
/// the count is back to the same number; a leak grows with the cycles, far past this.
const FILES_IN_FLUX: usize = 8;

/// How long a count above the bound may take to come back. One snapshot right after the
/// restart once saw 36 files against 26 + 8 (cycle 107 of 200, the whole test in 7.5 s).
const SETTLE: Duration = Duration::from_secs(5);

/// Cycles of `kill -9` of a random process and its restart, the issue's 200 unless
/// `DMDFLOW_PROCS_CYCLES` says otherwise (45 s on this project's 2-core machine).
#[test]
fn procs_kill_cycles_leak_no_shared_memory_file_or_descriptor() {
    let _serial = serial();
    let cycles: u64 = std::env::var("DMDFLOW_PROCS_CYCLES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(200);
    let dir = tempfile::tempdir().unwrap();
    let graph = online_graph(dir.path(), 1_000_000_000, 200.0, cycles + 1);
    let iceoryx2 = OwnIceoryx2::new(dir.path());
    let before = iceoryx2.files();
    let mut up = Up::start_in(&graph, &[], Some(&iceoryx2.cwd));
    let mut pids = [up.up_pid("camera"), up.up_pid("sink")];
    let names = ["camera", "sink"];
    let supervisor = up.child.id();
    let mut steady = None;
    // SplitMix-like steps: which process dies is random but the same every run.
    let mut state: u64 = 0x9E37_79B9_7F4A_7C15;
    for cycle in 0..cycles {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let victim = (state >> 63) as usize;
        kill(pids[victim], "-9");
        let fresh = up.up_pid(names[victim]);
        assert_ne!(fresh, pids[victim]);
        pids[victim] = fresh;
        let now = (open_fds(supervisor), iceoryx2.files());
        match steady {
            None => steady = Some(now),
            Some((fds, files)) => {
                // A count within the bound at once passes; one above it must come back within
                // SETTLE (the reclaim and the survivor's reconnection), as a leak never does.
                let waited = Instant::now();
                let mut now = now;
                while (now.0 > fds || now.1 > files + FILES_IN_FLUX) && waited.elapsed() < SETTLE {
                    std::thread::sleep(Duration::from_millis(20));
                    now = (open_fds(supervisor), iceoryx2.files());
                }
                if waited.elapsed() >= Duration::from_millis(20) {
                    eprintln!(
                        "cycle {cycle}: settled to {} descriptors and {} files in {:?}",
                        now.0,
                        now.1,
                        waited.elapsed()
                    );
                }
                assert!(
                    now.0 <= fds,
                    "cycle {cycle}: the supervisor holds {} descriptors {SETTLE:?} after the restart, {fds} after the first cycle",
                    now.0
                );
                assert!(
                    now.1 <= files + FILES_IN_FLUX,
                    "cycle {cycle}: {} iceoryx2 files {SETTLE:?} after the restart, {files} after the first cycle:\n{}",
                    now.1,
                    iceoryx2.list()
                );
            }
        }
    }
    kill(supervisor, "-INT");
    let (code, lines) = up.wait();
    assert_eq!(code, Some(130), "{}", lines.join("\n"));
    let restarts = lines.iter().filter(|l| l.contains("restarting in")).count() as u64;
    assert_eq!(restarts, cycles);
    let after = iceoryx2.files();
    assert!(
        after <= before,
        "{after} iceoryx2 files after {cycles} cycles, {before} before:\n{}",
        iceoryx2.list()
    );
    assert!(
        iceoryx2.root.is_dir(),
        "the processes used the test's own iceoryx2 root {} (its config in {})",
        iceoryx2.root.display(),
        iceoryx2.cwd.display()
    );
}

/// The next action on `actions` that `wanted` accepts (by its header's frame sequence and
/// its record), waiting for it up to `limit`.
fn next_action(
    actions: &dmdflow::transport::shm::ShmSubscriber,
    limit: Duration,
    wanted: impl Fn(&dmdflow::transport::shm::ActionRecord) -> bool,
) -> u64 {
    let started = Instant::now();
    loop {
        assert!(started.elapsed() < limit, "no such action within {limit:?}");
        match actions.receive().unwrap() {
            Some((header, payload)) => {
                let record = dmdflow::transport::shm::decode_action(&payload).unwrap();
                if wanted(&record) {
                    return header.sequence;
                }
            }
            None => std::thread::sleep(Duration::from_micros(200)),
        }
    }
}

/// `dmdflow sim robot` in lockstep for `frames` frames on the services, recorded to `dir`.
fn lockstep_robot(camera: &str, actions: &str, frames: u64, dir: &Path) -> Child {
    Command::new(env!("CARGO_BIN_EXE_dmdflow"))
        .args(["sim", "robot", "--json", "--lockstep"])
        .args(["--width", "160", "--height", "120", "--seed", "7"])
        .args(["--camera-service", camera, "--action-service", actions])
        .args(["--max-steps", &frames.to_string()])
        .arg("--out")
        .arg(dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Frames, and missing-frame holds of frames `first..=last`, in a recorded episode.
fn images_and_holds_in_log(path: &Path, first: u64, last: u64) -> (u64, u64) {
    use dmdflow::frame::HoldReason;
    let log = std::fs::read(path).unwrap();
    let missing = dmdflow::transport::shm::hold_code(Some(HoldReason::MissingFrame));
    let (mut images, mut holds) = (0, 0);
    for message in mcap::MessageStream::new(&log).unwrap().map(|m| m.unwrap()) {
        match message.channel.topic.as_str() {
            dmdflow::codecs::topics::IMAGE_TOPIC => images += 1,
            "/actions" => {
                let logged: dmdflow::codecs::action_json::LoggedAction =
                    serde_json::from_slice(&message.data).unwrap();
                if (first..=last).contains(&logged.sequence) && logged.record.hold == missing {
                    holds += 1;
                }
            }
            _ => {}
        }
    }
    (images, holds)
}

/// The shipped live graph in its three processes (camera+decode, policy, guard+sink) under
/// `dmdflow up`, a lockstep episode of the simulated robot through it, and `kill -9` of the
/// policy process mid-episode: the guard holds within its deadline, the supervisor restarts
/// the policy, the episode goes on to its last frame with every frame answered, and the
/// report and the recorded log name the gap.
#[test]
fn procs_the_live_graph_survives_a_killed_policy_process_mid_episode() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    // At least a second: lockstep waits for every answer anyway, and a slow call on a loaded
    // machine must not make a gap of its own.
    let deadline_ms = crate::support::pace::live_pace().deadline_ms.max(1000.0);
    let deadline = Duration::from_secs_f64(deadline_ms / 1e3);
    let id = std::process::id();
    let camera_service = format!("dmdflow/test/procs-live/camera/{id}");
    let action_service = format!("dmdflow/test/procs-live/actions/{id}");
    let model = crate::support::models_dir().join("policy_resnet18.onnx");
    let graph = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("graphs/live.toml");
    let mut up = Up::start(
        &graph,
        &[
            format!("camera.service={camera_service}"),
            format!("robot.service={action_service}"),
            format!("policy.model={}", model.display()),
            format!("guard.deadline_ms={deadline_ms}"),
            // The camera's stream ends a few seconds after the robot's last frame.
            "camera.idle_secs=3".to_owned(),
        ],
    );
    let first_policy = up.up_pid("policy");
    up.up_pid("camera");
    up.up_pid("guard");
    // A listener beside the robot on the actions service, to kill the policy mid-episode.
    let actions = dmdflow::transport::shm::ShmSubscriber::open(&action_service).unwrap();
    let frames = 40u64;
    let robot = lockstep_robot(&camera_service, &action_service, frames, dir.path());
    // Kill the policy after its tenth move.
    let mut last_move = 0;
    for _ in 0..10 {
        last_move = next_action(&actions, Duration::from_secs(120), |r| !r.is_hold());
    }
    kill(first_policy, "-9");
    let killed = Instant::now();
    next_action(&actions, Duration::from_secs(30), |r| r.is_hold());
    let first_hold = killed.elapsed();
    // The stated bound is the deadline and a watchdog tick (a quarter deadline): 1.25
    // deadlines. A machine loaded by a build beside it (the restarted policy loads its model
    // at the same moment) was measured at up to 1.9; twice the deadline and half a second
    // still tells a guard that holds from one that leaves the robot waiting.
    let bound = deadline * 2 + Duration::from_millis(500);
    assert!(
        first_hold < bound,
        "first hold {first_hold:?} after the kill (deadline {deadline:?})"
    );
    let restarted = up.wait_for(&format!(
        "up: process `policy` (pid {first_policy}) was killed by signal 9; restarting"
    ));
    let second_policy = up.up_pid("policy");
    assert_ne!(second_policy, first_policy, "{restarted}");

    let out = robot.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "robot: {stderr}");
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let episode = &report["episodes"][0];
    assert_eq!(episode["frames"], frames, "{report:#}");
    // Lockstep: the robot stepped only on an answer, so every frame got one.
    assert!(episode["actions"].as_u64().unwrap() >= frames, "{report:#}");
    // The gap of the kill: the first after the last move seen (the frame after it was in
    // the policy, or about to be, when it died).
    let gap = episode["gaps"]
        .as_array()
        .unwrap()
        .iter()
        .find(|g| g["first_sequence"].as_u64().unwrap() > last_move)
        .unwrap_or_else(|| panic!("no gap after frame {last_move}: {report:#}"));
    let (first, last) = (
        gap["first_sequence"].as_u64().unwrap(),
        gap["last_sequence"].as_u64().unwrap(),
    );
    assert!(
        first <= last_move + 2,
        "the gap began when the policy died: {report:#}"
    );
    assert!(
        gap["reasons"]["missing-frame"].as_u64().unwrap() >= 1,
        "{report:#}"
    );
    // The restarted policy drove the rest of the episode.
    assert!(last < frames - 1, "no move after the gap: {report:#}");
    let answer_ms = gap["answer_ms_max"].as_f64().unwrap();
    assert!(answer_ms < bound.as_secs_f64() * 1e3, "{report:#}");
    // The log has every frame and the gap's holds.
    let (images, holds) =
        images_and_holds_in_log(&dir.path().join("episode-000.mcap"), first, last);
    assert_eq!(images, frames, "every frame recorded");
    assert!(
        holds >= gap["frames"].as_u64().unwrap(),
        "the gap's holds are recorded"
    );

    let (code, lines) = up.wait();
    let text = lines.join("\n");
    eprintln!(
        "policy killed after frame {last_move}; first hold {first_hold:?} later; its gap: {gap}; dmdflow up exited {code:?}"
    );
    // What the policy's death cost is counted, not hidden: the guard's missing-frame skips
    // for the frames whose action never came, so the graph's code is 3 (data lost).
    assert_eq!(code, Some(3), "{text}");
    assert!(text.contains("x missing-frame"), "{text}");
}
