//! The synthesizers measured against the exact render: for frames of teleoperated expert
//! demos at the experiment's push perturbations, the plane warp (`augment::warp`) and the
//! depth reprojection (`augment::depth_warp`, fed the source frame's rendered depth, exact or
//! made RealSense-like) against a fresh render from the perturbed pose. `dmdflow bench
//! depth-warp` prints the table; the `sim_depth_warp` test holds the goals on fixed seeds.

use std::time::Instant;

use nalgebra::Isometry3;

use super::expert::{StartSpread, TELEOP};
use super::{ExpertOptions, Scene, SceneKind, SimError, push_demo, render, render_with_depth};
use crate::augment::depth_warp::{self, DepthWarpError, Method};
use crate::augment::perturb::{self, PerturbationRanges, RELATIVE_MAGNITUDE};
use crate::augment::warp::{self, Plane, Warped};
use crate::rng::{SplitMix64, mix64};

/// RNG stream of the RealSense-like depth's random dropouts (per episode seed and frame).
const NOISE_STREAM: u64 = 50;
/// Fraction of pixels a RealSense-like depth drops at random.
pub const DROPOUT_FRACTION: f64 = 0.01;
/// A depth edge: 4-neighbours whose depths differ by more than this (m).
pub const EDGE_JUMP_M: f32 = 0.01;
/// Pixels within this many of a depth edge (Chebyshev distance) read 0, as a stereo camera's
/// invalid band along an occluding edge.
pub const EDGE_HOLE_PX: usize = 2;

/// Which depth the depth method is fed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DepthSource {
    /// The renderer's z, as f32.
    Exact,
    /// [`realsense_like`]: 1 mm steps, holes along depth edges, 1% random dropouts.
    RealSense,
}

/// A synthesizer under test.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Synth {
    /// The table-plane homography warp.
    Warp,
    /// `depth_warp` by the method named.
    Depth(Method),
}

impl Synth {
    pub fn name(&self) -> &'static str {
        match self {
            Synth::Warp => "warp",
            Synth::Depth(Method::Mesh) => "depth (mesh)",
            Synth::Depth(Method::Splat) => "depth (splat)",
        }
    }
}

/// What to measure.
#[derive(Debug, Clone)]
pub struct CheckOptions {
    pub scene: SceneKind,
    /// Episode seeds, one demo each.
    pub seeds: Vec<u64>,
    pub width: u32,
    pub height: u32,
    pub depth: DepthSource,
    pub synths: Vec<Synth>,
}

/// One synthesized view scored against the exact render.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewScore {
    pub seed: u64,
    pub frame: usize,
    /// PSNR (dB) over the view's valid pixels.
    pub psnr_db: f64,
    pub valid_fraction: f64,
    /// Distance (px) between the centroids of the pushed object's pixels in the view and in
    /// the exact render (over the view's valid pixels); none where either shows fewer than
    /// [`MIN_OBJECT_PIXELS`] of it.
    pub object_error_px: Option<f64>,
}

/// Fewest pixels of the pushed object for its centroid to count.
pub const MIN_OBJECT_PIXELS: usize = 30;

/// Every view's scores for one synthesizer, and its time.
#[derive(Debug, Clone)]
pub struct SynthResult {
    pub synth: Synth,
    pub views: Vec<ViewScore>,
    /// Seconds per view of the synthesizer's call alone (not rendering or scoring).
    pub secs_per_view: f64,
}

impl SynthResult {
    pub fn median_psnr_db(&self) -> f64 {
        median(self.views.iter().map(|v| v.psnr_db).collect())
    }

    pub fn p10_psnr_db(&self) -> f64 {
        quantile(self.views.iter().map(|v| v.psnr_db).collect(), 0.1)
    }

    pub fn median_valid_fraction(&self) -> f64 {
        median(self.views.iter().map(|v| v.valid_fraction).collect())
    }

    pub fn median_object_error_px(&self) -> f64 {
        median(
            self.views
                .iter()
                .filter_map(|v| v.object_error_px)
                .collect(),
        )
    }

    /// Views with an object error (both show the object).
    pub fn object_views(&self) -> usize {
        self.views
            .iter()
            .filter(|v| v.object_error_px.is_some())
            .count()
    }
}

/// Why a check could not run.
#[derive(Debug, thiserror::Error)]
pub enum CheckError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error("seed {seed}, frame {frame}: {source}")]
    DepthWarp {
        seed: u64,
        frame: usize,
        source: DepthWarpError,
    },
}

/// The median of finite values (NaN for none).
fn median(values: Vec<f64>) -> f64 {
    quantile(values, 0.5)
}

/// The `q` quantile (nearest rank below) of the finite values; infinite PSNRs (identical
/// views) count as larger than every finite one.
fn quantile(mut values: Vec<f64>, q: f64) -> f64 {
    values.retain(|v| !v.is_nan());
    if values.is_empty() {
        return f64::NAN;
    }
    values.sort_by(f64::total_cmp);
    values[((values.len() - 1) as f64 * q) as usize]
}

/// A depth image as a stereo depth camera of the RealSense kind delivers it: z rounded to
/// 1 mm, 0 within [`EDGE_HOLE_PX`] of a depth edge, and [`DROPOUT_FRACTION`] of the pixels 0
/// at random (from `rng`). Sky (0) stays 0.
pub fn realsense_like(
    depth: &[f32],
    width: usize,
    height: usize,
    rng: &mut SplitMix64,
) -> Vec<f32> {
    let at = |i: usize, j: usize| depth[j * width + i];
    let mut edge = vec![false; width * height];
    for j in 0..height {
        for i in 0..width {
            let z = at(i, j);
            let jumps = |o: f32| (z - o).abs() > EDGE_JUMP_M;
            if (i + 1 < width && jumps(at(i + 1, j))) || (j + 1 < height && jumps(at(i, j + 1))) {
                edge[j * width + i] = true;
            }
        }
    }
    let mut out: Vec<f32> = depth
        .iter()
        .map(|&z| ((f64::from(z) * 1000.0 + 0.5).floor() / 1000.0) as f32)
        .collect();
    for j in 0..height {
        for i in 0..width {
            if !edge[j * width + i] {
                continue;
            }
            let r = EDGE_HOLE_PX;
            for y in j.saturating_sub(r)..(j + r + 2).min(height) {
                for x in i.saturating_sub(r)..(i + r + 2).min(width) {
                    out[y * width + x] = 0.0;
                }
            }
        }
    }
    for z in &mut out {
        if rng.uniform(0.0, 1.0) < DROPOUT_FRACTION {
            *z = 0.0;
        }
    }
    out
}

/// Whether an RGB8 pixel is the pushed object's red (lit or shaded): the table's warm grey,
/// the target's green, the static objects' colours and the sky all fail it.
fn is_object(px: &[u8]) -> bool {
    let (r, g, b) = (u32::from(px[0]), u32::from(px[1]), u32::from(px[2]));
    r > 90 && r * 2 > g * 5 && r * 2 > b * 5
}

/// Centroid (pixel centres) of the object's pixels among `mask`, and their count.
fn object_centroid(rgb: &[u8], mask: &[u8], width: usize) -> (usize, [f64; 2]) {
    let (mut n, mut sx, mut sy) = (0usize, 0.0, 0.0);
    for (p, m) in mask.iter().enumerate() {
        if *m == 1 && is_object(&rgb[p * 3..p * 3 + 3]) {
            n += 1;
            sx += (p % width) as f64 + 0.5;
            sy += (p / width) as f64 + 0.5;
        }
    }
    let n_f = n.max(1) as f64;
    (n, [sx / n_f, sy / n_f])
}

fn score(seed: u64, frame: usize, out: &Warped, exact: &[u8], width: usize) -> ViewScore {
    let mask: Vec<bool> = out.valid.iter().map(|&v| v == 1).collect();
    let (n_out, c_out) = object_centroid(&out.rgb, &out.valid, width);
    let (n_exact, c_exact) = object_centroid(exact, &out.valid, width);
    let object_error_px = (n_out >= MIN_OBJECT_PIXELS && n_exact >= MIN_OBJECT_PIXELS).then(|| {
        let (dx, dy) = (c_out[0] - c_exact[0], c_out[1] - c_exact[1]);
        (dx * dx + dy * dy).sqrt()
    });
    ViewScore {
        seed,
        frame,
        psnr_db: warp::psnr(&out.rgb, exact, &mask),
        valid_fraction: out.valid_count as f64 / out.valid.len().max(1) as f64,
        object_error_px,
    }
}

/// The experiment's demos (schemas/sim.md, "The experiment"): the teleoperated expert from
/// observable starts at scale 1.
pub fn demo_options() -> ExpertOptions {
    ExpertOptions {
        start: StartSpread::Observable { scale: 1.0 },
        teleop: Some(TELEOP),
        ..ExpertOptions::default()
    }
}

/// Scores every synthesizer on the views the experiment's augmentation would make of each
/// seed's demo: every 2nd frame, 2 views each, translations of 0.2-1 times the demo's
/// largest step in a uniform direction, drawn as `perturb-sample` draws them (graph seed 0,
/// the log named `demo-SEED`).
pub fn check(options: &CheckOptions) -> Result<Vec<SynthResult>, CheckError> {
    let k = super::record::intrinsics(options.width, options.height);
    let (w, h) = (k.width as usize, k.height as usize);
    let ranges = PerturbationRanges {
        magnitude: RELATIVE_MAGNITUDE,
        relative: true,
        rotation_deg: None,
    };
    let table = Plane::from_coefficients([0.0, 0.0, 1.0, 0.0]).unwrap_or(Plane {
        normal: nalgebra::Vector3::z(),
        offset: 0.0,
    });
    let mut results: Vec<SynthResult> = options
        .synths
        .iter()
        .map(|&synth| SynthResult {
            synth,
            views: Vec::new(),
            secs_per_view: 0.0,
        })
        .collect();
    let mut secs = vec![0.0f64; results.len()];
    for &seed in &options.seeds {
        let scene = Scene::new(options.scene, seed);
        let demo = push_demo(&scene, &demo_options(), seed)?;
        let max_step = demo
            .frames
            .windows(2)
            .map(|f| {
                (f[1].world_from_camera.translation.vector
                    - f[0].world_from_camera.translation.vector)
                    .norm()
            })
            .fold(0.0f64, f64::max);
        let log = format!("demo-{seed:06}");
        let mut world = scene.clone();
        for (index, frame) in demo.frames.iter().enumerate().step_by(2) {
            world.puck.center_xy = frame.puck_xy;
            let pose = frame.world_from_camera;
            let (rgb, exact_depth) = render_with_depth(&world, &pose, &k);
            let depth = match options.depth {
                DepthSource::Exact => exact_depth,
                DepthSource::RealSense => {
                    let mut rng = SplitMix64::derive(mix64(seed) ^ index as u64, NOISE_STREAM);
                    realsense_like(&exact_depth, w, h, &mut rng)
                }
            };
            let plane_in_t = table.in_frame(&pose);
            for sample in 0..2u32 {
                let mut rng = perturb::sample_rng(0, &log, index as u64, sample);
                let t_from_tilde: Isometry3<f64> = perturb::sample(&ranges, max_step, &mut rng);
                let exact = render(&world, &(pose * t_from_tilde), &k);
                for (result, spent) in results.iter_mut().zip(&mut secs) {
                    let started = Instant::now();
                    let out = match result.synth {
                        Synth::Warp => warp::warp(&rgb, &k, &t_from_tilde, &plane_in_t),
                        Synth::Depth(method) => {
                            depth_warp::reproject_with(method, &rgb, &depth, &k, &t_from_tilde)
                                .map_err(|source| CheckError::DepthWarp {
                                    seed,
                                    frame: index,
                                    source,
                                })?
                        }
                    };
                    *spent += started.elapsed().as_secs_f64();
                    result.views.push(score(seed, index, &out, &exact, w));
                }
            }
        }
    }
    for (result, spent) in results.iter_mut().zip(secs) {
        result.secs_per_view = spent / result.views.len().max(1) as f64;
    }
    Ok(results)
}

/// The table `dmdflow bench depth-warp` prints for one scene and depth source.
pub fn table_markdown(options: &CheckOptions, results: &[SynthResult]) -> String {
    let mut s = format!(
        "{} scene, {} depth, {} seeds, {}x{}, {} views per method\n\n| method | PSNR median (dB) | PSNR p10 (dB) | valid fraction median | object error median (px) [views] | ms/view | time / warp's |\n|---|---|---|---|---|---|---|\n",
        options.scene.name(),
        match options.depth {
            DepthSource::Exact => "exact",
            DepthSource::RealSense => "RealSense-like",
        },
        options.seeds.len(),
        options.width,
        options.height,
        results.first().map_or(0, |r| r.views.len()),
    );
    let warp_secs = results
        .iter()
        .find(|r| r.synth == Synth::Warp)
        .map(|r| r.secs_per_view);
    for r in results {
        let ratio = warp_secs.map_or("-".to_owned(), |w| format!("{:.2}", r.secs_per_view / w));
        s.push_str(&format!(
            "| {} | {:.2} | {:.2} | {:.3} | {:.2} [{}] | {:.3} | {ratio} |\n",
            r.synth.name(),
            r.median_psnr_db(),
            r.p10_psnr_db(),
            r.median_valid_fraction(),
            r.median_object_error_px(),
            r.object_views(),
            r.secs_per_view * 1e3,
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn realsense_like_depth_quantises_holes_edges_and_drops_one_percent() {
        let (w, h) = (40usize, 30usize);
        // A wall at 0.3 m with a 10 px square step at 0.2 m.
        let mut depth = vec![0.3004f32; w * h];
        for j in 10..20 {
            for i in 10..20 {
                depth[j * w + i] = 0.2;
            }
        }
        let mut rng = SplitMix64::derive(1, NOISE_STREAM);
        let out = realsense_like(&depth, w, h, &mut rng);
        assert_eq!(
            out,
            realsense_like(&depth, w, h, &mut SplitMix64::derive(1, NOISE_STREAM))
        );
        // Along the step's edge (either side, 2 px) there is no reading.
        for j in 12..18 {
            for i in 8..=12 {
                assert_eq!(out[j * w + i], 0.0, "({i}, {j})");
            }
        }
        // Far from edges: 1 mm steps, except the dropouts.
        let far: Vec<f32> = (0..w)
            .map(|i| out[2 * w + i])
            .chain((0..w).map(|i| out[27 * w + i]))
            .collect();
        let kept = far.iter().filter(|&&z| z != 0.0).count();
        assert!(kept >= far.len() - 3);
        assert!(far.iter().all(|&z| z == 0.0 || z == 0.3));
        let dropped = out.iter().zip(&depth).filter(|(o, _)| **o == 0.0).count();
        assert!(dropped > 0);
    }

    #[test]
    fn the_object_classifier_takes_the_box_and_nothing_else() {
        let red = crate::sim::PUCK_COLOUR;
        let shaded = red.map(|c| (f64::from(c) * 0.55) as u8);
        assert!(is_object(&red) && is_object(&shaded));
        for other in crate::sim::scene::OBSTACLE_COLOURS
            .iter()
            .chain([crate::sim::TARGET_COLOUR, crate::sim::SKY_COLOUR].iter())
        {
            assert!(!is_object(other), "{other:?}");
            assert!(
                !is_object(&other.map(|c| (f64::from(c) * 0.55) as u8)),
                "{other:?}"
            );
        }
        let scene = Scene::new_push(3);
        for x in 0..50 {
            let c = crate::sim::table_colour(&scene, f64::from(x) * 0.011 - 0.27, 0.13);
            assert!(!is_object(&c), "table {c:?}");
        }
    }
}
