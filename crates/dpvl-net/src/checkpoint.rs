//! Self-contained checkpoints (DESIGN.md): one safetensors file holding the weights, the
//! optimiser's moments, and a JSON description (object, camera, config, progress) stored as
//! a byte tensor, so that `predict` needs nothing else and a resumed run continues exactly.
//! Files are written to a temporary name and renamed, so a killed run never leaves a torn one.

use crate::network::KEYPOINTS;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;
use tch::{Kind, Tensor};

pub const FORMAT: &str = "dpvl-checkpoint-1";
const META: &str = "__dpvl_meta__";

/// What a checkpoint says about itself.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Meta {
    pub format: String,
    pub obj_id: u32,
    /// The 9 keypoints (mm, model frame): 8 FPS points, then the centre.
    pub keypoints_3d: Vec<[f64; 3]>,
    pub diameter: f64,
    pub symmetric: bool,
    /// The model's axis-aligned box (mm): min corner, then max corner, for drawing 3D boxes.
    /// Checkpoints from before it was stored lack it.
    #[serde(default)]
    pub model_box: Option<[[f64; 3]; 2]>,
    /// The training camera, row-major K, and the image size.
    pub camera_k: [f64; 9],
    pub image_size: (u32, u32),
    /// The training configuration, as JSON.
    pub config: serde_json::Value,
    /// The next step to run.
    pub step: usize,
    pub adam_t: i64,
    /// GradNorm's task weights and state, for runs that balance with it.
    #[serde(default)]
    pub gradnorm: Option<crate::gradnorm::GradNorm>,
    /// The precision the run trained in (the weights are fp32 either way, and load under
    /// either precision). Checkpoints from before it was stored were trained in fp32.
    #[serde(default)]
    pub precision: crate::precision::Precision,
}

/// Writes `path` atomically: `named` tensors plus the meta.
pub fn save(path: &Path, meta: &Meta, named: &[(String, Tensor)]) -> Result<()> {
    let json = serde_json::to_vec(meta)?;
    let meta_t = Tensor::from_slice(&json);
    let mut all: Vec<(String, Tensor)> = named
        .iter()
        // safetensors stores dense row-major data: channels-last weights are copied out.
        .map(|(n, t)| (n.clone(), t.to_device(tch::Device::Cpu).contiguous()))
        .collect();
    all.push((META.to_string(), meta_t));
    let tmp = path.with_extension("safetensors.tmp");
    Tensor::write_safetensors(&all, &tmp)
        .with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

/// Writes the weights of checkpoint `src` alone (no optimiser state), stored as `kind` (bf16
/// or fp16 halve them: about 26 MB for PVNet), with the same metadata, so that the file
/// predicts, evaluates and warm-starts a training as the checkpoint does. Refuses to write
/// over `src`.
pub fn export_weights(src: &Path, dst: &Path, kind: Kind) -> Result<usize> {
    if dst.exists() && dst.canonicalize().ok() == src.canonicalize().ok() {
        bail!(
            "{} would overwrite the checkpoint it exports",
            dst.display()
        );
    }
    let (meta, tensors) = load(src)?;
    let mut named: Vec<(String, Tensor)> = tensors
        .into_iter()
        .filter(|(n, _)| n.starts_with("model."))
        .map(|(n, t)| {
            // BN's batch counters and other integer buffers keep their kind.
            let t = if t.is_floating_point() {
                t.to_kind(kind)
            } else {
                t
            };
            (n, t)
        })
        .collect();
    if named.is_empty() {
        bail!("{}: no weights to export", src.display());
    }
    named.sort_by(|a, b| a.0.cmp(&b.0));
    let n = named.len();
    save(dst, &meta, &named)?;
    Ok(n)
}

/// Reads a checkpoint. A missing, truncated or foreign file is an error naming it.
pub fn load(path: &Path) -> Result<(Meta, HashMap<String, Tensor>)> {
    if !path.is_file() {
        bail!("{}: no such checkpoint", path.display());
    }
    let tensors = Tensor::read_safetensors(path)
        .map_err(|e| anyhow::anyhow!("{}: not a readable checkpoint ({e})", path.display()))?;
    let mut map: HashMap<String, Tensor> = tensors.into_iter().collect();
    let meta_t = map
        .remove(META)
        .with_context(|| format!("{}: not a dpvl checkpoint (no metadata)", path.display()))?;
    if meta_t.kind() != Kind::Uint8 {
        bail!("{}: corrupt checkpoint metadata", path.display());
    }
    let bytes = Vec::<u8>::try_from(&meta_t)
        .map_err(|e| anyhow::anyhow!("{}: corrupt checkpoint metadata ({e})", path.display()))?;
    let meta: Meta = serde_json::from_slice(&bytes)
        .with_context(|| format!("{}: corrupt checkpoint metadata", path.display()))?;
    if meta.format != FORMAT {
        bail!(
            "{}: checkpoint format '{}', expected '{FORMAT}'",
            path.display(),
            meta.format
        );
    }
    meta.check()
        .map_err(|e| anyhow::anyhow!("{}: corrupt checkpoint metadata: {e}", path.display()))?;
    Ok((meta, map))
}

/// Beyond any object or camera (mm, px): a larger number is an edited or corrupt file, and
/// would only turn into a "PnP failed" or an absurd window far downstream.
const LARGEST: f64 = 1e7;

impl Meta {
    /// What every reader of a checkpoint relies on: 9 finite keypoints, a positive diameter,
    /// a camera `Camera::from_k` accepts, and an image size.
    pub fn check(&self) -> std::result::Result<(), String> {
        let sane = |v: f64| v.is_finite() && v.abs() <= LARGEST;
        if self.keypoints_3d.len() != KEYPOINTS as usize {
            return Err(format!(
                "{} keypoints stored, expected {KEYPOINTS}",
                self.keypoints_3d.len()
            ));
        }
        if let Some(k) = self
            .keypoints_3d
            .iter()
            .find(|k| !k.iter().all(|&v| sane(v)))
        {
            return Err(format!(
                "keypoint {k:?} is not a position within {LARGEST} mm"
            ));
        }
        if !(sane(self.diameter) && self.diameter > 0.0) {
            return Err(format!(
                "diameter {} is not a positive size in mm",
                self.diameter
            ));
        }
        if let Some(b) = &self.model_box {
            if !b.iter().flatten().all(|&v| sane(v)) || (0..3).any(|a| b[0][a] > b[1][a]) {
                return Err(format!("the model box {b:?} is not a box"));
            }
        }
        let (w, h) = self.image_size;
        if w == 0 || h == 0 || w > 1 << 16 || h > 1 << 16 {
            return Err(format!("image size {w}x{h}"));
        }
        if !self.camera_k.iter().all(|&v| sane(v)) {
            return Err(format!(
                "camera K {:?} has entries beyond {LARGEST}",
                self.camera_k
            ));
        }
        dpvl_geometry::Camera::from_k(&self.camera_k, w, h)
            .map(|_| ())
            .map_err(|e| format!("camera: {e}"))
    }
}
