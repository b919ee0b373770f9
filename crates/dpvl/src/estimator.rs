//! dpvl as a library: load a trained model once, then estimate the object's 6DoF pose in RGB
//! images, the whole of the paper's inference (Sec. 3.1 and 3.4: the network, RANSAC voting,
//! EPnP with refinement) behind one call.
//!
//! ```no_run
//! use dpvl::{Camera, Device, Estimator};
//!
//! let est = Estimator::load("models/ape.safetensors", Device::Cpu)?;
//! let image = dpvl_data::bop::read_rgb("photo.png".as_ref())?;
//! let camera = Camera::LINEMOD;
//! match est.estimate(&image, &camera)? {
//!     Some(found) => println!("R = {}, t = {} mm", found.pose.r, found.pose.t),
//!     None => println!("not found: {}", est.explain(&image, &camera)?.unwrap_err()),
//! }
//! # Ok::<(), anyhow::Error>(())
//! ```

use crate::predict::{PnpMode, PredictOptions, Predictor, Timings};
use crate::silhouette_depth::SilhouetteModel;
use anyhow::Result;
use dpvl_geometry::voting::{VoteConfig, VotedKeypoint};
use dpvl_geometry::{Camera, Pose};
use dpvl_net::precision::{self, Precision, PrecisionChoice};
use image::RgbImage;
use std::path::Path;
use tch::Device;

/// How the estimator runs; the defaults are what `dpvl predict` does.
#[derive(Clone, Debug)]
pub struct EstimatorOptions {
    /// How the keypoints become a pose: plain EPnP + refinement, or the refinement weighted
    /// by the voting covariances.
    pub pnp: PnpMode,
    /// RANSAC voting's settings.
    pub vote: VoteConfig,
    /// What the network computes in; `Auto` picks bf16 where the hardware runs it natively.
    pub precision: PrecisionChoice,
    /// For zoom-in models: locate the object, then zoom in (else the whole image at once).
    pub zoom: bool,
    /// Fewer object pixels than this: not found.
    pub min_foreground: usize,
    /// Keep only mask regions with at least this share of the largest one's pixels (0 keeps
    /// all), so that stray detections elsewhere in the image do not join the vote.
    pub min_component_share: f64,
    /// For zoom-in models: how many of the locator's mask regions to zoom in on (the one
    /// whose votes agree best, by the mean inlier ratio, is kept).
    pub locator_candidates: usize,
    /// For zoom-in models: how many times the window may be redrawn on the zoomed mask's box.
    pub zoom_refinements: usize,
    /// For zoom-in models: the image scales the locator looks at (empty: the model's own).
    pub locator_scales: Vec<f64>,
    /// For zoom-in models: the window's side in pixels (none: the side the model file
    /// stores, else the training input).
    pub zoom_input: Option<u32>,
    /// For zoom-in models: how many more windows on the found object (other scales and
    /// rotations) join the vote, 0 to 6.
    pub test_time_windows: usize,
    /// The object's mesh (mm, the one the model was trained on): with it, PnP's distance is
    /// refined on the silhouette, which roughly triples the poses within ADD(-S)'s 10%.
    pub silhouette_model: Option<dpvl_data::Mesh>,
}

impl Default for EstimatorOptions {
    fn default() -> Self {
        let p = PredictOptions::default();
        EstimatorOptions {
            pnp: p.pnp,
            vote: p.vote,
            precision: PrecisionChoice::Auto,
            zoom: p.zoom,
            min_foreground: p.min_foreground,
            min_component_share: p.min_component_share,
            locator_candidates: p.locator_candidates,
            zoom_refinements: p.zoom_refinements,
            locator_scales: p.locator_scales,
            zoom_input: p.zoom_input,
            test_time_windows: p.test_time_windows,
            silhouette_model: None,
        }
    }
}

/// The object, found: its pose and how it was reached.
#[derive(Clone, Debug)]
pub struct Estimate {
    /// Model to camera (mm).
    pub pose: Pose,
    /// The 9 voted keypoints (8 FPS points, then the box centre) in image pixels, each with
    /// the covariance of its voting hypotheses (px^2).
    pub keypoints: Vec<VotedKeypoint>,
    /// The mean inlier ratio of the keypoints' votes, in [0, 1]: higher is more certain.
    pub score: f64,
    /// Milliseconds per stage.
    pub timings: Timings,
}

/// A trained model ready to estimate poses.
pub struct Estimator {
    predictor: Predictor,
    options: PredictOptions,
    precision: Precision,
}

impl Estimator {
    /// Loads a checkpoint or exported weights (`dpvl train`, `dpvl export`) with the default
    /// options.
    pub fn load(path: impl AsRef<Path>, device: Device) -> Result<Estimator> {
        Estimator::with_options(path, device, EstimatorOptions::default())
    }

    /// Loads a model to run with `options`.
    pub fn with_options(
        path: impl AsRef<Path>,
        device: Device,
        options: EstimatorOptions,
    ) -> Result<Estimator> {
        let (precision, _) =
            precision::resolve(options.precision, device, precision::cpu_has_bf16());
        let mut predictor = Predictor::load(path.as_ref(), device, precision)?;
        predictor.silhouette_model = options.silhouette_model.map(SilhouetteModel::new);
        let options = PredictOptions {
            pnp: options.pnp,
            vote: options.vote,
            min_foreground: options.min_foreground,
            min_component_share: options.min_component_share,
            zoom: options.zoom,
            locator_candidates: options.locator_candidates,
            zoom_refinements: options.zoom_refinements,
            locator_scales: options.locator_scales,
            zoom_input: options.zoom_input,
            test_time_windows: options.test_time_windows,
            ..Default::default()
        };
        Ok(Estimator {
            predictor,
            options,
            precision,
        })
    }

    /// The precision the network runs in (what `EstimatorOptions::precision` came to here).
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// The object's id in its dataset (BOP `obj_id`).
    pub fn object_id(&self) -> u32 {
        self.predictor.meta.obj_id
    }

    /// The camera the model was trained with: the default when an image's own is unknown.
    pub fn training_camera(&self) -> Result<Camera> {
        self.predictor.training_camera()
    }

    /// The object's pose in `image`, taken with `camera`; `None` when it is not found
    /// ([`Estimator::explain`] says why). Errors are for unusable input, such as an image
    /// whose size is not the camera's.
    pub fn estimate(&self, image: &RgbImage, camera: &Camera) -> Result<Option<Estimate>> {
        Ok(self.explain(image, camera)?.ok())
    }

    /// As [`Estimator::estimate`], with the reason when the object is not found.
    pub fn explain(
        &self,
        image: &RgbImage,
        camera: &Camera,
    ) -> Result<std::result::Result<Estimate, String>> {
        let p = self.predictor.predict(image, camera, &self.options)?;
        let timings = p.timings;
        Ok(p.estimate.map(|e| Estimate {
            pose: e.pose,
            keypoints: e.keypoints,
            score: e.score,
            timings,
        }))
    }
}
