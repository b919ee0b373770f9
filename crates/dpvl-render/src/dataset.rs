//! Whole datasets: `dpvl synth` (a synthetic BOP training set, streamed to disk in parallel
//! chunks with constant memory) and `dpvl render-gt` (masks and GT info for a real BOP set).

use crate::background::Backgrounds;
use crate::compose::{gt_info, synthesize, SceneObject, SynthConfig};
use crate::raster::{render, silhouette, Light, RenderInstance};
use dpvl_data::bop::{write_json, ModelInfo, ModelsInfo};
use dpvl_data::bop_writer::{encode_image, write_masks, BopWriter, InstanceRecord};
use dpvl_data::{BopDataset, DataError, GtInfo, Mesh};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// Images rendered in parallel before they are written; memory is bounded by this, not by
/// the dataset's size.
const CHUNK: usize = 32;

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

/// Writes the job's images as scene 0 of split `train` under `out`. `progress(done)` is
/// called after each chunk.
pub fn write_synthetic_dataset(
    out: &Path,
    job: &SynthJob,
    mut progress: impl FnMut(usize),
) -> Result<(), DataError> {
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

/// One image's GT info entries, and how many of its instances are invisible.
type RenderedImage = (u32, Vec<GtInfo>, usize);

/// What `render_gt` did.
#[derive(Debug, Default)]
pub struct RenderGtSummary {
    pub images: usize,
    pub instances: usize,
    /// Instances whose pose puts the object (partly) behind the camera or out of view.
    pub empty: usize,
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
    let mut summary = RenderGtSummary::default();
    for scene in &dataset.scenes {
        let scene_out = out.join(scene.dir.file_name().unwrap_or_default());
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
                    let mut masks = vec![];
                    let mut info = vec![];
                    let mut empty = 0;
                    for (k, g) in im.instances.iter().enumerate() {
                        let sil = silhouette(&cam, &meshes[&g.obj_id], &g.pose);
                        let visib = frame.visible_mask(k);
                        let gi = gt_info(&sil, &visib, cam.width);
                        if gi.px_count_visib == 0 {
                            empty += 1;
                        }
                        info.push(gi);
                        masks.push((sil.mask, visib));
                    }
                    write_masks(&scene_out, im.im_id, &masks, cam.width, cam.height)?;
                    Ok((im.im_id, info, empty))
                })
                .collect();
            for r in rendered {
                let (im_id, info, empty) = r?;
                summary.images += 1;
                summary.instances += info.len();
                summary.empty += empty;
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
