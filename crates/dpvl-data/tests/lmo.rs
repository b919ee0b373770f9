//! The readers against the real LM-O development split.

use dpvl_data::bop::read_models_info;
use dpvl_data::testdata::lmo_dir;
use dpvl_data::{BopDataset, Mesh};
use std::path::Path;

#[test]
fn every_lmo_model_loads() {
    let Some(lmo) = lmo_dir() else { return };
    let info = read_models_info(&lmo.join("models/models_info.json")).unwrap();
    assert_eq!(
        info.keys().copied().collect::<Vec<_>>(),
        vec![1, 5, 6, 8, 9, 10, 11, 12]
    );
    for sub in ["models", "models_eval"] {
        for id in info.keys() {
            let m = Mesh::read_ply(&lmo.join(sub).join(format!("obj_{id:06}.ply"))).unwrap();
            assert!(m.vertices.len() > 1000 && !m.faces.is_empty());
            // The mesh's extent matches models_info's bounding box.
            let xs: Vec<f32> = m.vertices.iter().map(|v| v[0]).collect();
            let min_x = xs.iter().cloned().fold(f32::INFINITY, f32::min) as f64;
            assert!((min_x - info[id].min[0]).abs() < 1.0, "{sub} {id}: {min_x}");
        }
    }
    let ape = Mesh::read_ply(&lmo.join("models/obj_000001.ply")).unwrap();
    assert!(ape.normals.is_some() && ape.colors.is_some());
    // BOP's diameter is the largest vertex distance.
    assert!((ape.diameter() - info[&1].diameter).abs() < 0.5);
    assert!((ape.diameter() - ape.diameter_brute_force()).abs() < 1e-3);
    for id in [8, 11] {
        let m = Mesh::read_ply(&lmo.join(format!("models_eval/obj_{id:06}.ply"))).unwrap();
        assert!(
            (m.diameter() - m.diameter_brute_force()).abs() < 1e-3,
            "{id}"
        );
    }
    assert!(info[&10].is_symmetric() && info[&11].is_symmetric() && !info[&1].is_symmetric());
}

#[test]
fn the_lmo_split_reads_with_its_annotations() {
    let Some(lmo) = lmo_dir() else { return };
    let ds = BopDataset::open(&lmo).unwrap();
    assert_eq!(ds.scenes.len(), 1);
    assert_eq!(ds.image_size, Some((640, 480)));
    let scene = &ds.scenes[0];
    assert_eq!(scene.id, 2);
    assert_eq!(scene.images.len(), 50);
    let mut count = 0;
    for (s, im, _, gt) in ds.instances() {
        count += 1;
        assert!(ds.models_info.contains_key(&gt.obj_id));
        // LM-O's driller rotations are off SO(3) by up to 0.3% (det 1.0029); they are kept as is.
        assert!((gt.pose.r.determinant() - 1.0).abs() < 5e-3);
        assert!(gt.pose.t.z > 300.0);
        assert!(s.rgb_path(im.im_id).unwrap().is_file());
        assert_eq!(im.info.as_ref().unwrap().len(), im.instances.len());
        assert_eq!(ds.camera(im).unwrap().fx, 572.4114);
    }
    assert!(count > 200, "{count} instances");
    let img = dpvl_data::bop::read_rgb(&scene.rgb_path(3).unwrap()).unwrap();
    assert_eq!(img.dimensions(), (640, 480));
    // Opening the split folder or the scene folder gives the same scene.
    for p in [lmo.join("test"), lmo.join("test/000002")] {
        let d = BopDataset::open(&p).unwrap();
        assert_eq!(d.scenes[0].images, scene.images);
    }
}

fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        let to = dst.join(e.file_name());
        if e.path().is_dir() {
            copy_dir(&e.path(), &to);
        } else {
            std::fs::copy(e.path(), &to).unwrap();
            let mut perm = std::fs::metadata(&to).unwrap().permissions();
            #[allow(clippy::permissions_set_readonly_false)]
            perm.set_readonly(false);
            std::fs::set_permissions(&to, perm).unwrap();
        }
    }
}

fn check_root(root: &Path, needle: &str) {
    let e = BopDataset::open(root).unwrap_err().to_string();
    assert!(e.contains(needle), "expected '{needle}' in: {e}");
}

#[test]
fn broken_dataset_files_give_errors_that_name_them() {
    let Some(lmo) = lmo_dir() else { return };
    let tmp = std::env::temp_dir().join(format!("dpvl-bop-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(tmp.join("models")).unwrap();
    std::fs::copy(
        lmo.join("models/models_info.json"),
        tmp.join("models/models_info.json"),
    )
    .unwrap();
    copy_dir(&lmo.join("test/000002"), &tmp.join("test/000002"));
    let scene = tmp.join("test/000002");
    let original = std::fs::read_to_string(scene.join("scene_gt.json")).unwrap();

    let check = |file: &str, content: &str| {
        std::fs::write(scene.join(file), content).unwrap();
        let e = BopDataset::open(&tmp).unwrap_err().to_string();
        assert!(e.contains(file), "{file}: {e}");
    };
    check("scene_gt.json", &original[..original.len() / 2]);
    check(
        "scene_gt.json",
        "{\"3\": [{\"cam_R_m2c\": [1, 0], \"cam_t_m2c\": [0, 0, 1], \"obj_id\": 1}]}",
    );
    check("scene_gt.json", "{\"three\": []}");
    let one =
        "[{\"cam_R_m2c\": [1, 0, 0, 0, 1, 0, 0, 0, 1], \"cam_t_m2c\": [0, 0, 500], \"obj_id\": 1}]";
    let far = "[{\"cam_R_m2c\": [1, 0, 0, 0, 1, 0, 0, 0, 1], \"cam_t_m2c\": [0, 0, 1.7e308], \"obj_id\": 1}]";
    let check_says = |file: &str, content: &str, needle: &str| {
        std::fs::write(scene.join(file), content).unwrap();
        let e = BopDataset::open(&tmp).unwrap_err().to_string();
        assert!(e.contains(file) && e.contains(needle), "{file}: {e}");
    };
    // "3" and "003" name one image: the second would silently replace the first.
    check_says(
        "scene_gt.json",
        &format!("{{\"3\": {one}, \"003\": {one}}}"),
        "image 3 is given twice",
    );
    check_says(
        "scene_gt.json",
        &format!("{{\"3\": {far}}}"),
        "absurdly far",
    );
    // A key with leading zeros is that image, in the info file as in the others.
    let info = std::fs::read_to_string(scene.join("scene_gt_info.json")).unwrap();
    let info3: serde_json::Value = serde_json::from_str(&info).unwrap();
    let info3 = serde_json::json!({ "3": [info3["3"][0].clone()] });
    std::fs::write(scene.join("scene_gt_info.json"), info3.to_string()).unwrap();
    std::fs::write(scene.join("scene_gt.json"), format!("{{\"003\": {one}}}")).unwrap();
    let d = BopDataset::open(&tmp).unwrap();
    assert_eq!(d.scenes[0].images[&3].instances.len(), 1);
    assert_eq!(d.scenes[0].images[&3].info.as_ref().unwrap().len(), 1);
    std::fs::write(scene.join("scene_gt_info.json"), &info).unwrap();
    std::fs::write(scene.join("scene_gt.json"), &original).unwrap();
    let cams = std::fs::read_to_string(scene.join("scene_camera.json")).unwrap();
    check("scene_camera.json", "[1, 2, 3]");
    let cam3: serde_json::Value = serde_json::from_str(&cams).unwrap();
    check_says(
        "scene_camera.json",
        &serde_json::json!({ "3": cam3["3"].clone(), "03": cam3["3"].clone() }).to_string(),
        "image 3 is given twice",
    );
    std::fs::write(scene.join("scene_camera.json"), &cams).unwrap();
    check("scene_gt_info.json", "{}");
    std::fs::remove_file(scene.join("scene_gt_info.json")).unwrap();
    // Without the optional info file the dataset opens.
    assert!(BopDataset::open(&tmp).unwrap().scenes[0].images[&3]
        .info
        .is_none());
    std::fs::remove_file(scene.join("scene_camera.json")).unwrap();
    assert!(BopDataset::open(&tmp)
        .unwrap_err()
        .to_string()
        .contains("scene_camera.json"));
    std::fs::write(scene.join("scene_camera.json"), &cams).unwrap();
    // An image size whose pixel count would overflow.
    std::fs::write(
        tmp.join("camera.json"),
        r#"{"width": 65536, "height": 65536}"#,
    )
    .unwrap();
    check_root(&tmp, "camera.json");
    std::fs::remove_file(tmp.join("camera.json")).unwrap();
    // The same scene id twice (`2/` beside `000002/`) would mix two scenes' ground truth.
    std::fs::create_dir_all(tmp.join("test/2")).unwrap();
    for f in ["scene_gt.json", "scene_camera.json"] {
        std::fs::copy(scene.join(f), tmp.join("test/2").join(f)).unwrap();
    }
    check_root(&tmp, "two scene folders have the id 2");
    std::fs::remove_dir_all(tmp.join("test/2")).unwrap();
    let info_path = tmp.join("models/models_info.json");
    std::fs::write(
        &info_path,
        "{\"1\": {\"diameter\": 100}, \"01\": {\"diameter\": 200}}",
    )
    .unwrap();
    let e = BopDataset::open(&tmp).unwrap_err().to_string();
    assert!(e.contains("object 1 is given twice"), "{e}");
    std::fs::write(&info_path, "{\"1\": {\"diameter\": -3}}").unwrap();
    assert!(BopDataset::open(&tmp)
        .unwrap_err()
        .to_string()
        .contains("models_info.json"));
    std::fs::remove_file(tmp.join("models/models_info.json")).unwrap();
    assert!(BopDataset::open(&tmp)
        .unwrap_err()
        .to_string()
        .contains("models_info.json"));
    // A missing image and a grayscale one.
    let ds_scene = dpvl_data::Scene::open(&scene).unwrap();
    assert!(ds_scene
        .rgb_path(999_999)
        .unwrap_err()
        .to_string()
        .contains("999999"));
    let gray = tmp.join("gray.png");
    image::GrayImage::new(8, 8).save(&gray).unwrap();
    assert!(dpvl_data::bop::read_rgb(&gray)
        .unwrap_err()
        .to_string()
        .contains("RGB"));
    std::fs::write(tmp.join("junk.png"), b"\x89PNG garbage").unwrap();
    assert!(dpvl_data::bop::read_rgb(&tmp.join("junk.png")).is_err());
    // A corrupt real model: truncated binary PLY.
    let eval = std::fs::read(lmo.join("models_eval/obj_000001.ply")).unwrap();
    std::fs::write(tmp.join("cut.ply"), &eval[..eval.len() * 2 / 3]).unwrap();
    let e = Mesh::read_ply(&tmp.join("cut.ply"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("cut.ply") && e.contains("truncated"), "{e}");
    std::fs::remove_dir_all(&tmp).unwrap();
}
