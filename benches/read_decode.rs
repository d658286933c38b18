//! Read + decode throughput of the fixture log: the engine (mcap-source -> decode -> discard),
//! the same work without the engine (LogReader and the image crate in a loop), and the Python
//! `mcap` reader with Pillow, in one run, reported as frames per second and ratios.
//!
//! Run: `cargo bench --bench read_decode` (needs the test venv for the Python baseline).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use dmdflow::codecs::Message;
use dmdflow::graph;
use dmdflow::mcapio::{LogReader, ReadOptions};
use dmdflow::runtime::{RunOptions, run};

const REPEATS: usize = 5;
const TOPIC: &str = "/camera/image";

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/push_demo.mcap")
}

fn engine_fps() -> f64 {
    let text = format!(
        "[nodes.log]\nop = \"mcap-source\"\npaths = [\"{}\"]\ntopics = [\"{TOPIC}\"]\n\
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
    let engine = engine_fps();
    let raw = raw_fps();
    println!(
        "read + decode of {} ({TOPIC}, 320x240 JPEG), {REPEATS} passes, one run:",
        fixture().display()
    );
    println!("  engine (mcap-source -> decode -> discard): {engine:8.0} frames/s");
    println!(
        "  same work without the engine:              {raw:8.0} frames/s   engine/raw = {:.2}",
        engine / raw
    );
    match python_fps() {
        Some(py) => println!(
            "  Python mcap reader + Pillow:               {py:8.0} frames/s   engine/python = {:.2}",
            engine / py
        ),
        None => println!("  Python mcap reader + Pillow:               not measured"),
    }
}
