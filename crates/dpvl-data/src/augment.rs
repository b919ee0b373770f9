//! Training augmentation as clean-pvnet does it (REFERENCE.md): rotation within +/-30 degrees
//! about the mask centroid, crop-resize by 0.8 to 1.2 that keeps the object, a given output
//! size (multiples of 8, chosen per batch by the loader), Gaussian blur half of the time, and
//! colour jitter; optionally (off by default, so that PVNet's recipe and earlier runs are
//! unchanged) per-channel gains and sensor noise, for the gap between renders and a real
//! camera. One affine warp moves the image (bilinear), the mask (nearest) and the 2D
//! keypoints together, so that the vector-field targets computed afterwards stay exact.

use dpvl_geometry::crop::{mask_box, Crop, CropRule};
use image::RgbImage;
use nalgebra::{Matrix3, Point2, Vector3};
use rand::Rng;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug)]
pub struct AugmentConfig {
    pub rotation_deg: f64,
    pub scale: (f64, f64),
    /// The share of the object's box that must stay inside the crop.
    pub min_overlap: f64,
    /// The share of samples whose window is placed anywhere in the image instead of around
    /// the object. Object-centred crops alone never show the network large stretches of
    /// background, and on whole images it then fires on them.
    pub background_crops: f64,
    pub blur_probability: f64,
    pub photometric: Photometric,
}

/// The colour part of the augmentation, as a training run records it: torchvision-style
/// colour jitter (PVNet's 0.1, 0.1, 0.05, 0.05 by default), then per-channel gains and
/// Gaussian sensor noise (off by default), which stand in for a real camera's colour cast and
/// noise that the renders lack.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
pub struct Photometric {
    pub brightness: f32,
    pub contrast: f32,
    pub saturation: f32,
    pub hue: f32,
    /// Each colour channel is scaled by its own factor in 1 +/- this (a camera's white
    /// balance; the hue rotation keeps the grey axis, a colour cast does not).
    #[serde(default)]
    pub channel_gain: f32,
    /// Gaussian sensor noise: each image draws a sigma in [0, this] (8-bit levels) and adds
    /// independent noise of that sigma to every pixel and channel.
    #[serde(default)]
    pub noise: f32,
}

impl Photometric {
    /// No colour change at all.
    pub const NONE: Photometric = Photometric {
        brightness: 0.0,
        contrast: 0.0,
        saturation: 0.0,
        hue: 0.0,
        channel_gain: 0.0,
        noise: 0.0,
    };

    /// A message naming the first setting out of its range.
    pub fn check(&self) -> Result<(), String> {
        let within = |name: &str, v: f32, hi: f32| -> Result<(), String> {
            if !(v.is_finite() && (0.0..=hi).contains(&v)) {
                return Err(format!("{name} must be in [0, {hi}], got {v}"));
            }
            Ok(())
        };
        within("the brightness jitter", self.brightness, 0.95)?;
        within("the contrast jitter", self.contrast, 0.95)?;
        within("the saturation jitter", self.saturation, 1.0)?;
        within("the hue jitter", self.hue, 0.5)?;
        within("the channel gain", self.channel_gain, 0.95)?;
        within("the noise sigma", self.noise, 64.0)
    }
}

impl Default for Photometric {
    fn default() -> Self {
        Photometric {
            brightness: 0.1,
            contrast: 0.1,
            saturation: 0.05,
            hue: 0.05,
            channel_gain: 0.0,
            noise: 0.0,
        }
    }
}

impl Default for AugmentConfig {
    fn default() -> Self {
        AugmentConfig {
            rotation_deg: 30.0,
            scale: (0.8, 1.2),
            min_overlap: 0.8,
            background_crops: 0.0,
            blur_probability: 0.5,
            photometric: Photometric::default(),
        }
    }
}

/// An image with its object mask and 2D keypoints (image-plane coordinates).
#[derive(Clone, Debug)]
pub struct LabelledImage {
    pub image: RgbImage,
    /// The object's visible pixels (BOP's `mask_visib`).
    pub mask: Vec<bool>,
    pub keypoints: Vec<Point2<f64>>,
    /// The object's whole silhouette, hidden parts included (BOP's `mask`), where loaded: the
    /// target of the amodal head. It goes through every warp as `mask` does.
    pub full_mask: Option<Vec<bool>>,
}

/// Picks an output size for a batch: H in [256, 480], W in [256, 640], multiples of 8.
pub fn random_batch_size<R: Rng>(rng: &mut R) -> (u32, u32) {
    (rng.gen_range(32..=80) * 8, rng.gen_range(32..=60) * 8)
}

/// Augments `input` into a `width x height` sample. The affine map sends input image-plane
/// coordinates to output ones; the returned keypoints are the input keypoints through it.
pub fn augment<R: Rng>(
    rng: &mut R,
    input: &LabelledImage,
    width: u32,
    height: u32,
    cfg: &AugmentConfig,
) -> LabelledImage {
    let (iw, ih) = input.image.dimensions();
    let fg: Vec<(f64, f64)> = input
        .mask
        .iter()
        .enumerate()
        .filter(|(_, &m)| m)
        .map(|(i, _)| ((i as u32 % iw) as f64 + 0.5, (i as u32 / iw) as f64 + 0.5))
        .collect();
    let centroid = if fg.is_empty() {
        (iw as f64 / 2.0, ih as f64 / 2.0)
    } else {
        let n = fg.len() as f64;
        (
            fg.iter().map(|p| p.0).sum::<f64>() / n,
            fg.iter().map(|p| p.1).sum::<f64>() / n,
        )
    };
    let angle = rng
        .gen_range(-cfg.rotation_deg..=cfg.rotation_deg)
        .to_radians();
    let zoom = rng.gen_range(cfg.scale.0..=cfg.scale.1);
    // Rotation about the centroid, then zoom about it.
    let (c, s) = (angle.cos(), angle.sin());
    let to_origin = Matrix3::new(1.0, 0.0, -centroid.0, 0.0, 1.0, -centroid.1, 0.0, 0.0, 1.0);
    let rot_zoom = Matrix3::new(
        zoom * c,
        -zoom * s,
        0.0,
        zoom * s,
        zoom * c,
        0.0,
        0.0,
        0.0,
        1.0,
    );
    let a = rot_zoom * to_origin;
    // The object's box after rotation and zoom, to place the crop window.
    let apply = |m: &Matrix3<f64>, x: f64, y: f64| {
        let v = m * Vector3::new(x, y, 1.0);
        (v.x, v.y)
    };
    let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for &(x, y) in &fg {
        let (u, v) = apply(&a, x, y);
        x0 = x0.min(u);
        x1 = x1.max(u);
        y0 = y0.min(v);
        y1 = y1.max(v);
    }
    if fg.is_empty() {
        (x0, y0, x1, y1) = (0.0, 0.0, 0.0, 0.0);
    }
    // Window origin in the transformed frame: keep at least min_overlap of the box per axis.
    let place = |rng: &mut R, lo: f64, hi: f64, size: f64| -> f64 {
        let len = hi - lo;
        let keep = len * cfg.min_overlap.sqrt();
        // Origins o with the window [o, o + size] covering at least `keep` of [lo, hi].
        let (a, b) = if size >= len {
            (hi - size, lo)
        } else {
            (lo + keep - size, hi - keep)
        };
        let (a, b) = (a.min(b), a.max(b));
        if b - a > 1e-9 {
            rng.gen_range(a..=b)
        } else {
            a
        }
    };
    let anywhere = cfg.background_crops > 0.0 && rng.gen_bool(cfg.background_crops.min(1.0));
    let (ox, oy) = if anywhere {
        // The whole transformed image's box: any window over it.
        let corners = [
            (0.0, 0.0),
            (iw as f64, 0.0),
            (0.0, ih as f64),
            (iw as f64, ih as f64),
        ]
        .map(|(x, y)| apply(&a, x, y));
        let lo_x = corners.iter().map(|c| c.0).fold(f64::MAX, f64::min);
        let hi_x = corners.iter().map(|c| c.0).fold(f64::MIN, f64::max);
        let lo_y = corners.iter().map(|c| c.1).fold(f64::MAX, f64::min);
        let hi_y = corners.iter().map(|c| c.1).fold(f64::MIN, f64::max);
        let uniform = |rng: &mut R, lo: f64, hi: f64, size: f64| {
            let (a, b) = (lo.min(hi - size), lo.max(hi - size));
            if b - a > 1e-9 {
                rng.gen_range(a..=b)
            } else {
                a
            }
        };
        (
            uniform(rng, lo_x, hi_x, width as f64),
            uniform(rng, lo_y, hi_y, height as f64),
        )
    } else {
        (
            place(rng, x0, x1, width as f64),
            place(rng, y0, y1, height as f64),
        )
    };
    let shift = Matrix3::new(1.0, 0.0, -ox, 0.0, 1.0, -oy, 0.0, 0.0, 1.0);
    let mut out = warp(input, &(shift * a), width, height);
    photometric(rng, &mut out.image, cfg);
    out
}

/// The image (bilinear), mask (nearest) and keypoints of `input` through `forward`, which maps
/// input image-plane points to those of the `width x height` output.
pub fn warp(
    input: &LabelledImage,
    forward: &Matrix3<f64>,
    width: u32,
    height: u32,
) -> LabelledImage {
    let (iw, ih) = input.image.dimensions();
    let inverse = forward.try_inverse().unwrap_or(Matrix3::identity());
    let apply = |m: &Matrix3<f64>, x: f64, y: f64| {
        let v = m * Vector3::new(x, y, 1.0);
        (v.x, v.y)
    };
    let mut image = RgbImage::new(width, height);
    let mut mask = vec![false; (width * height) as usize];
    let mut full_mask = input
        .full_mask
        .as_ref()
        .map(|_| vec![false; (width * height) as usize]);
    for j in 0..height {
        for i in 0..width {
            let (x, y) = apply(&inverse, i as f64 + 0.5, j as f64 + 0.5);
            // Nearest pixel for the mask: the one whose cell contains (x, y).
            let (mi, mj) = (x.floor(), y.floor());
            if mi >= 0.0 && mj >= 0.0 && (mi as u32) < iw && (mj as u32) < ih {
                let at = (mj as u32 * iw + mi as u32) as usize;
                let out = (j * width + i) as usize;
                mask[out] = input.mask[at];
                if let (Some(o), Some(src)) = (full_mask.as_mut(), input.full_mask.as_ref()) {
                    o[out] = src[at];
                }
            }
            image.put_pixel(i, j, bilinear(&input.image, x - 0.5, y - 0.5));
        }
    }
    let keypoints = input
        .keypoints
        .iter()
        .map(|k| {
            let (u, v) = apply(forward, k.x, k.y);
            Point2::new(u, v)
        })
        .collect();
    LabelledImage {
        image,
        mask,
        keypoints,
        full_mask,
    }
}

/// Blur half of the time (per `cfg`), then colour jitter, then (where `cfg` asks) channel
/// gains and sensor noise. The last two draw from `rng` only when they are on, so that a run
/// without them draws exactly what it did before they existed.
fn photometric<R: Rng>(rng: &mut R, image: &mut RgbImage, cfg: &AugmentConfig) {
    if rng.gen_bool(cfg.blur_probability) {
        let sigma = [0.8f32, 1.1, 1.4, 1.7][rng.gen_range(0..4)];
        *image = image::imageops::blur(image, sigma);
    }
    let p = &cfg.photometric;
    color_jitter(rng, image, p);
    if p.channel_gain > 0.0 {
        let g = p.channel_gain;
        let gains: [f32; 3] = std::array::from_fn(|_| 1.0 + rng.gen_range(-g..=g));
        for p in image.pixels_mut() {
            *p = image::Rgb(std::array::from_fn(|k| {
                (p[k] as f32 * gains[k]).round().clamp(0.0, 255.0) as u8
            }));
        }
    }
    if p.noise > 0.0 {
        let sigma = rng.gen_range(0.0..=p.noise);
        for p in image.pixels_mut() {
            *p = image::Rgb(std::array::from_fn(|k| {
                (p[k] as f32 + sigma * standard_normal(rng))
                    .round()
                    .clamp(0.0, 255.0) as u8
            }));
        }
    }
}

/// One draw of N(0, 1) by Box-Muller (one of the pair; the noise is not worth a dependency).
fn standard_normal<R: Rng>(rng: &mut R) -> f32 {
    let u1: f32 = rng.gen_range(f32::EPSILON..1.0);
    let u2: f32 = rng.gen();
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

/// A zoom-in training sample (CDPN's dynamic zoom-in): a square window on the visible box,
/// drawn by `rule` with its jitter (scale, shift, rotation), resized to `rule.input`, then
/// blurred and colour-jittered by `cfg`. With probability `negatives` (or when nothing of the
/// object is visible) the window is a box of the same kind placed anywhere in the image, most
/// often on background or other objects; its labels are whatever the mask says there. Without
/// `cfg` the window is the rule's inference window, with no jitter of any kind. A share
/// `rule.locator_views` of the windows show the image at the locator's scale instead.
pub fn augment_zoom<R: Rng>(
    rng: &mut R,
    input: &LabelledImage,
    rule: &CropRule,
    cfg: Option<&AugmentConfig>,
    negatives: f64,
) -> LabelledImage {
    let (iw, ih) = input.image.dimensions();
    let visible = mask_box(&input.mask, iw as usize);
    let n = rule.input;
    let Some(cfg) = cfg else {
        let crop = visible
            .and_then(|b| rule.at_inference(&b))
            .or_else(|| {
                Crop::centred(
                    (iw as f64 / 2.0, ih as f64 / 2.0),
                    iw.min(ih) as f64,
                    0.0,
                    n,
                )
            })
            .expect("a non-empty image");
        return warp(input, &crop.forward, n, n);
    };
    let angle = rng
        .gen_range(-rule.rotation_deg..=rule.rotation_deg)
        .to_radians();
    let scale = rng.gen_range(rule.scale.0..=rule.scale.1);
    let locator_view = rule.locator_views > 0.0 && rng.gen_bool(rule.locator_views.min(1.0));
    let negative = negatives > 0.0 && rng.gen_bool(negatives.min(1.0));
    let crop = match visible {
        // The image at the locator's scale: a window near the object most of the time.
        _ if locator_view => {
            let side = n as f64 / rule.locator_scale;
            let near = visible.filter(|_| rng.gen_bool(0.7));
            let centre = match near {
                Some(b) => (
                    0.5 * (b[0] + b[2]) + rng.gen_range(-0.4..=0.4) * side,
                    0.5 * (b[1] + b[3]) + rng.gen_range(-0.4..=0.4) * side,
                ),
                None => (
                    rng.gen_range(0.0..=iw as f64),
                    rng.gen_range(0.0..=ih as f64),
                ),
            };
            Crop::centred(centre, side, 0.0, n)
        }
        Some(b) if !negative => {
            let m = rule.max_shift;
            let shift = (rng.gen_range(-m..=m), rng.gen_range(-m..=m));
            Crop::around(&b, scale, shift, angle, n)
        }
        _ => {
            // An object-sized window anywhere: the object's own size when it shows, else a
            // tenth to a half of the image's short side.
            let short = iw.min(ih) as f64;
            let side = visible
                .map(|b| (b[2] - b[0]).max(b[3] - b[1]) * scale)
                .unwrap_or_else(|| rng.gen_range(0.1..=0.5) * short)
                .min(short);
            let centre = (
                rng.gen_range(0.0..=iw as f64),
                rng.gen_range(0.0..=ih as f64),
            );
            Crop::centred(centre, side, angle, n)
        }
    }
    .expect("a non-empty window");
    let mut out = warp(input, &crop.forward, n, n);
    photometric(rng, &mut out.image, cfg);
    out
}

/// Bilinear sample at pixel-index coordinates (pixel centres at integers); black outside.
fn bilinear(img: &RgbImage, x: f64, y: f64) -> image::Rgb<u8> {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let (x0, y0) = (x.floor() as i64, y.floor() as i64);
    let (tx, ty) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
    let px = |xi: i64, yi: i64| -> [f32; 3] {
        if xi < 0 || yi < 0 || xi >= w || yi >= h {
            [0.0; 3]
        } else {
            img.get_pixel(xi as u32, yi as u32).0.map(|v| v as f32)
        }
    };
    let (a, b, c, d) = (
        px(x0, y0),
        px(x0 + 1, y0),
        px(x0, y0 + 1),
        px(x0 + 1, y0 + 1),
    );
    image::Rgb(std::array::from_fn(|k| {
        let top = a[k] * (1.0 - tx) + b[k] * tx;
        let bot = c[k] * (1.0 - tx) + d[k] * tx;
        (top * (1.0 - ty) + bot * ty).round().clamp(0.0, 255.0) as u8
    }))
}

/// torchvision-style jitter: brightness and contrast scale, saturation blends with the grey
/// value, hue rotates the colour about the grey axis.
fn color_jitter<R: Rng>(rng: &mut R, img: &mut RgbImage, cfg: &Photometric) {
    let b = 1.0 + rng.gen_range(-cfg.brightness..=cfg.brightness);
    let c = 1.0 + rng.gen_range(-cfg.contrast..=cfg.contrast);
    let s = 1.0 + rng.gen_range(-cfg.saturation..=cfg.saturation);
    let hue = rng.gen_range(-cfg.hue..=cfg.hue) * std::f32::consts::TAU;
    let mean: f32 = img
        .pixels()
        .map(|p| 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32)
        .sum::<f32>()
        / (img.width() * img.height()).max(1) as f32;
    // Rodrigues rotation about (1,1,1)/sqrt(3).
    let (ch, sh) = (hue.cos(), hue.sin());
    let k = (1.0 - ch) / 3.0;
    let r3 = 1.0 / 3f32.sqrt();
    let m = [
        [ch + k, k - r3 * sh, k + r3 * sh],
        [k + r3 * sh, ch + k, k - r3 * sh],
        [k - r3 * sh, k + r3 * sh, ch + k],
    ];
    for p in img.pixels_mut() {
        let v = p.0.map(|x| x as f32 * b);
        let grey = 0.299 * v[0] + 0.587 * v[1] + 0.114 * v[2];
        let v: [f32; 3] = std::array::from_fn(|i| grey + (v[i] - grey) * s);
        let v: [f32; 3] = std::array::from_fn(|i| m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2]);
        *p = image::Rgb(v.map(|x| ((x - mean) * c + mean).round().clamp(0.0, 255.0) as u8));
    }
}

/// PVNet's vector-field targets: at each mask pixel p (centre at +0.5) and keypoint k,
/// (k - p) / max(|k - p|, 1e-3), zero outside the mask. Channel-major `2K x H x W`, (x, y) per
/// keypoint.
pub fn vector_targets(
    mask: &[bool],
    keypoints: &[Point2<f64>],
    width: u32,
    height: u32,
) -> Vec<f32> {
    let hw = (width * height) as usize;
    let mut out = vec![0.0f32; 2 * keypoints.len() * hw];
    for (idx, _) in mask.iter().enumerate().filter(|(_, &m)| m) {
        let px = (idx as u32 % width) as f64 + 0.5;
        let py = (idx as u32 / width) as f64 + 0.5;
        for (k, kp) in keypoints.iter().enumerate() {
            let (dx, dy) = (kp.x - px, kp.y - py);
            let n = (dx * dx + dy * dy).sqrt().max(1e-3);
            out[2 * k * hw + idx] = (dx / n) as f32;
            out[(2 * k + 1) * hw + idx] = (dy / n) as f32;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use dpvl_geometry::voting::{vote_keypoints, VectorField, VoteConfig};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// An object-like input: a filled blob and keypoints inside it and around it.
    fn sample(rng: &mut ChaCha8Rng) -> LabelledImage {
        let (w, h) = (320u32, 240u32);
        let (cx, cy) = (rng.gen_range(100.0..220.0), rng.gen_range(80.0..160.0));
        let (ax, ay) = (rng.gen_range(25.0..60.0), rng.gen_range(25.0..60.0));
        let mask: Vec<bool> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
                ((x - cx) / ax).powi(2) + ((y - cy) / ay).powi(2) < 1.0
            })
            .collect();
        let image = RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([(x % 256) as u8, (y % 256) as u8, 128])
        });
        let keypoints = (0..9)
            .map(|k| {
                let a = k as f64 * 0.7;
                let r = if k == 8 { 0.0 } else { 0.6 };
                Point2::new(cx + r * ax * a.cos(), cy + r * ay * a.sin())
            })
            .collect();
        LabelledImage {
            image,
            mask,
            keypoints,
            full_mask: None,
        }
    }

    /// A square object at a known box: the inference window puts it where the rule says, and
    /// the keypoints move with the pixels under them.
    #[test]
    fn a_zoom_crop_puts_a_known_box_at_a_known_place() {
        let (w, h) = (320u32, 240u32);
        let bx = [100.0, 60.0, 140.0, 100.0];
        let mask: Vec<bool> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64, (i / w) as f64);
                x >= bx[0] && x < bx[2] && y >= bx[1] && y < bx[3]
            })
            .collect();
        let image = RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let input = LabelledImage {
            image,
            mask,
            keypoints: vec![Point2::new(120.0, 80.0), Point2::new(101.5, 98.5)],
            full_mask: None,
        };
        let rule = CropRule {
            scale: (1.4, 1.4),
            input: 96,
            ..Default::default()
        };
        let no_locator = CropRule {
            locator_views: 0.0,
            ..Default::default()
        };
        let out = augment_zoom(&mut ChaCha8Rng::seed_from_u64(0), &input, &rule, None, 0.0);
        assert_eq!(out.image.dimensions(), (96, 96));
        // A 40-px box in a 56-px window at 96 px: 68.57 px wide, centred.
        let got = mask_box(&out.mask, 96).unwrap();
        let side = 40.0 / 56.0 * 96.0;
        for (g, want) in got.iter().zip([
            48.0 - side / 2.0,
            48.0 - side / 2.0,
            48.0 + side / 2.0,
            48.0 + side / 2.0,
        ]) {
            assert!((g - want).abs() <= 1.0, "{got:?}");
        }
        assert!((out.keypoints[0] - Point2::new(48.0, 48.0)).norm() < 1e-9);
        // The pixel under a keypoint shows the input colour under it (x, y encoded in R, G).
        let k = out.keypoints[1];
        let p = out.image.get_pixel(k.x as u32, k.y as u32);
        assert!(
            (p[0] as f64 - 101.0).abs() <= 1.0 && (p[1] as f64 - 99.0).abs() <= 1.0,
            "{p:?}"
        );
        // Jittered windows keep most of the object; negatives mostly miss it.
        let cfg = AugmentConfig::default();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let rule = no_locator;
        let full = side * side;
        let mut kept = vec![];
        let mut negatives_on_object = 0;
        for _ in 0..40 {
            let o = augment_zoom(&mut rng, &input, &rule, Some(&cfg), 0.0);
            let px = o.mask.iter().filter(|&&m| m).count() as f64;
            // The object's area in crop pixels: (40 * 96 / side)^2 for the window's own side.
            kept.push(px);
            let n = augment_zoom(&mut rng, &input, &rule, Some(&cfg), 1.0);
            negatives_on_object += n.mask.iter().any(|&m| m) as usize;
        }
        assert!(kept.iter().all(|&k| k > 0.25 * full), "{kept:?}");
        assert!(
            negatives_on_object < 10,
            "{negatives_on_object} of 40 negatives show the object"
        );
    }

    #[test]
    fn augmented_targets_vote_for_the_augmented_keypoints_over_many_seeds() {
        for seed in 0..40 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let input = sample(&mut rng);
            let (w, h) = random_batch_size(&mut rng);
            assert!(
                w % 8 == 0 && h % 8 == 0 && (256..=640).contains(&w) && (256..=480).contains(&h)
            );
            let out = augment(&mut rng, &input, w, h, &AugmentConfig::default());
            assert_eq!(out.image.dimensions(), (w, h));
            let targets = vector_targets(&out.mask, &out.keypoints, w, h);
            let field =
                VectorField::from_dense(&out.mask, &targets, w as usize, h as usize, 9).unwrap();
            let voted = vote_keypoints(
                &field,
                &VoteConfig {
                    seed,
                    ..Default::default()
                },
            );
            for (v, k) in voted.iter().zip(&out.keypoints) {
                let v = v.as_ref().expect("voted");
                assert!(
                    (v.location - k).norm() < 0.05,
                    "seed {seed}: {:?} vs {k:?}",
                    v.location
                );
            }
            // The warped mask still covers the keypoints that were inside it (within a pixel).
            for (kin, kout) in input.keypoints.iter().zip(&out.keypoints) {
                let inside_in = input.mask[(kin.y as u32 * 320 + kin.x as u32) as usize];
                let (i, j) = (kout.x.floor() as i64, kout.y.floor() as i64);
                if !inside_in || i < 1 || j < 1 || i >= w as i64 - 1 || j >= h as i64 - 1 {
                    continue;
                }
                let near = (-1..=1).any(|dj| {
                    (-1..=1).any(|di| out.mask[((j + dj) as u32 * w + (i + di) as u32) as usize])
                });
                assert!(near, "seed {seed}: keypoint {kout:?} left the mask");
            }
            // Most of the object stays in view (min_overlap 0.8 of its box).
            let before = input.mask.iter().filter(|&&m| m).count() as f64;
            let zoomed = out.mask.iter().filter(|&&m| m).count() as f64;
            assert!(
                zoomed > 0.5 * before * 0.8 * 0.8,
                "seed {seed}: {zoomed} of {before}"
            );
        }
    }

    #[test]
    fn background_crops_show_background_and_keep_the_targets_exact() {
        let (mut empty, mut partial) = (0, 0);
        let cfg = AugmentConfig {
            background_crops: 1.0,
            ..Default::default()
        };
        for seed in 0..60 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let input = sample(&mut rng);
            let out = augment(&mut rng, &input, 96, 96, &cfg);
            let fg = out.mask.iter().filter(|&&m| m).count();
            empty += (fg == 0) as usize;
            partial += (fg > 0) as usize;
            // Wherever the window falls, targets still point at the warped keypoints.
            let t = vector_targets(&out.mask, &out.keypoints, 96, 96);
            if let Some(idx) = out.mask.iter().position(|&m| m) {
                let p = Point2::new((idx % 96) as f64 + 0.5, (idx / 96) as f64 + 0.5);
                let d = (out.keypoints[0] - p).normalize();
                assert!((t[idx] as f64 - d.x).abs() < 1e-5, "seed {seed}");
            }
        }
        // A 96x96 window anywhere in 320x240 misses a 50-120 px blob often, but not always.
        assert!(
            empty >= 15 && partial >= 5,
            "{empty} empty, {partial} with the object"
        );
        // Object-centred windows never miss it.
        for seed in 0..20 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let input = sample(&mut rng);
            let out = augment(&mut rng, &input, 96, 96, &AugmentConfig::default());
            assert!(out.mask.iter().any(|&m| m), "seed {seed}");
        }
    }

    #[test]
    fn augmentation_is_deterministic_for_a_seed() {
        let input = sample(&mut ChaCha8Rng::seed_from_u64(1));
        let a = augment(
            &mut ChaCha8Rng::seed_from_u64(5),
            &input,
            256,
            256,
            &AugmentConfig::default(),
        );
        let b = augment(
            &mut ChaCha8Rng::seed_from_u64(5),
            &input,
            256,
            256,
            &AugmentConfig::default(),
        );
        assert_eq!(a.image, b.image);
        assert_eq!(a.mask, b.mask);
        assert_eq!(a.keypoints, b.keypoints);
    }

    /// Only the given photometric settings, nothing geometric or random besides.
    fn photometric_only(channel_gain: f32, noise: f32) -> AugmentConfig {
        AugmentConfig {
            blur_probability: 0.0,
            photometric: Photometric {
                channel_gain,
                noise,
                ..Photometric::NONE
            },
            ..Default::default()
        }
    }

    fn channel_means(img: &RgbImage) -> [f64; 3] {
        let n = (img.width() * img.height()) as f64;
        std::array::from_fn(|k| img.pixels().map(|p| p[k] as f64).sum::<f64>() / n)
    }

    #[test]
    fn channel_gains_cast_a_colour_within_their_range_and_off_leave_the_image() {
        let grey = RgbImage::from_pixel(32, 32, image::Rgb([100, 100, 100]));
        let mut spread = 0.0f64;
        for seed in 0..40 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut img = grey.clone();
            photometric(&mut rng, &mut img, &photometric_only(0.3, 0.0));
            let m = channel_means(&img);
            for v in m {
                assert!((69.0..=131.0).contains(&v), "seed {seed}: {m:?}");
            }
            spread = spread.max(m[0].max(m[1]).max(m[2]) - m[0].min(m[1]).min(m[2]));
            let mut off = grey.clone();
            photometric(&mut rng, &mut off, &photometric_only(0.0, 0.0));
            assert_eq!(off, grey);
        }
        // A cast, not a brightness change: the channels part from each other.
        assert!(spread > 30.0, "largest spread between channels {spread}");
    }

    #[test]
    fn sensor_noise_has_the_drawn_spread_and_no_bias() {
        let grey = RgbImage::from_pixel(64, 64, image::Rgb([128, 128, 128]));
        let (mut sds, mut means) = (Vec::new(), Vec::new());
        for seed in 0..60 {
            let mut img = grey.clone();
            photometric(
                &mut ChaCha8Rng::seed_from_u64(seed),
                &mut img,
                &photometric_only(0.0, 20.0),
            );
            let v: Vec<f64> = img.pixels().flat_map(|p| p.0).map(|x| x as f64).collect();
            let mean = v.iter().sum::<f64>() / v.len() as f64;
            let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
            assert!(sd <= 20.5, "seed {seed}: sd {sd} above the largest sigma");
            sds.push(sd);
            means.push(mean);
        }
        // Sigma is uniform in [0, 20]: the spreads average about 10 and cover the range.
        let avg = sds.iter().sum::<f64>() / sds.len() as f64;
        assert!((7.5..=12.5).contains(&avg), "mean sd {avg}");
        assert!(sds.iter().any(|&s| s < 4.0) && sds.iter().any(|&s| s > 16.0));
        for m in means {
            assert!((m - 128.0).abs() < 0.5, "mean {m}");
        }
    }

    /// The whole silhouette is sampled where the visible mask is: every window of an object
    /// whose left part is hidden keeps its visible pixels inside its whole ones, shows more of
    /// the whole, and a whole mask equal to the visible one comes out equal to it.
    #[test]
    fn the_whole_silhouette_goes_through_the_window_with_the_visible_mask() {
        // Windows on the object (a locator view may land beside it).
        let rule = CropRule {
            input: 64,
            locator_views: 0.0,
            ..Default::default()
        };
        let cfg = AugmentConfig::default();
        for seed in 0..20 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut input = sample(&mut rng);
            let whole = input.mask.clone();
            let xs: Vec<u32> = (0..320 * 240u32)
                .filter(|&i| whole[i as usize])
                .map(|i| i % 320)
                .collect();
            let split = (xs.iter().min().unwrap() + xs.iter().max().unwrap()) / 2;
            for (i, m) in input.mask.iter_mut().enumerate() {
                *m &= i as u32 % 320 >= split;
            }
            input.full_mask = Some(whole.clone());
            let out = augment_zoom(
                &mut ChaCha8Rng::seed_from_u64(seed),
                &input,
                &rule,
                Some(&cfg),
                0.0,
            );
            let full = out
                .full_mask
                .as_ref()
                .expect("the whole mask is warped too");
            assert_eq!(full.len(), out.mask.len());
            assert!(
                out.mask.iter().zip(full).all(|(&v, &f)| !v || f),
                "seed {seed}"
            );
            let count = |m: &[bool]| m.iter().filter(|&&b| b).count();
            assert!(
                count(full) > count(&out.mask) + 50,
                "seed {seed}: {} against {}",
                count(full),
                count(&out.mask)
            );
            input.full_mask = Some(input.mask.clone());
            let same = augment_zoom(
                &mut ChaCha8Rng::seed_from_u64(seed),
                &input,
                &rule,
                Some(&cfg),
                0.0,
            );
            assert_eq!(same.full_mask.as_ref(), Some(&same.mask), "seed {seed}");
        }
        // Without a whole mask, none is made up.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let input = sample(&mut rng);
        assert!(augment_zoom(&mut rng, &input, &rule, Some(&cfg), 0.0)
            .full_mask
            .is_none());
    }

    #[test]
    fn empty_masks_do_not_panic() {
        let mut input = sample(&mut ChaCha8Rng::seed_from_u64(2));
        input.mask.iter_mut().for_each(|m| *m = false);
        let out = augment(
            &mut ChaCha8Rng::seed_from_u64(1),
            &input,
            256,
            256,
            &AugmentConfig::default(),
        );
        assert!(out.mask.iter().all(|&m| !m));
        assert!(vector_targets(&out.mask, &out.keypoints, 256, 256)
            .iter()
            .all(|&v| v == 0.0));
    }

    /// An image whose object (a disc) carries small Gaussian markers, bright on a black
    /// background, exactly at its keypoints.
    fn marked(markers: &[Point2<f64>], sigma: f64) -> LabelledImage {
        let (w, h) = (640u32, 480u32);
        let image = RgbImage::from_fn(w, h, |x, y| {
            let p = Point2::new(x as f64 + 0.5, y as f64 + 0.5);
            let v: f64 = markers
                .iter()
                .map(|m| 250.0 * (-(p - m).norm_squared() / (2.0 * sigma * sigma)).exp())
                .sum();
            let v = v.round().min(255.0) as u8;
            image::Rgb([v, v / 2, 255 - v])
        });
        let mask = (0..w * h)
            .map(|i| {
                let p = Point2::new((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
                (p - Point2::new(330.0, 250.0)).norm() < 70.0
            })
            .collect();
        LabelledImage {
            image,
            mask,
            keypoints: markers.to_vec(),
            full_mask: None,
        }
    }

    /// Where the marker near `at` lies in `img`: the centroid of its red channel over a
    /// window of radius `r`, pixel centres at +0.5. `None` when the window leaves the image.
    fn marker_centroid(img: &RgbImage, at: &Point2<f64>, r: f64) -> Option<Point2<f64>> {
        let (w, h) = (img.width() as f64, img.height() as f64);
        if at.x - r < 0.0 || at.y - r < 0.0 || at.x + r > w || at.y + r > h {
            return None;
        }
        let (mut sum, mut sx, mut sy) = (0.0, 0.0, 0.0);
        for y in (at.y - r).floor() as u32..(at.y + r).ceil().min(h) as u32 {
            for x in (at.x - r).floor() as u32..(at.x + r).ceil().min(w) as u32 {
                let p = Point2::new(x as f64 + 0.5, y as f64 + 0.5);
                if (p - at).norm() <= r {
                    let v = img.get_pixel(x, y).0[0] as f64;
                    sum += v;
                    sx += v * p.x;
                    sy += v * p.y;
                }
            }
        }
        (sum > 0.0).then(|| Point2::new(sx / sum, sy / sum))
    }

    /// The image and the keypoints go through the same map: under rotation, zoom and crop,
    /// each marker painted at a keypoint is found in the output within 0.1 px of the warped
    /// keypoint (measured on the pixels, not through the targets). The worst is 0.02 px; a
    /// half-pixel slip in the image's sampling moves it to 0.8 px.
    #[test]
    fn markers_at_the_keypoints_land_on_the_warped_keypoints() {
        let markers = [
            Point2::new(330.0, 250.0),
            Point2::new(292.3, 221.7),
            Point2::new(371.8, 268.2),
            Point2::new(318.6, 301.1),
        ];
        let input = marked(&markers, 3.0);
        // Geometry only: no blur or colour jitter, which move no pixel.
        let cfg = AugmentConfig {
            blur_probability: 0.0,
            photometric: Photometric::NONE,
            ..Default::default()
        };
        let rule = CropRule {
            input: 96,
            ..Default::default()
        };
        let mut checked = 0;
        for seed in 0..40 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let outputs = [
                augment(&mut rng, &input, 256, 192, &cfg),
                augment_zoom(&mut rng, &input, &rule, Some(&cfg), 0.0),
                augment_zoom(&mut rng, &input, &rule, None, 0.0),
            ];
            for out in &outputs {
                // The markers' size in the output: sigma times the zoom, which the distance
                // between two warped keypoints gives.
                let zoom =
                    (out.keypoints[1] - out.keypoints[2]).norm() / (markers[1] - markers[2]).norm();
                let r = 4.0 * 3.0 * zoom.max(0.25);
                for k in &out.keypoints {
                    if let Some(c) = marker_centroid(&out.image, k, r) {
                        let d = (c - k).norm();
                        assert!(d < 0.1, "seed {seed}: marker {d} px from its keypoint");
                        checked += 1;
                    }
                }
            }
        }
        assert!(checked > 250, "only {checked} markers inside the windows");
    }
}
