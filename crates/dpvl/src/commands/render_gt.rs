//! `dpvl render-gt`: the masks a BOP dataset's ground truth implies (mask/, mask_visib/,
//! scene_gt_info.json), for training on real images and for checking the renderer.

use anyhow::Result;
use std::path::PathBuf;

/// `dpvl render-gt`'s arguments.
#[derive(clap::Args)]
pub struct Args {
    #[arg(long)]
    pub dataset: PathBuf,
    /// Where to write the scene folders (default: into the dataset's own scene folders).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Also write JPEG overlays of the rendered outlines on the photos into this folder.
    #[arg(long)]
    pub overlays: Option<PathBuf>,
    /// Replace masks already in the output's scene folders (refused without it, since a real
    /// dataset's own masks would be lost).
    #[arg(long)]
    pub overwrite: bool,
}

pub fn run(a: Args) -> Result<()> {
    crate::synth::render_gt(
        &a.dataset,
        a.out.as_deref(),
        a.overlays.as_deref(),
        a.overwrite,
    )
}
