//! Seeded mutation fuzzing over real files: the MCAP reader and inspector, each message
//! codec (Foxglove protobuf and JSON, ROS 2 CDR), the strict JPEG/PNG decoder, the graph
//! loader and the shared-memory frame header. Every input is a real file (or a message taken
//! from one) with a few seeded mutations: bit flips, boundary values written over 1, 2, 4 or
//! 8 bytes, cut-outs, duplicated runs and truncation. An execution fails on a panic, on
//! taking longer than `HANG_SECS`, or on asking the allocator for more than
//! `ALLOC_LIMIT_BYTES` at once (a size read from the input and trusted); the input that
//! failed is written to `target/tmp/fuzz-findings/`. No coverage guidance: cargo-fuzz
//! (libFuzzer) needs a nightly toolchain and the project builds on stable, and cargo-afl
//! builds AFL++'s LLVM mode, which needs clang (not installed here).
//!
//! The fuzzing runs are ignored tests (`cargo test --test fuzz -- --ignored --nocapture`;
//! `DMDFLOW_FUZZ_EXECS` sets the executions per target); the inputs they found crashes with
//! are kept below as ordinary tests.

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use dmdflow::codecs::{self, Message, MessageKind, foxglove_json, foxglove_proto, ros2_cdr};
use dmdflow::frame::ImageFormat;
use dmdflow::mcapio::{LogReader, ReadOptions, inspect};
use dmdflow::sim::rng::SplitMix64;
use dmdflow::transport::shm::{HEADER_BYTES, ShmEncoding, ShmHeader, raw_payload_len};

use crate::support;

/// The largest single allocation an execution may ask for: any more is a size taken from
/// the input without a bound.
const ALLOC_LIMIT_BYTES: usize = 1 << 30;
/// An execution that takes longer hangs (the slowest real one here takes milliseconds).
const HANG_SECS: f64 = 5.0;

/// Counts the largest allocation asked for since the last reset, and refuses any above the
/// limit (the process then aborts; the input is already on disk, see `Harness::exec`).
struct Tracking;

static LARGEST: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator unchanged; only records sizes.
unsafe impl GlobalAlloc for Tracking {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        if layout.size() > ALLOC_LIMIT_BYTES {
            return std::ptr::null_mut();
        }
        // SAFETY: the caller's layout, passed on.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: ptr came from System.alloc with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LARGEST.fetch_max(new_size, Ordering::Relaxed);
        if new_size > ALLOC_LIMIT_BYTES {
            return std::ptr::null_mut();
        }
        // SAFETY: as for alloc; ptr came from this allocator.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Tracking = Tracking;

fn execs(default: u64) -> u64 {
    std::env::var("DMDFLOW_FUZZ_EXECS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// Applies 1 to 8 seeded mutations to `input`.
fn mutate(input: &[u8], rng: &mut SplitMix64) -> Vec<u8> {
    let mut data = input.to_vec();
    let below = |rng: &mut SplitMix64, n: usize| (rng.next_u64() % n.max(1) as u64) as usize;
    let rounds = 1 + below(rng, 8);
    for _ in 0..rounds {
        if data.is_empty() {
            data.push(rng.next_u64() as u8);
            continue;
        }
        let at = below(rng, data.len());
        match below(rng, 7) {
            0 => data[at] ^= 1 << below(rng, 8),
            1 => data[at] = [0x00, 0xFF, 0x7F, 0x80, 0x01][below(rng, 5)],
            2 => {
                // A boundary value over 1, 2, 4 or 8 little-endian bytes: sizes and counts.
                let width = [1, 2, 4, 8][below(rng, 4)];
                let value: u64 = [
                    0,
                    1,
                    u64::MAX,
                    u64::from(u32::MAX),
                    1 << 31,
                    1 << 63,
                    0x7FFF_FFFF,
                ][below(rng, 7)];
                for (i, b) in value.to_le_bytes().iter().take(width).enumerate() {
                    if let Some(slot) = data.get_mut(at + i) {
                        *slot = *b;
                    }
                }
            }
            3 => {
                let len = below(rng, 64).min(data.len() - at);
                data.drain(at..at + len);
            }
            4 => {
                let len = below(rng, 64).min(data.len() - at);
                let run: Vec<u8> = data[at..at + len].to_vec();
                let to = below(rng, data.len());
                data.splice(to..to, run);
            }
            5 => data.truncate(at),
            _ => data[at] = rng.next_u64() as u8,
        }
    }
    data
}

/// One target's run: its seeds, its executions and what it found.
struct Harness {
    name: &'static str,
    seeds: Vec<Vec<u8>>,
    findings: Vec<String>,
    execs: u64,
    slowest: Duration,
    largest_alloc: usize,
}

impl Harness {
    fn new(name: &'static str, seeds: Vec<Vec<u8>>) -> Harness {
        assert!(!seeds.is_empty(), "{name}: no seeds");
        Harness {
            name,
            seeds,
            findings: Vec::new(),
            execs: 0,
            slowest: Duration::ZERO,
            largest_alloc: 0,
        }
    }

    fn findings_dir() -> PathBuf {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("fuzz-findings");
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// Runs `count` mutated executions of `run`; the input being run is on disk at
    /// `current`, so an abort (refused allocation) leaves it behind.
    fn run(&mut self, count: u64, seed: u64, mut run: impl FnMut(&[u8], &Path)) {
        let dir = Self::findings_dir();
        let current = dir.join(format!("{}-current.bin", self.name));
        let mut rng = SplitMix64::new(seed);
        let previous_hook = std::panic::take_hook();
        std::panic::set_hook(Box::new(|_| {}));
        for exec in 0..count {
            let seed_input = &self.seeds[(rng.next_u64() % self.seeds.len() as u64) as usize];
            let input = mutate(seed_input, &mut rng);
            std::fs::write(&current, &input).unwrap();
            LARGEST.store(0, Ordering::Relaxed);
            let started = Instant::now();
            let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                run(&input, &current);
            }));
            let took = started.elapsed();
            self.execs += 1;
            self.slowest = self.slowest.max(took);
            self.largest_alloc = self.largest_alloc.max(LARGEST.load(Ordering::Relaxed));
            let problem = match outcome {
                Err(panic) => Some(format!(
                    "panic: {}",
                    panic
                        .downcast_ref::<String>()
                        .cloned()
                        .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                        .unwrap_or_default()
                )),
                Ok(()) if took.as_secs_f64() > HANG_SECS => {
                    Some(format!("took {:.1} s", took.as_secs_f64()))
                }
                Ok(()) => None,
            };
            if let Some(problem) = problem {
                let path = dir.join(format!("{}-{exec}.bin", self.name));
                std::fs::write(&path, &input).unwrap();
                self.findings.push(format!(
                    "{}: exec {exec}: {problem} ({})",
                    self.name,
                    path.display()
                ));
            }
        }
        std::panic::set_hook(previous_hook);
        let _ = std::fs::remove_file(&current);
    }

    fn report(&self) {
        eprintln!(
            "fuzz {}: {} executions over {} seeds, {} findings, slowest {:.1} ms, largest allocation {} bytes",
            self.name,
            self.execs,
            self.seeds.len(),
            self.findings.len(),
            self.slowest.as_secs_f64() * 1e3,
            self.largest_alloc
        );
        for f in &self.findings {
            eprintln!("  {f}");
        }
        assert!(
            self.findings.is_empty(),
            "{}: {} findings",
            self.name,
            self.findings.len()
        );
    }
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The small real MCAP files: ours (a small recorder log) and other projects'.
fn mcap_seeds() -> Vec<Vec<u8>> {
    let tmp = tempfile::tempdir().unwrap();
    let small = tmp.path().join("small.mcap");
    support::record_small(&small, 1, 4);
    let mut seeds = vec![std::fs::read(&small).unwrap()];
    for dir in ["rosbag2", "mcap-crate"] {
        let mut files: Vec<PathBuf> = std::fs::read_dir(support::real_data().join(dir))
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
            .collect();
        files.sort();
        for f in files {
            // The large ones cost too much per execution for what they add.
            if std::fs::metadata(&f).unwrap().len() <= 64 * 1024 {
                seeds.push(std::fs::read(f).unwrap());
            }
        }
    }
    seeds
}

/// What one MCAP execution does: open and read every message, and inspect.
fn read_mcap(path: &Path) {
    if let Ok(reader) = LogReader::open(path, &ReadOptions::default()) {
        for m in reader.take(10_000) {
            if m.is_err() {
                break;
            }
        }
    }
    let options = ReadOptions {
        topics: vec!["/camera/image".into(), "/camera/pose".into()],
        ..ReadOptions::default()
    };
    if let Ok(reader) = LogReader::open(path, &options) {
        for m in reader.take(10_000) {
            if m.is_err() {
                break;
            }
        }
    }
    let _ = inspect(path);
    let _ = dmdflow::mcapio::read_raw_topic(path, "/gripper");
}

#[test]
#[ignore = "fuzzing run: cargo test --test fuzz -- --ignored --nocapture"]
fn fuzz_mcap_reader() {
    let mut h = Harness::new("mcap", mcap_seeds());
    h.run(execs(3000), 1, |_, path| read_mcap(path));
    h.report();
}

/// The fixture's messages in each wire format: (format, kind, bytes).
fn codec_seeds() -> Vec<(u8, MessageKind, Vec<u8>)> {
    let fixture = root().join("fixtures/push_demo.mcap");
    let reader = LogReader::open(&fixture, &ReadOptions::default()).unwrap();
    let mut seeds = Vec::new();
    let mut per_kind = std::collections::BTreeMap::<String, usize>::new();
    for m in reader {
        let Ok(message) = m.unwrap().message else {
            continue;
        };
        let kind = message.kind();
        let count = per_kind.entry(format!("{kind:?}")).or_default();
        if *count >= 3 {
            continue;
        }
        *count += 1;
        let message = shrink(message);
        for (format, bytes) in [
            (0, foxglove_proto::encode(&message)),
            (1, foxglove_json::encode(&message)),
            (2, ros2_cdr::encode(&message)),
        ] {
            if let Ok(bytes) = bytes {
                seeds.push((format, kind, bytes));
            }
        }
    }
    seeds
}

/// Images cut to a few hundred bytes: the codecs treat the data as opaque bytes, and short
/// seeds put the mutations on the framing.
fn shrink(message: Message) -> Message {
    match message {
        Message::CompressedImage(mut m) => {
            m.data.truncate(200);
            Message::CompressedImage(m)
        }
        other => other,
    }
}

fn decode(format: u8, kind: MessageKind, data: &[u8]) {
    let _ = match format {
        0 => foxglove_proto::decode(kind, data),
        1 => foxglove_json::decode(kind, data),
        _ => ros2_cdr::decode(kind, data),
    };
}

#[test]
#[ignore = "fuzzing run: cargo test --test fuzz -- --ignored --nocapture"]
fn fuzz_codecs() {
    let seeds = codec_seeds();
    for (format, name) in [(0u8, "protobuf"), (1, "json"), (2, "cdr")] {
        let of_format: Vec<&(u8, MessageKind, Vec<u8>)> =
            seeds.iter().filter(|s| s.0 == format).collect();
        let mut h = Harness::new(name, of_format.iter().map(|s| s.2.clone()).collect());
        // Every mutated payload is decoded as every kind: a decoder meets what another wrote.
        h.run(execs(20_000), 2 + u64::from(format), |data, _| {
            for kind in MessageKind::ALL {
                decode(format, kind, data);
            }
        });
        h.report();
    }
    assert!(codecs::supported().len() >= 12);
}

fn jpeg_seeds() -> Vec<Vec<u8>> {
    let fixture = root().join("fixtures/push_demo.mcap");
    let options = ReadOptions {
        topics: vec!["/camera/image".into()],
        ..ReadOptions::default()
    };
    LogReader::open(&fixture, &options)
        .unwrap()
        .take(4)
        .filter_map(|m| match m.unwrap().message {
            Ok(Message::CompressedImage(i)) => Some(i.data),
            _ => None,
        })
        .collect()
}

#[test]
#[ignore = "fuzzing run: cargo test --test fuzz -- --ignored --nocapture"]
fn fuzz_image_decoder() {
    let mut h = Harness::new("jpeg", jpeg_seeds());
    h.run(execs(3000), 5, |data, _| {
        let _ = codecs::image_data::decode_rgb8(data, ImageFormat::Jpeg);
        let _ = codecs::image_data::decode_rgb8(data, ImageFormat::Png);
    });
    h.report();
}

fn graph_seeds() -> Vec<Vec<u8>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(root().join("graphs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    files.sort();
    files
        .into_iter()
        .map(|f| std::fs::read(f).unwrap())
        .collect()
}

#[test]
#[ignore = "fuzzing run: cargo test --test fuzz -- --ignored --nocapture"]
fn fuzz_graph_loader() {
    let mut h = Harness::new("graph", graph_seeds());
    // Checked as if in graphs/, so relative paths to the fixtures resolve and operators'
    // checks open real files.
    let at = root().join("graphs/fuzzed.toml");
    h.run(execs(3000), 6, |data, _| {
        let text = String::from_utf8_lossy(data);
        if let Err(report) = dmdflow::graph::validate("fuzzed.toml", &text, &at, &[]) {
            // Rendering reads spans back into the text: it must not slice out of bounds.
            let _ = report.render_plain();
            let _ = report.render_fancy(false);
        }
    });
    h.report();
}

fn shm_seeds() -> Vec<Vec<u8>> {
    let mut seeds = Vec::new();
    for (encoding, pose) in [
        (ShmEncoding::Rgb8, None),
        (ShmEncoding::Jpeg, Some([0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0])),
        (ShmEncoding::Action, None),
    ] {
        let header = ShmHeader {
            stamp_nanos: 1_000_000_000,
            sent_nanos: 1_000_000_100,
            sequence: 7,
            width: 4,
            height: 2,
            encoding,
            payload_len: 24,
            world_from_camera: pose,
        };
        let mut bytes = vec![0u8; HEADER_BYTES + 24];
        header.write(&mut bytes);
        seeds.push(bytes);
    }
    seeds
}

#[test]
#[ignore = "fuzzing run: cargo test --test fuzz -- --ignored --nocapture"]
fn fuzz_shm_frame_header() {
    let mut h = Harness::new("shm", shm_seeds());
    h.run(execs(50_000), 7, |data, _| {
        if let Ok(header) = ShmHeader::read(data) {
            for bpp in [1, 3, 4] {
                if let Ok(n) = raw_payload_len(&header, bpp) {
                    let _ = data.get(HEADER_BYTES..).map(|p| p.len() == n);
                }
            }
            if let Some(pose) = header.world_from_camera {
                let _ = dmdflow::transport::shm::pose_from_wire(&pose);
            }
        }
        let _ = dmdflow::transport::shm::decode_action(data);
    });
    h.report();
}

// Reproducers of what the fuzzing found. Each runs under the tracking allocator above, so
// an allocation of a damaged length aborts the test instead of passing it.

/// The position of the `u32` length before the last (or first) `text` in `data`.
fn length_before(data: &[u8], text: &[u8], last: bool) -> usize {
    let mut needle = (text.len() as u32).to_le_bytes().to_vec();
    needle.extend_from_slice(text);
    let hits: Vec<usize> = data
        .windows(needle.len())
        .enumerate()
        .filter(|(_, w)| *w == needle.as_slice())
        .map(|(i, _)| i)
        .collect();
    let at = if last { hits.last() } else { hits.first() };
    *at.unwrap_or_else(|| panic!("{} not in the file", String::from_utf8_lossy(text)))
}

/// Found by `fuzz_mcap_reader` (exec 0 of seed 1): a channel record in the summary section
/// whose topic claims 1.4 GB. The `mcap` crate reserves a string's claimed length before
/// reading it; `LogReader::open` and `inspect` now check every length in the summary first.
#[test]
fn a_summary_string_claiming_gigabytes_is_a_corrupt_file_not_an_allocation() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("small.mcap");
    support::record_small(&log, 1, 4);
    let mut data = std::fs::read(&log).unwrap();
    // The summary repeats the channels after the (compressed) data: the last plain topic.
    let at = length_before(&data, b"/camera/image", true);
    data[at..at + 4].copy_from_slice(&0x56C0_0000u32.to_le_bytes());
    let damaged = dir.path().join("damaged.mcap");
    std::fs::write(&damaged, &data).unwrap();
    LARGEST.store(0, Ordering::Relaxed);
    let err = LogReader::open(&damaged, &ReadOptions::default())
        .err()
        .expect("a damaged summary is an error")
        .to_string();
    assert!(err.contains("a length inside it runs past"), "{err}");
    assert!(inspect(&damaged).is_err());
    assert!(LARGEST.load(Ordering::Relaxed) < 1 << 26);
}

/// Found by `fuzz_mcap_reader` once the summary was checked: `read_raw_topic` (the gripper
/// states `pose-join` reads from a log) went through the `mcap` crate's linear reader, which
/// reserves a damaged channel's topic length. It now scans with the bounds-checked reader.
#[test]
fn a_raw_topic_read_of_a_channel_claiming_gigabytes_is_an_error_not_an_allocation() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("plain.mcap");
    {
        let file = std::io::BufWriter::new(std::fs::File::create(&log).unwrap());
        let mut w = mcap::WriteOptions::new()
            .use_chunks(false)
            .create(file)
            .unwrap();
        let schema = w
            .add_schema("dmdflow.GripperState", "jsonschema", b"{}")
            .unwrap();
        let channel = w
            .add_channel(schema, "/gripper", "json", &Default::default())
            .unwrap();
        for i in 0..3u32 {
            let header = mcap::records::MessageHeader {
                channel_id: channel,
                sequence: i,
                log_time: u64::from(i),
                publish_time: u64::from(i),
            };
            let msg = format!("{{\"stamp_nanos\":{i},\"state\":0}}");
            w.write_to_known_channel(&header, msg.as_bytes()).unwrap();
        }
        w.finish().unwrap();
    }
    let good = dmdflow::mcapio::read_raw_topic(&log, "/gripper").unwrap();
    assert_eq!(good.len(), 3);
    let mut data = std::fs::read(&log).unwrap();
    // The channel record before the messages, outside any chunk.
    let at = length_before(&data, b"/gripper", false);
    data[at..at + 4].copy_from_slice(&0x56C0_0000u32.to_le_bytes());
    std::fs::write(&log, &data).unwrap();
    LARGEST.store(0, Ordering::Relaxed);
    let err = dmdflow::mcapio::read_raw_topic(&log, "/gripper")
        .expect_err("a damaged channel record is an error")
        .to_string();
    assert!(err.contains("channel record"), "{err}");
    assert!(LARGEST.load(Ordering::Relaxed) < 1 << 26);
}
