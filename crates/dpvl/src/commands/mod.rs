//! The `dpvl` command line: one subcommand per pipeline stage, each reading and writing the
//! files the neighbouring stages use (PLY, BOP datasets, BOP results CSV, JSON). Each command
//! lives in its own module with its clap arguments and its `run`; this one only parses and
//! dispatches, and what commands share is in [`common`].

pub mod bench;
pub mod common;
pub mod demo;
pub mod eval;
pub mod experiment;
pub mod export;
pub mod fit;
pub mod keypoints;
pub mod pnp;
pub mod predict;
pub mod render_gt;
pub mod synth;
pub mod train;

use anyhow::Result;
use clap::{Parser, Subcommand};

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
    Keypoints(keypoints::Args),
    /// Solves PnP: reads `{"K": [9], "points_3d": [[x,y,z],..], "points_2d": [[u,v],..]}` (and
    /// optionally `"weights": [[a,b,c,d],..]`, 2x2 information matrices) on stdin, prints
    /// `{"R", "t", "reprojection_error_px"}`.
    Pnp(pnp::Args),
    /// Estimates the pose in one image (--image; JSON on stdout, an overlay PNG) or in every
    /// image of a folder (--images; one JSON per image, a summary.json).
    Predict(predict::Args),
    /// Scores poses against a BOP dataset's ground truth as the paper's tables do: from a BOP
    /// results CSV (--results), by running checkpoints over the dataset (--checkpoint), or
    /// from the ground truth's own keypoints with noise added (--oracle-noise).
    Eval(eval::Args),
    /// Experiments that test the paper's claims.
    Experiment {
        #[command(subcommand)]
        which: experiment::Experiment,
    },
    /// Speed benchmarks, each printed with the reference it is measured against.
    Bench {
        #[command(subcommand)]
        which: bench::Bench,
    },
    /// Writes a checkpoint's weights alone (no optimiser state) as fp16 (the default), bf16 or fp32: a file
    /// to ship, which predicts, evaluates and warm-starts training (`train --init`) as the
    /// checkpoint does.
    Export(export::Args),
    /// Synthesises a BOP training set: the object at random poses on backgrounds, alone
    /// ("render") or with occluding distractors ("paste").
    Synth(synth::Args),
    /// Renders mask/ and mask_visib/ (and scene_gt_info.json where missing) for every GT
    /// instance of a BOP dataset.
    RenderGt(render_gt::Args),
    /// Trains the network (seg CE + smooth-L1 + lambda * DPVL) on BOP datasets.
    Train(train::Args),
    /// The embedded default, end to end on the bundled LINEMOD ape: the shipped model on
    /// freshly synthesised held-out images (the paper's table, overlays), then a short training
    /// run from scratch (curves), and a report of both.
    Demo(demo::Args),
    /// One command from an object's mesh to a model file: synthesises its training and
    /// held-out sets, trains with the study's recipe (--minutes), exports the weights
    /// (OUT/model.safetensors) and scores them on the held-out images. A rerun goes on where
    /// it stopped.
    Fit(fit::Args),
}

/// Runs the command. The commands that train take `interrupt`, so that a signal stops their
/// run after a step and a checkpoint instead of between checkpoints.
pub fn run(cli: Cli, interrupt: &crate::interrupt::Interrupt) -> Result<()> {
    match cli.command {
        Command::Keypoints(a) => keypoints::run(a),
        Command::Pnp(a) => pnp::run(a),
        Command::Predict(a) => predict::run(a),
        Command::Eval(a) => eval::run(a),
        Command::Experiment { which } => experiment::run(which, interrupt),
        Command::Bench { which } => bench::run(which),
        Command::Export(a) => export::run(a),
        Command::Synth(a) => synth::run(a),
        Command::RenderGt(a) => render_gt::run(a),
        Command::Train(a) => train::run(a, interrupt),
        Command::Demo(a) => demo::run(a),
        Command::Fit(a) => fit::run(a, interrupt),
    }
}
