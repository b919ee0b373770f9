//! `dpvl bench`: speed measurements printed with a reference measured in the same run.
//!
//! - `pnp`: EPnP and EPnP + refinement on the OpenCV fixture's cases, with their accuracy;
//!   `bench/epnp_opencv.py --compare` times OpenCV on the same cases and prints the ratio.
//! - `silhouette`: one render of the silhouette searches (`silhouette_depth`), the front
//!   faces alone against all faces, at the searches' working resolution.
//! - `voting`: RANSAC voting for 9 keypoints from 3,000 foreground pixels at 640x480, on all
//!   cores against one core, and against the 5 ms target (PVNet's CUDA kernel: 14 ms).

use crate::silhouette_depth::SilhouetteModel;
use anyhow::{Context, Result};
use dpvl_geometry::voting::{vote_keypoints, VectorField, VoteConfig};
use dpvl_geometry::{epnp, solve_pnp, Camera, Pose};
use dpvl_net::precision::Precision;
use dpvl_render::outline::ClosedMesh;
use dpvl_render::raster::silhouette_overlap;
use nalgebra::{Point2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;

#[derive(Deserialize)]
struct Fixture {
    #[serde(rename = "K")]
    k: [f64; 9],
    cases: Vec<FixtureCase>,
}

#[derive(Deserialize)]
struct FixtureCase {
    points_3d: Vec<[f64; 3]>,
    points_2d: Vec<[f64; 2]>,
    #[serde(rename = "R_gt")]
    r_gt: [f64; 9],
    t_gt: [f64; 3],
    #[serde(rename = "R_opencv")]
    r_opencv: Option<[f64; 9]>,
    t_opencv: Option<[f64; 3]>,
}

#[derive(Debug, Serialize)]
pub struct SolverStats {
    pub us_per_call: f64,
    pub median_deg: f64,
    pub p95_deg: f64,
}

#[derive(Debug, Serialize)]
pub struct PnpBench {
    pub cases: usize,
    pub epnp: SolverStats,
    pub epnp_refined: SolverStats,
    /// Accuracy of OpenCV's answers stored in the fixture (no timing: see the script).
    pub opencv_answers: SolverStats,
}

fn percentile(mut v: Vec<f64>, q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(((v.len().max(1) - 1) as f64 * q).round() as usize)
        .copied()
        .unwrap_or(f64::NAN)
}

type Case = (Vec<Vector3<f64>>, Vec<Point2<f64>>, Pose);

/// Best-of-`repeats` time per call of `solve` over all cases, and its rotation errors.
fn time_solver(
    cases: &[Case],
    repeats: usize,
    solve: impl Fn(&Case) -> Option<Pose>,
) -> SolverStats {
    let errors: Vec<f64> = cases
        .iter()
        .map(|c| solve(c).map_or(180.0, |p| p.rotation_error_deg(&c.2)))
        .collect();
    let mut best = f64::INFINITY;
    for _ in 0..repeats {
        let start = Instant::now();
        for c in cases {
            std::hint::black_box(solve(c));
        }
        best = best.min(start.elapsed().as_secs_f64() / cases.len() as f64);
    }
    SolverStats {
        us_per_call: best * 1e6,
        median_deg: percentile(errors.clone(), 0.5),
        p95_deg: percentile(errors, 0.95),
    }
}

pub fn bench_pnp(fixture: &Path, repeats: usize) -> Result<PnpBench> {
    let text = dpvl_data::error::read_text(fixture)?;
    let fx: Fixture = serde_json::from_str(&text)
        .with_context(|| format!("{} is not a PnP fixture", fixture.display()))?;
    let cam = Camera::from_k(&fx.k, 640, 480).map_err(anyhow::Error::msg)?;
    let cases: Vec<Case> = fx
        .cases
        .iter()
        .map(|c| {
            (
                c.points_3d.iter().map(|p| Vector3::from(*p)).collect(),
                c.points_2d.iter().map(|p| Point2::from(*p)).collect(),
                Pose::from_bop(&c.r_gt, &c.t_gt),
            )
        })
        .collect();
    let opencv_errors: Vec<f64> = fx
        .cases
        .iter()
        .map(|c| match (c.r_opencv, c.t_opencv) {
            (Some(r), Some(t)) => {
                Pose::from_bop(&r, &t).rotation_error_deg(&Pose::from_bop(&c.r_gt, &c.t_gt))
            }
            _ => 180.0,
        })
        .collect();
    Ok(PnpBench {
        cases: cases.len(),
        epnp: time_solver(&cases, repeats, |c| epnp(&c.0, &c.1, &cam).ok()),
        epnp_refined: time_solver(&cases, repeats, |c| solve_pnp(&c.0, &c.1, &cam, None).ok()),
        opencv_answers: SolverStats {
            us_per_call: f64::NAN,
            median_deg: percentile(opencv_errors.clone(), 0.5),
            p95_deg: percentile(opencv_errors, 0.95),
        },
    })
}

#[derive(Debug, Serialize)]
pub struct VotingBench {
    pub foreground_pixels: usize,
    pub keypoints: usize,
    pub threads: usize,
    pub ms_all_threads: f64,
    pub ms_one_thread: f64,
    pub speedup: f64,
    pub target_ms: f64,
    pub ratio_to_target: f64,
}

/// A realistic field: a compact blob of `n` pixels in a 640x480 image, vectors towards
/// keypoints around it with 3 degrees of noise and 10% outliers.
pub fn benchmark_field(n: usize, keypoints: usize, seed: u64) -> VectorField {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let r = (n as f32 / std::f32::consts::PI).sqrt();
    let (cx, cy) = (320.0f32, 240.0f32);
    let mut pixels = Vec::with_capacity(n);
    'outer: for j in 0..480u32 {
        for i in 0..640u32 {
            let (x, y) = (i as f32 + 0.5, j as f32 + 0.5);
            if (x - cx).powi(2) + (y - cy).powi(2) < r * r {
                pixels.push([x, y]);
                if pixels.len() == n {
                    break 'outer;
                }
            }
        }
    }
    let kps: Vec<[f32; 2]> = (0..keypoints)
        .map(|_| {
            [
                cx + rng.gen_range(-2.0..2.0) * r,
                cy + rng.gen_range(-2.0..2.0) * r,
            ]
        })
        .collect();
    let mut vectors = Vec::with_capacity(n * keypoints);
    for k in &kps {
        for p in &pixels {
            let a = if rng.gen_bool(0.1) {
                rng.gen_range(0.0..std::f32::consts::TAU)
            } else {
                (k[1] - p[1]).atan2(k[0] - p[0]) + rng.gen_range(-0.05..0.05)
            };
            vectors.push([a.cos(), a.sin()]);
        }
    }
    VectorField {
        pixels,
        vectors,
        keypoints,
    }
}

fn median_ms(runs: usize, f: impl Fn()) -> f64 {
    let mut t: Vec<f64> = (0..runs.max(1))
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

pub fn bench_voting(runs: usize) -> Result<VotingBench> {
    let field = benchmark_field(3000, 9, 7);
    let cfg = VoteConfig::default();
    let threads = rayon::current_num_threads();
    let all = median_ms(runs, || {
        std::hint::black_box(vote_keypoints(&field, &cfg));
    });
    let single = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let one = median_ms(runs, || {
        single.install(|| std::hint::black_box(vote_keypoints(&field, &cfg)));
    });
    Ok(VotingBench {
        foreground_pixels: field.pixels.len(),
        keypoints: 9,
        threads,
        ms_all_threads: all,
        ms_one_thread: one,
        speedup: one / all,
        target_ms: 5.0,
        ratio_to_target: all / 5.0,
    })
}

/// What `dpvl bench silhouette` measured: one render of the silhouette searches, with and
/// without back-face culling.
#[derive(Debug, Serialize)]
pub struct SilhouetteBench {
    pub triangles: usize,
    /// Closed and wound outwards: the searches cull its back faces.
    pub closed: bool,
    pub side_px: f64,
    pub views: usize,
    pub ms_all_faces: f64,
    pub ms_front_faces: f64,
    pub speedup: f64,
    /// The searches' render of a closed mesh: counted from its contour edges
    /// (`dpvl_render::outline`); `None` for a mesh that is not closed.
    pub ms_contour: Option<f64>,
    /// Front faces' time over the contour's.
    pub contour_speedup: Option<f64>,
    /// Whether they all counted the same pixels in every view (they must, for a closed mesh).
    pub same_counts: bool,
}

/// One silhouette render as the searches do it (`silhouette_overlap` against a mask), with
/// every face against the front faces alone, the object `side_px` across (its diameter) in
/// 640x480 views from 8 directions; the median over `runs` of the mean per view.
pub fn bench_silhouette(mesh: &dpvl_data::Mesh, side_px: f64, runs: usize) -> SilhouetteBench {
    let cam = Camera::LINEMOD;
    let z = cam.fx * mesh.diameter() / side_px.max(1.0);
    let centre = mesh
        .vertices_f64()
        .iter()
        .fold(Vector3::zeros(), |s, v| s + v)
        / mesh.vertices.len().max(1) as f64;
    let views: Vec<Pose> = (0..8)
        .map(|k| {
            let a = k as f64 * 0.8;
            let r = nalgebra::Rotation3::from_euler_angles(a, 2.0 * a + 0.3, -a).into_inner();
            Pose {
                r,
                t: Vector3::new(0.0, 0.0, z) - r * centre,
            }
        })
        .collect();
    let mask: Vec<bool> = (0..cam.width * cam.height)
        .map(|i| i % cam.width < cam.width / 2)
        .collect();
    let counts = |cull: bool| -> Vec<(u64, u64)> {
        views
            .iter()
            .map(|p| silhouette_overlap(&cam, mesh, p, &mask, cull))
            .collect()
    };
    let time = |cull: bool| {
        median_ms(runs, || {
            std::hint::black_box(counts(cull));
        }) / views.len() as f64
    };
    let (all, front) = (time(false), time(true));
    let closed = ClosedMesh::new(mesh.clone()).ok();
    let labels: Vec<u8> = mask.iter().map(|&m| m as u8).collect();
    let contour_counts = |c: &ClosedMesh| -> Vec<(u64, u64)> {
        views
            .iter()
            .map(|p| {
                let [outside, inside] = c.label_counts::<2>(&cam, p, &labels);
                (inside, outside)
            })
            .collect()
    };
    let contour = closed.as_ref().map(|c| {
        median_ms(runs, || {
            std::hint::black_box(contour_counts(c));
        }) / views.len() as f64
    });
    let reference = counts(true);
    SilhouetteBench {
        triangles: mesh.faces.len(),
        closed: closed.is_some(),
        side_px,
        views: views.len(),
        ms_all_faces: all,
        ms_front_faces: front,
        speedup: all / front,
        ms_contour: contour,
        contour_speedup: contour.map(|c| front / c),
        same_counts: counts(false) == reference
            && closed
                .as_ref()
                .is_none_or(|c| contour_counts(c) == reference),
    }
}

#[derive(Debug, Serialize)]
pub struct TrainBench {
    pub batch: usize,
    pub height: i64,
    pub width: i64,
    pub parameters: i64,
    pub ms_per_step: f64,
    pub samples_per_s: f64,
    pub threads: i32,
    pub precision: Precision,
    pub channels_last: bool,
}

/// Median time of a full training step (forward, the three losses, backward, Adam) on
/// synthetic tensors, the same work as `bench/pvnet_torch.py` does in PyTorch.
pub fn bench_train(
    batch: usize,
    h: i64,
    w: i64,
    steps: usize,
    warmup: usize,
    precision: Precision,
    channels_last: bool,
) -> Result<TrainBench> {
    use dpvl_net::adam::Adam;
    use dpvl_net::samples::Batch;
    use dpvl_net::train::{losses, Model};
    use tch::{Device, Kind, Tensor};
    // The same bound `dpvl train` puts on a step, checked before the tensors are made: an
    // allocation that cannot be met would otherwise be a multi-terabyte one that the system
    // may grant and then thrash on.
    let pixels = (batch as u64)
        .saturating_mul(h.max(0) as u64)
        .saturating_mul(w.max(0) as u64);
    if pixels > dpvl_net::samples::MAX_BATCH_PIXELS {
        anyhow::bail!(
            "a batch of {batch} windows of {h}x{w} is {:.0} Mpx, more than the {:.0} Mpx one training step may hold: use a smaller --batch or --size",
            pixels as f64 / 1e6,
            dpvl_net::samples::MAX_BATCH_PIXELS as f64 / 1e6
        );
    }
    let mut model = Model::new(Device::Cpu, 0);
    model.set_precision(precision, channels_last);
    let params: Vec<Tensor> = model.parameters().into_iter().map(|(_, t)| t).collect();
    let mut adam = Adam::new(&params);
    let b = batch as i64;
    let opts = (Kind::Float, Device::Cpu);
    let yy = Tensor::arange(h, opts).view([h, 1]);
    let xx = Tensor::arange(w, opts).view([1, w]);
    let blob = ((xx - w as f64 / 2.0) / (w as f64 / 4.0)).square()
        + ((yy - h as f64 / 2.0) / (h as f64 / 4.0)).square();
    let masks = blob
        .lt(1.0)
        .to_kind(Kind::Float)
        .expand([b, h, w], false)
        .contiguous();
    let data = Batch {
        images: Tensor::rand([b, 3, h, w], opts),
        vectors: Tensor::randn([b, 18, h, w], opts) * masks.unsqueeze(1),
        keypoints: Tensor::rand([b, 9, 2], opts) * Tensor::from_slice(&[w as f32, h as f32]),
        masks,
        full_masks: None,
    };
    let mut times = vec![];
    for i in 0..warmup + steps {
        let t0 = Instant::now();
        for p in &params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
        let (loss, _) = losses(&model.net, &data, 1e-3, true)?;
        loss.backward();
        adam.step(&params, 1e-3);
        if i >= warmup {
            times.push(t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    times.sort_by(f64::total_cmp);
    let ms_per_step = times[times.len() / 2];
    Ok(TrainBench {
        batch,
        height: h,
        width: w,
        parameters: dpvl_net::network::parameter_count(&model.vs),
        ms_per_step,
        samples_per_s: batch as f64 / ms_per_step * 1e3,
        threads: tch::get_num_threads(),
        precision,
        channels_last,
    })
}

#[derive(Debug, Serialize)]
pub struct PredictBench {
    pub width: u32,
    pub height: u32,
    pub runs: usize,
    pub threads: i32,
    /// Whether a trained checkpoint and a real image were used (otherwise: random weights on
    /// a blank image, and the 3,000-pixel synthetic field for voting).
    pub trained: bool,
    pub foreground_pixels: usize,
    /// Medians over the runs.
    pub network_ms: f64,
    pub voting_ms: f64,
    pub pnp_ms: f64,
    pub total_ms: f64,
    pub precision: Precision,
    pub channels_last: bool,
    /// Whether the zoom-in path ran (locate at the locator's scale, then the crop): the network
    /// figure is both passes.
    pub zoom: bool,
    /// The zoom-in window's side in pixels, where it ran.
    pub zoom_input: Option<u32>,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Latency of the three stages of `predict` at the image's size on the CPU: with a checkpoint
/// and an image, the real pipeline; without, a fresh network at 640x480 and the synthetic
/// voting field (what the stages cost, not what they find).
#[allow(clippy::too_many_arguments)]
pub fn bench_predict(
    checkpoint: Option<&Path>,
    image: Option<&Path>,
    model: Option<&Path>,
    runs: usize,
    warmup: usize,
    precision: Precision,
    channels_last: bool,
    opts: &crate::predict::PredictOptions,
) -> Result<PredictBench> {
    use crate::predict::Predictor;
    let runs = runs.max(1);
    let (mut net, mut vote, mut pnp) = (vec![], vec![], vec![]);
    let (w, h, fg, trained);
    let mut zoom_input = None;
    match (checkpoint, image) {
        (Some(c), Some(i)) => {
            let mut p = Predictor::load(c, tch::Device::Cpu, precision)?;
            p.set_channels_last(channels_last);
            if let Some(m) = model {
                p.silhouette_model = Some(SilhouetteModel::new(dpvl_data::Mesh::read_ply(m)?));
            }
            let img = dpvl_data::bop::read_rgb(i)?;
            let cam = p.training_camera()?;
            let cam = Camera {
                width: img.width(),
                height: img.height(),
                ..cam
            };
            zoom_input = p
                .zoom
                .filter(|_| opts.zoom)
                .map(|r| opts.zoom_input.unwrap_or(r.input));
            let mut last = 0;
            for r in 0..warmup + runs {
                let out = p.predict(&img, &cam, opts)?;
                last = out.foreground_pixels;
                if r >= warmup {
                    net.push(out.timings.network_ms);
                    vote.push(out.timings.voting_ms);
                    pnp.push(out.timings.pnp_ms);
                }
            }
            (w, h, fg, trained) = (img.width(), img.height(), last, true);
        }
        (None, None) => {
            use tch::{Device, Kind, Tensor};
            let mut model = dpvl_net::train::Model::new(Device::Cpu, 0);
            model.set_precision(precision, channels_last);
            let x = Tensor::rand([1, 3, 480, 640], (Kind::Float, Device::Cpu));
            let field = benchmark_field(3000, 9, 7);
            let cfg = VoteConfig::default();
            let cam = Camera::LINEMOD;
            let kps = dpvl_geometry::object_keypoints(&crate::assets::ape_mesh().vertices_f64())
                .map_err(anyhow::Error::msg)?;
            let pose = Pose::from_axis_angle(
                &Vector3::new(0.4, -0.3, 0.2),
                Vector3::new(20.0, -10.0, 800.0),
            );
            let uv: Vec<_> = kps
                .iter()
                .map(|k| cam.project(&pose.transform(k)).expect("in front"))
                .collect();
            for r in 0..warmup + runs {
                let t = Instant::now();
                let out = tch::no_grad(|| model.net.forward_t(&x, false))?;
                let _ = out.segmentation.argmax(1, false);
                let n = t.elapsed().as_secs_f64() * 1e3;
                let t = Instant::now();
                std::hint::black_box(vote_keypoints(&field, &cfg));
                let v = t.elapsed().as_secs_f64() * 1e3;
                let t = Instant::now();
                std::hint::black_box(solve_pnp(&kps, &uv, &cam, None)?);
                let p = t.elapsed().as_secs_f64() * 1e3;
                if r >= warmup {
                    net.push(n);
                    vote.push(v);
                    pnp.push(p);
                }
            }
            (w, h, fg, trained) = (640, 480, field.pixels.len(), false);
        }
        _ => anyhow::bail!("give both --checkpoint and --image, or neither"),
    }
    let (n, v, p) = (median(net), median(vote), median(pnp));
    Ok(PredictBench {
        width: w,
        height: h,
        runs,
        threads: tch::get_num_threads(),
        trained,
        foreground_pixels: fg,
        network_ms: n,
        voting_ms: v,
        pnp_ms: p,
        total_ms: n + v + p,
        precision,
        channels_last,
        zoom: zoom_input.is_some(),
        zoom_input,
    })
}
