//! `dpvl bench`: speed benchmarks, each printed with the reference it is measured against (the
//! measuring is in [`crate::bench`]).

use super::common::{parse_count, parse_repeats, parse_size, resolve_precision};
use anyhow::{bail, Result};
use clap::Subcommand;
use std::path::PathBuf;

/// OpenCV's EPnP answers, in the source tree (an absolute path, so that the default works
/// from any folder).
const PNP_CASES: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../dpvl-geometry/tests/fixtures/epnp_opencv.json"
);

/// A clap parser for an object's size in the image: 1 to 1,024 px. The object's diameter spans
/// it at a distance of fx x diameter / size, and from about 2 fx (1,145 px for LINEMOD's
/// camera) the camera is within the object's reach and its near faces are dropped.
fn parse_side(s: &str) -> std::result::Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if (1.0..=1024.0).contains(&v) => Ok(v),
        Ok(v) => Err(format!("{v}: expected a size from 1 to 1024 px")),
        Err(e) => Err(e.to_string()),
    }
}

#[derive(Subcommand)]
pub enum Bench {
    /// EPnP (+ refinement) on the OpenCV fixture's cases.
    Pnp {
        /// The cases (default: the fixture of the source tree this binary was built from).
        #[arg(long, default_value = PNP_CASES)]
        cases: PathBuf,
        /// Passes over all cases; the fastest pass counts (this VM's timings are noisy).
        #[arg(long, default_value_t = 20, value_parser = parse_count)]
        repeats: usize,
        #[arg(long)]
        json: bool,
    },
    /// One training step (forward, losses, backward, Adam) on synthetic tensors.
    Train {
        #[arg(long, default_value_t = 4, value_parser = parse_count)]
        batch: usize,
        #[arg(long, default_value = "128x128")]
        size: String,
        #[arg(long, default_value_t = 10, value_parser = parse_count)]
        steps: usize,
        #[arg(long, default_value_t = 3, value_parser = parse_repeats)]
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
        #[arg(long, default_value_t = 10, value_parser = parse_count)]
        runs: usize,
        #[arg(long, default_value_t = 2, value_parser = parse_repeats)]
        warmup: usize,
        /// With a zoom-in checkpoint: time the whole-image path instead of locate-and-zoom.
        #[arg(long)]
        no_zoom: bool,
        /// The object's mesh, as `predict --model`: PnP's time then includes the silhouette's
        /// depth refinement.
        #[arg(long, requires = "checkpoint")]
        model: Option<PathBuf>,
        /// With --model: refine the distance alone, as `predict --no-silhouette-pose`.
        #[arg(long, requires = "model")]
        no_silhouette_pose: bool,
        /// With --model: search the pose from plain PnP's alone, as `predict
        /// --silhouette-one-start`.
        #[arg(long, requires = "model", conflicts_with = "no_silhouette_pose")]
        silhouette_one_start: bool,
        /// With --model: rank the two PnP modes' poses alone, as `predict
        /// --silhouette-no-leave-one-out`.
        #[arg(long, requires = "model", conflicts_with_all = ["no_silhouette_pose", "silhouette_one_start"])]
        silhouette_no_leave_one_out: bool,
        /// With --model: search from this many of the ranked starts, as `predict
        /// --silhouette-starts`.
        #[arg(long, requires = "model", value_parser = clap::value_parser!(u32).range(1..=11), conflicts_with_all = ["no_silhouette_pose", "silhouette_one_start"])]
        silhouette_starts: Option<u32>,
        /// Zoom-in: how many of the locator's regions are zoomed in on (as `predict`).
        #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u16).range(1..=64))]
        locator_candidates: u16,
        /// Zoom-in: how many times the window may be redrawn (as `predict`).
        #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u16).range(0..=8))]
        zoom_refinements: u16,
        /// Zoom-in: the window's side in pixels (as `predict`).
        #[arg(long, value_parser = super::common::parse_zoom_input, requires = "checkpoint", conflicts_with = "no_zoom")]
        zoom_input: Option<u32>,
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
    /// One render of the silhouette searches, front faces alone against all faces.
    Silhouette {
        /// The object's mesh (PLY, mm).
        #[arg(long)]
        model: PathBuf,
        /// The object's diameter in the image (px). The searches render at up to 128 px for
        /// the mask's box, whose longer side is somewhat less than the diameter.
        #[arg(long, default_value_t = 128.0, value_parser = parse_side)]
        side: f64,
        #[arg(long, default_value_t = 31, value_parser = parse_count)]
        runs: usize,
        #[arg(long)]
        json: bool,
    },
    /// RANSAC voting, 9 keypoints, 3,000 foreground pixels.
    Voting {
        #[arg(long, default_value_t = 31, value_parser = parse_count)]
        runs: usize,
        #[arg(long)]
        json: bool,
    },
}

pub fn run(which: Bench) -> Result<()> {
    match which {
        Bench::Pnp {
            cases,
            repeats,
            json,
        } => {
            let b = crate::bench::bench_pnp(&cases, repeats)?;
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
        Bench::Train {
            batch,
            size,
            steps,
            warmup,
            precision,
            nchw,
            json,
        } => {
            let dpvl_net::samples::BatchSize::Fixed(h, w) = parse_size(&size)? else {
                bail!("--size must be HxW here");
            };
            let precision = resolve_precision(precision, tch::Device::Cpu);
            let b = crate::bench::bench_train(
                batch, h as i64, w as i64, steps, warmup, precision, !nchw,
            )?;
            if json {
                println!("{}", serde_json::to_string_pretty(&b)?);
            } else {
                println!(
                    "training step, batch {} at {}x{}: {:.0} ms (median of {steps}, {} threads)",
                    b.batch, b.height, b.width, b.ms_per_step, b.threads
                );
            }
            Ok(())
        }
        Bench::Predict {
            checkpoint,
            image,
            runs,
            warmup,
            no_zoom,
            model,
            no_silhouette_pose,
            silhouette_one_start,
            silhouette_no_leave_one_out,
            silhouette_starts,
            locator_candidates,
            zoom_refinements,
            zoom_input,
            precision,
            nchw,
            json,
        } => {
            let precision = resolve_precision(precision, tch::Device::Cpu);
            let opts = crate::predict::PredictOptions {
                zoom: !no_zoom,
                locator_candidates: locator_candidates as usize,
                zoom_refinements: zoom_refinements as usize,
                zoom_input,
                silhouette_depth: Some(crate::silhouette_depth::DepthSearch {
                    pose: (!no_silhouette_pose).then(|| {
                        let d = crate::silhouette_depth::PoseSearch::default();
                        let ps = crate::silhouette_depth::PoseSearch {
                            leave_one_out: !silhouette_no_leave_one_out,
                            starts: silhouette_starts.map_or(d.starts, |n| n as usize),
                            ..d
                        };
                        if silhouette_one_start {
                            ps.one_start()
                        } else {
                            ps
                        }
                    }),
                    ..Default::default()
                }),
                ..Default::default()
            };
            let b = crate::bench::bench_predict(
                checkpoint.as_deref(),
                image.as_deref(),
                model.as_deref(),
                runs,
                warmup,
                precision,
                !nchw,
                &opts,
            )?;
            if json {
                println!("{}", serde_json::to_string_pretty(&b)?);
            } else {
                println!(
                    "predict at {}x{} ({}{}, {} object pixels), median of {} on {} threads: network {:.1} ms, voting {:.2} ms, PnP {:.3} ms, total {:.1} ms",
                    b.width,
                    b.height,
                    if b.trained { "trained checkpoint" } else { "random weights" },
                    b.zoom_input
                        .map(|n| format!(", locate then zoom at {n} px"))
                        .unwrap_or_default(),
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
        Bench::Silhouette {
            model,
            side,
            runs,
            json,
        } => {
            let mesh = dpvl_data::Mesh::read_ply(&model)?;
            let b = crate::bench::bench_silhouette(&mesh, side, runs);
            if json {
                println!("{}", serde_json::to_string_pretty(&b)?);
            } else {
                println!(
                    "silhouette render, {} triangles ({}), {:.0} px across, mean of {} views, median of {runs}: all faces {:.3} ms, front faces {:.3} ms ({:.2}x){}{}",
                    b.triangles,
                    if b.closed { "closed: the searches count its contour" } else { "open: the searches render all faces" },
                    b.side_px,
                    b.views,
                    b.ms_all_faces,
                    b.ms_front_faces,
                    b.speedup,
                    match (b.ms_contour, b.contour_speedup) {
                        (Some(ms), Some(x)) => format!(", contour {ms:.3} ms ({x:.2}x the front faces)"),
                        _ => String::new(),
                    },
                    if b.same_counts { ", the same pixels" } else { ", DIFFERENT pixels" }
                );
            }
            Ok(())
        }
        Bench::Voting { runs, json } => {
            let b = crate::bench::bench_voting(runs)?;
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
    }
}
