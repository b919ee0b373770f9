//! Running checkpoints over a BOP test set (`dpvl eval --checkpoint`, `dpvl demo`): the
//! pipeline on every image, the BOP-challenge
//! results CSV, its score by [`crate::eval::evaluate`] (the same code `dpvl eval --results`
//! runs on that CSV), the table, a JSON report and a sample of overlays. Each image's part is
//! journaled as it is scored (`OUT/progress.jsonl`, [`crate::journal`]), so that a killed run
//! goes on with `--resume` where it stopped.

use crate::eval::{evaluate, format_table, EvalReport};
use crate::journal::Journal;
use crate::overlay::write_overlay;
use crate::predict::{PredictOptions, Predictor};
use crate::silhouette_depth::SilhouetteModel;
use anyhow::{bail, Context, Result};
use dpvl_data::bop::read_rgb;
use dpvl_data::{BopDataset, BopResult};
use dpvl_geometry::metrics::Thresholds;
use dpvl_geometry::ModelPoints;
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// What an evaluation run wrote and found.
#[derive(Serialize)]
pub struct CheckpointEval {
    pub report: EvalReport,
    pub images: usize,
    pub estimates: usize,
    pub not_found: usize,
    pub mean_network_ms: f64,
    pub mean_voting_ms: f64,
    pub mean_pnp_ms: f64,
    pub results_csv: PathBuf,
    pub pnp: crate::predict::PnpMode,
    pub diagnostics: KeypointDiagnostics,
    /// Zoom-in checkpoints: the locator's box on each image against the truth, to see which
    /// instances it misses (small ones, occluded ones, or clutter it prefers).
    pub locator_checks: Vec<LocatorCheck>,
    /// Images that could not be read, are missing, or do not fit their camera ("path: why").
    /// Each counts as a miss (not found), so one bad file in a long run neither aborts it nor
    /// flatters the score.
    pub unreadable: Vec<String>,
}

/// The located box of one image against the object's visible instances.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LocatorCheck {
    pub scene_id: u32,
    pub im_id: u32,
    /// x0, y0, x1, y1 in image pixels; none when nothing was located.
    pub located: Option<[f64; 4]>,
    /// The best box IoU with a visible instance (>= 0.5 counts as found).
    pub best_iou: f64,
    /// The visible share and visible pixels of the largest visible instance.
    pub visib_fract: f64,
    pub px_count_visib: u64,
}

/// How good the voted keypoints and the vector field are, against the ground truth: the
/// quantities behind the paper's claims (DPVL concentrates the hypotheses, Sec. 3.2; DPVL alone
/// cannot tell v from -v, Sec. 3.4).
#[derive(Clone, Debug, Default, Serialize)]
pub struct KeypointDiagnostics {
    /// Mean distance (px) of the voted keypoints from the GT keypoints' projections, over the
    /// images with an estimate.
    pub keypoint_error_px: Option<f64>,
    /// The median over images of that mean distance, an image without an estimate counting as
    /// infinitely far (none when half of them have none): the zoom-in study's measure.
    pub median_keypoint_error_px: Option<f64>,
    /// Mean of sqrt(trace(covariance)) of the voting hypotheses around each keypoint (px).
    pub hypothesis_spread_px: Option<f64>,
    /// The share of predicted-foreground (pixel, keypoint) pairs whose vector points towards
    /// the GT keypoint.
    pub vector_consistency: Option<f64>,
    /// The share of those pairs whose vector is within 10 degrees of the true direction.
    pub vectors_within_10deg: Option<f64>,
    /// Zoom-in checkpoints: the share of visible instances whose located box overlaps their
    /// visible box with IoU >= 0.5, and the located boxes per image that overlap none.
    pub locator_recall: Option<f64>,
    pub locator_false_positives_per_image: Option<f64>,
}

/// Running sums for [`KeypointDiagnostics`].
#[derive(Default)]
struct DiagnosticSums {
    error: (f64, usize),
    spread: (f64, usize),
    consistency: (f64, usize),
    within_10deg: (f64, usize),
    /// Each image's mean keypoint error (infinite without an estimate).
    errors: Vec<f64>,
    /// Visible instances found by the locator, of those it was asked for.
    located: (usize, usize),
    /// Images with a located box that overlaps no visible instance, of the images.
    false_located: (usize, usize),
}

/// One image's share of [`KeypointDiagnostics`]: what [`DiagnosticSums`] adds up.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct ImageDiagnostics {
    consistency: Option<f64>,
    within_10deg: Option<f64>,
    /// The mean keypoint error and hypothesis spread (px); none without an estimate.
    error: Option<f64>,
    spread: Option<f64>,
}

/// How the prediction's keypoints and field compare with the true keypoints `truth`.
fn image_diagnostics(
    p: &crate::predict::Prediction,
    truth: &[nalgebra::Point2<f64>],
) -> ImageDiagnostics {
    let field = p.field.as_ref();
    let mut d = ImageDiagnostics {
        consistency: field.and_then(|f| f.consistency(truth)),
        within_10deg: field.and_then(|f| f.share_within(truth, 10.0)),
        ..Default::default()
    };
    if let Ok(e) = &p.estimate {
        let n = e.keypoints.len().max(1) as f64;
        let err: f64 = e
            .keypoints
            .iter()
            .zip(truth)
            .map(|(k, t)| (k.location - t).norm())
            .sum();
        let spread: f64 = e
            .keypoints
            .iter()
            .map(|k| k.covariance.trace().max(0.0).sqrt())
            .sum();
        d.error = Some(err / n);
        d.spread = Some(spread / n);
    }
    d
}

/// A box as BOP stores it (x, y, w, h, where w and h are the last pixel's index less the
/// first's, as bop_toolkit's `calc_2d_bbox` and `dpvl synth` write them) as the pixel edges
/// (x0, y0, x1, y1) the pipeline's boxes are, in f64: the file's integers may be anything,
/// and their sum must not overflow.
fn bop_box(b: [i64; 4]) -> dpvl_geometry::crop::BoxPx {
    let b = b.map(|c| c as f64);
    [b[0], b[1], b[0] + b[2] + 1.0, b[1] + b[3] + 1.0]
}

/// The locator's box against the object's visible instances (boxes as BOP stores them:
/// x, y, w, h).
fn locator_check(
    p: &crate::predict::Prediction,
    visible: &[&dpvl_data::bop::GtInfo],
    (scene_id, im_id): (u32, u32),
) -> LocatorCheck {
    let largest = visible.iter().max_by_key(|v| v.px_count_visib);
    let best_iou = p.located.map_or(0.0, |found| {
        visible
            .iter()
            .map(|v| dpvl_geometry::crop::box_iou(&found, &bop_box(v.bbox_visib)))
            .fold(0.0, f64::max)
    });
    LocatorCheck {
        scene_id,
        im_id,
        located: p.located,
        best_iou,
        visib_fract: largest.map_or(0.0, |v| v.visib_fract),
        px_count_visib: largest.map_or(0, |v| v.px_count_visib),
    }
}

impl DiagnosticSums {
    fn add(&mut self, d: &ImageDiagnostics) {
        if let Some(c) = d.consistency {
            self.consistency.0 += c;
            self.consistency.1 += 1;
        }
        if let Some(c) = d.within_10deg {
            self.within_10deg.0 += c;
            self.within_10deg.1 += 1;
        }
        match (d.error, d.spread) {
            (Some(err), Some(spread)) => {
                self.error.0 += err;
                self.error.1 += 1;
                self.errors.push(err);
                self.spread.0 += spread;
                self.spread.1 += 1;
            }
            _ => self.errors.push(f64::INFINITY),
        }
    }

    /// Counts one locator check: a found instance, a miss, or a box on clutter. The check
    /// alone carries what is counted (an image shows the object when its largest visible
    /// instance has pixels), so a resumed run counts it the same from its journal.
    fn count_location(&mut self, c: &LocatorCheck) {
        let shows_object = c.px_count_visib > 0;
        let hit = c.located.is_some() && c.best_iou >= 0.5;
        if shows_object {
            self.located.0 += hit as usize;
            self.located.1 += 1;
        }
        self.false_located.0 += (c.located.is_some() && !hit) as usize;
        self.false_located.1 += 1;
    }

    fn finish(&self) -> KeypointDiagnostics {
        let mean = |(s, n): (f64, usize)| (n > 0).then(|| s / n as f64);
        let share = |(k, n): (usize, usize)| (n > 0).then(|| k as f64 / n as f64);
        let mut errors = self.errors.clone();
        errors.sort_by(f64::total_cmp);
        let median = match errors.len() {
            0 => None,
            n if n % 2 == 1 => Some(errors[n / 2]),
            n => Some(0.5 * (errors[n / 2 - 1] + errors[n / 2])),
        };
        KeypointDiagnostics {
            keypoint_error_px: mean(self.error),
            median_keypoint_error_px: median.filter(|m| m.is_finite()),
            hypothesis_spread_px: mean(self.spread),
            vector_consistency: mean(self.consistency),
            vectors_within_10deg: mean(self.within_10deg),
            locator_recall: share(self.located),
            locator_false_positives_per_image: share(self.false_located),
        }
    }
}

pub struct EvalArgs<'a> {
    pub checkpoints: &'a [PathBuf],
    /// More model files, each averaged with the checkpoint of its object (an ensemble:
    /// [`Predictor::add_partner`]).
    pub ensemble: &'a [PathBuf],
    pub dataset: &'a Path,
    pub objects: Option<&'a [u32]>,
    pub out: &'a Path,
    pub device: tch::Device,
    pub precision: dpvl_net::precision::Precision,
    pub options: PredictOptions,
    /// A zoom-in network is given the ground truth's visible box of the object's largest
    /// instance in place of the locator's (`--oracle-box`; it replaces `options.given_box`):
    /// what the rest of the pipeline scores when the locator is right, so the locator's cost
    /// is the difference. The locator check then scores the window's last box. Images with no
    /// visible instance, no scene_gt_info.json, or a box that is none in the image (a
    /// corrupt file) use the locator, with a warning for the last.
    pub oracle_box: bool,
    /// How many overlay images to write (spread over the images).
    pub overlays: usize,
    /// Score only the first this many images (per object) that show the object.
    pub max_images: Option<usize>,
    pub progress: bool,
    /// Whether to go on from the images that an earlier run into `out`, stopped before its
    /// end, scored (its `progress.jsonl`).
    pub resume: Resume,
}

/// Whether an evaluation goes on from the journal an earlier one left in its folder.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Resume {
    /// Start afresh.
    No,
    /// Go on from it, and refuse one written with other settings (`dpvl eval --resume`).
    Yes,
    /// Go on from it where it has the same settings, else start afresh: for a folder that a
    /// runner owns (the ablation's), where another build or checkpoint means scoring again.
    IfSameSettings,
}

pub fn evaluate_checkpoints(a: &EvalArgs) -> Result<CheckpointEval> {
    Ok(evaluate_checkpoints_in_modes(a, &[])?.0)
}

/// One image's part of an evaluation, as its journal keeps it: all that the scores, the
/// diagnostics and the timings take from the image, so that a resumed run adds up the same
/// numbers as one never stopped.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct ImageRecord {
    /// Which of the run's checkpoints scored it (their order on the command line): two
    /// checkpoints for one object score the same images.
    checkpoint: usize,
    scene_id: u32,
    im_id: u32,
    obj_id: u32,
    /// Why the image could not be scored; it then counts as not found in every mode.
    unreadable: Option<String>,
    network_ms: f64,
    voting_ms: f64,
    /// One per PnP mode, the asked-for mode first.
    modes: Vec<ModeRecord>,
    /// Against the true keypoints, when the image has them.
    keypoints: Option<ImageDiagnostics>,
    /// Zoom-in checkpoints: the located box against the visible instances.
    locator: Option<LocatorCheck>,
}

/// One PnP mode's outcome on one image.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct ModeRecord {
    pnp_ms: f64,
    /// BOP's row-major R and t (mm), the score and the seconds for the image; none: not found.
    pose: Option<PoseRecord>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
struct PoseRecord {
    r: [f64; 9],
    t: [f64; 3],
    score: f64,
    time: f64,
}

impl ModeRecord {
    fn new(p: &crate::predict::Prediction) -> ModeRecord {
        let t = &p.timings;
        ModeRecord {
            pnp_ms: t.pnp_ms,
            pose: p.estimate.as_ref().ok().map(|e| {
                let (r, tr) = e.pose.to_bop();
                PoseRecord {
                    r,
                    t: tr,
                    score: e.score,
                    time: (t.network_ms + t.voting_ms + t.pnp_ms) / 1e3,
                }
            }),
        }
    }
}

/// The poses of one PnP mode over the images, as they come.
#[derive(Default)]
struct Scored {
    results: Vec<BopResult>,
    not_found: usize,
    pnp_ms: f64,
}

impl Scored {
    fn add(&mut self, scene_id: u32, im_id: u32, obj_id: u32, m: &ModeRecord) {
        self.pnp_ms += m.pnp_ms;
        match &m.pose {
            Some(p) => self.results.push(BopResult {
                scene_id,
                im_id,
                obj_id,
                score: p.score,
                pose: dpvl_geometry::Pose::from_bop(&p.r, &p.t),
                time: p.time,
            }),
            None => self.not_found += 1,
        }
    }
}

/// Everything an evaluation adds up over its images.
struct Tally {
    /// One per PnP mode, the asked-for mode first.
    modes: Vec<Scored>,
    network_ms: f64,
    voting_ms: f64,
    diagnostics: DiagnosticSums,
    locator_checks: Vec<LocatorCheck>,
    unreadable: Vec<String>,
}

impl Tally {
    fn new(modes: usize) -> Tally {
        Tally {
            modes: (0..modes).map(|_| Scored::default()).collect(),
            network_ms: 0.0,
            voting_ms: 0.0,
            diagnostics: DiagnosticSums::default(),
            locator_checks: vec![],
            unreadable: vec![],
        }
    }

    fn add(&mut self, r: &ImageRecord) {
        if let Some(why) = &r.unreadable {
            self.unreadable.push(why.clone());
        }
        self.network_ms += r.network_ms;
        self.voting_ms += r.voting_ms;
        for (s, m) in self.modes.iter_mut().zip(&r.modes) {
            s.add(r.scene_id, r.im_id, r.obj_id, m);
        }
        if let Some(c) = &r.locator {
            self.diagnostics.count_location(c);
            self.locator_checks.push(c.clone());
        }
        if let Some(d) = &r.keypoints {
            self.diagnostics.add(d);
        }
    }
}

/// The file in `out` that records each image as it is scored.
pub const JOURNAL: &str = "progress.jsonl";

/// A file as a journal's settings name it: its path, size and time, so that one written
/// again in between (a re-exported model, a rebuilt binary) is another file.
fn file_identity(p: &Path) -> Result<serde_json::Value> {
    let m = std::fs::metadata(p).with_context(|| format!("cannot read {}", p.display()))?;
    let modified = m
        .modified()
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map(|d| d.as_nanos().to_string());
    Ok(serde_json::json!({
        "path": std::fs::canonicalize(p)
            .unwrap_or_else(|_| p.to_owned())
            .display()
            .to_string(),
        "bytes": m.len(),
        "modified": modified,
    }))
}

/// What a journal must have been written with to be resumed: the same binary and checkpoint
/// files (path, size and time: a rebuilt binary or a model re-exported in between scores
/// otherwise, and one run's numbers must come from one of each), dataset and its annotation
/// files (the same identity), set of objects,
/// image cap, device, precision, options, PnP modes and overlay count.
fn journal_settings(
    a: &EvalArgs,
    other_modes: &[(crate::predict::PnpMode, &Path)],
) -> Result<serde_json::Value> {
    let canonical = |p: &Path| {
        std::fs::canonicalize(p)
            .unwrap_or_else(|_| p.to_owned())
            .display()
            .to_string()
    };
    let checkpoints = a
        .checkpoints
        .iter()
        .map(|c| file_identity(c))
        .collect::<Result<Vec<_>>>()?;
    let ensemble = a
        .ensemble
        .iter()
        .map(|c| file_identity(c))
        .collect::<Result<Vec<_>>>()?;
    // Where the running binary cannot be found, its version alone.
    let binary = std::env::current_exe()
        .ok()
        .and_then(|exe| file_identity(&exe).ok());
    // The dataset's ground truth by its files (path, size, time): a set made again into the
    // same folder would otherwise have its old estimates scored against its new poses. A path
    // that is no dataset has none (the evaluation itself says why).
    let annotations: Vec<serde_json::Value> = dpvl_data::BopDataset::open(a.dataset)
        .map(|d| {
            let scene_files = d.scenes.iter().flat_map(|s| {
                ["scene_gt.json", "scene_camera.json", "scene_gt_info.json"].map(|f| s.dir.join(f))
            });
            // The reader takes the first of these that exists.
            [d.root.as_path(), a.dataset]
                .map(|r| r.join("models/models_info.json"))
                .into_iter()
                .chain(scene_files)
                .filter_map(|p| file_identity(&p).ok())
                .collect()
        })
        .unwrap_or_default();
    // Only which objects count: the same ones in another order score the same images.
    let objects = a.objects.map(|o| {
        let mut o = o.to_vec();
        o.sort_unstable();
        o.dedup();
        o
    });
    Ok(serde_json::json!({
        "dpvl": env!("CARGO_PKG_VERSION"),
        "binary": binary,
        "checkpoints": checkpoints,
        "ensemble": ensemble,
        "dataset": canonical(a.dataset),
        "annotations": annotations,
        "objects": objects,
        "max_images": a.max_images,
        "device": format!("{:?}", a.device),
        "precision": format!("{:?}", a.precision),
        "options": format!("{:?}", a.options),
        "oracle_box": a.oracle_box,
        "pnp": std::iter::once(a.options.pnp)
            .chain(other_modes.iter().map(|m| m.0))
            .map(|m| m.to_string())
            .collect::<Vec<_>>(),
        "overlays": a.overlays,
    }))
}

/// How many images the journal in `out` holds when the eval that wrote it stopped before its
/// report (it was killed): a rerun that starts afresh would throw them away. None for no
/// journal, an empty one, or a run that finished (its report is written after its journal's
/// last record).
pub fn stopped_run(out: &Path) -> Option<usize> {
    // Only eval's own folder: a `progress.jsonl` elsewhere is somebody's file (which
    // `claim_output` refuses to write over).
    if !out.join(EVAL_MARKER).is_file() {
        return None;
    }
    let journal = out.join(JOURNAL);
    let bytes = std::fs::read(&journal).ok()?;
    // Whole lines after the header: a line cut by the kill is not a record.
    let records = bytes
        .split_inclusive(|b| *b == b'\n')
        .skip(1)
        .filter(|l| l.len() > 1 && l.ends_with(b"\n"))
        .count();
    let modified = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
    let finished = match (modified(&out.join("report.json")), modified(&journal)) {
        (Some(report), Some(journal)) => report >= journal,
        _ => false,
    };
    (records > 0 && !finished).then_some(records)
}

/// The journaled records of an earlier run, by checkpoint, scene, image and object.
type DoneRecords = HashMap<(usize, u32, u32, u32), ImageRecord>;

/// The journal in `out`, and the records of the images it already holds: a new one unless
/// `resume` and there is one to resume.
fn open_journal(
    a: &EvalArgs,
    other_modes: &[(crate::predict::PnpMode, &Path)],
) -> Result<(Journal, DoneRecords)> {
    let path = a.out.join(JOURNAL);
    let settings = journal_settings(a, other_modes)?;
    let resume = match a.resume {
        Resume::No => false,
        Resume::Yes => true,
        Resume::IfSameSettings => Journal::written_with(&path, &settings),
    };
    if resume {
        // A kill before the header's newline left nothing to resume: no image was scored.
        let has_header = std::fs::read(&path).is_ok_and(|b| b.contains(&b'\n'));
        if !path.is_file() {
            eprintln!(
                "eval: starting fresh (--resume, but {} has no {JOURNAL})",
                a.out.display()
            );
        } else if !has_header {
            eprintln!(
                "eval: starting fresh ({} has no whole header: killed before it scored anything)",
                path.display()
            );
        } else {
            let (journal, records) = Journal::resume::<ImageRecord>(&path, &settings)?;
            // An image that could not be read is tried again: it may have been half copied.
            let done: HashMap<_, _> = records
                .into_iter()
                .filter(|r| r.unreadable.is_none())
                .map(|r| ((r.checkpoint, r.scene_id, r.im_id, r.obj_id), r))
                .collect();
            eprintln!(
                "eval: resuming from {}: {} image(s) already scored",
                path.display(),
                done.len()
            );
            return Ok((journal, done));
        }
    }
    Ok((Journal::create(&path, &settings)?, HashMap::new()))
}

/// Marks a folder as `eval`'s own, so that a rerun may replace its outputs.
const EVAL_MARKER: &str = ".dpvl-eval";

/// What `eval --checkpoint` writes in its output folder.
const EVAL_OUTPUTS: [&str; 5] = [
    "results.csv",
    "report.json",
    "table.txt",
    "overlays",
    JOURNAL,
];

/// Creates `out` for an evaluation's files. A folder an earlier eval wrote may be written
/// again; in any other, a file of the name eval writes is the user's and is kept.
fn claim_output(out: &Path) -> Result<()> {
    if !out.join(EVAL_MARKER).is_file() {
        if let Some(theirs) = EVAL_OUTPUTS
            .iter()
            .map(|f| out.join(f))
            .find(|p| p.exists())
        {
            bail!(
                "{} exists and was not written by dpvl eval; choose another --out",
                theirs.display()
            );
        }
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    std::fs::write(
        out.join(EVAL_MARKER),
        "written by dpvl eval; a rerun may replace its outputs here\n",
    )
    .with_context(|| format!("cannot write into {}", out.display()))
}

/// [`evaluate_checkpoints`] in `a.options.pnp`, and in each of `other_modes` too: PnP again on
/// the same voted keypoints (the network and the vote run once per image), each mode's CSV,
/// table and report in its own folder (overlays only in `a.out`). With the locator, a
/// candidate's PnP failing in one mode and not in the other can change the winner, so the
/// other modes' figures may differ from a separate run's in such images.
pub fn evaluate_checkpoints_in_modes(
    a: &EvalArgs,
    other_modes: &[(crate::predict::PnpMode, &Path)],
) -> Result<(CheckpointEval, Vec<CheckpointEval>)> {
    let ds = BopDataset::open(a.dataset)?;
    let mut predictors = vec![];
    for c in a.checkpoints {
        let mut p = Predictor::load(c, a.device, a.precision)?;
        if a.options.silhouette_depth.is_some() {
            // The dataset's own mesh of the object, when it has one.
            if let Ok(path) = ds.model_path(p.meta.obj_id, false) {
                p.silhouette_model = Some(SilhouetteModel::new(dpvl_data::Mesh::read_ply(&path)?));
            }
        }
        if a.objects.is_none_or(|o| o.contains(&p.meta.obj_id)) {
            predictors.push(p);
        }
    }
    for e in a.ensemble {
        let id = dpvl_net::checkpoint::load_meta(e)?.obj_id;
        let Some(p) = predictors.iter_mut().find(|p| p.meta.obj_id == id) else {
            bail!(
                "--ensemble {}: object {id} has no --checkpoint (among the objects asked for) to join",
                e.display()
            );
        };
        p.add_partner(e, a.device, a.precision)?;
    }
    if predictors.is_empty() {
        bail!("none of the checkpoints is for the objects asked for");
    }
    if let Some(p) = predictors
        .iter()
        .find(|p| a.oracle_box && (p.zoom.is_none() || !a.options.zoom))
    {
        bail!(
            "--oracle-box replaces a zoom-in model's locator, and the model of object {} runs on the whole image",
            p.meta.obj_id
        );
    }
    let obj_ids: Vec<u32> = predictors.iter().map(|p| p.meta.obj_id).collect();
    // The images that show each object, as BOP's test targets do.
    let mut jobs = vec![];
    for (pi, p) in predictors.iter().enumerate() {
        let mut n = 0;
        for scene in &ds.scenes {
            for im in scene.images.values() {
                if im.instances.iter().any(|g| g.obj_id == p.meta.obj_id)
                    && a.max_images.is_none_or(|m| n < m)
                {
                    jobs.push((pi, scene, im));
                    n += 1;
                }
            }
        }
    }
    // A checkpoint with no image to score would end the run at the final scoring (its object
    // has no ground truth), after every other image had been predicted.
    let unseen: Vec<u32> = (0..predictors.len())
        .filter(|&pi| !jobs.iter().any(|j| j.0 == pi))
        .map(|pi| predictors[pi].meta.obj_id)
        .collect();
    if !unseen.is_empty() {
        bail!(
            "{}: no image shows object(s) {unseen:?}, which a --checkpoint is for",
            a.dataset.display()
        );
    }
    // What scoring needs of the annotations, checked before any image is predicted: a camera
    // or model that only the final scoring reads would end the run there, after every image,
    // and its rerun with --resume the same way.
    for (_, scene, im) in &jobs {
        ds.camera(im).with_context(|| {
            format!(
                "scene {} image {}: scoring needs its cam_K (scene_camera.json)",
                scene.id, im.im_id
            )
        })?;
    }
    for &id in &obj_ids {
        if !ds.models_info.contains_key(&id) {
            bail!(
                "{}: object {id} is not in models/models_info.json, which scoring needs (its diameter)",
                a.dataset.display()
            );
        }
        // Parsed, not only found: a mesh that does not parse would end the run at the end too.
        let path = ds.model_path(id, true)?;
        let mesh = dpvl_data::Mesh::read_ply(&path)
            .with_context(|| format!("{}: scoring needs this mesh", path.display()))?;
        ModelPoints::new(mesh.vertices_f64())
            .map_err(|e| anyhow::anyhow!("{}: scoring needs this mesh: {e}", path.display()))?;
    }
    for out in std::iter::once(a.out).chain(other_modes.iter().map(|m| m.1)) {
        claim_output(out)?;
    }

    let every = (jobs.len() / a.overlays.max(1)).max(1);
    let pb = if a.progress {
        ProgressBar::new(jobs.len() as u64)
    } else {
        ProgressBar::hidden()
    };
    pb.set_style(
        ProgressStyle::with_template(
            "eval {bar:30} {pos}/{len} {msg} [{elapsed_precise} < {eta_precise}]",
        )
        .expect("valid template"),
    );
    let (mut journal, done) = open_journal(a, other_modes)?;
    let mut tally = Tally::new(1 + other_modes.len());
    for (n, (pi, scene, im)) in jobs.iter().enumerate() {
        let predictor = &predictors[*pi];
        let record = match done.get(&(*pi, scene.id, im.im_id, predictor.meta.obj_id)) {
            // Scored before a kill, its overlay (if it had one) written before its record.
            Some(r) => r.clone(),
            None => {
                let overlay =
                    (a.overlays > 0 && n % every == 0 && n / every < a.overlays).then(|| {
                        a.out.join("overlays").join(format!(
                            "{:06}_{:06}_obj{:06}.png",
                            scene.id, im.im_id, predictor.meta.obj_id
                        ))
                    });
                let r = score_image(a, &ds, (*pi, predictor), other_modes, (scene, im), overlay)?;
                if let Some(why) = &r.unreadable {
                    pb.println(format!("eval: {why}; scored as not found"));
                }
                journal.append(&r)?;
                r
            }
        };
        tally.add(&record);
        pb.set_message(format!("{} estimates", tally.modes[0].results.len()));
        pb.inc(1);
    }
    pb.finish_and_clear();
    let unreadable = &tally.unreadable;
    if unreadable.len() == jobs.len() {
        bail!(
            "{}: none of its {} images could be read (the first: {})",
            a.dataset.display(),
            jobs.len(),
            unreadable[0]
        );
    }
    let scored_jobs: std::collections::HashSet<(u32, u32, u32)> = jobs
        .iter()
        .map(|(pi, s, im)| (s.id, im.im_id, predictors[*pi].meta.obj_id))
        .collect();
    let ds = restrict(&ds, &scored_jobs);
    let diagnostics = tally.diagnostics.finish();
    let n = jobs.len() as f64;
    let finish = |scored: Scored, pnp, out: &Path| -> Result<CheckpointEval> {
        let csv = out.join("results.csv");
        dpvl_data::results::write_results(&csv, &scored.results)?;
        // Scored from the CSV just written, so that the table is exactly what `--results` gives.
        let back = dpvl_data::results::read_results(&csv)?;
        let report = evaluate(&ds, &back, Some(&obj_ids), &Thresholds::default())?;
        let e = CheckpointEval {
            images: jobs.len(),
            estimates: scored.results.len(),
            not_found: scored.not_found,
            mean_network_ms: tally.network_ms / n,
            mean_voting_ms: tally.voting_ms / n,
            mean_pnp_ms: scored.pnp_ms / n,
            results_csv: csv,
            pnp,
            diagnostics: diagnostics.clone(),
            locator_checks: tally.locator_checks.clone(),
            unreadable: unreadable.clone(),
            report,
        };
        std::fs::write(out.join("table.txt"), format_table(&e.report))
            .with_context(|| format!("cannot write {}", out.display()))?;
        dpvl_data::bop::write_json(&out.join("report.json"), &e)?;
        Ok(e)
    };
    let mut modes = std::mem::take(&mut tally.modes).into_iter();
    let first = modes.next().expect("the asked-for mode");
    let others = modes
        .zip(other_modes)
        .map(|(s, (mode, out))| finish(s, *mode, out))
        .collect::<Result<Vec<_>>>()?;
    // Last: its report is what says the run finished (`stopped_run`).
    let main = finish(first, a.options.pnp, a.out)?;
    Ok((main, others))
}

/// The predictor on one image: its record for the tally and the journal, and its overlay
/// at `overlay`. An image that cannot be read is a record too (a miss), not an error.
fn score_image(
    a: &EvalArgs,
    ds: &BopDataset,
    (checkpoint, predictor): (usize, &Predictor),
    other_modes: &[(crate::predict::PnpMode, &Path)],
    (scene, im): (&dpvl_data::bop::Scene, &dpvl_data::bop::SceneImage),
    overlay: Option<PathBuf>,
) -> Result<ImageRecord> {
    let obj_id = predictor.meta.obj_id;
    let mut record = ImageRecord {
        checkpoint,
        scene_id: scene.id,
        im_id: im.im_id,
        obj_id,
        unreadable: None,
        network_ms: 0.0,
        voting_ms: 0.0,
        modes: vec![],
        keypoints: None,
        locator: None,
    };
    // A missing image is scored like an undecodable one, and so is one that does not fit
    // its camera (another size than camera.json gives, or an unusable cam_K): one bad file
    // costs one miss, not the run and every prediction made before it.
    let (img, camera) = match read_scene_image(ds, scene, im) {
        Ok(read) => read,
        Err(e) => {
            record.unreadable = Some(format!("{e:#}"));
            let miss = ModeRecord {
                pnp_ms: 0.0,
                pose: None,
            };
            record.modes = vec![miss; 1 + other_modes.len()];
            return Ok(record);
        }
    };
    // The visible boxes of this object's instances that show at all.
    let visible: Vec<&dpvl_data::bop::GtInfo> = im
        .instances
        .iter()
        .enumerate()
        .filter(|(_, g)| g.obj_id == obj_id)
        .filter_map(|(i, _)| im.info.as_ref().map(|info| &info[i]))
        .filter(|info| info.px_count_visib > 0)
        .collect();
    let mut options = a.options.clone();
    if a.oracle_box {
        let truth = visible.iter().max_by_key(|v| v.px_count_visib);
        options.given_box = truth.map(|v| bop_box(v.bbox_visib)).filter(|b| {
            let ok = crate::predict::checked_box(*b, img.dimensions()).is_ok();
            if !ok {
                eprintln!(
                    "warning: scene {} image {}: scene_gt_info.json's bbox_visib {b:?} is no box in the image; the locator looks instead",
                    scene.id, im.im_id
                );
            }
            ok
        });
    }
    let p = predictor
        .predict(&img, &camera, &options)
        .with_context(|| format!("scene {} image {}", scene.id, im.im_id))?;
    let gt = im
        .instances
        .iter()
        .find(|g| g.obj_id == obj_id)
        .map(|g| g.pose);
    if predictor.zoom.is_some() && a.options.zoom {
        record.locator = Some(locator_check(&p, &visible, (scene.id, im.im_id)));
    }
    if let Some(gt) = &gt {
        let truth: Option<Vec<_>> = predictor
            .keypoints_3d
            .iter()
            .map(|k| camera.project(&gt.transform(k)))
            .collect();
        record.keypoints = truth.map(|truth| image_diagnostics(&p, &truth));
    }
    record.network_ms = p.timings.network_ms;
    record.voting_ms = p.timings.voting_ms;
    record.modes.push(ModeRecord::new(&p));
    for (mode, _) in other_modes {
        let options = PredictOptions {
            pnp: *mode,
            ..options.clone()
        };
        record
            .modes
            .push(ModeRecord::new(&predictor.with_pnp(&p, &camera, &options)));
    }
    if let Some(path) = overlay {
        write_overlay(predictor, &img, &camera, &p, gt.as_ref(), &path)?;
    }
    Ok(record)
}

/// An image of `ds` and its camera, or why it cannot be scored: missing, undecodable, or
/// another size than the dataset's camera (its camera.json, or 640x480 without one).
fn read_scene_image(
    ds: &BopDataset,
    scene: &dpvl_data::bop::Scene,
    im: &dpvl_data::bop::SceneImage,
) -> Result<(image::RgbImage, dpvl_geometry::Camera)> {
    let path = scene.rgb_path(im.im_id)?;
    let img = read_rgb(&path)?;
    let camera = ds.camera(im).with_context(|| path.display().to_string())?;
    if img.dimensions() != (camera.width, camera.height) {
        bail!(
            "{}: the image is {}x{} but the dataset's camera is for {}x{} images",
            path.display(),
            img.width(),
            img.height(),
            camera.width,
            camera.height
        );
    }
    Ok((img, camera))
}

/// The dataset with only the (scene, image, object) instances that were predicted, so that
/// `--max-images` does not count the instances it skipped as misses.
fn restrict(ds: &BopDataset, kept: &std::collections::HashSet<(u32, u32, u32)>) -> BopDataset {
    let mut d = ds.clone();
    for s in &mut d.scenes {
        for (&im_id, im) in s.images.iter_mut() {
            let keep: Vec<bool> = im
                .instances
                .iter()
                .map(|g| kept.contains(&(s.id, im_id, g.obj_id)))
                .collect();
            let mut k = keep.iter();
            im.instances.retain(|_| *k.next().unwrap_or(&false));
            if let Some(info) = &mut im.info {
                let mut k = keep.iter();
                info.retain(|_| *k.next().unwrap_or(&false));
            }
        }
        s.images.retain(|_, im| !im.instances.is_empty());
    }
    d
}

/// The oracle: every GT instance's 9 keypoints projected with the GT pose, moved by Gaussian
/// noise of `sigma` px, and turned into a pose by the same PnP as `predict`. Its scores are
/// the ceiling for a keypoint detector with that error on this dataset (a small object far
/// away has its depth fixed by a few pixels, so even 1 px of error costs ADD).
pub fn oracle_results(
    ds: &BopDataset,
    objects: Option<&[u32]>,
    sigma: f64,
    seed: u64,
) -> Result<Vec<BopResult>> {
    use rand::{Rng, SeedableRng};
    if !(sigma.is_finite() && sigma >= 0.0) {
        bail!("--oracle-noise must be a non-negative number of pixels, got {sigma}");
    }
    // Box-Muller: one standard normal draw.
    let normal = |rng: &mut rand_chacha::ChaCha8Rng| {
        let u: f64 = rng.gen_range(f64::EPSILON..1.0);
        let v: f64 = rng.gen();
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut keypoints: std::collections::HashMap<u32, Vec<nalgebra::Vector3<f64>>> =
        Default::default();
    let mut out = vec![];
    for scene in &ds.scenes {
        for im in scene.images.values() {
            let camera = ds.camera(im)?;
            for g in &im.instances {
                if objects.is_some_and(|o| !o.contains(&g.obj_id)) {
                    continue;
                }
                let kps = match keypoints.entry(g.obj_id) {
                    std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
                    std::collections::hash_map::Entry::Vacant(e) => {
                        let mesh = dpvl_data::Mesh::read_ply(&ds.model_path(g.obj_id, false)?)?;
                        let k = dpvl_geometry::object_keypoints(&mesh.vertices_f64())
                            .map_err(anyhow::Error::msg)?;
                        e.insert(k.to_vec())
                    }
                };
                let uv: Option<Vec<nalgebra::Point2<f64>>> = kps
                    .iter()
                    .map(|k| {
                        camera.project(&g.pose.transform(k)).map(|p| {
                            let (dx, dy) = (sigma * normal(&mut rng), sigma * normal(&mut rng));
                            nalgebra::Point2::new(p.x + dx, p.y + dy)
                        })
                    })
                    .collect();
                let Some(uv) = uv else { continue };
                if let Ok(pose) = dpvl_geometry::pnp::solve_pnp(kps, &uv, &camera, None) {
                    out.push(BopResult {
                        scene_id: scene.id,
                        im_id: im.im_id,
                        obj_id: g.obj_id,
                        score: 1.0,
                        pose,
                        time: -1.0,
                    });
                }
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::predict::{Estimate, Prediction};

    /// A journal with records is a stopped run's until a report is written after it: with no
    /// report, or an older one (an earlier run's, before a rerun was killed); and only in a
    /// folder eval wrote.
    #[test]
    fn a_stopped_run_is_a_journal_newer_than_its_report() {
        let dir = std::env::temp_dir().join(format!("dpvl-stopped-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let (journal, report) = (dir.join(JOURNAL), dir.join("report.json"));
        let write = |p: &Path, text: &str| {
            std::fs::write(p, text).unwrap();
            // Apart in time whatever the file system's clock resolution.
            std::thread::sleep(std::time::Duration::from_millis(20));
        };
        write(&journal, "{\"header\":1}\n{\"a\":1}\n{\"a\":2}\n{\"a\"");
        assert_eq!(stopped_run(&dir), None, "not eval's folder");
        write(&dir.join(EVAL_MARKER), "eval's\n");
        assert_eq!(
            stopped_run(&dir),
            Some(2),
            "no report; the cut line is no record"
        );
        write(&report, "{}");
        assert_eq!(stopped_run(&dir), None, "finished");
        write(&journal, "{\"header\":1}\n{\"a\":1}\n");
        assert_eq!(
            stopped_run(&dir),
            Some(1),
            "a rerun killed after an earlier report"
        );
        write(&journal, "{\"header\":1}\n");
        assert_eq!(stopped_run(&dir), None, "nothing scored");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A journal's settings count the set of objects, not their order or repeats, and any
    /// other set is other settings.
    #[test]
    fn a_journal_counts_the_set_of_objects() {
        let dir = std::env::temp_dir().join(format!("dpvl-journal-objects-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let ckpt = dir.join("model.safetensors");
        std::fs::write(&ckpt, b"weights").unwrap();
        let checkpoints = [ckpt];
        let settings = |objects: Option<&[u32]>| {
            let a = EvalArgs {
                checkpoints: &checkpoints,
                ensemble: &[],
                dataset: &dir,
                objects,
                out: &dir,
                device: tch::Device::Cpu,
                precision: Default::default(),
                options: PredictOptions::default(),
                oracle_box: false,
                overlays: 0,
                max_images: None,
                progress: false,
                resume: Resume::Yes,
            };
            journal_settings(&a, &[]).unwrap()
        };
        let one_two = settings(Some(&[1, 2]));
        assert_eq!(settings(Some(&[2, 1])), one_two);
        assert_eq!(settings(Some(&[2, 1, 2])), one_two);
        assert_ne!(settings(Some(&[1])), one_two);
        assert_ne!(settings(None), one_two);
        assert!(
            one_two["binary"]["bytes"].as_u64().unwrap() > 0,
            "{one_two}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
    use dpvl_geometry::voting::VotedKeypoint;
    use dpvl_geometry::Pose;
    use nalgebra::{Matrix2, Point2, Vector3};

    /// A prediction whose 9 keypoints all lie `off` px to the right of `truth`, or none.
    fn prediction(truth: &[Point2<f64>], off: Option<f64>) -> Prediction {
        let estimate = match off {
            Some(d) => Ok(Estimate {
                pose: Pose::from_axis_angle(&Vector3::zeros(), Vector3::new(0.0, 0.0, 500.0)),
                keypoints: truth
                    .iter()
                    .map(|t| VotedKeypoint {
                        location: Point2::new(t.x + d, t.y),
                        inlier_ratio: 1.0,
                        covariance: Matrix2::identity(),
                        hypotheses: 1,
                    })
                    .collect(),
                score: 1.0,
            }),
            None => Err("object not found".into()),
        };
        Prediction {
            estimate,
            mask: vec![],
            foreground_pixels: 0,
            field: None,
            timings: Default::default(),
            located: None,
            whole_mask: None,
        }
    }

    #[test]
    fn the_median_keypoint_error_counts_an_image_without_a_pose_as_infinitely_far() {
        let truth: Vec<Point2<f64>> = (0..9).map(|k| Point2::new(k as f64, 2.0)).collect();
        let mut sums = DiagnosticSums::default();
        for off in [Some(1.0), Some(3.0), None, Some(2.0)] {
            sums.add(&image_diagnostics(&prediction(&truth, off), &truth));
        }
        let d = sums.finish();
        // [1, 2, 3, inf]: the median is 2.5; the mean is over the estimates only.
        assert!((d.median_keypoint_error_px.unwrap() - 2.5).abs() < 1e-12);
        assert!((d.keypoint_error_px.unwrap() - 2.0).abs() < 1e-12);
        sums.add(&image_diagnostics(&prediction(&truth, None), &truth));
        sums.add(&image_diagnostics(&prediction(&truth, None), &truth));
        // [1, 2, 3, inf, inf, inf]: half the images have no pose.
        assert_eq!(sums.finish().median_keypoint_error_px, None);
    }

    fn info(bbox_visib: [i64; 4], px: u64, fract: f64) -> dpvl_data::bop::GtInfo {
        dpvl_data::bop::GtInfo {
            bbox_obj: bbox_visib,
            bbox_visib,
            px_count_all: px,
            px_count_valid: px,
            px_count_visib: px,
            visib_fract: fract,
        }
    }

    #[test]
    fn the_locator_check_scores_the_best_instance_and_counts_misses() {
        let truth: Vec<Point2<f64>> = vec![];
        let (small, large) = (
            info([0, 0, 10, 10], 80, 0.3),
            info([100, 100, 40, 20], 700, 0.9),
        );
        let visible = [&small, &large];
        let mut sums = DiagnosticSums::default();
        let mut add_location = |p: &Prediction, ids| {
            let c = locator_check(p, &visible, ids);
            sums.count_location(&c);
            c
        };
        // On the large instance (pixels 100-140 by 100-120: edges 100-141 by 100-121),
        // shifted by 10 px: IoU 651/1071.
        let mut p = prediction(&truth, None);
        p.located = Some([110.0, 100.0, 151.0, 121.0]);
        let c = add_location(&p, (3, 7));
        assert!(
            (c.best_iou - 31.0 * 21.0 / (2.0 * 41.0 * 21.0 - 31.0 * 21.0)).abs() < 1e-12,
            "{}",
            c.best_iou
        );
        assert_eq!((c.scene_id, c.im_id, c.px_count_visib), (3, 7, 700));
        assert!((c.visib_fract - 0.9).abs() < 1e-12);
        // On clutter: no overlap, a false positive.
        p.located = Some([300.0, 300.0, 340.0, 320.0]);
        assert_eq!(add_location(&p, (3, 8)).best_iou, 0.0);
        // Nothing located: a miss, and no box to report.
        p.located = None;
        let c = add_location(&p, (3, 9));
        assert_eq!((c.located, c.best_iou), (None, 0.0));
        let d = sums.finish();
        assert!((d.locator_recall.unwrap() - 1.0 / 3.0).abs() < 1e-12);
        assert!((d.locator_false_positives_per_image.unwrap() - 1.0 / 3.0).abs() < 1e-12);
    }

    /// A box whose corner sum would overflow an i64 (a corrupt scene_gt_info.json) is scored
    /// as a box far away, without a panic (tests build with overflow checks on).
    #[test]
    fn an_absurd_visible_box_is_scored_without_overflow() {
        let truth: Vec<Point2<f64>> = vec![];
        let absurd = info([i64::MAX, i64::MAX, i64::MAX, 5], 80, 0.3);
        let mut p = prediction(&truth, None);
        p.located = Some([0.0, 0.0, 40.0, 20.0]);
        let c = locator_check(&p, &[&absurd], (1, 1));
        assert_eq!(c.best_iou, 0.0);
    }
}
