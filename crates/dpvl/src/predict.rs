//! The inference pipeline (paper Sec. 3.1 and 3.4): an image goes through the network, the
//! foreground pixels' vectors vote for the 9 keypoints (RANSAC), and EPnP with refinement
//! turns the keypoints into a pose. Optionally the voting covariances weight the refinement,
//! as PVNet's uncertainty-driven PnP does.

use crate::silhouette_depth::{
    best_fit, leave_one_out_poses, refine_depth, refine_pose, screen_starts, DepthSearch,
    KeypointFit, PoseObjective, SilhouetteModel,
};
use anyhow::{bail, Context, Result};
use dpvl_data::augment::LabelledImage;
use dpvl_geometry::crop::{box_iou, check_input, mask_box, BoxPx, Crop, CropRule};
use dpvl_geometry::pnp::solve_pnp;
use dpvl_geometry::voting::{vote_keypoints, VectorField, VoteConfig, VotedKeypoint};
use dpvl_geometry::{Camera, Pose};
use dpvl_net::checkpoint::{self, Meta};
use dpvl_net::precision::Precision;
use dpvl_net::samples::BatchSize;
use dpvl_net::train::Model;
use image::RgbImage;
use nalgebra::{Matrix2, Point2, Vector3};
use serde::Serialize;
use std::path::Path;
use std::time::Instant;
use tch::{Device, Kind, Tensor};

/// How the keypoints become a pose.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum PnpMode {
    /// EPnP, then Levenberg-Marquardt on the plain reprojection error.
    Plain,
    /// EPnP, then Levenberg-Marquardt with each keypoint's inverse voting covariance as its
    /// weight (PVNet's uncertainty-driven PnP).
    Uncertainty,
}

impl PnpMode {
    /// The mode that is not this one (`--both-pnp`, the demo's second table).
    pub fn other(self) -> PnpMode {
        match self {
            PnpMode::Plain => PnpMode::Uncertainty,
            PnpMode::Uncertainty => PnpMode::Plain,
        }
    }
}

/// As the command line spells it.
impl std::fmt::Display for PnpMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            PnpMode::Plain => "plain",
            PnpMode::Uncertainty => "uncertainty",
        })
    }
}

#[derive(Clone, Debug)]
pub struct PredictOptions {
    pub pnp: PnpMode,
    pub vote: VoteConfig,
    /// Fewer predicted foreground pixels than this: "not found".
    pub min_foreground: usize,
    /// Keep only the connected foreground regions of at least this share of the largest one:
    /// stray detections elsewhere in the image would otherwise join the vote. 0 keeps all.
    pub min_component_share: f64,
    /// For a checkpoint trained on zoom-in crops: locate, then zoom. Off: the whole image at
    /// once (for comparison).
    pub zoom: bool,
    /// Zoom-in: how many of the locator's regions (largest first) the zoomed network judges.
    pub locator_candidates: usize,
    /// Zoom-in: how many times the window may be redrawn on the zoomed mask's own box.
    pub zoom_refinements: usize,
    /// Zoom-in: the scales of the image the locator looks at (none: the checkpoint's own).
    pub locator_scales: Vec<f64>,
    /// Zoom-in: the window's side in pixels (none: the side the model file stores, else the
    /// training input). The window covers the same part of the image at any side, so a
    /// larger one shows the object at more detail than the network was trained on.
    pub zoom_input: Option<u32>,
    /// Zoom-in: how many more windows on the found object, at other scales and rotations,
    /// join the vote (test-time augmentation; 0: the one window).
    pub test_time_windows: usize,
    /// Zoom-in: the object's visible box in the image (x0, y0, x1, y1 in pixels), given in
    /// place of the locator's candidates: from a detector of one's own, or the ground truth's
    /// box (`eval --oracle-box`, which tells what the locator costs). The window is still
    /// redrawn on the zoomed mask's box (`zoom_refinements`).
    pub given_box: Option<BoxPx>,
    /// After PnP, move the object along PnP's ray to where its rendered silhouette fits the
    /// predicted mask best (`silhouette_depth`; only with [`Predictor::silhouette_model`]).
    pub silhouette_depth: Option<DepthSearch>,
    /// For a network with the amodal head: the silhouette fit judges by its whole mask when
    /// the visible mask has fewer than this share of the whole mask's pixels (the object is
    /// taken for partly hidden), else by the visible mask. 0: never; infinity: whenever the
    /// whole mask is at least as large as the visible one.
    pub whole_mask_below: f64,
}

/// The most pixels [`Predictor::network`] takes at once: 4096 x 4096.
pub const MAX_NETWORK_PIXELS: u64 = 4096 * 4096;

impl Default for PredictOptions {
    fn default() -> Self {
        PredictOptions {
            pnp: PnpMode::Plain,
            vote: VoteConfig::default(),
            min_foreground: 30,
            min_component_share: 0.0,
            zoom: true,
            locator_candidates: 3,
            zoom_refinements: 2,
            locator_scales: Vec::new(),
            zoom_input: None,
            test_time_windows: 0,
            given_box: None,
            silhouette_depth: Some(DepthSearch::default()),
            whole_mask_below: f64::INFINITY,
        }
    }
}

/// Milliseconds spent in each stage.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct Timings {
    pub network_ms: f64,
    pub voting_ms: f64,
    pub pnp_ms: f64,
}

/// A found object.
#[derive(Clone, Debug)]
pub struct Estimate {
    pub pose: Pose,
    pub keypoints: Vec<VotedKeypoint>,
    /// The mean inlier ratio of the 9 keypoints' votes, in [0, 1].
    pub score: f64,
}

/// What one image gave: a pose, or the reason there is none.
#[derive(Clone, Debug)]
pub struct Prediction {
    pub estimate: std::result::Result<Estimate, String>,
    /// The predicted object mask after filtering, `height * width` row-major.
    pub mask: Vec<bool>,
    pub foreground_pixels: usize,
    /// The foreground's predicted vectors, when there was enough foreground to vote.
    pub field: Option<VectorField>,
    pub timings: Timings,
    /// The object's box as the locator found it (zoom-in checkpoints only).
    pub located: Option<BoxPx>,
    /// The amodal head's mask in the image, `height * width`: the object's whole silhouette,
    /// hidden parts included (networks with the head only). The silhouette fit judges by it
    /// where [`PredictOptions::whole_mask_below`] says the object is partly hidden.
    pub whole_mask: Option<Vec<bool>>,
}

/// A trained network with the object it knows, ready to predict.
pub struct Predictor {
    model: Model,
    /// More networks of the same object and windows whose outputs are averaged with the
    /// first's ([`Predictor::add_partner`]): an ensemble.
    partners: Vec<Model>,
    pub meta: Meta,
    pub keypoints_3d: Vec<Vector3<f64>>,
    /// The zoom-in rule the network was trained with, if it was, at the file's inference
    /// input where it stores one.
    pub zoom: Option<CropRule>,
    /// The object's mesh, for the silhouette's depth and pose refinement.
    pub silhouette_model: Option<SilhouetteModel>,
}

/// Whether `s` is a scale the locator takes: above 0 and at most 2 (the CLI parses its
/// `--locator-scales` with the same rule).
pub fn is_locator_scale(s: f64) -> bool {
    s.is_finite() && s > 0.0 && s <= 2.0
}

impl Predictor {
    /// Loads a checkpoint to run in `precision` (whatever precision it was trained in: the
    /// weights are stored in fp32).
    pub fn load(path: &Path, device: Device, precision: Precision) -> Result<Predictor> {
        // `load` checked the keypoints, camera and sizes, naming the file.
        let (meta, tensors) = checkpoint::load(path)?;
        let amodal = tensors.keys().any(|k| k.starts_with("model.amodal."));
        let mut model = Model::with_amodal(device, 0, amodal);
        model.set_precision(precision, true);
        model.load_weights(&tensors, path)?;
        let keypoints_3d = meta
            .keypoints_3d
            .iter()
            .map(|k| Vector3::new(k[0], k[1], k[2]))
            .collect();
        // The training windows are in the checkpoint's config: zoom-in needs no flag. A config
        // we cannot read must not quietly fall back to whole-image inference, which a zoom-in
        // network was never trained for and which scores near 0%.
        let zoom = match meta.config.get("size").cloned().map(serde_json::from_value) {
            Some(Ok(BatchSize::Zoom(rule))) => Some(CropRule {
                input: meta.zoom_input.unwrap_or(rule.input),
                ..rule
            }),
            Some(Ok(_)) | None => None,
            Some(Err(e)) => bail!(
                "{}: its training window config (\"size\") is not readable: {e}",
                path.display()
            ),
        };
        // An edited or foreign file could ask for a window of gigapixels.
        if let Some(rule) = &zoom {
            rule.validate().map_err(|e| {
                anyhow::anyhow!("{}: its crop rule is not valid: {e}", path.display())
            })?;
        }
        Ok(Predictor {
            model,
            partners: vec![],
            meta,
            keypoints_3d,
            zoom,
            silhouette_model: None,
        })
    }

    /// Adds the network of `path` to an ensemble: from then on [`Predictor::network`] averages
    /// its segmentation probabilities and vectors with this one's (and any added before), at
    /// the cost of one more network run per input. Networks trained apart should err apart,
    /// so that their mean field points more truly than either; two of one lineage (warm starts
    /// of each other) only tied the better one (docs/EXPERIMENTS.md, "An ensemble of two
    /// drillers"). The file must be for the same object (id and keypoints), with the same
    /// zoom-in windows and heads.
    pub fn add_partner(&mut self, path: &Path, device: Device, precision: Precision) -> Result<()> {
        let other = Predictor::load(path, device, precision)?;
        let (a, b) = (&self.meta, &other.meta);
        let same_keypoints = a.keypoints_3d.len() == b.keypoints_3d.len()
            && a.keypoints_3d
                .iter()
                .zip(&b.keypoints_3d)
                .all(|(p, q)| (0..3).all(|i| (p[i] - q[i]).abs() <= 1e-6 * p[i].abs().max(1.0)));
        if a.obj_id != b.obj_id || !same_keypoints {
            bail!(
                "{}: an ensemble's networks must be of one object with the same keypoints (object {} here, {} in the first file)",
                path.display(),
                b.obj_id,
                a.obj_id
            );
        }
        if other.zoom != self.zoom {
            bail!(
                "{}: an ensemble's networks must see the same windows ({:?} here, {:?} in the first file)",
                path.display(),
                other.zoom,
                self.zoom
            );
        }
        if other.model.net.has_amodal() != self.model.net.has_amodal() {
            bail!(
                "{}: an ensemble's networks must all have the amodal head or none",
                path.display()
            );
        }
        self.partners.push(other.model);
        Ok(())
    }

    /// How many networks [`Predictor::network`] runs per input: 1, or an ensemble's size.
    pub fn networks(&self) -> usize {
        1 + self.partners.len()
    }

    /// Runs the network channels-last (the default) or NCHW, for benchmarks.
    pub fn set_channels_last(&mut self, channels_last: bool) {
        let p = self.model.net.precision;
        self.model.set_precision(p, channels_last);
        for m in &mut self.partners {
            m.set_precision(p, channels_last);
        }
    }

    /// The camera the network was trained with.
    pub fn training_camera(&self) -> Result<Camera> {
        let (w, h) = self.meta.image_size;
        Camera::from_k(&self.meta.camera_k, w, h).map_err(anyhow::Error::msg)
    }

    /// The 8 corners of the model's box (mm, model frame); the keypoints' box for checkpoints
    /// that do not store it.
    pub fn box_corners(&self) -> [Vector3<f64>; 8] {
        let [lo, hi] = self.meta.model_box.unwrap_or_else(|| {
            let mut b = [[f64::MAX; 3], [f64::MIN; 3]];
            for k in &self.meta.keypoints_3d {
                for a in 0..3 {
                    b[0][a] = b[0][a].min(k[a]);
                    b[1][a] = b[1][a].max(k[a]);
                }
            }
            b
        });
        box_corners(lo, hi)
    }

    /// The network's output on `image`: the argmax masks and the `18 x H x W` vector field.
    /// Sides that are not multiples of 8 are padded (the network's stride) and cropped back.
    pub fn network(&self, image: &RgbImage) -> Result<NetworkOutputs> {
        let (w, h) = image.dimensions();
        let (pw, ph) = (w.div_ceil(8) * 8, h.div_ceil(8) * 8);
        // The decoder holds about 400 bytes a pixel at full resolution, and an allocation
        // that fails aborts the process rather than returning an error.
        if pw as u64 * ph as u64 > MAX_NETWORK_PIXELS {
            bail!(
                "the network's input would be {pw}x{ph} pixels, over its limit of {:.1} Mpx (about 7 GB of memory): downscale the image and its camera, or use smaller --locator-scales (or leave out --no-zoom)",
                MAX_NETWORK_PIXELS as f64 / 1e6
            );
        }
        let raw = image.as_raw();
        let mut planar = vec![0f32; 3 * (pw * ph) as usize];
        for c in 0..3 {
            for y in 0..h {
                for x in 0..w {
                    planar[(c as u32 * pw * ph + y * pw + x) as usize] =
                        raw[(3 * (y * w + x) + c as u32) as usize] as f32 / 255.0;
                }
            }
        }
        let device = self.model.vs.device();
        let x = Tensor::from_slice(&planar)
            .view([1, 3, ph as i64, pw as i64])
            .to_device(device);
        let mut out = tch::no_grad(|| self.model.net.forward_t(&x, false))?;
        if !self.partners.is_empty() {
            // The mean of the class probabilities (its log, which argmax reads as it would the
            // logits) and of the vectors.
            let n = self.networks() as f64;
            let probs = |t: &Tensor| t.to_kind(Kind::Float).softmax(1, Kind::Float);
            let mut seg = probs(&out.segmentation);
            let mut vectors = out.vectors.to_kind(Kind::Float);
            let mut amodal = out.amodal.as_ref().map(probs);
            for m in &self.partners {
                let o = tch::no_grad(|| m.net.forward_t(&x, false))?;
                seg += probs(&o.segmentation);
                vectors += o.vectors.to_kind(Kind::Float);
                if let (Some(sum), Some(t)) = (amodal.as_mut(), o.amodal.as_ref()) {
                    *sum += probs(t);
                }
            }
            out.segmentation = (seg / n).log();
            out.vectors = vectors / n;
            out.amodal = amodal.map(|a| (a / n).log());
        }
        let crop = |t: &Tensor| t.narrow(2, 0, h as i64).narrow(3, 0, w as i64);
        let vectors = crop(&out.vectors).contiguous().flatten(0, -1);
        let argmax = |logits: &Tensor| -> Result<Vec<bool>> {
            let m: Vec<i64> = Vec::try_from(
                crop(logits)
                    .argmax(1, false)
                    .flatten(0, -1)
                    .to_device(Device::Cpu),
            )?;
            Ok(m.iter().map(|&m| m == 1).collect())
        };
        let mask = argmax(&out.segmentation)?;
        let field: Vec<f32> = Vec::try_from(vectors.to_kind(Kind::Float).to_device(Device::Cpu))?;
        let whole = out.amodal.as_ref().map(argmax).transpose()?;
        Ok(NetworkOutputs { mask, field, whole })
    }

    /// The whole pipeline on one image taken with `camera`.
    pub fn predict(
        &self,
        image: &RgbImage,
        camera: &Camera,
        opts: &PredictOptions,
    ) -> Result<Prediction> {
        self.predict_with(image, camera, opts, |input, _| self.network(input))
    }

    /// The pipeline with `outputs` in the network's place: it is given each network input and
    /// where that input lies in the image, and returns the mask and the vector field, as
    /// [`Predictor::network`] does. The tests' oracle uses it to feed the truth.
    pub fn predict_with<F>(
        &self,
        image: &RgbImage,
        camera: &Camera,
        opts: &PredictOptions,
        outputs: F,
    ) -> Result<Prediction>
    where
        F: Fn(&RgbImage, View) -> Result<NetworkOutputs>,
    {
        opts.vote
            .check()
            .map_err(|e| anyhow::anyhow!("voting settings: {e}"))?;
        // The silhouette refines the pose that wins, once, not every candidate's: it changes
        // no candidate's score, so not which one wins.
        let mut p = self.vote_and_solve_image(image, camera, opts, outputs)?;
        self.refine_depth_on_silhouette(&mut p, camera, opts);
        Ok(p)
    }

    /// [`Predictor::predict_with`] up to PnP's pose.
    fn vote_and_solve_image<F>(
        &self,
        image: &RgbImage,
        camera: &Camera,
        opts: &PredictOptions,
        outputs: F,
    ) -> Result<Prediction>
    where
        F: Fn(&RgbImage, View) -> Result<NetworkOutputs>,
    {
        let (w, h) = image.dimensions();
        if (w, h) != (camera.width, camera.height) {
            bail!(
                "the image is {w}x{h} but the camera is for {}x{} images; pass the camera of this image with --camera",
                camera.width,
                camera.height
            );
        }
        // The rest of the rule was checked when the file was loaded.
        if let Some(side) = opts.zoom_input {
            if self.zoom.is_none() {
                bail!("zoom input {side} for a model not trained on zoom-in windows");
            }
            check_input(side).map_err(|e| anyhow::anyhow!("zoom input {e}"))?;
        }
        if opts.given_box.is_some() && !(self.zoom.is_some() && opts.zoom) {
            bail!("a given box is for a zoom-in model run with its zoom (this run sees the whole image)");
        }
        let mut timings = Timings::default();
        let t0 = Instant::now();
        if let (Some(rule), true) = (&self.zoom, opts.zoom) {
            let rule = &CropRule {
                input: opts.zoom_input.unwrap_or(rule.input),
                ..*rule
            };
            if let Some(bad) = opts.locator_scales.iter().find(|s| !is_locator_scale(**s)) {
                bail!("locator scale {bad}: expected a number above 0 and at most 2");
            }
            let scales = match opts.locator_scales.is_empty() {
                true => vec![rule.locator_scale],
                false => opts.locator_scales.clone(),
            };
            let candidates = match opts.given_box {
                Some(b) => vec![checked_box(b, (w, h))?],
                None => {
                    let mut found = Vec::new();
                    for s in scales {
                        found.extend(locate_with(
                            image,
                            s,
                            &outputs,
                            opts.locator_candidates.max(1),
                        )?);
                    }
                    found
                }
            };
            // Each of the locator's candidates is zoomed in on and voted in, and the one whose
            // vectors agree best (the mean inlier ratio of the votes) wins: clutter that
            // fooled the half-scale view rarely gives a consistent field at full detail.
            // Measured on 100 held-out images (shipped ape): locator recall 0.81 with the
            // largest region alone, 0.88 judged by the zoomed mask's size, 0.89 by the votes,
            // 0.92 with the refinements below (docs/EXPERIMENTS.md).
            // Every window is warped from this (the mask is warp's, unused here).
            let input = LabelledImage {
                image: image.clone(),
                mask: vec![false; (w * h) as usize],
                keypoints: vec![],
                full_mask: None,
            };
            let mut best: Option<((f64, usize), Prediction, Zoomed)> = None;
            for visible in candidates {
                let z = zoom_in(&input, rule, &outputs, visible, opts)?;
                let n = z.window.crop.size;
                let pixels = z.object_pixels;
                let mut p = self.vote_and_solve(
                    z.window.mask.clone(),
                    &z.window.field,
                    (n, n),
                    Some(&z.window.crop),
                    (w, h),
                    camera,
                    opts,
                    timings,
                )?;
                p.located = Some(z.located);
                p.whole_mask = z
                    .window
                    .whole
                    .as_ref()
                    .map(|m| whole_to_image(m, &z.window.crop, (w, h), opts));
                // Without a pose from any candidate, the one with the most object is kept,
                // for its reason and its mask.
                let key = (p.estimate.as_ref().map_or(-1.0, |e| e.score), pixels);
                if best.as_ref().is_none_or(|b| key > b.0) {
                    best = Some((key, p, z));
                }
            }
            let Some((_, mut p, z)) = best else {
                timings.network_ms = ms(t0);
                return Ok(Prediction {
                    estimate: Err("object not found: the locator sees no object".into()),
                    mask: vec![false; (w * h) as usize],
                    foreground_pixels: 0,
                    field: None,
                    timings,
                    located: None,
                    whole_mask: None,
                });
            };
            if opts.test_time_windows > 0 && p.estimate.is_ok() {
                let mut windows = vec![z.window];
                for &(scale, deg) in TEST_TIME_WINDOWS.iter().take(opts.test_time_windows) {
                    let crop =
                        Crop::around(&z.located, scale, (0.0, 0.0), deg.to_radians(), rule.input)
                            .context("the located box makes no window")?;
                    windows.push(Window::run(&input, crop, &outputs)?);
                }
                let network_ms = ms(t0);
                let mut q = self.vote_in_windows(windows, (w, h), camera, opts, p.timings)?;
                if q.estimate.is_ok() {
                    q.located = p.located;
                    q.timings.network_ms = network_ms;
                    return Ok(q);
                }
            }
            p.timings.network_ms = ms(t0);
            return Ok(p);
        }
        let out = checked(outputs(image, View::Whole)?, (w, h))?;
        timings.network_ms = ms(t0);
        let mut p = self.vote_and_solve(
            out.mask,
            &out.field,
            (w, h),
            None,
            (w, h),
            camera,
            opts,
            timings,
        )?;
        p.whole_mask = out
            .whole
            .map(|m| keep_large_components(&m, w as usize, h as usize, opts.min_component_share));
        Ok(p)
    }

    /// The object's visible box, found by the network on the image scaled by the rule's
    /// locator scale: the largest connected region of its mask, in full-image pixels.
    pub fn locate(&self, image: &RgbImage, rule: &CropRule) -> Result<Option<BoxPx>> {
        let boxes = locate_with(
            image,
            rule.locator_scale,
            &|input: &RgbImage, _: View| self.network(input),
            1,
        )?;
        Ok(boxes.into_iter().next())
    }

    /// Voting and PnP on a network output of `size` (the image's, or a crop's whose keypoints,
    /// covariances, mask and field go back to the image through `crop`).
    #[allow(clippy::too_many_arguments)]
    fn vote_and_solve(
        &self,
        mask: Vec<bool>,
        field: &[f32],
        size: (u32, u32),
        crop: Option<&Crop>,
        image_size: (u32, u32),
        camera: &Camera,
        opts: &PredictOptions,
        timings: Timings,
    ) -> Result<Prediction> {
        let (w, h) = size;
        let t1 = Instant::now();
        let mask = keep_large_components(&mask, w as usize, h as usize, opts.min_component_share);
        let foreground_pixels = mask.iter().filter(|&&m| m).count();
        let image_mask = match crop {
            Some(c) => mask_to_image(&mask, c, image_size),
            None => mask.clone(),
        };
        let field = VectorField::from_dense(&mask, field, w as usize, h as usize, 9)
            .map_err(anyhow::Error::msg)?;
        let voted = Voted {
            field,
            back: crop,
            mask: image_mask,
            foreground_pixels,
        };
        Ok(self.vote_and_pose(voted, camera, opts, timings, t1))
    }

    /// RANSAC voting on `v.field`, then PnP; the keypoints, their covariances and the field
    /// go back to the image through `v.back`, when they are in a window's plane.
    fn vote_and_pose(
        &self,
        v: Voted,
        camera: &Camera,
        opts: &PredictOptions,
        timings: Timings,
        t1: Instant,
    ) -> Prediction {
        let foreground_pixels = v.foreground_pixels;
        let mut prediction = Prediction {
            estimate: Err(String::new()),
            mask: v.mask,
            foreground_pixels,
            field: None,
            timings,
            located: None,
            whole_mask: None,
        };
        if foreground_pixels < opts.min_foreground.max(2) {
            prediction.estimate = Err(format!(
                "object not found: {foreground_pixels} foreground pixels (at least {} needed)",
                opts.min_foreground
            ));
            prediction.timings.voting_ms = ms(t1);
            return prediction;
        }
        let voted = vote_keypoints(&v.field, &opts.vote);
        prediction.timings.voting_ms = ms(t1);
        prediction.field = Some(match v.back {
            Some(c) => field_to_image(&v.field, c),
            None => v.field,
        });
        let Some(mut keypoints) = voted.into_iter().collect::<Option<Vec<VotedKeypoint>>>() else {
            prediction.estimate =
                Err("object not found: the vectors do not agree on every keypoint".into());
            return prediction;
        };
        if let Some(c) = v.back {
            for k in &mut keypoints {
                k.location = c.to_image(&k.location);
                k.covariance = c.covariance_to_image(&k.covariance);
            }
        }
        self.solve(&mut prediction, keypoints, camera, opts);
        prediction
    }

    /// Voting and PnP on several windows of the image at once: each window's foreground goes
    /// to the image plane (its vectors through the window's linear part), and all of them
    /// vote together there.
    fn vote_in_windows(
        &self,
        windows: Vec<Window>,
        image_size: (u32, u32),
        camera: &Camera,
        opts: &PredictOptions,
        timings: Timings,
    ) -> Result<Prediction> {
        let t1 = Instant::now();
        let (w, h) = image_size;
        let mut image_mask = vec![false; (w * h) as usize];
        let mut whole_mask = windows
            .iter()
            .all(|win| win.whole.is_some())
            .then(|| vec![false; (w * h) as usize]);
        let mut per_keypoint: Vec<Vec<[f32; 2]>> = vec![Vec::new(); 9];
        let mut pixels = Vec::new();
        for win in &windows {
            let n = win.crop.size as usize;
            let mask = keep_large_components(&win.mask, n, n, opts.min_component_share);
            for (m, o) in mask_to_image(&mask, &win.crop, image_size)
                .iter()
                .zip(&mut image_mask)
            {
                *o |= m;
            }
            if let (Some(all), Some(m)) = (whole_mask.as_mut(), &win.whole) {
                for (o, m) in all
                    .iter_mut()
                    .zip(whole_to_image(m, &win.crop, image_size, opts))
                {
                    *o |= m;
                }
            }
            let f =
                VectorField::from_dense(&mask, &win.field, n, n, 9).map_err(anyhow::Error::msg)?;
            let f = field_to_image(&f, &win.crop);
            let count = f.pixels.len();
            pixels.extend_from_slice(&f.pixels);
            for (k, list) in per_keypoint.iter_mut().enumerate() {
                // The window's map scales every vector alike; voting wants unit vectors.
                list.extend(f.vectors[k * count..(k + 1) * count].iter().map(|v| {
                    let l = (v[0] * v[0] + v[1] * v[1]).sqrt().max(1e-12);
                    [v[0] / l, v[1] / l]
                }));
            }
        }
        let voted = Voted {
            foreground_pixels: pixels.len(),
            field: VectorField {
                pixels,
                vectors: per_keypoint.concat(),
                keypoints: 9,
            },
            back: None,
            mask: image_mask,
        };
        let mut p = self.vote_and_pose(voted, camera, opts, timings, t1);
        p.whole_mask = whole_mask;
        Ok(p)
    }

    /// `p` with its pose solved again as `opts` asks (its PnP mode, its depth refinement), from
    /// the same voted keypoints (a prediction without a pose stays as it is).
    pub fn with_pnp(&self, p: &Prediction, camera: &Camera, opts: &PredictOptions) -> Prediction {
        let mut q = p.clone();
        if let Ok(e) = &p.estimate {
            self.solve(&mut q, e.keypoints.clone(), camera, opts);
            self.refine_depth_on_silhouette(&mut q, camera, opts);
        }
        q
    }

    /// The found pose moved along its ray to where the object's silhouette fits the predicted
    /// mask best, then turned where it fits better still, when `opts` asks for it and the mesh
    /// is known. The turns are searched from the best starts of several (both PnP modes' poses
    /// and those with one keypoint left out, [`screen_starts`]) and the best fit is kept; the
    /// time counts as PnP's.
    fn refine_depth_on_silhouette(
        &self,
        prediction: &mut Prediction,
        camera: &Camera,
        opts: &PredictOptions,
    ) {
        let t = Instant::now();
        if let (Ok(e), Some(search), Some(model)) = (
            &mut prediction.estimate,
            &opts.silhouette_depth,
            &self.silhouette_model,
        ) {
            // The whole silhouette, where the network gives it and takes the object for partly
            // hidden, is judged on both sides of its outline: no part of it is hidden, so the
            // band that spares the visible mask's hidden side has nothing to spare. (An empty
            // whole mask is never used: 0 pixels times infinity is no number.)
            let whole_search;
            let count = |m: &[bool]| m.iter().filter(|&&b| b).count() as f64;
            // A whole mask smaller than the visible one is a head that failed, not an object.
            let hidden = |whole: &[bool]| {
                let (seen, all) = (count(&prediction.mask), count(whole));
                all >= seen && seen < opts.whole_mask_below * all
            };
            let (mask, search) = match &prediction.whole_mask {
                Some(m) if hidden(m) => {
                    whole_search = DepthSearch {
                        outside_band: f64::INFINITY,
                        ..*search
                    };
                    (m, &whole_search)
                }
                _ => (&prediction.mask, search),
            };
            let at_depth = |p: &Pose| refine_depth(camera, model, p, mask, search).unwrap_or(*p);
            match &search.pose {
                None => e.pose = at_depth(&e.pose),
                Some(ps) => {
                    let image: Vec<Point2<f64>> = e.keypoints.iter().map(|k| k.location).collect();
                    let fit = KeypointFit {
                        model: &self.keypoints_3d,
                        image: &image,
                        centre: self.keypoints_3d[8],
                    };
                    let mut candidates = vec![e.pose];
                    if ps.from_both_pnp_modes {
                        candidates.extend(self.pnp(&e.keypoints, camera, opts.pnp.other()).ok());
                    }
                    if ps.leave_one_out {
                        candidates.extend(leave_one_out_poses(&self.keypoints_3d, &image, camera));
                    }
                    // The asked mode's pose at its distance: the depth the screen moves every
                    // candidate to, and that start's own, so that its distance is searched once.
                    let first = at_depth(&e.pose);
                    let chosen = match PoseObjective::new(camera, model, mask, &fit, search, ps) {
                        Some(o) => screen_starts(&o, &candidates, first.t.z, ps.starts),
                        // Too small a mask to judge by: no search could run either.
                        None => Vec::new(),
                    };
                    let best = best_fit(chosen.iter().filter_map(|&i| {
                        let start = if i == 0 {
                            first
                        } else {
                            at_depth(&candidates[i])
                        };
                        refine_pose(camera, model, &start, mask, &fit, search, ps)
                    }));
                    // No search ran (too small a mask): the distance alone, as without turns.
                    e.pose = best.map_or(first, |f| f.pose);
                }
            }
            prediction.timings.pnp_ms += ms(t);
        }
    }

    /// EPnP + refinement on image-plane keypoints, into `prediction`.
    fn solve(
        &self,
        prediction: &mut Prediction,
        keypoints: Vec<VotedKeypoint>,
        camera: &Camera,
        opts: &PredictOptions,
    ) {
        let t2 = Instant::now();
        let pose = self.pnp(&keypoints, camera, opts.pnp);
        prediction.timings.pnp_ms = ms(t2);
        prediction.estimate = pose.map(|pose| Estimate {
            pose,
            score: keypoints.iter().map(|k| k.inlier_ratio).sum::<f64>() / 9.0,
            keypoints,
        });
    }

    /// EPnP + refinement in `mode`: a pose in front of the camera, or why there is none.
    fn pnp(
        &self,
        keypoints: &[VotedKeypoint],
        camera: &Camera,
        mode: PnpMode,
    ) -> std::result::Result<Pose, String> {
        let points_2d: Vec<Point2<f64>> = keypoints.iter().map(|k| k.location).collect();
        let weights: Option<Vec<Matrix2<f64>>> = match mode {
            PnpMode::Plain => None,
            PnpMode::Uncertainty => Some(keypoints.iter().map(information_matrix).collect()),
        };
        match solve_pnp(&self.keypoints_3d, &points_2d, camera, weights.as_deref()) {
            Ok(pose) if pose.is_finite() && pose.t.z > 0.0 => Ok(pose),
            Ok(_) => Err("object not found: PnP put the object behind the camera".into()),
            Err(e) => Err(format!("object not found: PnP failed ({e})")),
        }
    }
}

/// The extra windows of test-time augmentation, in order: (side as a multiple of the box,
/// rotation in degrees), all within the training windows' jitter.
const TEST_TIME_WINDOWS: [(f64, f64); 6] = [
    (1.3, 0.0),
    (1.5, 0.0),
    (1.4, 20.0),
    (1.4, -20.0),
    (1.25, -10.0),
    (1.55, 10.0),
];

/// A network output on one window of the image.
struct Window {
    mask: Vec<bool>,
    field: Vec<f32>,
    whole: Option<Vec<bool>>,
    crop: Crop,
}

impl Window {
    /// `outputs` on the window `crop` of `input`.
    fn run<F>(input: &LabelledImage, crop: Crop, outputs: &F) -> Result<Window>
    where
        F: Fn(&RgbImage, View) -> Result<NetworkOutputs>,
    {
        let n = crop.size;
        let patch = dpvl_data::augment::warp(input, &crop.forward, n, n).image;
        let out = checked(outputs(&patch, View::Crop(&crop))?, (n, n))?;
        Ok(Window {
            mask: out.mask,
            field: out.field,
            whole: out.whole,
            crop,
        })
    }
}

/// What the vote gets: the foreground's vectors (in the plane of `back`, a window, or the
/// image's own without it) and the image's mask to report.
struct Voted<'a> {
    field: VectorField,
    back: Option<&'a Crop>,
    mask: Vec<bool>,
    foreground_pixels: usize,
}

/// A window's whole mask in the image, cleaned as the visible mask is.
fn whole_to_image(m: &[bool], crop: &Crop, size: (u32, u32), opts: &PredictOptions) -> Vec<bool> {
    let n = crop.size as usize;
    let kept = keep_large_components(m, n, n, opts.min_component_share);
    mask_to_image(&kept, crop, size)
}

/// A network's output on one input: the argmax mask (`H * W`, row-major), the
/// `18 x H x W` vector field, and the amodal head's argmax mask where the network has one.
#[derive(Clone, Debug)]
pub struct NetworkOutputs {
    pub mask: Vec<bool>,
    pub field: Vec<f32>,
    pub whole: Option<Vec<bool>>,
}

impl NetworkOutputs {
    /// The outputs of a network without the amodal head.
    pub fn visible(mask: Vec<bool>, field: Vec<f32>) -> NetworkOutputs {
        NetworkOutputs {
            mask,
            field,
            whole: None,
        }
    }
}

/// Where a network input lies in the image being predicted on.
#[derive(Clone, Copy, Debug)]
pub enum View<'a> {
    /// The image itself.
    Whole,
    /// The image resized so that input pixel (u, v) covers image point (u * sx, v * sy)
    /// (pixel corners; the locator's view).
    Scaled { sx: f64, sy: f64 },
    /// A zoom-in window: `crop.forward` maps image points to input points.
    Crop(&'a Crop),
}

/// A given box, if it is one that overlaps the image.
pub(crate) fn checked_box(b: BoxPx, (w, h): (u32, u32)) -> Result<BoxPx> {
    let [x0, y0, x1, y1] = b;
    if !(b.iter().all(|v| v.is_finite()) && x0 < x1 && y0 < y1) {
        bail!("the given box {b:?} is no box: expected finite x0 < x1 and y0 < y1");
    }
    if x1 <= 0.0 || y1 <= 0.0 || x0 >= w as f64 || y0 >= h as f64 {
        bail!("the given box {b:?} lies outside the {w}x{h} image");
    }
    Ok(b)
}

/// The outputs, if they have the sizes a `size` input gives: a stand-in for the network may
/// return anything.
fn checked(outputs: NetworkOutputs, size: (u32, u32)) -> Result<NetworkOutputs> {
    let hw = (size.0 * size.1) as usize;
    let whole_ok = outputs.whole.as_ref().is_none_or(|m| m.len() == hw);
    if outputs.mask.len() != hw || outputs.field.len() != 18 * hw || !whole_ok {
        bail!(
            "network outputs of {} mask, {} field and {} whole-mask values for a {}x{} input (expected {hw}, {} and {hw})",
            outputs.mask.len(),
            outputs.field.len(),
            outputs.whole.as_ref().map_or(0, Vec::len),
            size.0,
            size.1,
            18 * hw
        );
    }
    Ok(outputs)
}

/// [`Predictor::locate`] with `outputs` in the network's place: the boxes (full-image
/// pixels) of the `count` largest connected regions of the mask at the locator's scale,
/// largest first.
fn locate_with<F>(image: &RgbImage, s: f64, outputs: &F, count: usize) -> Result<Vec<BoxPx>>
where
    F: Fn(&RgbImage, View) -> Result<NetworkOutputs>,
{
    let (w, h) = image.dimensions();
    let (lw, lh) = (
        ((w as f64 * s).round() as u32).max(8),
        ((h as f64 * s).round() as u32).max(8),
    );
    let small = image::imageops::resize(image, lw, lh, image::imageops::FilterType::Triangle);
    let (sx, sy) = (w as f64 / lw as f64, h as f64 / lh as f64);
    let mask = checked(outputs(&small, View::Scaled { sx, sy })?, (lw, lh))?.mask;
    Ok(component_boxes(&mask, lw as usize, lh as usize)
        .into_iter()
        .take(count)
        .map(|(_, b)| [b[0] * sx, b[1] * sy, b[2] * sx, b[3] * sy])
        .collect())
}

/// One located candidate, zoomed in on.
struct Zoomed {
    window: Window,
    /// The box the window was drawn on: the locator's, or the zoomed mask's after refinement.
    located: BoxPx,
    /// The zoomed mask's largest region, in crop pixels: how much object the window shows.
    object_pixels: usize,
}

/// The network on the rule's window around `visible`. While the zoomed mask's own box
/// differs from the one the window was drawn on (IoU under 0.8), the window is drawn again
/// on it, up to `opts.zoom_refinements` times (at most 8): the locator's half-scale mask is
/// coarse, and a large object it saw in pieces would otherwise be cut by its window.
fn zoom_in<F>(
    input: &LabelledImage,
    rule: &CropRule,
    outputs: &F,
    visible: BoxPx,
    opts: &PredictOptions,
) -> Result<Zoomed>
where
    F: Fn(&RgbImage, View) -> Result<NetworkOutputs>,
{
    let mut located = visible;
    let mut refinements = 0;
    loop {
        let crop = rule
            .at_inference(&located)
            .context("the located box makes no window")?;
        let window = Window::run(input, crop, outputs)?;
        let n = window.crop.size as usize;
        let largest = keep_large_components(&window.mask, n, n, 1.0);
        let object_pixels = largest.iter().filter(|&&m| m).count();
        let refined = mask_box(&largest, n).map(|b| crop_box_to_image(&b, &window.crop));
        match refined {
            Some(r)
                if refinements < opts.zoom_refinements.min(8) && box_iou(&r, &located) < 0.8 =>
            {
                located = r;
                refinements += 1;
            }
            _ => {
                return Ok(Zoomed {
                    window,
                    located,
                    object_pixels,
                })
            }
        }
    }
}

/// The image-plane box around a crop-plane box (its corners through the inverse map).
fn crop_box_to_image(b: &BoxPx, crop: &Crop) -> BoxPx {
    let corners = [(b[0], b[1]), (b[2], b[1]), (b[0], b[3]), (b[2], b[3])]
        .map(|(x, y)| crop.to_image(&Point2::new(x, y)));
    let (xs, ys) = (corners.map(|p| p.x), corners.map(|p| p.y));
    [
        xs.iter().copied().fold(f64::MAX, f64::min),
        ys.iter().copied().fold(f64::MAX, f64::min),
        xs.iter().copied().fold(f64::MIN, f64::max),
        ys.iter().copied().fold(f64::MIN, f64::max),
    ]
}

/// A crop's mask as a mask of the whole `size` image (nearest crop pixel; false outside it).
pub fn mask_to_image(mask: &[bool], crop: &Crop, size: (u32, u32)) -> Vec<bool> {
    let (w, h) = size;
    let n = crop.size as f64;
    let mut out = vec![false; (w * h) as usize];
    if !mask.iter().any(|&m| m) {
        return out;
    }
    // Only the image pixels under the crop's window can be set.
    let corners =
        [(0.0, 0.0), (n, 0.0), (0.0, n), (n, n)].map(|(x, y)| crop.to_image(&Point2::new(x, y)));
    let clamp = |v: f64, hi: u32| (v.max(0.0) as u32).min(hi);
    let x0 = clamp(
        corners.iter().map(|p| p.x).fold(f64::MAX, f64::min).floor(),
        w,
    );
    let x1 = clamp(
        corners.iter().map(|p| p.x).fold(f64::MIN, f64::max).ceil(),
        w,
    );
    let y0 = clamp(
        corners.iter().map(|p| p.y).fold(f64::MAX, f64::min).floor(),
        h,
    );
    let y1 = clamp(
        corners.iter().map(|p| p.y).fold(f64::MIN, f64::max).ceil(),
        h,
    );
    for j in y0..y1 {
        for i in x0..x1 {
            let q = crop.to_crop(&Point2::new(i as f64 + 0.5, j as f64 + 0.5));
            let (ci, cj) = (q.x.floor(), q.y.floor());
            if ci >= 0.0 && cj >= 0.0 && ci < n && cj < n {
                out[(j * w + i) as usize] = mask[(cj as usize) * crop.size as usize + ci as usize];
            }
        }
    }
    out
}

/// A crop's vector field in image coordinates: pixels through the inverse map, vectors
/// through its linear part (directions only matter to the vote).
pub fn field_to_image(field: &VectorField, crop: &Crop) -> VectorField {
    let inv = crop
        .linear()
        .try_inverse()
        .unwrap_or_else(Matrix2::identity);
    VectorField {
        pixels: field
            .pixels
            .iter()
            .map(|p| {
                let q = crop.to_image(&Point2::new(p[0] as f64, p[1] as f64));
                [q.x as f32, q.y as f32]
            })
            .collect(),
        vectors: field
            .vectors
            .iter()
            .map(|v| {
                let u = inv * nalgebra::Vector2::new(v[0] as f64, v[1] as f64);
                [u.x as f32, u.y as f32]
            })
            .collect(),
        keypoints: field.keypoints,
    }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// The PnP weight of a keypoint: the inverse of its voting covariance regularised by adding
/// a quarter pixel squared, so that a keypoint whose hypotheses all coincide does not take all
/// weight.
fn information_matrix(k: &VotedKeypoint) -> Matrix2<f64> {
    let regularised = k.covariance + Matrix2::identity() * 0.25;
    regularised.try_inverse().unwrap_or_else(Matrix2::identity)
}

pub fn box_corners(lo: [f64; 3], hi: [f64; 3]) -> [Vector3<f64>; 8] {
    std::array::from_fn(|i| {
        Vector3::new(
            if i & 1 == 0 { lo[0] } else { hi[0] },
            if i & 2 == 0 { lo[1] } else { hi[1] },
            if i & 4 == 0 { lo[2] } else { hi[2] },
        )
    })
}

/// Keeps the 4-connected regions of `mask` with at least `min_share` of the largest one's
/// pixels.
pub fn keep_large_components(mask: &[bool], w: usize, h: usize, min_share: f64) -> Vec<bool> {
    if min_share <= 0.0 {
        return mask.to_vec();
    }
    let (label, sizes) = label_components(mask, w, h);
    let largest = sizes.iter().copied().max().unwrap_or(0) as f64;
    label
        .iter()
        .map(|&l| l != 0 && sizes[l as usize] as f64 >= min_share * largest)
        .collect()
}

/// The 4-connected regions of `mask`: each one's pixel count and box, largest first.
pub fn component_boxes(mask: &[bool], w: usize, h: usize) -> Vec<(usize, BoxPx)> {
    let (label, sizes) = label_components(mask, w, h);
    let mut boxes = vec![[f64::MAX, f64::MAX, f64::MIN, f64::MIN]; sizes.len()];
    for (k, &l) in label.iter().enumerate().filter(|(_, &l)| l != 0) {
        let (i, j) = ((k % w) as f64, (k / w) as f64);
        let b = &mut boxes[l as usize];
        *b = [
            b[0].min(i),
            b[1].min(j),
            b[2].max(i + 1.0),
            b[3].max(j + 1.0),
        ];
    }
    let mut regions: Vec<(usize, BoxPx)> = sizes.into_iter().zip(boxes).skip(1).collect();
    // Equal sizes keep their scan order, so the result does not depend on the sort.
    regions.sort_by_key(|r| std::cmp::Reverse(r.0));
    regions
}

/// Labels the 4-connected regions of `mask` from 1 (0 is background); `sizes[l]` is region
/// `l`'s pixel count, and `sizes[0]` is 0.
fn label_components(mask: &[bool], w: usize, h: usize) -> (Vec<u32>, Vec<usize>) {
    let mut label = vec![0u32; mask.len()];
    let mut sizes = vec![0usize];
    let mut stack = Vec::new();
    for start in 0..mask.len() {
        if !mask[start] || label[start] != 0 {
            continue;
        }
        let id = sizes.len() as u32;
        let mut n = 0;
        label[start] = id;
        stack.push(start);
        while let Some(p) = stack.pop() {
            n += 1;
            let (x, y) = (p % w, p / w);
            let mut visit = |q: usize| {
                if mask[q] && label[q] == 0 {
                    label[q] = id;
                    stack.push(q);
                }
            };
            if x > 0 {
                visit(p - 1);
            }
            if x + 1 < w {
                visit(p + 1);
            }
            if y > 0 {
                visit(p - w);
            }
            if y + 1 < h {
                visit(p + w);
            }
        }
        sizes.push(n);
    }
    (label, sizes)
}

/// Reads a camera: BOP's `{"cam_K": [9 values]}` (a `scene_camera.json` entry) or
/// `{"fx", "fy", "cx", "cy"}`, with optional `"width"` and `"height"` (default: the image's).
pub fn read_camera(path: &Path, image_size: (u32, u32)) -> Result<Camera> {
    let text = dpvl_data::error::read_text(path).context("cannot read the camera file")?;
    let v: serde_json::Value = serde_json::from_str(&text)
        .with_context(|| format!("{}: not valid JSON", path.display()))?;
    let num = |key: &str| v.get(key).and_then(|x| x.as_f64());
    let size = |key: &str, default: u32| -> Result<u32> {
        match v.get(key) {
            None => Ok(default),
            Some(x) => x
                .as_u64()
                .and_then(|n| u32::try_from(n).ok())
                .filter(|&n| n > 0)
                .with_context(|| {
                    format!("{}: \"{key}\" must be a positive integer", path.display())
                }),
        }
    };
    let (w, h) = (size("width", image_size.0)?, size("height", image_size.1)?);
    let k: [f64; 9] = if let Some(k) = v.get("cam_K") {
        let k: Vec<f64> = serde_json::from_value(k.clone())
            .with_context(|| format!("{}: cam_K must be 9 numbers", path.display()))?;
        k.try_into()
            .map_err(|_| anyhow::anyhow!("{}: cam_K must be 9 numbers", path.display()))?
    } else {
        match (num("fx"), num("fy"), num("cx"), num("cy")) {
            (Some(fx), Some(fy), Some(cx), Some(cy)) => [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
            _ => bail!(
                "{}: expected \"cam_K\" (9 numbers) or \"fx\", \"fy\", \"cx\", \"cy\"",
                path.display()
            ),
        }
    };
    Camera::from_k(&k, w, h).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

/// A pose file: `{"cam_R_m2c": [9], "cam_t_m2c": [3]}` (BOP's `scene_gt.json` entry; mm).
pub fn read_pose(path: &Path) -> Result<Pose> {
    #[derive(serde::Deserialize)]
    struct PoseFile {
        cam_r_m2c: [f64; 9],
        cam_t_m2c: [f64; 3],
    }
    let text = dpvl_data::error::read_text(path).context("cannot read the pose file")?;
    let text = text.replace("cam_R_m2c", "cam_r_m2c");
    let p: PoseFile = serde_json::from_str(&text).with_context(|| {
        format!(
            "{}: expected {{\"cam_R_m2c\": [9 numbers], \"cam_t_m2c\": [3 numbers]}}",
            path.display()
        )
    })?;
    let pose = Pose::from_bop(&p.cam_r_m2c, &p.cam_t_m2c);
    if !pose.is_finite() {
        bail!("{}: the pose is not finite", path.display());
    }
    // Errors against a matrix that is no rotation would be made-up numbers.
    if !Pose::is_rotation(&p.cam_r_m2c, dpvl_data::results::ROTATION_TOLERANCE) {
        bail!(
            "{}: cam_R_m2c is not a rotation matrix (orthonormal with determinant +1, to 1e-2)",
            path.display()
        );
    }
    // Beyond a light-year the errors overflow to nothing.
    if p.cam_t_m2c
        .iter()
        .any(|v| v.abs() > dpvl_data::results::MAX_TRANSLATION_MM)
    {
        bail!(
            "{}: cam_t_m2c is absurdly far (over 1e12 mm)",
            path.display()
        );
    }
    Ok(pose)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Votes in a zoomed crop give the keypoint in the image, through the crop's inverse, and
    /// the crop's mask lands on the image pixels under the window.
    #[test]
    fn crop_outputs_go_back_to_the_image() {
        let crop = Crop::around(&[300.0, 200.0, 360.0, 240.0], 1.4, (0.05, 0.0), 0.3, 64).unwrap();
        let kc = Point2::new(40.0, 22.0);
        let (mut pixels, mut vectors) = (vec![], vec![]);
        for j in 10..50 {
            for i in 12..52 {
                let p = [i as f32 + 0.5, j as f32 + 0.5];
                let d = nalgebra::Vector2::new(kc.x - p[0] as f64, kc.y - p[1] as f64).normalize();
                pixels.push(p);
                vectors.push([d.x as f32, d.y as f32]);
            }
        }
        let field = VectorField {
            pixels,
            vectors,
            keypoints: 1,
        };
        let in_crop = vote_keypoints(&field, &VoteConfig::default())[0]
            .clone()
            .unwrap();
        assert!((in_crop.location - kc).norm() < 1e-3);
        let back = crop.to_image(&in_crop.location);
        let in_image = vote_keypoints(&field_to_image(&field, &crop), &VoteConfig::default())[0]
            .clone()
            .unwrap();
        assert!(
            (in_image.location - back).norm() < 1e-2,
            "{} vs {back}",
            in_image.location
        );
        assert!((back - crop.to_image(&kc)).norm() < 1e-2);
        // A full crop mask covers the window's area: (60 * 1.4)^2 image pixels.
        let mask = mask_to_image(&vec![true; 64 * 64], &crop, (640, 480));
        let area = mask.iter().filter(|&&m| m).count() as f64;
        assert!((area / (84.0 * 84.0) - 1.0).abs() < 0.02, "{area}");
        let centre = crop.to_image(&Point2::new(32.0, 32.0));
        assert!(mask[centre.y as usize * 640 + centre.x as usize]);
        assert!(!mask[0]);
    }

    #[test]
    fn regions_come_largest_first_with_their_boxes() {
        let m: Vec<bool> = [
            "11000", //
            "00011", //
            "00011", //
            "10011",
        ]
        .concat()
        .chars()
        .map(|c| c == '1')
        .collect();
        assert_eq!(
            component_boxes(&m, 5, 4),
            vec![
                (6, [3.0, 1.0, 5.0, 4.0]),
                (2, [0.0, 0.0, 2.0, 1.0]),
                (1, [0.0, 3.0, 1.0, 4.0])
            ]
        );
        assert!(component_boxes(&[false; 6], 3, 2).is_empty());
    }

    #[test]
    fn small_components_are_dropped() {
        // A 5x4 grid: a 6-pixel region, a 2-pixel one, and a lone pixel.
        let m: Vec<bool> = [
            "11100", //
            "11100", //
            "00001", //
            "01100",
        ]
        .concat()
        .chars()
        .map(|c| c == '1')
        .collect();
        let kept = keep_large_components(&m, 5, 4, 0.3);
        assert_eq!(kept.iter().filter(|&&k| k).count(), 8);
        assert!(!kept[14] && kept[16] && kept[17]);
        assert_eq!(
            keep_large_components(&m, 5, 4, 0.5)
                .iter()
                .filter(|&&k| k)
                .count(),
            6
        );
        assert_eq!(keep_large_components(&m, 5, 4, 0.0), m);
    }

    #[test]
    fn information_matrices_invert_the_floored_covariance() {
        let k = VotedKeypoint {
            location: Point2::new(1.0, 2.0),
            inlier_ratio: 0.5,
            covariance: Matrix2::new(4.0, 1.0, 1.0, 2.0),
            hypotheses: 10,
        };
        let i = information_matrix(&k);
        let back = (k.covariance + Matrix2::identity() * 0.25) * i;
        assert!((back - Matrix2::identity()).norm() < 1e-12);
        let degenerate = VotedKeypoint {
            covariance: Matrix2::zeros(),
            ..k
        };
        assert!((information_matrix(&degenerate) - Matrix2::identity() * 4.0).norm() < 1e-12);
    }

    #[test]
    fn camera_files_are_read_or_refused_clearly() {
        let dir = std::env::temp_dir().join(format!("dpvl-cam-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let write = |name: &str, text: &str| {
            let p = dir.join(name);
            std::fs::write(&p, text).unwrap();
            p
        };
        let bop = write(
            "bop.json",
            r#"{"cam_K": [572.4, 0, 325.3, 0, 573.6, 242.0, 0, 0, 1], "depth_scale": 0.1}"#,
        );
        let c = read_camera(&bop, (640, 480)).unwrap();
        assert_eq!((c.fx, c.cy, c.width, c.height), (572.4, 242.0, 640, 480));
        let simple = write(
            "simple.json",
            r#"{"fx": 500, "fy": 501, "cx": 160, "cy": 120, "width": 320, "height": 240}"#,
        );
        let c = read_camera(&simple, (640, 480)).unwrap();
        assert_eq!((c.fy, c.width), (501.0, 320));
        for (name, text, says) in [
            ("short.json", r#"{"cam_K": [1, 2, 3]}"#, "9 numbers"),
            ("none.json", r#"{"f": 3}"#, "expected"),
            ("bad.json", "{", "not valid JSON"),
            ("nan.json", r#"{"fx": 0, "fy": 1, "cx": 1, "cy": 1}"#, ""),
        ] {
            let e = read_camera(&write(name, text), (640, 480)).unwrap_err();
            assert!(format!("{e:#}").contains(says), "{name}: {e:#}");
        }
        let e = read_camera(&dir.join("missing.json"), (640, 480)).unwrap_err();
        assert!(format!("{e:#}").contains("cannot read the camera file"));
        std::fs::remove_dir_all(&dir).ok();
    }
}
