//! `dpvl keypoints`: the object's 9 keypoints (paper Sec. 3.5: 8 by farthest point sampling on
//! the model's vertices, then the bounding-box centre), as JSON.

use anyhow::Result;
use dpvl_data::Mesh;
use dpvl_geometry::object_keypoints;
use serde::Serialize;
use std::path::PathBuf;

/// `dpvl keypoints`'s arguments.
#[derive(clap::Args)]
pub struct Args {
    /// The CAD model (PLY, mm).
    #[arg(long)]
    pub model: PathBuf,
}

pub fn run(a: Args) -> Result<()> {
    keypoints(&a.model)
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
