//! The geometry chain and the metrics on the real LM-O development split: GT keypoints with
//! 1 px noise through EPnP, written as a BOP results CSV, scored by `dpvl eval`.

use dpvl_data::results::{write_results, BopResult};
use dpvl_data::testdata::lmo_dir;
use dpvl_data::{BopDataset, Mesh};
use dpvl_geometry::metrics::{add, add_s};
use dpvl_geometry::{object_keypoints, refine_pose, solve_pnp, ModelPoints, Pose};
use nalgebra::{Point2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::HashMap;
use std::process::Command;

fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.gen_range(f64::EPSILON..1.0);
    let u2: f64 = rng.gen_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("dpvl-{name}-{}", std::process::id()));
    // A crashed earlier run with the same process id leaves its files (and links) behind.
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn eval_json(results: &std::path::Path, dataset: &std::path::Path) -> serde_json::Value {
    let out = Command::new(env!("CARGO_BIN_EXE_dpvl"))
        .args(["eval", "--json", "--results"])
        .arg(results)
        .arg("--dataset")
        .arg(dataset)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn results_for(ds: &BopDataset, pose_of: impl Fn(u32, &Pose) -> Option<Pose>) -> Vec<BopResult> {
    ds.instances()
        .filter_map(|(s, im, _, g)| {
            pose_of(g.obj_id, &g.pose).map(|pose| BopResult {
                scene_id: s.id,
                im_id: im.im_id,
                obj_id: g.obj_id,
                score: 1.0,
                pose,
                time: -1.0,
            })
        })
        .collect()
}

/// Projects every instance's keypoints with its GT pose, adds Gaussian noise of `sigma` px,
/// solves EPnP + LM, and scores the poses with `dpvl eval`. Also returns, per instance, our
/// mean reprojection error minus that of the maximum-likelihood pose (LM started at the GT
/// pose), in px: at most about 0 when our solver finds the optimum.
fn geometry_chain(
    ds: &BopDataset,
    lmo: &std::path::Path,
    sigma: f64,
) -> (serde_json::Value, Vec<f64>) {
    let mut kps = HashMap::new();
    for id in ds.models_info.keys() {
        let mesh = Mesh::read_ply(&ds.model_path(*id, false).unwrap()).unwrap();
        kps.insert(*id, object_keypoints(&mesh.vertices_f64()).unwrap());
    }
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let mut results = vec![];
    let mut from_ml = vec![];
    for (s, im, _, g) in ds.instances() {
        let cam = ds.camera(im).unwrap();
        let k3 = &kps[&g.obj_id];
        let k2: Vec<Point2<f64>> = k3
            .iter()
            .map(|k| {
                let p = cam.project(&g.pose.transform(k)).unwrap();
                Point2::new(
                    p.x + sigma * gaussian(&mut rng),
                    p.y + sigma * gaussian(&mut rng),
                )
            })
            .collect();
        let pose = solve_pnp(k3, &k2, &cam, None).unwrap();
        let ml = refine_pose(&g.pose, k3, &k2, &cam, None, 50);
        let err = |p: &Pose| dpvl_geometry::pnp::reprojection_error(p, k3, &k2, &cam);
        from_ml.push(err(&pose) - err(&ml));
        results.push(BopResult {
            scene_id: s.id,
            im_id: im.im_id,
            obj_id: g.obj_id,
            score: 1.0,
            pose,
            time: -1.0,
        });
    }
    let dir = tmp(&format!("chain-{sigma}"));
    let csv = dir.join("results.csv");
    write_results(&csv, &results).unwrap();
    let report = eval_json(&csv, lmo);
    std::fs::remove_dir_all(&dir).unwrap();
    (report, from_ml)
}

#[test]
fn noisy_gt_keypoints_through_epnp_reach_the_maximum_likelihood_pose() {
    let Some(lmo) = lmo_dir() else { return };
    let ds = BopDataset::open(&lmo).unwrap();
    // With 1 px noise the depth of a 10 cm object at 1 m is uncertain by a few cm, so ADD(-S)
    // is far from 99% for the small objects (ape, cat, duck) even for the best possible
    // solver. What the solver must do is find that best pose: the maximum-likelihood one.
    let (report, from_ml) = geometry_chain(&ds, &lmo, 1.0);
    let mean = report["mean_add_s"].as_f64().unwrap();
    let proj = report["mean_projection_2d"].as_f64().unwrap();
    let at_ml = from_ml.iter().filter(|&&d| d < 1e-3).count() as f64 / from_ml.len() as f64;
    eprintln!("1 px: mean ADD(-S) {mean:.2}%, 2D projection {proj:.2}%, {:.1}% of poses at the ML optimum", 100.0 * at_ml);
    for o in report["objects"].as_array().unwrap() {
        eprintln!(
            "  {:<12} ADD(-S) {:6.2}  2D {:6.2}",
            o["name"].as_str().unwrap(),
            o["add_s"].as_f64().unwrap(),
            o["projection_2d"].as_f64().unwrap()
        );
    }
    assert!(
        at_ml >= 0.99,
        "only {at_ml} of the poses reach the ML optimum"
    );
    assert!(proj >= 99.0, "2D projection {proj}");
    // At 0.1 px the chain is accurate enough for ADD(-S) too.
    let (report, _) = geometry_chain(&ds, &lmo, 0.1);
    let mean = report["mean_add_s"].as_f64().unwrap();
    eprintln!("0.1 px: mean ADD(-S) {mean:.2}%");
    assert!(mean >= 99.0, "mean ADD(-S) at 0.1 px {mean}");
}

#[test]
fn gt_poses_score_100_percent_and_shifted_ones_fail() {
    let Some(lmo) = lmo_dir() else { return };
    let ds = BopDataset::open(&lmo).unwrap();
    let dir = tmp("metrics");
    let csv = dir.join("gt.csv");
    write_results(&csv, &results_for(&ds, |_, p| Some(*p))).unwrap();
    let r = eval_json(&csv, &lmo);
    for key in ["mean_add_s", "mean_projection_2d", "mean_cm_degree"] {
        assert_eq!(r[key].as_f64().unwrap(), 100.0, "{key}");
    }
    // Shifted by 0.2 x diameter along x: every instance fails ADD. (ADD-S may still accept a
    // shift that slides a symmetric object along itself, so only asymmetric ones must fail.)
    let shifted = results_for(&ds, |id, p| {
        let d = ds.models_info[&id].diameter;
        Some(Pose::new(p.r, p.t + Vector3::new(0.2 * d, 0.0, 0.0)))
    });
    write_results(&csv, &shifted).unwrap();
    let r = eval_json(&csv, &lmo);
    for o in r["objects"].as_array().unwrap() {
        if !o["symmetric"].as_bool().unwrap() {
            assert_eq!(o["add_s"].as_f64().unwrap(), 0.0, "{}", o["name"]);
        }
    }
    for (_, _, _, g) in ds.instances() {
        let m = Mesh::read_ply(&ds.model_path(g.obj_id, true).unwrap()).unwrap();
        let m = ModelPoints::new(m.vertices_f64()).unwrap();
        let d = ds.models_info[&g.obj_id].diameter;
        let est = Pose::new(g.pose.r, g.pose.t + Vector3::new(0.2 * d, 0.0, 0.0));
        assert!(add(&m, &est, &g.pose) > 0.1 * d);
    }
    // Missing estimates count as wrong: drop the ape's and its score is 0, the rest 100.
    write_results(&csv, &results_for(&ds, |id, p| (id != 1).then_some(*p))).unwrap();
    let r = eval_json(&csv, &lmo);
    for o in r["objects"].as_array().unwrap() {
        let want = if o["obj_id"] == 1 { 0.0 } else { 100.0 };
        assert_eq!(o["add_s"].as_f64().unwrap(), want);
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn add_s_never_exceeds_add_and_forgives_the_eggbox_symmetry() {
    let Some(lmo) = lmo_dir() else { return };
    let ds = BopDataset::open(&lmo).unwrap();
    let mut models = HashMap::new();
    for id in ds.models_info.keys() {
        let m = Mesh::read_ply(&ds.model_path(*id, true).unwrap()).unwrap();
        models.insert(*id, ModelPoints::new(m.vertices_f64()).unwrap());
    }
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut eggboxes = 0;
    for (_, _, _, g) in ds.instances() {
        let m = &models[&g.obj_id];
        // A perturbed estimate.
        let est = Pose::from_axis_angle(
            &Vector3::new(rng.gen_range(-0.2..0.2), rng.gen_range(-0.2..0.2), 0.1),
            Vector3::new(5.0, -3.0, 10.0),
        )
        .compose(&g.pose);
        assert!(add_s(m, &est, &g.pose) <= add(m, &est, &g.pose) + 1e-9);
        if g.obj_id == 10 {
            eggboxes += 1;
            let sym = ds.models_info[&10].symmetries_discrete[0];
            let flipped = g.pose.compose(&sym);
            let d = ds.models_info[&10].diameter;
            assert!(
                add_s(m, &flipped, &g.pose) < 0.02 * d,
                "ADD-S {}",
                add_s(m, &flipped, &g.pose)
            );
            assert!(add(m, &flipped, &g.pose) > 0.3 * d);
        }
    }
    assert!(eggboxes > 10);
}

/// The dataset with every object's symmetries removed from its models_info.json (the rest are
/// links to the real files).
fn without_symmetries(lmo: &std::path::Path, dir: &std::path::Path) -> std::path::PathBuf {
    let out = dir.join("lmo_asymmetric");
    std::fs::create_dir_all(&out).unwrap();
    for entry in std::fs::read_dir(lmo).unwrap() {
        let entry = entry.unwrap();
        let name = entry.file_name();
        if name == "models" || name == "models_eval" {
            let models = out.join(&name);
            std::fs::create_dir_all(&models).unwrap();
            for f in std::fs::read_dir(entry.path()).unwrap() {
                let f = f.unwrap();
                if f.file_name() == "models_info.json" {
                    let mut info: serde_json::Value =
                        serde_json::from_slice(&std::fs::read(f.path()).unwrap()).unwrap();
                    for o in info.as_object_mut().unwrap().values_mut() {
                        let o = o.as_object_mut().unwrap();
                        o.remove("symmetries_discrete");
                        o.remove("symmetries_continuous");
                    }
                    std::fs::write(models.join("models_info.json"), info.to_string()).unwrap();
                } else {
                    std::os::unix::fs::symlink(f.path(), models.join(f.file_name())).unwrap();
                }
            }
        } else {
            std::os::unix::fs::symlink(entry.path(), out.join(&name)).unwrap();
        }
    }
    out
}

/// The eggbox and the glue are symmetric in LM-O's models_info.json: estimates turned by one
/// of their discrete symmetries score as correct by ADD-S, through `dpvl eval`, and as wrong
/// once the symmetries are gone (so ADD applies).
#[test]
fn eval_scores_symmetry_flipped_eggbox_and_glue_correct_by_add_s_only() {
    let Some(lmo) = lmo_dir() else { return };
    let ds = BopDataset::open(&lmo).unwrap();
    let dir = tmp("symmetric");
    let csv = dir.join("flipped.csv");
    let flipped = results_for(&ds, |id, p| {
        Some(match ds.models_info[&id].symmetries_discrete.first() {
            Some(sym) if id == 10 || id == 11 => p.compose(sym),
            _ => *p,
        })
    });
    let turned = flipped
        .iter()
        .zip(results_for(&ds, |_, p| Some(*p)))
        .filter(|(f, g)| f.pose != g.pose)
        .count();
    assert!(turned > 20, "{turned} eggbox and glue instances turned");
    write_results(&csv, &flipped).unwrap();
    let score = |dataset: &std::path::Path, id: u64| {
        let r = eval_json(&csv, dataset);
        let o = r["objects"]
            .as_array()
            .unwrap()
            .iter()
            .find(|o| o["obj_id"] == id)
            .unwrap()
            .clone();
        (
            o["symmetric"].as_bool().unwrap(),
            o["add_s"].as_f64().unwrap(),
        )
    };
    for id in [10, 11] {
        assert_eq!(
            score(&lmo, id),
            (true, 100.0),
            "obj {id} with its symmetries"
        );
    }
    assert_eq!(score(&lmo, 1), (false, 100.0), "the ape is untouched");
    let asymmetric = without_symmetries(&lmo, &dir);
    for id in [10, 11] {
        assert_eq!(score(&asymmetric, id), (false, 0.0), "obj {id} by ADD");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
