//! The `dpvl` binary as a user runs it: good input works, bad input is a clear error (exit 1),
//! never a panic (exit 101).

mod common;
use common::{dpvl_with_stdin as dpvl, fails_cleanly};

fn tmp() -> std::path::PathBuf {
    common::tmp(&format!("cli-{:?}", std::thread::current().id()))
}

/// `dpvl predict` of a checkpoint and an image that do not exist, with `extra` flags: what a
/// flag's parsing or an early refusal says before any file is read.
fn predict_nothing(extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "predict",
        "--checkpoint",
        "/no/m.safetensors",
        "--image",
        "/no/i.png",
    ];
    args.extend_from_slice(extra);
    dpvl(&args, "")
}

#[test]
fn pnp_recovers_the_bundled_example_pose() {
    let example = include_str!("../../../assets/examples/pnp.json");
    let out = dpvl(&["pnp"], example);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let want: serde_json::Value = serde_json::from_str(example).unwrap();
    let t: Vec<f64> = got["t"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let t_gt: Vec<f64> = want["t_gt"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let dist = t
        .iter()
        .zip(&t_gt)
        .map(|(a, b)| (a - b).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(dist < 1e-6 * t_gt[2], "t {t:?} vs {t_gt:?}");
}

#[test]
fn pnp_rejects_bad_input() {
    fails_cleanly(&dpvl(&["pnp"], "{not json"), "stdin is not");
    let k = "[572.4114, 0, 325.2611, 0, 573.57043, 242.04899, 0, 0, 1]";
    let three = format!("{{\"K\": {k}, \"points_3d\": [[0,0,0],[1,0,0],[0,1,0]], \"points_2d\": [[1,1],[2,2],[3,1]]}}");
    fails_cleanly(&dpvl(&["pnp"], &three), "at least 4");
    let line = format!("{{\"K\": {k}, \"points_3d\": [[0,0,0],[1,1,1],[2,2,2],[3,3,3]], \"points_2d\": [[1,1],[2,2],[3,1],[5,5]]}}");
    fails_cleanly(&dpvl(&["pnp"], &line), "collinear");
    let mismatch = format!("{{\"K\": {k}, \"points_3d\": [[0,0,0],[1,0,0],[0,1,0],[0,0,1]], \"points_2d\": [[1,1],[2,2],[3,1]]}}");
    fails_cleanly(&dpvl(&["pnp"], &mismatch), "2D points");
    // A correspondence whose 3D point lies behind the camera (its 2D point is the pinhole
    // formula's image through the camera centre) is refused, not solved around silently.
    let mut example: serde_json::Value =
        serde_json::from_str(include_str!("../../../assets/examples/pnp.json")).unwrap();
    let r: Vec<f64> = serde_json::from_value(example["R_gt"].clone()).unwrap();
    let t: Vec<f64> = serde_json::from_value(example["t_gt"].clone()).unwrap();
    let kk: Vec<f64> = serde_json::from_value(example["K"].clone()).unwrap();
    let cam = [30.0, 20.0, -100.0];
    let model: Vec<f64> = (0..3)
        .map(|i| (0..3).map(|j| r[3 * j + i] * (cam[j] - t[j])).sum())
        .collect();
    let uv = [
        kk[0] * cam[0] / cam[2] + kk[2],
        kk[4] * cam[1] / cam[2] + kk[5],
    ];
    example["points_3d"]
        .as_array_mut()
        .unwrap()
        .push(serde_json::json!(model));
    example["points_2d"]
        .as_array_mut()
        .unwrap()
        .push(serde_json::json!(uv));
    for flags in [&[][..], &["--no-refine"][..]] {
        let mut args = vec!["pnp"];
        args.extend_from_slice(flags);
        fails_cleanly(&dpvl(&args, &example.to_string()), "in front of the camera");
    }
    let bad_k = "{\"K\": [1, 2, 3], \"points_3d\": [], \"points_2d\": []}";
    fails_cleanly(&dpvl(&["pnp"], bad_k), "stdin is not");
}

#[test]
fn keypoints_of_bad_models_are_errors_naming_the_file() {
    let d = tmp();
    fails_cleanly(
        &dpvl(&["keypoints", "--model", "/no/such.ply"], ""),
        "/no/such.ply",
    );
    let cut = d.join("cut.ply");
    let bytes = include_bytes!("../../../assets/models/obj_000001.ply");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    fails_cleanly(
        &dpvl(&["keypoints", "--model", cut.to_str().unwrap()], ""),
        "cut.ply",
    );
    let tiny = d.join("tiny.ply");
    std::fs::write(&tiny, "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n").unwrap();
    fails_cleanly(
        &dpvl(&["keypoints", "--model", tiny.to_str().unwrap()], ""),
        "distinct vertices",
    );
    // A pipe would block the read forever and a device fill the memory: refused unread.
    let fifo = d.join("fifo.ply");
    dpvl_data::testdata::make_fifo(&fifo);
    for special in [fifo.to_str().unwrap(), "/dev/zero"] {
        fails_cleanly(
            &dpvl(&["keypoints", "--model", special], ""),
            "is not a regular file",
        );
    }
    fails_cleanly(
        &dpvl(&["keypoints", "--model", d.to_str().unwrap()], ""),
        "is a folder",
    );
    // And a good one: 9 keypoints, the last the bounding-box centre.
    let good = d.join("ape.ply");
    std::fs::write(&good, bytes).unwrap();
    let out = dpvl(&["keypoints", "--model", good.to_str().unwrap()], "");
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["keypoints_3d"].as_array().unwrap().len(), 9);
    std::fs::remove_dir_all(&d).unwrap();
}

/// Limits that leave nothing to do, and a lambda that is no weight, are usage errors at once
/// (exit 2), not refusals after the data are made or the model is scored.
#[test]
fn empty_limits_and_absurd_lambdas_are_refused_at_once() {
    for (args, flag) in [
        (
            &[
                "eval",
                "--results",
                "/no/r.csv",
                "--dataset",
                "/no/d",
                "--max-images",
                "0",
            ][..],
            "--max-images",
        ),
        (&["demo", "--max-steps", "0"][..], "--max-steps"),
        (
            &["experiment", "ablation", "--lambdas", "0,nan"][..],
            "--lambdas",
        ),
        (
            &["experiment", "ablation", "--lambdas=-1e-3"][..],
            "--lambdas",
        ),
    ] {
        let o = dpvl(args, "");
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(flag), "{args:?}: {err}");
    }
}

#[test]
fn eval_rejects_bad_files() {
    let d = tmp();
    fails_cleanly(
        &dpvl(
            &[
                "eval",
                "--results",
                "/no/r.csv",
                "--dataset",
                d.to_str().unwrap(),
            ],
            "",
        ),
        "no BOP scene",
    );
    if let Some(lmo) = dpvl_data::testdata::lmo_dir() {
        let csv = d.join("r.csv");
        std::fs::write(
            &csv,
            "scene_id,im_id,obj_id,score,R,t,time\n2,3,1,oops,1 0 0 0 1 0 0 0 1,0 0 1,0\n",
        )
        .unwrap();
        fails_cleanly(
            &dpvl(
                &[
                    "eval",
                    "--results",
                    csv.to_str().unwrap(),
                    "--dataset",
                    lmo.to_str().unwrap(),
                ],
                "",
            ),
            "line 2",
        );
        fails_cleanly(
            &dpvl(
                &[
                    "eval",
                    "--results",
                    "/no/r.csv",
                    "--dataset",
                    lmo.to_str().unwrap(),
                ],
                "",
            ),
            "/no/r.csv",
        );
    }
    std::fs::remove_dir_all(&d).unwrap();
}

/// A benchmark of 0 runs has no median and no rate: clap refuses it (exit 2, a usage error)
/// instead of printing 0 ms or inf. And `bench pnp`'s default cases are found from any folder.
#[test]
fn benchmarks_refuse_zero_runs_and_find_their_cases_anywhere() {
    for args in [
        &["bench", "pnp", "--repeats", "0"][..],
        &["bench", "train", "--steps", "0"],
        &["bench", "train", "--batch", "0"],
        &["bench", "predict", "--runs", "0"],
        &["bench", "voting", "--runs", "0"],
        &["bench", "silhouette", "--model", "m.ply", "--runs", "0"],
    ] {
        let o = dpvl(args, "");
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains("must be at least 1"), "{args:?}: {err}");
    }
    // A training batch no step could hold (here 5 TB of images alone) is refused before any
    // tensor is made, as `dpvl train` refuses it, rather than left to the allocator.
    let o = dpvl(
        &["bench", "train", "--batch", "100000", "--size", "2048x2048"],
        "",
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("Mpx one training step may hold"), "{err}");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_dpvl"))
        .args(["bench", "pnp", "--repeats", "1", "--json"])
        .current_dir(std::env::temp_dir())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(v["cases"].as_u64().unwrap() > 0, "{v}");
    // The silhouette benchmark on the embedded ape: closed, so culled, and culling must count
    // the very same pixels; an object 0 px across is refused.
    let ape = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../assets/models/obj_000001.ply"
    );
    let o = dpvl(
        &[
            "bench",
            "silhouette",
            "--model",
            ape,
            "--runs",
            "1",
            "--json",
        ],
        "",
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["closed"], true, "{v}");
    assert_eq!(v["same_counts"], true, "{v}");
    assert_eq!(v["triangles"], 11678, "{v}");
    // The closed ape is timed with the contour counter too.
    assert!(v["ms_contour"].as_f64().is_some_and(|ms| ms > 0.0), "{v}");
    let o = dpvl(&["bench", "silhouette", "--model", ape, "--side", "0"], "");
    assert_eq!(o.status.code(), Some(2));
}

/// A silhouette search setting given with the search turned off would be silently ignored:
/// clap refuses the pair instead (exit 2), and names both flags.
#[test]
fn silhouette_settings_with_the_search_off_are_refused() {
    for (set, off) in [
        (&["--silhouette-one-start"][..], "--no-silhouette-pose"),
        (&["--silhouette-one-start"], "--no-silhouette-depth"),
        (
            &["--silhouette-keypoint-weight", "0.3"],
            "--no-silhouette-pose",
        ),
        (&["--silhouette-no-leave-one-out"], "--no-silhouette-pose"),
        (&["--silhouette-no-leave-one-out"], "--silhouette-one-start"),
        (&["--silhouette-starts", "4"], "--no-silhouette-pose"),
        (&["--silhouette-starts", "4"], "--silhouette-one-start"),
        (&["--zoom-input", "128"], "--no-zoom"),
        (
            &["--silhouette-outside-band", "0.1"],
            "--no-silhouette-depth",
        ),
        (
            &["--silhouette-whole-below", "0.9"],
            "--no-silhouette-depth",
        ),
    ] {
        let mut args = vec![
            "predict",
            "--checkpoint",
            "m.safetensors",
            "--image",
            "i.png",
        ];
        args.extend_from_slice(set);
        args.push(off);
        let o = dpvl(&args, "");
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(set[0]) && err.contains(off), "{args:?}: {err}");
    }
    // Alone, the flag parses: the run then fails on the missing checkpoint, not on usage.
    for ok in [
        &["--silhouette-one-start"][..],
        &["--silhouette-outside-band", "0.1"],
        &["--silhouette-outside-band", "inf"],
        &["--silhouette-whole-below", "0"],
        &["--silhouette-whole-below", "inf"],
        &["--silhouette-starts", "1"],
        &["--silhouette-starts", "11"],
    ] {
        let o = predict_nothing(ok);
        assert_eq!(
            o.status.code(),
            Some(1),
            "{ok:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
    // A band of no width, a negative one or NaN is a usage error.
    for bad in ["0", "-0.1", "NaN"] {
        let o = predict_nothing(&[&format!("--silhouette-outside-band={bad}")]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{bad}: {err}");
        assert!(err.contains("--silhouette-outside-band"), "{bad}: {err}");
    }
    // No start, or more than the 11 candidates there are.
    for bad in ["0", "12", "two"] {
        let o = predict_nothing(&[&format!("--silhouette-starts={bad}")]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{bad}: {err}");
        assert!(err.contains("--silhouette-starts"), "{bad}: {err}");
    }
    for bad in ["-0.5", "NaN", "half"] {
        let o = predict_nothing(&[&format!("--silhouette-whole-below={bad}")]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{bad}: {err}");
        assert!(err.contains("--silhouette-whole-below"), "{bad}: {err}");
    }
}

/// A locator scale the predictor would refuse at every image is a usage error at once (exit
/// 2), among good ones too; the bounds themselves are scales.
#[test]
fn a_locator_scale_out_of_range_is_a_usage_error() {
    for bad in ["NaN", "0", "-1", "3", "0.5,2.5"] {
        let o = predict_nothing(&[&format!("--locator-scales={bad}")]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{bad}: {err}");
        assert!(err.contains("--locator-scales"), "{bad}: {err}");
    }
    assert_eq!(
        predict_nothing(&["--locator-scales=0.25,2"]).status.code(),
        Some(1)
    );
}

/// A zoom window's side must be a whole number of pixels, a multiple of the network's stride
/// (8), at most 1024: predict, eval, export and bench predict refuse any other at once (exit
/// 2), before a file is read.
#[test]
fn a_zoom_input_that_cannot_be_a_window_is_refused() {
    for (cmd, side, why) in [
        ("predict", "100", "multiple of 8"),
        ("eval", "0", "multiple of 8"),
        ("export", "2048", "at most 1024"),
        ("predict", "x", "not a whole number"),
        ("bench", "12", "multiple of 8"),
    ] {
        let mut args = match cmd {
            "bench" => vec!["bench", "predict"],
            _ => vec![cmd],
        };
        args.extend_from_slice(&["--checkpoint", "/no/m.safetensors"]);
        args.extend_from_slice(match cmd {
            "eval" => &["--dataset", "/no/data"][..],
            "export" => &["--out", "/no/w.safetensors"],
            _ => &["--image", "/no/i.png"],
        });
        args.extend_from_slice(&["--zoom-input", side]);
        let o = dpvl(&args, "");
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(
            err.contains("--zoom-input") && err.contains(why),
            "{args:?}: {err}"
        );
    }
}

/// With one --image, --out is the overlay PNG: a folder or another extension is refused before
/// the model is read, not after the network has run (and a folder is never written into).
#[test]
fn predict_refuses_an_out_that_is_not_a_png() {
    let dir = tmp().join("predict-out-folder");
    std::fs::create_dir_all(&dir).unwrap();
    let not_png = dir.join("pose.json");
    for out in [dir.as_path(), not_png.as_path()] {
        let o = predict_nothing(&["--out", out.to_str().unwrap()]);
        fails_cleanly(&o, "a .png file");
    }
    assert!(!not_png.exists());
}
