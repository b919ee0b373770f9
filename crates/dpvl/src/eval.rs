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
        instances,
        unmatched_estimates: 0,
    }
}

/// The paper-style table as text.
pub fn format_table(r: &EvalReport) -> String {
    let mut s = format!(
        "{:<14} {:>9} {:>9} {:>9} {:>9} {:>9}\n",
        "object", "instances", "estimated", "ADD(-S)", "2D proj", "5cm 5deg"
    );
    for o in &r.objects {
        let name = if o.symmetric {
            format!("{}*", o.name)
        } else {
            o.name.clone()
        };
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
    s
}
