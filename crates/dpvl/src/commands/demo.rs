//! `dpvl demo`: the product on the embedded LINEMOD ape, with nothing but the repo. It first
//! runs the shipped model (`models/ape.safetensors`) on freshly synthesised held-out images
//! (procedural backgrounds, a seed no training saw) and scores it as the paper's tables do
//! (Sec. 4.2), in both PnP modes; then it trains a short run from scratch with the same recipe
//! to show training and its curves; and it writes a one-page report of both.

use super::common::{bar, mesh_box, minutes_budget, RunFlags};
use crate::assets::{ape_info, ape_mesh, shipped_ape_poses, APE_ID, SHIPPED_APE};
use crate::evaluate::{evaluate_checkpoints_in_modes, CheckpointEval, EvalArgs};
use crate::predict::{PnpMode, PredictOptions};
use anyhow::{bail, Context, Result};
use dpvl_geometry::crop::CropRule;
use dpvl_geometry::object_keypoints;
use dpvl_net::precision::Precision;
use dpvl_net::samples::{BatchSize, TrainingSet};
use dpvl_net::train::{train, ObjectSpec, RunOptions, TrainConfig};
use dpvl_render::background::Backgrounds;
use dpvl_render::compose::{SceneObject, SynthConfig};
use dpvl_render::dataset::{write_synthetic_dataset, SynthJob};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Marks a folder as the demo's own, so that a rerun may clear it.
const MARKER: &str = ".dpvl-demo";

/// `dpvl demo`'s arguments.
#[derive(clap::Args)]
pub struct Args {
    /// The report folder (cleared when a previous demo made it).
    #[arg(long, default_value = "dpvl-demo")]
    pub out: PathBuf,
    /// The trained model to show.
    #[arg(long, default_value = SHIPPED_APE)]
    pub model: PathBuf,
    /// The short training run's budget.
    #[arg(long, default_value_t = 3.0)]
    pub train_minutes: f64,
    #[arg(long, default_value_t = 300)]
    pub train_images: usize,
    #[arg(long, default_value_t = 100)]
    pub test_images: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Stop training after this many steps (for quick checks).
    #[arg(long, value_parser = super::common::parse_nonzero)]
    pub max_steps: Option<usize>,
    /// The PnP mode of the headline numbers (the report gives both).
    #[arg(long, value_enum, default_value_t = PnpMode::Plain)]
    pub pnp: PnpMode,
    #[command(flatten)]
    pub run: RunFlags,
    /// Replaced by --train-minutes (which bounds the training only): refused with a hint.
    #[arg(long, hide = true)]
    pub minutes: Option<f64>,
}

struct DemoOutcome {
    /// The shipped model on the held-out images, with `pnp`.
    pub eval: CheckpointEval,
    /// The same with the other PnP mode.
    pub eval_other: CheckpointEval,
    pub steps: usize,
    pub train_minutes: f64,
    pub total_minutes: f64,
    pub report: PathBuf,
}

pub fn run(a: Args) -> Result<()> {
    if a.minutes.is_some() {
        bail!("--minutes is gone: the demo now shows the shipped model, and --train-minutes M bounds its short training run (3 by default)");
    }
    let (device, precision) = a.run.resolve()?;
    // For the report and the summary: the path without the build's `crates/dpvl/../..`.
    let model = a.model.canonicalize().unwrap_or(a.model.clone());
    let o = demo(&a, &model, device, precision)?;
    print!("{}", crate::eval::format_table(&o.eval.report));
    println!(
        "dpvl demo: ape, the model {}: held-out synthetic ADD(-S) {:.1}%, 2D projection {:.1}% on {} images ({} PnP; {}: {:.1}%, {:.1}%); a run from scratch trained {} steps in {:.1} min ({:.1} min in all); report {}",
        model.display(),
        o.eval.report.mean_add_s,
        o.eval.report.mean_projection_2d,
        o.eval.images,
        o.eval.pnp,
        o.eval_other.pnp,
        o.eval_other.report.mean_add_s,
        o.eval_other.report.mean_projection_2d,
        o.steps,
        o.train_minutes,
        o.total_minutes,
        o.report.display()
    );
    Ok(())
}

fn demo(
    a: &Args,
    model_name: &Path,
    device: tch::Device,
    precision: Precision,
) -> Result<DemoOutcome> {
    let start = Instant::now();
    if a.train_images == 0 || a.test_images == 0 {
        bail!("--train-images and --test-images must be at least 1");
    }
    // Before the shipped model's evaluation spends minutes: each set within BOP's names, and
    // both on the disk at once.
    let camera = SynthConfig::default().camera;
    super::common::check_image_counts(a.train_images, a.test_images)?;
    dpvl_render::dataset::check_room(&a.out, a.train_images + a.test_images, &camera, false)?;
    let budget = minutes_budget("--train-minutes", a.train_minutes)?;
    if !a.model.is_file() {
        bail!(
            "the model {} is missing: a clone of the repository carries it in models/; pass another with --model",
            a.model.display()
        );
    }
    // Clearing the folder would delete a model kept in it (say, an earlier demo's run).
    if let (Ok(m), Ok(o)) = (a.model.canonicalize(), a.out.canonicalize()) {
        if m.starts_with(&o) {
            bail!(
                "the model {} lies inside {}, which the demo clears; copy it elsewhere (or `dpvl export` it) first, or choose another --out",
                a.model.display(),
                a.out.display()
            );
        }
    }
    prepare_folder(&a.out)?;
    let (train_dir, test_dir, run_dir) = (
        a.out.join("data/train"),
        a.out.join("data/test"),
        a.out.join("run"),
    );

    let target = SceneObject::new(APE_ID, ape_mesh()).map_err(anyhow::Error::msg)?;
    let backgrounds = Backgrounds::Procedural;
    let synth = |dir: &Path, count: usize, seed: u64, what: &str| -> Result<()> {
        let job = SynthJob {
            cfg: SynthConfig {
                poses: shipped_ape_poses(),
                ..Default::default()
            },
            count,
            seed,
            target: &target,
            distractors: &[],
            backgrounds: &backgrounds,
        };
        let pb = bar(count, &format!("synth {what}"));
        write_synthetic_dataset(dir, &job, |d| pb.set_position(d as u64))
            .with_context(|| format!("writing {}", dir.display()))?;
        pb.finish_and_clear();
        Ok(())
    };
    // A seed far from any the shipped model or the short run trained on: other poses,
    // occluders, lights and backgrounds.
    synth(
        &test_dir,
        a.test_images,
        a.seed.wrapping_add(1_000_003),
        "held-out",
    )?;

    // The trained model first: it is what a user came for; the short run only shows training.
    let modes = [a.pnp, a.pnp.other()];
    // Both modes from one pass of the network and the vote over the images.
    let other_out = a.out.join("eval_other");
    let (eval, others) = evaluate_checkpoints_in_modes(
        &EvalArgs {
            checkpoints: std::slice::from_ref(&a.model),
            ensemble: &[],
            dataset: &test_dir,
            objects: None,
            out: &a.out.join("eval"),
            device,
            precision,
            options: PredictOptions {
                pnp: modes[0],
                ..Default::default()
            },
            oracle_box: false,
            overlays: 6,
            max_images: None,
            progress: true,
            resume: crate::evaluate::Resume::No,
        },
        &[(modes[1], other_out.as_path())],
    )?;
    let eval_other = others
        .into_iter()
        .next()
        .context("the evaluation gave no second PnP mode")?;
    let shipped_minutes = start.elapsed().as_secs_f64() / 60.0;
    eprintln!(
        "the shipped model on {} held-out images: ADD(-S) {:.1}%, 2D projection {:.1}% ({} PnP), in {shipped_minutes:.1} min",
        eval.images, eval.report.mean_add_s, eval.report.mean_projection_2d, eval.pnp
    );

    // A short run from scratch with the same recipe, for the curves.
    synth(&train_dir, a.train_images, a.seed, "train")?;
    let mesh = ape_mesh();
    let kps = object_keypoints(&mesh.vertices_f64()).map_err(anyhow::Error::msg)?;
    let info = ape_info();
    let object = ObjectSpec {
        obj_id: APE_ID,
        diameter: info.diameter,
        symmetric: info.is_symmetric(),
        model_box: mesh_box(&mesh),
    };
    let set = TrainingSet::open(std::slice::from_ref(&train_dir), APE_ID, kps)?;
    let cfg = TrainConfig {
        size: BatchSize::Zoom(CropRule {
            input: 96,
            ..Default::default()
        }),
        batch: 16,
        background_crops: 0.1,
        seed: a.seed,
        // The recipe's one cosine over the run, sized to --train-minutes.
        cosine_to_budget: true,
        ..Default::default()
    };
    let deadline = Instant::now() + budget;
    let train_start = Instant::now();
    let pb = bar(0, "train");
    let mut steps = 0;
    train(
        &set,
        &object,
        &cfg,
        &run_dir,
        &RunOptions {
            resume: false,
            device,
            max_steps: a.max_steps,
            deadline: Some(deadline),
            precision,
            ..Default::default()
        },
        |r, total| {
            let left = deadline.saturating_duration_since(Instant::now());
            pb.set_length(total as u64);
            pb.set_position(r.step as u64 + 1);
            pb.set_message(format!(
                "seg {:.3} vec {:.3} pv {:.2} ({:.1} px), {:.0} s left",
                r.seg,
                r.vector,
                r.proxy_voting,
                r.proxy_distance_px,
                left.as_secs_f64()
            ));
            steps = r.step + 1;
        },
    )?;
    pb.finish_and_clear();
    let train_minutes = train_start.elapsed().as_secs_f64() / 60.0;
    let curves = crate::plot::plot_training_log(
        &dpvl_net::train::log_path(&run_dir),
        &run_dir.join("curves.png"),
    )
    .ok();

    let total_minutes = start.elapsed().as_secs_f64() / 60.0;
    let report = a.out.join("report.md");
    let run = ShortRun {
        steps,
        minutes: train_minutes,
        last: last_losses(&dpvl_net::train::log_path(&run_dir)),
        curves: curves.is_some(),
    };
    let times = [shipped_minutes, total_minutes];
    write_report(&report, a, model_name, [&eval, &eval_other], &run, times)?;
    Ok(DemoOutcome {
        eval,
        eval_other,
        steps,
        train_minutes,
        total_minutes,
        report,
    })
}

/// What the short training run did.
struct ShortRun {
    steps: usize,
    minutes: f64,
    /// The last logged (segmentation, vector) losses.
    last: Option<(f64, f64)>,
    curves: bool,
}

/// The last row's segmentation and vector losses of a training log.
fn last_losses(log: &Path) -> Option<(f64, f64)> {
    let text = std::fs::read_to_string(log).ok()?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next()?.split(',').collect();
    let row: Vec<&str> = lines.last()?.split(',').collect();
    let col = |name: &str| -> Option<f64> {
        let i = header.iter().position(|h| *h == name)?;
        row.get(i)?.parse().ok()
    };
    Some((col("seg")?, col("vector")?))
}

/// The folders the demo writes inside `out`, each cleared by a rerun.
const SUBFOLDERS: [&str; 4] = ["data", "run", "eval", "eval_other"];

/// What the marker says, here and in each subfolder.
const MARKER_NOTE: &str =
    "made by dpvl demo; rerunning the demo clears this folder (its marked subfolders)\n";

/// Creates `out`, or clears it when an earlier demo made it; refuses any other folder. Each
/// subfolder holds the marker too, and only a subfolder with it (or an empty one) is cleared:
/// a folder the user put in a demo's folder since is not the demo's to delete. A folder of a
/// dpvl from before the subfolders were marked (its top marker says otherwise) is cleared as it
/// was then.
fn prepare_folder(out: &Path) -> Result<()> {
    if out.exists() {
        let top = std::fs::read_to_string(out.join(MARKER)).ok();
        if top.is_none() && super::common::holds_files(out)? {
            bail!(
                "{} exists and was not made by `dpvl demo`; choose another --out",
                out.display()
            );
        }
        let older = top.is_some_and(|t| t != MARKER_NOTE);
        // All checked before any is removed, so that a refusal leaves the folder whole.
        let subs: Vec<PathBuf> = SUBFOLDERS.iter().map(|s| out.join(s)).collect();
        if !older {
            for p in &subs {
                if !p.join(MARKER).is_file() && super::common::holds_files(p)? {
                    bail!(
                        "{} was not made by `dpvl demo` (it has no {MARKER}), and a rerun would clear it; move it, or choose another --out",
                        p.display()
                    );
                }
            }
        }
        for p in subs.iter().filter(|p| p.exists()) {
            super::common::clear_all_but(p, MARKER)?;
        }
    }
    for dir in std::iter::once(out.to_path_buf()).chain(SUBFOLDERS.iter().map(|s| out.join(s))) {
        std::fs::create_dir_all(&dir)
            .and_then(|()| std::fs::write(dir.join(MARKER), MARKER_NOTE))
            .with_context(|| format!("cannot write in {}", dir.display()))?;
    }
    Ok(())
}

/// `minutes`: the shipped model's part (synthesis and both evaluations), and the whole demo.
fn write_report(
    path: &Path,
    a: &Args,
    model: &Path,
    evals: [&CheckpointEval; 2],
    run: &ShortRun,
    minutes: [f64; 2],
) -> Result<()> {
    let e = evals[0];
    let mut s = String::new();
    s += "# dpvl demo report\n\n";
    s += &format!(
        "The LINEMOD ape (embedded). The whole demo took {:.1} min on {}: {:.1} min for the \
         shipped model's part, {:.1} min of training.\n\n",
        minutes[1], a.run.device, minutes[0], run.minutes
    );
    s += "## The shipped model on held-out images\n\n";
    s += &format!(
        "`{}` (models/README.md is its model card) on {} freshly synthesised images: cut and \
         paste on procedural backgrounds with random occluders, at a seed no training saw, in the \
         views the model was trained for (upright, seen from above, as LM-O's). \
         ADD(-S) counts a pose within 10% of the diameter, 2D projection within 5 px. The model \
         card's held-out numbers are on other images (photos, LM-O objects as occluders), so \
         the two differ.\n\n",
        model.display(),
        a.test_images
    );
    s += "| object | PnP | instances | estimated | ADD(-S) 10% | 2D proj 5 px | 5 cm 5 deg |\n";
    s += "| --- | --- | --- | --- | --- | --- | --- |\n";
    for ev in evals {
        for o in &ev.report.objects {
            s += &format!(
                "| {} | {} | {} | {} | {:.1}% | {:.1}% | {:.1}% |\n",
                o.name, ev.pnp, o.instances, o.estimated, o.add_s, o.projection_2d, o.cm_degree
            );
        }
    }
    s += &format!(
        "\n{} images, {} poses, {} not found. Mean time per image: network {:.0} ms (locating \
         included), voting {:.1} ms, PnP ({}, with the distance and rotation refined on the silhouette) {:.2} ms. \
         Results in BOP format: \
         `eval/results.csv`.\n\n",
        e.images,
        e.estimates,
        e.not_found,
        e.mean_network_ms,
        e.mean_voting_ms,
        e.pnp,
        e.mean_pnp_ms
    );
    s += "Overlays: predicted 3D box in blue, ground truth in green, predicted mask tinted, \
          voted keypoints in yellow.\n\n";
    let overlays = a.out.join("eval/overlays");
    let mut files: Vec<String> = std::fs::read_dir(&overlays)
        .map(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().to_string())
                .collect()
        })
        .unwrap_or_default();
    files.sort();
    for f in files {
        s += &format!("![{f}](eval/overlays/{f})\n");
    }
    s += "\n## A short training run from scratch\n\n";
    s += &format!(
        "{} synthetic training images (procedural backgrounds, upright views, seed {}), the zoom-in \
         study's recipe (zoom-in crops 96x96, batch 16, DPVL lambda 1e-3, one cosine over the \
         run's minutes) from random weights: {} steps in {:.1} min",
        a.train_images, a.seed, run.steps, run.minutes
    );
    if let Some((seg, vec)) = run.last {
        s += &format!(", last losses: segmentation {seg:.3}, vectors {vec:.3}");
    }
    s += ". This shows training working; it is not a usable model. The vector loss starts on a \
          plateau near 0.17 (vectors pointing at the middle) and the shipped model needed hours \
          of CPU to leave it (models/README.md).\n\n";
    if run.curves {
        s += "![curves](run/curves.png)\n";
    }
    s += "\n## Your own object\n\n`dpvl fit --model YOUR.ply --out DIR --minutes M` makes its \
          data, trains this recipe for M minutes (or goes on with a run it stopped), and writes \
          DIR/model.safetensors with this table on its own held-out images (README.md, \
          \"Training your own object\").\n";
    std::fs::write(path, s).with_context(|| format!("cannot write {}", path.display()))
}
