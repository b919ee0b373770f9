//! Writing BOP datasets (synthetic training sets and rendered GT masks): `rgb/`, `depth/`,
//! `mask/`, `mask_visib/`, and the scene's JSON files, streamed so that memory stays constant
//! however many images are written. Encoding an image ([`encode_image`]) is a pure function
//! that callers run in parallel; the [`BopWriter`] writes the results in order.

use crate::bop::{write_json, write_models_info, GtInfo, ModelsInfo};
use crate::error::{DataError, Result};
use crate::Mesh;
use dpvl_geometry::{Camera, Pose};
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ExtendedColorType, ImageEncoder, RgbImage};
use serde_json::json;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// Depth PNGs store `depth_mm / DEPTH_SCALE` as u16 (BOP's `depth_scale`): 0.1 mm steps, up
/// to 6.5 m.
pub const DEPTH_SCALE: f64 = 0.1;

/// One annotated instance to write.
pub struct InstanceRecord<'a> {
    pub obj_id: u32,
    pub pose: Pose,
    pub mask: &'a [bool],
    pub mask_visib: &'a [bool],
    pub info: GtInfo,
}

/// An encoded image: its files and its entries of the scene's JSON files.
pub struct EncodedImage {
    pub im_id: u32,
    files: Vec<(PathBuf, Vec<u8>)>,
    gt: serde_json::Value,
    camera: serde_json::Value,
    info: serde_json::Value,
}

fn png(bytes: &[u8], w: u32, h: u32, color: ExtendedColorType) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Sub)
        .write_image(bytes, w, h, color)
        .map_err(|e| DataError::new("png", format!("cannot encode: {e}")))?;
    Ok(out)
}

/// Encodes one image and its annotations. `depth` is mm per pixel (0 = none), or empty to
/// write no depth image.
pub fn encode_image(
    im_id: u32,
    rgb: &RgbImage,
    depth: &[f32],
    cam: &Camera,
    instances: &[InstanceRecord],
) -> Result<EncodedImage> {
    let (w, h) = rgb.dimensions();
    let n = (w * h) as usize;
    if (!depth.is_empty() && depth.len() != n)
        || instances
            .iter()
            .any(|i| i.mask.len() != n || i.mask_visib.len() != n)
    {
        return Err(DataError::new(
            format!("image {im_id}"),
            "depth or mask size differs from the image",
        ));
    }
    let mut files = vec![(
        PathBuf::from(format!("rgb/{im_id:06}.png")),
        png(rgb.as_raw(), w, h, ExtendedColorType::Rgb8)?,
    )];
    if !depth.is_empty() {
        let raw: Vec<u8> = depth
            .iter()
            .flat_map(|&d| {
                ((d as f64 / DEPTH_SCALE).round().clamp(0.0, 65535.0) as u16).to_be_bytes()
            })
            .collect();
        files.push((
            PathBuf::from(format!("depth/{im_id:06}.png")),
            png(&raw, w, h, ExtendedColorType::L16)?,
        ));
    }
    let mut gt = vec![];
    let mut info = vec![];
    for (k, inst) in instances.iter().enumerate() {
        for (dir, mask) in [("mask", inst.mask), ("mask_visib", inst.mask_visib)] {
            let raw: Vec<u8> = mask.iter().map(|&m| if m { 255 } else { 0 }).collect();
            files.push((
                PathBuf::from(format!("{dir}/{im_id:06}_{k:06}.png")),
                png(&raw, w, h, ExtendedColorType::L8)?,
            ));
        }
        let (r, t) = inst.pose.to_bop();
        gt.push(json!({"cam_R_m2c": r, "cam_t_m2c": t, "obj_id": inst.obj_id}));
        info.push(
            serde_json::to_value(&inst.info)
                .map_err(|e| DataError::new("scene_gt_info", e.to_string()))?,
        );
    }
    Ok(EncodedImage {
        im_id,
        files,
        gt: serde_json::Value::Array(gt),
        camera: json!({"cam_K": cam.k_row_major(), "depth_scale": DEPTH_SCALE}),
        info: serde_json::Value::Array(info),
    })
}

/// A JSON object written one entry at a time, to `PATH.tmp` until `finish` renames it.
struct JsonDictWriter {
    path: PathBuf,
    out: BufWriter<File>,
    first: bool,
}

impl JsonDictWriter {
    fn create(path: PathBuf) -> Result<JsonDictWriter> {
        let tmp = path.with_extension("json.tmp");
        let mut out = BufWriter::new(
            File::create(&tmp).map_err(|e| DataError::new(&tmp, format!("cannot create: {e}")))?,
        );
        out.write_all(b"{")
            .map_err(|e| DataError::new(&tmp, e.to_string()))?;
        Ok(JsonDictWriter {
            path,
            out,
            first: true,
        })
    }

    fn push(&mut self, key: u32, value: &serde_json::Value) -> Result<()> {
        let sep = if self.first { "\n" } else { ",\n" };
        self.first = false;
        write!(self.out, "{sep} \"{key}\": {value}")
            .map_err(|e| DataError::new(&self.path, format!("cannot write: {e}")))
    }

    fn finish(mut self) -> Result<()> {
        let tmp = self.path.with_extension("json.tmp");
        let err = |e: std::io::Error| DataError::new(&self.path, format!("cannot write: {e}"));
        self.out.write_all(b"\n}\n").map_err(err)?;
        self.out.flush().map_err(err)?;
        std::fs::rename(&tmp, &self.path).map_err(err)
    }
}

/// Writes one scene of a BOP dataset.
pub struct BopWriter {
    scene_dir: PathBuf,
    gt: JsonDictWriter,
    camera: JsonDictWriter,
    info: JsonDictWriter,
}

impl BopWriter {
    /// Creates `root/models/` (the meshes and `models_info.json`), `root/camera.json` and the
    /// scene folder `root/SPLIT/SCENE`. Errors name the folder that cannot be written.
    pub fn create(
        root: &Path,
        split: &str,
        scene_id: u32,
        cam: &Camera,
        models: &[(u32, &Mesh)],
        info: &ModelsInfo,
    ) -> Result<BopWriter> {
        let scene_dir = root.join(split).join(format!("{scene_id:06}"));
        for d in ["rgb", "depth", "mask", "mask_visib"] {
            let p = scene_dir.join(d);
            std::fs::create_dir_all(&p)
                .map_err(|e| DataError::new(&p, format!("cannot create the output folder: {e}")))?;
        }
        let models_dir = root.join("models");
        std::fs::create_dir_all(&models_dir)
            .map_err(|e| DataError::new(&models_dir, format!("cannot create: {e}")))?;
        for (id, mesh) in models {
            mesh.write_ply(&models_dir.join(format!("obj_{id:06}.ply")))?;
        }
        write_models_info(&models_dir.join("models_info.json"), info)?;
        write_json(
            &root.join("camera.json"),
            &json!({"cx": cam.cx, "cy": cam.cy, "fx": cam.fx, "fy": cam.fy, "width": cam.width, "height": cam.height, "depth_scale": DEPTH_SCALE}),
        )?;
        Ok(BopWriter {
            gt: JsonDictWriter::create(scene_dir.join("scene_gt.json"))?,
            camera: JsonDictWriter::create(scene_dir.join("scene_camera.json"))?,
            info: JsonDictWriter::create(scene_dir.join("scene_gt_info.json"))?,
            scene_dir,
        })
    }

    pub fn scene_dir(&self) -> &Path {
        &self.scene_dir
    }

    pub fn write(&mut self, image: &EncodedImage) -> Result<()> {
        for (rel, bytes) in &image.files {
            let p = self.scene_dir.join(rel);
            std::fs::write(&p, bytes)
                .map_err(|e| DataError::new(&p, format!("cannot write: {e}")))?;
        }
        self.gt.push(image.im_id, &image.gt)?;
        self.camera.push(image.im_id, &image.camera)?;
        self.info.push(image.im_id, &image.info)
    }

    /// Closes the JSON files; until then the scene has only `*.json.tmp` files.
    /// `scene_gt.json` comes last: a reader takes a scene with it as whole, and
    /// `scene_gt_info.json` is optional to readers, so a kill between the renames must not
    /// leave the one without the other.
    pub fn finish(self) -> Result<()> {
        self.info.finish()?;
        self.camera.finish()?;
        self.gt.finish()
    }
}

/// Writes the `mask/` and `mask_visib/` PNGs (and nothing else) of instance `k` of one image
/// of an existing scene. One instance at a time, so that a caller need not hold every
/// instance's masks of an image at once.
pub fn write_instance_masks(
    scene_dir: &Path,
    im_id: u32,
    k: usize,
    (mask, visib): (&[bool], &[bool]),
    width: u32,
    height: u32,
) -> Result<()> {
    for (dir, m) in [("mask", mask), ("mask_visib", visib)] {
        let d = scene_dir.join(dir);
        std::fs::create_dir_all(&d)
            .map_err(|e| DataError::new(&d, format!("cannot create: {e}")))?;
        let raw: Vec<u8> = m.iter().map(|&v| if v { 255 } else { 0 }).collect();
        let p = d.join(format!("{im_id:06}_{k:06}.png"));
        // Through a temporary file and a rename, so that a killed run leaves no torn mask.
        let tmp = d.join(format!("{im_id:06}_{k:06}.png.tmp"));
        std::fs::write(&tmp, png(&raw, width, height, ExtendedColorType::L8)?)
            .and_then(|()| std::fs::rename(&tmp, &p))
            .map_err(|e| DataError::new(&p, format!("cannot write: {e}")))?;
    }
    Ok(())
}
