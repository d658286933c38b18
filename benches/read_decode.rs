//! Read + decode throughput of the fixture log: the engine (mcap-source -> decode -> discard,
//! decode on one worker and on every core), the same work without the engine (LogReader and
//! the image crate in a loop, on one thread, and the codec alone on every core), and the
//! Python `mcap` reader with Pillow, in one run, reported as frames per second and ratios.
//!
//! Run: `cargo bench --bench read_decode` (needs the test venv for the Python baseline).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use dmdflow::codecs::Message;
use dmdflow::graph;
use dmdflow::mcapio::{LogReader, ReadOptions};
use dmdflow::runtime::{RunOptions, run};

const REPEATS: usize = 20;
const ROUNDS: usize = 5;
const TOPIC: &str = "/camera/image";

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/push_demo.mcap")
}

/// The fixture (147 frames) is read this many times over in one engine run, as one log of
/// about 1500 frames would be: the run's start (threads, opening files) is then paid per
/// 1500 frames, as a user's log pays it, not per 147.
const LOGS_PER_RUN: usize = 10;
const _: () = assert!(
    REPEATS.is_multiple_of(LOGS_PER_RUN),
    "whole engine runs only"
);

/// The engine, decode on `workers` workers (0: every core), `REPEATS` frames of each
/// fixture frame in all as the baselines read.
fn engine_fps(workers: usize) -> f64 {
    let path = format!("\"{}\"", fixture().display());
    let paths = vec![path; LOGS_PER_RUN].join(", ");
    let text = format!(
        "[graph]\nworkers = {workers}\n\
         [nodes.log]\nop = \"mcap-source\"\npaths = [{paths}]\ntopics = [\"{TOPIC}\"]\n\
         [nodes.dec]\nop = \"decode\"\ninputs.compressed = \"log.images\"\n\
         [nodes.sink]\nop = \"discard\"\ninputs.frames = \"dec.image\"\n"
    );
    let g =
        graph::validate("bench.toml", &text, Path::new("bench.toml"), &[]).expect("bench graph");
    let started = Instant::now();
    let mut frames = 0;
    for _ in 0..REPEATS / LOGS_PER_RUN {
        let report = run(&g, RunOptions::default()).expect("run");
        frames += report
            .nodes
            .iter()
            .find(|n| n.node == "sink")
            .map_or(0, |n| n.items_in);
    }
    frames as f64 / started.elapsed().as_secs_f64()
}

fn raw_fps() -> f64 {
    let options = ReadOptions {
        topics: vec![TOPIC.into()],
        ..ReadOptions::default()
    };
    let started = Instant::now();
    let mut frames = 0;
    for _ in 0..REPEATS {
        for m in LogReader::open(fixture(), &options).expect("open") {
            if let Ok(Message::CompressedImage(c)) = m.expect("read").message {
                let rgb = image::load_from_memory_with_format(&c.data, image::ImageFormat::Jpeg)
                    .expect("jpeg")
                    .into_rgb8();
                std::hint::black_box(rgb);
                frames += 1;
            }
        }
    }
    frames as f64 / started.elapsed().as_secs_f64()
}

/// The codec alone on `threads` threads at once, each decoding every frame (read beforehand)
/// `REPEATS` times: what the cores can decode with no reading and no engine.
fn codec_fps(threads: usize) -> f64 {
    let options = ReadOptions {
        topics: vec![TOPIC.into()],
        ..ReadOptions::default()
    };
    let jpegs: Vec<Vec<u8>> = LogReader::open(fixture(), &options)
        .expect("open")
        .filter_map(|m| match m.expect("read").message {
            Ok(Message::CompressedImage(c)) => Some(c.data),
            _ => None,
        })
        .collect();
    let started = Instant::now();
    std::thread::scope(|scope| {
        for _ in 0..threads {
            scope.spawn(|| {
                for _ in 0..REPEATS {
                    for jpeg in &jpegs {
                        let rgb =
                            image::load_from_memory_with_format(jpeg, image::ImageFormat::Jpeg)
                                .expect("jpeg")
                                .into_rgb8();
                        std::hint::black_box(rgb);
                    }
                }
            });
        }
    });
    (threads * REPEATS * jpegs.len()) as f64 / started.elapsed().as_secs_f64()
}

/// The Python peer's read + decode rate and Pillow's decode alone, frames per second.
fn python_fps() -> Option<(f64, f64)> {
    let python = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/read_decode.py");
    let out = Command::new(&python)
        .arg(script)
        .arg(fixture())
        .arg(TOPIC)
        .arg(REPEATS.to_string())
        .output();
    match out {
        Ok(out) if out.status.success() => {
            let v: serde_json::Value = serde_json::from_slice(&out.stdout).ok()?;
            Some((v["fps"].as_f64()?, v["decode_fps"].as_f64()?))
        }
        Ok(out) => {
            eprintln!(
                "Python baseline failed: {}",
                String::from_utf8_lossy(&out.stderr)
            );
            None
        }
        Err(e) => {
            eprintln!(
                "Python baseline not run ({}: {e}); make the venv as the README says",
                python.display()
            );
            None
        }
    }
}

fn main() {
    // Warm the page cache and the allocator so the first measurement is not penalised.
    let _ = raw_fps();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    // A shared machine's speed drifts within seconds: every measurement is taken once per
    // round, the rounds interleave them, and each figure is its median over the rounds.
    let mut rounds: Vec<[f64; 7]> = Vec::new();
    for _ in 0..ROUNDS {
        let (python, pillow) = python_fps().unwrap_or((f64::NAN, f64::NAN));
        rounds.push([
            engine_fps(0),
            engine_fps(1),
            raw_fps(),
            codec_fps(1),
            codec_fps(cores),
            python,
            pillow,
        ]);
    }
    let median = |i: usize| {
        let mut v: Vec<f64> = rounds.iter().map(|r| r[i]).collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (engine, engine_one, raw, codec_one, codec_all) =
        (median(0), median(1), median(2), median(3), median(4));
    let python = Some((median(5), median(6))).filter(|(p, _)| p.is_finite());
    println!(
        "read + decode of {} ({TOPIC}, 320x240 JPEG), {REPEATS} passes ({LOGS_PER_RUN} a graph run), {cores} cores, medians of {ROUNDS} interleaved rounds:",
        fixture().display()
    );
    println!(
        "  engine, decode on {cores} workers:            {engine:8.0} frames/s   vs 1 worker: {:.2}x",
        engine / engine_one
    );
    println!("  engine, decode on 1 worker:              {engine_one:8.0} frames/s");
    println!(
        "  read + decode without the engine, 1 thread: {raw:6.0} frames/s   engine/raw = {:.2}",
        engine / raw
    );
    println!(
        "  codec alone, 1 thread:                   {codec_one:8.0} frames/s   engine / ({cores} x codec) = {:.2}",
        engine / (cores as f64 * codec_one)
    );
    println!(
        "  codec alone, {cores} threads at once:           {codec_all:8.0} frames/s   engine / codec on every core = {:.2}",
        engine / codec_all
    );
    match python {
        Some((py, pillow)) => {
            println!(
                "  Python mcap reader + Pillow:               {py:8.0} frames/s   engine/python = {:.2}",
                engine / py
            );
            // 3x the peer on every core would need this much read + decode from each core.
            println!(
                "  Pillow decode alone (libjpeg-turbo):        {pillow:8.0} frames/s   3x python needs {:.0} frames/s a core",
                3.0 * py / cores as f64
            );
        }
        None => println!("  Python mcap reader + Pillow:               not measured"),
    }
}
