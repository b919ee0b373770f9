//! The shipped ape model (`models/ape.safetensors`) as a user meets it: on freshly synthesised
//! held-out images (procedural backgrounds and upright views, as `dpvl demo` makes them, at a
//! seed no training saw) it must find the ape and place it. A regression guard for the whole
//! chain from the file on disk to the pose: weights, precision, locator, crop, voting, PnP.

mod common;

use dpvl::{Device, Estimator};
use dpvl_geometry::metrics::projection_2d;
use dpvl_geometry::{Camera, ModelPoints};

#[test]
fn the_shipped_ape_model_places_the_ape_on_held_out_images() {
    let dir = std::env::temp_dir().join(format!("dpvl-shipped-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mesh = dpvl::assets::ape_mesh();
    let ds = common::procedural_ape_images(&dir, 10, 4_000_037);
    let est = Estimator::load(dpvl::assets::SHIPPED_APE, Device::Cpu).unwrap();
    let points = ModelPoints::new(mesh.vertices_f64()).unwrap();
    let mut errors = vec![];
    for (scene, im, _, gt) in ds.instances() {
        let image = dpvl_data::bop::read_rgb(&scene.rgb_path(im.im_id).unwrap()).unwrap();
        let camera = Camera::from_k(&im.cam_k, image.width(), image.height()).unwrap();
        let e = match est.estimate(&image, &camera).unwrap() {
            Some(found) => projection_2d(&points, &found.pose, &gt.pose, &camera),
            None => f64::INFINITY,
        };
        errors.push(e);
    }
    std::fs::remove_dir_all(&dir).unwrap();
    errors.sort_by(f64::total_cmp);
    eprintln!("2D projection errors (px): {errors:.1?}");
    let within = |px: f64| errors.iter().filter(|&&e| e < px).count();
    assert_eq!(errors.len(), 10);
    // The aim is 9 of 10 within 5 px. On these upright views (the views it was last
    // trained on) the model gives 9 (2.2-3.8 px) and all 10 within 10 px, in fp32
    // (models/README.md has its numbers on 100 images): this guards what it reaches, with a
    // margin of two images (one within 10 px) for a CPU that runs it in bf16.
    assert!(
        within(5.0) >= 7 && within(10.0) >= 9,
        "{} within 5 px, {} within 10, {} within 20",
        within(5.0),
        within(10.0),
        within(20.0)
    );
}

/// `dpvl predict --checkpoint models/ape.safetensors --image I.png`, as README gives it: the
/// shipped file alone (no training camera file, no mesh) gives a pose JSON and an overlay.
#[test]
fn dpvl_predict_runs_on_the_shipped_model() {
    let dir = std::env::temp_dir().join(format!("dpvl-shipped-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let ds = common::procedural_ape_images(&dir, 1, 4_000_091);
    let image = ds.scenes[0].rgb_path(0).unwrap();
    let overlay = dir.join("overlay.png");
    let predict = |extra: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_dpvl"))
            .args([
                "predict",
                "--checkpoint",
                dpvl::assets::SHIPPED_APE,
                "--image",
            ])
            .arg(&image)
            .arg("--out")
            .arg(&overlay)
            .args(extra)
            .output()
            .unwrap()
    };
    let json = |out: &std::process::Output| -> serde_json::Value {
        serde_json::from_str(&common::ok(out)).unwrap()
    };
    let j = json(&predict(&[]));
    assert_eq!(j["obj_id"], 1);
    assert!(j["found"].is_boolean(), "{j}");
    assert!(overlay.is_file());
    // --box, a detector's box: the true one gives the ape, and the window goes there (the
    // located box is the zoomed mask's, near the given one); an empty corner finds nothing
    // (the half that fails if --box is ignored: the locator alone finds this ape). A box
    // reaching off the image's edge is still a box (and not read as a flag).
    let info = &ds.scenes[0].images[&0].info.as_ref().unwrap()[0];
    let [x, y, w, h] = info.bbox_visib.map(|v| v as f64);
    let truth = [x, y, x + w + 1.0, y + h + 1.0]; // BOP's w: the last pixel less the first
    let with_box = |b: &str| predict(&["--box", b]);
    let j = json(&with_box(&format!(
        "{},{},{},{}",
        truth[0], truth[1], truth[2], truth[3]
    )));
    assert_eq!(j["found"], true, "{j}");
    let located: [f64; 4] = serde_json::from_value(j["located"].clone()).unwrap();
    let iou = dpvl_geometry::crop::box_iou(&located, &truth);
    assert!(iou > 0.7, "located {located:?}, truth {truth:?}");
    let j = json(&with_box("0,0,24,24"));
    assert_eq!(j["found"], false, "{j}");
    common::ok(&with_box("-5,-5,24,24"));
    // Not a box, or not in the image: a clear error (a usage error before anything runs).
    let out = with_box("1,2,3");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("expected 4 numbers"));
    common::fails_cleanly(&with_box("700,10,800,60"), "outside the 640x480 image");
    // The ape's mesh in metres as --model: a warning names it (the ape's own mesh gives none).
    let mut metres = dpvl::assets::ape_mesh();
    for v in &mut metres.vertices {
        for c in v.iter_mut() {
            *c *= 1e-3;
        }
    }
    let (in_metres, in_mm) = (dir.join("ape_m.ply"), dir.join("ape_mm.ply"));
    metres.write_ply(&in_metres).unwrap();
    dpvl::assets::ape_mesh().write_ply(&in_mm).unwrap();
    let warned = |model: &std::path::Path| {
        let o = predict(&["--model", model.to_str().unwrap()]);
        common::ok(&o);
        String::from_utf8_lossy(&o.stderr).contains("not in millimetres")
    };
    assert!(warned(&in_metres));
    assert!(!warned(&in_mm));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `dpvl eval --json` of the shipped ape on `data` into `out`, with `extra` flags.
fn eval_shipped_ape(
    data: &std::path::Path,
    out: &std::path::Path,
    extra: &[&str],
) -> std::process::Output {
    let mut args = vec![
        "eval",
        "--checkpoint",
        dpvl::assets::SHIPPED_APE,
        "--json",
        "--dataset",
        data.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    common::dpvl(&args)
}

/// `dpvl eval --checkpoint` over a dataset with a corrupt image, a missing one and one of another
/// size than its camera: the run goes on, each counts as a miss (so it does not flatter the score) and is named in the report; when no
/// image can be read, the run fails with a clear error instead of printing a 0% table.
#[test]
fn eval_scores_an_unreadable_image_as_a_miss() {
    let dir = std::env::temp_dir().join(format!("dpvl-shipped-corrupt-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let data = dir.join("data");
    let ds = common::procedural_ape_images(&data, 4, 4_000_101);
    let corrupt = ds.scenes[0].rgb_path(1).unwrap();
    std::fs::write(&corrupt, b"not a png").unwrap();
    // And one image the annotations name but the disk lacks.
    let missing = ds.scenes[0].rgb_path(2).unwrap();
    std::fs::remove_file(&missing).unwrap();
    // And one that decodes but is not the 640x480 that the dataset's camera.json says.
    let small = ds.scenes[0].rgb_path(3).unwrap();
    image::RgbImage::new(320, 240).save(&small).unwrap();
    let eval = |out: &str| eval_shipped_ape(&data, &dir.join(out), &[]);
    let stdout = common::ok(&eval("eval"));
    let j: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(j["images"], 4, "{j}");
    let unreadable = j["unreadable"].as_array().unwrap();
    assert_eq!(unreadable.len(), 3, "{j}");
    for (said, file) in unreadable.iter().zip([&corrupt, &missing, &small]) {
        let name = file.file_name().unwrap().to_str().unwrap();
        assert!(said.as_str().unwrap().contains(name), "{j}");
    }
    assert!(unreadable[1].as_str().unwrap().contains("not found"), "{j}");
    assert!(unreadable[2].as_str().unwrap().contains("320x240"), "{j}");
    let (estimates, not_found) = (
        j["estimates"].as_u64().unwrap(),
        j["not_found"].as_u64().unwrap(),
    );
    assert!(not_found >= 3 && estimates + not_found == 4, "{j}");
    std::fs::write(ds.scenes[0].rgb_path(0).unwrap(), b"").unwrap();
    common::fails_cleanly(&eval("eval_none"), "none of its 4 images");
    // A rerun into eval's own folder may replace its files (checked before any image is
    // read); a folder holding the user's own report.json is refused, and the file is kept.
    common::fails_cleanly(&eval("eval"), "none of its 4 images");
    let theirs = dir.join("mine");
    std::fs::create_dir_all(&theirs).unwrap();
    std::fs::write(theirs.join("report.json"), "{\"my\": \"report\"}").unwrap();
    common::fails_cleanly(&eval("mine"), "was not written by dpvl eval");
    assert_eq!(
        std::fs::read_to_string(theirs.join("report.json")).unwrap(),
        "{\"my\": \"report\"}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A camera that scoring cannot use (cam_K with zero focal lengths) is refused before any image
/// is predicted and before `--out` is claimed: the final scoring needs it, and found it only
/// after every image (and again on every `--resume`).
#[test]
fn eval_refuses_a_bad_camera_before_predicting() {
    let dir = common::tmp("eval-bad-camera");
    let data = dir.join("data");
    let ds = common::procedural_ape_images(&data, 2, 4_000_121);
    let cams_path = ds.scenes[0].dir.join("scene_camera.json");
    let mut cams: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&cams_path).unwrap()).unwrap();
    cams["1"]["cam_K"] = serde_json::json!([0, 0, 320, 0, 0, 240, 0, 0, 1]);
    std::fs::write(&cams_path, cams.to_string()).unwrap();
    let out = dir.join("eval");
    let o = eval_shipped_ape(&data, &out, &[]);
    common::fails_cleanly(&o, "scene 0 image 1: scoring needs its cam_K");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !err.contains("scored as not found"),
        "predicted first: {err}"
    );
    assert!(!out.exists(), "--out claimed before the refusal");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// What else only the final scoring read is checked before any image is predicted and before
/// `--out` is claimed: a scoring mesh (`models_eval/`, which BOP scores with) that does not
/// parse, and a second checkpoint for an object that no image of the dataset shows.
#[test]
fn eval_refuses_a_bad_mesh_or_an_unseen_object_before_predicting() {
    let dir = common::tmp("eval-bad-mesh");
    let data = dir.join("data");
    common::procedural_ape_images(&data, 2, 4_000_131);
    // The dataset knows object 8 (its models_info entry and mesh, as LM-O's do) but no image
    // shows it, so only the final scoring would have found it wanting.
    let info_path = data.join("models/models_info.json");
    let mut info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
    info["8"] = info["1"].clone();
    std::fs::write(&info_path, info.to_string()).unwrap();
    std::fs::copy(
        data.join("models/obj_000001.ply"),
        data.join("models/obj_000008.ply"),
    )
    .unwrap();
    let out = dir.join("eval");
    let refused = |extra: &[&str], why: &str| {
        let o = eval_shipped_ape(&data, &out, extra);
        common::fails_cleanly(&o, why);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !err.contains("scored as not found"),
            "predicted first: {err}"
        );
        assert!(!out.exists(), "--out claimed before the refusal");
    };
    refused(
        &["--checkpoint", dpvl::assets::SHIPPED_DRILLER],
        "no image shows object(s) [8]",
    );
    std::fs::create_dir_all(data.join("models_eval")).unwrap();
    std::fs::write(
        data.join("models_eval/obj_000001.ply"),
        b"ply\nnot a mesh\n",
    )
    .unwrap();
    refused(&[], "scoring needs this mesh");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `dpvl eval --resume` after a SIGKILL: the images scored before the kill are not run again
/// (they are made unreadable on disk first, so running them again would score them as
/// misses), a record the kill cut short is dropped, and the scores, diagnostics and poses are
/// those of a run that was never stopped. A resume with other settings is refused, and the
/// journal is kept.
#[test]
fn a_killed_eval_resumes_where_it_stopped() {
    use std::process::{Command, Stdio};
    let dir = common::tmp("eval-resume");
    let data = dir.join("data");
    let ds = common::procedural_ape_images(&data, 6, 4_000_111);
    let args = |out: &str, extra: &[&str]| -> Vec<String> {
        let base = [
            "eval",
            "--checkpoint",
            dpvl::assets::SHIPPED_APE,
            "--dataset",
            data.to_str().unwrap(),
            "--overlays",
            "2",
            "--json",
            "--out",
        ];
        let out = dir.join(out);
        let mut v: Vec<String> = base.iter().map(|s| s.to_string()).collect();
        v.push(out.to_str().unwrap().into());
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    };
    let run = |out: &str, extra: &[&str]| {
        let a = args(out, extra);
        common::dpvl(&a.iter().map(String::as_str).collect::<Vec<_>>())
    };
    let whole: serde_json::Value = serde_json::from_str(&common::ok(&run("whole", &[]))).unwrap();
    assert_eq!(whole["images"], 6, "{whole}");

    // The same run, killed once two images are in its journal.
    let journal = dir.join("killed").join("progress.jsonl");
    let records = || -> Vec<serde_json::Value> {
        let text = std::fs::read_to_string(&journal).unwrap_or_default();
        text.lines()
            .skip(1)
            .filter_map(|l| serde_json::from_str(l).ok())
            .collect()
    };
    let mut child = Command::new(env!("CARGO_BIN_EXE_dpvl"))
        .args(args("killed", &[]))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    while records().len() < 2 {
        assert!(
            child.try_wait().unwrap().is_none(),
            "eval ended before it could be killed"
        );
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let done = records();
    assert!((2..6).contains(&done.len()), "{} scored", done.len());
    assert!(!dir.join("killed").join("results.csv").exists());
    // An image the killed run could not read (say, half copied then), whole now: tried again.
    let next = (0..6u64)
        .find(|i| done.iter().all(|r| r["im_id"] != *i))
        .unwrap();
    let mut unread = done[0].clone();
    unread["im_id"] = next.into();
    unread["unreadable"] = "half copied".into();
    // And a kill in the middle of a record's write.
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(&journal)
        .unwrap();
    std::io::Write::write_all(&mut f, format!("{unread}\n").as_bytes()).unwrap();
    std::io::Write::write_all(&mut f, b"{\"scene_id\":0,\"im_").unwrap();
    drop(f);
    for r in &done {
        let im = r["im_id"].as_u64().unwrap() as u32;
        std::fs::write(ds.scenes[0].rgb_path(im).unwrap(), b"not a png").unwrap();
    }

    // Other settings: refused, the journal as it was; and so is a rerun that would start
    // afresh over the stopped run's journal.
    let before = std::fs::read(&journal).unwrap();
    common::fails_cleanly(&run("killed", &[]), "pass --resume to go on from it");
    assert_eq!(std::fs::read(&journal).unwrap(), before);
    common::fails_cleanly(
        &run("killed", &["--resume", "--pnp", "uncertainty"]),
        "other settings (options, pnp)",
    );
    assert_eq!(std::fs::read(&journal).unwrap(), before);
    // Another build of the binary (here a copy: another file, written later) is another run.
    let other = dir.join("dpvl-rebuilt");
    std::fs::copy(env!("CARGO_BIN_EXE_dpvl"), &other).unwrap();
    let o = Command::new(&other)
        .args(args("killed", &["--resume"]))
        .output()
        .unwrap();
    common::fails_cleanly(&o, "other settings (binary)");
    assert_eq!(std::fs::read(&journal).unwrap(), before);
    std::fs::remove_file(&other).unwrap();
    // Ground truth written anew since (here only its time: a set made again in its place)
    // would have the old estimates scored against the new poses.
    let gt = ds.scenes[0].dir.join("scene_gt.json");
    let gt_file = std::fs::File::options().write(true).open(&gt).unwrap();
    let was = gt_file.metadata().unwrap().modified().unwrap();
    gt_file
        .set_modified(was + std::time::Duration::from_secs(60))
        .unwrap();
    common::fails_cleanly(
        &run("killed", &["--resume"]),
        "other settings (annotations)",
    );
    assert_eq!(std::fs::read(&journal).unwrap(), before);
    gt_file.set_modified(was).unwrap();

    let resumed: serde_json::Value =
        serde_json::from_str(&common::ok(&run("killed", &["--resume"]))).unwrap();
    assert_eq!(resumed["unreadable"], serde_json::json!([]), "{resumed}");
    for key in [
        "images",
        "estimates",
        "not_found",
        "report",
        "diagnostics",
        "locator_checks",
    ] {
        assert_eq!(resumed[key], whole[key], "{key}");
    }
    // The same poses, image by image (the last field, the time, differs between runs).
    let poses = |out: &str| -> Vec<String> {
        let csv = std::fs::read_to_string(dir.join(out).join("results.csv")).unwrap();
        csv.lines()
            .map(|l| l.rsplit_once(',').unwrap().0.to_string())
            .collect()
    };
    assert_eq!(poses("killed"), poses("whole"));
    let scored = records()
        .into_iter()
        .filter(|r| r["unreadable"].is_null())
        .count();
    assert_eq!(scored, 6, "the journal holds every image once");
    // Finished, its folder may be scored afresh without --resume.
    common::ok(&run("killed", &[]));

    // Killed before its header was whole: nothing scored, so it starts fresh.
    std::fs::write(&journal, b"{\"dpvl_jou").unwrap();
    let fresh: serde_json::Value =
        serde_json::from_str(&common::ok(&run("killed", &["--resume"]))).unwrap();
    // Every image scored again: the ones corrupted above are now unreadable.
    assert_eq!(fresh["images"], 6, "{fresh}");
    assert_eq!(fresh["unreadable"].as_array().unwrap().len(), done.len());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The shipped driller (`models/driller.safetensors`) is what models/README.md says it is:
/// the LM-O driller's weights in fp16, a zoom-in model trained on 128-pixel windows (its last
/// piece of training), predicting at that side with no flag.
#[test]
fn the_shipped_driller_is_an_fp16_zoom_in_model_at_128() {
    use dpvl::predict::Predictor;
    use dpvl_net::{checkpoint, precision::Precision};
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../models/driller.safetensors"
    );
    let (meta, tensors) = checkpoint::load(std::path::Path::new(path)).unwrap();
    assert_eq!(meta.obj_id, 8);
    assert!(common::floats_are_fp16(&tensors), "fp16 weights");
    assert!(
        !tensors.keys().any(|n| n.starts_with("adam.")),
        "no optimiser state"
    );
    assert_eq!(meta.trained_zoom_input(), Some(128));
    assert_eq!(meta.zoom_input, None, "it predicts at its training side");
    let p = Predictor::load(std::path::Path::new(path), Device::Cpu, Precision::Fp32).unwrap();
    assert_eq!(p.zoom.map(|r| r.input), Some(128));
}

/// `eval --oracle-box --zoom-refinements 0`: each image's window is the ground truth's visible
/// box, so the box the locator check reports is that box exactly (IoU 1 with the truth, which
/// the locator's own box is not); a corrupt box is a warning and the locator, not an abort;
/// and the flag with --no-zoom is a usage error.
#[test]
fn eval_with_the_oracle_box_looks_where_the_truth_is() {
    let dir = std::env::temp_dir().join(format!("dpvl-oracle-box-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let data = dir.join("data");
    let ds = common::procedural_ape_images(&data, 3, 4_000_117);
    let eval = |out: &str, extra: &[&str]| eval_shipped_ape(&data, &dir.join(out), extra);
    let ious = |j: &serde_json::Value| -> Vec<f64> {
        j["locator_checks"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c["best_iou"].as_f64().unwrap())
            .collect()
    };
    let own: serde_json::Value = serde_json::from_str(&common::ok(&eval("own", &[]))).unwrap();
    let oracle: serde_json::Value = serde_json::from_str(&common::ok(&eval(
        "oracle",
        &["--oracle-box", "--zoom-refinements", "0"],
    )))
    .unwrap();
    assert_eq!(ious(&oracle), vec![1.0; 3], "{oracle}");
    assert!(ious(&own).iter().any(|&i| i < 1.0), "{own}");
    // A corrupt visible box in one image: that image falls back on the locator.
    let info_path = ds.scenes[0].dir.join("scene_gt_info.json");
    let mut info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
    info["1"][0]["bbox_visib"] = serde_json::json!([5000, 5000, 10, 10]);
    std::fs::write(&info_path, info.to_string()).unwrap();
    let o = eval("corrupt", &["--oracle-box"]);
    let j: serde_json::Value = serde_json::from_str(&common::ok(&o)).unwrap();
    assert_eq!(j["images"], 3, "{j}");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("image 1: scene_gt_info.json's bbox_visib"),
        "{err}"
    );
    let o = eval("whole", &["--oracle-box", "--no-zoom"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("cannot be used with"));
    // A model that runs on the whole image has no locator for the box to replace: the shipped
    // weights marked as trained on fixed 128x128 inputs are refused, not run without the box.
    let (mut meta, tensors) =
        dpvl_net::checkpoint::load(dpvl::assets::SHIPPED_APE.as_ref()).unwrap();
    meta.config["size"] =
        serde_json::to_value(dpvl_net::samples::BatchSize::Fixed(128, 128)).unwrap();
    let mut named: Vec<(String, tch::Tensor)> = tensors.into_iter().collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    let fixed = dir.join("fixed.safetensors");
    dpvl_net::checkpoint::save(&fixed, &meta, &named).unwrap();
    let fixed = fixed.to_str().unwrap();
    let o = common::dpvl(&[
        "eval",
        "--checkpoint",
        fixed,
        "--dataset",
        data.to_str().unwrap(),
        "--out",
        dir.join("fixed_out").to_str().unwrap(),
        "--oracle-box",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("runs on the whole image"),
        "{err}"
    );
    assert!(
        !dir.join("fixed_out").exists(),
        "written before the refusal"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
