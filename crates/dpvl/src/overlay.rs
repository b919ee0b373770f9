//! The paper's figures: the predicted 3D box in blue and the ground-truth one in green over
//! the image, with the predicted mask tinted and the voted keypoints marked.

use crate::predict::{Prediction, Predictor};
use anyhow::{Context, Result};
use dpvl_geometry::{Camera, Pose};
use image::{Rgb, RgbImage};
use nalgebra::{Point2, Vector3};
use std::path::Path;

pub const PREDICTED: [u8; 3] = [40, 90, 255];
pub const GROUND_TRUTH: [u8; 3] = [40, 220, 60];
const MASK_TINT: [u8; 3] = [255, 60, 200];
const KEYPOINT: [u8; 3] = [255, 230, 0];

/// The 12 edges of a box whose corner `i` has bit 0, 1, 2 set for the max x, y, z.
const EDGES: [(usize, usize); 12] = [
    (0, 1),
    (2, 3),
    (4, 5),
    (6, 7),
    (0, 2),
    (1, 3),
    (4, 6),
    (5, 7),
    (0, 4),
    (1, 5),
    (2, 6),
    (3, 7),
];

/// What to draw on one image.
pub struct Overlay<'a> {
    pub mask: Option<&'a [bool]>,
    pub predicted: Option<&'a Pose>,
    pub ground_truth: Option<&'a Pose>,
    pub keypoints: &'a [Point2<f64>],
    pub corners: &'a [Vector3<f64>; 8],
}

pub fn draw(image: &RgbImage, camera: &Camera, o: &Overlay) -> RgbImage {
    let mut out = image.clone();
    if let Some(mask) = o.mask {
        for (p, &m) in out.pixels_mut().zip(mask) {
            if m {
                *p = Rgb(std::array::from_fn(|c| {
                    ((p.0[c] as u16 + MASK_TINT[c] as u16) / 2) as u8
                }));
            }
        }
    }
    for (pose, color) in [(o.ground_truth, GROUND_TRUTH), (o.predicted, PREDICTED)] {
        if let Some(pose) = pose {
            draw_box(&mut out, camera, pose, o.corners, color);
        }
    }
    for k in o.keypoints {
        disc(&mut out, k.x, k.y, 2.5, KEYPOINT);
    }
    out
}

fn draw_box(
    img: &mut RgbImage,
    camera: &Camera,
    pose: &Pose,
    corners: &[Vector3<f64>; 8],
    c: [u8; 3],
) {
    let uv: Vec<Option<Point2<f64>>> = corners
        .iter()
        .map(|p| camera.project(&pose.transform(p)))
        .collect();
    for (a, b) in EDGES {
        if let (Some(a), Some(b)) = (uv[a], uv[b]) {
            line(img, a, b, c);
        }
    }
}

/// A 2-pixel-wide segment; points off the image are skipped, so far-away corners are safe.
fn line(img: &mut RgbImage, a: Point2<f64>, b: Point2<f64>, c: [u8; 3]) {
    let len = (b - a).norm();
    if !len.is_finite() || len > 1e5 {
        return;
    }
    let steps = (len * 2.0).ceil().max(1.0) as usize;
    for s in 0..=steps {
        let p = a + (b - a) * (s as f64 / steps as f64);
        disc(img, p.x, p.y, 1.0, c);
    }
}

fn disc(img: &mut RgbImage, x: f64, y: f64, r: f64, c: [u8; 3]) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let (x0, x1) = ((x - r).floor() as i64, (x + r).ceil() as i64);
    let (y0, y1) = ((y - r).floor() as i64, (y + r).ceil() as i64);
    for j in y0.max(0)..y1.min(h) {
        for i in x0.max(0)..x1.min(w) {
            let (dx, dy) = (i as f64 + 0.5 - x, j as f64 + 0.5 - y);
            if dx * dx + dy * dy <= r * r {
                img.put_pixel(i as u32, j as u32, Rgb(c));
            }
        }
    }
}

/// Writes the paper-style overlay of one prediction.
pub fn write_overlay(
    predictor: &Predictor,
    image: &image::RgbImage,
    camera: &Camera,
    p: &Prediction,
    gt: Option<&Pose>,
    path: &Path,
) -> Result<()> {
    let est = p.estimate.as_ref().ok();
    let kps: Vec<Point2<f64>> = est
        .map(|e| e.keypoints.iter().map(|k| k.location).collect())
        .unwrap_or_default();
    let corners = predictor.box_corners();
    let out = draw(
        image,
        camera,
        &Overlay {
            mask: Some(&p.mask),
            predicted: est.map(|e| &e.pose),
            ground_truth: gt,
            keypoints: &kps,
            corners: &corners,
        },
    );
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    out.save(path)
        .with_context(|| format!("cannot write {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::predict::box_corners;

    #[test]
    fn boxes_are_drawn_in_their_colours_where_they_project() {
        let cam = Camera::LINEMOD;
        let img = RgbImage::new(640, 480);
        let corners = box_corners([-40.0; 3], [40.0; 3]);
        let gt = Pose::from_axis_angle(&Vector3::new(0.3, 0.2, 0.1), Vector3::new(0.0, 0.0, 800.0));
        let est =
            Pose::from_axis_angle(&Vector3::new(0.3, 0.2, 0.1), Vector3::new(60.0, 0.0, 800.0));
        let out = draw(
            &img,
            &cam,
            &Overlay {
                mask: None,
                predicted: Some(&est),
                ground_truth: Some(&gt),
                keypoints: &[],
                corners: &corners,
            },
        );
        let count = |c: [u8; 3]| out.pixels().filter(|p| p.0 == c).count();
        assert!(count(PREDICTED) > 300 && count(GROUND_TRUTH) > 300);
        // Every corner of the GT box is drawn in green (or blue where the boxes cross).
        for p in &corners {
            let uv = cam.project(&gt.transform(p)).unwrap();
            let px = out.get_pixel(uv.x as u32, uv.y as u32).0;
            assert!(px == GROUND_TRUTH || px == PREDICTED, "{uv:?}: {px:?}");
        }
        // A pose behind the camera draws nothing and does not panic.
        let behind = Pose::from_axis_angle(&Vector3::zeros(), Vector3::new(0.0, 0.0, -800.0));
        let out = draw(
            &img,
            &cam,
            &Overlay {
                mask: None,
                predicted: Some(&behind),
                ground_truth: None,
                keypoints: &[Point2::new(-5.0, 1e9)],
                corners: &corners,
            },
        );
        assert!(out.pixels().all(|p| p.0 == [0, 0, 0]));
    }
}
