//! The `dpvl` command line: one subcommand per pipeline stage, each reading and writing the
//! files the neighbouring stages use (PLY, BOP datasets, BOP results CSV, JSON).

use crate::{assets, bench, eval};
use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use dpvl_data::{BopDataset, Mesh};
use dpvl_geometry::metrics::{add, projection_2d, Thresholds};
use dpvl_geometry::{object_keypoints, solve_pnp, Camera, ModelPoints, Pose};
use nalgebra::{Matrix2, Point2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::io::Read;
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "dpvl",
    version,
    about = "6DoF object pose estimation with the differentiable proxy voting loss"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
    /// The object's 9 keypoints (8 by farthest point sampling, then the bounding-box centre), as JSON.
    Keypoints {
        /// The CAD model (PLY, mm).
        #[arg(long)]
        model: PathBuf,
    },
    /// Solves PnP: reads {"K": [9], "points_3d": [[x,y,z],..], "points_2d": [[u,v],..]} (and
    /// optionally "weights": [[a,b,c,d],..], 2x2 information matrices) on stdin, prints {"R", "t"}.
    Pnp {
        /// EPnP only, without the Levenberg-Marquardt refinement.
        #[arg(long)]
        no_refine: bool,
    },
    /// Scores a BOP results CSV against a BOP dataset's ground truth, as the paper's tables do.
    Eval {
        /// BOP-challenge results (scene_id,im_id,obj_id,score,R,t,time).
        #[arg(long)]
        results: PathBuf,
        /// The BOP dataset (its root, a split folder, or a scene folder).
        #[arg(long)]
        dataset: PathBuf,
        /// Only these object ids (comma separated).
        #[arg(long, value_delimiter = ',')]
        objects: Option<Vec<u32>>,
        /// Print JSON instead of the table.
        #[arg(long)]
        json: bool,
    },
    /// Speed benchmarks, each printed with the reference it is measured against.
    Bench {
        #[command(subcommand)]
        which: BenchCommand,
    },
    /// Synthesises a BOP training set: the object at random poses on backgrounds, alone
    /// ("render") or with occluding distractors ("paste").
    Synth {
        /// The object's CAD model (PLY, mm). Its id is taken from a name like obj_000001.ply.
        #[arg(long)]
        model: PathBuf,
        /// The output dataset folder.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 100)]
        count: usize,
        #[arg(long, value_enum, default_value_t = SynthMode::Paste)]
        mode: SynthMode,
        /// Other meshes to paste as distractors (and annotate).
        #[arg(long, num_args = 1..)]
        distractors: Vec<PathBuf>,
        /// A folder of photos to use as backgrounds (default: procedural backgrounds).
        #[arg(long)]
        backgrounds: Option<PathBuf>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Only viewpoints from the model's upper hemisphere (+z).
        #[arg(long)]
        upper_hemisphere: bool,
        /// How far the object may leave the image, as a fraction of its radius (0: fully in view).
        #[arg(long, default_value_t = 0.0)]
        truncation: f64,
    },
    /// Renders mask/ and mask_visib/ (and scene_gt_info.json where missing) for every GT
    /// instance of a BOP dataset.
    RenderGt {
        #[arg(long)]
        dataset: PathBuf,
        /// Where to write the scene folders (default: into the dataset's own scene folders).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Also write JPEG overlays of the rendered outlines on the photos into this folder.
        #[arg(long)]
        overlays: Option<PathBuf>,
    },
    /// Trains the network (seg CE + smooth-L1 + lambda * DPVL) on BOP datasets.
    Train {
        /// BOP datasets (synthetic from `dpvl synth`, or real with masks from `dpvl render-gt`).
        #[arg(long, num_args = 1.., required = true)]
        data: Vec<PathBuf>,
        /// The object: an id in the first dataset's models/, or a model file (PLY).
        #[arg(long)]
        object: String,
        /// The run folder (checkpoint, log.csv, curves.png).
        #[arg(long)]
        out: PathBuf,
        /// DPVL's weight; 0 trains plain PVNet.
        #[arg(long = "lambda", default_value_t = 1e-3)]
        lambda: f64,
        #[arg(long, default_value_t = 100)]
        epochs: usize,
        #[arg(long, default_value_t = 16)]
        batch: usize,
        /// Training crop size HxW (multiples of 8), or "random" (clean-pvnet's per-batch sizes).
        #[arg(long, default_value = "random")]
        size: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 1e-3)]
        lr: f64,
        /// Steps between checkpoints.
        #[arg(long, default_value_t = 100)]
        checkpoint_every: usize,
        /// Continue the run in --out from its checkpoint.
        #[arg(long)]
        resume: bool,
        /// cpu or cuda.
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Stop (with a checkpoint) after this many minutes.
        #[arg(long)]
        minutes: Option<f64>,
        /// Stop (with a checkpoint) after this many steps in all.
        #[arg(long)]
        max_steps: Option<usize>,
        /// ImageNet weights of torchvision's resnet18 (.pth or .safetensors).
        #[arg(long)]
        backbone_weights: Option<PathBuf>,
        /// Train without augmentation.
        #[arg(long)]
        no_augment: bool,
        /// Held-out BOP datasets: after training, the segmentation IoU on their whole images.
        #[arg(long, num_args = 1..)]
        val: Vec<PathBuf>,
        /// How many held-out images to score.
        #[arg(long, default_value_t = 50)]
        val_count: usize,
    },
    /// The embedded default, end to end on the bundled LINEMOD ape.
    Demo {
        /// Random seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum SynthMode {
    Render,
    Paste,
}

#[derive(Subcommand)]
pub enum BenchCommand {
    /// EPnP (+ refinement) on the OpenCV fixture's cases.
    Pnp {
        #[arg(
            long,
            default_value = "crates/dpvl-geometry/tests/fixtures/epnp_opencv.json"
        )]
        cases: PathBuf,
        /// Passes over all cases; the fastest pass counts (this VM's timings are noisy).
        #[arg(long, default_value_t = 20)]
        repeats: usize,
        #[arg(long)]
        json: bool,
    },
    /// One training step (forward, losses, backward, Adam) on synthetic tensors.
    Train {
        #[arg(long, default_value_t = 4)]
        batch: usize,
        #[arg(long, default_value = "128x128")]
        size: String,
        #[arg(long, default_value_t = 10)]
        steps: usize,
        #[arg(long, default_value_t = 3)]
        warmup: usize,
        #[arg(long)]
        json: bool,
    },
    /// RANSAC voting, 9 keypoints, 3,000 foreground pixels.
    Voting {
        #[arg(long, default_value_t = 31)]
        runs: usize,
        #[arg(long)]
        json: bool,
    },
}

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Keypoints { model } => keypoints(&model),
        Command::Pnp { no_refine } => pnp(!no_refine),
        Command::Eval {
            results,
            dataset,
            objects,
            json,
        } => eval_results(&results, &dataset, objects.as_deref(), json),
        Command::Bench { which } => match which {
            BenchCommand::Pnp {
                cases,
                repeats,
                json,
            } => {
                let b = bench::bench_pnp(&cases, repeats)?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&b)?);
                } else {
                    println!("PnP on {} cases (9 points, 1 px noise):", b.cases);
                    for (name, s) in [("EPnP", &b.epnp), ("EPnP + LM", &b.epnp_refined)] {
                        println!("  {name:<10} {:7.2} us/call, rotation error median {:.3} deg, p95 {:.3} deg", s.us_per_call, s.median_deg, s.p95_deg);
                    }
                    println!("  OpenCV's stored answers: median {:.3} deg, p95 {:.3} deg (time it with bench/epnp_opencv.py --compare)", b.opencv_answers.median_deg, b.opencv_answers.p95_deg);
                }
                Ok(())
            }
            BenchCommand::Train {
                batch,
                size,
                steps,
                warmup,
                json,
            } => {
                let dpvl_net::samples::BatchSize::Fixed(h, w) =
                    crate::train_cmd::parse_size(&size)?
                else {
                    bail!("--size must be HxW here");
                };
                let b = bench::bench_train(batch, h as i64, w as i64, steps.max(1), warmup)?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&b)?);
                } else {
                    println!("training step, batch {} at {}x{}: {:.0} ms (median of {steps}, {} threads)", b.batch, b.height, b.width, b.ms_per_step, b.threads);
                }
                Ok(())
            }
            BenchCommand::Voting { runs, json } => {
                let b = bench::bench_voting(runs)?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&b)?);
                } else {
                    println!(
                        "voting, {} keypoints x {} pixels: {:.2} ms on {} threads, {:.2} ms on 1 ({:.2}x); {:.2}x the {} ms target",
                        b.keypoints, b.foreground_pixels, b.ms_all_threads, b.threads, b.ms_one_thread, b.speedup, b.ratio_to_target, b.target_ms
                    );
                }
                Ok(())
            }
        },
        Command::Demo { seed } => demo(seed),
        Command::Train {
            data,
            object,
            out,
            lambda,
            epochs,
            batch,
            size,
            seed,
            lr,
            checkpoint_every,
            resume,
            device,
            minutes,
            max_steps,
            backbone_weights,
            no_augment,
            val,
            val_count,
        } => {
            let config = dpvl_net::train::TrainConfig {
                lambda,
                epochs,
                batch,
                size: crate::train_cmd::parse_size(&size)?,
                lr,
                seed,
                checkpoint_every,
                augment: !no_augment,
                ..Default::default()
            };
            crate::train_cmd::run(crate::train_cmd::TrainArgs {
                data,
                object,
                out,
                config,
                device,
                resume,
                minutes,
                max_steps,
                backbone_weights,
                val,
                val_count,
            })
        }
        Command::Synth {
            model,
            out,
            count,
            mode,
            distractors,
            backgrounds,
            seed,
            upper_hemisphere,
            truncation,
        } => {
            let opts = crate::synth::SynthOptions {
                count,
                mode,
                seed,
                upper_hemisphere,
                truncation,
            };
            crate::synth::synth(&model, &out, &distractors, backgrounds.as_deref(), &opts)
        }
        Command::RenderGt {
            dataset,
            out,
            overlays,
        } => crate::synth::render_gt(&dataset, out.as_deref(), overlays.as_deref()),
    }
}

#[derive(Serialize)]
struct KeypointsOut {
    model: String,
    vertices: usize,
    diameter_mm: f64,
    /// The 8 FPS keypoints, then the bounding-box centre (mm, model frame).
    keypoints_3d: Vec<[f64; 3]>,
}

fn keypoints(model: &std::path::Path) -> Result<()> {
    let mesh = Mesh::read_ply(model)?;
    let kps = object_keypoints(&mesh.vertices_f64())
        .map_err(|e| anyhow::anyhow!("{}: {e}", model.display()))?;
    let out = KeypointsOut {
        model: model.display().to_string(),
        vertices: mesh.vertices.len(),
        diameter_mm: mesh.diameter(),
        keypoints_3d: kps.iter().map(|k| [k.x, k.y, k.z]).collect(),
    };
    println!("{}", serde_json::to_string_pretty(&out)?);
    Ok(())
}

#[derive(Deserialize)]
struct PnpIn {
    #[serde(rename = "K")]
    k: [f64; 9],
    points_3d: Vec<[f64; 3]>,
    points_2d: Vec<[f64; 2]>,
    #[serde(default)]
    weights: Option<Vec<[f64; 4]>>,
}

#[derive(Serialize)]
struct PnpOut {
    #[serde(rename = "R")]
    r: [f64; 9],
    t: [f64; 3],
    reprojection_error_px: f64,
}

fn pnp(refine: bool) -> Result<()> {
    let mut text = String::new();
    std::io::stdin()
        .read_to_string(&mut text)
        .context("cannot read stdin")?;
    let input: PnpIn = serde_json::from_str(&text).context("stdin is not {\"K\": [9 numbers], \"points_3d\": [[x,y,z],...], \"points_2d\": [[u,v],...]}")?;
    let cam = Camera::from_k(&input.k, 0, 0).map_err(anyhow::Error::msg)?;
    let p3: Vec<Vector3<f64>> = input.points_3d.iter().map(|p| Vector3::from(*p)).collect();
    let p2: Vec<Point2<f64>> = input.points_2d.iter().map(|p| Point2::from(*p)).collect();
    let weights: Option<Vec<Matrix2<f64>>> = input
        .weights
        .map(|w| w.iter().map(|m| Matrix2::from_row_slice(m)).collect());
    let pose = if refine {
        solve_pnp(&p3, &p2, &cam, weights.as_deref())?
    } else {
        dpvl_geometry::epnp(&p3, &p2, &cam)?
    };
    let (r, t) = pose.to_bop();
    let out = PnpOut {
        r,
        t,
        reprojection_error_px: dpvl_geometry::pnp::reprojection_error(&pose, &p3, &p2, &cam),
    };
    println!("{}", serde_json::to_string(&out)?);
    Ok(())
}

fn eval_results(
    results: &std::path::Path,
    dataset: &std::path::Path,
    objects: Option<&[u32]>,
    json: bool,
) -> Result<()> {
    let ds = BopDataset::open(dataset)?;
    let res = dpvl_data::results::read_results(results)?;
    let report = eval::evaluate(&ds, &res, objects, &Thresholds::default())?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", eval::format_table(&report));
        println!(
            "{} GT instances, {} estimates: mean ADD(-S) {:.2}%, 2D projection {:.2}%",
            report.instances.len(),
            res.len(),
            report.mean_add_s,
            report.mean_projection_2d
        );
    }
    Ok(())
}

/// For now the geometry half of the pipeline on the embedded ape: keypoints, projection under
/// random LM-O-like poses with 1 px noise, EPnP + refinement, and the paper's metrics.
fn demo(seed: u64) -> Result<()> {
    let mesh = assets::ape_mesh();
    let info = assets::ape_info();
    let verts = mesh.vertices_f64();
    let kps = object_keypoints(&verts).map_err(anyhow::Error::msg)?;
    let model = ModelPoints::new(verts).map_err(anyhow::Error::msg)?;
    let cam = Camera::LINEMOD;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let trials = 200;
    let (mut add_ok, mut proj_ok) = (0, 0);
    for _ in 0..trials {
        let axis = Vector3::new(
            rng.gen_range(-1.0..1.0),
            rng.gen_range(-1.0..1.0),
            rng.gen_range(-1.0..1.0),
        );
        if axis.norm() < 1e-3 {
            continue;
        }
        let z = rng.gen_range(400.0..1500.0);
        let gt = Pose::from_axis_angle(
            &(axis.normalize() * rng.gen_range(0.0..std::f64::consts::PI)),
            Vector3::new(
                rng.gen_range(-0.15..0.15) * z,
                rng.gen_range(-0.1..0.1) * z,
                z,
            ),
        );
        let p2: Vec<Point2<f64>> = kps
            .iter()
            .map(|k| {
                let p = cam.project(&gt.transform(k)).expect("in front");
                Point2::new(p.x + gaussian(&mut rng), p.y + gaussian(&mut rng))
            })
            .collect();
        let est = solve_pnp(&kps, &p2, &cam, None)?;
        add_ok += (add(&model, &est, &gt) < 0.1 * info.diameter) as usize;
        proj_ok += (projection_2d(&model, &est, &gt, &cam) < 5.0) as usize;
    }
    if trials == 0 {
        bail!("no trials");
    }
    println!(
        "dpvl demo (geometry stage): LINEMOD ape, {} vertices, diameter {:.1} mm",
        mesh.vertices.len(),
        info.diameter
    );
    println!(
        "keypoints (mm): {}",
        kps.iter()
            .map(|k| format!("[{:.1}, {:.1}, {:.1}]", k.x, k.y, k.z))
            .collect::<Vec<_>>()
            .join(" ")
    );
    println!(
        "{trials} random poses, keypoints projected with 1 px noise, EPnP + LM: ADD {:.1}%, 2D projection {:.1}%",
        100.0 * add_ok as f64 / trials as f64,
        100.0 * proj_ok as f64 / trials as f64
    );
    Ok(())
}

fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    // Box-Muller: one standard normal sample.
    let u1: f64 = rng.gen_range(f64::EPSILON..1.0);
    let u2: f64 = rng.gen_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}
