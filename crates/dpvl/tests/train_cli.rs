//! `dpvl train` as a user runs it: a short run writes its checkpoint, log and curves, resumes,
//! and refuses bad settings with a clear error.

mod common;
use common::{dpvl, fails_cleanly, logged_steps, ok, signalled, tmp, APE};

/// `dpvl train` on the ape (object 1) of `data` into `out`, with `extra` flags.
fn train(data: &std::path::Path, out: &std::path::Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "train",
        "--data",
        data.to_str().unwrap(),
        "--object",
        "1",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    dpvl(&args)
}

#[test]
fn a_short_run_checkpoints_logs_plots_and_resumes() {
    let dir = tmp("run");
    let data = dir.join("data");
    ok(&dpvl(&[
        "synth",
        "--model",
        APE,
        "--out",
        data.to_str().unwrap(),
        "--count",
        "6",
        "--seed",
        "2",
    ]));
    let run = dir.join("run");
    let common = [
        "train",
        "--data",
        data.to_str().unwrap(),
        "--object",
        "1",
        "--out",
        run.to_str().unwrap(),
        "--size",
        "64x64",
        "--batch",
        "2",
        "--checkpoint-every",
        "2",
    ];
    let mut first = common.to_vec();
    first.extend([
        "--max-steps",
        "2",
        "--val",
        data.to_str().unwrap(),
        // Far more than the 6 held-out images: each is scored once, not a million crops an epoch.
        "--val-count",
        "1000000",
    ]);
    let o = dpvl(&first);
    let out = ok(&o);
    assert!(
        out.contains("trained to step 2") && out.contains("segmentation IoU"),
        "{out}"
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--val-count 1000000: the held-out set has"),
        "{err}"
    );
    for f in [
        "checkpoint.safetensors",
        "log.csv",
        "curves.png",
        "val.json",
        "val_log.csv",
    ] {
        assert!(run.join(f).is_file(), "missing {f}");
    }
    let mut again = common.to_vec();
    again.extend(["--max-steps", "3", "--resume"]);
    assert!(ok(&dpvl(&again)).contains("trained to step 3"));
    let log = std::fs::read_to_string(run.join("log.csv")).unwrap();
    assert_eq!(log.lines().count(), 1 + 3, "{log}");
    // Without --resume the run is not overwritten.
    fails_cleanly(&dpvl(&common), "--resume");
    // Resumed on another mesh of the same id, its later steps would learn other keypoints.
    let mut mesh = dpvl_data::Mesh::read_ply(std::path::Path::new(APE)).unwrap();
    for v in &mut mesh.vertices {
        v[0] *= 1.1;
    }
    let other = dir.join("other/obj_000001.ply");
    std::fs::create_dir_all(other.parent().unwrap()).unwrap();
    mesh.write_ply(&other).unwrap();
    let mut on_other = again.clone();
    let i = on_other.iter().position(|a| *a == "--object").unwrap();
    on_other[i + 1] = other.to_str().unwrap();
    let n = on_other.len();
    on_other[n - 2] = "4";
    fails_cleanly(
        &dpvl(&on_other),
        "trained on another object (other keypoints",
    );

    // With --resume but the checkpoint moved away, the run starts afresh and the logs of the
    // steps it lost are kept beside the new ones.
    let ckpt = run.join("checkpoint.safetensors");
    std::fs::rename(&ckpt, dir.join("shipped.safetensors")).unwrap();
    let (log_before, val_before) = (
        std::fs::read(run.join("log.csv")).unwrap(),
        std::fs::read(run.join("val_log.csv")).unwrap(),
    );
    let o = dpvl(&again);
    assert!(ok(&o).contains("trained to step 3"));
    assert!(String::from_utf8_lossy(&o.stderr).contains("kept as"));
    assert_eq!(
        std::fs::read(run.join("log.csv.orphaned")).unwrap(),
        log_before
    );
    assert_eq!(
        std::fs::read(run.join("val_log.csv.orphaned")).unwrap(),
        val_before
    );
    assert_eq!(log_rows(&run).len(), 3, "the new log is the new run's");
    // A second time, and a log that is not dpvl's: each kept under a name of its own.
    std::fs::remove_file(&ckpt).unwrap();
    std::fs::write(run.join("log.csv"), "time,reading\n0,1\n").unwrap();
    ok(&dpvl(&again));
    assert_eq!(
        std::fs::read_to_string(run.join("log.csv.orphaned.1")).unwrap(),
        "time,reading\n0,1\n"
    );
    assert_eq!(
        std::fs::read(run.join("log.csv.orphaned")).unwrap(),
        log_before
    );
    assert!(ckpt.is_file());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The data rows of a training log, without the speed column (the one that may differ).
fn log_rows(run: &std::path::Path) -> Vec<String> {
    let log = std::fs::read_to_string(run.join("log.csv")).unwrap_or_default();
    let mut lines = log.lines();
    let Some(header) = lines.next() else {
        return vec![];
    };
    let columns = header.split(',').count();
    let speed = header.split(',').position(|c| c == "images_per_s").unwrap();
    // A row is written in several pieces: one read while it is being written sees half of it.
    let complete = log.ends_with('\n');
    let rows: Vec<&str> = lines.collect();
    let n = rows.len() - usize::from(!complete && !rows.is_empty());
    rows[..n]
        .iter()
        .filter(|l| l.split(',').count() == columns)
        .map(|l| {
            let mut f: Vec<&str> = l.split(',').collect();
            f.remove(speed);
            f.join(",")
        })
        .collect()
}

/// A real crash: the process is killed (SIGKILL, by its PID) while its log already holds
/// rows past its last checkpoint. Resumed, it must end with the weights and the log of a run
/// that was never interrupted: the rows after the checkpoint are dropped and redone.
#[test]
fn a_run_killed_between_checkpoints_resumes_to_the_uninterrupted_result() {
    let dir = tmp("kill");
    let data = dir.join("data");
    ok(&dpvl(&[
        "synth",
        "--model",
        APE,
        "--out",
        data.to_str().unwrap(),
        "--count",
        "6",
        "--seed",
        "4",
    ]));
    let args = |run: &std::path::Path| -> Vec<String> {
        [
            "train",
            "--data",
            data.to_str().unwrap(),
            "--object",
            "1",
            "--out",
            run.to_str().unwrap(),
            "--size",
            "128x128",
            "--batch",
            "4",
            "--checkpoint-every",
            "3",
            "--max-steps",
            "7",
            "--precision",
            "fp32",
            "--seed",
            "5",
        ]
        .map(String::from)
        .to_vec()
    };
    let straight = dir.join("straight");
    ok(&std::process::Command::new(env!("CARGO_BIN_EXE_dpvl"))
        .args(args(&straight))
        .output()
        .unwrap());
    let killed = dir.join("killed");
    /// Kills the run however the test ends, so that a failed assertion leaves no process.
    struct KillOnDrop(std::process::Child);
    impl Drop for KillOnDrop {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let mut child = KillOnDrop(
        std::process::Command::new(env!("CARGO_BIN_EXE_dpvl"))
            .args(args(&killed))
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    // Steps 0-2 are logged and the checkpoint of step 3 written: kill during step 3 or 4,
    // before the next checkpoint (step 6).
    let start = std::time::Instant::now();
    while log_rows(&killed).len() < 4 {
        assert!(
            start.elapsed().as_secs() < 600,
            "the run never reached step 4"
        );
        assert!(
            child.0.try_wait().unwrap().is_none(),
            "the run ended before it was killed"
        );
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    // SIGKILL, by its PID: no handler runs, nothing is flushed or checkpointed.
    child.0.kill().unwrap();
    child.0.wait().unwrap();
    let (meta, _) = dpvl_net::checkpoint::load(&killed.join("checkpoint.safetensors")).unwrap();
    let logged = log_rows(&killed).len();
    assert!(
        meta.step == 3 && logged > meta.step,
        "the kill came too late to test the case: checkpoint at step {}, {logged} rows",
        meta.step
    );
    let mut resume = args(&killed);
    resume.push("--resume".into());
    ok(&std::process::Command::new(env!("CARGO_BIN_EXE_dpvl"))
        .args(&resume)
        .output()
        .unwrap());
    assert_eq!(log_rows(&killed), log_rows(&straight));
    assert_eq!(log_rows(&killed).len(), 7);
    let (_, a) = dpvl_net::checkpoint::load(&straight.join("checkpoint.safetensors")).unwrap();
    let (_, b) = dpvl_net::checkpoint::load(&killed.join("checkpoint.safetensors")).unwrap();
    assert_eq!(a.len(), b.len());
    for (name, t) in &a {
        assert!(
            t.equal(&b[name]),
            "{name} differs after the crash and resume"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Ctrl-C (SIGINT) between checkpoints: the run finishes its step, saves it, says how to go
/// on and ends by the signal; `--resume` goes on from the step it stopped at, none lost.
#[test]
fn ctrl_c_saves_the_last_step_and_resume_goes_on_from_it() {
    let dir = tmp("sigint");
    let data = dir.join("data");
    ok(&dpvl(&[
        "synth",
        "--model",
        APE,
        "--out",
        data.to_str().unwrap(),
        "--count",
        "4",
        "--seed",
        "3",
    ]));
    let run = dir.join("run");
    let args: Vec<String> = [
        "train",
        "--data",
        data.to_str().unwrap(),
        "--object",
        "1",
        "--out",
        run.to_str().unwrap(),
        "--size",
        "64x64",
        "--batch",
        "2",
        "--checkpoint-every",
        "1000",
        "--max-steps",
        "40",
        "--precision",
        "fp32",
    ]
    .map(String::from)
    .to_vec();
    let o = signalled(&args, &run, 2, "INT");
    let err = String::from_utf8_lossy(&o.stderr);
    // It ends by the signal, as a shell expects (a loop over runs stops at Ctrl-C).
    use std::os::unix::process::ExitStatusExt;
    assert_eq!(o.status.signal(), Some(2), "{:?}: {err}", o.status);
    assert!(
        err.contains("dpvl: training stopped by a signal (rerun with --resume to go on): step "),
        "{err}"
    );
    let meta = dpvl_net::checkpoint::load_meta(&run.join("checkpoint.safetensors")).unwrap();
    let logged = logged_steps(&run);
    assert!(meta.step >= 2 && meta.step < 40, "stopped at {}", meta.step);
    assert_eq!(meta.step, logged, "every logged step is in the checkpoint");
    assert!(err.contains(&format!("step {logged} is saved in")), "{err}");
    let mut resume = args.clone();
    resume.push("--resume".into());
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_dpvl"))
        .args(&resume)
        .output()
        .unwrap();
    assert!(ok(&o).contains("trained to step 40"));
    let log = std::fs::read_to_string(run.join("log.csv")).unwrap();
    let steps: Vec<usize> = log
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect();
    assert_eq!(
        steps,
        (0..40).collect::<Vec<_>>(),
        "each step once, in order"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_train_settings_are_errors() {
    let dir = tmp("bad");
    let d = dir.to_str().unwrap();
    let base = |extra: &[&'static str]| {
        let mut a = vec!["train", "--data", d, "--object", APE, "--out", d];
        a.extend_from_slice(extra);
        a
    };
    fails_cleanly(&dpvl(&base(&["--size", "100x100"])), "multiples of 8");
    fails_cleanly(&dpvl(&base(&["--size", "65536x65536"])), "at most 2048");
    fails_cleanly(&dpvl(&base(&["--size", "big"])), "HxW");
    if !tch::Cuda::is_available() {
        fails_cleanly(&dpvl(&base(&["--device", "cuda"])), "no CUDA device");
    }
    fails_cleanly(&dpvl(&base(&["--device", "tpu"])), "expected cpu or cuda");
    for m in [
        "--minutes=-1",
        "--minutes=nan",
        "--minutes=inf",
        "--minutes=0",
    ] {
        fails_cleanly(&dpvl(&base(&[m])), "--minutes must be");
    }
    // Photometric settings out of range, before any data is read.
    for (flag, needle) in [
        ("--jitter=0.1,0.1,0.05,0.9", "the hue jitter"),
        ("--jitter=1.5,0.1,0.05,0.05", "the brightness jitter"),
        ("--channel-gain=-0.1", "the channel gain"),
        ("--noise=nan", "the noise sigma"),
        ("--noise=100", "the noise sigma"),
    ] {
        fails_cleanly(&dpvl(&base(&[flag])), needle);
    }
    // Not four numbers: a usage error from the parser.
    for bad in ["--jitter=0.1,0.1", "--jitter=0.1,a,0.1,0.1"] {
        let o = dpvl(&base(&[bad]));
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{bad}: {err}");
        assert!(err.contains("--jitter"), "{bad}: {err}");
    }
    // A folder that is not a BOP dataset.
    fails_cleanly(&dpvl(&base(&[])), "no BOP scene");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Two synthetic ape images in `data`, with `extra` synth flags.
fn synth_ape(data: &std::path::Path, extra: &[&str]) {
    let mut args = vec![
        "synth",
        "--model",
        APE,
        "--out",
        data.to_str().unwrap(),
        "--count",
        "2",
    ];
    args.extend_from_slice(extra);
    ok(&dpvl(&args));
}

/// Running out of memory is a clear error with advice, not a panic (exit 101): 2048x2048
/// crops at batch 8 in fp32 under a 14 GB address-space limit, as the issue reproduced it.
#[test]
fn running_out_of_memory_is_an_error_not_a_panic() {
    let dir = tmp("oom");
    let data = dir.join("data");
    synth_ape(&data, &["--mode", "render"]);
    let o = std::process::Command::new("bash")
        .arg("-c")
        .arg(format!(
            "ulimit -v 14000000 && exec {} train --data {} --object 1 --out {} --size 2048x2048 --batch 8 --max-steps 1 --precision fp32",
            env!("CARGO_BIN_EXE_dpvl"),
            data.display(),
            dir.join("run").display()
        ))
        .output()
        .unwrap();
    fails_cleanly(&o, "ran out of memory");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("smaller image, --size or --batch"), "{err}");
    assert!(!err.contains("frame #"), "no C++ backtrace: {err}");
}

/// An allocation failure outside the commands' own guards ends with a message and exit 1, not
/// a silent exit 101: here `bench train`'s synthetic vector targets (4.8 GB for a batch of 16 at
/// 2048x2048, at the pixel bound, so allowed) under an 8 GB address-space limit, of which the
/// loaded libraries take about 3, made before the network's own guarded forward pass.
#[test]
fn running_out_of_memory_in_a_benchmark_is_an_error_too() {
    let o = std::process::Command::new("bash")
        .arg("-c")
        .arg(format!(
            "ulimit -v 8000000 && exec {} bench train --batch 16 --size 2048x2048 --steps 1 --warmup 0 --precision fp32",
            env!("CARGO_BIN_EXE_dpvl"),
        ))
        .output()
        .unwrap();
    fails_cleanly(&o, "the command ran out of memory");
}

/// An absurd --epochs means "until --max-steps", not an overflow (a panic in a debug build, 0
/// steps and "nothing to do" in a release one).
#[test]
fn an_absurd_epoch_count_trains_to_max_steps() {
    let dir = tmp("epochs");
    let data = dir.join("data");
    synth_ape(&data, &["--mode", "render"]);
    let out = ok(&train(
        &data,
        &dir.join("run"),
        &[
            "--size",
            "64x64",
            "--batch",
            "1",
            "--epochs",
            "18446744073709551615",
            "--max-steps",
            "1",
        ],
    ));
    assert!(out.contains("trained to step 1"), "{out}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A ground-truth pose that puts a keypoint behind the camera (a corrupt scene_gt.json) is
/// refused when the data is opened, naming the file, instead of becoming a NaN loss later.
#[test]
fn a_pose_behind_the_camera_is_refused_naming_the_image() {
    let dir = tmp("behind");
    let data = dir.join("data");
    synth_ape(&data, &["--mode", "render"]);
    let gt_path = data.join("train/000000/scene_gt.json");
    let mut gt: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&gt_path).unwrap()).unwrap();
    for (_, instances) in gt.as_object_mut().unwrap() {
        let t = &mut instances[0]["cam_t_m2c"][2];
        *t = serde_json::json!(-t.as_f64().unwrap());
    }
    std::fs::write(&gt_path, gt.to_string()).unwrap();
    let o = train(&data, &dir.join("run"), &["--max-steps", "1"]);
    fails_cleanly(&o, "behind the camera");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("rgb/00000"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// With no --size, `dpvl train` uses the recipe the shipped models and the zoom-in study use:
/// zoom-in windows at 96x96 with 10% negative windows, as the checkpoint's config records.
#[test]
fn the_default_recipe_is_zoom96_with_a_tenth_of_negative_windows() {
    let dir = tmp("default-recipe");
    let data = dir.join("data");
    synth_ape(&data, &[]);
    let run = dir.join("run");
    ok(&train(&data, &run, &["--batch", "2", "--max-steps", "1"]));
    let (meta, _) =
        dpvl_net::checkpoint::load(&run.join("checkpoint.safetensors")).expect("a checkpoint");
    let size: dpvl_net::samples::BatchSize =
        serde_json::from_value(meta.config["size"].clone()).unwrap();
    match size {
        dpvl_net::samples::BatchSize::Zoom(rule) => assert_eq!(rule.input, 96),
        other => panic!("the default size is {other:?}"),
    }
    assert_eq!(meta.config["background_crops"].as_f64(), Some(0.1));
    // PVNet's colour jitter, and no channel gains or noise unless asked for.
    let p: dpvl_net::train::Photometric =
        serde_json::from_value(meta.config["photometric"].clone()).unwrap();
    assert_eq!((p.brightness, p.contrast), (0.1, 0.1));
    assert_eq!((p.saturation, p.hue), (0.05, 0.05));
    assert_eq!((p.channel_gain, p.noise), (0.0, 0.0));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The schedule by default is one cosine sized to the run's budget (here --max-steps), which
/// the checkpoint stores; `--schedule pvnet` is PVNet's decay, which a resume without
/// `--schedule` keeps (as it does for runs saved before the choice existed); and a cosine
/// length does not go with PVNet's decay.
#[test]
fn the_default_schedule_is_a_cosine_over_the_run_and_a_resume_keeps_its_own() {
    let dir = tmp("schedule");
    let data = dir.join("data");
    synth_ape(&data, &[]);
    let config = |run: &std::path::Path| {
        let (meta, _) =
            dpvl_net::checkpoint::load(&run.join("checkpoint.safetensors")).expect("a checkpoint");
        meta.config
    };
    let cosine = dir.join("cosine");
    ok(&train(
        &data,
        &cosine,
        &["--batch", "2", "--max-steps", "2"],
    ));
    let c = config(&cosine);
    assert_eq!(c["cosine_to_budget"].as_bool(), Some(true), "{c}");
    assert_eq!(c["cosine_steps"].as_u64(), Some(2), "{c}");
    // Resumed with more steps, it stays on its curve and says so.
    let more = train(
        &data,
        &cosine,
        &["--batch", "2", "--max-steps", "3", "--resume"],
    );
    ok(&more);
    let err = String::from_utf8_lossy(&more.stderr);
    assert!(err.contains("sized to 2 steps"), "{err}");
    assert_eq!(config(&cosine)["cosine_steps"].as_u64(), Some(2));

    let pvnet = dir.join("pvnet");
    let flags = ["--batch", "2", "--max-steps", "1", "--schedule", "pvnet"];
    ok(&train(&data, &pvnet, &flags));
    let c = config(&pvnet);
    assert_eq!(c["cosine_to_budget"].as_bool(), Some(false), "{c}");
    assert!(c["cosine_steps"].is_null(), "{c}");
    ok(&train(
        &data,
        &pvnet,
        &["--batch", "2", "--max-steps", "2", "--resume"],
    ));
    assert_eq!(config(&pvnet)["cosine_to_budget"].as_bool(), Some(false));

    let o = train(
        &data,
        &dir.join("both"),
        &[
            "--max-steps",
            "1",
            "--schedule",
            "pvnet",
            "--cosine-steps",
            "5",
        ],
    );
    fails_cleanly(&o, "--schedule pvnet");

    // A resume that changes the schedule's kind is refused, and told which flags keep it.
    let resume = |run: &std::path::Path, more: &[&str]| {
        let mut flags = vec!["--batch", "2", "--max-steps", "4", "--resume"];
        flags.extend_from_slice(more);
        train(&data, run, &flags)
    };
    let before = std::fs::read(cosine.join("checkpoint.safetensors")).unwrap();
    let o = resume(&cosine, &["--cosine-steps", "5"]);
    fails_cleanly(&o, "sized to its budget when it started (2 steps)");
    fails_cleanly(&o, "resume without --cosine-steps and --schedule");
    let o = resume(&cosine, &["--schedule", "pvnet"]);
    fails_cleanly(&o, "resume without --cosine-steps and --schedule");
    assert_eq!(
        std::fs::read(cosine.join("checkpoint.safetensors")).unwrap(),
        before,
        "a refused resume leaves the checkpoint as it was"
    );
    fails_cleanly(
        &resume(&pvnet, &["--schedule", "cosine"]),
        "follows PVNet's decay; resume without --schedule",
    );
    fails_cleanly(
        &resume(&pvnet, &["--cosine-steps", "5"]),
        "follows PVNet's decay; resume without --cosine-steps",
    );
    let fixed = dir.join("fixed");
    let flags = ["--batch", "2", "--max-steps", "1", "--cosine-steps", "3"];
    ok(&train(&data, &fixed, &flags));
    for more in [&[][..], &["--schedule", "cosine"], &["--cosine-steps", "4"]] {
        fails_cleanly(
            &resume(&fixed, more),
            "follows the cosine of --cosine-steps 3; resume with --cosine-steps 3",
        );
    }
    ok(&resume(&fixed, &["--cosine-steps", "3"]));
    std::fs::remove_dir_all(&dir).unwrap();
}
