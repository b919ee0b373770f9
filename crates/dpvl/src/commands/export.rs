//! `dpvl export`: a checkpoint's weights alone, as bf16, fp16 or fp32: the file to ship.

use anyhow::{bail, Result};
use std::path::PathBuf;

/// `dpvl export`'s arguments.
#[derive(clap::Args)]
pub struct Args {
    #[arg(long)]
    pub checkpoint: PathBuf,
    #[arg(long)]
    pub out: PathBuf,
    /// bf16, fp16 or fp32.
    #[arg(long, default_value = "bf16")]
    pub dtype: String,
}

pub fn run(a: Args) -> Result<()> {
    let kind = match a.dtype.as_str() {
        "bf16" => tch::Kind::BFloat16,
        "fp16" => tch::Kind::Half,
        "fp32" => tch::Kind::Float,
        other => bail!("--dtype '{other}': expected bf16, fp16 or fp32"),
    };
    let n = dpvl_net::checkpoint::export_weights(&a.checkpoint, &a.out, kind)?;
    let mb = std::fs::metadata(&a.out)
        .map(|m| m.len() as f64 / 1e6)
        .unwrap_or(0.0);
    println!(
        "wrote {n} tensors as {} to {} ({mb:.1} MB)",
        a.dtype,
        a.out.display()
    );
    Ok(())
}
