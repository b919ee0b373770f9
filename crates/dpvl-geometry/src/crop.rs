//! Zoom-in crops (CDPN's "dynamic zoom-in", GDR-Net): a square window on the object's visible
//! box, resized to the network's input, so that every object is seen at one scale and a small
//! input suffices. A crop is a similarity map between image-plane and crop-plane coordinates
//! (pixel centres at +0.5 in both); keypoints voted in the crop go back through its inverse
//! and their covariances through its linear part, before PnP with the original camera.

use nalgebra::{Matrix2, Matrix3, Point2, Vector3};
use serde::{Deserialize, Serialize};

/// How a window is drawn around a visible box: its side is `max(w, h) * scale` (a scale drawn
/// from `scale` in training, their mean at inference), its centre shifted by up to
/// `max_shift` of the side, rotated by up to `rotation_deg`, and resized to `input` pixels.
///
/// The object is first located by the same network on the whole image scaled by
/// `locator_scale`; `locator_views` of the training windows are views at that scale, so that
/// the network learns to segment the object there too.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CropRule {
    pub scale: (f64, f64),
    pub max_shift: f64,
    pub rotation_deg: f64,
    /// The crop's side in pixels: the network's input, a multiple of 8.
    pub input: u32,
    #[serde(default = "default_locator_views")]
    pub locator_views: f64,
    #[serde(default = "default_locator_scale")]
    pub locator_scale: f64,
}

fn default_locator_views() -> f64 {
    0.25
}

fn default_locator_scale() -> f64 {
    0.5
}

impl Default for CropRule {
    fn default() -> Self {
        CropRule {
            scale: (1.2, 1.6),
            max_shift: 0.1,
            rotation_deg: 30.0,
            input: 96,
            locator_views: default_locator_views(),
            locator_scale: default_locator_scale(),
        }
    }
}

impl CropRule {
    /// The rule's window without jitter, as inference draws it.
    pub fn at_inference(&self, visible_box: &BoxPx) -> Option<Crop> {
        let scale = 0.5 * (self.scale.0 + self.scale.1);
        Crop::around(visible_box, scale, (0.0, 0.0), 0.0, self.input)
    }

    /// Checks that the numbers make a window.
    pub fn validate(&self) -> Result<(), String> {
        let (lo, hi) = self.scale;
        if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && lo <= hi && hi <= 100.0) {
            return Err(format!(
                "crop scale {lo}-{hi}: expected 0 < lo <= hi <= 100"
            ));
        }
        if !(self.max_shift.is_finite() && (0.0..=1.0).contains(&self.max_shift)) {
            return Err(format!("crop shift {}: expected 0 to 1", self.max_shift));
        }
        if !(self.rotation_deg.is_finite() && (0.0..=180.0).contains(&self.rotation_deg)) {
            return Err(format!(
                "crop rotation {}: expected 0 to 180 degrees",
                self.rotation_deg
            ));
        }
        if !(self.locator_views.is_finite() && (0.0..=1.0).contains(&self.locator_views)) {
            return Err(format!(
                "locator views {}: expected a share, 0 to 1",
                self.locator_views
            ));
        }
        if !(self.locator_scale.is_finite()
            && self.locator_scale > 0.05
            && self.locator_scale <= 1.0)
        {
            return Err(format!(
                "locator scale {}: expected more than 0.05, at most 1",
                self.locator_scale
            ));
        }
        check_input(self.input).map_err(|e| format!("crop input {e}"))
    }
}

/// Whether `n` can be a window's side in pixels: a multiple of the network's stride, 8, from 8
/// to 1024. The error begins with the number, for the caller to name what it is.
pub fn check_input(n: u32) -> Result<(), String> {
    if n == 0 || !n.is_multiple_of(8) || n > 1024 {
        return Err(format!(
            "{n}: expected a positive multiple of 8, at most 1024"
        ));
    }
    Ok(())
}

/// An axis-aligned box in image-plane pixels: `[x0, y0, x1, y1]`, x0 < x1 and y0 < y1.
pub type BoxPx = [f64; 4];

/// The tight box of the `true` pixels of a row-major `width`-wide mask (pixel cells, so one
/// pixel at (i, j) gives `[i, j, i + 1, j + 1]`), or `None` when the mask is empty.
pub fn mask_box(mask: &[bool], width: usize) -> Option<BoxPx> {
    let mut b = [f64::MAX, f64::MAX, f64::MIN, f64::MIN];
    let mut any = false;
    for (k, _) in mask.iter().enumerate().filter(|(_, &m)| m) {
        let (i, j) = ((k % width) as f64, (k / width) as f64);
        b = [
            b[0].min(i),
            b[1].min(j),
            b[2].max(i + 1.0),
            b[3].max(j + 1.0),
        ];
        any = true;
    }
    any.then_some(b)
}

/// Intersection over union of two boxes (0 when either is empty).
pub fn box_iou(a: &BoxPx, b: &BoxPx) -> f64 {
    let iw = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let ih = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = iw * ih;
    let area = |r: &BoxPx| (r[2] - r[0]).max(0.0) * (r[3] - r[1]).max(0.0);
    let union = area(a) + area(b) - inter;
    if union > 0.0 {
        inter / union
    } else {
        0.0
    }
}

/// A square window: `forward` maps image-plane points to crop-plane points of a
/// `size x size` crop.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Crop {
    pub forward: Matrix3<f64>,
    pub size: u32,
}

impl Crop {
    /// The window on `visible_box` with side `max(w, h) * scale`, its centre moved by `shift`
    /// (fractions of the side, x and y), rotated by `angle` (radians, about its centre), as a
    /// `size`-pixel crop. `None` for an empty or non-finite box.
    pub fn around(
        visible_box: &BoxPx,
        scale: f64,
        shift: (f64, f64),
        angle: f64,
        size: u32,
    ) -> Option<Crop> {
        let [x0, y0, x1, y1] = *visible_box;
        let side = (x1 - x0).max(y1 - y0) * scale;
        if !(side.is_finite() && side > 0.0 && size > 0 && angle.is_finite()) {
            return None;
        }
        let centre = (
            0.5 * (x0 + x1) + shift.0 * side,
            0.5 * (y0 + y1) + shift.1 * side,
        );
        Crop::centred(centre, side, angle, size)
    }

    /// The window of side `side` (image pixels) centred on `centre`, rotated by `angle`.
    pub fn centred(centre: (f64, f64), side: f64, angle: f64, size: u32) -> Option<Crop> {
        if !(side.is_finite() && side > 0.0 && centre.0.is_finite() && centre.1.is_finite()) {
            return None;
        }
        let k = size as f64 / side;
        let (c, s) = (angle.cos() * k, angle.sin() * k);
        let half = size as f64 / 2.0;
        // p_crop = k R (p - centre) + half.
        let forward = Matrix3::new(
            c,
            -s,
            half - (c * centre.0 - s * centre.1),
            s,
            c,
            half - (s * centre.0 + c * centre.1),
            0.0,
            0.0,
            1.0,
        );
        Some(Crop { forward, size })
    }

    /// The crop's map from crop-plane to image-plane points.
    pub fn inverse(&self) -> Matrix3<f64> {
        // A similarity: invert the 2x2 block and the translation in closed form.
        let a = self.linear();
        let inv = a.try_inverse().unwrap_or_else(Matrix2::identity);
        let t = nalgebra::Vector2::new(self.forward[(0, 2)], self.forward[(1, 2)]);
        let ti = -(inv * t);
        Matrix3::new(
            inv[(0, 0)],
            inv[(0, 1)],
            ti.x,
            inv[(1, 0)],
            inv[(1, 1)],
            ti.y,
            0.0,
            0.0,
            1.0,
        )
    }

    /// The linear part of `forward` (scale times rotation).
    pub fn linear(&self) -> Matrix2<f64> {
        self.forward.fixed_view::<2, 2>(0, 0).into_owned()
    }

    /// Image-plane point to crop-plane point.
    pub fn to_crop(&self, p: &Point2<f64>) -> Point2<f64> {
        apply(&self.forward, p)
    }

    /// Crop-plane point to image-plane point.
    pub fn to_image(&self, p: &Point2<f64>) -> Point2<f64> {
        apply(&self.inverse(), p)
    }

    /// A covariance of a crop-plane point as one of the image-plane point: `A^-1 C A^-T`.
    pub fn covariance_to_image(&self, c: &Matrix2<f64>) -> Matrix2<f64> {
        let inv = self
            .linear()
            .try_inverse()
            .unwrap_or_else(Matrix2::identity);
        inv * c * inv.transpose()
    }

    /// How many image pixels one crop pixel spans.
    pub fn image_pixels_per_crop_pixel(&self) -> f64 {
        1.0 / self.linear().determinant().abs().sqrt()
    }
}

fn apply(m: &Matrix3<f64>, p: &Point2<f64>) -> Point2<f64> {
    let v = m * Vector3::new(p.x, p.y, 1.0);
    Point2::new(v.x, v.y)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_window_is_where_the_rule_says() {
        // A 40 x 20 box at (100, 200): side 40 * 1.5 = 60, centre (120, 210).
        let c = Crop::around(&[100.0, 200.0, 140.0, 220.0], 1.5, (0.0, 0.0), 0.0, 96).unwrap();
        let corner = c.to_crop(&Point2::new(90.0, 180.0));
        assert!((corner - Point2::new(0.0, 0.0)).norm() < 1e-12, "{corner}");
        let far = c.to_crop(&Point2::new(150.0, 240.0));
        assert!((far - Point2::new(96.0, 96.0)).norm() < 1e-12, "{far}");
        assert!((c.image_pixels_per_crop_pixel() - 60.0 / 96.0).abs() < 1e-12);
        // A shift of 10% of the side moves the centre by 6 px.
        let s = Crop::around(&[100.0, 200.0, 140.0, 220.0], 1.5, (0.1, -0.1), 0.0, 96).unwrap();
        let centre = s.to_crop(&Point2::new(126.0, 204.0));
        assert!(
            (centre - Point2::new(48.0, 48.0)).norm() < 1e-12,
            "{centre}"
        );
        // Rotation keeps the centre and turns about it.
        let r = Crop::around(&[100.0, 200.0, 140.0, 220.0], 1.5, (0.0, 0.0), 0.3, 96).unwrap();
        let rc = r.to_crop(&Point2::new(120.0, 210.0));
        assert!((rc - Point2::new(48.0, 48.0)).norm() < 1e-12);
        assert!(Crop::around(&[1.0, 1.0, 1.0, 1.0], 1.5, (0.0, 0.0), 0.0, 96).is_none());
        assert!(Crop::around(&[0.0, 0.0, f64::NAN, 1.0], 1.5, (0.0, 0.0), 0.0, 96).is_none());
    }

    /// Keypoints through a crop and back are where they were, to 1e-9 px; covariances too.
    #[test]
    fn points_and_covariances_round_trip() {
        let c = Crop::around(&[311.2, 87.9, 402.5, 251.0], 1.37, (0.07, -0.04), -0.41, 64).unwrap();
        for p in [
            Point2::new(0.0, 0.0),
            Point2::new(355.5, 170.25),
            Point2::new(639.9, 479.1),
            Point2::new(-1e4, 3e4),
        ] {
            let back = c.to_image(&c.to_crop(&p));
            assert!((back - p).norm() < 1e-9, "{p} -> {back}");
        }
        let cov = Matrix2::new(4.0, 1.0, 1.0, 2.0);
        // Forward then back: A (A^-1 C A^-T) A^T = C.
        let a = c.linear();
        let there = c.covariance_to_image(&cov);
        let back = a * there * a.transpose();
        assert!((back - cov).norm() < 1e-9);
        // The crop zooms in (64 px over a 223-px window): image covariances are larger.
        assert!(there.trace() > cov.trace());
    }

    #[test]
    fn mask_boxes_and_ious() {
        let mut m = vec![false; 10 * 8];
        assert_eq!(mask_box(&m, 10), None);
        m[3 * 10 + 2] = true;
        m[5 * 10 + 6] = true;
        assert_eq!(mask_box(&m, 10), Some([2.0, 3.0, 7.0, 6.0]));
        let a = [0.0, 0.0, 10.0, 10.0];
        assert_eq!(box_iou(&a, &a), 1.0);
        assert!((box_iou(&a, &[5.0, 0.0, 15.0, 10.0]) - 50.0 / 150.0).abs() < 1e-12);
        assert_eq!(box_iou(&a, &[20.0, 20.0, 30.0, 30.0]), 0.0);
    }

    #[test]
    fn rules_are_validated() {
        assert!(CropRule::default().validate().is_ok());
        for bad in [
            CropRule {
                scale: (1.6, 1.2),
                ..Default::default()
            },
            CropRule {
                input: 100,
                ..Default::default()
            },
            CropRule {
                max_shift: f64::NAN,
                ..Default::default()
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
    }
}
