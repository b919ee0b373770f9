//! The whole pipeline as a user runs it, on a tiny model trained here in seconds: `predict`
//! gives a pose or an explicit "not found" (never a panic or a made-up pose), batch predict
//! writes one JSON per image, `eval --checkpoint` agrees with `eval --results` on the CSV it
//! wrote, bad inputs are refused clearly, and `demo` runs end to end.

mod common;
use common::{dpvl, fails_cleanly, ok, tmp, APE};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// A training set, a held-out set of 3 images, and a checkpoint after 3 steps.
struct Fixture {
    test: PathBuf,
    checkpoint: PathBuf,
    dir: PathBuf,
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = tmp("pipeline");
        let (train, test, run) = (dir.join("train"), dir.join("test"), dir.join("run"));
        for (out, count, seed) in [(&train, "6", "1"), (&test, "3", "2")] {
            ok(&dpvl(&[
                "synth",
                "--model",
                APE,
                "--out",
                s(out),
                "--count",
                count,
                "--seed",
                seed,
            ]));
        }
        ok(&dpvl(&[
            "train",
            "--data",
            s(&train),
            "--object",
            "1",
            "--out",
            s(&run),
            "--size",
            "64x64",
            "--batch",
            "2",
            "--max-steps",
            "3",
        ]));
        Fixture {
            test: test.join("train/000000"),
            checkpoint: run.join("checkpoint.safetensors"),
            dir,
        }
    })
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn json(stdout: &str) -> Value {
    serde_json::from_str(stdout).unwrap_or_else(|e| panic!("{e}: {stdout}"))
}

/// A found pose is a rotation and a translation in front of the camera; a missing one has a
/// reason and no pose at all.
fn check_prediction(j: &Value) {
    assert_eq!(j["obj_id"], 1);
    if j["found"].as_bool().unwrap() {
        let r: Vec<f64> = serde_json::from_value(j["R"].clone()).unwrap();
        let t: Vec<f64> = serde_json::from_value(j["t"].clone()).unwrap();
        let m = nalgebra::Matrix3::from_row_slice(&r);
        assert!((m.transpose() * m - nalgebra::Matrix3::identity()).norm() < 1e-6);
        assert!((m.determinant() - 1.0).abs() < 1e-6);
        assert!(t[2] > 0.0 && t.iter().all(|v| v.is_finite()));
        assert_eq!(j["keypoints"].as_array().unwrap().len(), 9);
        let score = j["score"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&score));
    } else {
        assert!(j["reason"].as_str().unwrap().contains("not found"), "{j}");
        assert!(j.get("R").is_none() && j.get("t").is_none(), "{j}");
    }
    for k in ["network_ms", "voting_ms", "pnp_ms"] {
        assert!(j["timings_ms"][k].as_f64().unwrap() >= 0.0);
    }
}

#[test]
fn predict_gives_a_pose_or_not_found_and_an_overlay() {
    let f = fixture();
    let image = f.test.join("rgb/000000.png");
    let gt = f.dir.join("gt.json");
    let scene: Value =
        serde_json::from_str(&std::fs::read_to_string(f.test.join("scene_gt.json")).unwrap())
            .unwrap();
    std::fs::write(&gt, scene["0"][0].to_string()).unwrap();
    let overlay = f.dir.join("overlay.png");
    for pnp in ["plain", "uncertainty"] {
        let out = ok(&dpvl(&[
            "predict",
            "--checkpoint",
            s(&f.checkpoint),
            "--image",
            s(&image),
            "--gt",
            s(&gt),
            "--out",
            s(&overlay),
            "--pnp",
            pnp,
        ]));
        let j = json(&out);
        check_prediction(&j);
        if j["found"].as_bool().unwrap() {
            assert!(j["gt_errors"]["rotation_deg"].as_f64().unwrap() >= 0.0);
        }
        let img = image::open(&overlay).unwrap();
        assert_eq!((img.width(), img.height()), (640, 480));
    }
    // Too few object pixels: "not found", exit 0, and no pose.
    let out = ok(&dpvl(&[
        "predict",
        "--checkpoint",
        s(&f.checkpoint),
        "--image",
        s(&image),
        "--out",
        s(&overlay),
        "--min-foreground",
        "100000000",
    ]));
    let j = json(&out);
    assert_eq!(j["found"], false);
    check_prediction(&j);
}

#[test]
fn batch_predict_writes_one_json_per_image_and_a_summary() {
    let f = fixture();
    let out = f.dir.join("batch");
    let images = f.dir.join("batch_in");
    std::fs::create_dir_all(&images).unwrap();
    for i in 0..2 {
        let name = format!("{i:06}.png");
        std::fs::copy(f.test.join("rgb").join(&name), images.join(&name)).unwrap();
    }
    let predict = |images: &Path, out: &Path| {
        dpvl(&[
            "predict",
            "--checkpoint",
            s(&f.checkpoint),
            "--images",
            s(images),
            "--out",
            s(out),
        ])
    };
    // One unreadable file does not stop the others.
    std::fs::write(images.join("broken.png"), b"not a png").unwrap();
    let stdout = ok(&predict(&images, &out));
    assert!(stdout.contains("3 images"), "{stdout}");
    for i in 0..2 {
        let j: Value = serde_json::from_str(
            &std::fs::read_to_string(out.join(format!("{i:06}.json"))).unwrap(),
        )
        .unwrap();
        check_prediction(&j);
        assert!(out.join(format!("{i:06}_overlay.png")).is_file());
    }
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["images"], 3);
    assert_eq!(
        summary["found"].as_u64().unwrap() + summary["not_found"].as_u64().unwrap(),
        2
    );
    assert_eq!(summary["failed"].as_array().unwrap().len(), 1);
    // The images' own folder as --out is refused before anything is written there: a rerun
    // would take its overlays for images (and refuse to write over them).
    let before = std::fs::read_dir(&images).unwrap().count();
    fails_cleanly(
        &predict(&images, &images.join(".")),
        "is the --images folder",
    );
    assert_eq!(std::fs::read_dir(&images).unwrap().count(), before);
    // A folder of nothing but broken images is a failure (exit 1), its summary still written.
    let broken = f.dir.join("batch_broken");
    std::fs::create_dir_all(&broken).unwrap();
    std::fs::write(broken.join("a.png"), b"not a png").unwrap();
    let out = f.dir.join("batch_broken_out");
    fails_cleanly(&predict(&broken, &out), "none of the 1 images");
    assert!(out.join("summary.json").is_file());
}

#[test]
fn eval_with_a_checkpoint_agrees_with_eval_of_its_csv() {
    let f = fixture();
    let out = f.dir.join("eval");
    let direct = json(&ok(&dpvl(&[
        "eval",
        "--checkpoint",
        s(&f.checkpoint),
        "--dataset",
        s(&f.test),
        "--out",
        s(&out),
        "--overlays",
        "2",
        "--json",
    ])));
    let csv = out.join("results.csv");
    let again = json(&ok(&dpvl(&[
        "eval",
        "--results",
        s(&csv),
        "--dataset",
        s(&f.test),
        "--json",
    ])));
    assert_eq!(direct["report"]["objects"], again["objects"]);
    assert_eq!(direct["report"]["instances"], again["instances"]);
    assert_eq!(direct["images"], 3);
    let estimates = direct["estimates"].as_u64().unwrap();
    let csv_rows = std::fs::read_to_string(&csv).unwrap().lines().count() as u64 - 1;
    assert_eq!(estimates, csv_rows);
    assert_eq!(estimates + direct["not_found"].as_u64().unwrap(), 3);
    assert!(out.join("table.txt").is_file() && out.join("report.json").is_file());
    assert_eq!(std::fs::read_dir(out.join("overlays")).unwrap().count(), 2);
}

/// The results CSV without its time column (which no two runs share).
fn poses_of(csv: &Path) -> Vec<String> {
    std::fs::read_to_string(csv)
        .unwrap()
        .lines()
        .map(|l| l.rsplit_once(',').unwrap().0.to_string())
        .collect()
}

#[test]
fn both_pnp_modes_from_one_pass_give_each_mode_s_own_results() {
    let f = fixture();
    let (both, alone) = (f.dir.join("eval_both"), f.dir.join("eval_uncertainty"));
    let run = |out: &Path, extra: &[&str]| {
        let mut a = vec![
            "eval",
            "--checkpoint",
            s(&f.checkpoint),
            "--dataset",
            s(&f.test),
            "--overlays",
            "0",
            "--out",
            s(out),
        ];
        a.extend_from_slice(extra);
        ok(&dpvl(&a))
    };
    let text = run(&both, &["--both-pnp"]);
    assert!(text.contains("the same votes, uncertainty PnP"), "{text}");
    run(&alone, &["--pnp", "uncertainty"]);
    let other = both.join("pnp_uncertainty");
    assert!(other.join("table.txt").is_file());
    let report = |d: &Path| -> Value {
        serde_json::from_str(&std::fs::read_to_string(d.join("report.json")).unwrap()).unwrap()
    };
    assert_eq!(report(&both)["pnp"], "plain");
    assert_eq!(report(&other)["pnp"], "uncertainty");
    // The same images, counted the same way (a tiny model may find no pose at all; the
    // poses themselves are checked against a separate solve in predict_oracle.rs).
    assert_eq!(report(&other)["images"], report(&alone)["images"]);
    assert_eq!(report(&other)["not_found"], report(&alone)["not_found"]);
    assert_eq!(
        poses_of(&other.join("results.csv")),
        poses_of(&alone.join("results.csv"))
    );
}

#[test]
fn bad_inputs_are_refused_clearly() {
    let f = fixture();
    let image = f.test.join("rgb/000000.png");
    let rgb = image::open(&image).unwrap().to_rgb8();
    let small = f.dir.join("small.png");
    image::imageops::crop_imm(&rgb, 0, 0, 320, 240)
        .to_image()
        .save(&small)
        .unwrap();
    let grey = f.dir.join("grey.png");
    image::DynamicImage::ImageRgb8(rgb)
        .to_luma8()
        .save(&grey)
        .unwrap();
    let ck = s(&f.checkpoint);
    let run = |extra: &[&str]| {
        let mut a = vec!["predict", "--checkpoint", ck];
        a.extend_from_slice(extra);
        dpvl(&a)
    };
    fails_cleanly(&run(&["--image", s(&small)]), "camera is for 640x480");
    fails_cleanly(&run(&["--image", s(&grey)]), "expected an 8-bit RGB image");
    fails_cleanly(
        &run(&["--image", s(&image), "--camera", "/no/such/camera.json"]),
        "cannot read the camera file",
    );
    fails_cleanly(
        &run(&["--image", "/no/such/image.png"]),
        "cannot open image",
    );
    // A camera for another size than the image.
    let cam = f.dir.join("cam.json");
    std::fs::write(
        &cam,
        r#"{"fx": 572.4, "fy": 573.6, "cx": 325.3, "cy": 242.0, "width": 320, "height": 240}"#,
    )
    .unwrap();
    fails_cleanly(
        &run(&["--image", s(&image), "--camera", s(&cam)]),
        "000000.png is 640x480, but the camera",
    );
    // The small image with a camera of its size is fine.
    let j = json(&ok(&run(&["--image", s(&small), "--camera", s(&cam)])));
    check_prediction(&j);
    // A corrupt checkpoint.
    let bad = f.dir.join("bad.safetensors");
    std::fs::write(&bad, b"garbage").unwrap();
    fails_cleanly(
        &dpvl(&["predict", "--checkpoint", s(&bad), "--image", s(&image)]),
        "bad.safetensors",
    );
    fails_cleanly(&run(&[]), "either --image");
}

#[test]
fn the_demo_runs_end_to_end_and_writes_its_report() {
    let out = tmp("demo");
    let stdout = ok(&dpvl(&[
        "demo",
        "--out",
        s(&out),
        // A step budget bounds the run; the minutes are only a generous guard, so that a
        // loaded 2-core machine cannot fail the test.
        "--train-minutes",
        "60",
        "--train-images",
        "6",
        "--test-images",
        "6",
        "--max-steps",
        "2",
    ]));
    assert!(stdout.contains("held-out synthetic ADD(-S)"), "{stdout}");
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(report.contains("| ape | plain | 6 |"), "{report}");
    assert!(report.contains("| ape | uncertainty | 6 |"), "{report}");
    // The held-out images show the views the shipped model was trained for: every camera
    // above the ape (from the whole sphere, all six would be by chance once in 64 runs).
    let target = dpvl_render::compose::SceneObject::new(1, dpvl::assets::ape_mesh()).unwrap();
    let test = dpvl_data::BopDataset::open(&out.join("data/test")).unwrap();
    for (_, im, _, gt) in test.instances().filter(|i| i.3.obj_id == 1) {
        let camera_in_model = gt.pose.inverse().t - target.centre;
        assert!(
            camera_in_model.z >= -1e-6,
            "image {}: a view from below",
            im.im_id
        );
    }
    assert!(stdout.contains("models/ape.safetensors"), "{stdout}");
    assert!(report.contains("run/curves.png") && out.join("run/curves.png").is_file());
    assert!(
        report.contains("dpvl fit --model"),
        "the way to one's own object"
    );
    assert!(out.join("eval/results.csv").is_file());
    // A rerun of the smallest demo into `out`, with `extra` flags.
    let small_rerun = |extra: &[&str]| {
        let mut args = vec!["demo", "--out", s(&out), "--train-minutes", "60"];
        args.extend([
            "--train-images",
            "2",
            "--test-images",
            "1",
            "--max-steps",
            "1",
        ]);
        args.extend_from_slice(extra);
        dpvl(&args)
    };
    // A rerun clears its own folder; a foreign folder is refused. The largest seed guards
    // the held-out set's seed, which is derived from it (an overflow panics in this build).
    ok(&small_rerun(&["--seed", "18446744073709551615"]));
    let foreign = tmp("foreign");
    std::fs::write(foreign.join("keep.txt"), "mine").unwrap();
    fails_cleanly(
        &dpvl(&["demo", "--out", s(&foreign), "--train-minutes", "3"]),
        "was not made by `dpvl demo`",
    );
    assert!(foreign.join("keep.txt").is_file());
    // A model inside the folder the demo clears (its own short run) is refused, not deleted.
    let inside = out.join("run/checkpoint.safetensors");
    assert!(inside.is_file());
    fails_cleanly(
        &dpvl(&["demo", "--out", s(&out), "--model", s(&inside)]),
        "which the demo clears",
    );
    assert!(inside.is_file(), "the demo deleted the model it was given");
    // A model that is not there is named, before any work.
    let gone = out.join("no-such-model.safetensors");
    fails_cleanly(
        &dpvl(&["demo", "--out", s(&out), "--model", s(&gone)]),
        "no-such-model.safetensors is missing",
    );
    // A folder of the user's own where the demo had one is refused, not cleared, and nothing
    // else is cleared either.
    std::fs::remove_dir_all(out.join("eval_other")).unwrap();
    std::fs::create_dir(out.join("eval_other")).unwrap();
    std::fs::write(out.join("eval_other/mine.txt"), "mine").unwrap();
    fails_cleanly(
        &dpvl(&["demo", "--out", s(&out), "--train-minutes", "3"]),
        "eval_other was not made by `dpvl demo`",
    );
    assert!(out.join("eval_other/mine.txt").is_file());
    assert!(
        out.join("run/curves.png").is_file(),
        "cleared before the refusal"
    );
    // A folder of a dpvl from before the subfolders were marked (only its top marker, with
    // that version's words) is still the demo's to clear: the rerun is not refused.
    std::fs::remove_file(out.join("eval_other/mine.txt")).unwrap();
    for sub in ["data", "run", "eval", "eval_other"] {
        let _ = std::fs::remove_file(out.join(sub).join(".dpvl-demo"));
    }
    std::fs::write(
        out.join(".dpvl-demo"),
        "made by dpvl demo; rerunning the demo clears this folder\n",
    )
    .unwrap();
    std::fs::write(out.join("eval/old.txt"), "an older demo's").unwrap();
    ok(&small_rerun(&[]));
    assert!(
        !out.join("eval/old.txt").exists(),
        "the older demo's folder was not cleared"
    );
    assert!(out.join("eval/.dpvl-demo").is_file());
}

/// Ctrl-C while an ablation variant trains: the variant saves its last step and the process
/// ends by the signal; the same command goes on from that step.
#[test]
fn an_ablation_stopped_by_ctrl_c_keeps_its_last_step() {
    let dir = tmp("ablation-int");
    let out = dir.join("abl");
    let args: Vec<String> = [
        "experiment",
        "ablation",
        "--out",
        s(&out),
        "--steps",
        "40",
        "--batch",
        "2",
        "--size",
        "64x64",
        "--train-images",
        "4",
        "--test-images",
        "1",
        "--lambdas",
        "0",
        "--seeds",
        "0",
    ]
    .map(String::from)
    .to_vec();
    let run = out.join("runs/obj000001/lambda0_seed0");
    let o = common::signalled(&args, &run, 2, "INT");
    let err = String::from_utf8_lossy(&o.stderr);
    use std::os::unix::process::ExitStatusExt;
    assert_eq!(o.status.signal(), Some(2), "{:?}: {err}", o.status);
    assert!(err.contains("the ablation stopped by a signal"), "{err}");
    let step = dpvl_net::checkpoint::load_meta(&run.join("checkpoint.safetensors"))
        .unwrap()
        .step;
    assert_eq!(step, common::logged_steps(&run));
    assert!(step < 40, "{step}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The ablation on a tiny budget: every run trains and is scored, the fairness check passes
/// on the saved configs, the figure and tables are written, and a rerun does no work again
/// except for a run whose results were lost, whose scores come back from their journal.
#[test]
fn the_ablation_runs_resumes_and_compares_fairly() {
    let dir = tmp("ablation");
    let out = dir.join("abl");
    let args = [
        "experiment",
        "ablation",
        "--out",
        s(&out),
        "--steps",
        "2",
        "--batch",
        "2",
        "--size",
        "64x64",
        "--train-images",
        "4",
        "--test-images",
        "2",
        "--lambdas",
        "0,1e-3",
        "--seeds",
        "0",
        "--extras",
        "1",
        // Far more than the held-out set's 2 images: each is scored once, not a million an
        // epoch.
        "--val-crops",
        "1000000",
    ];
    // The extra runs can only be asked for an object the experiment trains.
    fails_cleanly(
        &dpvl(&["experiment", "ablation", "--out", s(&out), "--extras", "8"]),
        "object 8 is not among --objects",
    );
    // A folder of someone else's is not written into (its sets would be removed first).
    let foreign = dir.join("foreign");
    std::fs::create_dir_all(foreign.join("data/obj000001/train")).unwrap();
    let notes = foreign.join("data/obj000001/train/my_notes.txt");
    std::fs::write(&notes, "mine").unwrap();
    let mut into_foreign = args.to_vec();
    into_foreign[3] = s(&foreign);
    fails_cleanly(
        &dpvl(&into_foreign),
        "not written by dpvl experiment ablation",
    );
    assert_eq!(std::fs::read_to_string(&notes).unwrap(), "mine");
    // Settings that cannot run are refused before the folder is claimed, so the corrected
    // command is not refused as "other settings" (it runs just below, into the same folder).
    let with = |flag: &str, value: &'static str| {
        let mut v = args.to_vec();
        let i = v.iter().position(|a| *a == flag).unwrap();
        v[i + 1] = value;
        v
    };
    fails_cleanly(&dpvl(&with("--train-images", "2000000")), "1 to 1000000");
    fails_cleanly(&dpvl(&with("--batch", "100000")), "Mpx, more than");
    let mut no_real = args.to_vec();
    no_real.extend(["--max-real-images", "0"]);
    assert_eq!(dpvl(&no_real).status.code(), Some(2));
    assert!(
        !out.join(".dpvl-ablation").exists(),
        "claimed by a refused run"
    );
    let o = dpvl(&args);
    let stdout = ok(&o);
    assert!(stdout.contains("4 runs"), "{stdout}");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--val-crops 1000000: object 1's held-out set has 2 instances"),
        "{err}"
    );
    let runs: Vec<Value> =
        serde_json::from_str(&std::fs::read_to_string(out.join("ablation.json")).unwrap()).unwrap();
    let names: Vec<&str> = runs
        .iter()
        .map(|r| r["variant"]["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "lambda0_seed0",
            "lambda1e-3_seed0",
            "gradnorm_seed0",
            "dpvl-alone_seed0"
        ]
    );
    for r in &runs {
        assert_eq!(r["steps"], 2);
        assert_eq!(r["heldout"]["images"], 2);
        assert!(!r["heldout_distance"].as_array().unwrap().is_empty());
    }
    // The saved configs differ in lambda only, so the comparison is fair.
    let (a, b) = (&runs[0]["config"], &runs[1]["config"]);
    let mut a2 = a.clone();
    a2["lambda"] = b["lambda"].clone();
    assert_eq!(&a2, b);
    assert!(out.join("fig4_proxy_distance.png").is_file());
    let md = std::fs::read_to_string(out.join("ablation.md")).unwrap();
    assert!(md.contains("| 1 | gradnorm_seed0 |"), "{md}");

    // A rerun with other data would take the runs made on this data for done: refused.
    let mut other = args.to_vec();
    let i = other.iter().position(|a| *a == "--train-images").unwrap();
    other[i + 1] = "3";
    fails_cleanly(&dpvl(&other), "made with other settings");
    // Rerun: nothing to do; lose one run's results: only that one is scored again.
    let lost = out.join("runs/obj000001/lambda0_seed0/summary.json");
    std::fs::remove_file(&lost).unwrap();
    let o = dpvl(&args);
    ok(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.matches(": done").count(), 3, "{err}");
    assert!(lost.is_file());
    // Its checkpoint is the one already scored: the scores come from the journal, as after a
    // kill while scoring, and no image is run again.
    assert!(err.contains("2 image(s) already scored"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A checkpoint trained on zoom-in crops predicts through the locator and the zoomed crop
/// with no flag (its crop rule is in the checkpoint), and through the whole image with
/// `--no-zoom`; both give a pose or an explicit "not found".
#[test]
fn a_zoom_checkpoint_locates_then_zooms() {
    let f = fixture();
    let run = f.dir.join("run-zoom");
    ok(&dpvl(&[
        "train",
        "--data",
        s(&f.dir.join("train")),
        "--object",
        "1",
        "--out",
        s(&run),
        "--size",
        "zoom64",
        "--batch",
        "2",
        "--max-steps",
        "3",
    ]));
    let checkpoint = run.join("checkpoint.safetensors");
    let image = f.test.join("rgb/000000.png");
    let overlay = f.dir.join("overlay-zoom.png");
    for extra in [&[][..], &["--no-zoom"][..]] {
        let mut args = vec![
            "predict",
            "--checkpoint",
            s(&checkpoint),
            "--image",
            s(&image),
            "--out",
            s(&overlay),
        ];
        args.extend_from_slice(extra);
        let j = json(&ok(&dpvl(&args)));
        check_prediction(&j);
        let img = image::open(&overlay).unwrap();
        assert_eq!((img.width(), img.height()), (640, 480));
    }
    // A corrupt crop rule in the config is not zoomed with: size "zoom0" is refused at training.
    let o = dpvl(&[
        "train",
        "--data",
        s(&f.dir.join("train")),
        "--object",
        "1",
        "--out",
        s(&f.dir.join("run-zoom0")),
        "--size",
        "zoom0",
    ]);
    fails_cleanly(&o, "multiple of 8");
}

/// Careless use loses no file and makes up no number: an output named like an input is
/// refused, two images sharing a stem get two result sets, a pose that is no rotation is
/// refused, and objects the dataset does not show are an error rather than a table of 0%.
#[test]
fn careless_use_loses_no_file_and_makes_up_no_number() {
    let f = fixture();
    let image = f.test.join("rgb/000000.png");
    let copy = f.dir.join("photo.png");
    std::fs::copy(&image, &copy).unwrap();
    let before = std::fs::read(&copy).unwrap();
    let ck = s(&f.checkpoint);
    let predict_images = |images: &Path, out: &Path, extra: &[&str]| {
        let mut args = vec![
            "predict",
            "--checkpoint",
            ck,
            "--images",
            s(images),
            "--out",
            s(out),
        ];
        args.extend_from_slice(extra);
        dpvl(&args)
    };
    let predict_one = |out: &Path, extra: &[&str]| {
        let mut args = vec![
            "predict",
            "--checkpoint",
            ck,
            "--image",
            s(&copy),
            "--out",
            s(out),
        ];
        args.extend_from_slice(extra);
        dpvl(&args)
    };
    fails_cleanly(&predict_one(&copy, &[]), "would overwrite the input");
    assert_eq!(
        std::fs::read(&copy).unwrap(),
        before,
        "the input is untouched"
    );
    // The camera and the true pose are inputs too, and so is a hard link to the image; a
    // --gt whose R is no rotation would give made-up errors.
    let camera = f.dir.join("camera.png");
    std::fs::write(
        &camera,
        r#"{"fx": 572.4, "fy": 573.6, "cx": 325.3, "cy": 242.0}"#,
    )
    .unwrap();
    let gt = f.dir.join("gt.png");
    std::fs::write(
        &gt,
        r#"{"cam_R_m2c": [1,0,0,0,1,0,0,0,1], "cam_t_m2c": [0,0,800]}"#,
    )
    .unwrap();
    let link = f.dir.join("link.png");
    std::fs::hard_link(&copy, &link).unwrap();
    // The mesh for the silhouette fit is an input as well.
    let mesh = f.dir.join("mesh.png");
    std::fs::write(&mesh, "ply\nformat ascii 1.0\nend_header\n").unwrap();
    for (out, extra) in [
        (&camera, vec!["--camera", s(&camera)]),
        (&gt, vec!["--gt", s(&gt)]),
        (&mesh, vec!["--model", s(&mesh)]),
        (&link, vec![]),
    ] {
        let kept = std::fs::read(out).unwrap();
        fails_cleanly(&predict_one(out, &extra), "would overwrite the input");
        assert_eq!(
            std::fs::read(out).unwrap(),
            kept,
            "{} is untouched",
            out.display()
        );
    }
    assert_eq!(std::fs::read(&copy).unwrap(), before);
    // An image the network cannot hold (its decoder would want about 7 GB, and a failed
    // allocation aborts) is refused, not left to the allocator.
    let big = f.dir.join("big.png");
    image::RgbImage::new(4104, 4104).save(&big).unwrap();
    let big_out = f.dir.join("big_o.png");
    let mut args = vec!["predict", "--checkpoint", ck, "--image", s(&big)];
    args.extend_from_slice(&["--camera", s(&camera), "--out", s(&big_out)]);
    fails_cleanly(&dpvl(&args), "over its limit of 16.8 Mpx");
    let flat = f.dir.join("flat_gt.json");
    std::fs::write(
        &flat,
        r#"{"cam_R_m2c": [0,0,0,0,0,0,0,0,0], "cam_t_m2c": [0,0,800]}"#,
    )
    .unwrap();
    fails_cleanly(
        &predict_one(&f.dir.join("o.png"), &["--gt", s(&flat)]),
        "is not a rotation matrix",
    );
    // A true pose behind the camera has no keypoint error to give (it was written as null).
    let behind = f.dir.join("behind_gt.json");
    std::fs::write(
        &behind,
        r#"{"cam_R_m2c": [1,0,0,0,1,0,0,0,1], "cam_t_m2c": [0,0,-800]}"#,
    )
    .unwrap();
    fails_cleanly(
        &predict_one(&f.dir.join("o.png"), &["--gt", s(&behind)]),
        "behind the camera",
    );
    // a.png and a.jpg in one folder: both get their own JSON.
    let dir = f.dir.join("same-stem");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy(&image, dir.join("a.png")).unwrap();
    image::open(&image)
        .unwrap()
        .to_rgb8()
        .save(dir.join("a.jpg"))
        .unwrap();
    let out = dir.join("out");
    ok(&predict_images(&dir, &out, &[]));
    for name in [
        "a_png.json",
        "a_jpg.json",
        "a_png_overlay.png",
        "a_jpg_overlay.png",
    ] {
        assert!(out.join(name).is_file(), "{name} missing");
    }
    // Predicting into the images' own folder, which holds the user's a.json: refused (any
    // images' folder is), and a.json is untouched.
    let own = f.dir.join("own-json");
    std::fs::create_dir_all(&own).unwrap();
    std::fs::copy(&image, own.join("a.png")).unwrap();
    std::fs::write(own.join("a.json"), "{\"mine\": true}").unwrap();
    fails_cleanly(&predict_images(&own, &own, &[]), "is the --images folder");
    assert_eq!(
        std::fs::read_to_string(own.join("a.json")).unwrap(),
        "{\"mine\": true}"
    );
    // And into another folder that holds a file of an output's name.
    let other = f.dir.join("their-out");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::write(other.join("a_png.json"), "{\"mine\": true}").unwrap();
    fails_cleanly(
        &predict_images(&dir, &other, &[]),
        "was not written by `dpvl predict`",
    );
    assert_eq!(
        std::fs::read_to_string(other.join("a_png.json")).unwrap(),
        "{\"mine\": true}"
    );
    // A rerun into predict's own folder replaces its outputs.
    ok(&predict_images(&dir, &out, &[]));
    // Even there, a camera file that bears an output's name is an input, not an output.
    let cam = out.join("a_png.json");
    std::fs::write(&cam, "my camera").unwrap();
    fails_cleanly(
        &predict_images(&dir, &out, &["--camera", s(&cam)]),
        "would overwrite the input",
    );
    assert_eq!(std::fs::read_to_string(&cam).unwrap(), "my camera");
    // A mesh named like an overlay (read before the outputs are checked, so a real one).
    let mesh = out.join("a_png_overlay.png");
    std::fs::copy(APE, &mesh).unwrap();
    fails_cleanly(
        &predict_images(&dir, &out, &["--model", s(&mesh)]),
        "would overwrite the input",
    );
    assert_eq!(std::fs::read(&mesh).unwrap(), std::fs::read(APE).unwrap());
    // A results file whose R is 0.9 x a rotation is refused; one for images the dataset does
    // not have is scored, with a warning; an object it does not show is an error.
    let dataset = s(f.test.parent().unwrap().parent().unwrap());
    let csv = f.dir.join("scaled.csv");
    std::fs::write(
        &csv,
        "scene_id,im_id,obj_id,score,R,t,time\n0,0,1,1,0.9 0 0 0 0.9 0 0 0 0.9,0 0 800,0.1\n",
    )
    .unwrap();
    fails_cleanly(
        &dpvl(&["eval", "--results", s(&csv), "--dataset", dataset]),
        "not a rotation matrix",
    );
    std::fs::write(
        &csv,
        "scene_id,im_id,obj_id,score,R,t,time\n7,99,1,1,1 0 0 0 1 0 0 0 1,0 0 800,0.1\n",
    )
    .unwrap();
    let o = dpvl(&["eval", "--results", s(&csv), "--dataset", dataset]);
    ok(&o);
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("does not annotate"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    fails_cleanly(
        &dpvl(&[
            "eval",
            "--results",
            s(&csv),
            "--dataset",
            dataset,
            "--objects",
            "99",
        ]),
        "no ground-truth instance of object 99",
    );
    // A run folder holding a log.csv but no checkpoint: a fresh run would start the log
    // anew, so it is refused and the file is kept. The same for the report and curves a run
    // writes at its end, which it wrote over; --resume (which starts afresh without a
    // checkpoint) keeps each aside, as it keeps the logs.
    let theirs = f.dir.join("their-run");
    std::fs::create_dir_all(&theirs).unwrap();
    let train_data = f.dir.join("train");
    let train = |resume: bool| {
        let mut args = vec![
            "train",
            "--data",
            s(&train_data),
            "--object",
            "1",
            "--out",
            s(&theirs),
            "--max-steps",
            "1",
            "--batch",
            "2",
        ];
        if resume {
            args.push("--resume");
        }
        dpvl(&args)
    };
    for file in ["log.csv", "val.json", "curves.png"] {
        std::fs::write(theirs.join(file), "my notes").unwrap();
        fails_cleanly(&train(false), "no checkpoint goes with it");
        assert_eq!(
            std::fs::read_to_string(theirs.join(file)).unwrap(),
            "my notes"
        );
    }
    ok(&train(true));
    for file in ["log.csv", "val.json", "curves.png"] {
        let aside = theirs.join(format!("{file}.orphaned"));
        assert_eq!(
            std::fs::read_to_string(&aside).unwrap(),
            "my notes",
            "{file}"
        );
    }
    assert!(
        image::open(theirs.join("curves.png")).is_ok(),
        "the run's own curves"
    );
}

/// `export` writes the weights alone in fp16 (its default), about a quarter of the
/// checkpoint; they predict the checkpoint's object and warm-start a training with `--init`.
#[test]
fn exported_weights_predict_and_warm_start_training() {
    let f = fixture();
    let out = f.dir.join("weights.safetensors");
    ok(&dpvl(&[
        "export",
        "--checkpoint",
        s(&f.checkpoint),
        "--out",
        s(&out),
    ]));
    let (full, small) = (
        std::fs::metadata(&f.checkpoint).unwrap().len(),
        std::fs::metadata(&out).unwrap().len(),
    );
    assert!(small * 5 < full * 2, "{small} bytes against {full}");
    let (_, stored) = dpvl_net::checkpoint::load(&out).unwrap();
    assert!(
        common::floats_are_fp16(&stored),
        "fp16 unless asked otherwise"
    );
    fails_cleanly(
        &dpvl(&[
            "export",
            "--checkpoint",
            s(&f.checkpoint),
            "--out",
            s(&f.checkpoint),
        ]),
        "would overwrite",
    );
    // A hard link is the same file under another name.
    let link = f.dir.join("checkpoint-link.safetensors");
    let _ = std::fs::remove_file(&link);
    std::fs::hard_link(&f.checkpoint, &link).unwrap();
    let export_to = |out: &Path, overwrite: bool| {
        let mut args = vec!["export", "--checkpoint", s(&f.checkpoint), "--out", s(out)];
        if overwrite {
            args.push("--overwrite");
        }
        dpvl(&args)
    };
    fails_cleanly(&export_to(&link, true), "would overwrite");
    // Nor through the temporary name the file is first written under: exporting a run's
    // leftover `X.safetensors.tmp` to `X.safetensors` would write over the source.
    let leftover = f.dir.join("salvage.safetensors.tmp");
    std::fs::copy(&f.checkpoint, &leftover).unwrap();
    let before = std::fs::read(&leftover).unwrap();
    fails_cleanly(
        &dpvl(&[
            "export",
            "--checkpoint",
            s(&leftover),
            "--out",
            s(&f.dir.join("salvage.safetensors")),
        ]),
        "would overwrite",
    );
    assert_eq!(std::fs::read(&leftover).unwrap(), before);
    // A hard link to the source at the temporary name is unlinked, not written through.
    let linked = f.dir.join("linked.safetensors");
    let source = std::fs::read(&f.checkpoint).unwrap();
    std::fs::hard_link(&f.checkpoint, linked.with_extension("safetensors.tmp")).unwrap();
    ok(&export_to(&linked, false));
    assert_eq!(std::fs::read(&f.checkpoint).unwrap(), source);
    assert!(dpvl_net::checkpoint::load(&linked).is_ok());
    // An existing file is replaced only when asked, and only when it is weights itself.
    fails_cleanly(&export_to(&out, false), "--overwrite");
    ok(&export_to(&out, true));
    let notes = f.dir.join("notes.safetensors");
    std::fs::write(&notes, "my notes").unwrap();
    fails_cleanly(&export_to(&notes, true), "not one, so it was kept");
    assert_eq!(std::fs::read_to_string(&notes).unwrap(), "my notes");
    let image = f.test.join("rgb/000000.png");
    let predict = |c: &Path| {
        json(&ok(&dpvl(&[
            "predict",
            "--checkpoint",
            s(c),
            "--image",
            s(&image),
            "--out",
            s(&f.dir.join("export-overlay.png")),
            "--precision",
            "fp32",
        ])))
    };
    let (a, b) = (predict(&f.checkpoint), predict(&out));
    check_prediction(&b);
    assert_eq!(a["obj_id"], b["obj_id"]);
    ok(&dpvl(&[
        "train",
        "--data",
        s(&f.dir.join("train")),
        "--object",
        "1",
        "--out",
        s(&f.dir.join("run-init")),
        "--size",
        "64x64",
        "--batch",
        "2",
        "--max-steps",
        "1",
        "--init",
        s(&out),
    ]));
}
