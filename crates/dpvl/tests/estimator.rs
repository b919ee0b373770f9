//! The library API: `Estimator` gives what the CLI's predictor gives, passes its options on,
//! and answers unusable input with an error and a missing object with a reason.

mod common;

use dpvl::predict::{PredictOptions, Predictor};
use dpvl::{Camera, Device, Estimator, EstimatorOptions, PnpMode};
use dpvl_net::precision::{Precision, PrecisionChoice};

fn synthetic() -> (dpvl::image::RgbImage, Camera) {
    let dir = std::env::temp_dir().join(format!("dpvl-estimator-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let ds = common::procedural_ape_images(&dir, 1, 77);
    let (scene, im, _, _) = ds.instances().next().unwrap();
    let image = dpvl_data::bop::read_rgb(&scene.rgb_path(im.im_id).unwrap()).unwrap();
    let camera = Camera::from_k(&im.cam_k, image.width(), image.height()).unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
    (image, camera)
}

#[test]
fn the_estimator_gives_what_the_predictor_gives() {
    let (image, camera) = synthetic();
    for pnp in [PnpMode::Plain, PnpMode::Uncertainty] {
        let options = EstimatorOptions {
            pnp,
            precision: PrecisionChoice::Fixed(Precision::Fp32),
            ..Default::default()
        };
        let est = Estimator::with_options(dpvl::assets::SHIPPED_APE, Device::Cpu, options).unwrap();
        assert_eq!((est.object_id(), est.precision()), (1, Precision::Fp32));
        let predictor = Predictor::load(
            std::path::Path::new(dpvl::assets::SHIPPED_APE),
            Device::Cpu,
            Precision::Fp32,
        )
        .unwrap();
        let opts = PredictOptions {
            pnp,
            ..Default::default()
        };
        // The image is one the shipped model finds the ape in, so that the poses (and the
        // PnP mode behind them) are compared, not only two reasons.
        let want = predictor.predict(&image, &camera, &opts).unwrap().estimate;
        let want = want.expect("the shipped model finds the ape in this image");
        let got = est.explain(&image, &camera).unwrap().unwrap();
        assert_eq!(want.pose, got.pose, "{pnp:?}");
        assert_eq!(got.keypoints.len(), 9);
        assert!(got.timings.network_ms > 0.0);
        assert!(est.estimate(&image, &camera).unwrap().is_some());
    }
}

#[test]
fn bad_input_is_an_error_and_a_missing_object_a_reason() {
    let est = Estimator::load(dpvl::assets::SHIPPED_APE, Device::Cpu).unwrap();
    let camera = est.training_camera().unwrap();
    let small = dpvl::image::RgbImage::new(320, 240);
    let e = est.estimate(&small, &camera).unwrap_err().to_string();
    assert!(e.contains("320x240"), "{e}");
    // A flat grey image holds no ape.
    let grey = dpvl::image::RgbImage::from_pixel(640, 480, dpvl::image::Rgb([128, 128, 128]));
    assert!(est.estimate(&grey, &camera).unwrap().is_none());
    let reason = est.explain(&grey, &camera).unwrap().unwrap_err();
    assert!(reason.contains("not found"), "{reason}");
    assert!(Estimator::load("no/such/model.safetensors", Device::Cpu).is_err());
}
