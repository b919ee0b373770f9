//! EPnP against OpenCV 5's `SOLVEPNP_EPNP` on the same 1,000 LM-O-like noisy cases
//! (the fixture is written by `bench/epnp_opencv.py --write-fixture`).

use dpvl_geometry::{epnp, solve_pnp, Camera, Pose};
use nalgebra::{Point2, Vector3};
use serde_json::Value;

fn percentile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn arr<const N: usize>(v: &Value) -> [f64; N] {
    let a: Vec<f64> = v
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    a.try_into().unwrap()
}

#[test]
fn epnp_is_at_least_as_accurate_as_opencv() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/epnp_opencv.json"
    ))
    .unwrap();
    let fx: Value = serde_json::from_str(&text).unwrap();
    let cam = Camera::from_k(&arr::<9>(&fx["K"]), 640, 480).unwrap();
    let (mut ours, mut raw, mut cv) = (vec![], vec![], vec![]);
    for c in fx["cases"].as_array().unwrap() {
        let p3: Vec<Vector3<f64>> = c["points_3d"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| Vector3::from(arr::<3>(p)))
            .collect();
        let p2: Vec<Point2<f64>> = c["points_2d"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| Point2::from(arr::<2>(p)))
            .collect();
        let gt = Pose::from_bop(&arr(&c["R_gt"]), &arr(&c["t_gt"]));
        let opencv = Pose::from_bop(&arr(&c["R_opencv"]), &arr(&c["t_opencv"]));
        cv.push(opencv.rotation_error_deg(&gt));
        raw.push(epnp(&p3, &p2, &cam).unwrap().rotation_error_deg(&gt));
        ours.push(
            solve_pnp(&p3, &p2, &cam, None)
                .unwrap()
                .rotation_error_deg(&gt),
        );
    }
    assert_eq!(ours.len(), 1000);
    let stats = |v: &mut Vec<f64>| (percentile(v, 0.5), percentile(v, 0.95));
    let (cv_med, cv_p95) = stats(&mut cv);
    let (raw_med, raw_p95) = stats(&mut raw);
    let (med, p95) = stats(&mut ours);
    eprintln!("rotation error (deg): OpenCV EPnP median {cv_med:.3} p95 {cv_p95:.3}; dpvl EPnP {raw_med:.3} / {raw_p95:.3}; dpvl EPnP+LM {med:.3} / {p95:.3}");
    assert!(
        med <= cv_med && p95 <= cv_p95,
        "refined: {med} {p95} vs OpenCV {cv_med} {cv_p95}"
    );
    // EPnP alone, before refinement, is no worse than OpenCV's either.
    assert!(
        raw_med <= cv_med && raw_p95 <= cv_p95,
        "raw: {raw_med} {raw_p95} vs {cv_med} {cv_p95}"
    );
}
