//! Reading BOP datasets (bop_toolkit's docs/bop_datasets_format.md): `models_info.json`,
//! and per scene `scene_gt.json`, `scene_camera.json`, the optional `scene_gt_info.json`, and
//! the `rgb/` images. Real test sets and our synthetic training sets share this one reader.

use crate::error::{read_json, DataError, Result};
use dpvl_geometry::{Camera, Pose};
use nalgebra::Matrix4;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One entry of `models_info.json`.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelInfo {
    pub diameter: f64,
    pub min: [f64; 3],
    pub size: [f64; 3],
    /// Model-frame transforms under which the object looks the same.
    pub symmetries_discrete: Vec<Pose>,
    /// (axis, offset) of each continuous symmetry.
    pub symmetries_continuous: Vec<([f64; 3], [f64; 3])>,
}

impl ModelInfo {
    /// Objects with any symmetry are scored with ADD-S.
    pub fn is_symmetric(&self) -> bool {
        !self.symmetries_discrete.is_empty() || !self.symmetries_continuous.is_empty()
    }
}

pub type ModelsInfo = BTreeMap<u32, ModelInfo>;

#[derive(Deserialize, Serialize)]
struct RawModelInfo {
    diameter: f64,
    min_x: Option<f64>,
    min_y: Option<f64>,
    min_z: Option<f64>,
    size_x: Option<f64>,
    size_y: Option<f64>,
    size_z: Option<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    symmetries_discrete: Vec<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    symmetries_continuous: Vec<RawContinuous>,
}

#[derive(Deserialize, Serialize)]
struct RawContinuous {
    axis: [f64; 3],
    offset: [f64; 3],
}

fn parse_id(path: &Path, key: &str, what: &str) -> Result<u32> {
    key.trim()
        .parse()
        .map_err(|_| DataError::new(path, format!("'{key}' is not a valid {what} id")))
}

/// A file's entries by their parsed ids. Keys like "3" and "003" name one id, and the second
/// would silently replace the first: refused.
fn by_id<T>(path: &Path, raw: BTreeMap<String, T>, what: &str) -> Result<BTreeMap<u32, T>> {
    let mut out = BTreeMap::new();
    for (key, v) in raw {
        let id = parse_id(path, &key, what)?;
        if out.insert(id, v).is_some() {
            return Err(DataError::new(
                path,
                format!("{what} {id} is given twice (keys that name the same id)"),
            ));
        }
    }
    Ok(out)
}

/// Reads `models_info.json`.
pub fn read_models_info(path: &Path) -> Result<ModelsInfo> {
    let raw: BTreeMap<String, RawModelInfo> = read_json(path)?;
    models_info_from_raw(raw, path)
}

/// Parses the text of a `models_info.json`; `name` only labels errors.
pub fn parse_models_info(text: &str, name: &str) -> Result<ModelsInfo> {
    let raw = serde_json::from_str(text)
        .map_err(|e| DataError::new(name, format!("malformed JSON: {e}")))?;
    models_info_from_raw(raw, Path::new(name))
}

fn models_info_from_raw(raw: BTreeMap<String, RawModelInfo>, path: &Path) -> Result<ModelsInfo> {
    let mut out = BTreeMap::new();
    for (id, r) in by_id(path, raw, "object")? {
        if !(r.diameter.is_finite() && r.diameter > 0.0) {
            return Err(DataError::new(
                path,
                format!("object {id} has diameter {}", r.diameter),
            ));
        }
        let mut syms = Vec::new();
        for s in &r.symmetries_discrete {
            if s.len() != 16 || !s.iter().all(|v| v.is_finite()) {
                return Err(DataError::new(
                    path,
                    format!("object {id} has a symmetry that is not 16 finite numbers"),
                ));
            }
            let m = Matrix4::from_row_slice(s);
            let r: [f64; 9] = std::array::from_fn(|k| m[(k / 3, k % 3)]);
            if !Pose::is_rotation(&r, crate::results::ROTATION_TOLERANCE) {
                return Err(DataError::new(
                    path,
                    format!("object {id} has a symmetry whose rotation part is not a rotation"),
                ));
            }
            syms.push(Pose::from_matrix4(&m).orthonormalised());
        }
        out.insert(
            id,
            ModelInfo {
                diameter: r.diameter,
                min: [
                    r.min_x.unwrap_or(0.0),
                    r.min_y.unwrap_or(0.0),
                    r.min_z.unwrap_or(0.0),
                ],
                size: [
                    r.size_x.unwrap_or(0.0),
                    r.size_y.unwrap_or(0.0),
                    r.size_z.unwrap_or(0.0),
                ],
                symmetries_discrete: syms,
                symmetries_continuous: r
                    .symmetries_continuous
                    .iter()
                    .map(|c| (c.axis, c.offset))
                    .collect(),
            },
        );
    }
    Ok(out)
}

/// Writes `models_info.json` in BOP's layout.
pub fn write_models_info(path: &Path, info: &ModelsInfo) -> Result<()> {
    let raw: BTreeMap<String, RawModelInfo> = info
        .iter()
        .map(|(id, m)| {
            let sym = m
                .symmetries_discrete
                .iter()
                .map(|p| {
                    let (r, t) = p.to_bop();
                    vec![
                        r[0], r[1], r[2], t[0], r[3], r[4], r[5], t[1], r[6], r[7], r[8], t[2],
                        0.0, 0.0, 0.0, 1.0,
                    ]
                })
                .collect();
            let raw = RawModelInfo {
                diameter: m.diameter,
                min_x: Some(m.min[0]),
                min_y: Some(m.min[1]),
                min_z: Some(m.min[2]),
                size_x: Some(m.size[0]),
                size_y: Some(m.size[1]),
                size_z: Some(m.size[2]),
                symmetries_discrete: sym,
                symmetries_continuous: m
                    .symmetries_continuous
                    .iter()
                    .map(|(axis, offset)| RawContinuous {
                        axis: *axis,
                        offset: *offset,
                    })
                    .collect(),
            };
            (id.to_string(), raw)
        })
        .collect();
    write_json(path, &raw)
}

/// Writes JSON atomically (temp file, then rename), naming the file in the error.
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_vec_pretty(value).map_err(|e| DataError::new(path, e.to_string()))?;
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, text)
        .and_then(|_| std::fs::rename(&tmp, path))
        .map_err(|e| DataError::new(path, format!("cannot write: {e}")))
}

/// One annotated object instance.
#[derive(Clone, Debug, PartialEq)]
pub struct GtInstance {
    pub obj_id: u32,
    pub pose: Pose,
}

/// One entry of `scene_gt_info.json`.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
pub struct GtInfo {
    pub bbox_obj: [i64; 4],
    pub bbox_visib: [i64; 4],
    pub px_count_all: u64,
    #[serde(default)]
    pub px_count_valid: u64,
    pub px_count_visib: u64,
    pub visib_fract: f64,
}

/// One image of a scene with its camera and annotations.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneImage {
    pub im_id: u32,
    pub cam_k: [f64; 9],
    pub depth_scale: f64,
    pub instances: Vec<GtInstance>,
    /// `scene_gt_info.json`'s entries, one per instance, when the file exists.
    pub info: Option<Vec<GtInfo>>,
}

/// A BOP scene folder (`scene_gt.json`, `scene_camera.json`, `rgb/`, ...).
#[derive(Clone, Debug)]
pub struct Scene {
    pub id: u32,
    pub dir: PathBuf,
    pub images: BTreeMap<u32, SceneImage>,
}

#[derive(Deserialize, Serialize)]
pub(crate) struct RawGt {
    #[serde(rename = "cam_R_m2c")]
    pub cam_r_m2c: Vec<f64>,
    pub cam_t_m2c: Vec<f64>,
    pub obj_id: u32,
}

#[derive(Deserialize, Serialize)]
pub(crate) struct RawCamera {
    #[serde(rename = "cam_K")]
    pub cam_k: Vec<f64>,
    #[serde(default = "one")]
    pub depth_scale: f64,
}

fn one() -> f64 {
    1.0
}

impl Scene {
    /// Reads one scene folder.
    pub fn open(dir: &Path) -> Result<Scene> {
        let id = dir
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.parse().ok())
            .ok_or_else(|| DataError::new(dir, "a scene folder's name must be its numeric id"))?;
        let gt_path = dir.join("scene_gt.json");
        let cam_path = dir.join("scene_camera.json");
        let info_path = dir.join("scene_gt_info.json");
        let gt: BTreeMap<u32, Vec<RawGt>> = by_id(&gt_path, read_json(&gt_path)?, "image")?;
        let cams: BTreeMap<u32, RawCamera> = by_id(&cam_path, read_json(&cam_path)?, "image")?;
        let infos: Option<BTreeMap<u32, Vec<GtInfo>>> = if info_path.exists() {
            Some(by_id(&info_path, read_json(&info_path)?, "image")?)
        } else {
            None
        };
        let mut cam_by_id = BTreeMap::new();
        for (im, c) in cams {
            let k: [f64; 9] = c.cam_k.try_into().map_err(|_| {
                DataError::new(&cam_path, format!("image {im}: cam_K must have 9 values"))
            })?;
            if !k.iter().all(|v| v.is_finite()) {
                return Err(DataError::new(
                    &cam_path,
                    format!("image {im}: cam_K is not finite"),
                ));
            }
            cam_by_id.insert(im, (k, c.depth_scale));
        }
        let mut images = BTreeMap::new();
        for (im_id, raw) in gt {
            let (cam_k, depth_scale) = *cam_by_id.get(&im_id).ok_or_else(|| {
                DataError::new(
                    &cam_path,
                    format!("image {im_id} has ground truth but no camera"),
                )
            })?;
            let mut instances = Vec::with_capacity(raw.len());
            for (i, r) in raw.into_iter().enumerate() {
                let bad = || {
                    DataError::new(&gt_path, format!("image {im_id}, instance {i}: cam_R_m2c needs 9 and cam_t_m2c 3 finite values"))
                };
                let rm: [f64; 9] = r.cam_r_m2c.try_into().map_err(|_| bad())?;
                let tm: [f64; 3] = r.cam_t_m2c.try_into().map_err(|_| bad())?;
                if !rm.iter().chain(&tm).all(|v| v.is_finite()) {
                    return Err(bad());
                }
                if tm
                    .iter()
                    .any(|v| v.abs() > crate::results::MAX_TRANSLATION_MM)
                {
                    return Err(DataError::new(
                        &gt_path,
                        format!(
                            "image {im_id}, instance {i}: cam_t_m2c is absurdly far (over 1e12 mm)"
                        ),
                    ));
                }
                if !Pose::is_rotation(&rm, crate::results::ROTATION_TOLERANCE) {
                    return Err(DataError::new(
                        &gt_path,
                        format!("image {im_id}, instance {i}: cam_R_m2c is not a rotation matrix (orthonormal with determinant +1, to 1e-2)"),
                    ));
                }
                instances.push(GtInstance {
                    obj_id: r.obj_id,
                    pose: Pose::from_bop(&rm, &tm),
                });
            }
            let info = match &infos {
                Some(all) => {
                    let v = all.get(&im_id).cloned().unwrap_or_default();
                    if v.len() != instances.len() {
                        return Err(DataError::new(
                            &info_path,
                            format!(
                                "image {im_id} has {} info entries for {} instances",
                                v.len(),
                                instances.len()
                            ),
                        ));
                    }
                    Some(v)
                }
                None => None,
            };
            images.insert(
                im_id,
                SceneImage {
                    im_id,
                    cam_k,
                    depth_scale,
                    instances,
                    info,
                },
            );
        }
        Ok(Scene {
            id,
            dir: dir.to_path_buf(),
            images,
        })
    }

    /// The RGB image file of `im_id` (`rgb/IMID.png` or `.jpg`), or an error naming the
    /// expected path.
    pub fn rgb_path(&self, im_id: u32) -> Result<PathBuf> {
        let stem = self.dir.join("rgb").join(format!("{im_id:06}"));
        ["png", "jpg", "jpeg"]
            .iter()
            .map(|ext| stem.with_extension(ext))
            .find(|p| p.exists())
            .ok_or_else(|| DataError::new(stem.with_extension("png"), "image not found"))
    }

    /// `mask/` or `mask_visib/` file of instance `gt_idx` of image `im_id`.
    pub fn mask_path(&self, kind: &str, im_id: u32, gt_idx: usize) -> PathBuf {
        self.dir
            .join(kind)
            .join(format!("{im_id:06}_{gt_idx:06}.png"))
    }

    /// Reads a mask PNG (any non-zero pixel is inside) as row-major booleans, with its size.
    pub fn read_mask(
        &self,
        kind: &str,
        im_id: u32,
        gt_idx: usize,
    ) -> Result<(Vec<bool>, u32, u32)> {
        let p = self.mask_path(kind, im_id, gt_idx);
        let img = read_image(&p)?.into_luma8();
        let (w, h) = img.dimensions();
        Ok((img.into_raw().into_iter().map(|v| v > 0).collect(), w, h))
    }
}

/// Decodes an image file of any format the `image` crate reads, by its content rather than
/// its name. The one way the pipeline opens an image (photos, masks, backgrounds): a pipe or a
/// device is refused unread, where `image::open` would block on it forever.
pub fn read_image(path: &Path) -> Result<image::DynamicImage> {
    image_reader(path)?
        .decode()
        .map_err(|e| DataError::new(path, format!("cannot decode image: {e}")))
}

/// An image's width and height, from its header alone, its format guessed from its content
/// as [`read_image`] guesses it (a pipe or a device refused unread).
pub fn read_image_size(path: &Path) -> Result<(u32, u32)> {
    image_reader(path)?
        .into_dimensions()
        .map_err(|e| DataError::new(path, format!("cannot read the image's size: {e}")))
}

/// A reader of a regular file, its format guessed from its first bytes.
fn image_reader(path: &Path) -> Result<image::ImageReader<std::io::BufReader<std::fs::File>>> {
    crate::error::check_regular_file(path)?;
    image::ImageReader::open(path)
        .map_err(|e| DataError::new(path, format!("cannot open image: {e}")))?
        .with_guessed_format()
        .map_err(|e| DataError::new(path, format!("cannot read image: {e}")))
}

/// Loads an 8-bit RGB image. Grayscale images are an error (a colour network cannot use
/// them); an alpha channel is dropped.
pub fn read_rgb(path: &Path) -> Result<image::RgbImage> {
    let img = read_image(path)?;
    match img.color() {
        image::ColorType::Rgb8 | image::ColorType::Rgba8 => Ok(img.into_rgb8()),
        other => Err(DataError::new(
            path,
            format!("expected an 8-bit RGB image, found {other:?}"),
        )),
    }
}

/// A BOP dataset: the models' information and the scenes of one split.
#[derive(Clone, Debug)]
pub struct BopDataset {
    /// The dataset root (holds `models/` and the split folders).
    pub root: PathBuf,
    pub models_info: ModelsInfo,
    pub scenes: Vec<Scene>,
    /// Width and height from the root's `camera.json`, when it exists.
    pub image_size: Option<(u32, u32)>,
}

impl BopDataset {
    /// Opens a dataset from its root (using its `test` split, or its only split), from a split
    /// folder, or from a single scene folder. `models/models_info.json` is looked up in the
    /// folder and up to two levels above it.
    pub fn open(path: &Path) -> Result<BopDataset> {
        if !path.is_dir() {
            return Err(DataError::new(path, "not a folder"));
        }
        let is_scene = |p: &Path| p.join("scene_gt.json").is_file();
        let scene_dirs = |p: &Path| -> Result<Vec<PathBuf>> {
            let mut v: Vec<PathBuf> = std::fs::read_dir(p)
                .map_err(|e| DataError::new(p, format!("cannot list: {e}")))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| is_scene(p))
                .collect();
            v.sort();
            Ok(v)
        };
        let (root, dirs) = if is_scene(path) {
            (
                path.parent()
                    .and_then(Path::parent)
                    .unwrap_or(path)
                    .to_path_buf(),
                vec![path.to_path_buf()],
            )
        } else if !scene_dirs(path)?.is_empty() {
            (
                path.parent().unwrap_or(path).to_path_buf(),
                scene_dirs(path)?,
            )
        } else {
            let mut splits: Vec<PathBuf> = std::fs::read_dir(path)
                .map_err(|e| DataError::new(path, format!("cannot list: {e}")))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.is_dir() && scene_dirs(p).map(|v| !v.is_empty()).unwrap_or(false))
                .collect();
            splits.sort();
            let split = splits
                .iter()
                .find(|p| p.file_name().is_some_and(|n| n == "test"))
                .or(splits.first())
                .ok_or_else(|| match unfinished_scene(path) {
                    Some(tmp) => DataError::new(
                        path,
                        format!(
                            "an unfinished dataset: {} is there but no scene_gt.json (the \
                             `dpvl synth` that wrote it was stopped); make it again with \
                             `dpvl synth --overwrite`",
                            tmp.display()
                        ),
                    ),
                    None => {
                        DataError::new(path, "no BOP scene (a folder with scene_gt.json) found")
                    }
                })?
                .clone();
            (path.to_path_buf(), scene_dirs(&split)?)
        };
        let info_path = [root.clone(), path.to_path_buf()]
            .iter()
            .map(|r| r.join("models").join("models_info.json"))
            .find(|p| p.is_file())
            .ok_or_else(|| {
                DataError::new(
                    root.join("models/models_info.json"),
                    "models_info.json not found",
                )
            })?;
        let models_info = read_models_info(&info_path)?;
        let scenes = dirs
            .iter()
            .map(|d| Scene::open(d))
            .collect::<Result<Vec<_>>>()?;
        // Scenes `1/` and `000001/` would share image keys and mix their ground truth.
        let mut ids = std::collections::BTreeSet::new();
        if let Some(dup) = scenes.iter().find(|s| !ids.insert(s.id)) {
            return Err(DataError::new(
                &dup.dir,
                format!("two scene folders have the id {}", dup.id),
            ));
        }
        let cam_path = root.join("camera.json");
        let image_size = if cam_path.is_file() {
            #[derive(Deserialize)]
            struct Size {
                width: u32,
                height: u32,
            }
            let s: Size = read_json(&cam_path)?;
            // Sides past 2^14 overflow the u32 pixel counts of masks and renders.
            if !(1..=16_384).contains(&s.width) || !(1..=16_384).contains(&s.height) {
                return Err(DataError::new(
                    &cam_path,
                    format!(
                        "image size {}x{} is not between 1 and 16384 per side",
                        s.width, s.height
                    ),
                ));
            }
            Some((s.width, s.height))
        } else {
            // No camera.json (T-LESS has camera_primesense.json; a set of one's own may have
            // none): the images say their size, so that masks rendered for them fit them.
            first_image_size(&scenes)?
        };
        Ok(BopDataset {
            root,
            models_info,
            scenes,
            image_size,
        })
    }

    /// The model file of `obj_id`: `models_eval/` (what BOP scores with) when `eval` is set and
    /// it exists, else `models/`.
    pub fn model_path(&self, obj_id: u32, eval: bool) -> Result<PathBuf> {
        let name = format!("obj_{obj_id:06}.ply");
        let eval_path = self.root.join("models_eval").join(&name);
        if eval && eval_path.is_file() {
            return Ok(eval_path);
        }
        let p = self.root.join("models").join(&name);
        if p.is_file() {
            Ok(p)
        } else {
            Err(DataError::new(p, "model not found"))
        }
    }

    /// The mesh of every object in `models_info.json`, by id (`models/`).
    pub fn read_meshes(&self) -> Result<BTreeMap<u32, crate::Mesh>> {
        self.models_info
            .keys()
            .map(|&id| Ok((id, crate::Mesh::read_ply(&self.model_path(id, false)?)?)))
            .collect()
    }

    /// The camera of an image; the image size comes from `camera.json`, else from the first
    /// image's header, and is 640x480 (LINEMOD's) only for a dataset with neither.
    pub fn camera(&self, image: &SceneImage) -> Result<Camera> {
        let (w, h) = self.image_size.unwrap_or((640, 480));
        Camera::from_k(&image.cam_k, w, h)
            .map_err(|m| DataError::new(&self.root, format!("image {}: {m}", image.im_id)))
    }

    /// Every (scene, image, instance index, instance).
    pub fn instances(&self) -> impl Iterator<Item = (&Scene, &SceneImage, usize, &GtInstance)> {
        self.scenes.iter().flat_map(|s| {
            s.images.values().flat_map(move |im| {
                im.instances
                    .iter()
                    .enumerate()
                    .map(move |(i, g)| (s, im, i, g))
            })
        })
    }
}

/// The size of the first image of the first scene that has one (read from its header), within
/// the same bounds as `camera.json`'s; `None` for a dataset without images.
fn first_image_size(scenes: &[Scene]) -> Result<Option<(u32, u32)>> {
    let Some(path) = scenes
        .iter()
        .flat_map(|s| s.images.keys().filter_map(move |&id| s.rgb_path(id).ok()))
        .next()
    else {
        return Ok(None);
    };
    let (w, h) = read_image_size(&path)?;
    if !(1..=16_384).contains(&w) || !(1..=16_384).contains(&h) {
        return Err(DataError::new(
            &path,
            format!("image size {w}x{h} is not between 1 and 16384 per side"),
        ));
    }
    Ok(Some((w, h)))
}

/// The `scene_gt.json.tmp` of a scene whose writer never finished (`BopWriter` renames it
/// only at the end), in `root` or up to two folders below it (a split, then a scene).
fn unfinished_scene(root: &Path) -> Option<PathBuf> {
    let subdirs = |p: &Path| -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(p)
            .map(|r| r.filter_map(|e| e.ok().map(|e| e.path())).collect())
            .unwrap_or_default();
        v.retain(|p| p.is_dir());
        v.sort();
        v
    };
    let splits = subdirs(root);
    let scenes = splits.iter().flat_map(|s| subdirs(s));
    std::iter::once(root.to_path_buf())
        .chain(splits.clone())
        .chain(scenes)
        .map(|d| d.join("scene_gt.json.tmp"))
        .find(|t| t.is_file())
}
