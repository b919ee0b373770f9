//! RANSAC voting for keypoints (PVNet Sec. 3.1, used unchanged by the paper at test time).
//!
//! Every foreground pixel predicts a unit vector towards each keypoint. A hypothesis is the
//! intersection of two pixels' lines; a pixel votes for it when its vector points at it
//! (cosine above 0.99). The best hypothesis is refined over its inliers by least squares
//! corrected for the bias that angular noise gives it (see `Lines::refine`), and
//! the spread of all hypotheses, weighted by their inlier ratio, gives a covariance that
//! uncertainty-weighted PnP uses. Keypoints run in parallel; each keypoint has its own
//! random stream derived from the seed, so the result does not depend on the thread count.

use nalgebra::{Matrix2, Point2, Vector2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

/// The RANSAC settings; the defaults are clean-pvnet's (REFERENCE.md).
#[derive(Clone, Debug)]
pub struct VoteConfig {
    pub hypotheses_per_round: usize,
    pub max_rounds: usize,
    /// A pixel is an inlier when cos(h - p, v) exceeds this.
    pub inlier_cos: f32,
    /// Stop when 1 - (1 - r^2)^N exceeds this (r: best inlier ratio, N: hypotheses drawn).
    pub confidence: f64,
    /// Fewer valid foreground pixels than this gives no keypoint.
    pub min_foreground: usize,
    pub seed: u64,
}

impl Default for VoteConfig {
    fn default() -> Self {
        VoteConfig {
            hypotheses_per_round: 128,
            max_rounds: 20,
            inlier_cos: 0.99,
            confidence: 0.99,
            min_foreground: 5,
            seed: 0,
        }
    }
}

impl VoteConfig {
    /// Why these settings cannot vote, if they cannot: no hypothesis to draw, more than 2^24
    /// in all (6,500 times the defaults' 2,560, and well within the `i32` exponent of the
    /// stopping rule), or thresholds that are no cosine or probability. The command line
    /// exposes none of them; a library caller's `max_rounds: usize::MAX` with a confidence of
    /// 1 would draw until memory ran out.
    pub fn check(&self) -> Result<(), String> {
        const MOST: usize = 1 << 24;
        let (h, r) = (self.hypotheses_per_round, self.max_rounds);
        if h == 0 || r == 0 || h.saturating_mul(r) > MOST {
            return Err(format!(
                "{h} hypotheses a round for {r} rounds: expected at least 1 of each, at most {MOST} in all"
            ));
        }
        if !(-1.0..=1.0).contains(&self.inlier_cos) {
            return Err(format!(
                "inlier cosine {}: expected a cosine, from -1 to 1",
                self.inlier_cos
            ));
        }
        if !(0.0..=1.0).contains(&self.confidence) {
            return Err(format!(
                "confidence {}: expected a probability, from 0 to 1",
                self.confidence
            ));
        }
        Ok(())
    }
}

/// One voted keypoint.
#[derive(Clone, Debug, PartialEq)]
pub struct VotedKeypoint {
    /// Image-plane coordinates (pixel centres at +0.5).
    pub location: Point2<f64>,
    /// The share of valid foreground pixels that vote for the winning hypothesis.
    pub inlier_ratio: f64,
    /// The spread of the hypotheses around `location` (px^2), weighted by inlier ratio.
    pub covariance: Matrix2<f64>,
    /// How many hypotheses were drawn.
    pub hypotheses: usize,
}

/// Foreground pixels and their predicted vectors for every keypoint.
#[derive(Clone, Debug, Default)]
pub struct VectorField {
    /// Image-plane coordinates of each foreground pixel (normally its centre, i + 0.5).
    pub pixels: Vec<[f32; 2]>,
    /// Keypoint-major: the vector of pixel `i` for keypoint `k` is `vectors[k * n + i]`.
    pub vectors: Vec<[f32; 2]>,
    pub keypoints: usize,
}

impl VectorField {
    /// Gathers the foreground of a dense prediction: `mask` is `height * width` row-major and
    /// `field` is channel-major `2 * keypoints * height * width`, channels (x, y) per keypoint
    /// (PVNet's output layout).
    pub fn from_dense(
        mask: &[bool],
        field: &[f32],
        width: usize,
        height: usize,
        keypoints: usize,
    ) -> Result<VectorField, String> {
        let hw = width * height;
        if mask.len() != hw || field.len() != 2 * keypoints * hw {
            return Err(format!(
                "vector field of {} values and mask of {} do not fit {}x{} with {} keypoints",
                field.len(),
                mask.len(),
                width,
                height,
                keypoints
            ));
        }
        let fg: Vec<usize> = (0..hw).filter(|&i| mask[i]).collect();
        let pixels = fg
            .iter()
            .map(|&i| [(i % width) as f32 + 0.5, (i / width) as f32 + 0.5])
            .collect();
        let mut vectors = Vec::with_capacity(fg.len() * keypoints);
        for k in 0..keypoints {
            let (cx, cy) = (&field[2 * k * hw..], &field[(2 * k + 1) * hw..]);
            vectors.extend(fg.iter().map(|&i| [cx[i], cy[i]]));
        }
        Ok(VectorField {
            pixels,
            vectors,
            keypoints,
        })
    }

    pub fn vectors_of(&self, k: usize) -> &[[f32; 2]] {
        let n = self.pixels.len();
        &self.vectors[k * n..(k + 1) * n]
    }

    /// The share of (pixel, keypoint) pairs whose vector points towards the true keypoint
    /// rather than away from it (positive dot product with `keypoint - pixel`): the direction
    /// that DPVL alone cannot see, since v and -v draw the same line (paper Sec. 3.4). `None`
    /// when there is no pixel or the keypoint count differs.
    pub fn consistency(&self, truth: &[Point2<f64>]) -> Option<f64> {
        self.share_within(truth, 90.0)
    }

    /// The share of (pixel, keypoint) pairs whose vector is within `degrees` of the direction
    /// from the pixel to the true keypoint (the zoom-in study's "within 10 degrees"). `None`
    /// when there is no pixel or the keypoint count differs.
    pub fn share_within(&self, truth: &[Point2<f64>], degrees: f64) -> Option<f64> {
        let cos_min = degrees.to_radians().cos();
        if truth.len() != self.keypoints || self.pixels.is_empty() {
            return None;
        }
        let mut towards = 0usize;
        for (k, t) in truth.iter().enumerate() {
            towards += self
                .pixels
                .iter()
                .zip(self.vectors_of(k))
                .filter(|(p, v)| {
                    let d = (t.x - p[0] as f64, t.y - p[1] as f64);
                    let dot = v[0] as f64 * d.0 + v[1] as f64 * d.1;
                    let norms = (v[0] as f64).hypot(v[1] as f64) * d.0.hypot(d.1);
                    // At 90 degrees this is the sign test, whatever the norms.
                    if degrees >= 90.0 {
                        dot > 0.0
                    } else {
                        norms > 0.0 && dot > cos_min * norms
                    }
                })
                .count();
        }
        Some(towards as f64 / (self.pixels.len() * self.keypoints) as f64)
    }
}

/// Votes every keypoint of `field`. `None` marks a keypoint that could not be found: too few
/// valid foreground pixels, or no pair of non-parallel lines.
pub fn vote_keypoints(field: &VectorField, cfg: &VoteConfig) -> Vec<Option<VotedKeypoint>> {
    // Settings that fail the check vote for nothing rather than without end.
    if field.vectors.len() != field.pixels.len() * field.keypoints || cfg.check().is_err() {
        return vec![None; field.keypoints];
    }
    (0..field.keypoints)
        .into_par_iter()
        .map(|k| vote_one(&field.pixels, field.vectors_of(k), cfg, k as u64))
        .collect()
}

/// Structure-of-arrays copy of the usable pixels of one keypoint.
struct Lines {
    px: Vec<f32>,
    py: Vec<f32>,
    vx: Vec<f32>,
    vy: Vec<f32>,
}

impl Lines {
    fn new(pixels: &[[f32; 2]], vectors: &[[f32; 2]]) -> Lines {
        let mut l = Lines {
            px: vec![],
            py: vec![],
            vx: vec![],
            vy: vec![],
        };
        for (p, v) in pixels.iter().zip(vectors) {
            let n = (v[0] * v[0] + v[1] * v[1]).sqrt();
            // NaN, infinite and vanishing vectors carry no direction: drop them.
            if n.is_finite() && n > 1e-6 && p[0].is_finite() && p[1].is_finite() {
                l.px.push(p[0]);
                l.py.push(p[1]);
                l.vx.push(v[0] / n);
                l.vy.push(v[1] / n);
            }
        }
        l
    }

    fn len(&self) -> usize {
        self.px.len()
    }

    /// The intersection of lines `i` and `j`, or `None` when they are near parallel.
    fn intersect(&self, i: usize, j: usize) -> Option<[f32; 2]> {
        let cross = self.vx[i] * self.vy[j] - self.vy[i] * self.vx[j];
        if cross.abs() < 1e-3 {
            return None;
        }
        let (dx, dy) = (self.px[j] - self.px[i], self.py[j] - self.py[i]);
        let a = (dx * self.vy[j] - dy * self.vx[j]) / cross;
        let h = [self.px[i] + a * self.vx[i], self.py[i] + a * self.vy[i]];
        (h[0].is_finite() && h[1].is_finite()).then_some(h)
    }

    fn count_inliers(&self, h: [f32; 2], cos: f32) -> usize {
        let c2 = cos * cos;
        let mut count = 0usize;
        for i in 0..self.len() {
            let dx = h[0] - self.px[i];
            let dy = h[1] - self.py[i];
            let dot = dx * self.vx[i] + dy * self.vy[i];
            count += (dot > 0.0 && dot * dot > c2 * (dx * dx + dy * dy)) as usize;
        }
        count
    }

    /// The point the inliers of `h` point at best: least squares as clean-pvnet, then
    /// passes of bias-corrected, angle-weighted, Cauchy-reweighted least squares.
    ///
    /// The passes are our addition (docs/EXPERIMENTS.md, "Voting for a keypoint the pixels
    /// do not surround"). A vector's error is an angle, so plain least squares on the lines'
    /// distances is pulled toward the pixels. That is the errors-in-variables attenuation of
    /// regression: the noise in each line's direction adds to the normal equations' matrix
    /// and shrinks the solution. An occluded keypoint, voted for only by pixels on one side,
    /// lands short (a 20-pixel disc voting 60 px away with 5 degrees of noise lands 13 px
    /// short), so a whole occluded object's keypoints shrink toward its visible part and PnP
    /// places it too far away. Each pass weights a line by one over its squared distance to
    /// the estimate (its residual is then an angle) and by a Cauchy weight (a wrong vector
    /// within the inlier cone must not drag the point), and subtracts the noise's expected
    /// share, sigma^2 (t t^T - n n^T) per line, sigma^2 the Cauchy-weighted mean of the squared
    /// angles (the median sets the Cauchy scale). Where what is left is not clearly positive
    /// (the pixels cannot tell how far along their lines the keypoint is), the pass is left
    /// uncorrected.
    fn refine(&self, h: [f32; 2], cos: f32) -> Option<Point2<f64>> {
        let c2 = cos * cos;
        // (line normal, line direction, pixel)
        let inliers: Vec<(Vector2<f64>, Vector2<f64>, Vector2<f64>)> = (0..self.len())
            .filter(|&i| {
                let dx = h[0] - self.px[i];
                let dy = h[1] - self.py[i];
                let dot = dx * self.vx[i] + dy * self.vy[i];
                dot > 0.0 && dot * dot > c2 * (dx * dx + dy * dy)
            })
            .map(|i| {
                let t = Vector2::new(self.vx[i] as f64, self.vy[i] as f64);
                let n = Vector2::new(t.y, -t.x);
                (n, t, Vector2::new(self.px[i] as f64, self.py[i] as f64))
            })
            .collect();
        let ones = vec![1.0; inliers.len()];
        let mut x = corrected_intersection(&inliers, &ones, 0.0)?;
        for _ in 0..REFINE_PASSES {
            let (angles, dist2): (Vec<f64>, Vec<f64>) = inliers
                .iter()
                .map(|(n, _, p)| {
                    let d = (x - p).norm().max(MIN_DISTANCE_PX);
                    ((n.dot(&(x - p))).abs() / d, d * d)
                })
                .unzip();
            let mut sorted = angles.clone();
            let mid = sorted.len() / 2;
            let spread = 1.4826 * *sorted.select_nth_unstable_by(mid, f64::total_cmp).1;
            // 1e-3 rad: a floor, so that exact vectors do not divide by zero.
            let cauchy = (3.0 * spread).max(1e-3);
            let robust: Vec<f64> = angles
                .iter()
                .map(|a| 1.0 / (1.0 + (a / cauchy).powi(2)))
                .collect();
            let weights: Vec<f64> = robust.iter().zip(&dist2).map(|(c, d2)| c / d2).collect();
            // The noise the weighted fit sees: the Cauchy weight and the inlier cone both
            // trim the tails, so the plain variance would over-correct.
            let s2 = robust
                .iter()
                .zip(&angles)
                .map(|(c, a)| c * a * a)
                .sum::<f64>()
                / robust.iter().sum::<f64>();
            let next = corrected_intersection(&inliers, &weights, s2)
                .or_else(|| corrected_intersection(&inliers, &weights, 0.0));
            let Some(next) = next else { break };
            let moved = (next - x).norm();
            x = next;
            if moved < 1e-4 {
                break;
            }
        }
        Some(Point2::new(x.x, x.y))
    }
}

/// At most this many passes of [`Lines::refine`]: the weights depend on the estimate, so
/// they are iterated; a far keypoint needs several to settle.
const REFINE_PASSES: usize = 10;

/// A pixel closer to the keypoint than this has no direction worth trusting more.
const MIN_DISTANCE_PX: f64 = 2.0;

/// The point `x` solving `sum w M_i (x - p_i) = 0` for lines through `p_i` with normal `n` and
/// direction `t`, where `M_i = n n^T - s2 (t t^T - n n^T)`: least squares with the expected
/// share of angular noise of variance `s2` taken out of each line (`s2 = 0`: plain weighted
/// least squares). `None` when the system is not clearly positive definite: its smaller
/// eigenvalue must keep a quarter of what it was before the correction, else the lines do
/// not fix the point (near parallel) or the correction would be larger than the signal.
fn corrected_intersection(
    lines: &[(Vector2<f64>, Vector2<f64>, Vector2<f64>)],
    weights: &[f64],
    s2: f64,
) -> Option<Vector2<f64>> {
    let (mut plain, mut a, mut b) = (
        Matrix2::<f64>::zeros(),
        Matrix2::<f64>::zeros(),
        Vector2::<f64>::zeros(),
    );
    for ((n, t, p), w) in lines.iter().zip(weights) {
        let nn = n * n.transpose();
        let m = nn - s2 * (t * t.transpose() - nn);
        plain += *w * nn;
        a += *w * m;
        b += *w * m * p;
    }
    let smallest = |m: &Matrix2<f64>| m.symmetric_eigenvalues().min();
    let floor = smallest(&plain);
    // A NaN matrix cannot pass: `max` and the eigenvalues' `min` would hide it.
    let finite = plain.iter().chain(a.iter()).all(|v| v.is_finite());
    let well_posed = finite && floor > 1e-9 * plain.trace().max(1e-300);
    let still_positive = s2 == 0.0 || smallest(&a) > 0.25 * floor;
    if !(well_posed && still_positive) {
        return None;
    }
    let x = a.lu().solve(&b)?;
    x.iter().all(|v| v.is_finite()).then_some(x)
}

fn vote_one(
    pixels: &[[f32; 2]],
    vectors: &[[f32; 2]],
    cfg: &VoteConfig,
    k: u64,
) -> Option<VotedKeypoint> {
    let lines = Lines::new(pixels, vectors);
    let n = lines.len();
    if n < cfg.min_foreground.max(2) {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(
        cfg.seed ^ (k.wrapping_add(1)).wrapping_mul(0x9E37_79B9_7F4A_7C15),
    );
    let mut hyps: Vec<([f32; 2], usize)> = Vec::new();
    let mut best: Option<([f32; 2], usize)> = None;
    for _ in 0..cfg.max_rounds {
        let mut drawn = 0;
        // Bounded tries, so that an all-parallel field ends instead of spinning.
        for _ in 0..cfg.hypotheses_per_round * 4 {
            if drawn == cfg.hypotheses_per_round {
                break;
            }
            let i = rng.gen_range(0..n);
            let j = rng.gen_range(0..n);
            if i == j {
                continue;
            }
            if let Some(h) = lines.intersect(i, j) {
                drawn += 1;
                let c = lines.count_inliers(h, cfg.inlier_cos);
                hyps.push((h, c));
                if best.is_none_or(|b| c > b.1) {
                    best = Some((h, c));
                }
            }
        }
        let Some((_, c)) = best else { break };
        let r = c as f64 / n as f64;
        let confidence = 1.0 - (1.0 - r * r).powi(hyps.len() as i32);
        if confidence > cfg.confidence || drawn == 0 {
            break;
        }
    }
    let (h, c) = best?;
    // A hypothesis that no two pixels point at is no vote (a field pointing away from every
    // meeting point, say): a keypoint there would be an arbitrary point with an infinite
    // spread, which weighted PnP turns into NaN.
    if c < 2 {
        return None;
    }
    let location = lines
        .refine(h, cfg.inlier_cos)
        .unwrap_or(Point2::new(h[0] as f64, h[1] as f64));
    Some(VotedKeypoint {
        location,
        inlier_ratio: c as f64 / n as f64,
        covariance: hypothesis_covariance(&hyps, &location, n),
        hypotheses: hyps.len(),
    })
}

/// Weighted covariance of the hypotheses around `mean`, each weighted by its inlier ratio.
fn hypothesis_covariance(hyps: &[([f32; 2], usize)], mean: &Point2<f64>, n: usize) -> Matrix2<f64> {
    let mut cov = Matrix2::zeros();
    let mut wsum = 0.0;
    for (h, c) in hyps {
        let w = *c as f64 / n as f64;
        let d = Vector2::new(h[0] as f64 - mean.x, h[1] as f64 - mean.y);
        cov += w * d * d.transpose();
        wsum += w;
    }
    if wsum > 0.0 {
        cov / wsum
    } else {
        Matrix2::identity() * f64::INFINITY
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Settings that could not vote, or could vote without end, are refused by the check and
    /// vote for nothing; the defaults vote.
    #[test]
    fn settings_that_cannot_vote_vote_for_nothing() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let field = synthetic_field(&mut rng, &[[320.0, 240.0]]);
        let d = VoteConfig::default;
        assert_eq!(d().check(), Ok(()));
        assert!(vote_keypoints(&field, &d())[0].is_some());
        let bad = [
            // First: without the check it votes (to max_rounds), the failure to see.
            VoteConfig {
                confidence: 1.5,
                ..d()
            },
            VoteConfig {
                max_rounds: usize::MAX,
                confidence: 1.0,
                ..d()
            },
            VoteConfig {
                hypotheses_per_round: usize::MAX / 2,
                ..d()
            },
            VoteConfig {
                hypotheses_per_round: 0,
                ..d()
            },
            VoteConfig {
                inlier_cos: f32::NAN,
                ..d()
            },
        ];
        for cfg in bad {
            assert!(cfg.check().is_err(), "{cfg:?}");
            assert_eq!(vote_keypoints(&field, &cfg), vec![None]);
        }
    }

    /// A random elliptical mask and exact unit vectors towards `kps`.
    fn synthetic_field(rng: &mut ChaCha8Rng, kps: &[[f32; 2]]) -> VectorField {
        let (cx, cy) = (rng.gen_range(150.0..490.0), rng.gen_range(120.0..360.0));
        let (ax, ay) = (rng.gen_range(15.0..80.0), rng.gen_range(15.0..80.0));
        let mut pixels = vec![];
        for j in 0..480 {
            for i in 0..640 {
                let (x, y) = (i as f32 + 0.5, j as f32 + 0.5);
                if ((x - cx) / ax).powi(2) + ((y - cy) / ay).powi(2) < 1.0 {
                    pixels.push([x, y]);
                }
            }
        }
        let mut vectors = vec![];
        for k in kps {
            for p in &pixels {
                let (dx, dy) = (k[0] - p[0], k[1] - p[1]);
                let n = (dx * dx + dy * dy).sqrt().max(1e-3);
                vectors.push([dx / n, dy / n]);
            }
        }
        VectorField {
            pixels,
            vectors,
            keypoints: kps.len(),
        }
    }

    #[test]
    fn consistency_counts_vectors_that_point_towards_the_keypoints() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let kps = [[300.0f32, 200.0], [100.0, 50.0]];
        let truth: Vec<Point2<f64>> = kps
            .iter()
            .map(|k| Point2::new(k[0] as f64, k[1] as f64))
            .collect();
        let mut field = synthetic_field(&mut rng, &kps);
        assert_eq!(field.consistency(&truth), Some(1.0));
        // Flip the second keypoint's vectors: the same lines, half the pairs now point away.
        let n = field.pixels.len();
        for v in &mut field.vectors[n..] {
            *v = [-v[0], -v[1]];
        }
        let c = field.consistency(&truth).unwrap();
        assert!((c - 0.5).abs() < 1e-3, "{c}");
        assert_eq!(field.consistency(&truth[..1]), None);
        assert_eq!(VectorField::default().consistency(&[]), None);
        // Exact vectors are all within 10 degrees; turning the first keypoint's by 15 degrees
        // (and with the second flipped) leaves none within 10, and all within 20 for the first.
        let mut field = synthetic_field(&mut rng, &kps);
        assert_eq!(field.share_within(&truth, 10.0), Some(1.0));
        let (c, s) = (15f32.to_radians().cos(), 15f32.to_radians().sin());
        let m = field.pixels.len();
        for v in &mut field.vectors[..m] {
            *v = [c * v[0] - s * v[1], s * v[0] + c * v[1]];
        }
        for v in &mut field.vectors[m..] {
            *v = [-v[0], -v[1]];
        }
        assert_eq!(field.share_within(&truth, 10.0), Some(0.0));
        let w20 = field.share_within(&truth, 20.0).unwrap();
        assert!((w20 - 0.5).abs() < 1e-9, "{w20}");
    }

    fn random_keypoints(rng: &mut ChaCha8Rng) -> Vec<[f32; 2]> {
        // Inside the image, and well outside it (where occluded or cut-off keypoints land).
        (0..9)
            .map(|i| {
                if i % 3 == 2 {
                    [rng.gen_range(-150.0..800.0), rng.gen_range(-150.0..-20.0)]
                } else {
                    [rng.gen_range(100.0..540.0), rng.gen_range(80.0..400.0)]
                }
            })
            .collect()
    }

    fn error(v: &VotedKeypoint, k: &[f32; 2]) -> f64 {
        ((v.location.x - k[0] as f64).powi(2) + (v.location.y - k[1] as f64).powi(2)).sqrt()
    }

    #[test]
    fn exact_fields_vote_each_keypoint_within_0_05_px() {
        let mut rng = ChaCha8Rng::seed_from_u64(10);
        for trial in 0..10 {
            let kps = random_keypoints(&mut rng);
            let field = synthetic_field(&mut rng, &kps);
            let cfg = VoteConfig {
                seed: trial,
                ..Default::default()
            };
            for (v, k) in vote_keypoints(&field, &cfg).iter().zip(&kps) {
                let v = v.as_ref().expect("keypoint found");
                assert!(error(v, k) < 0.05, "error {} at {:?}", error(v, k), k);
                assert!(v.inlier_ratio > 0.99);
            }
        }
    }

    #[test]
    fn thirty_percent_random_vectors_still_vote_within_0_5_px() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for trial in 0..10 {
            let kps = random_keypoints(&mut rng);
            let mut field = synthetic_field(&mut rng, &kps);
            for v in field.vectors.iter_mut() {
                if rng.gen_bool(0.3) {
                    let a: f32 = rng.gen_range(0.0..std::f32::consts::TAU);
                    *v = [a.cos(), a.sin()];
                }
            }
            let cfg = VoteConfig {
                seed: trial,
                ..Default::default()
            };
            for (v, k) in vote_keypoints(&field, &cfg).iter().zip(&kps) {
                let v = v.as_ref().expect("keypoint found");
                assert!(error(v, k) < 0.5, "error {} at {:?}", error(v, k), k);
            }
        }
    }

    #[test]
    fn covariance_grows_with_noise() {
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let kps = random_keypoints(&mut rng);
        let clean = synthetic_field(&mut rng, &kps);
        let mut noisy = clean.clone();
        for v in noisy.vectors.iter_mut() {
            let a = v[1].atan2(v[0]) + rng.gen_range(-0.05..0.05);
            *v = [a.cos(), a.sin()];
        }
        let cfg = VoteConfig::default();
        let (a, b) = (vote_keypoints(&clean, &cfg), vote_keypoints(&noisy, &cfg));
        for (a, b) in a.iter().zip(&b) {
            let (a, b) = (a.as_ref().unwrap(), b.as_ref().unwrap());
            assert!(b.covariance.trace() > a.covariance.trace());
        }
    }

    #[test]
    fn voting_is_deterministic_for_a_seed() {
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        let kps = random_keypoints(&mut rng);
        let mut field = synthetic_field(&mut rng, &kps);
        for v in field.vectors.iter_mut().step_by(3) {
            *v = [v[1], -v[0]];
        }
        let cfg = VoteConfig {
            seed: 5,
            ..Default::default()
        };
        let single = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let a = single.install(|| vote_keypoints(&field, &cfg));
        let b = vote_keypoints(&field, &cfg);
        assert_eq!(a, b);
    }

    #[test]
    fn degenerate_fields_give_no_keypoint_instead_of_a_panic() {
        // Fewer than 5 pixels.
        let few = VectorField {
            pixels: vec![[1.5, 1.5]; 4],
            vectors: vec![[1.0, 0.0]; 4],
            keypoints: 1,
        };
        assert_eq!(vote_keypoints(&few, &VoteConfig::default()), vec![None]);
        // Empty segmentation.
        let empty = VectorField {
            pixels: vec![],
            vectors: vec![],
            keypoints: 9,
        };
        assert!(vote_keypoints(&empty, &VoteConfig::default())
            .iter()
            .all(|v| v.is_none()));
        // All lines parallel: no intersection exists.
        let parallel = VectorField {
            pixels: (0..100)
                .map(|i| [i as f32 + 0.5, (i * 7 % 50) as f32 + 0.5])
                .collect(),
            vectors: vec![[0.6, 0.8]; 100],
            keypoints: 1,
        };
        assert_eq!(
            vote_keypoints(&parallel, &VoteConfig::default()),
            vec![None]
        );
        // NaN and zero vectors are ignored; with all of them bad there is no keypoint.
        let mut rng = ChaCha8Rng::seed_from_u64(14);
        let kps = vec![[300.0, 200.0]];
        let mut field = synthetic_field(&mut rng, &kps);
        let n = field.vectors.len();
        for (i, v) in field.vectors.iter_mut().enumerate() {
            if i % 2 == 0 {
                *v = [f32::NAN, 0.0];
            } else if i % 3 == 0 {
                *v = [0.0, 0.0];
            }
        }
        let v = vote_keypoints(&field, &VoteConfig::default())[0]
            .clone()
            .unwrap();
        assert!(error(&v, &kps[0]) < 0.05);
        field.vectors = vec![[f32::NAN, f32::INFINITY]; n];
        assert_eq!(vote_keypoints(&field, &VoteConfig::default()), vec![None]);
        // Every vector pointing away from where the lines meet (a sign-flipped field): no two
        // pixels agree on any point, so there is no keypoint rather than an arbitrary one.
        let mut flipped = synthetic_field(&mut rng, &kps);
        for v in flipped.vectors.iter_mut() {
            *v = [-v[0], -v[1]];
        }
        assert_eq!(vote_keypoints(&flipped, &VoteConfig::default()), vec![None]);
        // A field whose sizes do not match is rejected, not indexed out of bounds.
        let bad = VectorField {
            pixels: vec![[0.5, 0.5]; 10],
            vectors: vec![[1.0, 0.0]; 7],
            keypoints: 1,
        };
        assert_eq!(vote_keypoints(&bad, &VoteConfig::default()), vec![None]);
    }

    #[test]
    fn from_dense_uses_pixel_centres_and_channel_order() {
        let (w, h) = (4, 3);
        let mut mask = vec![false; w * h];
        mask[w + 2] = true; // column 2, row 1
        let mut field = vec![0.0f32; 2 * 2 * w * h];
        field[w + 2] = 0.25; // keypoint 0, x
        field[w * h + w + 2] = 0.5; // keypoint 0, y
        field[3 * w * h + w + 2] = -1.0; // keypoint 1, y
        let vf = VectorField::from_dense(&mask, &field, w, h, 2).unwrap();
        assert_eq!(vf.pixels, vec![[2.5, 1.5]]);
        assert_eq!(vf.vectors_of(0), &[[0.25, 0.5]]);
        assert_eq!(vf.vectors_of(1), &[[0.0, -1.0]]);
        assert!(VectorField::from_dense(&mask, &field[1..], w, h, 2).is_err());
    }

    /// A disc of pixels of radius 20 whose vectors point at `(distance, 0)` with Gaussian
    /// angular noise of `sigma_deg`, as an occluded keypoint's visible voters do.
    fn one_sided_field(rng: &mut ChaCha8Rng, distance: f64, sigma_deg: f64) -> VectorField {
        let mut pixels = vec![];
        for y in -20..=20 {
            for x in -20..=20 {
                if x * x + y * y <= 400 {
                    pixels.push([x as f32 + 0.5, y as f32 + 0.5]);
                }
            }
        }
        let vectors = pixels
            .iter()
            .map(|p| {
                let a = (-p[1] as f64).atan2(distance - p[0] as f64);
                // Box-Muller
                let (u1, u2): (f64, f64) = (rng.gen_range(1e-12..1.0), rng.gen());
                let g = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
                let a = a + g * sigma_deg.to_radians();
                [a.cos() as f32, a.sin() as f32]
            })
            .collect();
        VectorField {
            pixels,
            vectors,
            keypoints: 1,
        }
    }

    #[test]
    fn a_keypoint_outside_its_voters_is_not_pulled_toward_them() {
        // Plain least squares (what clean-pvnet does) lands 2.4 px short at 60 px with 2
        // degrees of noise, and 12.7 px short with 5 degrees; 10 px short at 100 px.
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for (distance, sigma, bound) in [(60.0, 2.0, 0.4), (60.0, 5.0, 1.0), (100.0, 2.0, 1.0)] {
            let trials = 30;
            let mut along = 0.0;
            let mut error = 0.0;
            for _ in 0..trials {
                let field = one_sided_field(&mut rng, distance, sigma);
                let k = vote_keypoints(&field, &VoteConfig::default())[0]
                    .clone()
                    .expect("voted");
                along += (k.location.x - distance) / trials as f64;
                error += (k.location - Point2::new(distance, 0.0)).norm() / trials as f64;
            }
            assert!(
                along.abs() < bound,
                "{distance} px away, {sigma} degrees: lands {along:+.2} px along the line on average"
            );
            // The variance is not traded for the bias: the error is no larger than the
            // bias was.
            assert!(
                error < 2.0 * bound,
                "{distance} px, {sigma} degrees: mean error {error:.2} px"
            );
        }
    }
}
