//! The pinhole camera of the BOP convention (x right, y down, z forward).
//!
//! Pixel (i, j) covers [i, i+1) x [j, j+1) in the image plane of K, so its centre is
//! (i + 0.5, j + 0.5) (DESIGN.md). Projection itself is the plain `K [x/z, y/z, 1]`; the half
//! pixel only appears where pixel indices turn into coordinates, see [`Camera::pixel_centre`].

use nalgebra::{Matrix3, Point2, Vector3};

/// Intrinsics and image size. Skew is not supported (BOP and LINEMOD have none).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
}

impl Camera {
    /// The LINEMOD Kinect camera (REFERENCE.md), 640x480.
    pub const LINEMOD: Camera = Camera {
        fx: 572.4114,
        fy: 573.57043,
        cx: 325.2611,
        cy: 242.04899,
        width: 640,
        height: 480,
    };

    /// Builds a camera from a row-major 3x3 K. Errors on skew, a non-unit last row, or
    /// non-finite or non-positive focal lengths.
    pub fn from_k(k: &[f64; 9], width: u32, height: u32) -> Result<Camera, String> {
        if k.iter().any(|v| !v.is_finite()) {
            return Err("K has a non-finite entry".into());
        }
        if k[1].abs() > 1e-9 || k[3].abs() > 1e-9 {
            return Err(format!(
                "K has skew ({}, {}), which is not supported",
                k[1], k[3]
            ));
        }
        if k[6].abs() > 1e-9 || k[7].abs() > 1e-9 || (k[8] - 1.0).abs() > 1e-9 {
            return Err("K's last row is not [0, 0, 1]".into());
        }
        if k[0] <= 0.0 || k[4] <= 0.0 {
            return Err(format!(
                "K has non-positive focal lengths ({}, {})",
                k[0], k[4]
            ));
        }
        Ok(Camera {
            fx: k[0],
            fy: k[4],
            cx: k[2],
            cy: k[5],
            width,
            height,
        })
    }

    /// Row-major K.
    pub fn k_row_major(&self) -> [f64; 9] {
        [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0]
    }

    pub fn k_matrix(&self) -> Matrix3<f64> {
        Matrix3::from_row_slice(&self.k_row_major())
    }

    /// Projects a point in camera coordinates. Returns `None` for points on or behind the
    /// camera plane, where the projection is meaningless.
    pub fn project(&self, p: &Vector3<f64>) -> Option<Point2<f64>> {
        if p.z <= 1e-12 || !p.z.is_finite() {
            return None;
        }
        Some(Point2::new(
            self.fx * p.x / p.z + self.cx,
            self.fy * p.y / p.z + self.cy,
        ))
    }

    /// The image-plane coordinates of the centre of pixel (column `i`, row `j`).
    pub fn pixel_centre(i: u32, j: u32) -> Point2<f64> {
        Point2::new(i as f64 + 0.5, j as f64 + 0.5)
    }

    /// The normalised ray direction (z = 1) through an image-plane point.
    pub fn unproject(&self, p: &Point2<f64>) -> Vector3<f64> {
        Vector3::new((p.x - self.cx) / self.fx, (p.y - self.cy) / self.fy, 1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn project_then_unproject_is_the_same_ray() {
        let cam = Camera::LINEMOD;
        let p = Vector3::new(12.0, -30.0, 800.0);
        let uv = cam.project(&p).unwrap();
        let ray = cam.unproject(&uv);
        assert!((ray * p.z - p).norm() < 1e-9);
    }

    #[test]
    fn principal_point_projects_the_optical_axis() {
        let cam = Camera::LINEMOD;
        let uv = cam.project(&Vector3::new(0.0, 0.0, 1000.0)).unwrap();
        assert_eq!((uv.x, uv.y), (cam.cx, cam.cy));
    }

    #[test]
    fn points_behind_the_camera_do_not_project() {
        let cam = Camera::LINEMOD;
        assert!(cam.project(&Vector3::new(0.0, 0.0, -5.0)).is_none());
        assert!(cam.project(&Vector3::new(0.0, 0.0, 0.0)).is_none());
        assert!(cam.project(&Vector3::new(0.0, 0.0, f64::NAN)).is_none());
    }

    #[test]
    fn from_k_round_trips_and_rejects_bad_matrices() {
        let cam = Camera::LINEMOD;
        assert_eq!(Camera::from_k(&cam.k_row_major(), 640, 480).unwrap(), cam);
        let mut skew = cam.k_row_major();
        skew[1] = 1.0;
        assert!(Camera::from_k(&skew, 640, 480).is_err());
        let mut nan = cam.k_row_major();
        nan[0] = f64::NAN;
        assert!(Camera::from_k(&nan, 640, 480).is_err());
        let mut neg = cam.k_row_major();
        neg[4] = -1.0;
        assert!(Camera::from_k(&neg, 640, 480).is_err());
    }
}
