//! The predictor on an oracle: the network's place is taken by the truth (the rendered mask
//! and exact unit vectors towards the projected keypoints), so the pose that comes out must be
//! the true one. It covers everything between the network and the pose: the keypoint order,
//! the camera, the channel layout of the field, the locator's scaling, the zoom-in crop and
//! its way back to the image, and the PnP glue.

use anyhow::Result;
use dpvl::predict::{NetworkOutputs, PnpMode, PredictOptions, Predictor, View};
use dpvl_geometry::crop::{box_iou, mask_box};
use dpvl_geometry::{Camera, Pose};
use dpvl_net::precision::Precision;
use image::RgbImage;
use nalgebra::{Matrix3, Point2, Vector3};
use std::path::PathBuf;
use tch::Device;

fn shipped_ape() -> Predictor {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models/ape.safetensors");
    Predictor::load(&path, Device::Cpu, Precision::Fp32).expect("the shipped ape model loads")
}

/// The truth in one image: the object's mask and its keypoints' projections.
struct Truth {
    mask: Vec<bool>,
    width: u32,
    height: u32,
    keypoints: Vec<Point2<f64>>,
}

impl Truth {
    fn new(predictor: &Predictor, camera: &Camera, pose: &Pose) -> Truth {
        let mask = dpvl_render::raster::silhouette(camera, &dpvl::assets::ape_mesh(), pose).mask;
        let keypoints = predictor
            .keypoints_3d
            .iter()
            .map(|k| camera.project(&pose.transform(k)).unwrap())
            .collect();
        Truth {
            mask,
            width: camera.width,
            height: camera.height,
            keypoints,
        }
    }

    /// Whether the image point `p` lies on the object.
    fn on_object(&self, p: &Point2<f64>) -> bool {
        let (i, j) = (p.x.floor(), p.y.floor());
        i >= 0.0
            && j >= 0.0
            && (i as u32) < self.width
            && (j as u32) < self.height
            && self.mask[(j as u32 * self.width + i as u32) as usize]
    }

    /// What a perfect network gives for an input that lies in the image as `view` says:
    /// input point -> image point, and image point -> input point.
    fn outputs(&self, input: &RgbImage, view: View) -> Result<NetworkOutputs> {
        let (w, h) = input.dimensions();
        let to_input: Matrix3<f64> = match view {
            View::Whole => Matrix3::identity(),
            View::Scaled { sx, sy } => {
                Matrix3::new(1.0 / sx, 0.0, 0.0, 0.0, 1.0 / sy, 0.0, 0.0, 0.0, 1.0)
            }
            // The matrix the image was warped with, not the crop's own mapping back: the
            // pipeline's way back must be its inverse.
            View::Crop(c) => c.forward,
        };
        let to_image = to_input.try_inverse().unwrap();
        let apply = |m: &Matrix3<f64>, p: Point2<f64>| {
            let v = m * Vector3::new(p.x, p.y, 1.0);
            Point2::new(v.x / v.z, v.y / v.z)
        };
        let targets: Vec<Point2<f64>> = self
            .keypoints
            .iter()
            .map(|k| apply(&to_input, *k))
            .collect();
        let hw = (w * h) as usize;
        let mut mask = vec![false; hw];
        let mut field = vec![0f32; 18 * hw];
        for j in 0..h {
            for i in 0..w {
                let at = (j * w + i) as usize;
                let q = Point2::new(i as f64 + 0.5, j as f64 + 0.5);
                mask[at] = self.on_object(&apply(&to_image, q));
                for (k, t) in targets.iter().enumerate() {
                    let d = (t - q).normalize();
                    field[2 * k * hw + at] = d.x as f32;
                    field[(2 * k + 1) * hw + at] = d.y as f32;
                }
            }
        }
        Ok(NetworkOutputs::visible(mask, field))
    }
}

fn poses() -> Vec<Pose> {
    vec![
        Pose::from_axis_angle(
            &Vector3::new(2.2, 0.3, -0.4),
            Vector3::new(40.0, -25.0, 700.0),
        ),
        Pose::from_axis_angle(
            &Vector3::new(-0.5, 2.6, 0.9),
            Vector3::new(-120.0, 60.0, 950.0),
        ),
        Pose::from_axis_angle(
            &Vector3::new(1.0, -1.2, 2.0),
            Vector3::new(10.0, 90.0, 520.0),
        ),
    ]
}

fn check(zoom: bool, pnp: PnpMode) {
    check_with(zoom, pnp, 0)
}

fn check_with(zoom: bool, pnp: PnpMode, test_time_windows: usize) {
    let predictor = shipped_ape();
    assert!(
        predictor.zoom.is_some(),
        "the shipped model is a zoom-in model"
    );
    let camera = predictor.training_camera().unwrap();
    // The image content is never looked at: only the oracle answers.
    let image = RgbImage::new(camera.width, camera.height);
    let opts = PredictOptions {
        zoom,
        pnp,
        test_time_windows,
        ..Default::default()
    };
    for gt in poses() {
        let truth = Truth::new(&predictor, &camera, &gt);
        let p = predictor
            .predict_with(&image, &camera, &opts, |input, view| {
                truth.outputs(input, view)
            })
            .unwrap();
        let est = p
            .estimate
            .as_ref()
            .expect("the oracle's object is found")
            .pose;
        let (r, t) = (est.rotation_error_deg(&gt), est.translation_error(&gt));
        assert!(
            r < 1e-3 && t < 1e-3,
            "zoom {zoom}, {pnp:?}: {r} deg, {t} mm from the truth"
        );
        if zoom {
            let visible = mask_box(&truth.mask, camera.width as usize).unwrap();
            let located = p.located.expect("the zoom-in path records the located box");
            assert!(
                box_iou(&visible, &located) > 0.8,
                "{visible:?} vs {located:?}"
            );
        }
        // The mask that comes back is the image's, wherever the network looked (the crop's
        // nearest-pixel resampling blurs only the outline).
        let both = p
            .mask
            .iter()
            .zip(&truth.mask)
            .filter(|(a, b)| **a && **b)
            .count();
        let either = p
            .mask
            .iter()
            .zip(&truth.mask)
            .filter(|(a, b)| **a || **b)
            .count();
        let iou = both as f64 / either as f64;
        assert!(iou > 0.9, "zoom {zoom}: mask IoU {iou}");
    }
}

#[test]
fn the_zoom_in_path_returns_the_true_pose() {
    check(true, PnpMode::Plain);
}

#[test]
fn the_whole_image_path_returns_the_true_pose() {
    check(false, PnpMode::Plain);
}

#[test]
fn uncertainty_driven_pnp_returns_the_true_pose() {
    check(true, PnpMode::Uncertainty);
}

/// Windows at other scales and rotations vote together in the image plane.
#[test]
fn test_time_windows_return_the_true_pose() {
    for pnp in [PnpMode::Plain, PnpMode::Uncertainty] {
        check_with(true, pnp, 6);
    }
}

/// A stand-in that returns outputs of the wrong size is an error, not a panic.
#[test]
fn wrongly_sized_outputs_are_an_error() {
    let predictor = shipped_ape();
    let camera = predictor.training_camera().unwrap();
    let image = RgbImage::new(camera.width, camera.height);
    for zoom in [true, false] {
        let opts = PredictOptions {
            zoom,
            ..Default::default()
        };
        let e = predictor
            .predict_with(&image, &camera, &opts, |_, _| {
                Ok(NetworkOutputs::visible(vec![true; 10], vec![0.0; 180]))
            })
            .unwrap_err()
            .to_string();
        assert!(e.contains("network outputs of 10 mask"), "{e}");
    }
}

/// A square of clutter, 150 px across, away from every test pose's ape.
const CLUTTER: [f64; 4] = [470.0, 320.0, 620.0, 470.0];

fn in_clutter(p: &Point2<f64>) -> bool {
    p.x >= CLUTTER[0] && p.x < CLUTTER[2] && p.y >= CLUTTER[1] && p.y < CLUTTER[3]
}

/// The oracle with a larger region of clutter that the network takes for the object at every
/// scale, with vectors that point every which way (a fixed scramble of the pixel position).
fn with_clutter(truth: &Truth, input: &RgbImage, view: View) -> Result<NetworkOutputs> {
    let NetworkOutputs {
        mut mask,
        mut field,
        ..
    } = truth.outputs(input, view)?;
    let (w, h) = input.dimensions();
    let hw = (w * h) as usize;
    for j in 0..h {
        for i in 0..w {
            let q = Point2::new(i as f64 + 0.5, j as f64 + 0.5);
            let p = match view {
                View::Whole => q,
                View::Scaled { sx, sy } => Point2::new(q.x * sx, q.y * sy),
                View::Crop(c) => c.to_image(&q),
            };
            if in_clutter(&p) {
                let at = (j * w + i) as usize;
                mask[at] = true;
                for k in 0..9 {
                    let a = ((at * 7919 + k * 104_729) % 6283) as f32 / 1000.0;
                    field[2 * k * hw + at] = a.cos();
                    field[(2 * k + 1) * hw + at] = a.sin();
                }
            }
        }
    }
    Ok(NetworkOutputs::visible(mask, field))
}

/// The locator's candidates are judged by how well their zoomed-in vectors agree: a larger
/// region of clutter loses to the object. With the largest region alone it wins.
#[test]
fn clutter_larger_than_the_object_loses_to_the_object_s_agreeing_votes() {
    let predictor = shipped_ape();
    let camera = predictor.training_camera().unwrap();
    let image = RgbImage::new(camera.width, camera.height);
    for gt in poses() {
        let truth = Truth::new(&predictor, &camera, &gt);
        let visible = mask_box(&truth.mask, camera.width as usize).unwrap();
        assert_eq!(
            box_iou(&visible, &CLUTTER),
            0.0,
            "the clutter must not touch the object"
        );
        let predict = |candidates| {
            let opts = PredictOptions {
                locator_candidates: candidates,
                ..Default::default()
            };
            predictor
                .predict_with(&image, &camera, &opts, |input, view| {
                    with_clutter(&truth, input, view)
                })
                .unwrap()
        };
        let p = predict(3);
        let est = p.estimate.as_ref().expect("the object is found").pose;
        let (r, t) = (est.rotation_error_deg(&gt), est.translation_error(&gt));
        assert!(r < 1e-3 && t < 1e-3, "{r} deg, {t} mm from the truth");
        assert!(box_iou(&visible, &p.located.unwrap()) > 0.8);
        let only_largest = predict(1);
        assert!(
            box_iou(&CLUTTER, &only_largest.located.unwrap()) > 0.5,
            "the clutter is the largest region"
        );
    }
}

/// When the locator sees only a piece of the object (here its left third), the window is
/// redrawn on the zoomed mask's box until it holds the whole object.
#[test]
fn a_window_on_a_piece_of_the_object_is_redrawn_on_the_whole_of_it() {
    let predictor = shipped_ape();
    let camera = predictor.training_camera().unwrap();
    let image = RgbImage::new(camera.width, camera.height);
    for gt in poses() {
        let truth = Truth::new(&predictor, &camera, &gt);
        let visible = mask_box(&truth.mask, camera.width as usize).unwrap();
        let cut = visible[0] + (visible[2] - visible[0]) / 3.0;
        let piece = |input: &RgbImage, view: View| -> Result<NetworkOutputs> {
            let NetworkOutputs {
                mut mask, field, ..
            } = truth.outputs(input, view)?;
            if let View::Scaled { sx, .. } = view {
                let w = input.width() as usize;
                for (at, m) in mask.iter_mut().enumerate() {
                    *m &= ((at % w) as f64 + 0.5) * sx < cut;
                }
            }
            Ok(NetworkOutputs::visible(mask, field))
        };
        let located = |refinements| {
            let opts = PredictOptions {
                zoom_refinements: refinements,
                ..Default::default()
            };
            let p = predictor
                .predict_with(&image, &camera, &opts, piece)
                .unwrap();
            box_iou(&visible, &p.located.unwrap())
        };
        let (once, refined) = (located(0), located(2));
        assert!(once < 0.6, "the piece's box: IoU {once}");
        assert!(refined > 0.8, "refined: IoU {refined} (from {once})");
    }
}

/// An absurd locator scale is refused before any image is resized to it.
#[test]
fn absurd_locator_scales_are_an_error() {
    let predictor = shipped_ape();
    let camera = predictor.training_camera().unwrap();
    let image = RgbImage::new(camera.width, camera.height);
    for bad in [0.0, -0.5, f64::NAN, 1e9] {
        let opts = PredictOptions {
            locator_scales: vec![0.5, bad],
            ..Default::default()
        };
        let e = predictor
            .predict_with(&image, &camera, &opts, |_, _| unreachable!("never run"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("locator scale"), "{bad}: {e}");
    }
}

/// The oracle's vectors with every third pixel's turned by 4 degrees, so that the votes have a
/// spread and the two PnP modes give different poses.
fn turned(truth: &Truth, input: &RgbImage, view: View) -> Result<NetworkOutputs> {
    let NetworkOutputs {
        mask, mut field, ..
    } = truth.outputs(input, view)?;
    let hw = mask.len();
    let (s, c) = 4f32.to_radians().sin_cos();
    for k in 0..9 {
        for at in (0..hw).step_by(3) {
            let (x, y) = (field[2 * k * hw + at], field[(2 * k + 1) * hw + at]);
            field[2 * k * hw + at] = c * x - s * y;
            field[(2 * k + 1) * hw + at] = s * x + c * y;
        }
    }
    Ok(NetworkOutputs::visible(mask, field))
}

#[test]
fn a_pose_solved_again_in_the_other_pnp_mode_is_that_mode_s_pose() {
    let predictor = shipped_ape();
    let camera = predictor.training_camera().unwrap();
    let image = RgbImage::new(camera.width, camera.height);
    let gt = &poses()[0];
    let truth = Truth::new(&predictor, &camera, gt);
    let predict = |pnp| {
        let opts = PredictOptions {
            pnp,
            ..Default::default()
        };
        predictor
            .predict_with(&image, &camera, &opts, |input, view| {
                turned(&truth, input, view)
            })
            .unwrap()
    };
    let pose = |p: &dpvl::predict::Prediction| p.estimate.as_ref().expect("found").pose;
    let (plain, uncertainty) = (predict(PnpMode::Plain), predict(PnpMode::Uncertainty));
    let gap = pose(&plain).translation_error(&pose(&uncertainty));
    assert!(gap > 1e-3, "the modes should differ here, by {gap} mm");
    for (from, to, want) in [
        (&plain, PnpMode::Uncertainty, &uncertainty),
        (&uncertainty, PnpMode::Plain, &plain),
    ] {
        let opts = PredictOptions {
            pnp: to,
            ..Default::default()
        };
        let again = predictor.with_pnp(from, &camera, &opts);
        let (r, t) = (
            pose(&again).rotation_error_deg(&pose(want)),
            pose(&again).translation_error(&pose(want)),
        );
        assert!(r < 1e-9 && t < 1e-9, "{to:?} again: {r} deg, {t} mm off");
    }
}

/// A window of another side than the training input (the options' `zoom_input`, or the one
/// the model file stores) covers the same part of the image at another resolution: the
/// network is given windows of that side, and the pose comes back through them exactly.
#[test]
fn a_zoom_window_of_another_side_returns_the_true_pose() {
    use dpvl_net::checkpoint;
    let predictor = shipped_ape();
    let trained = predictor.zoom.unwrap().input;
    let camera = predictor.training_camera().unwrap();
    let image = RgbImage::new(camera.width, camera.height);
    // Per pose, the image-plane corners of the first window (the locator's, which does not
    // depend on the side): the same part of the image at every side.
    let predict_at = |predictor: &Predictor, opts: &PredictOptions, side: u32| {
        let mut first_windows = vec![];
        for gt in poses() {
            let truth = Truth::new(predictor, &camera, &gt);
            let windows = std::sync::Mutex::new(Vec::new());
            let p = predictor
                .predict_with(&image, &camera, opts, |input, view| {
                    if let View::Crop(c) = view {
                        let back = c.forward.try_inverse().unwrap();
                        let n = input.width() as f64;
                        let corner = |u: f64, v: f64| {
                            let x = back * Vector3::new(u, v, 1.0);
                            (x.x / x.z, x.y / x.z)
                        };
                        windows.lock().unwrap().push((
                            input.dimensions(),
                            [corner(0.0, 0.0), corner(n, 0.0), corner(0.0, n)],
                        ));
                    }
                    truth.outputs(input, view)
                })
                .unwrap();
            let pose = p.estimate.expect("the oracle's object is found").pose;
            let (r, t) = (pose.rotation_error_deg(&gt), pose.translation_error(&gt));
            assert!(r < 1e-3 && t < 1e-3, "side {side}: {r} deg, {t} mm off");
            let windows = windows.into_inner().unwrap();
            assert!(
                !windows.is_empty() && windows.iter().all(|w| w.0 == (side, side)),
                "{windows:?}"
            );
            first_windows.push(windows[0].1);
        }
        first_windows
    };
    let at_trained = predict_at(&predictor, &PredictOptions::default(), trained);
    for (side, test_time_windows) in [(128, 0), (64, 0), (128, 2)] {
        let opts = PredictOptions {
            zoom_input: Some(side),
            test_time_windows,
            ..Default::default()
        };
        let windows = predict_at(&predictor, &opts, side);
        for (a, b) in at_trained.iter().zip(&windows) {
            for (p, q) in a.iter().zip(b) {
                assert!(
                    (p.0 - q.0).abs() < 1e-6 && (p.1 - q.1).abs() < 1e-6,
                    "side {side}: the window moved, {a:?} against {b:?}"
                );
            }
        }
    }
    let e = predictor
        .predict(
            &image,
            &camera,
            &PredictOptions {
                zoom_input: Some(100),
                ..Default::default()
            },
        )
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert!(e.contains("zoom input") && e.contains("100"), "{e}");
    // The side the file stores is the default; a later export keeps it, the options win.
    let dir = std::env::temp_dir().join(format!("dpvl-zoom-input-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models/ape.safetensors");
    let (at128, again) = (dir.join("128.safetensors"), dir.join("again.safetensors"));
    checkpoint::export_weights(&path, &at128, tch::Kind::Half, Some(128)).unwrap();
    checkpoint::export_weights(&at128, &again, tch::Kind::Half, None).unwrap();
    let loaded = Predictor::load(&again, Device::Cpu, Precision::Fp32).unwrap();
    assert_eq!(loaded.zoom.unwrap().input, 128);
    predict_at(&loaded, &PredictOptions::default(), 128);
    let opts = PredictOptions {
        zoom_input: Some(trained),
        ..Default::default()
    };
    predict_at(&loaded, &opts, trained);
    let e = checkpoint::export_weights(
        &path,
        &dir.join("bad.safetensors"),
        tch::Kind::Half,
        Some(12),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("zoom input 12"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A checkpoint whose stored crop rule is absurd (edited, or from elsewhere) is refused on
/// load, before any image is cut or resized by it.
#[test]
fn a_checkpoint_with_an_absurd_crop_rule_is_refused() {
    use dpvl_geometry::crop::CropRule;
    use dpvl_net::checkpoint;
    use dpvl_net::samples::BatchSize;
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models/ape.safetensors");
    let (meta, tensors) = checkpoint::load(&path).unwrap();
    let mut named: Vec<(String, tch::Tensor)> = tensors.into_iter().collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    let dir = std::env::temp_dir().join(format!("dpvl-crop-rule-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let with_size = |size: serde_json::Value| {
        let mut meta = meta.clone();
        meta.config["size"] = size;
        let out = dir.join("edited.safetensors");
        checkpoint::save(&out, &meta, &named).unwrap();
        Predictor::load(&out, Device::Cpu, Precision::Fp32)
    };
    let edit = |f: fn(&mut CropRule)| {
        let Ok(BatchSize::Zoom(mut rule)) = serde_json::from_value(meta.config["size"].clone())
        else {
            panic!("the shipped ape is a zoom-in model");
        };
        f(&mut rule);
        with_size(serde_json::to_value(BatchSize::Zoom(rule)).unwrap()).map(|_| ())
    };
    edit(|_| {}).expect("the unedited rule loads");
    // A window config that does not parse must not quietly become whole-image inference,
    // which a zoom-in network was never trained for.
    let e = with_size(serde_json::json!({"Zoom": "garbled"}))
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert!(e.contains("not readable") && e.contains("size"), "{e}");
    // A fixed-window checkpoint (no zoom-in) still loads, for whole-image inference.
    let fixed = with_size(serde_json::to_value(BatchSize::Fixed(128, 128)).unwrap()).unwrap();
    assert!(fixed.zoom.is_none());
    // A window side for a model that has no windows would be quietly ignored.
    let camera = fixed.training_camera().unwrap();
    let opts = PredictOptions {
        zoom_input: Some(128),
        ..Default::default()
    };
    let e = fixed
        .predict(&RgbImage::new(camera.width, camera.height), &camera, &opts)
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert!(e.contains("not trained on zoom-in"), "{e}");
    type Edit = fn(&mut CropRule);
    let absurd: [(&str, Edit); 3] = [
        ("locator scale", |r| r.locator_scale = 1e6),
        ("crop input", |r| r.input = 65536),
        ("crop input", |r| r.input = 0),
    ];
    for (what, f) in absurd {
        let e = edit(f).unwrap_err().to_string();
        assert!(
            e.contains("crop rule is not valid") && e.contains(what),
            "{e}"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A checkpoint whose metadata is absurd (edited, or torn in a way safetensors cannot see) is
/// refused on load with its file named, by predict and by export alike, rather than loading
/// and failing later as "PnP failed" or an error that names no file.
#[test]
fn a_checkpoint_with_absurd_metadata_is_refused_naming_the_file() {
    use dpvl_net::checkpoint::{self, Meta};
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models/ape.safetensors");
    let (meta, tensors) = checkpoint::load(&path).unwrap();
    let named: Vec<(String, tch::Tensor)> = tensors.into_iter().collect();
    let dir = std::env::temp_dir().join(format!("dpvl-bad-meta-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("edited.safetensors");
    type Edit = fn(&mut Meta);
    let absurd: [(&str, Edit); 9] = [
        ("zoom input 100", |m| m.zoom_input = Some(100)),
        ("8 keypoints", |m| {
            m.keypoints_3d.pop();
        }),
        ("keypoint", |m| m.keypoints_3d[3][1] = 1e308),
        ("keypoint", |m| m.keypoints_3d[0][0] = -1e9),
        ("diameter", |m| m.diameter = 0.0),
        ("camera", |m| m.camera_k = [0.0; 9]),
        ("image size 0x0", |m| m.image_size = (0, 0)),
        ("model box", |m| m.model_box = Some([[1.0; 3], [-1.0; 3]])),
        ("camera K", |m| m.camera_k[2] = 1e12),
    ];
    // As an editor would leave it: `checkpoint::save` itself refuses to write such metadata.
    let edit = |m: &Meta| {
        let mut all: Vec<(String, tch::Tensor)> = named
            .iter()
            .map(|(n, t)| (n.clone(), t.shallow_clone()))
            .collect();
        let json = serde_json::to_vec(m).unwrap();
        all.push(("__dpvl_meta__".to_string(), tch::Tensor::from_slice(&json)));
        tch::Tensor::write_safetensors(&all, &out).unwrap();
    };
    for (what, f) in absurd {
        let mut bad = meta.clone();
        f(&mut bad);
        let refused = checkpoint::save(&dir.join("saved.safetensors"), &bad, &named);
        assert!(
            refused.is_err_and(|e| e.to_string().contains(what)),
            "{what}"
        );
        edit(&bad);
        let e = Predictor::load(&out, Device::Cpu, Precision::Fp32)
            .map(|_| ())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("edited.safetensors") && e.contains(what),
            "{what}: {e}"
        );
        let e = checkpoint::export_weights(&out, &dir.join("w.safetensors"), tch::Kind::Half, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("edited.safetensors"), "{what}: {e}");
    }
    assert!(!dir.join("w.safetensors").exists(), "nothing was exported");
    // The unedited metadata still loads.
    checkpoint::save(&out, &meta, &named).unwrap();
    Predictor::load(&out, Device::Cpu, Precision::Fp32).expect("the intact file loads");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// An object whose left 60% is hidden, with keypoints that place it too far (pulled 6%
/// toward their centre, as an occluded object's votes are: docs/EXPERIMENTS.md, "Occlusion"):
/// the amodal head's whole silhouette brings it back to its distance, which the visible mask
/// alone does not.
#[test]
fn the_whole_silhouette_places_an_occluded_object_at_its_distance() {
    use dpvl::silhouette_depth::SilhouetteModel;
    let mut predictor = shipped_ape();
    predictor.silhouette_model = Some(SilhouetteModel::new(dpvl::assets::ape_mesh()));
    let camera = predictor.training_camera().unwrap();
    let image = RgbImage::new(camera.width, camera.height);
    let gt = poses()[0];
    let truth = Truth::new(&predictor, &camera, &gt);
    let w = camera.width as usize;
    let b = mask_box(&truth.mask, w).unwrap();
    let split = b[0] + 0.6 * (b[2] - b[0]);
    let n = truth.keypoints.len() as f64;
    let centre = truth
        .keypoints
        .iter()
        .fold(Vector3::zeros(), |s, k| s + Vector3::new(k.x, k.y, 0.0))
        / n;
    let far = Truth {
        mask: truth
            .mask
            .iter()
            .enumerate()
            .map(|(i, &m)| m && (i % w) as f64 + 0.5 >= split)
            .collect(),
        width: truth.width,
        height: truth.height,
        keypoints: truth
            .keypoints
            .iter()
            .map(|k| {
                Point2::new(
                    centre.x + 0.94 * (k.x - centre.x),
                    centre.y + 0.94 * (k.y - centre.y),
                )
            })
            .collect(),
    };
    // The head's whole mask: none, the truth, or a failed head's few pixels.
    #[derive(Clone, Copy, PartialEq)]
    enum Whole {
        None,
        Truth,
        Tiny,
    }
    let depth_error_percent = |with_whole: Whole, whole_mask_below: f64| {
        let opts = PredictOptions {
            whole_mask_below,
            ..Default::default()
        };
        let p = predictor
            .predict_with(&image, &camera, &opts, |input, view| {
                let mut o = far.outputs(input, view)?;
                o.whole = match with_whole {
                    Whole::None => None,
                    Whole::Truth => Some(truth.outputs(input, view)?.mask),
                    Whole::Tiny => Some((0..o.mask.len()).map(|i| i < 5).collect()),
                };
                Ok(o)
            })
            .unwrap();
        assert_eq!(p.whole_mask.is_some(), with_whole != Whole::None);
        let pose = p.estimate.expect("the occluded object is found").pose;
        100.0 * (pose.t.z - gt.t.z) / gt.t.z
    };
    let visible = depth_error_percent(Whole::None, f64::INFINITY);
    let whole = depth_error_percent(Whole::Truth, f64::INFINITY);
    // A whole mask smaller than the visible one is not judged by.
    assert_eq!(depth_error_percent(Whole::Tiny, f64::INFINITY), visible);
    eprintln!("depth error: {visible:+.2}% by the visible mask, {whole:+.2}% by the whole");
    // A threshold under the share that shows keeps the visible mask, one above it takes the
    // whole.
    let count = |m: &[bool]| m.iter().filter(|&&b| b).count() as f64;
    let shows = count(&far.mask) / count(&truth.mask);
    assert!((0.1..0.5).contains(&shows), "{shows}");
    assert_eq!(depth_error_percent(Whole::Truth, 0.8 * shows), visible);
    assert_eq!(depth_error_percent(Whole::Truth, 1.2 * shows), whole);
    assert!(
        whole.abs() < 1.0,
        "{whole:+.2}% off by the whole silhouette"
    );
    assert!(
        whole.abs() < 0.5 * visible.abs(),
        "{whole:+.2}% by the whole silhouette against {visible:+.2}% by the visible mask"
    );
}

/// An ensemble's field is the mean of its networks' fields, and its mask says "object" where
/// both do and "background" where both do (the mean of two probabilities lies between them);
/// a file of another object cannot join.
#[test]
fn an_ensemble_averages_its_networks() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models/ape.safetensors");
    let (meta, tensors) = dpvl_net::checkpoint::load(&path).unwrap();
    // A second network: the shipped one with its last 3x3 convolution scaled, so that it differs.
    let named: Vec<(String, tch::Tensor)> = tensors
        .into_iter()
        .map(|(n, t)| {
            let t = if n.starts_with("model.convraw.0.") {
                &t * 1.5
            } else {
                t
            };
            (n, t)
        })
        .collect();
    let dir = std::env::temp_dir().join(format!("dpvl-ensemble-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let other = dir.join("other.safetensors");
    dpvl_net::checkpoint::save(&other, &meta, &named).unwrap();
    let a = shipped_ape();
    let b = Predictor::load(&other, Device::Cpu, Precision::Fp32).unwrap();
    let mut both = shipped_ape();
    both.add_partner(&other, Device::Cpu, Precision::Fp32)
        .unwrap();
    assert_eq!(both.networks(), 2);
    let image = RgbImage::from_fn(128, 128, |x, y| {
        image::Rgb([(x * 2) as u8, (y * 2) as u8, ((x * y) % 256) as u8])
    });
    let (oa, ob, oab) = (
        a.network(&image).unwrap(),
        b.network(&image).unwrap(),
        both.network(&image).unwrap(),
    );
    let differ = oa
        .field
        .iter()
        .zip(&ob.field)
        .filter(|(x, y)| (*x - *y).abs() > 1e-3)
        .count();
    assert!(differ > oa.field.len() / 2, "the two networks must differ");
    for ((x, y), m) in oa.field.iter().zip(&ob.field).zip(&oab.field) {
        assert!(
            (m - (x + y) / 2.0).abs() < 1e-4,
            "{m} is not the mean of {x} and {y}"
        );
    }
    for ((x, y), m) in oa.mask.iter().zip(&ob.mask).zip(&oab.mask) {
        if x == y {
            assert_eq!(m, x);
        }
    }
    let driller =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models/driller.safetensors");
    let e = both
        .add_partner(&driller, Device::Cpu, Precision::Fp32)
        .unwrap_err()
        .to_string();
    assert!(e.contains("of one object"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A box given in place of the locator's (`PredictOptions::given_box`, as `eval --oracle-box`
/// gives the ground truth's) is where the window goes: with a locator that sees nothing, the
/// object is not found, and with its true box given it comes back at the true pose. A box
/// that is no box, or lies off the image, is an error naming it.
#[test]
fn a_given_box_stands_in_for_the_locator() {
    let predictor = shipped_ape();
    let camera = predictor.training_camera().unwrap();
    let image = RgbImage::new(camera.width, camera.height);
    for gt in poses() {
        let truth = Truth::new(&predictor, &camera, &gt);
        // Blind at the locator's scale, perfect in the zoomed windows.
        let blind = |input: &RgbImage, view: View| match view {
            View::Scaled { .. } => {
                let n = (input.width() * input.height()) as usize;
                Ok(NetworkOutputs::visible(vec![false; n], vec![0.0; 18 * n]))
            }
            _ => truth.outputs(input, view),
        };
        let missed = predictor
            .predict_with(&image, &camera, &PredictOptions::default(), blind)
            .unwrap();
        assert!(missed.estimate.is_err(), "the blind locator finds nothing");
        let (_, truth_box) = dpvl::predict::component_boxes(
            &truth.mask,
            camera.width as usize,
            camera.height as usize,
        )[0];
        let given = PredictOptions {
            given_box: Some(truth_box),
            ..Default::default()
        };
        let p = predictor
            .predict_with(&image, &camera, &given, blind)
            .unwrap();
        let pose = p.estimate.expect("found in the given box").pose;
        let (r, t) = (pose.rotation_error_deg(&gt), pose.translation_error(&gt));
        assert!(r < 1e-3 && t < 1e-3, "{r} deg, {t} mm off");
    }
    let w = camera.width as f64;
    for (b, want) in [
        ([10.0, 10.0, 10.0, 50.0], "is no box"),
        ([f64::NAN, 10.0, 40.0, 50.0], "is no box"),
        ([w + 5.0, 10.0, w + 50.0, 50.0], "outside the"),
        ([-90.0, -90.0, -10.0, -10.0], "outside the"),
    ] {
        let opts = PredictOptions {
            given_box: Some(b),
            ..Default::default()
        };
        let e = predictor
            .predict_with(&image, &camera, &opts, |_, _| unreachable!("never run"))
            .unwrap_err()
            .to_string();
        assert!(e.contains(want), "{b:?}: {e}");
    }
}
