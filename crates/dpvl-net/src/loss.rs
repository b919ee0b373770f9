//! The training losses (paper Sec. 3.2-3.3, normalised as clean-pvnet does): segmentation
//! cross-entropy over all pixels, smooth-L1 on the foreground vectors, and the differentiable
//! proxy voting loss.

use tch::{Kind, Reduction, Tensor};

/// Cross-entropy over all pixels. `logits`: `[B, 2, H, W]`; `mask`: `[B, H, W]`, 0 or 1.
pub fn segmentation_loss(logits: &Tensor, mask: &Tensor) -> Tensor {
    logits.cross_entropy_loss::<Tensor>(
        &mask.to_kind(Kind::Int64),
        None,
        Reduction::Mean,
        -100,
        0.0,
    )
}

/// The number of foreground pixels in the batch, at least 1 (so that an image without any
/// foreground gives a zero loss, not a division by zero).
fn foreground_count(mask: &Tensor) -> Tensor {
    mask.to_kind(Kind::Double).sum(Kind::Double).clamp_min(1.0)
}

/// Smooth-L1 (beta 1) between predicted and target vectors over the foreground, summed and
/// divided by the number of foreground pixels and by 18 (clean-pvnet's normalisation).
/// `pred`, `target`: `[B, 18, H, W]`; `mask`: `[B, H, W]`.
pub fn vector_loss(pred: &Tensor, target: &Tensor, mask: &Tensor) -> Tensor {
    let w = mask.unsqueeze(1).to_kind(pred.kind());
    let sum = (pred * &w).smooth_l1_loss(&(target * &w), Reduction::Sum, 1.0);
    sum / (foreground_count(mask).to_kind(pred.kind()) * pred.size()[1] as f64)
}

/// Guards `|v|` in DPVL's denominator: v can be ~0, where the distance is 0/0.
const NORM_EPS: f64 = 1e-12;

/// The paper's Eq. 2: for each foreground pixel p and keypoint k with predicted vector v,
/// the distance from k to the line through p along v,
/// `d = |v_y k_x - v_x k_y + v_x p_y - v_y p_x| / |v|`, in pixels. Returns `[B, 9, H, W]`.
/// Pixel p has image-plane coordinates (i + 0.5, j + 0.5), like the keypoints.
pub fn proxy_distances(pred: &Tensor, keypoints: &Tensor) -> Tensor {
    let s = pred.size();
    let (b, h, w) = (s[0], s[2], s[3]);
    let k = s[1] / 2;
    let opts = (pred.kind(), pred.device());
    let v = pred.view([b, k, 2, h, w]);
    let (vx, vy) = (v.select(2, 0), v.select(2, 1));
    let px = (Tensor::arange(w, opts) + 0.5).view([1, 1, 1, w]);
    let py = (Tensor::arange(h, opts) + 0.5).view([1, 1, h, 1]);
    let kp = keypoints.to_kind(pred.kind());
    let kx = kp.select(2, 0).view([b, k, 1, 1]);
    let ky = kp.select(2, 1).view([b, k, 1, 1]);
    let num = (&vy * &kx - &vx * &ky + &vx * &py - &vy * &px).abs();
    num / (vx.square() + vy.square() + NORM_EPS).sqrt()
}

/// DPVL and the mean proxy distance (pixels, for logging even when lambda is 0).
/// The loss is smooth-L1 (beta 1) of the distances, summed over the foreground and normalised
/// like [`vector_loss`]; the caller multiplies it by lambda. `keypoints`: `[B, 9, 2]`.
pub fn proxy_voting_loss(pred: &Tensor, keypoints: &Tensor, mask: &Tensor) -> (Tensor, Tensor) {
    let d = proxy_distances(pred, keypoints);
    let w = mask.unsqueeze(1).to_kind(pred.kind());
    let fg = foreground_count(mask).to_kind(pred.kind());
    let dw = &d * &w;
    let loss =
        dw.smooth_l1_loss(&d.zeros_like(), Reduction::Sum, 1.0) / (&fg * pred.size()[1] as f64);
    let mean = (dw.detach().sum(pred.kind()) / (&fg * d.size()[1] as f64)).detach();
    (loss, mean)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    const F64: (Kind, Device) = (Kind::Double, Device::Cpu);

    /// One keypoint at `k`, one image of 1 x `w` pixels, all foreground, vectors `v` per pixel.
    fn distances(k: (f64, f64), v: &[(f64, f64)]) -> Vec<f64> {
        let w = v.len() as i64;
        let mut data = vec![];
        data.extend(v.iter().map(|p| p.0));
        data.extend(v.iter().map(|p| p.1));
        let pred = Tensor::from_slice(&data).view([1, 2, 1, w]);
        let kp = Tensor::from_slice(&[k.0, k.1]).view([1, 1, 2]);
        let d = proxy_distances(&pred, &kp);
        Vec::<f64>::try_from(d.flatten(0, -1)).unwrap()
    }

    #[test]
    fn zero_when_pointing_at_the_keypoint_or_exactly_away() {
        // Pixel (0, 0) has centre (0.5, 0.5); the keypoint is at (10.5, 0.5).
        let d = distances((10.5, 0.5), &[(1.0, 0.0)]);
        assert!(d[0].abs() < 1e-12);
        let d = distances((10.5, 0.5), &[(-3.0, 0.0)]);
        assert!(d[0].abs() < 1e-12, "v and -v draw the same line");
    }

    #[test]
    fn equals_the_closed_form_and_grows_with_distance_at_a_fixed_angle() {
        // Pixels along a row, the keypoint at (0.5, 0.5), each vector off by 5 degrees.
        let a = 5f64.to_radians();
        let v: Vec<(f64, f64)> = (0..8).map(|_| (-(a.cos()), a.sin())).collect();
        let d = distances((0.5, 0.5), &v);
        for (i, di) in d.iter().enumerate() {
            // The pixel is i pixels from the keypoint: the line misses it by i sin(5 deg).
            assert!((di - i as f64 * a.sin()).abs() < 1e-9, "{i}: {di}");
        }
        assert!(d.windows(2).all(|w| w[1] > w[0]));
        // General closed form against a hand computation.
        let (kx, ky, px, py, vx, vy): (f64, f64, f64, f64, f64, f64) =
            (3.0, -2.0, 1.5, 0.5, 0.3, 0.9);
        let want = (vy * kx - vx * ky + vx * py - vy * px).abs() / (vx * vx + vy * vy).sqrt();
        let got = distances((kx, ky), &[(9.0, 9.0), (vx, vy)])[1];
        assert!((got - want).abs() < 1e-9, "{got} vs {want}");
    }

    #[test]
    fn background_pixels_contribute_nothing() {
        let pred = Tensor::randn([2, 18, 8, 8], F64);
        let kp = Tensor::rand([2, 9, 2], F64) * 8.0;
        let mask = Tensor::zeros([2, 8, 8], F64);
        let _ = mask.get(0).get(3).get(4).fill_(1.0);
        let (l1, _) = proxy_voting_loss(&pred, &kp, &mask);
        // Changing every background vector leaves the loss unchanged.
        let keep = mask.unsqueeze(1).expand([2, 18, 8, 8], false);
        let pred2 = pred.where_self(
            &keep.to_kind(Kind::Bool),
            &Tensor::randn([2, 18, 8, 8], F64),
        );
        let (l2, _) = proxy_voting_loss(&pred2, &kp, &mask);
        assert!((f64::try_from(&l1).unwrap() - f64::try_from(&l2).unwrap()).abs() < 1e-12);
        // An all-background batch gives 0, not NaN.
        let (l0, m0) = proxy_voting_loss(&pred, &kp, &mask.zeros_like());
        assert_eq!(f64::try_from(&l0).unwrap(), 0.0);
        assert_eq!(f64::try_from(&m0).unwrap(), 0.0);
        let v0 = vector_loss(&pred, &pred.zeros_like(), &mask.zeros_like());
        assert_eq!(f64::try_from(&v0).unwrap(), 0.0);
    }

    #[test]
    fn finite_value_and_gradient_at_zero_vectors() {
        let pred = Tensor::zeros([1, 18, 4, 4], F64).set_requires_grad(true);
        let kp = Tensor::rand([1, 9, 2], F64) * 4.0;
        let mask = Tensor::ones([1, 4, 4], F64);
        let (l, _) = proxy_voting_loss(&pred, &kp, &mask);
        l.backward();
        assert!(f64::try_from(&l).unwrap().is_finite());
        let g = pred.grad();
        assert!(bool::try_from(g.isfinite().all()).unwrap());
    }

    #[test]
    fn autograd_matches_central_differences() {
        tch::manual_seed(3);
        let pred = (Tensor::randn([1, 18, 3, 4], F64) * 0.7).set_requires_grad(true);
        let kp = Tensor::rand([1, 9, 2], F64) * 6.0 - 1.0;
        let mask = Tensor::from_slice(&[
            1.0f64, 1.0, 0.0, 1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0, 1.0,
        ])
        .view([1, 3, 4]);
        let (l, _) = proxy_voting_loss(&pred, &kp, &mask);
        l.backward();
        let grad = Vec::<f64>::try_from(pred.grad().flatten(0, -1)).unwrap();
        let base = Vec::<f64>::try_from(pred.detach().flatten(0, -1)).unwrap();
        let eval = |x: &[f64]| {
            let t = Tensor::from_slice(x).view([1, 18, 3, 4]);
            f64::try_from(proxy_voting_loss(&t, &kp, &mask).0).unwrap()
        };
        let h = 1e-5;
        let (mut err2, mut norm2) = (0.0f64, 0.0f64);
        for i in 0..base.len() {
            let (mut up, mut down) = (base.clone(), base.clone());
            up[i] += h;
            down[i] -= h;
            let fd = (eval(&up) - eval(&down)) / (2.0 * h);
            err2 += (fd - grad[i]).powi(2);
            norm2 += grad[i].powi(2);
        }
        let rel = (err2 / norm2).sqrt();
        assert!(norm2 > 0.0 && rel < 1e-6, "relative error {rel}");
    }
}
