//! The pose metrics of the paper's tables (Sec. 4.2): ADD, ADD-S for symmetric objects,
//! the 2D projection error, and the 5 cm / 5 degree criterion.

use crate::camera::Camera;
use crate::pose::Pose;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::Vector3;

/// The model points a metric averages over, with a kd-tree for ADD-S's nearest neighbours.
///
/// ADD-S is rigid-invariant, so the tree is built once in model coordinates and each query is
/// moved into the estimated pose's model frame instead of re-posing the whole model.
pub struct ModelPoints {
    pub points: Vec<Vector3<f64>>,
    tree: ImmutableKdTree<f64, 3>,
}

impl ModelPoints {
    /// Errors for an empty or non-finite point set.
    pub fn new(points: Vec<Vector3<f64>>) -> Result<ModelPoints, String> {
        if points.is_empty() {
            return Err("a metric needs at least one model point".into());
        }
        if !points.iter().all(|p| p.iter().all(|v| v.is_finite())) {
            return Err("the model has non-finite points".into());
        }
        let raw: Vec<[f64; 3]> = points.iter().map(|p| [p.x, p.y, p.z]).collect();
        let tree = ImmutableKdTree::new_from_slice(&raw);
        Ok(ModelPoints { points, tree })
    }
}

/// ADD: the mean distance between the model's points under the two poses (mm).
pub fn add(model: &ModelPoints, est: &Pose, gt: &Pose) -> f64 {
    let sum: f64 = model
        .points
        .iter()
        .map(|x| (est.transform(x) - gt.transform(x)).norm())
        .sum();
    sum / model.points.len() as f64
}

/// ADD-S: the mean, over the GT-posed points, of the distance to the nearest estimated-pose
/// point (mm). Never larger than ADD.
pub fn add_s(model: &ModelPoints, est: &Pose, gt: &Pose) -> f64 {
    let rt = est.r.transpose();
    let sum: f64 = model
        .points
        .iter()
        .map(|x| {
            let q = rt * (gt.transform(x) - est.t);
            model
                .tree
                .nearest_one::<SquaredEuclidean>(&[q.x, q.y, q.z])
                .distance
                .sqrt()
        })
        .sum();
    sum / model.points.len() as f64
}

/// ADD-S for symmetric objects, ADD otherwise: the paper's ADD(-S).
pub fn add_or_add_s(model: &ModelPoints, est: &Pose, gt: &Pose, symmetric: bool) -> f64 {
    if symmetric {
        add_s(model, est, gt)
    } else {
        add(model, est, gt)
    }
}

/// The mean pixel distance between the model's points projected with the two poses.
/// Infinite when a point falls behind the camera under either pose.
pub fn projection_2d(model: &ModelPoints, est: &Pose, gt: &Pose, cam: &Camera) -> f64 {
    let mut sum = 0.0;
    for x in &model.points {
        match (
            cam.project(&est.transform(x)),
            cam.project(&gt.transform(x)),
        ) {
            (Some(a), Some(b)) => sum += (a - b).norm(),
            _ => return f64::INFINITY,
        }
    }
    sum / model.points.len() as f64
}

/// (translation error in mm, rotation error in degrees), for the 5 cm / 5 degree criterion.
pub fn cm_degree(est: &Pose, gt: &Pose) -> (f64, f64) {
    (est.translation_error(gt), est.rotation_error_deg(gt))
}

/// The thresholds of the paper's tables.
#[derive(Clone, Copy, Debug)]
pub struct Thresholds {
    /// ADD(-S) is correct below this fraction of the diameter.
    pub add_fraction: f64,
    /// 2D projection is correct below this many pixels.
    pub projection_px: f64,
    pub cm: f64,
    pub degrees: f64,
}

impl Default for Thresholds {
    fn default() -> Self {
        Thresholds {
            add_fraction: 0.1,
            projection_px: 5.0,
            cm: 5.0,
            degrees: 5.0,
        }
    }
}

/// All metrics of one estimate against its ground truth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseErrors {
    pub add_s: f64,
    pub projection_px: f64,
    pub translation_mm: f64,
    pub rotation_deg: f64,
}

impl PoseErrors {
    pub fn compute(
        model: &ModelPoints,
        est: &Pose,
        gt: &Pose,
        cam: &Camera,
        symmetric: bool,
    ) -> PoseErrors {
        let (t, r) = cm_degree(est, gt);
        PoseErrors {
            add_s: add_or_add_s(model, est, gt, symmetric),
            projection_px: projection_2d(model, est, gt, cam),
            translation_mm: t,
            rotation_deg: r,
        }
    }

    /// (ADD(-S) correct, 2D projection correct, 5 cm 5 degrees correct).
    pub fn correct(&self, diameter: f64, th: &Thresholds) -> (bool, bool, bool) {
        (
            self.add_s < th.add_fraction * diameter,
            self.projection_px < th.projection_px,
            self.translation_mm < th.cm * 10.0 && self.rotation_deg < th.degrees,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ring() -> ModelPoints {
        // A ring of points symmetric under rotation by 90 degrees about z.
        let pts = (0..40)
            .map(|i| {
                let a = i as f64 / 40.0 * std::f64::consts::TAU;
                Vector3::new(50.0 * a.cos(), 50.0 * a.sin(), 0.0)
            })
            .collect();
        ModelPoints::new(pts).unwrap()
    }

    fn gt() -> Pose {
        Pose::from_axis_angle(&Vector3::new(0.2, 0.1, 0.3), Vector3::new(5.0, -4.0, 700.0))
    }

    #[test]
    fn identical_poses_have_zero_error() {
        let m = ring();
        assert!(add(&m, &gt(), &gt()) < 1e-12);
        assert!(add_s(&m, &gt(), &gt()) < 1e-12);
        assert!(projection_2d(&m, &gt(), &gt(), &Camera::LINEMOD) < 1e-12);
    }

    #[test]
    fn add_of_a_translation_is_its_length() {
        let m = ring();
        let mut est = gt();
        est.t += Vector3::new(3.0, 4.0, 0.0);
        assert!((add(&m, &est, &gt()) - 5.0).abs() < 1e-9);
    }

    #[test]
    fn add_s_forgives_a_symmetry_that_add_does_not() {
        let m = ring();
        let turn = Pose::from_axis_angle(
            &Vector3::new(0.0, 0.0, std::f64::consts::FRAC_PI_2),
            Vector3::zeros(),
        );
        let est = gt().compose(&turn);
        assert!(add_s(&m, &est, &gt()) < 1e-9);
        assert!(add(&m, &est, &gt()) > 50.0);
    }

    #[test]
    fn cm_degree_separates_translation_and_rotation() {
        let mut est = gt();
        est.t.z += 40.0;
        let (t, r) = cm_degree(&est, &gt());
        assert!((t - 40.0).abs() < 1e-9 && r < 1e-6);
        let e = PoseErrors::compute(&ring(), &est, &gt(), &Camera::LINEMOD, false);
        assert!(e.correct(1000.0, &Thresholds::default()).2);
        est.t.z += 20.0;
        let e = PoseErrors::compute(&ring(), &est, &gt(), &Camera::LINEMOD, false);
        assert!(!e.correct(1000.0, &Thresholds::default()).2);
    }

    /// ADD-S by its definition: for each GT-posed point, the nearest estimated-pose point by
    /// a full scan.
    fn add_s_brute_force(model: &ModelPoints, est: &Pose, gt: &Pose) -> f64 {
        let posed: Vec<Vector3<f64>> = model.points.iter().map(|x| est.transform(x)).collect();
        let sum: f64 = model
            .points
            .iter()
            .map(|x| {
                let g = gt.transform(x);
                posed
                    .iter()
                    .map(|e| (e - g).norm())
                    .fold(f64::INFINITY, f64::min)
            })
            .sum();
        sum / model.points.len() as f64
    }

    #[test]
    fn add_s_through_the_kd_tree_equals_the_brute_force_definition() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        // An elongated, uneven cloud, so that the tree's splits matter.
        let pts: Vec<Vector3<f64>> = (0..3000)
            .map(|_| {
                Vector3::new(
                    rng.gen_range(-80.0..80.0),
                    rng.gen_range(-30.0..30.0),
                    rng.gen_range(-10.0f64..10.0).powi(3) / 20.0,
                )
            })
            .collect();
        let m = ModelPoints::new(pts).unwrap();
        for i in 0..6 {
            let s = i as f64 * 0.15;
            let est = Pose::from_axis_angle(
                &Vector3::new(0.3 * s, -0.5 * s, 0.2),
                Vector3::new(4.0 * s, -2.0, 9.0 * s),
            )
            .compose(&gt());
            let (tree, brute) = (add_s(&m, &est, &gt()), add_s_brute_force(&m, &est, &gt()));
            assert!(
                (tree - brute).abs() < 1e-9 * brute.max(1.0),
                "kd-tree {tree} against brute force {brute}"
            );
            assert!(tree > 0.0);
        }
    }

    #[test]
    fn projection_2d_of_a_sideways_shift_is_the_pixel_shift() {
        // A planar model facing the camera at depth Z: moving it by d along x moves every
        // projected point by fx * d / Z pixels.
        let plane = ModelPoints::new(
            (0..100)
                .map(|i| Vector3::new((i % 10) as f64 * 10.0 - 45.0, (i / 10) as f64 * 8.0, 0.0))
                .collect(),
        )
        .unwrap();
        let cam = Camera::LINEMOD;
        let gt = Pose::new(
            nalgebra::Matrix3::identity(),
            Vector3::new(20.0, -10.0, 800.0),
        );
        for d in [0.5, 3.0, 12.0] {
            let mut est = gt;
            est.t.x += d;
            let want = cam.fx * d / 800.0;
            let got = projection_2d(&plane, &est, &gt, &cam);
            assert!((got - want).abs() < 1e-9, "{got} px, want {want}");
        }
        // A shift in depth shrinks the projection towards the principal point instead: the
        // error is no longer uniform, and grows with the distance from it.
        let mut est = gt;
        est.t.z += 80.0;
        assert!(projection_2d(&plane, &est, &gt, &cam) > 1.0);
    }

    #[test]
    fn empty_or_nan_models_are_rejected() {
        assert!(ModelPoints::new(vec![]).is_err());
        assert!(ModelPoints::new(vec![Vector3::new(f64::NAN, 0.0, 0.0)]).is_err());
    }
}
