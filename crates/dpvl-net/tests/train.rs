//! Training end to end on a tiny synthetic set: resume is exact, and bad input stops with a
//! clear error.

use dpvl_data::Mesh;
use dpvl_geometry::object_keypoints;
use dpvl_net::samples::{BatchSize, TrainingSet};
use dpvl_net::train::{checkpoint_path, train, Model, ObjectSpec, RunOptions, TrainConfig};
use dpvl_render::background::Backgrounds;
use dpvl_render::compose::{Mode, SceneObject, SynthConfig};
use dpvl_render::dataset::{write_synthetic_dataset, SynthJob};
use std::path::{Path, PathBuf};

const APE: &[u8] = include_bytes!("../../../assets/models/obj_000001.ply");

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dpvl-train-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn dataset(dir: &Path, count: usize, mode: Mode) -> PathBuf {
    let mesh = Mesh::parse_ply(APE, "ape").unwrap();
    let target = SceneObject::new(1, mesh).unwrap();
    let cfg = SynthConfig {
        mode,
        ..Default::default()
    };
    let job = SynthJob {
        cfg,
        count,
        seed: 1,
        target: &target,
        distractors: &[],
        backgrounds: &Backgrounds::Procedural,
    };
    let out = dir.join("data");
    write_synthetic_dataset(&out, &job, |_| {}).unwrap();
    out
}

fn training_set(data: &Path, obj_id: u32) -> anyhow::Result<TrainingSet> {
    let mesh = Mesh::parse_ply(APE, "ape").unwrap();
    TrainingSet::open(
        &[data.to_path_buf()],
        obj_id,
        object_keypoints(&mesh.vertices_f64()).unwrap(),
    )
}

fn small_config() -> TrainConfig {
    TrainConfig {
        batch: 2,
        size: BatchSize::Fixed(64, 64),
        checkpoint_every: 1,
        epochs: 10,
        ..Default::default()
    }
}

fn object() -> ObjectSpec {
    ObjectSpec {
        obj_id: 1,
        diameter: 102.099,
        symmetric: false,
        model_box: [[-37.9, -38.8, -45.9], [37.9, 38.8, 45.9]],
    }
}

/// Trains `run` up to `steps` steps in all, with no progress callback.
fn run_steps(
    set: &TrainingSet,
    cfg: &TrainConfig,
    run: &Path,
    resume: bool,
    steps: usize,
) -> anyhow::Result<Model> {
    let opts = RunOptions {
        resume,
        max_steps: Some(steps),
        ..Default::default()
    };
    train(set, &object(), cfg, run, &opts, |_, _| {})
}

fn weights(m: &Model) -> Vec<(String, Vec<f32>)> {
    m.variables()
        .into_iter()
        .map(|(n, t)| {
            (
                n,
                Vec::<f32>::try_from(t.to_kind(tch::Kind::Float).flatten(0, -1)).unwrap(),
            )
        })
        .collect()
}

#[test]
fn a_resumed_run_equals_an_uninterrupted_one() {
    check_resume("resume", small_config());
}

/// GradNorm's task weights and their optimiser resume exactly too, and are logged.
#[test]
fn a_resumed_gradnorm_run_equals_an_uninterrupted_one() {
    let cfg = TrainConfig {
        balance: dpvl_net::train::Balance::GradNorm,
        ..small_config()
    };
    let log = check_resume("resume-gradnorm", cfg);
    let rows: Vec<(f64, f64)> = log_column(&log, "weight_seg")
        .into_iter()
        .zip(log_column(&log, "weight_vector"))
        .collect();
    assert_eq!(rows.len(), 4);
    assert_eq!(rows[0], (1.0, 1.0), "GradNorm starts from equal weights");
    for (a, b) in &rows {
        assert!(
            (a + b - 2.0).abs() < 1e-9,
            "weights {a} + {b} should sum to 2"
        );
    }
    assert!(
        rows[1..].iter().all(|r| r.0 != 1.0),
        "the weights move: {rows:?}"
    );
}

/// A run stopped by its deadline part way through an epoch scores the held-out set before it
/// stops, so the last row of its validation log is the saved weights', not an older epoch's.
#[test]
fn a_run_out_of_time_validates_the_weights_it_saves() {
    let dir = tmp("deadline-val");
    let data = dataset(&dir, 6, Mode::Render);
    let set = std::sync::Arc::new(training_set(&data, 1).unwrap());
    let validation = dpvl_net::train::Validation {
        set: set.clone(),
        crops: 2,
    };
    let opts = RunOptions {
        // Already past: the first step is the last, and an epoch is 3 steps.
        deadline: Some(std::time::Instant::now()),
        validation: Some(validation),
        ..Default::default()
    };
    let run = dir.join("run");
    train(&set, &object(), &small_config(), &run, &opts, |_, _| {}).unwrap();
    let log = std::fs::read_to_string(dpvl_net::train::log_path(&run)).unwrap();
    assert_eq!(log.lines().count(), 1 + 1, "one step: {log}");
    let val = std::fs::read_to_string(dpvl_net::train::val_log_path(&run)).unwrap();
    let rows: Vec<&str> = val.lines().skip(1).collect();
    assert_eq!(rows.len(), 1, "one validation, at the deadline: {val}");
    assert_eq!(rows[0].split(',').nth(1), Some("1"), "at step 1: {val}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A run asked to stop (as Ctrl-C does) between checkpoints saves the step it was in and
/// fails with `Interrupted`; resumed, it ends with the weights of a run never stopped.
#[test]
fn a_run_asked_to_stop_saves_its_last_step_and_resumes_exactly() {
    use std::sync::atomic::{AtomicBool, Ordering};
    let dir = tmp("stop");
    let data = dataset(&dir, 6, Mode::Paste);
    let set = training_set(&data, 1).unwrap();
    // No checkpoint falls on the steps run: only the stop can save one.
    let cfg = TrainConfig {
        checkpoint_every: 100,
        ..small_config()
    };
    let straight = run_steps(&set, &cfg, &dir.join("a"), false, 4).unwrap();
    let stop = std::sync::Arc::new(AtomicBool::new(false));
    let run = dir.join("b");
    let opts = RunOptions {
        max_steps: Some(4),
        stop: Some(stop.clone()),
        ..Default::default()
    };
    // The signal comes during the second step (index 1).
    let e = train(&set, &object(), &cfg, &run, &opts, |r, _| {
        if r.step == 1 {
            stop.store(true, Ordering::SeqCst)
        }
    })
    .err()
    .expect("a stopped run is an error");
    let i = e
        .downcast_ref::<dpvl_net::train::Interrupted>()
        .unwrap_or_else(|| panic!("not Interrupted: {e:#}"));
    assert_eq!(i.step, 2, "{e}");
    assert_eq!(i.checkpoint, checkpoint_path(&run));
    let meta = dpvl_net::checkpoint::load_meta(&checkpoint_path(&run)).unwrap();
    assert_eq!(meta.step, 2, "the checkpoint holds both steps run");
    let resumed = run_steps(&set, &cfg, &run, true, 4).unwrap();
    assert_eq!(weights(&straight), weights(&resumed));
    // Asked to stop at the last step, or at the deadline, there is nothing to lose: the run
    // simply ends, as it would have.
    let asked = || Some(std::sync::Arc::new(AtomicBool::new(true)));
    let last = RunOptions {
        max_steps: Some(1),
        stop: asked(),
        ..Default::default()
    };
    train(&set, &object(), &cfg, &dir.join("c"), &last, |_, _| {}).unwrap();
    let deadline = RunOptions {
        max_steps: Some(4),
        deadline: Some(std::time::Instant::now()),
        stop: asked(),
        ..Default::default()
    };
    train(&set, &object(), &cfg, &dir.join("d"), &deadline, |_, _| {}).unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
}

/// One unreadable image in the set costs a warning, not the run (the steps that draw it would
/// fail again at every resume); a set that turns unreadable part way stops the run with a
/// checkpoint of every step it ran.
#[test]
fn a_bad_image_is_skipped_and_a_failing_set_keeps_the_steps_run() {
    let dir = tmp("bad-image");
    let data = dataset(&dir, 6, Mode::Paste);
    let rgb = |i: usize| data.join(format!("train/000000/rgb/{i:06}.png"));
    let set = training_set(&data, 1).unwrap();
    // Truncated, as a copy stopped half-way leaves it.
    let bytes = std::fs::read(rgb(2)).unwrap();
    std::fs::write(rgb(2), &bytes[..bytes.len() / 3]).unwrap();
    assert!(set.load(2).is_err());
    // A visible mask with no pixel (a set without scene_gt_info.json can hold one) would be
    // trained on as "no object here": skipped the same way.
    let mask4 = data.join("train/000000/mask_visib/000004_000000.png");
    let (w, h) = image::image_dimensions(&mask4).unwrap();
    let kept = std::fs::read(&mask4).unwrap();
    image::GrayImage::new(w, h).save(&mask4).unwrap();
    let e = set.load(4).unwrap_err().to_string();
    assert!(e.contains("the visible mask is empty"), "{e}");
    assert_eq!(
        set.load_or_next(4).unwrap().image,
        set.load(5).unwrap().image
    );
    std::fs::write(&mask4, kept).unwrap();
    let next = set.load_or_next(2).unwrap();
    assert_eq!(
        next.image,
        set.load(3).unwrap().image,
        "the next sample stands in"
    );
    let cfg = TrainConfig {
        checkpoint_every: 100,
        ..small_config()
    };
    // 8 steps of 2 from 6 samples: the bad one is drawn.
    run_steps(&set, &cfg, &dir.join("skip"), false, 8).unwrap();
    // Every image unreadable from the first step's end on: the run stops at a later batch.
    let run = dir.join("fails");
    let opts = RunOptions {
        max_steps: Some(50),
        ..Default::default()
    };
    let e = train(&set, &object(), &cfg, &run, &opts, |r, _| {
        if r.step == 0 {
            for i in 0..6 {
                std::fs::write(rgb(i), b"not a png").unwrap();
            }
        }
    })
    .err()
    .expect("an unreadable set ends the run");
    let msg = format!("{e:#}");
    assert!(
        msg.contains("cannot be read") && msg.contains("holds the steps before it"),
        "{msg}"
    );
    let meta = dpvl_net::checkpoint::load_meta(&checkpoint_path(&run)).unwrap();
    let logged = std::fs::read_to_string(run.join("log.csv"))
        .unwrap()
        .lines()
        .count()
        - 1;
    assert!(meta.step >= 1, "{msg}");
    assert_eq!(meta.step, logged, "every step run is in the checkpoint");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A pipe where an image or a mask should be is refused unread, naming it: opening one blocks
/// until a writer comes, so the set's opening (an image's size) or a sample's load hung.
/// Run on a thread, so that a hang fails the test.
#[test]
fn a_pipe_in_a_training_set_is_refused_not_read() {
    let dir = tmp("pipe");
    let data = dataset(&dir, 3, Mode::Paste);
    let mkfifo = |p: &Path| {
        std::fs::remove_file(p).unwrap();
        dpvl_data::testdata::make_fifo(p);
    };
    let within_a_timeout = |f: Box<dyn FnOnce() -> String + Send>| {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || tx.send(f()).unwrap());
        rx.recv_timeout(std::time::Duration::from_secs(20))
            .expect("reading a pipe hung")
    };
    // A mask made a pipe after the set was opened (opening takes only regular files).
    let set = training_set(&data, 1).unwrap();
    let mask = data.join("train/000000/mask_visib/000001_000000.png");
    mkfifo(&mask);
    let e = within_a_timeout(Box::new(move || set.load(1).unwrap_err().to_string()));
    assert!(
        e.contains("000001_000000.png: is not a regular file"),
        "{e}"
    );
    std::fs::remove_file(&mask).unwrap();
    std::fs::copy(
        data.join("train/000000/mask_visib/000000_000000.png"),
        &mask,
    )
    .unwrap();
    let rgb = data.join("train/000000/rgb/000002.png");
    mkfifo(&rgb);
    let d = data.clone();
    let e = within_a_timeout(Box::new(move || {
        format!("{:#}", training_set(&d, 1).err().unwrap())
    }));
    assert!(e.contains("000002.png: is not a regular file"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Visible masks of another size than their images (photos resized after `render-gt` made the
/// masks): one is skipped when loaded, as an unreadable one is; a set of nothing else is
/// refused as it opens, naming one, where it failed at the first batch with "unreadable
/// samples in a row".
#[test]
fn masks_of_another_size_than_their_images_are_skipped_or_refused() {
    let dir = tmp("mask-size");
    let data = dataset(&dir, 3, Mode::Paste);
    let mask = |i: usize| data.join(format!("train/000000/mask_visib/{i:06}_000000.png"));
    image::GrayImage::new(320, 240).save(mask(2)).unwrap();
    let set = training_set(&data, 1).unwrap();
    let e = format!("{:#}", set.load(2).err().unwrap());
    assert!(e.contains("000002_000000.png"), "{e}");
    assert!(set.load(1).is_ok());
    for i in 0..2 {
        image::GrayImage::new(320, 240).save(mask(i)).unwrap();
    }
    let e = format!("{:#}", training_set(&data, 1).err().unwrap());
    assert!(
        e.contains("_000000.png is 320x240 but its image") && e.contains(".png is 640x480"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The whole-image segmentation IoU (`train --val`'s val.json) takes images whose sides are
/// not multiples of the network's stride, as T-LESS's 720x540 are: padded, and scored on the
/// image's own pixels only.
#[test]
fn whole_image_iou_takes_sides_that_are_not_multiples_of_8() {
    let dir = tmp("iou-size");
    let data = dataset(&dir, 2, Mode::Render);
    std::fs::remove_file(data.join("camera.json")).unwrap();
    let scene = data.join("train/000000");
    for sub in ["rgb", "mask_visib", "mask"] {
        for entry in std::fs::read_dir(scene.join(sub)).unwrap() {
            let p = entry.unwrap().path();
            let img = image::open(&p).unwrap();
            img.resize_exact(100, 60, image::imageops::FilterType::Nearest)
                .save(&p)
                .unwrap();
        }
    }
    let set = training_set(&data, 1).unwrap();
    assert_eq!(set.image_size, (100, 60));
    let model = Model::new(tch::Device::Cpu, 0);
    let iou = dpvl_net::train::segmentation_iou(&model, &set, 2).unwrap();
    assert!((0.0..=1.0).contains(&iou), "{iou}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// With a warm-up the logged learning rate climbs linearly to its value, and a resumed run
/// carries on the same climb.
#[test]
fn the_learning_rate_warms_up_linearly_and_resumes_on_the_same_line() {
    let dir = tmp("warmup");
    let data = dataset(&dir, 6, Mode::Paste);
    let set = training_set(&data, 1).unwrap();
    let cfg = TrainConfig {
        warmup_steps: 4,
        lr: 1e-3,
        ..small_config()
    };
    run_steps(&set, &cfg, &dir.join("run"), false, 2).unwrap();
    run_steps(&set, &cfg, &dir.join("run"), true, 5).unwrap();
    assert_logged_rates(&dir.join("run"), &[0.25e-3, 0.5e-3, 0.75e-3, 1e-3, 1e-3]);
}

/// With `cosine_steps` the logged learning rate follows the cosine from `lr` to `lr_min`, under
/// the warm-up, holds the floor after it, and a resumed run stays on the curve; a resume with
/// another length is refused, since it would bend the curve mid-run.
#[test]
fn the_cosine_schedule_is_logged_resumed_and_fixed_for_the_run() {
    let dir = tmp("cosine");
    let data = dataset(&dir, 6, Mode::Paste);
    let set = training_set(&data, 1).unwrap();
    let cfg = TrainConfig {
        warmup_steps: 2,
        cosine_steps: Some(4),
        lr: 1e-3,
        lr_min: 1e-4,
        ..small_config()
    };
    let run = dir.join("run");
    run_steps(&set, &cfg, &run, false, 3).unwrap();
    run_steps(&set, &cfg, &run, true, 6).unwrap();
    let cos = |s: f64| cosine_1e3_to_1e4(4.0, s);
    assert_logged_rates(
        &run,
        &[cos(0.0) / 2.0, cos(1.0), cos(2.0), cos(3.0), 1e-4, 1e-4],
    );
    let other = TrainConfig {
        cosine_steps: Some(8),
        ..cfg.clone()
    };
    let e = run_steps(&set, &other, &run, true, 7)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("cosine_steps"), "{e}");
    let zero = TrainConfig {
        cosine_steps: Some(0),
        ..cfg
    };
    let e = run_steps(&set, &zero, &dir.join("zero"), false, 1)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("--cosine-steps"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The rate a cosine from 1e-3 to 1e-4 over `n` steps gives at `step`, written out here
/// rather than taken from the library it checks.
fn cosine_1e3_to_1e4(n: f64, step: f64) -> f64 {
    1e-4 + 0.9e-3 * 0.5 * (1.0 + (std::f64::consts::PI * step / n).cos())
}

/// The cosine the checkpoint says the run follows.
fn stored_cosine(run: &Path) -> Option<usize> {
    let (meta, _) = dpvl_net::checkpoint::load(&checkpoint_path(run)).unwrap();
    let cfg: TrainConfig = serde_json::from_value(meta.config).unwrap();
    cfg.cosine_steps
}

/// `cosine_to_budget` sizes the cosine to the run's budget when it starts (here --max-steps),
/// stores the length, and a resumed run given more steps stays on that curve (the floor after
/// it) instead of sizing it again, which would bend the curve mid-run.
#[test]
fn a_cosine_sized_to_the_steps_is_kept_on_resume() {
    let dir = tmp("cosine-budget");
    let data = dataset(&dir, 6, Mode::Paste);
    let set = training_set(&data, 1).unwrap();
    let cfg = TrainConfig {
        cosine_to_budget: true,
        lr: 1e-3,
        lr_min: 1e-4,
        ..small_config()
    };
    let run = dir.join("run");
    run_steps(&set, &cfg, &run, false, 4).unwrap();
    assert_eq!(stored_cosine(&run), Some(4));
    run_steps(&set, &cfg, &run, true, 6).unwrap();
    assert_eq!(stored_cosine(&run), Some(4));
    let cos = |s: f64| cosine_1e3_to_1e4(4.0, s);
    assert_logged_rates(&run, &[cos(0.0), cos(1.0), cos(2.0), cos(3.0), 1e-4, 1e-4]);
    // A deadline too with fewer steps than the probe needs: sized to the steps at once, not
    // left at --lr for want of a measured speed.
    let far = RunOptions {
        deadline: Some(std::time::Instant::now() + std::time::Duration::from_secs(3600)),
        max_steps: Some(4),
        ..Default::default()
    };
    train(&set, &object(), &cfg, &dir.join("both"), &far, |_, _| {}).unwrap();
    assert_eq!(stored_cosine(&dir.join("both")), Some(4));
    assert_logged_rates(&dir.join("both"), &[cos(0.0), cos(1.0), cos(2.0), cos(3.0)]);
    // Without a budget in steps, the epochs' end is the budget: 2 epochs of 3 batches.
    let epochs = TrainConfig { epochs: 2, ..cfg };
    train(
        &set,
        &object(),
        &epochs,
        &dir.join("epochs"),
        &RunOptions::default(),
        |_, _| {},
    )
    .unwrap();
    assert_eq!(stored_cosine(&dir.join("epochs")), Some(6));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// With a deadline, the cosine is sized from the speed of the run's first steps: until then
/// the rate follows the cosine over the run's steps, from then on a cosine of the stored
/// length, whose steps fit before the deadline, and a resumed run keeps that length.
#[test]
fn a_cosine_sized_to_a_deadline_is_measured_then_stored() {
    let dir = tmp("cosine-deadline");
    let data = dataset(&dir, 6, Mode::Paste);
    let set = training_set(&data, 1).unwrap();
    let cfg = TrainConfig {
        cosine_to_budget: true,
        lr: 1e-3,
        lr_min: 1e-4,
        epochs: 100_000,
        checkpoint_every: 100_000,
        ..small_config()
    };
    let run = dir.join("run");
    // Long enough for the 23 steps of the probe and as many again in a debug build on a busy
    // 2-core machine (0.2-0.4 s a step alone, more beside the other tests).
    let budget = std::time::Duration::from_secs(45);
    let t0 = std::time::Instant::now();
    let opts = RunOptions {
        deadline: Some(t0 + budget),
        ..Default::default()
    };
    train(&set, &object(), &cfg, &run, &opts, |_, _| {}).unwrap();
    let seconds = t0.elapsed().as_secs_f64();
    let log = std::fs::read_to_string(run.join("log.csv")).unwrap();
    let lrs = log_column(&log, "lr");
    let n = stored_cosine(&run).expect("the cosine was not sized");
    // Sized after 3 + 20 steps, to at least one step more.
    assert!(
        n > 23 && lrs.len() > 23,
        "{n} steps sized, {} run",
        lrs.len()
    );
    let cos = |s: usize| cosine_1e3_to_1e4(n as f64, s as f64);
    for (step, got) in lrs.iter().enumerate() {
        let want = match step {
            // Until the probe, the cosine over the epochs' 300,000 steps.
            s if s < 23 => cosine_1e3_to_1e4(3e5, s as f64),
            s if s < n => cos(s),
            _ => 1e-4,
        };
        assert!(
            (got - want).abs() < 1e-12,
            "step {step}: {got} against {want} ({n} steps)"
        );
    }
    // The steps sized are those the speed fits: the run, stopped by its deadline, ran about
    // as many. (Loose: a test machine's speed moves while tests share it.)
    let ran = lrs.len() as f64;
    assert!(
        seconds >= budget.as_secs_f64() && (0.25..4.0).contains(&(n as f64 / ran)),
        "{n} sized, {ran} run in {seconds:.1} s"
    );
    let more = RunOptions {
        resume: true,
        // Past both the steps run and the cosine: one sized again would be this long.
        max_steps: Some(n.max(lrs.len()) + 5),
        ..Default::default()
    };
    train(&set, &object(), &cfg, &run, &more, |_, _| {}).unwrap();
    assert_eq!(stored_cosine(&run), Some(n));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A checkpoint whose optimiser state or GradNorm weights were damaged is refused on resume
/// with an error naming it, instead of a panic inside libtorch or an index out of bounds.
#[test]
fn a_damaged_optimiser_state_is_refused_on_resume() {
    let dir = tmp("damaged-state");
    let data = dataset(&dir, 4, Mode::Paste);
    let set = training_set(&data, 1).unwrap();
    let cfg = TrainConfig {
        balance: dpvl_net::train::Balance::GradNorm,
        ..small_config()
    };
    let run = dir.join("run");
    run_steps(&set, &cfg, &run, false, 1).unwrap();
    let ckpt = checkpoint_path(&run);
    let (meta, tensors) = dpvl_net::checkpoint::load(&ckpt).unwrap();
    let named = |replace: Option<&str>| -> Vec<(String, tch::Tensor)> {
        tensors
            .iter()
            .map(|(n, t)| match replace {
                Some(r) if n == r => (n.clone(), tch::Tensor::zeros([3], tch::kind::FLOAT_CPU)),
                _ => (n.clone(), t.shallow_clone()),
            })
            .collect()
    };
    let adam = tensors
        .keys()
        .find(|n| n.starts_with("adam.m."))
        .unwrap()
        .clone();
    dpvl_net::checkpoint::save(&ckpt, &meta, &named(Some(&adam))).unwrap();
    let e = run_steps(&set, &cfg, &run, true, 2)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("optimiser state"), "{e}");

    let mut bad = meta.clone();
    bad.gradnorm.as_mut().unwrap().weights = vec![];
    dpvl_net::checkpoint::save(&ckpt, &bad, &named(None)).unwrap();
    let e = run_steps(&set, &cfg, &run, true, 2)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("GradNorm"), "{e}");
    // The intact state still resumes.
    dpvl_net::checkpoint::save(&ckpt, &meta, &named(None)).unwrap();
    run_steps(&set, &cfg, &run, true, 2).unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Runs 4 steps straight and 2 + 2 with a resume in between, and checks that both end with
/// the same weights and log. Returns the log of the straight run.
fn check_resume(name: &str, cfg: TrainConfig) -> String {
    let dir = tmp(name);
    let data = dataset(&dir, 6, Mode::Paste);
    let mut set = training_set(&data, 1).unwrap();
    if cfg.amodal {
        set = set.with_full_masks().unwrap();
    }
    let straight = run_steps(&set, &cfg, &dir.join("a"), false, 4).unwrap();
    // The "killed" run stops after 2 steps (its checkpoint is the last thing it wrote) ...
    let _ = run_steps(&set, &cfg, &dir.join("b"), false, 2).unwrap();
    // ... and resumes for the other 2.
    let mut steps = vec![];
    let resumed = train(
        &set,
        &object(),
        &cfg,
        &dir.join("b"),
        &RunOptions {
            resume: true,
            max_steps: Some(4),
            ..Default::default()
        },
        |r, _| steps.push(r.step),
    )
    .unwrap();
    assert_eq!(steps, vec![2, 3]);
    let (wa, wb) = (weights(&straight), weights(&resumed));
    let diffs: Vec<(String, f32)> = wa
        .iter()
        .zip(&wb)
        .filter(|(a, b)| a.1 != b.1)
        .map(|(a, b)| {
            (
                a.0.clone(),
                a.1.iter()
                    .zip(&b.1)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0.0f32, f32::max),
            )
        })
        .collect();
    assert!(
        diffs.is_empty(),
        "resume is not bit-exact: {} of {} tensors differ, e.g. {:?}",
        diffs.len(),
        wa.len(),
        &diffs[..diffs.len().min(5)]
    );
    // The logs agree too, row for row.
    let la = std::fs::read_to_string(dir.join("a/log.csv")).unwrap();
    let lb = std::fs::read_to_string(dir.join("b/log.csv")).unwrap();
    // All but the speed column.
    let speed = la
        .lines()
        .next()
        .unwrap()
        .split(',')
        .position(|c| c == "images_per_s")
        .unwrap();
    let strip = |s: &str| {
        s.lines()
            .map(|l| {
                let mut f: Vec<&str> = l.split(',').collect();
                f.remove(speed);
                f.join(",")
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(strip(&la), strip(&lb));
    // Without --resume an existing run is not overwritten; with other settings it is refused.
    assert!(run_steps(&set, &cfg, &dir.join("b"), false, 4).is_err());
    let other = TrainConfig { lambda: 0.0, ..cfg };
    let e = run_steps(&set, &other, &dir.join("b"), true, 5)
        .err()
        .unwrap();
    assert!(e.to_string().contains("other settings: lambda"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
    la
}

/// An amodal run (the second head, on the whole silhouettes) saves its head, resumes
/// bit-exactly, and is refused a set without whole silhouettes, or a dataset without them.
#[test]
fn an_amodal_run_saves_its_head_and_resumes_exactly() {
    let cfg = TrainConfig {
        amodal: true,
        ..small_config()
    };
    check_resume("amodal", cfg.clone());
    let dir = tmp("amodal-refused");
    let data = dataset(&dir, 2, Mode::Paste);
    let plain = training_set(&data, 1).unwrap();
    let e = run_steps(&plain, &cfg, &dir.join("a"), false, 1)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("whole silhouettes"), "{e}");
    let m = run_steps(
        &plain.with_full_masks().unwrap(),
        &cfg,
        &dir.join("b"),
        false,
        1,
    )
    .unwrap();
    assert!(m.net.has_amodal());
    let (_, saved) = dpvl_net::checkpoint::load(&checkpoint_path(&dir.join("b"))).unwrap();
    assert!(saved.contains_key("model.amodal.weight") && saved.contains_key("model.amodal.bias"));
    std::fs::remove_dir_all(data.join("train/000000/mask")).unwrap();
    let e = training_set(&data, 1)
        .unwrap()
        .with_full_masks()
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("mask") && e.contains("whole-silhouette"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Extending a run is the common reason to resume: a run stopped at its last epoch goes on
/// with more epochs, and ends where a run given those epochs from the start ends.
#[test]
fn a_run_resumed_with_more_epochs_equals_one_that_had_them_from_the_start() {
    let dir = tmp("extend");
    let data = dataset(&dir, 3, Mode::Render);
    let set = training_set(&data, 1).unwrap();
    // 3 images at batch 2: 2 steps an epoch.
    let short = TrainConfig {
        epochs: 1,
        ..small_config()
    };
    let long = TrainConfig {
        epochs: 2,
        checkpoint_every: 3,
        ..small_config()
    };
    let whole = run_steps(&set, &long, &dir.join("whole"), false, 100).unwrap();
    run_steps(&set, &short, &dir.join("extended"), false, 100).unwrap();
    let extended = run_steps(&set, &long, &dir.join("extended"), true, 100).unwrap();
    let log = std::fs::read_to_string(dpvl_net::train::log_path(&dir.join("extended"))).unwrap();
    assert_eq!(log.lines().count(), 1 + 4, "{log}");
    assert_eq!(weights(&whole), weights(&extended));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_training_input_is_a_clear_error() {
    let dir = tmp("bad");
    let data = dataset(&dir, 3, Mode::Render);
    // No instance of the object.
    let e = training_set(&data, 99).err().unwrap();
    assert!(
        e.to_string().contains("no visible instance of object 99"),
        "{e}"
    );
    // Images of mixed sizes.
    let rgb = data.join("train/000000/rgb/000001.png");
    image::RgbImage::new(320, 240).save(&rgb).unwrap();
    let e = training_set(&data, 1).err().unwrap();
    assert!(e.to_string().contains("must share one size"), "{e}");
    let data = dataset(&dir, 3, Mode::Render);
    let set = training_set(&data, 1).unwrap();
    // No step to run: refused rather than "trained" with no checkpoint written.
    let e = run_steps(&set, &small_config(), &dir.join("zero"), false, 0)
        .err()
        .unwrap();
    assert!(
        e.to_string().contains("--max-steps must be at least 1"),
        "{e}"
    );
    // A corrupt checkpoint.
    let run = dir.join("corrupt");
    std::fs::create_dir_all(&run).unwrap();
    std::fs::write(checkpoint_path(&run), b"not a checkpoint").unwrap();
    let e = run_steps(&set, &small_config(), &run, true, 1)
        .err()
        .unwrap();
    assert!(e.to_string().contains("checkpoint"), "{e}");
    // Learning rates that are no learning rate.
    for lr in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let cfg = TrainConfig {
            lr,
            ..small_config()
        };
        let e = run_steps(&set, &cfg, &dir.join("lr"), false, 1)
            .err()
            .unwrap();
        assert!(
            e.to_string().contains("--lr must be a positive number"),
            "{e}"
        );
    }
    // A NaN loss: an absurd learning rate blows the weights up after the first step.
    let run = dir.join("nan");
    let cfg = TrainConfig {
        lr: 1e30,
        lr_min: 1e30,
        ..small_config()
    };
    let e = run_steps(&set, &cfg, &run, false, 6).err().unwrap();
    let msg = e.to_string();
    assert!(
        msg.contains("at step") && msg.contains("last good checkpoint"),
        "{msg}"
    );
    assert!(
        checkpoint_path(&run).is_file(),
        "the last good checkpoint is kept"
    );
    let (meta, _) = dpvl_net::checkpoint::load(&checkpoint_path(&run)).unwrap();
    assert!(msg.contains(&format!("from step {}", meta.step)), "{msg}");
    // A rate beyond f32 makes the first step's weights infinite while its loss was finite: the
    // checkpoint after it is not written (nothing that would not load), and the run says so.
    let run = dir.join("inf");
    let cfg = TrainConfig {
        lr: 1e39,
        lr_min: 1e39,
        ..small_config()
    };
    let e = run_steps(&set, &cfg, &run, false, 6).err().unwrap();
    assert!(format!("{e:#}").contains("not written, model."), "{e:#}");
    assert!(!checkpoint_path(&run).exists(), "a diverged checkpoint");
    // Settings that cannot train.
    for (cfg, want) in [
        (
            TrainConfig {
                background_crops: 1.5,
                ..small_config()
            },
            "background crops",
        ),
        (
            TrainConfig {
                lambda: f64::NAN,
                ..small_config()
            },
            "lambda",
        ),
        (
            TrainConfig {
                lambda: 0.0,
                vector_loss: false,
                ..small_config()
            },
            "nothing would train the vectors",
        ),
        (
            TrainConfig {
                size: BatchSize::Fixed(65536, 65536),
                ..small_config()
            },
            "at most 2048",
        ),
        (
            TrainConfig {
                size: BatchSize::Fixed(2048, 2048),
                batch: 17,
                ..small_config()
            },
            "Mpx, more than",
        ),
        (
            // 2^52 windows of 64x64 are 2^64 px, which a plain product wraps to 0.
            TrainConfig {
                batch: 1 << 52,
                ..small_config()
            },
            "Mpx, more than",
        ),
    ] {
        let e = run_steps(&set, &cfg, &dir.join("bad-config"), false, 1)
            .err()
            .unwrap();
        assert!(e.to_string().contains(want), "{e}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A keypoint in front of the camera but within a millimetre of its plane projects far off
/// the image, where the losses blow up: refused when the set is opened, as one behind the
/// camera is. Two millimetres in front, on the optical axis, is a keypoint like any other.
#[test]
fn a_keypoint_at_the_camera_plane_is_refused() {
    let dir = tmp("near-plane");
    let data = dataset(&dir, 1, Mode::Render);
    let ds = dpvl_data::BopDataset::open(&data).unwrap();
    let (_, _, _, gt) = ds.instances().next().unwrap();
    let mesh = Mesh::parse_ply(APE, "ape").unwrap();
    let mut keypoints = object_keypoints(&mesh.vertices_f64()).unwrap();
    // The model point that the pose puts at this depth on the optical axis.
    let at_depth =
        |z: f64| gt.pose.r.transpose() * (nalgebra::Vector3::new(0.0, 0.0, z) - gt.pose.t);
    let last = keypoints.len() - 1;
    keypoints[last] = at_depth(0.5);
    let e = TrainingSet::open(std::slice::from_ref(&data), 1, keypoints.clone())
        .err()
        .expect("a keypoint 0.5 mm from the camera was accepted");
    assert!(e.to_string().contains("within 1 mm"), "{e}");
    keypoints[last] = at_depth(2.0);
    TrainingSet::open(std::slice::from_ref(&data), 1, keypoints).unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The run's log has one row per step, with these learning rates.
fn assert_logged_rates(run: &Path, want: &[f64]) {
    let log = std::fs::read_to_string(run.join("log.csv")).unwrap();
    let lrs = log_column(&log, "lr");
    assert_eq!(lrs.len(), want.len(), "{log}");
    for (got, want) in lrs.iter().zip(want) {
        assert!((got - want).abs() < 1e-12, "{lrs:?} against {want:?}");
    }
}

/// Every step's value of `column` in a training log.
fn log_column(log: &str, column: &str) -> Vec<f64> {
    let header: Vec<&str> = log.lines().next().unwrap().split(',').collect();
    let col = header.iter().position(|c| *c == column).unwrap();
    log.lines()
        .skip(1)
        .map(|l| l.split(',').nth(col).unwrap().parse().unwrap())
        .collect()
}

/// The mean of `column` of a training log over the steps `from..to`.
fn log_mean(log: &str, column: &str, from: usize, to: usize) -> f64 {
    let values: Vec<f64> = log_column(log, column)
        .into_iter()
        .skip(from)
        .take(to - from)
        .collect();
    assert_eq!(values.len(), to - from, "the log has fewer than {to} steps");
    values.iter().sum::<f64>() / values.len() as f64
}

/// bf16 autocast trains like fp32 (issue: bf16 mixed precision). The same seed, data and
/// 300 steps in both precisions: both losses fall, and bf16's loss over the last 50 steps is
/// within 10% of fp32's (measured 2026-12-15 on a Xeon with AMX: 0.1478 against 0.1434, 3%).
/// Then, on the fp32 run's weights, the bf16 forward pass agrees with the fp32 one: at least
/// 99% of pixels in the same class (measured: 100%), and the foreground vectors' directions
/// within 1 degree at the median and 3 degrees at the 95th percentile (measured: 0.11 and
/// 0.48 degrees).
///
/// Where the CPU has no native bf16 (an AMD EPYC without AVX512, 2026-12-17), libtorch
/// emulates it at about 6 s a step, and 300 steps alone took over half an hour of CI's 90
/// minutes. There both runs are cut to 60 steps, compared over their last 20, with the loss
/// asked to fall below 0.75 of its start instead of 0.6 (measured there over the same
/// steps: 0.291 fp32 against 0.292 bf16, from 0.521): the same two claims, earlier in the
/// curve.
#[test]
fn bf16_training_tracks_fp32_and_its_forward_pass_agrees() {
    use dpvl_net::precision::Precision;
    use dpvl_net::samples::make_batch;
    let dir = tmp("bf16");
    let data = dataset(&dir, 12, Mode::Render);
    let set = training_set(&data, 1).unwrap();
    let cfg = TrainConfig {
        batch: 4,
        size: BatchSize::Fixed(64, 64),
        checkpoint_every: 100,
        epochs: 1000,
        lr_every_epochs: 1000,
        augment: false,
        ..Default::default()
    };
    let native = dpvl_net::precision::cpu_has_bf16();
    let (steps, tail, fall) = if native {
        (300, 50, 0.6)
    } else {
        (60, 20, 0.75)
    };
    eprintln!("native bf16: {native}; {steps} steps, compared over the last {tail}");
    let mut logs = vec![];
    let mut models = vec![];
    for precision in [Precision::Fp32, Precision::Bf16] {
        let run = dir.join(format!("run-{precision}"));
        let opts = RunOptions {
            max_steps: Some(steps),
            precision,
            ..Default::default()
        };
        models.push(train(&set, &object(), &cfg, &run, &opts, |_, _| {}).unwrap());
        logs.push(std::fs::read_to_string(dpvl_net::train::log_path(&run)).unwrap());
        let (meta, _) = dpvl_net::checkpoint::load(&checkpoint_path(&run)).unwrap();
        assert_eq!(
            meta.precision, precision,
            "the checkpoint records its precision"
        );
    }
    let first: Vec<f64> = logs.iter().map(|l| log_mean(l, "total", 0, 20)).collect();
    let last: Vec<f64> = logs
        .iter()
        .map(|l| log_mean(l, "total", steps - tail, steps))
        .collect();
    let last_vec: Vec<f64> = logs
        .iter()
        .map(|l| log_mean(l, "vector", steps - tail, steps))
        .collect();
    eprintln!("loss over the first 20 steps (fp32, bf16): {first:?}; last {tail}: {last:?}; vector loss last {tail}: {last_vec:?}");
    for (f, l) in first.iter().zip(&last) {
        assert!(*l < fall * f, "the loss falls: {f} -> {l}");
    }
    let gap = (last[1] - last[0]).abs() / last[0];
    assert!(gap < 0.10, "bf16 ends {gap:.3} away from fp32 ({last:?})");

    // The fp32 run's weights, run in both precisions on unaugmented crops.
    let mut fp32 = models.remove(0);
    let mut agree = 0usize;
    let mut pixels = 0usize;
    let mut angles = vec![];
    for i in 0..8 {
        let b = make_batch(&set, 0, i, 1, BatchSize::Fixed(64, 64), None).unwrap();
        let mut outs = vec![];
        for precision in [Precision::Fp32, Precision::Bf16] {
            fp32.set_precision(precision, true);
            outs.push(tch::no_grad(|| fp32.net.forward_t(&b.images, false)).unwrap());
        }
        let seg: Vec<Vec<i64>> = outs
            .iter()
            .map(|o| Vec::try_from(o.segmentation.argmax(1, false).flatten(0, -1)).unwrap())
            .collect();
        pixels += seg[0].len();
        agree += seg[0].iter().zip(&seg[1]).filter(|(a, b)| a == b).count();
        let mask: Vec<f32> = Vec::try_from(b.masks.flatten(0, -1)).unwrap();
        let v: Vec<Vec<f32>> = outs
            .iter()
            .map(|o| Vec::try_from(o.vectors.contiguous().flatten(0, -1)).unwrap())
            .collect();
        let hw = mask.len();
        for k in 0..9 {
            for (p, &m) in mask.iter().enumerate() {
                if m < 0.5 {
                    continue;
                }
                let a =
                    |o: &Vec<f32>| (o[(2 * k + 1) * hw + p] as f64).atan2(o[2 * k * hw + p] as f64);
                let d = (a(&v[0]) - a(&v[1])).abs();
                angles.push(d.min(std::f64::consts::TAU - d).to_degrees());
            }
        }
    }
    assert!(!angles.is_empty(), "the crops show the object");
    angles.sort_by(f64::total_cmp);
    let share = agree as f64 / pixels as f64;
    let median = angles[angles.len() / 2];
    let p95 = angles[angles.len() * 95 / 100];
    eprintln!(
        "bf16 vs fp32 forward on the same weights: {:.4} of {pixels} pixels in the same class; vector direction difference median {median:.3} deg, p95 {p95:.3} deg over {} foreground vectors",
        share,
        angles.len()
    );
    assert!(share >= 0.99, "segmentation agreement {share}");
    assert!(median < 1.0 && p95 < 3.0, "median {median}, p95 {p95}");
    std::fs::remove_dir_all(&dir).unwrap();
}
