//! `dpvl eval`: the paper's tables (Sec. 4.2: ADD(-S), 2D projection, 5 cm 5 deg) three ways:
//! from a BOP results CSV (`--results`), by running checkpoints over a dataset
//! (`--checkpoint`), or for the ceiling of GT keypoints with noise (`--oracle-noise`).

use super::common::PredictFlags;
use crate::eval;
use crate::evaluate::{
    evaluate_checkpoints_in_modes, oracle_results, CheckpointEval, EvalArgs, Resume,
};
use anyhow::{bail, Result};
use dpvl_data::BopDataset;
use dpvl_geometry::metrics::Thresholds;
use std::path::{Path, PathBuf};

/// `dpvl eval`'s arguments.
#[derive(clap::Args)]
pub struct Args {
    /// BOP-challenge results (scene_id,im_id,obj_id,score,R,t,time).
    #[arg(long, conflicts_with = "checkpoint")]
    pub results: Option<PathBuf>,
    /// The ceiling instead of a model: GT keypoints with this much Gaussian noise (px),
    /// through the same PnP.
    #[arg(long, conflicts_with_all = ["checkpoint", "results"])]
    pub oracle_noise: Option<f64>,
    /// Checkpoints to run (one per object).
    #[arg(long, num_args = 1..)]
    pub checkpoint: Vec<PathBuf>,
    /// With --checkpoint: more model files, each averaged with the checkpoint of its object
    /// (an ensemble: the same object and windows; one more network run per file).
    #[arg(long, num_args = 1.., requires = "checkpoint")]
    pub ensemble: Vec<PathBuf>,
    /// The BOP dataset (its root, a split folder, or a scene folder).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Only these object ids (comma separated).
    #[arg(long, value_delimiter = ',')]
    pub objects: Option<Vec<u32>>,
    /// With --checkpoint: where to write results.csv, report.json, table.txt, overlays/.
    #[arg(long, default_value = "dpvl-eval")]
    pub out: PathBuf,
    /// With --checkpoint: how many overlay images to write.
    #[arg(long, default_value_t = 12)]
    pub overlays: usize,
    /// With --checkpoint: only the first N images per object.
    #[arg(long, value_parser = super::common::parse_nonzero)]
    pub max_images: Option<usize>,
    #[command(flatten)]
    pub flags: PredictFlags,
    /// With --checkpoint: score the other PnP mode too, from the same votes (the network runs
    /// once per image), into OUT/pnp_MODE/.
    #[arg(long)]
    pub both_pnp: bool,
    /// With --checkpoint, a zoom-in model: give it the ground truth's visible box of the
    /// object (scene_gt_info.json) in place of its locator's (a diagnostic: the difference
    /// from a plain run is what the locator costs; the locator line then scores the window's
    /// last box, see --zoom-refinements).
    #[arg(long, requires = "checkpoint", conflicts_with = "no_zoom")]
    pub oracle_box: bool,
    /// With --checkpoint: go on from where a stopped run into --out left off (its
    /// progress.jsonl), when it ran with the same checkpoints, dataset and flags; the images it
    /// scored are not run again.
    #[arg(long)]
    pub resume: bool,
    /// Print JSON instead of the table.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> Result<()> {
    match (&a.results, a.oracle_noise) {
        (Some(results), _) => eval_results(results, &a.dataset, a.objects.as_deref(), a.json),
        (None, Some(sigma)) => eval_oracle(&a, sigma),
        (None, None) if a.checkpoint.is_empty() => bail!("give --results R.csv or --checkpoint C"),
        (None, None) => eval_checkpoints(&a),
    }
}

/// GT keypoints with `sigma` px of Gaussian noise, through the same PnP.
fn eval_oracle(a: &Args, sigma: f64) -> Result<()> {
    let ds = BopDataset::open(&a.dataset)?;
    let objects = a.objects.as_deref();
    let res = oracle_results(&ds, objects, sigma, 0)?;
    let report = eval::evaluate(&ds, &res, objects, &Thresholds::default())?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", eval::format_table(&report));
        println!(
            "oracle: GT keypoints with {sigma} px Gaussian noise, {} instances",
            report.instances.len()
        );
    }
    Ok(())
}

/// The checkpoints run over the dataset: results CSV, report, table, overlays.
fn eval_checkpoints(a: &Args) -> Result<()> {
    if let Some(n) = (!a.resume)
        .then(|| crate::evaluate::stopped_run(&a.out))
        .flatten()
    {
        bail!(
            "{} holds a stopped eval's journal ({n} image(s) scored); pass --resume to go on from it, or remove {} to start over",
            a.out.display(),
            a.out.join(crate::evaluate::JOURNAL).display()
        );
    }
    let (device, precision) = a.flags.run.resolve()?;
    let options = a.flags.options();
    let other = options.pnp.other();
    let other_out = a.out.join(format!("pnp_{other}"));
    let other_modes = match a.both_pnp {
        true => vec![(other, other_out.as_path())],
        false => vec![],
    };
    let (e, others) = evaluate_checkpoints_in_modes(
        &EvalArgs {
            checkpoints: &a.checkpoint,
            ensemble: &a.ensemble,
            dataset: &a.dataset,
            objects: a.objects.as_deref(),
            out: &a.out,
            device,
            precision,
            options,
            oracle_box: a.oracle_box,
            overlays: a.overlays,
            max_images: a.max_images,
            progress: !a.json,
            resume: match a.resume {
                true => Resume::Yes,
                false => Resume::No,
            },
        },
        &other_modes,
    )?;
    if a.json {
        // One mode: the evaluation itself, as before; with --both-pnp: both, in a list.
        let json = match others.is_empty() {
            true => serde_json::to_string_pretty(&e)?,
            false => serde_json::to_string_pretty(
                &std::iter::once(&e).chain(&others).collect::<Vec<_>>(),
            )?,
        };
        println!("{json}");
        return Ok(());
    }
    print_eval(&e, &a.out);
    for (o, (_, out)) in others.iter().zip(&other_modes) {
        println!("\nthe same votes, {} PnP:", o.pnp);
        print_eval(o, out);
    }
    Ok(())
}

/// The table and the summary lines of one evaluation written to `out`.
fn print_eval(e: &CheckpointEval, out: &Path) {
    print!("{}", eval::format_table(&e.report));
    println!(
        "{} images, {} estimates ({} not found), mean network {:.0} ms, voting {:.1} ms, PnP {:.2} ms; results {}, report {}",
        e.images,
        e.estimates,
        e.not_found,
        e.mean_network_ms,
        e.mean_voting_ms,
        e.mean_pnp_ms,
        e.results_csv.display(),
        out.join("report.json").display()
    );
    if !e.unreadable.is_empty() {
        // The first few here, every one in report.json.
        println!(
            "{} image(s) could not be read and count as not found: {}{}",
            e.unreadable.len(),
            e.unreadable[..e.unreadable.len().min(3)].join("; "),
            if e.unreadable.len() > 3 { "; ..." } else { "" }
        );
    }
    let d = &e.diagnostics;
    let f = |v: Option<f64>, digits: usize| v.map_or("-".into(), |v| format!("{v:.digits$}"));
    println!(
        "keypoint error {} px (median over images {} px), hypothesis spread {} px, vector consistency {}, vectors within 10 deg {}",
        f(d.keypoint_error_px, 2),
        f(d.median_keypoint_error_px, 2),
        f(d.hypothesis_spread_px, 2),
        f(d.vector_consistency, 3),
        f(d.vectors_within_10deg, 3)
    );
    if d.locator_recall.is_some() {
        println!(
            "locator: recall {} (box IoU >= 0.5), {} false positives per image",
            f(d.locator_recall, 3),
            f(d.locator_false_positives_per_image, 3)
        );
    }
}

fn eval_results(results: &Path, dataset: &Path, objects: Option<&[u32]>, json: bool) -> Result<()> {
    let ds = BopDataset::open(dataset)?;
    let res = dpvl_data::results::read_results(results)?;
    let report = eval::evaluate(&ds, &res, objects, &Thresholds::default())?;
    if report.unmatched_estimates > 0 {
        eprintln!(
            "warning: {} of the {} estimates are for a scene, image and object that {} does not annotate{}",
            report.unmatched_estimates,
            res.len(),
            dataset.display(),
            if report.unmatched_estimates == res.len() {
                ": is it the results of another dataset?"
            } else {
                ""
            }
        );
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", eval::format_table(&report));
        println!(
            "{} GT instances, {} estimates: mean ADD(-S) {:.2}%, 2D projection {:.2}%",
            report.instances.len(),
            res.len(),
            report.mean_add_s,
            report.mean_projection_2d
        );
    }
    Ok(())
}
