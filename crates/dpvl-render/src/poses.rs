//! Random object poses for training images: a viewpoint on the view sphere (full, or the
//! upper hemisphere of the model's z axis), a distance (LM-O's 400 to 1,500 mm by default), an
//! in-plane rotation, and a position in the image that keeps the object fully or partly in view.
//! An upright prior restricts both to what a camera above a table sees, as in LM-O's test
//! images (every view from above, the model's +z within 45 degrees of image up).

use dpvl_geometry::{Camera, Pose};
use nalgebra::{Matrix3, Vector3};
use rand::Rng;

#[derive(Clone, Debug)]
pub struct PoseSampling {
    pub distance_mm: (f64, f64),
    /// Only viewpoints with non-negative model z (objects standing on a table).
    pub upper_hemisphere: bool,
    /// In-plane rotation about the optical axis, uniform in +/- this many degrees.
    pub in_plane_deg: f64,
    /// Objects standing upright before the camera: views from the upper hemisphere, and the
    /// model's +z within this many degrees of image up (in place of `in_plane_deg`). Seen from
    /// nearly straight above, where +z points at the camera and "up" in the image means
    /// nothing, the in-plane rotation stays free.
    pub upright_deg: Option<f64>,
    /// How far the object's bounding sphere may leave the image, as a fraction of its radius:
    /// 0 keeps it fully in view, 1 allows half of it out.
    pub truncation: f64,
}

impl Default for PoseSampling {
    fn default() -> Self {
        PoseSampling {
            distance_mm: (400.0, 1500.0),
            upper_hemisphere: false,
            in_plane_deg: 180.0,
            upright_deg: None,
            truncation: 0.0,
        }
    }
}

impl PoseSampling {
    /// Why these settings cannot be sampled, if they cannot. [`sample_pose`] draws from the
    /// ranges they give, and a random draw panics on an empty or NaN range, so a library
    /// caller is told here instead (the dataset writer checks before it draws).
    pub fn check(&self) -> Result<(), String> {
        let (lo, hi) = self.distance_mm;
        if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && hi >= lo) {
            return Err(format!(
                "distances {lo} to {hi} mm: expected 0 < near <= far, both finite"
            ));
        }
        if !(self.in_plane_deg.is_finite() && self.in_plane_deg >= 0.0) {
            return Err(format!(
                "in-plane rotation {} degrees: expected a finite angle of at least 0",
                self.in_plane_deg
            ));
        }
        if let Some(d) = self.upright_deg {
            if !(d.is_finite() && (0.0..=180.0).contains(&d)) {
                return Err(format!(
                    "upright within {d} degrees: expected degrees between 0 and 180"
                ));
            }
        }
        if !(0.0..=1.0).contains(&self.truncation) {
            return Err(format!(
                "truncation {}: expected a share between 0 and 1",
                self.truncation
            ));
        }
        Ok(())
    }
}

fn unit_vector<R: Rng>(rng: &mut R) -> Vector3<f64> {
    loop {
        let v = Vector3::new(
            rng.gen_range(-1.0..1.0),
            rng.gen_range(-1.0..1.0),
            rng.gen_range(-1.0..1.0),
        );
        let n = v.norm();
        if n > 1e-3 && n <= 1.0 {
            return v / n;
        }
    }
}

/// Samples a pose for an object whose bounding sphere has `centre` and `radius` (model
/// frame, mm). Settings that fail [`PoseSampling::check`] panic in the random draw.
pub fn sample_pose<R: Rng>(
    rng: &mut R,
    cfg: &PoseSampling,
    cam: &Camera,
    centre: &Vector3<f64>,
    radius: f64,
) -> Pose {
    // Viewpoint: the direction from the object to the camera, in model coordinates.
    let mut view = unit_vector(rng);
    if (cfg.upper_hemisphere || cfg.upright_deg.is_some()) && view.z < 0.0 {
        view.z = -view.z;
    }
    // The camera looks along -view; pick any up vector not parallel to it, then roll.
    let z_c = -view;
    let helper = if z_c.z.abs() < 0.9 {
        Vector3::z()
    } else {
        Vector3::x()
    };
    let x_c = helper.cross(&z_c).normalize();
    let y_c = z_c.cross(&x_c);
    let look = Matrix3::from_rows(&[x_c.transpose(), y_c.transpose(), z_c.transpose()]);
    // With the model's z as the helper, `look` turns model +z to image down (camera +y), so
    // upright is half a turn of roll away.
    let roll = match cfg.upright_deg {
        Some(d) if z_c.z.abs() < 0.9 => 180.0 + rng.gen_range(-d..=d),
        Some(_) => rng.gen_range(-180.0..=180.0),
        None => rng.gen_range(-cfg.in_plane_deg..=cfg.in_plane_deg),
    }
    .to_radians();
    let r = *nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), roll).matrix() * look;

    let (lo, hi) = cfg.distance_mm;
    let dist = if hi > lo { rng.gen_range(lo..hi) } else { lo };
    // Where the centre projects: inside the image by the projected radius, less the allowed
    // truncation.
    let r_px = cam.fx.max(cam.fy) * radius / dist;
    let margin = r_px * (1.0 - cfg.truncation.clamp(0.0, 1.0));
    let pick = |rng: &mut R, size: f64| {
        if size - 2.0 * margin > 1.0 {
            rng.gen_range(margin..size - margin)
        } else {
            size / 2.0
        }
    };
    let u = pick(rng, cam.width as f64);
    let v = pick(rng, cam.height as f64);
    // Turn the optical axis onto the ray through (u, v), so that the object is still seen
    // from the sampled viewpoint once it is off the image centre.
    let ray = cam.unproject(&nalgebra::Point2::new(u, v)).normalize();
    let align = nalgebra::Rotation3::rotation_between(&Vector3::z(), &ray)
        .unwrap_or_else(nalgebra::Rotation3::identity);
    pose_at(cam, *align.matrix() * r, centre, u, v, dist)
}

/// The pose with rotation `r` that puts the model point `centre` at distance `dist` (mm) on
/// the ray through pixel coordinates (`u`, `v`).
pub fn pose_at(
    cam: &Camera,
    r: Matrix3<f64>,
    centre: &Vector3<f64>,
    u: f64,
    v: f64,
    dist: f64,
) -> Pose {
    let ray = cam.unproject(&nalgebra::Point2::new(u, v)).normalize();
    Pose::new(r, ray * dist - r * centre)
}

/// A uniformly random rotation.
pub fn random_rotation<R: Rng>(rng: &mut R) -> Matrix3<f64> {
    let q = nalgebra::Quaternion::new(gaussian(rng), gaussian(rng), gaussian(rng), gaussian(rng));
    *nalgebra::UnitQuaternion::from_quaternion(q)
        .to_rotation_matrix()
        .matrix()
}

fn gaussian<R: Rng>(rng: &mut R) -> f64 {
    let u1: f64 = rng.gen_range(f64::EPSILON..1.0);
    let u2: f64 = rng.gen_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn sampled_poses_respect_distance_hemisphere_and_view() {
        let cam = Camera::LINEMOD;
        let cfg = PoseSampling {
            upper_hemisphere: true,
            ..Default::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let centre = Vector3::new(1.0, 2.0, 3.0);
        for _ in 0..500 {
            let p = sample_pose(&mut rng, &cfg, &cam, &centre, 50.0);
            assert!((p.r.determinant() - 1.0).abs() < 1e-9);
            let c = p.transform(&centre);
            assert!((400.0..1500.0).contains(&c.norm()), "{}", c.norm());
            // The camera sits on the model's upper side: its centre, in model coordinates.
            let cam_in_model = p.inverse().t - centre;
            assert!(cam_in_model.z >= -1e-9);
            // Fully in view: the bounding circle of the projection stays inside the image.
            let uv = cam.project(&c).unwrap();
            let r_px = cam.fx * 50.0 / c.norm();
            assert!(uv.x >= r_px * 0.99 - 1.0 && uv.x <= 640.0 - r_px * 0.99 + 1.0);
        }
    }

    /// The upright prior: every view from above, and the model's +z drawn within the bound of
    /// image up wherever the view is not nearly straight down; without it, the +z axis points
    /// every way.
    #[test]
    fn upright_poses_stand_up_in_the_image() {
        let cam = Camera::LINEMOD;
        let centre = Vector3::new(0.0, 0.0, 30.0);
        let tilt = |cfg: &PoseSampling, seed: u64| -> Vec<(f64, f64)> {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            (0..500)
                .map(|_| {
                    let p = sample_pose(&mut rng, cfg, &cam, &centre, 50.0);
                    // The angle from image up (-v) of +z as drawn: the image of a short
                    // stick along it, and the view's height.
                    let a = cam.project(&p.transform(&centre)).unwrap();
                    let b = cam
                        .project(&p.transform(&(centre + Vector3::new(0.0, 0.0, 10.0))))
                        .unwrap();
                    let view_z = (p.inverse().t - centre).normalize().z;
                    ((b.x - a.x).atan2(a.y - b.y).to_degrees(), view_z)
                })
                .collect()
        };
        let upright = PoseSampling {
            upright_deg: Some(45.0),
            ..Default::default()
        };
        let got = tilt(&upright, 3);
        assert!(got.iter().all(|&(_, z)| z >= -1e-9), "a view from below");
        let side: Vec<f64> = got.iter().filter(|g| g.1 < 0.85).map(|g| g.0).collect();
        assert!(side.len() > 300, "{}", side.len());
        // 45 degrees, and a little more from the turn that puts the object off the image
        // centre (47 degrees at worst in these 500).
        let worst = side.iter().fold(0f64, |m, a| m.max(a.abs()));
        assert!(worst < 50.0, "{worst}");
        assert!(
            side.iter().any(|a| a.abs() > 35.0),
            "the whole range is used"
        );
        let free = tilt(&PoseSampling::default(), 3);
        assert!(
            free.iter()
                .filter(|g| g.1.abs() < 0.85 && g.0.abs() > 90.0)
                .count()
                > 100,
            "without the prior, +z points down in the image as often as up"
        );
    }

    #[test]
    fn the_seed_fixes_the_pose() {
        let cam = Camera::LINEMOD;
        let a = sample_pose(
            &mut ChaCha8Rng::seed_from_u64(9),
            &PoseSampling::default(),
            &cam,
            &Vector3::zeros(),
            40.0,
        );
        let b = sample_pose(
            &mut ChaCha8Rng::seed_from_u64(9),
            &PoseSampling::default(),
            &cam,
            &Vector3::zeros(),
            40.0,
        );
        assert_eq!(a, b);
    }
}
