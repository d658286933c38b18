//! Augmented samples per second with the `warp` synthesizer on the fixture log, with one
//! worker per per-frame node pinned to one core and with every core, against the same decode and encode work done alone
//! (raw library calls, no engine, no synthesis), in one run.
//!
//! Run: `cargo bench --bench augment`.

use std::io::Cursor;
use std::path::Path;
use std::time::Instant;

use dmdflow::codecs::Message;
use dmdflow::graph::{self, Override};
use dmdflow::mcapio::{LogReader, ReadOptions};
use dmdflow::operator::Outcome;
use dmdflow::runtime::{RunOptions, run};
use image::ImageEncoder;

const REPEATS: usize = 3;

fn augment(workers: usize, out: &Path) -> (u64, f64) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("graphs/augment.toml");
    let overrides = [
        Override::parse(&format!("graph.workers={workers}")).expect("override"),
        Override::parse(&format!("shards.path={}", out.display())).expect("override"),
    ];
    let g = graph::load(&path, &overrides).expect("augment graph");
    let started = Instant::now();
    let mut samples = 0;
    for _ in 0..REPEATS {
        let report = run(&g, RunOptions::default()).expect("run");
        assert_eq!(report.outcome, Outcome::Complete);
        samples += report
            .nodes
            .iter()
            .find(|n| n.node == "shards")
            .map_or(0, |n| n.items_in);
    }
    (
        samples / REPEATS as u64,
        samples as f64 / started.elapsed().as_secs_f64(),
    )
}

/// Decode every fixture frame, crop and resize it as the graph does, and JPEG-encode as many
/// 256x256 images as the graph writes samples: the work with no engine and no synthesis.
fn decode_encode_alone(samples_per_run: u64) -> f64 {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/push_demo.mcap");
    let options = ReadOptions {
        topics: vec!["/camera/image".into()],
        ..ReadOptions::default()
    };
    let started = Instant::now();
    for _ in 0..REPEATS {
        let mut images = Vec::new();
        for m in LogReader::open(&fixture, &options).expect("open") {
            if let Ok(Message::CompressedImage(c)) = m.expect("read").message {
                let rgb = image::load_from_memory(&c.data).expect("jpeg").into_rgb8();
                let square = image::imageops::crop_imm(&rgb, 40, 0, 240, 240).to_image();
                images.push(
                    dmdflow::frame::pixels::resize_rgb8(square.as_raw(), 240, 240, 256, 256)
                        .expect("resize"),
                );
            }
        }
        for i in 0..samples_per_run as usize {
            let img = &images[i % images.len()];
            let mut out = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut Cursor::new(&mut out), 95)
                .write_image(img, 256, 256, image::ExtendedColorType::Rgb8)
                .expect("encode");
            std::hint::black_box(out);
        }
    }
    (samples_per_run * REPEATS as u64) as f64 / started.elapsed().as_secs_f64()
}

/// Runs this benchmark's measurement in a child process pinned to `cpus` (with `taskset`), so
/// the one-core figure really has one core.
fn pinned(cpus: &str, workers: usize, out: &Path) -> Option<(u64, f64)> {
    let me = std::env::current_exe().ok()?;
    let child = std::process::Command::new("taskset")
        .args(["-c", cpus])
        .arg(me)
        .args([
            "--measure",
            &workers.to_string(),
            &out.display().to_string(),
        ])
        .output()
        .ok()?;
    if !child.status.success() {
        eprintln!(
            "pinned run failed: {}",
            String::from_utf8_lossy(&child.stderr)
        );
        return None;
    }
    let text = String::from_utf8_lossy(&child.stdout);
    let mut parts = text.split_whitespace();
    Some((parts.next()?.parse().ok()?, parts.next()?.parse().ok()?))
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--measure") {
        let workers: usize = args[i + 1].parse().expect("workers");
        let (samples, rate) = augment(workers, Path::new(&args[i + 2]));
        println!("{samples} {rate}");
        return;
    }
    let dir = std::env::temp_dir().join(format!("dmdflow-bench-{}", std::process::id()));
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let _ = augment(1, &dir.join("warm"));
    let (samples, free) = augment(0, &dir.join("free"));
    let alone = decode_encode_alone(samples);
    println!(
        "augment graph on fixtures/push_demo.mcap ({samples} samples per run, {REPEATS} runs, 256x256, warp):"
    );
    let all_cpus = format!("0-{}", cores - 1);
    match (
        pinned("0", 1, &dir.join("one")),
        pinned(&all_cpus, 0, &dir.join("all")),
    ) {
        (Some((_, one)), Some((_, all))) => {
            println!("  pinned to 1 core:       {one:7.0} samples/s");
            println!(
                "  pinned to {cores} cores:      {all:7.0} samples/s   scaling 1 -> {cores} cores: {:.2}x",
                all / one
            );
        }
        _ => println!(
            "  core scaling not measured: `taskset` (util-linux) is needed to pin the runs"
        ),
    }
    println!("  unpinned, every core:   {free:7.0} samples/s");
    println!(
        "  decode + encode alone, one thread (no engine, no synthesis): {alone:7.0} samples/s   augment/alone = {:.2}",
        free / alone
    );
    let _ = std::fs::remove_dir_all(&dir);
}
