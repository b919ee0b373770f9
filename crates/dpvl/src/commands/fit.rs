//! `dpvl fit`: one command from an object's mesh to a model file. It synthesises the object's
//! training and held-out sets (cut and paste on backgrounds, the paper's Sec. 4.1 data made
//! here), trains with the recipe the zoom-in study picks (docs/EXPERIMENTS.md, "The recipe the
//! study picks": zoom-in windows, upright views, one cosine over the budget), exports the
//! weights to ship (fp16), and scores them on the held-out images as the paper's tables do
//! (Sec. 4.2, both PnP modes). Every stage stays in `--out`, and a rerun of the same command
//! goes on from the first stage not finished: a kill loses at most the steps since the last
//! checkpoint.

use super::common::{
    bar, minutes_budget, object_spec, parse_size, split_backgrounds, synth_once, synth_stamp,
    write_whole, RunFlags,
};
use crate::evaluate::{evaluate_checkpoints_in_modes, EvalArgs, Resume};
use crate::predict::{PnpMode, PredictOptions};
use anyhow::{bail, Context, Result};
use dpvl_data::bop::{read_models_info, write_models_info};
use dpvl_geometry::object_keypoints;
use dpvl_net::samples::{BatchSize, TrainingSet};
use dpvl_net::train::{checkpoint_path, log_path, train, RunOptions, TrainConfig, Validation};
use dpvl_render::background::Backgrounds;
use dpvl_render::compose::SynthConfig;
use dpvl_render::dataset::SynthJob;
use dpvl_render::poses::PoseSampling;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// Marks a folder as a fit's own: only such a folder (or a new or empty one) is written into.
const MARKER: &str = ".dpvl-fit";

/// In the run folder: the stamp of the training set it trains on.
const DATA_STAMP: &str = ".dpvl-fit-data";

/// In the run folder: the step at which the run ended at its budget.
const FINISHED: &str = ".dpvl-fit-finished";

/// In the run folder: what the run started from (a weights file, or random weights), written
/// when it starts, since a resumed run no longer knows.
const INIT: &str = ".dpvl-fit-init";

/// How many held-out crops the run's validation scores at each epoch's end.
const VAL_CROPS: usize = 50;

/// `dpvl fit`'s arguments.
#[derive(clap::Args)]
pub struct Args {
    /// The object's CAD model (PLY, millimetres). Its id is taken from a name like
    /// obj_000005.ply, else 1.
    #[arg(long)]
    pub model: PathBuf,
    /// The fit's folder: data/, run/ (checkpoint, logs, curves), model.safetensors, eval/.
    /// A rerun into it goes on where the last one stopped.
    #[arg(long)]
    pub out: PathBuf,
    /// The training budget: the learning rate follows one cosine sized to it. Once a run has
    /// sized its cosine, a rerun trains to that cosine's end instead.
    #[arg(long, default_value_t = 60.0)]
    pub minutes: f64,
    /// A budget in steps instead of --minutes (the cosine is this long).
    #[arg(long, conflicts_with = "minutes")]
    pub max_steps: Option<usize>,
    /// A folder of photos for backgrounds, every sixth held out for the held-out set (default:
    /// procedural backgrounds).
    #[arg(long)]
    pub backgrounds: Option<PathBuf>,
    /// Other meshes pasted as occluders, in both sets.
    #[arg(long, num_args = 1..)]
    pub distractors: Vec<PathBuf>,
    /// The views: the object standing before a camera above it, its +z within DEG of image up
    /// (a table seen from above; the view the study's recipe trains on).
    #[arg(long, default_value_t = 45.0, value_name = "DEG")]
    pub upright: f64,
    /// Views from the whole sphere instead of --upright.
    #[arg(long)]
    pub whole_sphere: bool,
    #[arg(long, default_value_t = 4000)]
    pub train_images: usize,
    #[arg(long, default_value_t = 100)]
    pub test_images: usize,
    /// Training crops (see `dpvl train --size`).
    #[arg(long, default_value = "zoom96")]
    pub size: String,
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The trained network to start from (a warm start: a dpvl checkpoint or exported model;
    /// its features carry over, its keypoints do not). Default: the shipped driller
    /// (models/driller.safetensors), which gave the ape 25% ADD(-S) and 46% 2D projection on
    /// held-out images after 367 steps, where random weights gave 1% and 6%
    /// (docs/EXPERIMENTS.md, "A warm start from another object").
    #[arg(long, conflicts_with = "from_scratch")]
    pub init: Option<PathBuf>,
    /// Start from random weights instead.
    #[arg(long)]
    pub from_scratch: bool,
    #[command(flatten)]
    pub run: RunFlags,
}

/// The folder's parts.
struct Layout {
    train: PathBuf,
    held: PathBuf,
    run: PathBuf,
    model: PathBuf,
    eval: PathBuf,
}

impl Layout {
    fn of(out: &Path) -> Layout {
        Layout {
            train: out.join("data/train"),
            held: out.join("data/held"),
            run: out.join("run"),
            model: out.join("model.safetensors"),
            eval: out.join("eval"),
        }
    }
}

pub fn run(a: Args, interrupt: &crate::interrupt::Interrupt) -> Result<()> {
    check_args(&a)?;
    let (device, precision) = a.run.resolve()?;
    let budget = minutes_budget("--minutes", a.minutes)?;
    let size = parse_size(&a.size)?;
    claim_folder(&a)?;
    let start = Instant::now();
    let l = Layout::of(&a.out);

    // The data: both sets made once, and again only when their settings change.
    let (target, distractors) = crate::synth::load_objects(&a.model, &a.distractors)?;
    let (train_bg, held_bg) = split_backgrounds(a.backgrounds.as_deref())?;
    let cfg = SynthConfig {
        poses: PoseSampling {
            upright_deg: (!a.whole_sphere).then_some(a.upright),
            ..Default::default()
        },
        ..Default::default()
    };
    let settings = data_settings(&a, &train_bg, &held_bg)?;
    let job = |count, seed, backgrounds| SynthJob {
        cfg: cfg.clone(),
        count,
        seed,
        target: &target,
        distractors: &distractors,
        backgrounds,
    };
    // Another seed: other poses, lights, occluders' places and (with photos) other photos.
    let held_seed = a.seed.wrapping_add(1_000_003);
    let (train_job, held_job) = (
        job(a.train_images, a.seed, &train_bg),
        job(a.test_images, held_seed, &held_bg),
    );
    // A run trained on other data, or with other crops, is not silently kept (a finished run
    // is not trained again, so nothing else would notice), nor lost: the run keeps the stamp
    // of the set it trains on and of its own settings.
    let data_stamp = format!(
        "{}batch {} size {}\n",
        synth_stamp(&train_job, &settings),
        a.batch,
        a.size
    );
    let run_stamp = l.run.join(DATA_STAMP);
    if checkpoint_path(&l.run).is_file()
        && std::fs::read_to_string(&run_stamp).ok().as_deref() != Some(data_stamp.as_str())
    {
        bail!(
            "{} was trained with other settings (model, images, views, backgrounds, distractors, seed, batch or size); rerun with those, remove {} to train afresh with the new ones, or choose another --out",
            l.run.display(),
            l.run.display()
        );
    }
    synth_once(&l.train, &train_job, "synth train   ", &settings)?;
    synth_once(&l.held, &held_job, "synth held-out", &settings)?;
    // The mesh as the sets were drawn from it, not read again.
    let (mesh, object) = (
        &target.mesh,
        object_spec(&target.mesh, &a.model, target.obj_id)?,
    );
    if object.symmetric {
        carry_symmetries(&a.model, object.obj_id, &[&l.train, &l.held])?;
    }
    std::fs::create_dir_all(&l.run)
        .with_context(|| format!("cannot create {}", l.run.display()))?;
    // Written only when new, and whole or not at all: a torn stamp beside a checkpoint would
    // make the run refuse its own rerun.
    if std::fs::read_to_string(&run_stamp).ok().as_deref() != Some(data_stamp.as_str()) {
        write_whole(&run_stamp, &data_stamp)?;
    }

    let on_stop = "training stopped by a signal (rerun the same command to go on)";
    let steps = interrupt.while_training(on_stop, |stop| {
        let setup = TrainSetup {
            size,
            budget,
            device,
            precision,
            stop,
        };
        fit_network(&a, &l, (mesh, &object), setup)
    })?;
    let curves = crate::plot::plot_training_log(&log_path(&l.run), &l.run.join("curves.png"))?;
    let ckpt = checkpoint_path(&l.run);
    if exported(&ckpt, &l.model) {
        eprintln!("{}: exported already", l.model.display());
    } else {
        let (n, _) = dpvl_net::checkpoint::export_weights(&ckpt, &l.model, tch::Kind::Half, None)?;
        eprintln!("wrote {} ({n} tensors, fp16)", l.model.display());
    }

    // The held-out images hold the mesh, so the silhouette refines each pose as `predict
    // --model` does.
    let modes = [PnpMode::Plain, PnpMode::Uncertainty];
    let other_out = l.eval.join(format!("pnp_{}", modes[1]));
    let (eval, others) = evaluate_checkpoints_in_modes(
        &EvalArgs {
            checkpoints: std::slice::from_ref(&l.model),
            ensemble: &[],
            dataset: &l.held,
            objects: None,
            out: &l.eval,
            device,
            precision,
            options: PredictOptions::default(),
            oracle_box: false,
            overlays: 6,
            max_images: None,
            progress: true,
            // A kill while scoring loses nothing; a model exported since is scored afresh.
            resume: Resume::IfSameSettings,
        },
        &[(modes[1], other_out.as_path())],
    )?;
    let other = others
        .first()
        .context("the evaluation gave no second PnP mode")?;
    print!("{}", crate::eval::format_table(&eval.report));
    let summary = serde_json::json!({
        "model": l.model,
        "object": target.obj_id,
        "steps": steps,
        // Null for a run started before the file was written.
        "init": std::fs::read_to_string(l.run.join(INIT)).ok().map(|t| t.trim().to_string()),
        "held_out_images": eval.images,
        "add_s": eval.report.mean_add_s,
        "projection_2d": eval.report.mean_projection_2d,
        "add_s_uncertainty": other.report.mean_add_s,
        "projection_2d_uncertainty": other.report.mean_projection_2d,
        "curves": curves,
    });
    dpvl_data::bop::write_json(&a.out.join("fit.json"), &summary)?;
    println!(
        "dpvl fit: object {} ({}): held-out synthetic ADD(-S) {:.1}%, 2D projection {:.1}% on {} images (plain PnP; uncertainty: {:.1}%, {:.1}%); trained {steps} steps; model {} ({:.1} min in all)",
        target.obj_id,
        a.model.display(),
        eval.report.mean_add_s,
        eval.report.mean_projection_2d,
        eval.images,
        other.report.mean_add_s,
        other.report.mean_projection_2d,
        l.model.display(),
        start.elapsed().as_secs_f64() / 60.0
    );
    Ok(())
}

/// Whether `model` is the export of `ckpt` as it is now (the same step, written after it), so
/// that a rerun keeps the file and the scores of it.
fn exported(ckpt: &Path, model: &Path) -> bool {
    let modified = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
    let step = |p: &Path| dpvl_net::checkpoint::load_meta(p).ok().map(|m| m.step);
    matches!((modified(ckpt), modified(model)), (Some(c), Some(m)) if m >= c)
        && step(model).is_some()
        && step(model) == step(ckpt)
}

/// Bad numbers and paths, before anything is made.
fn check_args(a: &Args) -> Result<()> {
    if !a.model.is_file() {
        bail!("--model {}: no such file", a.model.display());
    }
    super::common::check_image_counts(a.train_images, a.test_images)?;
    if !(a.upright.is_finite() && (0.0..=180.0).contains(&a.upright)) {
        bail!(
            "--upright {}: expected degrees between 0 and 180",
            a.upright
        );
    }
    if a.batch == 0 {
        bail!("--batch must be at least 1");
    }
    for d in &a.distractors {
        if !d.is_file() {
            bail!("--distractors {}: no such file", d.display());
        }
    }
    if let Some(b) = a.backgrounds.as_ref().filter(|b| !b.is_dir()) {
        bail!("--backgrounds {}: no such folder", b.display());
    }
    if let Some(w) = a.init.as_ref().filter(|w| !w.is_file()) {
        bail!("--init {}: no such file", w.display());
    }
    if a.max_steps == Some(0) {
        bail!("--max-steps must be at least 1");
    }
    Ok(())
}

/// A new or empty folder becomes the fit's; a folder with other files in it is someone else's,
/// and nothing an input needs may lie inside it (a set made again is removed first).
fn claim_folder(a: &Args) -> Result<()> {
    let out = &a.out;
    if !out.join(MARKER).is_file() && super::common::holds_files(out)? {
        bail!(
            "{} is not empty and was not written by dpvl fit; choose another --out",
            out.display()
        );
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let inputs: Vec<(&str, &Path)> = std::iter::once(("--model", a.model.as_path()))
        .chain(a.distractors.iter().map(|d| ("--distractors", d.as_path())))
        .chain(a.backgrounds.iter().map(|b| ("--backgrounds", b.as_path())))
        .chain(a.init.iter().map(|w| ("--init", w.as_path())))
        .collect();
    crate::synth::refuse_inputs_inside(out, &inputs, "the fit writes")?;
    std::fs::write(
        out.join(MARKER),
        "written by dpvl fit; a rerun goes on from here\n",
    )
    .with_context(|| format!("cannot write into {}", out.display()))
}

/// How `fit_network` trains.
struct TrainSetup {
    size: BatchSize,
    /// For a run that has not sized its cosine yet.
    budget: std::time::Duration,
    device: tch::Device,
    precision: dpvl_net::precision::Precision,
    /// Set by a signal: the run saves its step and stops (`crate::interrupt`).
    stop: Arc<std::sync::atomic::AtomicBool>,
}

/// Trains (or goes on training) the run in `l.run`, and returns the steps it has run. A run
/// whose cosine is sized is taken to its end; a new one gets the budget.
fn fit_network(
    a: &Args,
    l: &Layout,
    (mesh, object): (&dpvl_data::Mesh, &dpvl_net::train::ObjectSpec),
    TrainSetup {
        size,
        budget,
        device,
        precision,
        stop,
    }: TrainSetup,
) -> Result<usize> {
    let ckpt = checkpoint_path(&l.run);
    // The step the checkpoint holds, and its cosine's length once sized: that cosine's end,
    // or the step at which a run's budget ended it, is the run's end, whatever the flags say
    // now.
    let saved = match ckpt.is_file() {
        true => Some(dpvl_net::checkpoint::load_meta(&ckpt)?),
        false => None,
    };
    let done = saved.as_ref().map_or(0, |m| m.step);
    let sized = saved
        .as_ref()
        .and_then(|m| m.config.get("cosine_steps")?.as_u64())
        .map(|n| n as usize);
    let finished = l.run.join(FINISHED);
    let ended = std::fs::read_to_string(&finished)
        .ok()
        .and_then(|t| t.trim().parse::<usize>().ok());
    if saved.is_some() {
        if ended == Some(done) || sized.is_some_and(|n| done >= n) {
            eprintln!("{}: trained, step {done}", l.run.display());
            return Ok(done);
        }
        if let Some(n) = sized.filter(|&n| a.max_steps.is_some_and(|m| m != n)) {
            eprintln!(
                "--max-steps: the run's cosine was sized to {n} steps when it started; it trains to their end (remove {} to train afresh)",
                l.run.display()
            );
        }
        if a.init.is_some() {
            eprintln!(
                "--init: the run resumes from its checkpoint (step {done}); the warm start was for its start"
            );
        }
    }
    // Opened only for a run that trains: 4,000 images' annotations.
    let kps = object_keypoints(&mesh.vertices_f64()).map_err(anyhow::Error::msg)?;
    let set = TrainingSet::open(std::slice::from_ref(&l.train), object.obj_id, kps.clone())?;
    let held = Arc::new(TrainingSet::open(
        std::slice::from_ref(&l.held),
        object.obj_id,
        kps,
    )?);
    let cfg = TrainConfig {
        size,
        batch: a.batch,
        background_crops: match size {
            BatchSize::Zoom(_) => 0.1,
            _ => 0.25,
        },
        seed: a.seed,
        // The budget ends the run; epochs only mark validations.
        epochs: 100_000,
        warmup_steps: 200,
        cosine_to_budget: true,
        ..Default::default()
    };
    let (max_steps, deadline) = match (sized, a.max_steps) {
        (Some(n), _) => (Some(n), None),
        (None, Some(n)) => (Some(n), None),
        (None, None) => (None, Some(Instant::now() + budget)),
    };
    // A resumed run goes on from its checkpoint; a new one records what it starts from.
    let init = match saved {
        Some(_) => None,
        None => {
            let init = warm_start(a);
            // Absolute, since fit.json is read from elsewhere than the command ran.
            let from = init.as_ref().map_or("random weights".to_string(), |w| {
                std::fs::canonicalize(w)
                    .unwrap_or_else(|_| w.clone())
                    .display()
                    .to_string()
            });
            let at = l.run.join(INIT);
            write_whole(&at, &format!("{from}\n"))?;
            init
        }
    };
    let pb = bar(0, "train");
    let mut steps = done;
    let trained = train(
        &set,
        object,
        &cfg,
        &l.run,
        &RunOptions {
            resume: true,
            device,
            max_steps,
            deadline,
            precision,
            init_weights: init,
            validation: Some(Validation {
                set: held,
                crops: VAL_CROPS,
            }),
            stop: Some(stop),
            ..Default::default()
        },
        |r, total| {
            pb.set_length(total as u64);
            pb.set_position(r.step as u64 + 1);
            pb.set_message(format!(
                "seg {:.3} vec {:.3} ({:.1} px), lr {:.1e}",
                r.seg, r.vector, r.proxy_distance_px, r.lr
            ));
            steps = r.step + 1;
        },
    );
    // Cleared on a stop too, so that the message is not printed beside a stale bar.
    pb.finish_and_clear();
    trained?;
    // It ended at its budget (a deadline may end it before its cosine's last step): a rerun
    // keeps it.
    write_whole(&finished, &format!("{steps}\n"))?;
    Ok(steps)
}

/// The network a new run starts from: `--init`, else the shipped driller where the
/// repository is, else (or with `--from-scratch`) random weights.
fn warm_start(a: &Args) -> Option<PathBuf> {
    if a.from_scratch {
        return None;
    }
    if let Some(w) = &a.init {
        return Some(w.clone());
    }
    let shipped = Path::new(crate::assets::SHIPPED_DRILLER);
    if shipped.is_file() {
        eprintln!("warm start: {}", shipped.display());
        Some(shipped.to_path_buf())
    } else {
        eprintln!(
            "the shipped driller is not at {} (a binary moved from its repository?): training from random weights; --init W to start from a trained network",
            shipped.display()
        );
        None
    }
}

/// Every setting the sets are made from besides count and seed, as [`synth_once`] stamps
/// them: the meshes and the photos by content and name, so that another mesh under the same
/// name, or photos added to the folder (which would move the 5:1 split), make other sets.
fn data_settings(a: &Args, train_bg: &Backgrounds, held_bg: &Backgrounds) -> Result<String> {
    let mesh = |p: &Path| -> Result<String> {
        let bytes = std::fs::read(p).with_context(|| format!("cannot read {}", p.display()))?;
        Ok(format!("{:016x}", fnv1a(&bytes)))
    };
    let photos = |b: &Backgrounds| match b {
        Backgrounds::Photos(files) => {
            let names: Vec<u8> = files
                .iter()
                .flat_map(|f| {
                    f.file_name()
                        .unwrap_or_default()
                        .as_encoded_bytes()
                        .to_vec()
                })
                .collect();
            format!("{} photos {:016x}", files.len(), fnv1a(&names))
        }
        _ => "procedural".to_string(),
    };
    let distractors = a
        .distractors
        .iter()
        .map(|d| mesh(d))
        .collect::<Result<Vec<_>>>()?;
    Ok(format!(
        " model {} views {} backgrounds {} / {} distractors {:?}",
        mesh(&a.model)?,
        match a.whole_sphere {
            true => "sphere".to_string(),
            false => format!("upright {}", a.upright),
        },
        photos(train_bg),
        photos(held_bg),
        distractors
    ))
}

/// FNV-1a, 64 bits: a fingerprint of a file's content for the stamps (not for security).
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// Writes the symmetries that the mesh's own `models_info.json` gives its object into the
/// synthetic sets' (which `dpvl synth` writes without any), so that they are scored with
/// ADD-S as the model's own dataset would be.
fn carry_symmetries(model: &Path, obj_id: u32, sets: &[&Path]) -> Result<()> {
    let Some(source) = model
        .parent()
        .map(|d| d.join("models_info.json"))
        .filter(|p| p.is_file())
    else {
        return Ok(());
    };
    let Some(own) = read_models_info(&source)?.remove(&obj_id) else {
        return Ok(());
    };
    for set in sets {
        let path = set.join("models/models_info.json");
        let mut info = read_models_info(&path)?;
        let Some(entry) = info.get_mut(&obj_id) else {
            continue;
        };
        // Rewritten only once: an evaluation's journal counts the file's time, so a rewrite on
        // every rerun would make a killed evaluation start afresh.
        // Read back, a rotation is projected onto SO(3) again, which may move its last bits.
        let near = |a: &dpvl_geometry::Pose, b: &dpvl_geometry::Pose| {
            (a.r - b.r).amax() < 1e-9 && (a.t - b.t).amax() < 1e-9
        };
        let same_discrete = entry.symmetries_discrete.len() == own.symmetries_discrete.len()
            && entry
                .symmetries_discrete
                .iter()
                .zip(&own.symmetries_discrete)
                .all(|(a, b)| near(a, b));
        if same_discrete && entry.symmetries_continuous == own.symmetries_continuous {
            continue;
        }
        entry.symmetries_discrete = own.symmetries_discrete.clone();
        entry.symmetries_continuous = own.symmetries_continuous.clone();
        write_models_info(&path, &info)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The symmetries beside the mesh reach the sets' models_info once; a rerun leaves the
    /// file alone, so an evaluation journal that counts its time still resumes.
    #[test]
    fn symmetries_are_carried_once() {
        let dir = std::env::temp_dir().join(format!("dpvl-fit-sym-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let (mesh_dir, set) = (dir.join("mesh"), dir.join("set"));
        std::fs::create_dir_all(&mesh_dir).unwrap();
        std::fs::create_dir_all(set.join("models")).unwrap();
        // A half turn about z, as BOP writes it (rounded), and a plain entry in the set.
        let c = std::f64::consts::PI.cos();
        std::fs::write(
            mesh_dir.join("models_info.json"),
            format!("{{\"10\": {{\"diameter\": 100, \"symmetries_discrete\": [[{c:.6}, 0, 0, 0, 0, {c:.6}, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]}}}}"),
        )
        .unwrap();
        let info_path = set.join("models/models_info.json");
        std::fs::write(&info_path, "{\"10\": {\"diameter\": 100}}").unwrap();
        let model = mesh_dir.join("obj_000010.ply");
        carry_symmetries(&model, 10, &[&set]).unwrap();
        assert!(read_models_info(&info_path).unwrap()[&10].is_symmetric());
        let written = std::fs::metadata(&info_path).unwrap().modified().unwrap();
        let earlier = written - std::time::Duration::from_secs(60);
        std::fs::File::options()
            .write(true)
            .open(&info_path)
            .unwrap()
            .set_modified(earlier)
            .unwrap();
        carry_symmetries(&model, 10, &[&set]).unwrap();
        assert_eq!(
            std::fs::metadata(&info_path).unwrap().modified().unwrap(),
            earlier,
            "rewritten on a rerun"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
