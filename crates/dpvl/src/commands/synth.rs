//! `dpvl synth`: a synthetic BOP training set of the object (rendered alone, or cut and pasted
//! with occluders on backgrounds; the training data of the paper's Sec. 4.1, made here).

use anyhow::Result;
use std::path::PathBuf;

/// `dpvl synth`'s arguments.
#[derive(clap::Args)]
pub struct Args {
    /// The object's CAD model (PLY, mm). Its id is taken from a name like obj_000001.ply.
    #[arg(long)]
    pub model: PathBuf,
    /// The output dataset folder: new or empty, unless --overwrite.
    #[arg(long)]
    pub out: PathBuf,
    /// Replace the dataset an earlier `dpvl synth` wrote in --out (refused when the folder
    /// holds anything else).
    #[arg(long)]
    pub overwrite: bool,
    #[arg(long, default_value_t = 100)]
    pub count: usize,
    #[arg(long, value_enum, default_value_t = crate::synth::SynthMode::Paste)]
    pub mode: crate::synth::SynthMode,
    /// Other meshes to paste as distractors (and annotate).
    #[arg(long, num_args = 1..)]
    pub distractors: Vec<PathBuf>,
    /// A folder of photos to use as backgrounds (default: procedural backgrounds).
    #[arg(long)]
    pub backgrounds: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Only viewpoints from the model's upper hemisphere (+z).
    #[arg(long)]
    pub upper_hemisphere: bool,
    /// Objects standing upright before the camera, as on a table seen from above (LM-O's
    /// test images: every view from above, +z within 45 degrees of image up): views from the
    /// upper hemisphere, and the model's +z within this many degrees of image up.
    #[arg(long, value_name = "DEG")]
    pub upright: Option<f64>,
    /// How far the object may leave the image, as a fraction of its radius (0: fully in view).
    #[arg(long, default_value_t = 0.0, value_parser = super::common::parse_share)]
    pub truncation: f64,
    /// The chance that each distractor is placed in front of the target, covering part of it
    /// (the rest land anywhere in view). Occluded views are where a model trained on the
    /// default loses most, so a set can ask for more of them.
    #[arg(long, default_value_t = 0.5, value_parser = super::common::parse_share)]
    pub occlusion: f64,
}

pub fn run(a: Args) -> Result<()> {
    let opts = crate::synth::SynthOptions {
        count: a.count,
        mode: a.mode,
        seed: a.seed,
        upper_hemisphere: a.upper_hemisphere,
        upright_deg: a.upright,
        truncation: a.truncation,
        occlusion: a.occlusion,
        overwrite: a.overwrite,
    };
    crate::synth::synth(
        &a.model,
        &a.out,
        &a.distractors,
        a.backgrounds.as_deref(),
        &opts,
    )
}
