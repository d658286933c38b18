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
const TOPIC: &str = "/camera/image";

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/push_demo.mcap")
}

/// The engine, decode on `workers` workers (0: every core).
fn engine_fps(workers: usize) -> f64 {
    let text = format!(
        "[graph]\nworkers = {workers}\n\
         [nodes.log]\nop = \"mcap-source\"\npaths = [\"{}\"]\ntopics = [\"{TOPIC}\"]\n\
         [nodes.dec]\nop = \"decode\"\ninputs.compressed = \"log.images\"\n\
         [nodes.sink]\nop = \"discard\"\ninputs.frames = \"dec.image\"\n",
        fixture().display()
    );
    let g =
        graph::validate("bench.toml", &text, Path::new("bench.toml"), &[]).expect("bench graph");
    let started = Instant::now();
    let mut frames = 0;
    for _ in 0..REPEATS {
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

fn python_fps() -> Option<f64> {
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
            v["fps"].as_f64()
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
    let engine = engine_fps(0);
    let engine_one = engine_fps(1);
    let raw = raw_fps();
    let codec_one = codec_fps(1);
    let codec_all = codec_fps(cores);
    println!(
        "read + decode of {} ({TOPIC}, 320x240 JPEG), {REPEATS} passes, {cores} cores, one run:",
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
    match python_fps() {
        Some(py) => println!(
            "  Python mcap reader + Pillow:               {py:8.0} frames/s   engine/python = {:.2}",
            engine / py
        ),
        None => println!("  Python mcap reader + Pillow:               not measured"),
    }
}
