//! Whole datasets: `dpvl synth` (a synthetic BOP training set, streamed to disk in parallel
//! chunks with constant memory) and `dpvl render-gt` (masks and GT info for a real BOP set).

use crate::background::Backgrounds;
use crate::compose::{gt_info, synthesize, SceneObject, SynthConfig};
use crate::raster::{render, silhouette, Light, RenderInstance};
use dpvl_data::bop::{write_json, ModelInfo, ModelsInfo};
use dpvl_data::bop_writer::{encode_image, write_instance_masks, BopWriter, InstanceRecord};
use dpvl_data::{BopDataset, DataError, GtInfo, Mesh};
use dpvl_geometry::Camera;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// Images rendered in parallel before they are written; memory is bounded by this, not by
/// the dataset's size.
const CHUNK: usize = 32;

/// The most GT instances `render_gt` renders in one image. Each holds two masks in memory
/// until its image is written, and the renderer's instance buffer is 16-bit.
pub const MAX_INSTANCES_PER_IMAGE: usize = 1000;

/// In a scene folder `render_gt` writes masks into: they are its own, not a dataset's, so a
/// rerun (after a kill, say) may replace them.
pub const RENDER_GT_MARKER: &str = ".dpvl-render-gt";

/// The first thing in `out` that [`write_synthetic_dataset`] does not write there, besides
/// the caller's `marker` (a scene, a run or a note a user put beside or inside a synthetic
/// set): replacing a set removes its folders whole, so it must first know they hold only its
/// own files. A `.tmp` file is a write a kill cut short.
pub fn first_foreign_file(out: &Path, marker: &str) -> Result<Option<PathBuf>, DataError> {
    let entries = |dir: &Path| -> Result<Vec<(PathBuf, String)>, DataError> {
        if !dir.exists() {
            return Ok(vec![]);
        }
        let rd = std::fs::read_dir(dir).map_err(|e| DataError::new(dir, e.to_string()))?;
        rd.map(|e| {
            let e = e.map_err(|e| DataError::new(dir, e.to_string()))?;
            let name = e.file_name().to_string_lossy().into_owned();
            // A file's write cut short; a folder named so is no folder of ours.
            let is_file = e.file_type().is_ok_and(|t| t.is_file());
            let name = match name.strip_suffix(".tmp") {
                Some(n) if is_file => n.to_string(),
                _ => name,
            };
            Ok((e.path(), name))
        })
        .collect()
    };
    for (p, n) in entries(out)? {
        let ours = match n.as_str() {
            "train" | "models" => p.is_dir(),
            "camera.json" => p.is_file(),
            _ => n == marker && p.is_file(),
        };
        if !ours {
            return Ok(Some(p));
        }
    }
    for (p, n) in entries(&out.join("models"))? {
        let ours = n == "models_info.json" || (n.starts_with("obj_") && n.ends_with(".ply"));
        if !(ours && p.is_file()) {
            return Ok(Some(p));
        }
    }
    // BOP's numbered images and masks: digits and underscores, then .png.
    let numbered = |n: &str| {
        n.strip_suffix(".png")
            .is_some_and(|s| !s.is_empty() && s.chars().all(|c| c.is_ascii_digit() || c == '_'))
    };
    for (scene, n) in entries(&out.join("train"))? {
        if !(n == "000000" && scene.is_dir()) {
            return Ok(Some(scene));
        }
        for (p, n) in entries(&scene)? {
            let ours = match n.as_str() {
                "rgb" | "depth" | "mask" | "mask_visib" => p.is_dir(),
                // render-gt's marker: it may have rendered masks into the set.
                "scene_gt.json" | "scene_camera.json" | "scene_gt_info.json" | RENDER_GT_MARKER => {
                    p.is_file()
                }
                _ => false,
            };
            if !ours {
                return Ok(Some(p));
            }
            if p.is_dir() {
                if let Some((f, _)) = entries(&p)?
                    .into_iter()
                    .find(|(f, n)| !(numbered(n) && f.is_file()))
                {
                    return Ok(Some(f));
                }
            }
        }
    }
    Ok(None)
}

/// `models_info.json`'s entry for a mesh: diameter, bounding box, no symmetry.
pub fn model_info(mesh: &Mesh) -> ModelInfo {
    let v = mesh.vertices_f64();
    let mut lo = [f64::MAX; 3];
    let mut hi = [f64::MIN; 3];
    for p in &v {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    ModelInfo {
        diameter: mesh.diameter(),
        min: lo,
        size: std::array::from_fn(|k| hi[k] - lo[k]),
        symmetries_discrete: vec![],
        symmetries_continuous: vec![],
    }
}

/// The random stream of image `im_id`: the same image for the same seed, whatever the chunk
/// size or thread count.
pub fn image_rng(seed: u64, im_id: u32) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(im_id as u64 + 1);
    rng
}

/// What to synthesise.
pub struct SynthJob<'a> {
    pub cfg: SynthConfig,
    pub count: usize,
    pub seed: u64,
    pub target: &'a SceneObject,
    /// Other objects, placed (and annotated) in paste mode.
    pub distractors: &'a [SceneObject],
    pub backgrounds: &'a Backgrounds,
}

/// The most images one dataset may hold: BOP names an image with 6 digits.
pub const MAX_IMAGES: usize = 1_000_000;

/// About how many bytes `count` images take on disk (RGB PNG, masks and annotations), from
/// `dpvl synth` sets at 640x480: 0.53 of the raw RGB bytes on photos (486 KB an image), 0.22
/// on procedural backgrounds (204 KB), whose flat regions compress better.
pub fn estimated_bytes(count: usize, width: u32, height: u32, photos: bool) -> u64 {
    let raw = width as f64 * height as f64 * 3.0;
    let share = if photos { 0.53 } else { 0.22 };
    (count as f64 * raw * share) as u64
}

/// Refuses a count of images one dataset cannot hold.
pub fn check_count(count: usize) -> Result<(), String> {
    if count == 0 || count > MAX_IMAGES {
        return Err(format!(
            "{count} images: a dataset holds 1 to {MAX_IMAGES} (BOP's 6-digit names)"
        ));
    }
    Ok(())
}

/// Refuses `count` images (one dataset or several) that the disk under `out` cannot hold,
/// before anything is written: a typo in `--count` must not fill the disk and stop
/// everything else on the machine. A file system that does not say how much is free is not
/// checked.
pub fn check_room(
    out: &Path,
    count: usize,
    camera: &Camera,
    photos: bool,
) -> Result<(), DataError> {
    // The nearest folder that exists is where the new one will be made.
    let existing = out
        .ancestors()
        .find(|p| p.is_dir())
        .unwrap_or(Path::new("."));
    match fs4::available_space(existing) {
        Ok(free) => fits(count, camera, photos, free).map_err(|e| DataError::new(out, e)),
        Err(_) => Ok(()),
    }
}

/// Whether `count` images fit in `free` bytes, by [`estimated_bytes`].
fn fits(count: usize, camera: &Camera, photos: bool, free: u64) -> Result<(), String> {
    let need = estimated_bytes(count, camera.width, camera.height, photos);
    if need <= free {
        return Ok(());
    }
    let gb = |b: u64| b as f64 / 1e9;
    Err(format!(
        "{count} images need about {:.1} GB, but {:.1} GB is free there; ask for fewer images or choose another --out",
        gb(need),
        gb(free)
    ))
}

/// What [`write_synthetic_dataset`] refuses before it writes anything: a count out of range,
/// settings the sampler cannot draw from ([`SynthConfig::check`]), or more images than the
/// disk under `out` can hold. A caller about to remove an old set checks this first, so that a
/// bad job does not cost it the set there is.
pub fn check_job(out: &Path, job: &SynthJob) -> Result<(), DataError> {
    check_count(job.count).map_err(|e| DataError::new(out, e))?;
    job.cfg.check().map_err(|e| DataError::new(out, e))?;
    check_room(
        out,
        job.count,
        &job.cfg.camera,
        matches!(job.backgrounds, Backgrounds::Photos(_)),
    )
}

/// Writes the job's images as scene 0 of split `train` under `out`. `progress(done)` is
/// called after each chunk. A job larger than the free disk is refused before anything is
/// written.
pub fn write_synthetic_dataset(
    out: &Path,
    job: &SynthJob,
    mut progress: impl FnMut(usize),
) -> Result<(), DataError> {
    check_job(out, job)?;
    let SynthJob {
        cfg,
        count,
        seed,
        target,
        distractors,
        backgrounds,
    } = job;
    let (count, seed) = (*count, *seed);
    let mut info: ModelsInfo = BTreeMap::new();
    let mut models: Vec<(u32, &Mesh)> = vec![(target.obj_id, &target.mesh)];
    info.insert(target.obj_id, model_info(&target.mesh));
    for d in distractors.iter() {
        info.insert(d.obj_id, model_info(&d.mesh));
        models.push((d.obj_id, &d.mesh));
    }
    let mut writer = BopWriter::create(out, "train", 0, &cfg.camera, &models, &info)?;
    // A writer thread puts each chunk on disk while the next one renders.
    let (send, receive) = std::sync::mpsc::sync_channel::<Vec<_>>(1);
    std::thread::scope(|scope| {
        let io = scope.spawn(move || -> Result<BopWriter, DataError> {
            for chunk in receive {
                for encoded in chunk {
                    writer.write(&encoded)?;
                }
            }
            Ok(writer)
        });
        let mut done = 0;
        while done < count {
            let ids: Vec<u32> = (done..(done + CHUNK).min(count))
                .map(|i| i as u32)
                .collect();
            let encoded: Result<Vec<_>, DataError> = ids
                .par_iter()
                .map(|&im_id| {
                    let mut rng = image_rng(seed, im_id);
                    let img = synthesize(&mut rng, cfg, target, distractors, backgrounds);
                    let records: Vec<InstanceRecord> = img
                        .instances
                        .iter()
                        .map(|i| InstanceRecord {
                            obj_id: i.obj_id,
                            pose: i.pose,
                            mask: &i.mask,
                            mask_visib: &i.mask_visib,
                            info: i.info.clone(),
                        })
                        .collect();
                    encode_image(im_id, &img.rgb, &img.depth, &cfg.camera, &records)
                })
                .collect();
            // A failed send means the writer stopped on an error, which join reports.
            if send.send(encoded?).is_err() {
                break;
            }
            done += ids.len();
            progress(done);
        }
        drop(send);
        io.join()
            .expect("the writer thread does not panic")?
            .finish()
    })
}

/// One image's GT info entries, how many of its instances are invisible, and how many reach
/// the camera.
type RenderedImage = (u32, Vec<GtInfo>, usize, usize);

/// What `render_gt` did.
#[derive(Debug, Default)]
pub struct RenderGtSummary {
    pub images: usize,
    pub instances: usize,
    /// Instances whose pose puts the object (partly) behind the camera or out of view.
    pub empty: usize,
    /// Instances with a vertex nearer the camera than [`crate::raster::NEAR_MM`]: the
    /// renderer drops the triangles there, so their masks miss that part of the object.
    pub near: usize,
    pub wrote_gt_info: bool,
}

/// Renders `mask/` and `mask_visib/` for every GT instance of `dataset` into `out` (a scene
/// folder per scene, laid out as in the dataset), and `scene_gt_info.json` where the dataset
/// has none. `out` may be the dataset itself.
pub fn render_gt(
    dataset: &BopDataset,
    out: &Path,
    mut progress: impl FnMut(usize),
) -> Result<RenderGtSummary, DataError> {
    let mut meshes: HashMap<u32, Mesh> = HashMap::new();
    for (_, _, _, g) in dataset.instances() {
        if let std::collections::hash_map::Entry::Vacant(e) = meshes.entry(g.obj_id) {
            let path = dataset.model_path(g.obj_id, false)?;
            let mesh = Mesh::read_ply(&path)?;
            // All-empty masks would pass for annotations of an object that is never seen.
            if mesh.faces.is_empty() {
                return Err(DataError::new(
                    &path,
                    format!("object {}: the mesh has no triangles", g.obj_id),
                ));
            }
            e.insert(mesh);
        }
    }
    for scene in &dataset.scenes {
        if let Some(im) = scene
            .images
            .values()
            .find(|im| im.instances.len() > MAX_INSTANCES_PER_IMAGE)
        {
            return Err(DataError::new(
                scene.dir.join("scene_gt.json"),
                format!(
                    "image {} has {} instances; render-gt renders at most {MAX_INSTANCES_PER_IMAGE} per image",
                    im.im_id,
                    im.instances.len()
                ),
            ));
        }
    }
    let mut summary = RenderGtSummary::default();
    for scene in &dataset.scenes {
        let scene_out = out.join(scene.dir.file_name().unwrap_or_default());
        // Written once the whole dataset has passed the checks above, before any mask.
        std::fs::create_dir_all(&scene_out)
            .and_then(|()| {
                std::fs::write(
                    scene_out.join(RENDER_GT_MARKER),
                    "masks written by dpvl render-gt; a rerun may replace them\n",
                )
            })
            .map_err(|e| DataError::new(&scene_out, format!("cannot write into: {e}")))?;
        let images: Vec<_> = scene.images.values().collect();
        let mut infos: BTreeMap<String, Vec<GtInfo>> = BTreeMap::new();
        for chunk in images.chunks(CHUNK) {
            let rendered: Vec<Result<RenderedImage, DataError>> = chunk
                .par_iter()
                .map(|im| {
                    let cam = dataset.camera(im)?;
                    let inst: Vec<RenderInstance> = im
                        .instances
                        .iter()
                        .map(|g| RenderInstance::new(&meshes[&g.obj_id], g.pose))
                        .collect();
                    let frame = render(&cam, &inst, &Light::default());
                    let mut info = vec![];
                    let (mut empty, mut near) = (0, 0);
                    for (k, g) in im.instances.iter().enumerate() {
                        let reaches = meshes[&g.obj_id].vertices.iter().any(|v| {
                            let v = nalgebra::Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64);
                            g.pose.transform(&v).z < crate::raster::NEAR_MM
                        });
                        near += reaches as usize;
                        let sil = silhouette(&cam, &meshes[&g.obj_id], &g.pose);
                        let visib = frame.visible_mask(k);
                        let gi = gt_info(&sil, &visib, cam.width);
                        if gi.px_count_visib == 0 {
                            empty += 1;
                        }
                        info.push(gi);
                        // Written at once: an image's masks held together took 2 bytes a
                        // pixel for each of up to 1,000 instances, on every thread.
                        let masks = (sil.mask.as_slice(), visib.as_slice());
                        write_instance_masks(
                            &scene_out, im.im_id, k, masks, cam.width, cam.height,
                        )?;
                    }
                    Ok((im.im_id, info, empty, near))
                })
                .collect();
            for r in rendered {
                let (im_id, info, empty, near) = r?;
                summary.images += 1;
                summary.instances += info.len();
                summary.empty += empty;
                summary.near += near;
                infos.insert(im_id.to_string(), info);
            }
            progress(summary.images);
        }
        let info_path = scene_out.join("scene_gt_info.json");
        if !scene.dir.join("scene_gt_info.json").is_file() && !info_path.is_file() {
            write_json(&info_path, &infos)?;
            summary.wrote_gt_info = true;
        }
    }
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dataset_the_disk_cannot_hold_is_refused() {
        let cam = Camera::LINEMOD;
        // 4,000 photo composites at 640x480: about 1.95 GB (the study's set is 1.99 GB).
        let need = estimated_bytes(4000, cam.width, cam.height, true);
        assert!((1.8e9..2.1e9).contains(&(need as f64)), "{need}");
        assert!(estimated_bytes(4000, cam.width, cam.height, false) < need / 2);
        assert!(fits(4000, &cam, true, need).is_ok());
        let e = fits(4000, &cam, true, need - 1).unwrap_err();
        assert!(e.contains("4000 images need about 2.0 GB"), "{e}");
        // More than BOP's names can number, whatever the disk.
        let e = check_count(MAX_IMAGES + 1).unwrap_err();
        assert!(e.contains("1 to 1000000"), "{e}");
        assert!(check_count(0).is_err());
        assert!(check_count(MAX_IMAGES).is_ok());
    }

    /// Settings whose random draws would panic are an error before anything is written; the
    /// defaults, and the edges of each range, are not.
    #[test]
    fn settings_the_sampler_cannot_draw_from_are_refused() {
        use crate::poses::PoseSampling;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let target = SceneObject::new(1, crate::compose::random_primitive(&mut rng)).unwrap();
        let out = std::env::temp_dir().join(format!("dpvl-bad-synth-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let job = |cfg| SynthJob {
            cfg,
            count: 1,
            seed: 0,
            target: &target,
            distractors: &[],
            backgrounds: &Backgrounds::Procedural,
        };
        let poses = |p: PoseSampling| SynthConfig {
            poses: p,
            ..Default::default()
        };
        let d = PoseSampling::default;
        let bad = [
            (
                poses(PoseSampling {
                    upright_deg: Some(f64::NAN),
                    ..d()
                }),
                "upright",
            ),
            (
                poses(PoseSampling {
                    upright_deg: Some(-1.0),
                    ..d()
                }),
                "upright",
            ),
            (
                poses(PoseSampling {
                    distance_mm: (900.0, 400.0),
                    ..d()
                }),
                "distances",
            ),
            (
                poses(PoseSampling {
                    distance_mm: (0.0, 400.0),
                    ..d()
                }),
                "distances",
            ),
            (
                poses(PoseSampling {
                    distance_mm: (400.0, f64::INFINITY),
                    ..d()
                }),
                "distances",
            ),
            (
                poses(PoseSampling {
                    in_plane_deg: -5.0,
                    ..d()
                }),
                "in-plane",
            ),
            (
                poses(PoseSampling {
                    truncation: f64::NAN,
                    ..d()
                }),
                "truncation",
            ),
            (
                SynthConfig {
                    occlude_probability: 1.5,
                    ..Default::default()
                },
                "occlusion",
            ),
        ];
        for (cfg, what) in bad {
            let e = write_synthetic_dataset(&out, &job(cfg), |_| {}).unwrap_err();
            assert!(e.to_string().contains(what), "{what}: {e}");
            assert!(!out.exists(), "{what}: written before the check");
        }
        let edges = [
            poses(PoseSampling {
                upright_deg: Some(0.0),
                ..d()
            }),
            poses(PoseSampling {
                upright_deg: Some(180.0),
                distance_mm: (700.0, 700.0),
                ..d()
            }),
            poses(PoseSampling {
                in_plane_deg: 0.0,
                truncation: 1.0,
                ..d()
            }),
            SynthConfig {
                occlude_probability: 1.0,
                ..Default::default()
            },
        ];
        for cfg in edges {
            assert_eq!(cfg.check(), Ok(()));
        }
        write_synthetic_dataset(&out, &job(SynthConfig::default()), |_| {}).unwrap();
        std::fs::remove_dir_all(&out).unwrap();
    }
}
