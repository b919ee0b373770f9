//! `dpvl experiment ablation`: the paper's lambda ablation (its Table 4) and convergence
//! (its Fig. 4), with the runs that test Sec. 3.3 (GradNorm) and Sec. 3.4 (DPVL alone).
//!
//! Per object it synthesises one training set and one held-out set (other seed, other
//! background photos), trains every variant on the same data with the same seed and the same
//! number of steps, scores each on the held-out set and on a real BOP set when given, and
//! writes a table, a figure and a JSON summary. Everything is resumable: finished data sets,
//! runs and evaluations are kept, an interrupted run continues from its checkpoint.

use super::common::{
    bar, mesh_box, parse_device, parse_size, resolve_precision, split_backgrounds, synth_once,
};
use crate::evaluate::{evaluate_checkpoints, CheckpointEval, EvalArgs, KeypointDiagnostics};
use crate::plot::{plot_panels, Series};
use crate::predict::PredictOptions;
use anyhow::{bail, Context, Result};
use dpvl_data::bop::read_models_info;
use dpvl_data::Mesh;
use dpvl_geometry::object_keypoints;
use dpvl_net::samples::{BatchSize, TrainingSet};
use dpvl_net::train::{
    checkpoint_path, log_path, train, val_log_path, Balance, ObjectSpec, RunOptions, TrainConfig,
    Validation,
};
use dpvl_render::compose::{SceneObject, SynthConfig};
use dpvl_render::dataset::SynthJob;
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The experiment's settings; also its command line (`dpvl experiment ablation`).
#[derive(clap::Args, Clone, Debug)]
pub struct AblationArgs {
    #[arg(long, default_value = "dpvl-ablation")]
    pub out: PathBuf,
    #[arg(long, value_delimiter = ',', default_value = "1")]
    pub objects: Vec<u32>,
    /// A folder of obj_NNNNNN.ply and models_info.json (a BOP models/ folder); without it only
    /// the embedded ape (1).
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// Objects of --models pasted as occluders.
    #[arg(long, value_delimiter = ',')]
    pub distractors: Vec<u32>,
    #[arg(long, value_delimiter = ',', default_value = "0,1e-4,1e-3,1e-2", value_parser = super::common::parse_weight)]
    pub lambdas: Vec<f64>,
    /// The first seed trains every lambda; further seeds repeat lambda 0 and 1e-3.
    #[arg(long, value_delimiter = ',', default_value = "0,1")]
    pub seeds: Vec<u64>,
    /// Objects (of --objects) that also get GradNorm and DPVL-alone runs at lambda 1e-3 and
    /// the first seed. A list rather than a switch: the two runs are a large part of a CPU
    /// budget, and one object is enough to test the claims.
    #[arg(long, value_delimiter = ',')]
    pub extras: Vec<u32>,
    /// Training steps per run (the same for every run).
    #[arg(long, default_value_t = 1000)]
    pub steps: usize,
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    #[arg(long, default_value = "128x128", value_parser = parse_size)]
    pub size: BatchSize,
    #[arg(long, default_value_t = 1000)]
    pub train_images: usize,
    #[arg(long, default_value_t = 100)]
    pub test_images: usize,
    /// Background photos (every sixth goes to the held-out set only); default procedural
    /// backgrounds.
    #[arg(long)]
    pub backgrounds: Option<PathBuf>,
    /// A real BOP test set to score every run on as well.
    #[arg(long)]
    pub real: Option<PathBuf>,
    #[arg(long, value_parser = super::common::parse_nonzero)]
    pub max_real_images: Option<usize>,
    /// Held-out crops scored after every epoch.
    #[arg(long, default_value_t = 32)]
    pub val_crops: usize,
    /// Train without augmentation, e.g. to compare how fast each loss fits a small set.
    #[arg(long)]
    pub no_augment: bool,
    /// Epochs between learning-rate decays (PVNet: 5). On a small set an epoch is a few steps,
    /// and the default schedule would stop training early.
    #[arg(long, default_value_t = 5)]
    pub lr_every_epochs: usize,
    #[arg(long, default_value = "cpu", value_parser = parse_device)]
    pub device: tch::Device,
    /// fp32, bf16 or auto (bf16 where the CPU has AMX-BF16 or AVX512-BF16, or on CUDA).
    #[arg(long, default_value = "auto")]
    pub precision: dpvl_net::precision::PrecisionChoice,
}

/// One training of the experiment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Variant {
    pub name: String,
    pub lambda: f64,
    pub seed: u64,
    pub balance: Balance,
    pub vector_loss: bool,
}

/// The paper's lambda.
const PAPER_LAMBDA: f64 = 1e-3;

fn lambda_name(l: f64) -> String {
    if l == 0.0 {
        "0".into()
    } else {
        format!("{l:e}")
    }
}

/// The experiment's runs: every lambda at the first seed, lambda 0 and 1e-3 again at each
/// further seed, and with `extras` GradNorm and DPVL alone at lambda 1e-3.
pub fn variants(lambdas: &[f64], seeds: &[u64], extras: bool) -> Vec<Variant> {
    let plain = |lambda: f64, seed: u64| Variant {
        name: format!("lambda{}_seed{seed}", lambda_name(lambda)),
        lambda,
        seed,
        balance: Balance::Fixed,
        vector_loss: true,
    };
    let Some(&first) = seeds.first() else {
        return vec![];
    };
    let mut v: Vec<Variant> = lambdas.iter().map(|&l| plain(l, first)).collect();
    for &s in &seeds[1..] {
        v.extend([0.0, PAPER_LAMBDA].map(|l| plain(l, s)));
    }
    if extras {
        v.push(Variant {
            name: format!("gradnorm_seed{first}"),
            balance: Balance::GradNorm,
            ..plain(PAPER_LAMBDA, first)
        });
        v.push(Variant {
            name: format!("dpvl-alone_seed{first}"),
            vector_loss: false,
            ..plain(PAPER_LAMBDA, first)
        });
    }
    v
}

/// Checks that two runs' saved training configurations differ in `field` only (and in
/// nothing else), and that they ran the same number of steps: what makes a comparison fair.
pub fn differ_only_in(
    a: &serde_json::Value,
    a_steps: usize,
    b: &serde_json::Value,
    b_steps: usize,
    field: &str,
) -> Result<()> {
    if a_steps != b_steps {
        bail!("the runs trained {a_steps} and {b_steps} steps");
    }
    let (Some(ao), Some(bo)) = (a.as_object(), b.as_object()) else {
        bail!("a training configuration is not a JSON object");
    };
    if ao.get(field) == bo.get(field) {
        bail!("the runs do not differ in {field}");
    }
    let mut keys: Vec<&String> = ao.keys().chain(bo.keys()).collect();
    keys.sort();
    keys.dedup();
    for k in keys {
        if k != field && ao.get(k) != bo.get(k) {
            bail!(
                "the runs differ in {k} too ({:?} and {:?}), not only in {field}",
                ao.get(k),
                bo.get(k)
            );
        }
    }
    Ok(())
}

/// What one run scored on one test set.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Scores {
    /// Percentages.
    pub add_s: f64,
    pub projection_2d: f64,
    pub images: usize,
    pub not_found: usize,
    pub keypoint_error_px: Option<f64>,
    pub hypothesis_spread_px: Option<f64>,
    pub vector_consistency: Option<f64>,
    /// Medians over the instances, a not-found one counting as infinitely wrong (None when
    /// half or more are not found). Below the thresholds' 0% they still show which run is
    /// closer, where the means are swamped by a few poses hundreds of metres off.
    #[serde(default)]
    pub median_add_s_mm: Option<f64>,
    #[serde(default)]
    pub median_projection_px: Option<f64>,
}

/// One run's outcome.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunSummary {
    pub obj_id: u32,
    pub variant: Variant,
    pub steps: usize,
    pub config: serde_json::Value,
    pub heldout: Scores,
    pub real: Option<Scores>,
    /// Mean proxy-voting distance (px) per epoch: on the training batches, and on the
    /// held-out crops.
    pub train_distance: Vec<(usize, f64)>,
    pub heldout_distance: Vec<(usize, f64)>,
}

struct Object {
    id: u32,
    mesh: Mesh,
    spec: ObjectSpec,
}

fn load_object(models: Option<&Path>, id: u32) -> Result<Object> {
    let (mesh, diameter, symmetric) = match models {
        Some(dir) => {
            let mesh = Mesh::read_ply(&dir.join(format!("obj_{id:06}.ply")))?;
            let info = read_models_info(&dir.join("models_info.json"))?;
            let i = info.get(&id).with_context(|| {
                format!("{}: object {id} is not in models_info.json", dir.display())
            })?;
            (mesh, i.diameter, i.is_symmetric())
        }
        None if id == crate::assets::APE_ID => {
            let i = crate::assets::ape_info();
            (crate::assets::ape_mesh(), i.diameter, i.is_symmetric())
        }
        None => bail!("object {id}: only the embedded ape (1) is available without --models"),
    };
    let spec = ObjectSpec {
        obj_id: id,
        diameter,
        symmetric,
        model_box: mesh_box(&mesh),
    };
    Ok(Object { id, mesh, spec })
}

/// Per-epoch means of the `proxy_distance_px` column of a training log.
fn per_epoch_train_distance(log: &Path) -> Result<Vec<(usize, f64)>> {
    let text =
        std::fs::read_to_string(log).with_context(|| format!("cannot read {}", log.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().context("empty log")?.split(',').collect();
    let col = |n: &str| {
        header
            .iter()
            .position(|h| *h == n)
            .with_context(|| format!("{}: no {n}", log.display()))
    };
    let (e, d) = (col("epoch")?, col("proxy_distance_px")?);
    let mut sums: std::collections::BTreeMap<usize, (f64, usize)> = Default::default();
    for l in lines {
        let f: Vec<&str> = l.split(',').collect();
        if let (Some(Ok(epoch)), Some(Ok(dist))) = (
            f.get(e).map(|s| s.parse::<usize>()),
            f.get(d).map(|s| s.parse::<f64>()),
        ) {
            let s = sums.entry(epoch).or_default();
            s.0 += dist;
            s.1 += 1;
        }
    }
    Ok(sums
        .into_iter()
        .map(|(k, (s, n))| (k, s / n as f64))
        .collect())
}

fn heldout_distance(val_log: &Path) -> Vec<(usize, f64)> {
    let Ok(text) = std::fs::read_to_string(val_log) else {
        return vec![];
    };
    text.lines()
        .skip(1)
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            Some((f.first()?.parse().ok()?, f.get(5)?.parse().ok()?))
        })
        .collect()
}

/// The median of per-instance errors where None (not found) is worse than any error.
pub fn median_error(errors: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    crate::eval::median(errors.map(|e| e.unwrap_or(f64::INFINITY)).collect())
        .filter(|m| m.is_finite())
}

/// Fills in the medians of a summary written before they existed, from the evaluation's
/// `report.json`, so that an old experiment need not be evaluated again.
fn add_medians(s: &mut Scores, report: &Path) {
    if s.median_add_s_mm.is_some() || s.median_projection_px.is_some() {
        return;
    }
    let Some(r) = std::fs::read_to_string(report)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
    else {
        return;
    };
    let Some(inst) = r["report"]["instances"].as_array() else {
        return;
    };
    let col = |k: &str| median_error(inst.iter().map(|i| i[k].as_f64()));
    s.median_add_s_mm = col("add_s_mm");
    s.median_projection_px = col("projection_px");
}

fn scores(e: &CheckpointEval) -> Scores {
    let inst = &e.report.instances;
    let KeypointDiagnostics {
        keypoint_error_px,
        hypothesis_spread_px,
        vector_consistency,
        ..
    } = e.diagnostics.clone();
    Scores {
        add_s: e.report.mean_add_s,
        projection_2d: e.report.mean_projection_2d,
        images: e.images,
        not_found: e.not_found,
        keypoint_error_px,
        hypothesis_spread_px,
        vector_consistency,
        median_add_s_mm: median_error(inst.iter().map(|i| i.add_s_mm)),
        median_projection_px: median_error(inst.iter().map(|i| i.projection_px)),
    }
}

/// Marks a folder as an ablation's own, holding the settings its data and runs were made with.
const MARKER: &str = ".dpvl-ablation";

/// What the sets and the runs in an ablation's folder depend on, beyond each run's own variant
/// and steps: a rerun with other settings would take runs made with these for done.
fn settings_stamp(a: &AblationArgs) -> String {
    let path = |p: &Option<PathBuf>| p.as_ref().map(|p| p.display().to_string());
    format!(
        "written by dpvl experiment ablation\nmodels {:?}\ndistractors {:?}\nbatch {}\nsize {:?}\ntrain images {}\ntest images {}\nbackgrounds {:?}\nreal {:?}\nmax real images {:?}\nval crops {}\naugment {}\nlr every epochs {}\n",
        path(&a.models),
        a.distractors,
        a.batch,
        a.size,
        a.train_images,
        a.test_images,
        path(&a.backgrounds),
        path(&a.real),
        a.max_real_images,
        a.val_crops,
        !a.no_augment,
        a.lr_every_epochs
    )
}

/// A new or empty folder becomes the ablation's; one with other files is someone else's, and
/// one an ablation made with other settings is refused rather than its runs reused. Nothing an
/// input needs may lie inside it, since a set made again is removed first.
fn claim_folder(a: &AblationArgs) -> Result<()> {
    let out = &a.out;
    let marker = out.join(MARKER);
    let stamp = settings_stamp(a);
    let ours = match std::fs::read_to_string(&marker) {
        Ok(old) if old != stamp => bail!(
            "{} holds an ablation made with other settings (models, distractors, batch, size, images, backgrounds, real images, validation crops, augmentation or schedule; they are in {}); rerun with those, or choose another --out",
            out.display(),
            marker.display()
        ),
        Ok(_) => true,
        Err(_) if super::common::holds_files_besides(out, Some(MARKER))? => bail!(
            "{} is not empty and was not written by dpvl experiment ablation (or by one older than its {MARKER}); choose another --out",
            out.display()
        ),
        Err(_) => false,
    };
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let inputs: Vec<(&str, &Path)> = [
        ("--models", &a.models),
        ("--backgrounds", &a.backgrounds),
        ("--real", &a.real),
    ]
    .into_iter()
    .filter_map(|(flag, p)| p.as_deref().map(|p| (flag, p)))
    .collect();
    crate::synth::refuse_inputs_inside(out, &inputs, "the ablation writes")?;
    // Written once, and whole: a marker torn by a kill would read as other settings.
    match ours {
        true => Ok(()),
        false => super::common::write_whole(&marker, &stamp),
    }
}

/// Runs (or continues) the whole experiment and writes `ablation.md`, `ablation.json` and
/// `fig4_proxy_distance.png` into `out`.
/// Runs every variant (resuming what is done); a signal stops the variant training at a
/// checkpoint of its last step (`interrupt`).
pub fn ablation(
    a: &AblationArgs,
    interrupt: &crate::interrupt::Interrupt,
) -> Result<Vec<RunSummary>> {
    if [
        a.steps,
        a.batch,
        a.train_images,
        a.test_images,
        a.lr_every_epochs,
    ]
    .contains(&0)
    {
        bail!("--steps, --batch, --train-images, --test-images and --lr-every-epochs must be at least 1");
    }
    let precision = resolve_precision(a.precision, a.device);
    if variants(&a.lambdas, &a.seeds, false).is_empty() {
        bail!("no runs: give at least one lambda and one seed");
    }
    if let Some(e) = a.extras.iter().find(|e| !a.objects.contains(e)) {
        bail!("--extras {e}: object {e} is not among --objects");
    }
    // The inputs are checked before the folder is claimed: the claim records the settings,
    // and a typo's would lock the folder against the corrected command.
    super::common::check_image_counts(a.train_images, a.test_images)?;
    dpvl_net::train::check_batch_size(a.batch, &a.size)?;
    // A new ablation's sets, all of them, on the disk (one that has begun may hold some).
    if !a.out.join(MARKER).is_file() {
        let all = a.objects.len() * (a.train_images + a.test_images);
        let camera = SynthConfig::default().camera;
        dpvl_render::dataset::check_room(&a.out, all, &camera, a.backgrounds.is_some())?;
    }
    let (train_bg, held_bg) = split_backgrounds(a.backgrounds.as_deref())?;
    let mut distractors = vec![];
    for &d in &a.distractors {
        let o = load_object(a.models.as_deref(), d)?;
        distractors.push((d, SceneObject::new(d, o.mesh).map_err(anyhow::Error::msg)?));
    }
    for &id in &a.objects {
        load_object(a.models.as_deref(), id)?;
    }
    if let Some(real) = &a.real {
        dpvl_data::BopDataset::open(real).with_context(|| format!("--real {}", real.display()))?;
    }
    claim_folder(a)?;
    let mut summaries = vec![];
    for &id in &a.objects {
        let obj = load_object(a.models.as_deref(), id)?;
        let target = SceneObject::new(id, obj.mesh.clone()).map_err(anyhow::Error::msg)?;
        let others: Vec<SceneObject> = distractors
            .iter()
            .filter(|(d, _)| *d != id)
            .map(|(_, o)| o.clone())
            .collect();
        let data = a.out.join(format!("data/obj{id:06}"));
        let (train_dir, held_dir) = (data.join("train"), data.join("heldout"));
        let job = |count, seed, backgrounds| SynthJob {
            cfg: SynthConfig::default(),
            count,
            seed,
            target: &target,
            distractors: &others,
            backgrounds,
        };
        synth_once(
            &train_dir,
            &job(a.train_images, 11, &train_bg),
            "synth train  ",
            "",
        )?;
        synth_once(
            &held_dir,
            &job(a.test_images, 7777, &held_bg),
            "synth held-out",
            "",
        )?;
        let kps = object_keypoints(&obj.mesh.vertices_f64()).map_err(anyhow::Error::msg)?;
        let set = TrainingSet::open(std::slice::from_ref(&train_dir), id, kps.clone())?;
        let held = Arc::new(TrainingSet::open(std::slice::from_ref(&held_dir), id, kps)?);
        if a.val_crops > held.samples.len() {
            eprintln!(
                "--val-crops {}: object {id}'s held-out set has {} instances, so {} are scored",
                a.val_crops,
                held.samples.len(),
                held.samples.len()
            );
        }
        for v in &variants(&a.lambdas, &a.seeds, a.extras.contains(&id)) {
            let held = (&held, held_dir.as_path());
            summaries.push(run_variant(a, &obj, v, &set, held, precision, interrupt)?);
        }
        check_fair(&summaries, id)?;
    }
    write_outputs(a, &summaries)?;
    Ok(summaries)
}

fn run_variant(
    a: &AblationArgs,
    obj: &Object,
    v: &Variant,
    set: &TrainingSet,
    (held, held_dir): (&Arc<TrainingSet>, &Path),
    precision: dpvl_net::precision::Precision,
    interrupt: &crate::interrupt::Interrupt,
) -> Result<RunSummary> {
    let dir = a.out.join(format!("runs/obj{:06}/{}", obj.id, v.name));
    let summary_path = dir.join("summary.json");
    let cfg = TrainConfig {
        lambda: v.lambda,
        seed: v.seed,
        balance: v.balance,
        vector_loss: v.vector_loss,
        batch: a.batch,
        size: a.size,
        augment: !a.no_augment,
        lr_every_epochs: a.lr_every_epochs,
        // The step budget ends the runs; epochs only drive the learning-rate schedule.
        epochs: 100_000,
        ..Default::default()
    };
    let ckpt = checkpoint_path(&dir);
    let done_steps = || -> Result<usize> { Ok(dpvl_net::checkpoint::load_meta(&ckpt)?.step) };
    if ckpt.is_file() && done_steps()? >= a.steps {
        let saved = std::fs::read_to_string(&summary_path)
            .ok()
            .and_then(|t| serde_json::from_str::<RunSummary>(&t).ok());
        if let Some(mut s) = saved {
            if s.steps == a.steps && s.variant == *v {
                eprintln!("{} object {}: done", v.name, obj.id);
                add_medians(&mut s.heldout, &dir.join("eval_heldout/report.json"));
                if let Some(r) = &mut s.real {
                    add_medians(r, &dir.join("eval_real/report.json"));
                }
                return Ok(s);
            }
        }
    } else {
        let pb = bar(a.steps, &format!("obj {} {:<22}", obj.id, v.name));
        let on_stop = "the ablation stopped by a signal (rerun the same command to go on)";
        let trained = interrupt.while_training(on_stop, |stop| {
            train(
                set,
                &obj.spec,
                &cfg,
                &dir,
                &RunOptions {
                    // A variant killed before its first checkpoint starts again.
                    resume: true,
                    device: a.device,
                    precision,
                    max_steps: Some(a.steps),
                    validation: Some(Validation {
                        set: held.clone(),
                        crops: a.val_crops,
                    }),
                    stop: Some(stop),
                    ..Default::default()
                },
                |r, _| {
                    pb.set_position(r.step as u64 + 1);
                    pb.set_message(format!(
                        "seg {:.3} vec {:.3} {:.1} px",
                        r.seg, r.vector, r.proxy_distance_px
                    ));
                },
            )
        });
        pb.finish_and_clear();
        trained?;
        let _ = crate::plot::plot_training_log(&log_path(&dir), &dir.join("curves.png"));
    }
    let meta = dpvl_net::checkpoint::load_meta(&ckpt)?;
    let options = PredictOptions::default();
    let eval_on = |dataset: &Path, out: &str, max_images| {
        evaluate_checkpoints(&EvalArgs {
            checkpoints: std::slice::from_ref(&ckpt),
            ensemble: &[],
            dataset,
            objects: Some(&[obj.id]),
            out: &dir.join(out),
            device: a.device,
            precision,
            options: options.clone(),
            oracle_box: false,
            overlays: 4,
            max_images,
            progress: true,
            // A kill while scoring loses nothing; a checkpoint trained since (or another
            // build) is scored afresh.
            resume: crate::evaluate::Resume::IfSameSettings,
        })
    };
    let heldout = scores(&eval_on(held_dir, "eval_heldout", None)?);
    let real = match &a.real {
        Some(r) => Some(scores(&eval_on(r, "eval_real", a.max_real_images)?)),
        None => None,
    };
    let s = RunSummary {
        obj_id: obj.id,
        variant: v.clone(),
        steps: meta.step,
        config: meta.config,
        heldout,
        real,
        train_distance: per_epoch_train_distance(&log_path(&dir))?,
        heldout_distance: heldout_distance(&val_log_path(&dir)),
    };
    dpvl_data::bop::write_json(&summary_path, &s)?;
    Ok(s)
}

/// The comparisons the experiment makes must be fair: lambda 0 against 1e-3 at each seed,
/// and the extras against the lambda 1e-3 run of the first seed.
fn check_fair(summaries: &[RunSummary], obj_id: u32) -> Result<()> {
    let of = |pred: &dyn Fn(&Variant) -> bool| {
        summaries
            .iter()
            .filter(|s| s.obj_id == obj_id && pred(&s.variant))
            .collect::<Vec<_>>()
    };
    let plain = |s: &RunSummary| s.variant.balance == Balance::Fixed && s.variant.vector_loss;
    for base in of(&|v| v.lambda == PAPER_LAMBDA && v.balance == Balance::Fixed && v.vector_loss) {
        let pairs: Vec<(&RunSummary, &str)> = summaries
            .iter()
            .filter(|s| s.obj_id == obj_id && s.variant.seed == base.variant.seed)
            .filter_map(|s| {
                if plain(s) && s.variant.lambda == 0.0 {
                    Some((s, "lambda"))
                } else if s.variant.balance == Balance::GradNorm {
                    Some((s, "balance"))
                } else if !s.variant.vector_loss {
                    Some((s, "vector_loss"))
                } else {
                    None
                }
            })
            .collect();
        for (other, field) in pairs {
            differ_only_in(&base.config, base.steps, &other.config, other.steps, field)
                .with_context(|| {
                    format!(
                        "object {obj_id}: {} against {} is not a fair comparison",
                        other.variant.name, base.variant.name
                    )
                })?;
        }
    }
    Ok(())
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("-".into(), |v| format!("{v:.digits$}"))
}

fn write_outputs(a: &AblationArgs, summaries: &[RunSummary]) -> Result<()> {
    dpvl_data::bop::write_json(&a.out.join("ablation.json"), &summaries)?;
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# Ablation: {} steps of batch {} per run, {} training and {} held-out images per object\n",
        a.steps, a.batch, a.train_images, a.test_images
    );
    let _ = writeln!(
        md,
        "Augmentation {}; learning rate x0.85 every {} epochs.\n",
        if a.no_augment { "off" } else { "on" },
        a.lr_every_epochs
    );
    type Pick = fn(&RunSummary) -> Option<&Scores>;
    let sets: Vec<(&str, Pick)> = vec![
        ("held-out synthetic", |s| Some(&s.heldout)),
        ("real", |s| s.real.as_ref()),
    ];
    for (name, get) in sets {
        if summaries.iter().all(|s| get(s).is_none()) {
            continue;
        }
        let _ = writeln!(md, "## {name}\n");
        let _ = writeln!(
            md,
            "| object | run | ADD(-S) % | 2D proj. % | median ADD(-S) mm | median 2D proj. px | keypoint error px | hypothesis spread px | vectors pointing right | not found |"
        );
        let _ = writeln!(
            md,
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"
        );
        for s in summaries {
            if let Some(x) = get(s) {
                let _ = writeln!(
                    md,
                    "| {} | {} | {:.1} | {:.1} | {} | {} | {} | {} | {} | {}/{} |",
                    s.obj_id,
                    s.variant.name,
                    x.add_s,
                    x.projection_2d,
                    fmt_opt(x.median_add_s_mm, 1),
                    fmt_opt(x.median_projection_px, 1),
                    fmt_opt(x.keypoint_error_px, 2),
                    fmt_opt(x.hypothesis_spread_px, 2),
                    fmt_opt(x.vector_consistency, 3),
                    x.not_found,
                    x.images
                );
            }
        }
        // Means over objects per run, as the paper's Table 4.
        let _ = writeln!(md, "\nMean over objects:\n");
        let _ = writeln!(md, "| run | ADD(-S) % | 2D proj. % |");
        let _ = writeln!(md, "| --- | --- | --- |");
        let mut names: Vec<&str> = summaries.iter().map(|s| s.variant.name.as_str()).collect();
        names.dedup();
        let mut seen = std::collections::HashSet::new();
        for n in names {
            if !seen.insert(n) {
                continue;
            }
            let xs: Vec<&Scores> = summaries
                .iter()
                .filter(|s| s.variant.name == n)
                .filter_map(get)
                .collect();
            let m = |f: fn(&Scores) -> f64| xs.iter().map(|x| f(x)).sum::<f64>() / xs.len() as f64;
            let _ = writeln!(
                md,
                "| {n} | {:.1} | {:.1} |",
                m(|x| x.add_s),
                m(|x| x.projection_2d)
            );
        }
        let _ = writeln!(md);
    }
    // Fig. 4's numbers, for every run: where the proxy distance started and ended.
    let _ = writeln!(md, "## Proxy-voting distance (px), mean per epoch\n");
    let _ = writeln!(
        md,
        "| object | run | training, first epoch | training, last epoch | held-out, last epoch |"
    );
    let _ = writeln!(md, "| --- | --- | --- | --- | --- |");
    for s in summaries {
        let d = |v: &[(usize, f64)], first: bool| {
            fmt_opt(if first { v.first() } else { v.last() }.map(|p| p.1), 2)
        };
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} |",
            s.obj_id,
            s.variant.name,
            d(&s.train_distance, true),
            d(&s.train_distance, false),
            d(&s.heldout_distance, false)
        );
    }
    let _ = writeln!(md);
    // Fig. 4: lambda 0 against 1e-3, first seed, per object.
    let first_seed = a.seeds.first().copied().unwrap_or(0);
    let mut panels = vec![];
    for &id in &a.objects {
        let mut series = vec![];
        for s in summaries.iter().filter(|s| {
            s.obj_id == id
                && s.variant.seed == first_seed
                && s.variant.balance == Balance::Fixed
                && s.variant.vector_loss
                && (s.variant.lambda == 0.0 || s.variant.lambda == PAPER_LAMBDA)
        }) {
            let l = lambda_name(s.variant.lambda);
            let pts = |v: &[(usize, f64)]| v.iter().map(|&(e, d)| (e as f64 + 1.0, d)).collect();
            series.push(Series {
                name: format!("train, lambda {l}"),
                points: pts(&s.train_distance),
            });
            series.push(Series {
                name: format!("held-out, lambda {l}"),
                points: pts(&s.heldout_distance),
            });
        }
        if series.iter().any(|s| !s.points.is_empty()) {
            panels.push((format!("object {id}: proxy-voting distance (px)"), series));
        }
    }
    if !panels.is_empty() {
        plot_panels(&a.out.join("fig4_proxy_distance.png"), &panels, "epoch")?;
        let _ = writeln!(
            md,
            "![proxy-voting distance per epoch](fig4_proxy_distance.png)\n"
        );
    }
    std::fs::write(a.out.join("ablation.md"), md)
        .with_context(|| format!("cannot write {}", a.out.display()))?;
    Ok(())
}

/// The experiments that test the paper's claims.
#[derive(clap::Subcommand)]
pub enum Experiment {
    /// The lambda ablation (paper Table 4) and the proxy-voting distance per epoch (Fig. 4):
    /// every lambda on the same data, seed and steps; lambda 0 and 1e-3 again per extra seed;
    /// with --extras OBJ also GradNorm and DPVL alone for those objects. Resumable: rerun the same command.
    Ablation(AblationArgs),
}

pub fn run(which: Experiment, interrupt: &crate::interrupt::Interrupt) -> Result<()> {
    match which {
        Experiment::Ablation(args) => {
            let runs = ablation(&args, interrupt)?;
            print!(
                "{}",
                std::fs::read_to_string(args.out.join("ablation.md")).unwrap_or_default()
            );
            println!(
                "{} runs; tables and figure in {}",
                runs.len(),
                args.out.display()
            );
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_not_found_instance_counts_as_worse_than_any_error_in_the_median() {
        assert_eq!(
            median_error([Some(3.0), Some(1.0), None].into_iter()),
            Some(3.0)
        );
        assert_eq!(median_error([Some(3.0), Some(1.0)].into_iter()), Some(2.0));
        // Half not found: the median is not a number.
        assert_eq!(median_error([Some(1.0), None].into_iter()), None);
        assert_eq!(median_error(std::iter::empty()), None);
    }

    #[test]
    fn old_summaries_get_their_medians_from_the_saved_report() {
        let dir = std::env::temp_dir().join(format!("dpvl-exp-med-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let report = dir.join("report.json");
        std::fs::write(
            &report,
            r#"{"report": {"instances": [
                {"add_s_mm": 10.0, "projection_px": 4.0},
                {"add_s_mm": null, "projection_px": null},
                {"add_s_mm": 30.0, "projection_px": 2.0}]}}"#,
        )
        .unwrap();
        let old = r#"{"add_s": 0.0, "projection_2d": 0.0, "images": 3, "not_found": 1,
            "keypoint_error_px": null, "hypothesis_spread_px": null, "vector_consistency": null}"#;
        let mut s: Scores = serde_json::from_str(old).unwrap();
        assert_eq!(s.median_add_s_mm, None);
        add_medians(&mut s, &report);
        assert_eq!(s.median_add_s_mm, Some(30.0));
        assert_eq!(s.median_projection_px, Some(4.0));
        // A broken report leaves them unknown rather than failing the experiment.
        let mut t: Scores = serde_json::from_str(old).unwrap();
        std::fs::write(&report, "{").unwrap();
        add_medians(&mut t, &report);
        assert_eq!(t.median_projection_px, None);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_runs_are_every_lambda_then_the_key_pair_per_extra_seed() {
        let v = variants(&[0.0, 1e-4, 1e-3, 1e-2], &[0, 1], true);
        let names: Vec<&str> = v.iter().map(|v| v.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "lambda0_seed0",
                "lambda1e-4_seed0",
                "lambda1e-3_seed0",
                "lambda1e-2_seed0",
                "lambda0_seed1",
                "lambda1e-3_seed1",
                "gradnorm_seed0",
                "dpvl-alone_seed0"
            ]
        );
        assert_eq!(v[6].balance, Balance::GradNorm);
        assert!(!v[7].vector_loss && v[7].lambda == 1e-3);
        assert!(variants(&[1e-3], &[], false).is_empty());
    }

    #[test]
    fn a_fair_comparison_differs_in_one_setting_and_not_in_steps() {
        let cfg = |lambda: f64, seed: u64| {
            serde_json::to_value(TrainConfig {
                lambda,
                seed,
                ..Default::default()
            })
            .unwrap()
        };
        assert!(differ_only_in(&cfg(1e-3, 0), 500, &cfg(0.0, 0), 500, "lambda").is_ok());
        let e = differ_only_in(&cfg(1e-3, 0), 500, &cfg(0.0, 1), 500, "lambda").unwrap_err();
        assert!(e.to_string().contains("seed"), "{e}");
        let e = differ_only_in(&cfg(1e-3, 0), 500, &cfg(0.0, 0), 400, "lambda").unwrap_err();
        assert!(e.to_string().contains("steps"), "{e}");
        let e = differ_only_in(&cfg(1e-3, 0), 500, &cfg(1e-3, 0), 500, "lambda").unwrap_err();
        assert!(e.to_string().contains("do not differ"), "{e}");
        // A setting one of them lacks counts as a difference.
        let mut partial = cfg(0.0, 0);
        partial.as_object_mut().unwrap().remove("batch");
        assert!(differ_only_in(&cfg(1e-3, 0), 500, &partial, 500, "lambda").is_err());
    }

    #[test]
    fn per_epoch_distances_average_the_log_rows_of_each_epoch() {
        let dir = std::env::temp_dir().join(format!("dpvl-exp-log-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let log = dir.join("log.csv");
        std::fs::write(
            &log,
            "step,epoch,proxy_distance_px\n0,0,10\n1,0,20\n2,1,5\nbroken\n3,1,7\n",
        )
        .unwrap();
        assert_eq!(
            per_epoch_train_distance(&log).unwrap(),
            vec![(0, 15.0), (1, 6.0)]
        );
        assert!(per_epoch_train_distance(&dir.join("missing.csv")).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
