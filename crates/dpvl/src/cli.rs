//! The `dpvl` command line: one subcommand per pipeline stage, each reading and writing the
//! files the neighbouring stages use (PLY, BOP datasets, BOP results CSV, JSON).

use crate::{bench, eval};
use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use dpvl_data::{BopDataset, Mesh};
use dpvl_geometry::metrics::Thresholds;
use dpvl_geometry::{object_keypoints, solve_pnp, Camera};
use nalgebra::{Matrix2, Point2, Vector3};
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
    /// Estimates the pose in one image (--image; JSON on stdout, an overlay PNG) or in every
    /// image of a folder (--images; one JSON per image, a summary.json).
    Predict {
        /// A checkpoint written by `dpvl train`.
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long, conflicts_with = "images")]
        image: Option<PathBuf>,
        #[arg(long)]
        images: Option<PathBuf>,
        /// The camera: {"cam_K": [9]} or {"fx","fy","cx","cy"} (+ "width", "height").
        /// Default: the checkpoint's training camera.
        #[arg(long)]
        camera: Option<PathBuf>,
        /// The true pose {"cam_R_m2c": [9], "cam_t_m2c": [3]}: drawn in green, errors reported.
        #[arg(long)]
        gt: Option<PathBuf>,
        /// The overlay PNG (--image; default I_dpvl.png next to it) or the output folder
        /// (--images; default DIR/dpvl_predictions).
        #[arg(long)]
        out: Option<PathBuf>,
        #[command(flatten)]
        flags: PredictFlags,
    },
    /// Scores poses against a BOP dataset's ground truth as the paper's tables do: from a BOP
    /// results CSV (--results), or by running checkpoints over the dataset (--checkpoint).
    Eval {
        /// BOP-challenge results (scene_id,im_id,obj_id,score,R,t,time).
        #[arg(long, conflicts_with = "checkpoint")]
        results: Option<PathBuf>,
        /// The ceiling instead of a model: GT keypoints with this much Gaussian noise (px),
        /// through the same PnP.
        #[arg(long, conflicts_with_all = ["checkpoint", "results"])]
        oracle_noise: Option<f64>,
        /// Checkpoints to run (one per object).
        #[arg(long, num_args = 1..)]
        checkpoint: Vec<PathBuf>,
        /// The BOP dataset (its root, a split folder, or a scene folder).
        #[arg(long)]
        dataset: PathBuf,
        /// Only these object ids (comma separated).
        #[arg(long, value_delimiter = ',')]
        objects: Option<Vec<u32>>,
        /// With --checkpoint: where to write results.csv, report.json, table.txt, overlays/.
        #[arg(long, default_value = "dpvl-eval")]
        out: PathBuf,
        /// With --checkpoint: how many overlay images to write.
        #[arg(long, default_value_t = 12)]
        overlays: usize,
        /// With --checkpoint: only the first N images per object.
        #[arg(long)]
        max_images: Option<usize>,
        #[command(flatten)]
        flags: PredictFlags,
        /// Print JSON instead of the table.
        #[arg(long)]
        json: bool,
    },
    /// Experiments that test the paper's claims.
    Experiment {
        #[command(subcommand)]
        which: ExperimentCommand,
    },
    /// Speed benchmarks, each printed with the reference it is measured against.
    Bench {
        #[command(subcommand)]
        which: BenchCommand,
    },
    /// Writes a checkpoint's weights alone (no optimiser state) as bf16, fp16 or fp32: a file
    /// to ship, which predicts, evaluates and warm-starts training (`train --init`) as the
    /// checkpoint does.
    Export {
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// bf16, fp16 or fp32.
        #[arg(long, default_value = "bf16")]
        dtype: String,
    },
    /// Synthesises a BOP training set: the object at random poses on backgrounds, alone
    /// ("render") or with occluding distractors ("paste").
    Synth {
        /// The object's CAD model (PLY, mm). Its id is taken from a name like obj_000001.ply.
        #[arg(long)]
        model: PathBuf,
        /// The output dataset folder: new or empty, unless --overwrite.
        #[arg(long)]
        out: PathBuf,
        /// Replace the dataset an earlier `dpvl synth` wrote in --out (refused when the folder
        /// holds anything else).
        #[arg(long)]
        overwrite: bool,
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
        /// Training crops: HxW at the image's scale (multiples of 8), "random" (clean-pvnet's
        /// per-batch sizes), or zoomN: zoom-in windows on the visible box (side 1.2-1.6x the
        /// box, shifted up to 10%, rotated up to 30 degrees), resized to N x N.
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
        /// fp32, bf16 (autocast: convolutions in bfloat16, fp32 weights and losses), or auto:
        /// bf16 on CUDA and on CPUs with AMX-BF16 or AVX512-BF16, fp32 elsewhere.
        #[arg(long, default_value = "auto")]
        precision: dpvl_net::precision::PrecisionChoice,
        /// Stop (with a checkpoint) after this many minutes.
        #[arg(long)]
        minutes: Option<f64>,
        /// Stop (with a checkpoint) after this many steps in all.
        #[arg(long)]
        max_steps: Option<usize>,
        /// ImageNet weights of torchvision's resnet18 (.pth or .safetensors).
        #[arg(long)]
        backbone_weights: Option<PathBuf>,
        /// Start from the whole network of a dpvl checkpoint or exported weights (a warm
        /// start: the optimiser and the step count begin anew).
        #[arg(long, conflicts_with = "backbone_weights")]
        init: Option<PathBuf>,
        /// Train without augmentation.
        #[arg(long)]
        no_augment: bool,
        /// The share of crops placed anywhere in the image instead of around the object, so
        /// that the network learns to reject background (with zoomN: the negative windows).
        #[arg(long, alias = "negatives", default_value_t = 0.25)]
        background_crops: f64,
        /// Task balancing between segmentation and the vector field (with DPVL): fixed
        /// weights of 1, or GradNorm's learnable weights (paper Sec. 3.3).
        #[arg(long, default_value = "fixed")]
        balance: dpvl_net::train::Balance,
        /// GradNorm's asymmetry alpha.
        #[arg(long, default_value_t = 1.5)]
        gradnorm_alpha: f64,
        /// Epochs between learning-rate decays (x0.85, PVNet's schedule). On a small training
        /// set an epoch is a few steps, so raise this there.
        #[arg(long, default_value_t = 5)]
        lr_every_epochs: usize,
        /// Train segmentation + lambda * DPVL only, without the smooth-L1 vector loss (the
        /// paper's Sec. 3.4 claim that this does not converge); pass a larger --lambda with it.
        #[arg(long)]
        no_vector_loss: bool,
        /// Held-out BOP datasets: after training, the segmentation IoU on their whole images.
        #[arg(long, num_args = 1..)]
        val: Vec<PathBuf>,
        /// How many held-out images to score.
        #[arg(long, default_value_t = 50)]
        val_count: usize,
    },
    /// The embedded default, end to end on the bundled LINEMOD ape: the shipped model on
    /// freshly synthesised held-out images (the paper's table, overlays), then a short training
    /// run from scratch (curves), and a report of both.
    Demo {
        /// The report folder (cleared when a previous demo made it).
        #[arg(long, default_value = "dpvl-demo")]
        out: PathBuf,
        /// The trained model to show.
        #[arg(long, default_value = crate::demo::SHIPPED_APE)]
        model: PathBuf,
        /// The short training run's budget.
        #[arg(long, default_value_t = 3.0)]
        train_minutes: f64,
        #[arg(long, default_value_t = 300)]
        train_images: usize,
        #[arg(long, default_value_t = 100)]
        test_images: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Stop training after this many steps.
        #[arg(long)]
        max_steps: Option<usize>,
        /// The PnP mode of the headline numbers (the report gives both).
        #[arg(long, value_enum, default_value_t = crate::predict::PnpMode::Plain)]
        pnp: crate::predict::PnpMode,
        /// cpu or cuda.
        #[arg(long, default_value = "cpu")]
        device: String,
        /// fp32, bf16 (autocast: convolutions in bfloat16, fp32 weights and losses), or auto:
        /// bf16 on CUDA and on CPUs with AMX-BF16 or AVX512-BF16, fp32 elsewhere.
        #[arg(long, default_value = "auto")]
        precision: dpvl_net::precision::PrecisionChoice,
    },
}

/// The inference settings shared by `predict`, `eval` and `demo`.
#[derive(clap::Args, Clone, Debug)]
pub struct PredictFlags {
    /// plain: EPnP + refinement; uncertainty: refinement weighted by the voting covariances.
    #[arg(long, value_enum, default_value_t = crate::predict::PnpMode::Plain)]
    pub pnp: crate::predict::PnpMode,
    /// Fewer predicted object pixels than this: "not found".
    #[arg(long, default_value_t = 30)]
    pub min_foreground: usize,
    /// Keep only mask regions with at least this share of the largest region's pixels (0 keeps all).
    #[arg(long, default_value_t = 0.0)]
    pub min_component_share: f64,
    /// For a checkpoint trained on zoom-in crops: run the network on the whole image instead
    /// of locating the object and zooming in (for comparison).
    #[arg(long)]
    pub no_zoom: bool,
    /// cpu or cuda.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// fp32, bf16 (autocast: convolutions in bfloat16, fp32 weights and losses), or auto:
    /// bf16 on CUDA and on CPUs with AMX-BF16 or AVX512-BF16, fp32 elsewhere.
    #[arg(long, default_value = "auto")]
    pub precision: dpvl_net::precision::PrecisionChoice,
}

impl PredictFlags {
    pub fn options(&self) -> crate::predict::PredictOptions {
        crate::predict::PredictOptions {
            pnp: self.pnp,
            min_foreground: self.min_foreground,
            min_component_share: self.min_component_share,
            zoom: !self.no_zoom,
            ..Default::default()
        }
    }
}

#[derive(Subcommand)]
pub enum ExperimentCommand {
    /// The lambda ablation (paper Table 4) and the proxy-voting distance per epoch (Fig. 4):
    /// every lambda on the same data, seed and steps; lambda 0 and 1e-3 again per extra seed;
    /// with --extras OBJ also GradNorm and DPVL alone for those objects. Resumable: rerun the same command.
    Ablation(crate::experiment::AblationArgs),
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
        /// fp32, bf16 (autocast: convolutions in bfloat16, fp32 weights and losses), or auto:
        /// bf16 on CUDA and on CPUs with AMX-BF16 or AVX512-BF16, fp32 elsewhere.
        #[arg(long, default_value = "auto")]
        precision: dpvl_net::precision::PrecisionChoice,
        /// Keep the NCHW memory layout instead of channels-last.
        #[arg(long)]
        nchw: bool,
        #[arg(long)]
        json: bool,
    },
    /// Latency of predict's stages (network, voting, PnP) on the CPU; with --checkpoint and
    /// --image on a real image, else with random weights at 640x480.
    Predict {
        #[arg(long, requires = "image")]
        checkpoint: Option<PathBuf>,
        #[arg(long, requires = "checkpoint")]
        image: Option<PathBuf>,
        #[arg(long, default_value_t = 10)]
        runs: usize,
        #[arg(long, default_value_t = 2)]
        warmup: usize,
        /// With a zoom-in checkpoint: time the whole-image path instead of locate-and-zoom.
        #[arg(long)]
        no_zoom: bool,
        /// fp32, bf16 (autocast: convolutions in bfloat16, fp32 weights and losses), or auto:
        /// bf16 on CUDA and on CPUs with AMX-BF16 or AVX512-BF16, fp32 elsewhere.
        #[arg(long, default_value = "auto")]
        precision: dpvl_net::precision::PrecisionChoice,
        /// Keep the NCHW memory layout instead of channels-last.
        #[arg(long)]
        nchw: bool,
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
        Command::Predict {
            checkpoint,
            image,
            images,
            camera,
            gt,
            out,
            flags,
        } => crate::predict_cmd::run(crate::predict_cmd::PredictArgs {
            checkpoint,
            image,
            images,
            camera,
            gt,
            out,
            device: flags.device.clone(),
            precision: flags.precision,
            options: flags.options(),
        }),
        Command::Eval {
            results,
            oracle_noise,
            checkpoint,
            dataset,
            objects,
            out,
            overlays,
            max_images,
            flags,
            json,
        } => match results {
            Some(results) => eval_results(&results, &dataset, objects.as_deref(), json),
            None if oracle_noise.is_some() => {
                let sigma = oracle_noise.unwrap_or(0.0);
                let ds = BopDataset::open(&dataset)?;
                let res = crate::eval_cmd::oracle_results(&ds, objects.as_deref(), sigma, 0)?;
                let report = eval::evaluate(&ds, &res, objects.as_deref(), &Thresholds::default())?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&report)?);
                } else {
                    print!("{}", eval::format_table(&report));
                    println!(
                        "oracle: GT keypoints with {sigma} px Gaussian noise, {} instances",
                        report.instances.len()
                    );
                }
                Ok(())
            }
            None if checkpoint.is_empty() => bail!("give --results R.csv or --checkpoint C"),
            None => {
                let device = crate::train_cmd::parse_device(&flags.device)?;
                let e = crate::eval_cmd::evaluate_checkpoints(&crate::eval_cmd::EvalArgs {
                    checkpoints: &checkpoint,
                    dataset: &dataset,
                    objects: objects.as_deref(),
                    out: &out,
                    device,
                    precision: crate::train_cmd::resolve_precision(flags.precision, device),
                    options: flags.options(),
                    overlays,
                    max_images,
                    progress: !json,
                })?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&e)?);
                } else {
                    print!("{}", eval::format_table(&e.report));
                    println!(
                        "{} images, {} estimates ({} not found), mean network {:.0} ms, voting {:.1} ms, PnP {:.2} ms; results {}, report {}",
                        e.images,
                        e.estimates,
                        e.not_found,
                        e.mean_network_ms,
                        e.mean_voting_ms,
                        e.mean_pnp_ms,
                        e.results_csv.display(),
                        out.join("report.json").display()
                    );
                    let d = &e.diagnostics;
                    let f = |v: Option<f64>, digits: usize| {
                        v.map_or("-".into(), |v| format!("{v:.digits$}"))
                    };
                    println!(
                        "keypoint error {} px, hypothesis spread {} px, vector consistency {}, vectors within 10 deg {}",
                        f(d.keypoint_error_px, 2),
                        f(d.hypothesis_spread_px, 2),
                        f(d.vector_consistency, 3),
                        f(d.vectors_within_10deg, 3)
                    );
                    if d.locator_recall.is_some() {
                        println!(
                            "locator: recall {} (box IoU >= 0.5), {} false positives per image",
                            f(d.locator_recall, 3),
                            f(d.locator_false_positives_per_image, 3)
                        );
                    }
                }
                Ok(())
            }
        },
        Command::Experiment { which } => match which {
            ExperimentCommand::Ablation(args) => {
                let runs = crate::experiment::ablation(&args)?;
                print!(
                    "{}",
                    std::fs::read_to_string(args.out.join("ablation.md")).unwrap_or_default()
                );
                println!(
                    "{} runs; tables and figure in {}",
                    runs.len(),
                    args.out.display()
                );
                Ok(())
            }
        },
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
                precision,
                nchw,
                json,
            } => {
                let dpvl_net::samples::BatchSize::Fixed(h, w) =
                    crate::train_cmd::parse_size(&size)?
                else {
                    bail!("--size must be HxW here");
                };
                let precision = crate::train_cmd::resolve_precision(precision, tch::Device::Cpu);
                let b = bench::bench_train(
                    batch,
                    h as i64,
                    w as i64,
                    steps.max(1),
                    warmup,
                    precision,
                    !nchw,
                )?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&b)?);
                } else {
                    println!("training step, batch {} at {}x{}: {:.0} ms (median of {steps}, {} threads)", b.batch, b.height, b.width, b.ms_per_step, b.threads);
                }
                Ok(())
            }
            BenchCommand::Predict {
                checkpoint,
                image,
                runs,
                warmup,
                no_zoom,
                precision,
                nchw,
                json,
            } => {
                let precision = crate::train_cmd::resolve_precision(precision, tch::Device::Cpu);
                let b = bench::bench_predict(
                    checkpoint.as_deref(),
                    image.as_deref(),
                    runs,
                    warmup,
                    precision,
                    !nchw,
                    !no_zoom,
                )?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&b)?);
                } else {
                    println!(
                        "predict at {}x{} ({}{}, {} object pixels), median of {} on {} threads: network {:.1} ms, voting {:.2} ms, PnP {:.3} ms, total {:.1} ms",
                        b.width,
                        b.height,
                        if b.trained { "trained checkpoint" } else { "random weights" },
                        if b.zoom { ", locate then zoom" } else { "" },
                        b.foreground_pixels,
                        b.runs,
                        b.threads,
                        b.network_ms,
                        b.voting_ms,
                        b.pnp_ms,
                        b.total_ms
                    );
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
        Command::Demo {
            out,
            model,
            train_minutes,
            train_images,
            test_images,
            seed,
            max_steps,
            pnp,
            device,
            precision,
        } => {
            let device = crate::train_cmd::parse_device(&device)?;
            let precision = crate::train_cmd::resolve_precision(precision, device);
            let o = crate::demo::run(&crate::demo::DemoArgs {
                out,
                model: model.clone(),
                train_minutes,
                train_images,
                test_images,
                seed,
                device,
                precision,
                pnp,
                max_steps,
            })?;
            print!("{}", eval::format_table(&o.eval.report));
            println!(
                "dpvl demo: ape, the model {}: held-out synthetic ADD(-S) {:.1}%, 2D projection {:.1}% on {} images ({:?} PnP; {:?}: {:.1}%, {:.1}%); a run from scratch trained {} steps in {:.1} min ({:.1} min in all); report {}",
                model.canonicalize().unwrap_or(model.clone()).display(),
                o.eval.report.mean_add_s,
                o.eval.report.mean_projection_2d,
                o.eval.images,
                o.eval.pnp,
                o.eval_other.pnp,
                o.eval_other.report.mean_add_s,
                o.eval_other.report.mean_projection_2d,
                o.steps,
                o.train_minutes,
                o.total_minutes,
                o.report.display()
            );
            Ok(())
        }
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
            precision,
            minutes,
            max_steps,
            backbone_weights,
            init,
            no_augment,
            background_crops,
            balance,
            gradnorm_alpha,
            lr_every_epochs,
            no_vector_loss,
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
                background_crops,
                balance,
                gradnorm_alpha,
                lr_every_epochs,
                vector_loss: !no_vector_loss,
                ..Default::default()
            };
            crate::train_cmd::run(crate::train_cmd::TrainArgs {
                data,
                object,
                out,
                config,
                device,
                precision,
                resume,
                minutes,
                max_steps,
                backbone_weights,
                init,
                val,
                val_count,
            })
        }
        Command::Synth {
            model,
            out,
            overwrite,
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
                overwrite,
            };
            crate::synth::synth(&model, &out, &distractors, backgrounds.as_deref(), &opts)
        }
        Command::RenderGt {
            dataset,
            out,
            overlays,
        } => crate::synth::render_gt(&dataset, out.as_deref(), overlays.as_deref()),
        Command::Export {
            checkpoint,
            out,
            dtype,
        } => {
            let kind = match dtype.as_str() {
                "bf16" => tch::Kind::BFloat16,
                "fp16" => tch::Kind::Half,
                "fp32" => tch::Kind::Float,
                other => bail!("--dtype '{other}': expected bf16, fp16 or fp32"),
            };
            let n = dpvl_net::checkpoint::export_weights(&checkpoint, &out, kind)?;
            let mb = std::fs::metadata(&out)
                .map(|m| m.len() as f64 / 1e6)
                .unwrap_or(0.0);
            println!(
                "wrote {n} tensors as {dtype} to {} ({mb:.1} MB)",
                out.display()
            );
            Ok(())
        }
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
    println!("{}", pnp_json(&text, refine)?);
    Ok(())
}

/// `dpvl pnp` on a JSON text: the pose and reprojection error as JSON.
pub fn pnp_json(text: &str, refine: bool) -> Result<String> {
    let input: PnpIn = serde_json::from_str(text).context("stdin is not {\"K\": [9 numbers], \"points_3d\": [[x,y,z],...], \"points_2d\": [[u,v],...]}")?;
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
    Ok(serde_json::to_string(&out)?)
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
    if report.unmatched_estimates > 0 {
        eprintln!(
            "warning: {} of the {} estimates are for a scene, image and object that {} does not annotate{}",
            report.unmatched_estimates,
            res.len(),
            dataset.display(),
            if report.unmatched_estimates == res.len() {
                ": is it the results of another dataset?"
            } else {
                ""
            }
        );
    }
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
