//! Training samples from BOP datasets (real or synthetic, one loader for both): every
//! annotated instance of the object with a visible mask, its RGB image, and its 2D keypoints
//! (the 3D keypoints projected with the GT pose). Batches are augmented (REFERENCE.md) and
//! turned into tensors on worker threads; each batch depends only on the seed and its step,
//! so a resumed run sees exactly the batches it would have seen.

use anyhow::{bail, Result};
use dpvl_data::augment::{
    augment, augment_zoom, random_batch_size, vector_targets, AugmentConfig, LabelledImage,
    Photometric,
};
use dpvl_data::bop::{read_image, read_image_size, read_rgb};
use dpvl_data::BopDataset;
use dpvl_geometry::CropRule;
use dpvl_geometry::{Camera, Keypoints3d, Pose};
use nalgebra::Point2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::path::PathBuf;
use tch::{Device, Tensor};

/// One annotated instance.
#[derive(Clone, Debug)]
pub struct SampleRef {
    pub rgb: PathBuf,
    pub mask_visib: PathBuf,
    /// The whole silhouette's mask (BOP's `mask/`), read only for an amodal run.
    pub mask_full: PathBuf,
    pub camera: Camera,
    pub pose: Pose,
}

/// The instances of one object across datasets.
pub struct TrainingSet {
    pub samples: Vec<SampleRef>,
    pub keypoints_3d: Keypoints3d,
    /// Width and height shared by every image.
    pub image_size: (u32, u32),
    /// Whether [`TrainingSet::load`] reads the whole silhouettes too (for the amodal head).
    pub full_masks: bool,
}

/// The longest side `BatchSize::Fixed` may ask for.
pub const MAX_WINDOW_SIDE: u32 = 2048;

/// The most pixels one batch may hold (batch x height x width): 16 windows of 2048x2048, whose
/// images and vector targets take about 5 GB.
pub const MAX_BATCH_PIXELS: u64 = 1 << 26;

/// The windows a batch is cut from the images, and their output size.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum BatchSize {
    /// Windows at the image's own scale (x0.8-1.2): height and width, multiples of 8.
    Fixed(u32, u32),
    /// clean-pvnet's: H in [256, 480], W in [256, 640], multiples of 8, per batch.
    Random,
    /// Zoom-in: a square window on the visible box by this rule, resized to its input side.
    Zoom(CropRule),
}

impl BatchSize {
    /// The output height and width, for the fixed kinds.
    pub fn fixed(&self) -> Option<(u32, u32)> {
        match self {
            BatchSize::Fixed(h, w) => Some((*h, *w)),
            BatchSize::Zoom(r) => Some((r.input, r.input)),
            BatchSize::Random => None,
        }
    }
}

impl TrainingSet {
    /// Collects every instance of `obj_id` in `dirs`. Errors when there is none, when a mask
    /// is missing (real datasets need `dpvl render-gt` first), or when image sizes differ.
    pub fn open(dirs: &[PathBuf], obj_id: u32, keypoints_3d: Keypoints3d) -> Result<TrainingSet> {
        let mut samples = vec![];
        let mut image_size: Option<((u32, u32), PathBuf)> = None;
        let mut mismatched: Vec<String> = vec![];
        for dir in dirs {
            let ds = BopDataset::open(dir)?;
            for (scene, im, gt_idx, g) in ds.instances() {
                if g.obj_id != obj_id {
                    continue;
                }
                if let Some(info) = &im.info {
                    if info[gt_idx].px_count_visib == 0 {
                        continue;
                    }
                }
                let rgb = scene.rgb_path(im.im_id)?;
                let mask_visib = scene.mask_path("mask_visib", im.im_id, gt_idx);
                let mask_full = scene.mask_path("mask", im.im_id, gt_idx);
                // A pipe there would block the load: refused by name, not called missing.
                dpvl_data::error::check_regular_file(&mask_visib)?;
                if !mask_visib.is_file() {
                    bail!("{}: missing visible mask (render masks with `dpvl render-gt --dataset {}`)", mask_visib.display(), dir.display());
                }
                let size = read_image_size(&rgb)?;
                match &image_size {
                    None => image_size = Some((size, rgb.clone())),
                    Some((s, first)) if *s != size => bail!(
                        "{} is {}x{} but {} is {}x{}: training images must share one size (one camera)",
                        rgb.display(),
                        size.0,
                        size.1,
                        first.display(),
                        s.0,
                        s.1
                    ),
                    _ => {}
                }
                // Skipped when loaded (`load_or_next`); counted here so that a set of them
                // all (photos resized after their masks were made) is refused by name now,
                // not at the first batch with "8 unreadable samples in a row", and some are
                // said up front.
                match read_image_size(&mask_visib) {
                    Ok(s) if s == size => {}
                    Ok(s) => {
                        mismatched.push(format!(
                            "{} is {}x{} but its image {} is {}x{}",
                            mask_visib.display(),
                            s.0,
                            s.1,
                            rgb.display(),
                            size.0,
                            size.1
                        ));
                    }
                    Err(e) => mismatched.push(format!("{e:#}")),
                }
                let camera = ds.camera(im)?;
                // A keypoint behind the camera has no projection, so no vector target: it would
                // surface only as a NaN loss at some later step, with no file named. One a hair
                // in front of it projects some 1e13 px away, where the losses blow up.
                if keypoints_3d.iter().any(|k| {
                    let p = g.pose.transform(k);
                    p.z < MIN_KEYPOINT_DEPTH_MM || camera.project(&p).is_none()
                }) {
                    bail!(
                        "{}: the ground-truth pose of instance {gt_idx} of object {obj_id} puts a keypoint behind the camera or within {MIN_KEYPOINT_DEPTH_MM} mm of it (check scene_gt.json in {})",
                        rgb.display(),
                        scene.dir.display()
                    );
                }
                samples.push(SampleRef {
                    rgb,
                    mask_visib,
                    mask_full,
                    camera: Camera {
                        width: size.0,
                        height: size.1,
                        ..camera
                    },
                    pose: g.pose,
                });
            }
        }
        let Some((image_size, _)) = image_size else {
            bail!(
                "no visible instance of object {obj_id} in {}",
                dirs.iter()
                    .map(|d| d.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        };
        match mismatched.len() {
            0 => {}
            n if n == samples.len() => bail!(
                "no visible mask of object {obj_id} can be trained on: each is unreadable or of another size than its image (images resized after their masks were made?); the first: {}",
                mismatched[0]
            ),
            n => eprintln!(
                "warning: {n} of {} visible masks are unreadable or of another size than their image, and those samples are skipped (the first: {})",
                samples.len(),
                mismatched[0]
            ),
        }
        Ok(TrainingSet {
            samples,
            keypoints_3d,
            image_size,
            full_masks: false,
        })
    }

    /// The same set, loading each instance's whole silhouette too (the amodal head's target).
    /// Every instance must have one: a dataset without `mask/` is refused, naming a file.
    pub fn with_full_masks(mut self) -> Result<TrainingSet> {
        if let Some(s) = self.samples.iter().find(|s| !s.mask_full.is_file()) {
            bail!(
                "{}: missing whole-silhouette mask (the amodal head trains on BOP's mask/ folder, which `dpvl synth` and `dpvl render-gt` write)",
                s.mask_full.display()
            );
        }
        self.full_masks = true;
        Ok(self)
    }

    /// The image, visible mask and 2D keypoints of sample `i`, and its whole silhouette when
    /// the set loads them ([`TrainingSet::with_full_masks`]).
    pub fn load(&self, i: usize) -> Result<LabelledImage> {
        let s = &self.samples[i];
        let image = read_rgb(&s.rgb)?;
        let read_mask = |path: &PathBuf| -> Result<Vec<bool>> {
            let m = read_image(path)?.into_luma8();
            if m.dimensions() != image.dimensions() {
                bail!("{} and {} differ in size", path.display(), s.rgb.display());
            }
            Ok(m.into_raw().into_iter().map(|v| v > 0).collect())
        };
        let mask = read_mask(&s.mask_visib)?;
        // A set without scene_gt_info.json (or with one that disagrees) can hold instances no
        // pixel shows: trained on, they teach nothing but "no object", with a vector loss of 0.
        if !mask.iter().any(|&v| v) {
            bail!(
                "{}: the visible mask is empty (the instance is not seen)",
                s.mask_visib.display()
            );
        }
        let full_mask = match self.full_masks {
            true => Some(read_mask(&s.mask_full)?),
            false => None,
        };
        let keypoints = self
            .keypoints_3d
            .iter()
            .map(|k| {
                s.camera
                    .project(&s.pose.transform(k))
                    .unwrap_or(Point2::new(f64::NAN, f64::NAN))
            })
            .collect();
        Ok(LabelledImage {
            image,
            mask,
            keypoints,
            full_mask,
        })
    }
}

/// The nearest a training keypoint may be to the camera plane.
const MIN_KEYPOINT_DEPTH_MM: f64 = 1.0;

/// How many samples in a row [`TrainingSet::load_or_next`] tries before it gives up.
const MAX_UNREADABLE: usize = 8;

impl TrainingSet {
    /// Sample `i`, or, when its files cannot be read (a truncated image, a mask of another
    /// size, a file gone), the first readable one after it, with a warning naming the file.
    /// Which samples a step draws is fixed by the run's seed, so failing instead would end the
    /// run at that step, and again at every resume; a set that is unreadable through and
    /// through still fails, at the first [`MAX_UNREADABLE`] samples in a row.
    pub fn load_or_next(&self, i: usize) -> Result<LabelledImage> {
        let n = self.samples.len();
        let mut first = None;
        for k in 0..MAX_UNREADABLE.min(n) {
            let j = (i + k) % n;
            match self.load(j) {
                Ok(x) => {
                    if let Some(e) = &first {
                        eprintln!(
                            "warning: skipped an unreadable sample ({e:#}); used {} instead",
                            self.samples[j].rgb.display()
                        );
                    }
                    return Ok(x);
                }
                Err(e) => {
                    first.get_or_insert(e);
                }
            }
        }
        let e = first.unwrap_or_else(|| anyhow::anyhow!("the set has no samples"));
        Err(e.context(format!(
            "sample {i} and the {} after it cannot be read",
            MAX_UNREADABLE.min(n) - 1
        )))
    }
}

/// A batch as tensors: images `[B, 3, H, W]` in [0, 1], masks `[B, H, W]` (0/1), vector
/// targets `[B, 18, H, W]`, keypoints `[B, 9, 2]` (pixels), and for an amodal run the whole
/// silhouettes `[B, H, W]` (0/1).
pub struct Batch {
    pub images: Tensor,
    pub masks: Tensor,
    pub vectors: Tensor,
    pub keypoints: Tensor,
    pub full_masks: Option<Tensor>,
}

impl Batch {
    pub fn to_device(&self, d: Device) -> Batch {
        Batch {
            images: self.images.to_device(d),
            masks: self.masks.to_device(d),
            vectors: self.vectors.to_device(d),
            keypoints: self.keypoints.to_device(d),
            full_masks: self.full_masks.as_ref().map(|m| m.to_device(d)),
        }
    }
}

/// The random stream of one sample of one step.
fn sample_rng(seed: u64, step: usize, slot: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x005E_ED0F_DA7A);
    rng.set_stream(((step as u64) << 16) | slot as u64);
    rng
}

/// Batch `step` of a run: which samples, which size, which augmentation.
pub fn make_batch(
    set: &TrainingSet,
    seed: u64,
    step: usize,
    batch: usize,
    size: BatchSize,
    aug: Option<&AugmentConfig>,
) -> Result<Batch> {
    let mut rng = sample_rng(seed, step, 0xFFFF);
    let (h, w) = match size {
        BatchSize::Fixed(h, w) => (h, w),
        BatchSize::Zoom(r) => (r.input, r.input),
        BatchSize::Random => {
            let (w, h) = random_batch_size(&mut rng);
            (h, w)
        }
    };
    // Without augmentation, the same warp with every random part switched off: a crop of the
    // output size around the object.
    let cfg = aug.cloned().unwrap_or(AugmentConfig {
        rotation_deg: 0.0,
        scale: (1.0, 1.0),
        blur_probability: 0.0,
        photometric: Photometric::NONE,
        ..Default::default()
    });
    let picks: Vec<usize> = (0..batch)
        .map(|_| rng.gen_range(0..set.samples.len()))
        .collect();
    let items: Vec<LabelledImage> = picks
        .par_iter()
        .enumerate()
        .map(|(slot, &i)| -> Result<LabelledImage> {
            let input = set.load_or_next(i)?;
            let mut rng = sample_rng(seed, step, slot);
            Ok(match size {
                // The share of background crops is the share of negative windows here.
                BatchSize::Zoom(rule) => augment_zoom(
                    &mut rng,
                    &input,
                    &rule,
                    aug,
                    aug.map_or(0.0, |a| a.background_crops),
                ),
                _ => augment(&mut rng, &input, w, h, &cfg),
            })
        })
        .collect::<Result<_>>()?;
    let hw = (h * w) as usize;
    let mut images = Vec::with_capacity(batch * 3 * hw);
    let mut masks = Vec::with_capacity(batch * hw);
    let mut vectors = Vec::with_capacity(batch * 18 * hw);
    let mut keypoints = Vec::with_capacity(batch * 18);
    let mut full_masks = Vec::with_capacity(if set.full_masks { batch * hw } else { 0 });
    for it in &items {
        if let Some(m) = &it.full_mask {
            full_masks.extend(m.iter().map(|&m| m as u8 as f32));
        }
        let raw = it.image.as_raw();
        for c in 0..3 {
            images.extend((0..hw).map(|p| raw[3 * p + c] as f32 / 255.0));
        }
        masks.extend(it.mask.iter().map(|&m| m as u8 as f32));
        vectors.extend(vector_targets(&it.mask, &it.keypoints, w, h));
        keypoints.extend(it.keypoints.iter().flat_map(|k| [k.x as f32, k.y as f32]));
    }
    let (b, h, w) = (batch as i64, h as i64, w as i64);
    Ok(Batch {
        images: Tensor::from_slice(&images).view([b, 3, h, w]),
        masks: Tensor::from_slice(&masks).view([b, h, w]),
        vectors: Tensor::from_slice(&vectors).view([b, 18, h, w]),
        keypoints: Tensor::from_slice(&keypoints).view([b, 9, 2]),
        full_masks: set
            .full_masks
            .then(|| Tensor::from_slice(&full_masks).view([b, h, w])),
    })
}
