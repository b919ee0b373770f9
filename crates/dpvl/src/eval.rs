//! Evaluation as the paper reports it (Sec. 4.2, Tables 1-3): per object, the share of GT
//! instances whose estimate is correct under ADD(-S) at 10% of the diameter, under the 2D
//! projection error at 5 px, and under 5 cm / 5 degrees, with the mean over objects.
//!
//! Estimates come as BOP-challenge results. Each GT instance is matched to at most one
//! estimate of the same object in the same image (highest score first, each to the free GT
//! instance it fits best); a GT instance with no estimate counts as wrong.

use anyhow::{bail, Context, Result};
use dpvl_data::{BopDataset, BopResult, Mesh};
use dpvl_geometry::metrics::{add_or_add_s, PoseErrors, Thresholds};
use dpvl_geometry::ModelPoints;
use rayon::prelude::*;
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};

/// The LINEMOD object names, for tables.
pub fn object_name(obj_id: u32) -> String {
    const NAMES: [&str; 15] = [
        "ape",
        "benchvise",
        "bowl",
        "camera",
        "can",
        "cat",
        "cup",
        "driller",
        "duck",
        "eggbox",
        "glue",
        "holepuncher",
        "iron",
        "lamp",
        "phone",
    ];
    NAMES
        .get((obj_id as usize).wrapping_sub(1))
        .map_or_else(|| format!("obj_{obj_id:06}"), |s| s.to_string())
}

/// One GT instance and how its estimate scored.
#[derive(Clone, Debug, Serialize)]
pub struct InstanceScore {
    pub scene_id: u32,
    pub im_id: u32,
    pub obj_id: u32,
    pub gt_idx: usize,
    /// `None` when no estimate was given for it.
    pub add_s_mm: Option<f64>,
    pub projection_px: Option<f64>,
    pub translation_mm: Option<f64>,
    pub rotation_deg: Option<f64>,
    pub add_s_correct: bool,
    pub projection_correct: bool,
    pub cm_degree_correct: bool,
    /// The share of the instance that shows (scene_gt_info.json), when the dataset has it.
    pub visib_fract: Option<f64>,
    /// The estimate's depth error as a share of the true depth, in percent (estimate minus
    /// truth: positive is too far). Its sign tells a model that shrinks occluded objects'
    /// keypoints toward their visible part (placing them too far) from plain noise.
    pub depth_error_percent: Option<f64>,
}

/// The bands of visible fraction that the table breaks each object into: occlusion is where
/// LM-O's scores are lost (the paper's Sec. 4.3), so a model is judged on each band.
pub const VISIBILITY_BANDS: [(f64, f64); 3] = [(0.0, 0.8), (0.8, 0.95), (0.95, 1.0)];

/// One object's scores over the instances whose visible fraction is in one band.
#[derive(Clone, Debug, Serialize)]
pub struct VisibilityRow {
    pub obj_id: u32,
    pub name: String,
    /// Scored by ADD-S, as [`ObjectRow::symmetric`].
    pub symmetric: bool,
    /// The band, `lo <= visib_fract < hi` (the last band includes 1).
    pub lo: f64,
    pub hi: f64,
    pub instances: usize,
    pub add_s: f64,
    pub projection_2d: f64,
    /// The median of [`InstanceScore::depth_error_percent`] over the band's estimates.
    pub median_depth_error_percent: Option<f64>,
}

/// One row of the paper-style table (percentages).
#[derive(Clone, Debug, Serialize)]
pub struct ObjectRow {
    pub obj_id: u32,
    pub name: String,
    pub symmetric: bool,
    pub instances: usize,
    pub estimated: usize,
    pub add_s: f64,
    pub projection_2d: f64,
    pub cm_degree: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    pub objects: Vec<ObjectRow>,
    /// Means over objects, as the paper's tables average.
    pub mean_add_s: f64,
    pub mean_projection_2d: f64,
    pub mean_cm_degree: f64,
    pub instances: Vec<InstanceScore>,
    /// Each object by visible fraction ([`VISIBILITY_BANDS`]); empty when the dataset has no
    /// scene_gt_info.json.
    pub by_visibility: Vec<VisibilityRow>,
    /// Estimates (of the objects scored) for a scene, image and object that the dataset does
    /// not annotate: a results file for another dataset scores 0% with all of them here.
    pub unmatched_estimates: usize,
}

/// Scores `results` against every GT instance of `dataset` (restricted to `objects` when
/// given). Model points come from `models_eval/` when the dataset has it (what BOP scores
/// with), else from `models/`.
pub fn evaluate(
    dataset: &BopDataset,
    results: &[BopResult],
    objects: Option<&[u32]>,
    th: &Thresholds,
) -> Result<EvalReport> {
    let wanted = |id: u32| objects.is_none_or(|o| o.contains(&id));
    let mut obj_ids: Vec<u32> = dataset
        .instances()
        .map(|(_, _, _, g)| g.obj_id)
        .filter(|&id| wanted(id))
        .collect();
    obj_ids.sort_unstable();
    obj_ids.dedup();
    // A table of 0% for objects the dataset never shows would be a made-up number.
    if let Some(asked) = objects {
        let missing: Vec<String> = asked
            .iter()
            .filter(|id| !obj_ids.contains(id))
            .map(|id| id.to_string())
            .collect();
        if !missing.is_empty() {
            bail!(
                "--objects: the dataset has no ground-truth instance of object {}",
                missing.join(", ")
            );
        }
    }
    if obj_ids.is_empty() {
        bail!("the dataset has no ground-truth instance to score");
    }
    let mut models = HashMap::new();
    for &id in &obj_ids {
        let info = dataset
            .models_info
            .get(&id)
            .with_context(|| format!("object {id} is annotated but not in models_info.json"))?;
        let mesh = Mesh::read_ply(&dataset.model_path(id, true)?)?;
        let points = ModelPoints::new(mesh.vertices_f64()).map_err(anyhow::Error::msg)?;
        models.insert(id, (points, info.clone()));
    }

    // Estimates by (scene, image, object), best score first.
    let mut estimates: HashMap<(u32, u32, u32), Vec<&BopResult>> = HashMap::new();
    for r in results {
        estimates
            .entry((r.scene_id, r.im_id, r.obj_id))
            .or_default()
            .push(r);
    }
    for v in estimates.values_mut() {
        v.sort_by(|a, b| b.score.total_cmp(&a.score));
    }

    // GT instances grouped the same way, so that each group is matched on its own.
    let mut groups: BTreeMap<(u32, u32, u32), Vec<usize>> = BTreeMap::new();
    let mut cams = HashMap::new();
    for (scene, im, gt_idx, g) in dataset.instances() {
        if wanted(g.obj_id) {
            groups
                .entry((scene.id, im.im_id, g.obj_id))
                .or_default()
                .push(gt_idx);
            cams.insert((scene.id, im.im_id), (dataset.camera(im)?, im));
        }
    }
    let scored: Vec<Vec<InstanceScore>> = groups
        .par_iter()
        .map(|(&(scene_id, im_id, obj_id), gt_idxs)| {
            let (cam, im) = &cams[&(scene_id, im_id)];
            let (points, info) = &models[&obj_id];
            let sym = info.is_symmetric();
            let visib_fract = |gt_idx: usize| {
                im.info
                    .as_ref()
                    .and_then(|v| v.get(gt_idx))
                    .map(|g| g.visib_fract)
            };
            let mut free: Vec<usize> = gt_idxs.clone();
            let mut out: Vec<InstanceScore> = Vec::new();
            for est in estimates
                .get(&(scene_id, im_id, obj_id))
                .into_iter()
                .flatten()
            {
                let Some((slot, _)) = free
                    .iter()
                    .enumerate()
                    .map(|(k, &i)| {
                        (
                            k,
                            add_or_add_s(points, &est.pose, &im.instances[i].pose, sym),
                        )
                    })
                    .min_by(|a, b| a.1.total_cmp(&b.1))
                else {
                    break;
                };
                let gt_idx = free.remove(slot);
                let e =
                    PoseErrors::compute(points, &est.pose, &im.instances[gt_idx].pose, cam, sym);
                let (a, p, c) = e.correct(info.diameter, th);
                let gt_z = im.instances[gt_idx].pose.t.z;
                out.push(InstanceScore {
                    scene_id,
                    im_id,
                    obj_id,
                    gt_idx,
                    add_s_mm: Some(e.add_s),
                    projection_px: Some(e.projection_px),
                    translation_mm: Some(e.translation_mm),
                    rotation_deg: Some(e.rotation_deg),
                    add_s_correct: a,
                    projection_correct: p,
                    cm_degree_correct: c,
                    visib_fract: visib_fract(gt_idx),
                    depth_error_percent: (gt_z.abs() > 0.0)
                        .then(|| 100.0 * (est.pose.t.z - gt_z) / gt_z),
                });
            }
            out.extend(free.into_iter().map(|gt_idx| InstanceScore {
                scene_id,
                im_id,
                obj_id,
                gt_idx,
                add_s_mm: None,
                projection_px: None,
                translation_mm: None,
                rotation_deg: None,
                add_s_correct: false,
                projection_correct: false,
                cm_degree_correct: false,
                visib_fract: visib_fract(gt_idx),
                depth_error_percent: None,
            }));
            out.sort_by_key(|s| s.gt_idx);
            out
        })
        .collect();
    let instances: Vec<InstanceScore> = scored.into_iter().flatten().collect();
    let unmatched_estimates = results
        .iter()
        .filter(|r| wanted(r.obj_id) && !groups.contains_key(&(r.scene_id, r.im_id, r.obj_id)))
        .count();
    let mut report = summarise(
        instances,
        &models
            .iter()
            .map(|(k, v)| (*k, v.1.is_symmetric()))
            .collect(),
    );
    report.unmatched_estimates = unmatched_estimates;
    Ok(report)
}

fn percent(n: usize, of: usize) -> f64 {
    if of == 0 {
        0.0
    } else {
        100.0 * n as f64 / of as f64
    }
}

fn summarise(instances: Vec<InstanceScore>, symmetric: &HashMap<u32, bool>) -> EvalReport {
    let mut by_obj: BTreeMap<u32, Vec<&InstanceScore>> = BTreeMap::new();
    for s in &instances {
        by_obj.entry(s.obj_id).or_default().push(s);
    }
    let objects: Vec<ObjectRow> = by_obj
        .iter()
        .map(|(&obj_id, v)| {
            let count = |f: fn(&InstanceScore) -> bool| v.iter().filter(|s| f(s)).count();
            ObjectRow {
                obj_id,
                name: object_name(obj_id),
                symmetric: symmetric.get(&obj_id).copied().unwrap_or(false),
                instances: v.len(),
                estimated: v.iter().filter(|s| s.add_s_mm.is_some()).count(),
                add_s: percent(count(|s| s.add_s_correct), v.len()),
                projection_2d: percent(count(|s| s.projection_correct), v.len()),
                cm_degree: percent(count(|s| s.cm_degree_correct), v.len()),
            }
        })
        .collect();
    let by_visibility = by_visibility(&by_obj, symmetric);
    let mean = |f: fn(&ObjectRow) -> f64| {
        if objects.is_empty() {
            0.0
        } else {
            objects.iter().map(f).sum::<f64>() / objects.len() as f64
        }
    };
    EvalReport {
        mean_add_s: mean(|o| o.add_s),
        mean_projection_2d: mean(|o| o.projection_2d),
        mean_cm_degree: mean(|o| o.cm_degree),
        objects,
        by_visibility,
        instances,
        unmatched_estimates: 0,
    }
}

/// The median (the mean of the middle two for an even count); None for no values.
pub fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    Some(if v.len() % 2 == 1 {
        v[m]
    } else {
        0.5 * (v[m - 1] + v[m])
    })
}

fn by_visibility(
    by_obj: &BTreeMap<u32, Vec<&InstanceScore>>,
    symmetric: &HashMap<u32, bool>,
) -> Vec<VisibilityRow> {
    let mut rows = vec![];
    for (&obj_id, v) in by_obj {
        if v.iter().any(|s| s.visib_fract.is_none()) {
            continue;
        }
        for (k, &(lo, hi)) in VISIBILITY_BANDS.iter().enumerate() {
            let last = k + 1 == VISIBILITY_BANDS.len();
            let band: Vec<&&InstanceScore> = v
                .iter()
                .filter(|s| {
                    let f = s.visib_fract.unwrap_or(0.0);
                    f >= lo && (f < hi || last)
                })
                .collect();
            if band.is_empty() {
                continue; // a 0% of nothing would read as a failure
            }
            let count = |f: fn(&InstanceScore) -> bool| band.iter().filter(|s| f(s)).count();
            rows.push(VisibilityRow {
                obj_id,
                name: object_name(obj_id),
                symmetric: symmetric.get(&obj_id).copied().unwrap_or(false),
                lo,
                hi,
                instances: band.len(),
                add_s: percent(count(|s| s.add_s_correct), band.len()),
                projection_2d: percent(count(|s| s.projection_correct), band.len()),
                median_depth_error_percent: median(
                    band.iter().filter_map(|s| s.depth_error_percent).collect(),
                ),
            });
        }
    }
    rows
}

/// An object's name in the table: a `*` marks one scored by ADD-S.
fn marked(name: &str, symmetric: bool) -> String {
    if symmetric {
        format!("{name}*")
    } else {
        name.to_string()
    }
}

/// The paper-style table as text.
pub fn format_table(r: &EvalReport) -> String {
    let mut s = format!(
        "{:<14} {:>9} {:>9} {:>9} {:>9} {:>9}\n",
        "object", "instances", "estimated", "ADD(-S)", "2D proj", "5cm 5deg"
    );
    for o in &r.objects {
        let name = marked(&o.name, o.symmetric);
        s += &format!(
            "{:<14} {:>9} {:>9} {:>9.2} {:>9.2} {:>9.2}\n",
            name, o.instances, o.estimated, o.add_s, o.projection_2d, o.cm_degree
        );
    }
    s += &format!(
        "{:<14} {:>9} {:>9} {:>9.2} {:>9.2} {:>9.2}\n",
        "mean",
        r.instances.len(),
        r.instances.iter().filter(|i| i.add_s_mm.is_some()).count(),
        r.mean_add_s,
        r.mean_projection_2d,
        r.mean_cm_degree
    );
    s += "(* symmetric: ADD-S; ADD(-S) < 10% of the diameter, 2D projection < 5 px)\n";
    if !r.by_visibility.is_empty() {
        s += &format!(
            "{:<14} {:>9} {:>9} {:>9} {:>9} {:>11}\n",
            "by visibility", "visible", "instances", "ADD(-S)", "2D proj", "depth err %"
        );
        for v in &r.by_visibility {
            let depth = v
                .median_depth_error_percent
                .map_or_else(|| "-".to_string(), |d| format!("{d:+.2}"));
            s += &format!(
                "{:<14} {:>9} {:>9} {:>9.2} {:>9.2} {:>11}\n",
                marked(&v.name, v.symmetric),
                format!("{:.2}-{:.2}", v.lo, v.hi),
                v.instances,
                v.add_s,
                v.projection_2d,
                depth
            );
        }
        s += "(visible: the share of the object that shows, from scene_gt_info.json; depth err: the median of (estimate - truth) / truth depth, positive is too far)\n";
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scored(visib: Option<f64>, correct: bool, depth: Option<f64>) -> InstanceScore {
        InstanceScore {
            scene_id: 0,
            im_id: 0,
            obj_id: 8,
            gt_idx: 0,
            add_s_mm: depth.map(|_| 1.0),
            projection_px: depth.map(|_| 1.0),
            translation_mm: depth.map(|_| 1.0),
            rotation_deg: depth.map(|_| 1.0),
            add_s_correct: correct,
            projection_correct: correct,
            cm_degree_correct: correct,
            visib_fract: visib,
            depth_error_percent: depth,
        }
    }

    #[test]
    fn each_instance_is_scored_in_its_visibility_band() {
        let instances = vec![
            scored(Some(0.5), false, Some(9.0)),
            scored(Some(0.79), false, Some(5.0)),
            scored(Some(0.8), true, Some(1.0)),
            scored(Some(0.9), false, None),
            scored(Some(0.95), true, Some(-1.0)),
            scored(Some(1.0), true, Some(0.5)),
            scored(Some(0.99), false, Some(3.0)),
        ];
        let r = summarise(instances, &HashMap::from([(8, false)]));
        let rows: Vec<(usize, f64, Option<f64>)> = r
            .by_visibility
            .iter()
            .map(|v| (v.instances, v.add_s, v.median_depth_error_percent))
            .collect();
        assert_eq!(
            rows,
            vec![
                (2, 0.0, Some(7.0)),
                // The not-found instance counts as wrong and has no depth error.
                (2, 50.0, Some(1.0)),
                // 1.0 falls in the last band.
                (3, 100.0 * 2.0 / 3.0, Some(0.5)),
            ]
        );
        assert_eq!(r.objects[0].instances, 7);
        let table = format_table(&r);
        assert!(table.contains("0.00-0.80"), "{table}");
        assert!(table.contains("+7.00"), "{table}");
        // A symmetric object's bands are marked as its row is: they are ADD-S too.
        let sym = summarise(
            vec![scored(Some(0.5), true, Some(1.0))],
            &HashMap::from([(8, true)]),
        );
        let band_line = format_table(&sym)
            .lines()
            .find(|l| l.contains("0.00-0.80"))
            .map(str::to_string);
        assert!(
            band_line
                .as_deref()
                .is_some_and(|l| l.starts_with("driller*")),
            "{band_line:?}"
        );
        assert!(!table.contains("driller*"), "{table}");
        // A dataset without scene_gt_info.json gets no bands rather than made-up ones.
        let r = summarise(vec![scored(None, true, Some(0.0))], &HashMap::new());
        assert!(r.by_visibility.is_empty());
        assert!(!format_table(&r).contains("by visibility"));
    }
}
