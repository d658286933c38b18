//! Frames per second converted from MCAP to a LeRobot dataset against the same graph writing
//! WebDataset shards (`shard-write`), in one run, on the fixture log (147 frames, 256x256
//! after decode):
//!
//! - DMD samples: `graphs/augment.toml` (WebDataset) against `graphs/dmd-lerobot.toml`
//!   (LeRobot, PNG images), the same graph but for the sink;
//! - demonstrations: the augmentation chain with real views only and the action toward the
//!   next frame, writing WebDataset, against `graphs/to-lerobot.toml` (AV1 video) and the
//!   same with PNG images.
//!
//! Runs alternate between the graphs of a pair so that machine load falls on both alike.
//!
//! Run: `cargo bench --bench lerobot_write`.

use std::path::Path;
use std::time::Instant;

use dmdflow::graph::{self, Override};
use dmdflow::operator::Outcome;
use dmdflow::runtime::{RunOptions, run};

const REPEATS: usize = 3;

/// A graph of `graphs/` with its overrides, and the seconds and source frames of its runs.
struct Job {
    label: &'static str,
    graph: &'static str,
    sets: Vec<String>,
    secs: f64,
    frames: u64,
}

impl Job {
    fn new(label: &'static str, graph: &'static str, sets: &[&str]) -> Job {
        Job {
            label,
            graph,
            sets: sets.iter().map(|s| (*s).to_owned()).collect(),
            secs: 0.0,
            frames: 0,
        }
    }

    fn run_once(&mut self, out: &Path) {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(self.graph);
        let overrides: Vec<Override> = self
            .sets
            .iter()
            .map(|s| s.replace("{out}", &out.display().to_string()))
            .map(|s| Override::parse(&s).expect("override"))
            .collect();
        let g = graph::load(&path, &overrides).expect("graph");
        let started = Instant::now();
        let report = run(&g, RunOptions::default()).expect("run");
        self.secs += started.elapsed().as_secs_f64();
        assert_eq!(report.outcome, Outcome::Complete, "{}", self.label);
        self.frames += report
            .nodes
            .iter()
            .find(|n| n.node == "decode")
            .map_or(0, |n| n.items_out);
    }

    fn rate(&self) -> f64 {
        self.frames as f64 / self.secs
    }
}

fn pair(base: &mut Job, others: &mut [Job], dir: &Path) {
    for r in 0..REPEATS {
        base.run_once(&dir.join(format!("{}-{r}", base.label)));
        for o in others.iter_mut() {
            o.run_once(&dir.join(format!("{}-{r}", o.label)));
        }
    }
    println!("  {:<44} {:7.1} frames/s", base.label, base.rate());
    for o in others.iter() {
        println!(
            "  {:<44} {:7.1} frames/s   {:.2}x the WebDataset graph",
            o.label,
            o.rate(),
            o.rate() / base.rate()
        );
    }
}

fn main() {
    let tmp = tempfile::tempdir().expect("temp dir");
    let dir = tmp.path();
    println!(
        "MCAP -> LeRobot against the same graph writing WebDataset, fixtures/push_demo.mcap, {REPEATS} runs each:"
    );

    println!("DMD samples (real + 2 warped views every 2nd frame, labels toward t+3):");
    let mut webdataset = Job::new(
        "augment.toml -> WebDataset (JPEG)",
        "graphs/augment.toml",
        &["shards.path={out}"],
    );
    let mut lerobot = Job::new(
        "dmd-lerobot.toml -> LeRobot (PNG images)",
        "graphs/dmd-lerobot.toml",
        &["dataset.path={out}"],
    );
    // Warm the caches and the page cache once.
    webdataset.run_once(&dir.join("warm-a"));
    lerobot.run_once(&dir.join("warm-b"));
    (
        webdataset.secs,
        webdataset.frames,
        lerobot.secs,
        lerobot.frames,
    ) = (0.0, 0, 0.0, 0);
    pair(&mut webdataset, std::slice::from_mut(&mut lerobot), dir);

    println!("Demonstrations (every frame, action toward the next frame):");
    let real_only = [
        "shards.path={out}",
        "perturb.samples=0",
        "label.k=1",
        "label.min_motion=0.0",
        "label.min_motion_deg=0.0",
    ];
    let mut webdataset = Job::new(
        "real views only -> WebDataset (JPEG)",
        "graphs/augment.toml",
        &real_only,
    );
    let mut lerobot = [
        Job::new(
            "to-lerobot.toml -> LeRobot (AV1 video)",
            "graphs/to-lerobot.toml",
            &["dataset.path={out}"],
        ),
        Job::new(
            "to-lerobot.toml -> LeRobot (PNG images)",
            "graphs/to-lerobot.toml",
            &["dataset.path={out}", "dataset.images=\"image\""],
        ),
    ];
    pair(&mut webdataset, &mut lerobot, dir);
}
