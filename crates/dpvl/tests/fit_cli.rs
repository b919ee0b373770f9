//! `dpvl fit` as a user runs it: from a mesh to a model file in one command, which `predict`
//! runs; a rerun redoes nothing finished; and a folder that is not the fit's, or that holds an
//! input, is refused before anything is written.

mod common;
use common::{dpvl, fails_cleanly, floats_are_fp16, logged_steps, ok, signalled, tmp, APE};

/// The smallest fit into `out` (4 training and 1 held-out image, batch 2 at zoom64, fp32),
/// stopped by `stop`.
fn tiny_fit(out: &std::path::Path, stop: &[&str]) -> Vec<String> {
    let mut a: Vec<String> = [
        "fit",
        "--model",
        APE,
        "--out",
        out.to_str().unwrap(),
        "--train-images",
        "4",
        "--test-images",
        "1",
        "--batch",
        "2",
        "--size",
        "zoom64",
        "--precision",
        "fp32",
    ]
    .iter()
    .map(|x| x.to_string())
    .collect();
    a.extend(stop.iter().map(|x| x.to_string()));
    a
}

fn modified(p: &std::path::Path) -> std::time::SystemTime {
    std::fs::metadata(p).unwrap().modified().unwrap()
}

#[test]
fn a_fit_goes_from_a_mesh_to_a_model_that_predicts_and_a_rerun_redoes_nothing() {
    let dir = tmp("fit");
    let out = dir.join("fit");
    let s = |p: &std::path::Path| p.to_str().unwrap().to_string();
    let out_s = s(&out);
    let args = [
        "fit",
        "--model",
        APE,
        "--out",
        &out_s,
        "--train-images",
        "6",
        "--test-images",
        "2",
        "--max-steps",
        "2",
        "--batch",
        "2",
        "--size",
        "zoom64",
        "--precision",
        "fp32",
    ];
    let o = dpvl(&args);
    let stdout = ok(&o);
    assert!(
        stdout.contains("dpvl fit: object 1 (") && stdout.contains("on 2 images"),
        "{stdout}"
    );
    // By default, from the shipped driller's network.
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("warm start: ") && err.contains("models/driller.safetensors"),
        "{err}"
    );
    assert!(stdout.contains("trained 2 steps"), "{stdout}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("fit.json")).unwrap()).unwrap();
    assert!(
        summary["init"]
            .as_str()
            .is_some_and(|i| i.ends_with("models/driller.safetensors")),
        "{summary}"
    );
    for f in [
        "model.safetensors",
        "run/checkpoint.safetensors",
        "run/log.csv",
        "run/val_log.csv",
        "run/curves.png",
        "eval/report.json",
        "eval/pnp_uncertainty/report.json",
        "fit.json",
        "data/train/camera.json",
        "data/held/camera.json",
    ] {
        assert!(out.join(f).exists(), "missing {f}");
    }
    // The model is the exported run: weights alone in fp16, the object's, at its last step.
    let model = out.join("model.safetensors");
    let (meta, tensors) = dpvl_net::checkpoint::load(&model).unwrap();
    assert_eq!((meta.obj_id, meta.step), (1, 2));
    assert!(floats_are_fp16(&tensors));
    assert!(!tensors.keys().any(|n| n.starts_with("adam.")));
    // Held out: another seed than training's, so other images.
    let (train_img, held_img) = (
        out.join("data/train/train/000000/rgb/000000.png"),
        out.join("data/held/train/000000/rgb/000000.png"),
    );
    assert_ne!(
        std::fs::read(&train_img).unwrap(),
        std::fs::read(&held_img).unwrap()
    );
    // What it wrote, a user runs.
    let predicted = ok(&dpvl(&[
        "predict",
        "--checkpoint",
        &s(&model),
        "--image",
        &s(&held_img),
        "--out",
        &s(&dir.join("overlay.png")),
        "--precision",
        "fp32",
    ]));
    assert!(predicted.contains("\"found\""), "{predicted}");

    // The same command again: the data, the training and the scores are kept.
    let (data_at, ckpt_at) = (
        modified(&train_img),
        modified(&out.join("run/checkpoint.safetensors")),
    );
    let o = dpvl(&args);
    let again = ok(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("fit/run: trained, step 2"), "{err}");
    assert!(err.contains("2 image(s) already scored"), "{err}");
    assert_eq!(modified(&train_img), data_at, "the data was made again");
    assert_eq!(
        modified(&out.join("run/checkpoint.safetensors")),
        ckpt_at,
        "the run trained again"
    );
    let scores = |t: &str| {
        let last = t.lines().last().unwrap_or("").to_string();
        last.split("; model").next().unwrap_or("").to_string()
    };
    assert_eq!(scores(&again), scores(&stdout));

    // Another mesh under the fit (here the ape's bytes with a comment more: by content, not
    // by name) would make other data: refused while the run of the first is there.
    let other = dir.join("obj_000001.ply");
    let bytes = std::fs::read(APE).unwrap();
    let at = bytes.windows(8).position(|w| w == b"comment ").unwrap();
    std::fs::write(
        &other,
        [&bytes[..at], b"comment another\n", &bytes[at..]].concat(),
    )
    .unwrap();
    let mut moved = args.to_vec();
    let other_s = s(&other);
    moved[2] = &other_s;
    fails_cleanly(&dpvl(&moved), "was trained with other settings");

    // Other crops, on a finished run (which would not train again to notice).
    let mut batch = args.to_vec();
    batch[12] = "1";
    assert_eq!(args[11], "--batch");
    fails_cleanly(&dpvl(&batch), "was trained with other settings");

    // Other views would make other data: refused while the run of the first is there, and
    // nothing is made again.
    let mut sphere = args.to_vec();
    sphere.push("--whole-sphere");
    fails_cleanly(&dpvl(&sphere), "was trained with other settings");
    assert_eq!(modified(&train_img), data_at);
    // Without the run, they are made, and a new run trains on them.
    let model_at = modified(&model);
    std::fs::remove_dir_all(out.join("run")).unwrap();
    ok(&dpvl(&sphere));
    assert_ne!(modified(&train_img), data_at, "new views, new data");
    assert_ne!(modified(&model), model_at, "the new run exported");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_fit_refuses_a_folder_that_is_not_its_own_and_inputs_inside_it() {
    let dir = tmp("fit-refused");
    let mine = dir.join("mine");
    std::fs::create_dir_all(&mine).unwrap();
    std::fs::write(mine.join("notes.txt"), "mine").unwrap();
    let fit = |out: &std::path::Path, model: &str, extra: &[&str]| {
        let mut a = vec!["fit", "--model", model, "--out", out.to_str().unwrap()];
        a.extend_from_slice(extra);
        dpvl(&a)
    };
    fails_cleanly(&fit(&mine, APE, &[]), "was not written by dpvl fit");
    assert_eq!(
        std::fs::read_to_string(mine.join("notes.txt")).unwrap(),
        "mine"
    );
    assert_eq!(
        std::fs::read_dir(&mine).unwrap().count(),
        1,
        "nothing written"
    );
    // A model inside the folder the fit writes (it makes its sets again there).
    let out = dir.join("out");
    std::fs::create_dir_all(&out).unwrap();
    // A fit's own folder (its marker), with the model put in it.
    std::fs::write(out.join(".dpvl-fit"), "").unwrap();
    let inside = out.join("obj_000001.ply");
    std::fs::copy(APE, &inside).unwrap();
    fails_cleanly(&fit(&out, inside.to_str().unwrap(), &[]), "is inside --out");
    assert!(inside.is_file());
    for (flag, bad, why) in [
        ("--upright", "200", "between 0 and 180"),
        ("--train-images", "0", "--train-images"),
        ("--minutes", "0", "--minutes must be a positive number"),
        ("--max-steps", "0", "--max-steps must be at least 1"),
    ] {
        fails_cleanly(&fit(&dir.join("new"), APE, &[flag, bad]), why);
    }
    fails_cleanly(
        &fit(&dir.join("new"), "/no/such/model.ply", &[]),
        "no such file",
    );
    fails_cleanly(
        &fit(
            &dir.join("new"),
            APE,
            &["--init", "/no/such/weights.safetensors"],
        ),
        "--init /no/such/weights.safetensors: no such file",
    );
    assert!(!dir.join("new").exists(), "a refused fit makes no folder");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `--init` starts the run from a trained network: after one step at the warm-up's small rate
/// the fitted model's backbone is still the shipped ape's, where `--from-scratch`'s is not.
#[test]
fn a_fit_with_init_starts_from_the_given_network() {
    let dir = tmp("fit-init");
    let conv1 = |p: &std::path::Path| {
        let (_, t) = dpvl_net::checkpoint::load(p).unwrap();
        t["model.resnet18_8s.conv1.weight"].to_kind(tch::Kind::Double)
    };
    let shipped = conv1(std::path::Path::new(dpvl::assets::SHIPPED_APE));
    let relative = |w: &tch::Tensor| {
        ((w - &shipped).norm().double_value(&[]) / shipped.norm().double_value(&[])).abs()
    };
    let fit = |name: &str, extra: &[&str]| {
        let out = dir.join(name);
        let mut a = tiny_fit(&out, &["--max-steps", "1"]);
        a.extend(extra.iter().map(|x| x.to_string()));
        ok(&dpvl(&a.iter().map(String::as_str).collect::<Vec<_>>()));
        conv1(&out.join("model.safetensors"))
    };
    let warm = relative(&fit("warm", &["--init", dpvl::assets::SHIPPED_APE]));
    let cold = relative(&fit("cold", &["--from-scratch"]));
    assert!(warm < 1e-2, "warm start moved {warm} from the shipped ape");
    assert!(cold > 0.5, "a random start is {cold} from it");
    // fit.json says which.
    let init = |name: &str| {
        let t = std::fs::read_to_string(dir.join(name).join("fit.json")).unwrap();
        serde_json::from_str::<serde_json::Value>(&t).unwrap()["init"].clone()
    };
    let shipped = std::fs::canonicalize(dpvl::assets::SHIPPED_APE).unwrap();
    assert_eq!(init("warm"), shipped.to_str().unwrap());
    assert_eq!(init("cold"), "random weights");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A run that its --minutes ended (before its cosine's last step, or before the cosine was
/// even sized) is finished: the same command again trains no more.
#[test]
fn a_fit_that_its_minutes_ended_is_kept_on_a_rerun() {
    let dir = tmp("fit-minutes");
    let out = dir.join("fit");
    let args = tiny_fit(&out, &["--minutes", "0.05"]);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    ok(&dpvl(&args));
    let ckpt = out.join("run/checkpoint.safetensors");
    let (step, at) = (
        dpvl_net::checkpoint::load_meta(&ckpt).unwrap().step,
        modified(&ckpt),
    );
    assert!(step >= 1, "{step}");
    let o = dpvl(&args);
    ok(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains(&format!("trained, step {step}")), "{err}");
    assert_eq!(modified(&ckpt), at, "trained again");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// SIGTERM (what `kill` and a shutting-down machine send) while a fit trains: it saves its
/// last step and ends by the signal, not marked finished, and the same command goes on from that
/// step to the end.
#[test]
fn a_fit_stopped_by_sigterm_goes_on_from_its_last_step() {
    let dir = tmp("fit-term");
    let out = dir.join("fit");
    let args = tiny_fit(&out, &["--max-steps", "30"]);
    let run = out.join("run");
    let o = signalled(&args, &run, 2, "TERM");
    let err = String::from_utf8_lossy(&o.stderr);
    use std::os::unix::process::ExitStatusExt;
    assert_eq!(o.status.signal(), Some(15), "{:?}: {err}", o.status);
    assert!(
        err.contains("training stopped by a signal (rerun the same command to go on)"),
        "{err}"
    );
    assert!(!run.join(".dpvl-fit-finished").exists());
    assert!(!out.join("model.safetensors").exists(), "nothing exported");
    let stopped = dpvl_net::checkpoint::load_meta(&run.join("checkpoint.safetensors"))
        .unwrap()
        .step;
    assert_eq!(stopped, logged_steps(&run));
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_dpvl"))
        .args(&args)
        .output()
        .unwrap();
    assert!(ok(&o).contains("trained 30 steps"));
    assert_eq!(logged_steps(&run), 30);
    std::fs::remove_dir_all(&dir).unwrap();
}
