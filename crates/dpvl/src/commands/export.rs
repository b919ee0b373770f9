//! `dpvl export`: a checkpoint's weights alone, as fp16, bf16 or fp32: the file to ship. It
//! never replaces its checkpoint, and replaces another file only when asked and only when that
//! file is weights too.

use anyhow::{bail, Context, Result};
use std::path::PathBuf;

/// `dpvl export`'s arguments.
#[derive(clap::Args)]
pub struct Args {
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The weights file to write: a new file, unless --overwrite.
    #[arg(long)]
    pub out: PathBuf,
    /// Replace --out when it is an earlier export or checkpoint (re-training overwrites the
    /// shipped file); any other file is refused.
    #[arg(long)]
    pub overwrite: bool,
    /// fp16 (the default), bf16 or fp32. fp16 rounds 8 times finer than bf16 at the same
    /// size, and is refused only for weights beyond its range (65504).
    #[arg(long, default_value = "fp16")]
    pub dtype: String,
    /// Zoom-in: the window side the file asks inference to use, where a measurement found one
    /// better than the training input (`predict --zoom-input` overrides it). Default: the
    /// checkpoint's.
    #[arg(long, value_parser = super::common::parse_zoom_input)]
    pub zoom_input: Option<u32>,
}

pub fn run(a: Args) -> Result<()> {
    let kind = match a.dtype.as_str() {
        "bf16" => tch::Kind::BFloat16,
        "fp16" => tch::Kind::Half,
        "fp32" => tch::Kind::Float,
        other => bail!("--dtype '{other}': expected fp16, bf16 or fp32"),
    };
    super::common::refuse_to_overwrite(&a.out, &[&a.checkpoint])?;
    if a.out.exists() {
        if !a.overwrite {
            bail!(
                "{} exists; pass --overwrite to replace it, or choose another --out",
                a.out.display()
            );
        }
        // Only a file that is itself weights may go: a typo must not cost a photo or a log.
        dpvl_net::checkpoint::load_meta(&a.out).with_context(|| {
            format!(
                "--overwrite replaces only an earlier export or checkpoint; {} is not one, so it was kept",
                a.out.display()
            )
        })?;
    }
    let (n, zoom_input) =
        dpvl_net::checkpoint::export_weights(&a.checkpoint, &a.out, kind, a.zoom_input)?;
    let mb = std::fs::metadata(&a.out)
        .map(|m| m.len() as f64 / 1e6)
        .unwrap_or(0.0);
    let zoom = zoom_input
        .map(|z| format!(", zoom input {z}"))
        .unwrap_or_default();
    println!(
        "wrote {n} tensors as {} to {} ({mb:.1} MB{zoom})",
        a.dtype,
        a.out.display()
    );
    Ok(())
}
