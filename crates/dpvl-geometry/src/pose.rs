//! Rigid 6DoF poses, model to camera (`cam_R_m2c`, `cam_t_m2c` in BOP), translations in mm.

use nalgebra::{Matrix3, Matrix4, Rotation3, UnitQuaternion, Vector3};

/// `x_cam = r * x_model + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub r: Matrix3<f64>,
    pub t: Vector3<f64>,
}

impl Pose {
    pub fn identity() -> Pose {
        Pose {
            r: Matrix3::identity(),
            t: Vector3::zeros(),
        }
    }

    pub fn new(r: Matrix3<f64>, t: Vector3<f64>) -> Pose {
        Pose { r, t }
    }

    /// From BOP's row-major `cam_R_m2c` and `cam_t_m2c`.
    pub fn from_bop(r: &[f64; 9], t: &[f64; 3]) -> Pose {
        Pose {
            r: Matrix3::from_row_slice(r),
            t: Vector3::new(t[0], t[1], t[2]),
        }
    }

    /// Whether BOP's row-major `r` is a rotation: orthonormal (every entry of R^T R - I within
    /// `tol`) with determinant +1 (within `tol`). BOP files round R to a few digits and LM-O's
    /// own ground truth is off by up to 0.002, so a `tol` of 1e-2 accepts them; a scaled or
    /// reflected matrix is not a pose, and scoring it as one would make up a number.
    pub fn is_rotation(r: &[f64; 9], tol: f64) -> bool {
        let m = Matrix3::from_row_slice(r);
        let off = (m.transpose() * m - Matrix3::identity()).abs().max();
        off <= tol && (m.determinant() - 1.0).abs() <= tol
    }

    /// BOP's row-major R and t.
    pub fn to_bop(&self) -> ([f64; 9], [f64; 3]) {
        let mut r = [0.0; 9];
        for i in 0..3 {
            for j in 0..3 {
                r[3 * i + j] = self.r[(i, j)];
            }
        }
        (r, [self.t.x, self.t.y, self.t.z])
    }

    /// From a 4x4 homogeneous matrix (BOP's `symmetries_discrete` are stored this way).
    pub fn from_matrix4(m: &Matrix4<f64>) -> Pose {
        Pose {
            r: m.fixed_view::<3, 3>(0, 0).into_owned(),
            t: m.fixed_view::<3, 1>(0, 3).into_owned(),
        }
    }

    pub fn from_axis_angle(axis_angle: &Vector3<f64>, t: Vector3<f64>) -> Pose {
        Pose {
            r: *Rotation3::new(*axis_angle).matrix(),
            t,
        }
    }

    pub fn transform(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.r * x + self.t
    }

    /// `self ∘ other`: apply `other` first. Composing a pose with a model symmetry `S` gives
    /// the pose that looks the same: `pose.compose(&S)`.
    pub fn compose(&self, other: &Pose) -> Pose {
        Pose {
            r: self.r * other.r,
            t: self.r * other.t + self.t,
        }
    }

    pub fn inverse(&self) -> Pose {
        let rt = self.r.transpose();
        Pose {
            r: rt,
            t: -(rt * self.t),
        }
    }

    /// The geodesic angle between the two rotations, in degrees.
    pub fn rotation_error_deg(&self, other: &Pose) -> f64 {
        // atan2 of sine and cosine keeps precision near 0, where acos loses it.
        let rel = self.r.transpose() * other.r;
        let cos = (rel.trace() - 1.0) / 2.0;
        let sin = 0.5
            * Vector3::new(
                rel[(2, 1)] - rel[(1, 2)],
                rel[(0, 2)] - rel[(2, 0)],
                rel[(1, 0)] - rel[(0, 1)],
            )
            .norm();
        sin.atan2(cos).to_degrees()
    }

    /// The distance between the two translations, in the pose's units (mm).
    pub fn translation_error(&self, other: &Pose) -> f64 {
        (self.t - other.t).norm()
    }

    pub fn is_finite(&self) -> bool {
        self.r.iter().all(|v| v.is_finite()) && self.t.iter().all(|v| v.is_finite())
    }

    /// Projects `r` onto SO(3) (nearest rotation in Frobenius norm), for matrices read from
    /// text files with few digits.
    pub fn orthonormalised(&self) -> Pose {
        // nalgebra's default iterates until convergence, which a far-from-rotation matrix
        // never reaches (the fuzz suite hung on one): cap it.
        let q = UnitQuaternion::from_matrix_eps(
            &self.r,
            f64::EPSILON,
            1000,
            UnitQuaternion::identity(),
        );
        Pose {
            r: *q.to_rotation_matrix().matrix(),
            t: self.t,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Pose {
        Pose::from_axis_angle(
            &Vector3::new(0.3, -1.1, 0.4),
            Vector3::new(10.0, -20.0, 900.0),
        )
    }

    #[test]
    fn inverse_composes_to_identity() {
        let p = sample();
        let id = p.compose(&p.inverse());
        assert!((id.r - Matrix3::identity()).norm() < 1e-12);
        assert!(id.t.norm() < 1e-9);
    }

    #[test]
    fn compose_applies_the_right_pose_first() {
        let a = sample();
        let b = Pose::from_axis_angle(&Vector3::new(0.0, 0.0, 0.5), Vector3::new(1.0, 2.0, 3.0));
        let x = Vector3::new(5.0, 6.0, 7.0);
        let lhs = a.compose(&b).transform(&x);
        let rhs = a.transform(&b.transform(&x));
        assert!((lhs - rhs).norm() < 1e-9);
    }

    #[test]
    fn bop_round_trip() {
        let p = sample();
        let (r, t) = p.to_bop();
        let q = Pose::from_bop(&r, &t);
        assert!((p.r - q.r).norm() < 1e-15 && (p.t - q.t).norm() < 1e-12);
    }

    #[test]
    fn rotation_error_measures_the_angle() {
        let p = sample();
        let turned = p.compose(&Pose::from_axis_angle(
            &Vector3::new(0.0, 0.1_f64.to_radians() * 50.0, 0.0),
            Vector3::zeros(),
        ));
        assert!((p.rotation_error_deg(&turned) - 5.0).abs() < 1e-9);
        assert!(p.rotation_error_deg(&p) < 1e-6);
    }

    #[test]
    fn orthonormalised_fixes_rounding() {
        let mut p = sample();
        p.r[(0, 0)] += 1e-4;
        let q = p.orthonormalised();
        assert!((q.r * q.r.transpose() - Matrix3::identity()).norm() < 1e-12);
        assert!(q.rotation_error_deg(&sample()) < 0.01);
    }
}
