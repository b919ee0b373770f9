//! `dpvl pnp`: EPnP with Levenberg-Marquardt refinement (paper Sec. 3.1's last step) on 2D-3D
//! correspondences read as JSON from stdin.

use anyhow::{Context, Result};
use dpvl_geometry::{solve_pnp, Camera};
use nalgebra::{Matrix2, Point2, Vector3};
use serde::{Deserialize, Serialize};
use std::io::Read;

/// `dpvl pnp`'s arguments.
#[derive(clap::Args)]
pub struct Args {
    /// EPnP only, without the Levenberg-Marquardt refinement.
    #[arg(long)]
    pub no_refine: bool,
}

pub fn run(a: Args) -> Result<()> {
    pnp(!a.no_refine)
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

/// The most stdin `dpvl pnp` reads: a million correspondences take some 60 MB of JSON.
const MAX_INPUT_BYTES: u64 = 256 << 20;

fn pnp(refine: bool) -> Result<()> {
    let text = read_request(std::io::stdin().lock(), MAX_INPUT_BYTES)?;
    println!("{}", pnp_json(&text, refine)?);
    Ok(())
}

/// Stdin up to its end, refused past `limit` bytes: a stream that never ends (`yes |`, a
/// tracker writing a request per frame) would otherwise fill memory with no answer.
fn read_request(input: impl Read, limit: u64) -> Result<String> {
    let mut bytes = vec![];
    input
        .take(limit + 1)
        .read_to_end(&mut bytes)
        .context("cannot read stdin")?;
    if bytes.len() as u64 > limit {
        anyhow::bail!(
            "stdin holds more than {} MiB; dpvl pnp reads one JSON request and answers it at its end",
            limit >> 20
        );
    }
    String::from_utf8(bytes).context("stdin is not UTF-8 text")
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A request is read whole up to the limit and refused past it, without reading on.
    #[test]
    fn stdin_past_the_limit_is_refused() {
        assert_eq!(read_request(&b"{}"[..], 2).unwrap(), "{}");
        let e = read_request(std::io::repeat(b'y'), 4 << 20).unwrap_err();
        assert!(e.to_string().contains("more than 4 MiB"), "{e}");
        let e = read_request(&[0xffu8, 0xfe][..], 16).unwrap_err();
        assert!(e.to_string().contains("not UTF-8"), "{e}");
    }
}
