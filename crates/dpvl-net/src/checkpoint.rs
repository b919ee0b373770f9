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
    /// The zoom-in window's side at inference, where it is not the training input (`dpvl
    /// export --zoom-input`, chosen by measurement: docs/EXPERIMENTS.md, "A larger window at
    /// inference"). None: the training input.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub zoom_input: Option<u32>,
}

/// Whether every value of `t` is finite: what a checkpoint must hold to be written or loaded.
pub fn all_finite(t: &Tensor) -> bool {
    bool::try_from(t.isfinite().all()).unwrap_or(false)
}

/// Writes `path` atomically: `named` tensors plus the meta. Refuses a meta that [`load`]
/// would refuse, and tensors that are not finite (a step that diverged, which a resume, a
/// warm start and predict all refuse), so that no file is written that cannot be read back
/// and the one there, the last good one, is kept.
pub fn save(path: &Path, meta: &Meta, named: &[(String, Tensor)]) -> Result<()> {
    meta.check().map_err(|e| {
        anyhow::anyhow!(
            "{}: not written, its metadata would not load ({e})",
            path.display()
        )
    })?;
    if let Some((name, _)) = named.iter().find(|(_, t)| !all_finite(t)) {
        bail!(
            "{}: not written, {name} holds NaN or infinite values (the run diverged); the file there is kept",
            path.display()
        );
    }
    let json = serde_json::to_vec(meta)?;
    let meta_t = Tensor::from_slice(&json);
    let mut all: Vec<(String, Tensor)> = named
        .iter()
        // safetensors stores dense row-major data: channels-last weights are copied out.
        .map(|(n, t)| (n.clone(), t.to_device(tch::Device::Cpu).contiguous()))
        .collect();
    all.push((META.to_string(), meta_t));
    let tmp = path.with_extension("safetensors.tmp");
    // Writing truncates in place, so a hard link at the temporary name (to the checkpoint
    // being exported, say) would be written through: the old name goes first. Only the name
    // goes; a file linked there keeps its data.
    match std::fs::remove_file(&tmp) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            return Err(e).with_context(|| format!("cannot replace {}", tmp.display()));
        }
        _ => {}
    }
    Tensor::write_safetensors(&all, &tmp)
        .with_context(|| format!("cannot write {}", tmp.display()))?;
    // On the disk before the rename: after a power loss the name then holds the new file or
    // the old one, where a rename that reached the disk before the data left an empty file
    // and no checkpoint at all.
    std::fs::File::open(&tmp)
        .and_then(|f| f.sync_all())
        .with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))?;
    // And the rename itself (best effort: a folder cannot be opened on every system).
    let folder = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let _ = std::fs::File::open(folder).and_then(|d| d.sync_all());
    Ok(())
}

/// The largest finite fp16 value: a weight beyond it would be stored as infinity.
const FP16_MAX: f64 = 65504.0;

/// Writes the weights of checkpoint `src` alone (no optimiser state), stored as `kind` (bf16
/// or fp16 halve them: about 26 MB for PVNet), with the same metadata, so that the file
/// predicts, evaluates and warm-starts a training as the checkpoint does. Refuses to write
/// over `src`, weights that are not finite (a diverged run's), and fp16 for a tensor beyond
/// fp16's range (bf16 keeps fp32's range).
///
/// fp16 is what to ship: its 11-bit significand rounds 8 times finer than bf16's 8 bits at
/// the same size. ADD(-S)'s 10% bar is a few millimetres from many poses, so rounding moves
/// single images across it: one ape scored 49% in bf16 and 57% in fp16 (as in fp32) on one
/// held-out set, 2 points apart over 600 images (docs/EXPERIMENTS.md, "Shipping in fp16").
///
/// `zoom_input`, when given, becomes the file's [`Meta::zoom_input`] (none where it is the
/// training input); else the checkpoint's is kept. Returns the number of tensors written and
/// the zoom input the file stores.
pub fn export_weights(
    src: &Path,
    dst: &Path,
    kind: Kind,
    zoom_input: Option<u32>,
) -> Result<(usize, Option<u32>)> {
    // The file is written under a temporary name first: that name must not be the source's
    // either (exporting `X.safetensors.tmp` to `X.safetensors`).
    let same = |p: &Path| p.exists() && p.canonicalize().ok() == src.canonicalize().ok();
    if same(dst) || same(&dst.with_extension("safetensors.tmp")) {
        bail!(
            "{} would overwrite the checkpoint it exports",
            dst.display()
        );
    }
    let (mut meta, tensors) = load(src)?;
    if let Some(side) = zoom_input {
        meta.zoom_input = (Some(side) != meta.trained_zoom_input()).then_some(side);
        meta.check()
            .map_err(|e| anyhow::anyhow!("{}: {e}", src.display()))?;
    }
    let mut named: Vec<(String, Tensor)> = tensors
        .into_iter()
        .filter(|(n, _)| n.starts_with("model."))
        .collect();
    if named.is_empty() {
        bail!("{}: no weights to export", src.display());
    }
    // Checked before the conversion, which would turn a weight beyond fp16 into infinity.
    for (n, t) in named
        .iter()
        .filter(|(_, t)| t.is_floating_point() && t.numel() > 0)
    {
        let largest = t.to_kind(Kind::Double).abs().max().double_value(&[]);
        if !largest.is_finite() {
            bail!(
                "{}: tensor {n} holds values that are not finite (a run that diverged?); nothing exported",
                src.display()
            );
        }
        if kind == Kind::Half && largest > FP16_MAX {
            bail!(
                "{}: tensor {n} holds values beyond fp16's range ({FP16_MAX}); export it with --dtype bf16 or fp32",
                src.display()
            );
        }
    }
    for (_, t) in named.iter_mut() {
        // BN's batch counters and other integer buffers keep their kind.
        if t.is_floating_point() {
            *t = t.to_kind(kind);
        }
    }
    named.sort_by(|a, b| a.0.cmp(&b.0));
    let n = named.len();
    save(dst, &meta, &named)?;
    Ok((n, meta.zoom_input))
}

/// Reads a checkpoint. A missing, truncated or foreign file is an error naming it.
pub fn load(path: &Path) -> Result<(Meta, HashMap<String, Tensor>)> {
    // The header first: tch's reader takes the whole file into memory before it looks at it,
    // so a large file given by mistake (an archive, another program's 14 GB model) would be
    // read whole to be refused afterwards, or refused for want of memory.
    load_meta(path)?;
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
    Ok((parse_meta(path, &bytes)?, map))
}

/// The safetensors format's own bound on its JSON header.
const MAX_HEADER: u64 = 100_000_000;

/// Reads a checkpoint's metadata alone: its header and the metadata's bytes, not the
/// weights and optimiser moments (about 150 MB for PVNet), for callers that need only the
/// step or the config. The tensors are not read, so a file torn after its metadata passes
/// here and fails in [`load`].
pub fn load_meta(path: &Path) -> Result<Meta> {
    use std::io::{Read, Seek, SeekFrom};
    if !path.is_file() {
        bail!("{}: no such checkpoint", path.display());
    }
    let unreadable =
        |why: &str| anyhow::anyhow!("{}: not a readable checkpoint ({why})", path.display());
    let mut f =
        std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let len = f.metadata()?.len();
    let mut n = [0u8; 8];
    f.read_exact(&mut n)
        .map_err(|_| unreadable("shorter than its header"))?;
    let n = u64::from_le_bytes(n);
    if n > MAX_HEADER || n > len.saturating_sub(8) {
        return Err(unreadable("its header's length is past the file's end"));
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header)
        .map_err(|_| unreadable("torn header"))?;
    let header: serde_json::Value =
        serde_json::from_slice(&header).map_err(|_| unreadable("its header is not JSON"))?;
    let entry = header
        .get(META)
        .with_context(|| format!("{}: not a dpvl checkpoint (no metadata)", path.display()))?;
    let offsets = entry
        .get("data_offsets")
        .and_then(|o| serde_json::from_value::<[u64; 2]>(o.clone()).ok());
    let (start, end) = match (entry.get("dtype").and_then(|d| d.as_str()), offsets) {
        (Some("U8"), Some([a, b])) if a <= b && b <= len - 8 - n => (8 + n + a, 8 + n + b),
        _ => bail!("{}: corrupt checkpoint metadata", path.display()),
    };
    let mut bytes = vec![0u8; (end - start) as usize];
    f.seek(SeekFrom::Start(start))?;
    f.read_exact(&mut bytes)
        .map_err(|_| unreadable("torn metadata"))?;
    parse_meta(path, &bytes)
}

/// The metadata from its stored bytes, checked as [`load`] checks it.
fn parse_meta(path: &Path, bytes: &[u8]) -> Result<Meta> {
    let meta: Meta = serde_json::from_slice(bytes)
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
    Ok(meta)
}

/// Beyond any object or camera (mm, px): a larger number is an edited or corrupt file, and
/// would only turn into a "PnP failed" or an absurd window far downstream.
const LARGEST: f64 = 1e7;

impl Meta {
    /// The zoom-in window side the network was trained at; none for a model trained on fixed
    /// windows, or a config that does not say.
    pub fn trained_zoom_input(&self) -> Option<u32> {
        match serde_json::from_value(self.config.get("size")?.clone()) {
            Ok(crate::samples::BatchSize::Zoom(rule)) => Some(rule.input),
            _ => None,
        }
    }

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
        if let Some(n) = self.zoom_input {
            if self.trained_zoom_input().is_none() {
                return Err(format!(
                    "zoom input {n} for a model not trained on zoom-in windows"
                ));
            }
            dpvl_geometry::crop::check_input(n).map_err(|e| format!("zoom input {e}"))?;
        }
        dpvl_geometry::Camera::from_k(&self.camera_k, w, h)
            .map(|_| ())
            .map_err(|e| format!("camera: {e}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meta() -> Meta {
        Meta {
            format: FORMAT.to_string(),
            obj_id: 1,
            keypoints_3d: vec![[1.0, 2.0, 3.0]; KEYPOINTS as usize],
            diameter: 100.0,
            symmetric: false,
            model_box: None,
            camera_k: [572.4, 0.0, 325.3, 0.0, 573.6, 242.0, 0.0, 0.0, 1.0],
            image_size: (640, 480),
            config: serde_json::json!({}),
            step: 0,
            adam_t: 0,
            gradnorm: None,
            precision: Default::default(),
            zoom_input: None,
        }
    }

    fn max_relative_error(exported: &Path, want: &Tensor) -> f64 {
        let (_, t) = load(exported).unwrap();
        let got = t["model.w"].to_kind(Kind::Double);
        let want = want.to_kind(Kind::Double);
        ((got - &want).abs() / want.abs()).max().double_value(&[])
    }

    /// fp16 keeps a weight to 2^-11 of itself and bf16 to 2^-8, at the same size: the
    /// reason fp16 is the default. A weight fp16 cannot hold is refused, never stored as inf.
    #[test]
    fn fp16_rounds_finer_than_bf16_and_refuses_what_it_cannot_hold() {
        let dir = std::env::temp_dir().join(format!("dpvl-export-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let ckpt = dir.join("checkpoint.safetensors");
        // Weights away from zero, so that the relative error is rounding's alone.
        let w = Tensor::randn([1000], (Kind::Float, tch::Device::Cpu)).abs() + 0.01;
        let count = Tensor::from_slice(&[7i64]);
        let named = vec![
            ("model.w".to_string(), w.shallow_clone()),
            ("model.bn.num_batches_tracked".to_string(), count),
            ("adam.m.w".to_string(), w.zeros_like()),
        ];
        save(&ckpt, &meta(), &named).unwrap();
        let (half, bf16) = (dir.join("half.safetensors"), dir.join("bf16.safetensors"));
        assert_eq!(export_weights(&ckpt, &half, Kind::Half, None).unwrap().0, 2);
        export_weights(&ckpt, &bf16, Kind::BFloat16, None).unwrap();
        let (e16, eb16) = (max_relative_error(&half, &w), max_relative_error(&bf16, &w));
        assert!(e16 <= 2f64.powi(-11) * 1.001, "fp16 error {e16}");
        assert!(eb16 > 4.0 * e16, "bf16 {eb16} against fp16 {e16}");
        let (_, t) = load(&half).unwrap();
        assert_eq!(t["model.w"].kind(), Kind::Half);
        assert_eq!(t["model.bn.num_batches_tracked"].int64_value(&[0]), 7);
        assert!(!t.contains_key("adam.m.w"), "no optimiser state");

        let big = w.copy();
        let _ = big.get(3).fill_(1e5);
        save(&ckpt, &meta(), &[("model.w".to_string(), big)]).unwrap();
        let out = dir.join("refused.safetensors");
        let e = export_weights(&ckpt, &out, Kind::Half, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("model.w") && e.contains("--dtype bf16"), "{e}");
        assert!(!out.exists(), "nothing written");
        export_weights(&ckpt, &out, Kind::BFloat16, None).expect("bf16 holds it");
        // A diverged run's weights are refused in every kind, and nothing is written.
        let _ = std::fs::remove_file(&out);
        let nan = w.copy();
        let _ = nan.get(5).fill_(f64::NAN);
        // Written as a dpvl before this one's save check would have (save now refuses it).
        let json = serde_json::to_vec(&meta()).unwrap();
        let named = [
            ("model.w".to_string(), nan),
            (META.to_string(), Tensor::from_slice(&json)),
        ];
        Tensor::write_safetensors(&named, &ckpt).unwrap();
        for kind in [Kind::Half, Kind::BFloat16, Kind::Float] {
            let e = export_weights(&ckpt, &out, kind, None)
                .unwrap_err()
                .to_string();
            assert!(e.contains("not finite"), "{kind:?}: {e}");
            assert!(!out.exists());
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// The metadata read alone is the metadata `load` reads, and a file cut or foreign
    /// anywhere before its end is an error, never a panic or a huge allocation.
    #[test]
    fn the_metadata_alone_is_what_load_reads_and_a_torn_file_is_refused() {
        let dir = std::env::temp_dir().join(format!("dpvl-meta-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let ckpt = dir.join("checkpoint.safetensors");
        let mut m = meta();
        m.step = 1234;
        m.config = serde_json::json!({"cosine_steps": 367});
        let w = Tensor::randn([4000], (Kind::Float, tch::Device::Cpu));
        save(&ckpt, &m, &[("model.w".to_string(), w)]).unwrap();
        assert_eq!(load_meta(&ckpt).unwrap(), load(&ckpt).unwrap().0);
        assert_eq!(load_meta(&ckpt).unwrap().step, 1234);
        // Diverged weights are not written over the good ones.
        let good = std::fs::read(&ckpt).unwrap();
        for bad in [f64::NAN, f64::INFINITY] {
            let w = Tensor::randn([4000], (Kind::Float, tch::Device::Cpu));
            let _ = w.get(17).fill_(bad);
            let e = save(&ckpt, &m, &[("model.w".to_string(), w)]).unwrap_err();
            assert!(
                e.to_string().contains("model.w holds NaN or infinite"),
                "{e}"
            );
            assert_eq!(std::fs::read(&ckpt).unwrap(), good);
        }

        let bytes = std::fs::read(&ckpt).unwrap();
        let torn = dir.join("torn.safetensors");
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
        let [a, b]: [usize; 2] =
            serde_json::from_value(header[META]["data_offsets"].clone()).unwrap();
        // Cut inside the length, inside the header, and inside the metadata's bytes.
        for cut in [0, 5, 8 + n / 2, 8 + n + a + 1, 8 + n + b - 1] {
            std::fs::write(&torn, &bytes[..cut]).unwrap();
            let got = load_meta(&torn);
            assert!(got.is_err(), "cut at {cut} of {}", bytes.len());
            assert!(got.unwrap_err().to_string().contains("torn.safetensors"));
        }
        // Offsets past the end, with the file whole.
        let mut past = header.clone();
        past[META]["data_offsets"] = serde_json::json!([a, bytes.len()]);
        let past = serde_json::to_vec(&past).unwrap();
        let mut edited = (past.len() as u64).to_le_bytes().to_vec();
        edited.extend_from_slice(&past);
        edited.extend_from_slice(&bytes[8 + n..]);
        std::fs::write(&torn, &edited).unwrap();
        let e = load_meta(&torn).unwrap_err().to_string();
        assert!(e.contains("corrupt checkpoint metadata"), "{e}");
        // A header length far past the file's end is refused before anything is allocated.
        let mut absurd = bytes.clone();
        absurd[..8].copy_from_slice(&u64::MAX.to_le_bytes());
        std::fs::write(&torn, &absurd).unwrap();
        let e = load_meta(&torn).unwrap_err().to_string();
        assert!(e.contains("past the file's end"), "{e}");
        // A safetensors file of another program's.
        let other = dir.join("other.safetensors");
        Tensor::write_safetensors(
            &[("w", Tensor::ones([3], (Kind::Float, tch::Device::Cpu)))],
            &other,
        )
        .unwrap();
        let e = load_meta(&other).unwrap_err().to_string();
        assert!(e.contains("no metadata"), "{e}");
        assert!(load_meta(&dir.join("absent.safetensors")).is_err());
        // What would not load is not written.
        let mut absurd = meta();
        absurd.keypoints_3d[2] = [0.0, 0.0, 1e9];
        let refused = dir.join("refused.safetensors");
        let e = save(&refused, &absurd, &[]).unwrap_err().to_string();
        assert!(
            e.contains("not written") && e.contains("within 10000000 mm"),
            "{e}"
        );
        assert!(!refused.exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A large file of another program's is refused from its header, unread: another
    /// safetensors header, then 64 GiB (sparse: no disk is used).
    #[test]
    fn a_huge_foreign_file_is_refused_from_its_header() {
        use std::io::Write;
        let dir = std::env::temp_dir().join(format!("dpvl-huge-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("huge.safetensors");
        let header = br#"{"w":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}"#;
        let mut f = std::fs::File::create(&path).unwrap();
        f.write_all(&(header.len() as u64).to_le_bytes()).unwrap();
        f.write_all(header).unwrap();
        f.set_len(64 << 30).unwrap();
        drop(f);
        let Err(e) = load(&path) else {
            panic!("a foreign file loaded");
        };
        let e = e.to_string();
        assert!(
            e.contains("huge.safetensors") && e.contains("no metadata"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// The zoom input a file stores is one a measurement chose over the training input: the
    /// training input itself is stored as none, and a model without zoom-in windows has none.
    #[test]
    fn an_export_stores_a_zoom_input_only_where_it_means_one() {
        let dir = std::env::temp_dir().join(format!("dpvl-export-zoom-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let ckpt = dir.join("checkpoint.safetensors");
        let out = dir.join("w.safetensors");
        let w = vec![(
            "model.w".to_string(),
            Tensor::ones([4], (Kind::Float, tch::Device::Cpu)),
        )];
        let mut zoom = meta();
        zoom.config = serde_json::json!({
            "size": crate::samples::BatchSize::Zoom(dpvl_geometry::CropRule::default())
        });
        save(&ckpt, &zoom, &w).unwrap();
        assert_eq!(zoom.trained_zoom_input(), Some(96));
        for (asked, stored) in [(Some(128), Some(128)), (Some(96), None), (None, None)] {
            let (_, got) = export_weights(&ckpt, &out, Kind::Half, asked).unwrap();
            assert_eq!(got, stored, "asked {asked:?}");
            assert_eq!(load(&out).unwrap().0.zoom_input, stored);
        }
        export_weights(&ckpt, &out, Kind::Half, Some(128)).unwrap();
        let (_, kept) =
            export_weights(&out, &dir.join("again.safetensors"), Kind::Half, None).unwrap();
        assert_eq!(kept, Some(128), "a re-export keeps the stored side");
        let e = export_weights(&ckpt, &out, Kind::Half, Some(100))
            .unwrap_err()
            .to_string();
        assert!(e.contains("zoom input 100"), "{e}");
        save(&ckpt, &meta(), &w).unwrap();
        let e = export_weights(&ckpt, &out, Kind::Half, Some(128))
            .unwrap_err()
            .to_string();
        assert!(e.contains("not trained on zoom-in"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
