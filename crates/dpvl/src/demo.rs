//! `dpvl demo`: the whole method on the embedded LINEMOD ape, with nothing but the repo. It
//! synthesises a training set and a held-out set (other seeds, so other poses, occluders and
//! backgrounds), trains within a time budget, evaluates on the held-out images as the paper
//! does, and writes a one-page report (table, loss curves, overlays).

use crate::assets::{ape_info, ape_mesh, APE_ID};
use crate::eval_cmd::{evaluate_checkpoints, CheckpointEval, EvalArgs};
use crate::predict::{PnpMode, PredictOptions};
use anyhow::{bail, Context, Result};
use dpvl_data::bop::read_rgb;
use dpvl_geometry::object_keypoints;
use dpvl_net::samples::{BatchSize, TrainingSet};
use dpvl_net::train::{train, ObjectSpec, RunOptions, TrainConfig};
use dpvl_render::background::Backgrounds;
use dpvl_render::compose::{SceneObject, SynthConfig};
use dpvl_render::dataset::{write_synthetic_dataset, SynthJob};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Marks a folder as the demo's own, so that a rerun may clear it.
const MARKER: &str = ".dpvl-demo";

pub struct DemoArgs {
    pub out: PathBuf,
    /// The whole demo's budget, synthesis and evaluation included.
    pub minutes: f64,
    pub train_images: usize,
    pub test_images: usize,
    pub seed: u64,
    pub device: tch::Device,
    pub precision: dpvl_net::precision::Precision,
    pub pnp: PnpMode,
    /// Stop training after this many steps (for quick checks).
    pub max_steps: Option<usize>,
}

pub struct DemoOutcome {
    pub eval: CheckpointEval,
    pub steps: usize,
    pub train_minutes: f64,
    pub total_minutes: f64,
    pub report: PathBuf,
}

pub fn run(a: &DemoArgs) -> Result<DemoOutcome> {
    let start = Instant::now();
    if a.train_images == 0 || a.test_images == 0 {
        bail!("--train-images and --test-images must be at least 1");
    }
    let budget = crate::train_cmd::minutes_budget(a.minutes)?;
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
            cfg: SynthConfig::default(),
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
    synth(&train_dir, a.train_images, a.seed, "train")?;
    // Another seed: other poses, primitives, lights and procedural backgrounds.
    synth(&test_dir, a.test_images, a.seed + 1_000_003, "test ")?;
    eprintln!(
        "synthesised {} training and {} held-out images in {:.0} s",
        a.train_images,
        a.test_images,
        start.elapsed().as_secs_f64()
    );

    let mesh = ape_mesh();
    let kps = object_keypoints(&mesh.vertices_f64()).map_err(anyhow::Error::msg)?;
    let info = ape_info();
    let object = ObjectSpec {
        obj_id: APE_ID,
        diameter: info.diameter,
        symmetric: info.is_symmetric(),
        model_box: crate::train_cmd::mesh_box(&mesh),
    };
    let set = TrainingSet::open(std::slice::from_ref(&train_dir), APE_ID, kps)?;
    let cfg = TrainConfig {
        size: BatchSize::Fixed(128, 128),
        batch: 8,
        seed: a.seed,
        ..Default::default()
    };
    // Leave time for the evaluation: one forward pass per held-out image, measured now.
    let per_image = time_one_forward(&test_dir, a.device, a.precision)?;
    let reserve = Duration::from_secs_f64(per_image * 1.3 * a.test_images as f64 + 5.0);
    let deadline = (start + budget)
        .checked_sub(reserve)
        .filter(|d| *d > Instant::now() + Duration::from_secs(5))
        .with_context(|| {
            format!(
                "--minutes {} leaves no time to train after synthesis and a {:.0} s evaluation",
                a.minutes,
                reserve.as_secs_f64()
            )
        })?;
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
            device: a.device,
            max_steps: a.max_steps,
            deadline: Some(deadline),
            precision: a.precision,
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

    let eval = evaluate_checkpoints(&EvalArgs {
        checkpoints: &[dpvl_net::train::checkpoint_path(&run_dir)],
        dataset: &test_dir,
        objects: None,
        out: &a.out.join("eval"),
        device: a.device,
        precision: a.precision,
        options: PredictOptions {
            pnp: a.pnp,
            ..Default::default()
        },
        overlays: 6,
        max_images: None,
        progress: true,
    })?;
    let total_minutes = start.elapsed().as_secs_f64() / 60.0;
    let report = a.out.join("report.md");
    write_report(
        &report,
        a,
        &eval,
        steps,
        train_minutes,
        total_minutes,
        curves.is_some(),
    )?;
    Ok(DemoOutcome {
        eval,
        steps,
        train_minutes,
        total_minutes,
        report,
    })
}

/// A progress bar for a stage of a long job (the demo, the experiments): position, message,
/// elapsed time and ETA.
pub(crate) fn bar(len: usize, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len as u64);
    pb.set_style(
        ProgressStyle::with_template(&format!(
            "{what} {{bar:30}} {{pos}}/{{len}} {{msg}} [{{elapsed_precise}} < {{eta_precise}}]"
        ))
        .expect("valid template"),
    );
    pb
}

/// Creates `out`, or clears it when an earlier demo made it; refuses any other folder.
fn prepare_folder(out: &Path) -> Result<()> {
    if out.exists() {
        let empty = std::fs::read_dir(out)
            .with_context(|| format!("cannot read {}", out.display()))?
            .next()
            .is_none();
        if !empty && !out.join(MARKER).is_file() {
            bail!(
                "{} exists and was not made by `dpvl demo`; choose another --out",
                out.display()
            );
        }
        for sub in ["data", "run", "eval"] {
            let p = out.join(sub);
            if p.exists() {
                std::fs::remove_dir_all(&p)
                    .with_context(|| format!("cannot clear {}", p.display()))?;
            }
        }
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    std::fs::write(
        out.join(MARKER),
        "made by dpvl demo; rerunning the demo clears this folder\n",
    )
    .with_context(|| format!("cannot write in {}", out.display()))?;
    Ok(())
}

/// Seconds for one pass of a fresh network over the first held-out image.
fn time_one_forward(
    test_dir: &Path,
    device: tch::Device,
    precision: dpvl_net::precision::Precision,
) -> Result<f64> {
    let ds = dpvl_data::BopDataset::open(test_dir)?;
    let scene = ds.scenes.first().context("the held-out set has no scene")?;
    let im = scene
        .images
        .keys()
        .next()
        .context("the held-out set has no image")?;
    let img = read_rgb(&scene.rgb_path(*im)?)?;
    let mut model = dpvl_net::train::Model::new(device, 0);
    model.set_precision(precision, true);
    let (w, h) = img.dimensions();
    let x = tch::Tensor::zeros([1, 3, h as i64, w as i64], (tch::Kind::Float, device));
    let t = Instant::now();
    tch::no_grad(|| model.net.forward_t(&x, false))?;
    Ok(t.elapsed().as_secs_f64())
}

fn write_report(
    path: &Path,
    a: &DemoArgs,
    e: &CheckpointEval,
    steps: usize,
    train_minutes: f64,
    total_minutes: f64,
    curves: bool,
) -> Result<()> {
    let mut s = String::new();
    s += "# dpvl demo report\n\n";
    s += &format!(
        "The LINEMOD ape (embedded), {} synthetic training images (cut and paste on procedural \
         backgrounds with random occluders), {} held-out images rendered with another seed. \
         PVNet ResNet18-8s with DPVL (lambda 1e-3), trained from random initialisation on 128x128 \
         crops, batch 8, for {steps} steps ({train_minutes:.1} min) on {:?}. The whole demo took \
         {total_minutes:.1} min.\n\n",
        a.train_images, a.test_images, a.device
    );
    s += "## Held-out accuracy\n\n";
    s += "| object | instances | estimated | ADD(-S) 10% | 2D proj 5 px | 5 cm 5 deg |\n";
    s += "| --- | --- | --- | --- | --- | --- |\n";
    for o in &e.report.objects {
        s += &format!(
            "| {} | {} | {} | {:.1}% | {:.1}% | {:.1}% |\n",
            o.name, o.instances, o.estimated, o.add_s, o.projection_2d, o.cm_degree
        );
    }
    s += &format!(
        "\n{} images, {} poses, {} not found. Mean time per image: network {:.0} ms, voting \
         {:.1} ms, PnP ({:?}) {:.2} ms. Results in BOP format: `eval/results.csv`.\n\n",
        e.images,
        e.estimates,
        e.not_found,
        e.mean_network_ms,
        e.mean_voting_ms,
        e.pnp,
        e.mean_pnp_ms
    );
    s += "A short CPU run is far from converged; these numbers are what this run reached, not \
          what the method reaches. See docs/RESULTS.md for a longer training.\n\n";
    if curves {
        s += "## Training curves\n\n![curves](run/curves.png)\n\n";
    }
    s += "## Overlays\n\nPredicted 3D box in blue, ground truth in green, predicted mask tinted, \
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
    std::fs::write(path, s).with_context(|| format!("cannot write {}", path.display()))
}
