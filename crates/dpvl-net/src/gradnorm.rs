//! GradNorm task balancing (paper Sec. 3.3, after Chen et al., "GradNorm", ICML 2018): the
//! segmentation and vector-field tasks get learnable weights w_i, renormalised to sum to the
//! number of tasks, that are moved so that the gradient norm of each weighted task loss at
//! the last shared layer, G_i = |d(w_i L_i)/dW|, approaches the common target
//! `mean(G) * r_i^alpha`, where r_i is the task's relative inverse training rate
//! `(L_i / L_i(0)) / mean_j(L_j / L_j(0))`.
//!
//! The weights are plain numbers, not tensors: G_i = w_i |dL_i/dW|, so the gradient of
//! GradNorm's loss `sum_i |G_i - target_i|` (targets held constant, as the GradNorm paper
//! prescribes) with respect to w_i is `sign(G_i - target_i) |dL_i/dW|` in closed form, with no
//! second-order backward pass. Their own Adam takes the separate optimiser step, and the
//! whole state is a few numbers that a checkpoint stores exactly.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use tch::Tensor;

/// The balancer's state: task weights, the first losses, and the weights' Adam moments.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct GradNorm {
    /// The asymmetry: how strongly slower tasks are pushed (the GradNorm paper's alpha).
    pub alpha: f64,
    /// The weights' learning rate.
    pub lr: f64,
    pub weights: Vec<f64>,
    /// L_i(0): each task's loss at the first step, the reference for training rates.
    pub initial_losses: Option<Vec<f64>>,
    m: Vec<f64>,
    v: Vec<f64>,
    t: i64,
}

/// What one balancing step saw, for the log.
#[derive(Clone, Debug, PartialEq)]
pub struct GradNormStep {
    /// The weights the step's losses were weighted with (before the update).
    pub weights: Vec<f64>,
    /// G_i: gradient norms of the weighted task losses at the shared layer.
    pub grad_norms: Vec<f64>,
    pub targets: Vec<f64>,
}

impl GradNorm {
    /// Checks a state read back from a checkpoint: one weight and one pair of moments per
    /// task, all finite, weights positive.
    pub fn validate(&self, tasks: usize) -> Result<(), String> {
        let lens = [self.weights.len(), self.m.len(), self.v.len()];
        if lens.iter().any(|&l| l != tasks) {
            return Err(format!(
                "GradNorm state has {lens:?} weights and moments, expected {tasks} of each"
            ));
        }
        if let Some(l) = &self.initial_losses {
            if l.len() != tasks || l.iter().any(|x| !x.is_finite()) {
                return Err(format!(
                    "GradNorm's first losses {l:?} are not {tasks} numbers"
                ));
            }
        }
        let numbers = self.weights.iter().chain(&self.m).chain(&self.v);
        if numbers.copied().any(|x| !x.is_finite()) || self.weights.iter().any(|&w| w <= 0.0) {
            return Err(format!(
                "GradNorm weights {:?} must be positive and finite",
                self.weights
            ));
        }
        Ok(())
    }

    /// `tasks` weights of 1 (they sum to the number of tasks).
    pub fn new(tasks: usize, alpha: f64, lr: f64) -> GradNorm {
        GradNorm {
            alpha,
            lr,
            weights: vec![1.0; tasks],
            initial_losses: None,
            m: vec![0.0; tasks],
            v: vec![0.0; tasks],
            t: 0,
        }
    }

    /// The weighted sum of the task losses, with the current weights: what the network
    /// minimises.
    pub fn weighted_total(&self, losses: &[Tensor]) -> Tensor {
        losses
            .iter()
            .zip(&self.weights)
            .map(|(l, w)| l * *w)
            .reduce(|a, b| a + b)
            .expect("at least one task")
    }

    /// One balancing step: takes the gradient norm of every task loss at `shared` (the last
    /// shared layer's weight; the graph is kept for the network's own backward pass), moves
    /// the weights towards their targets and renormalises them. Call it after
    /// [`weighted_total`](Self::weighted_total) and before or after the network's backward
    /// pass (it touches no parameter gradient).
    pub fn step(&mut self, losses: &[Tensor], shared: &Tensor) -> Result<GradNormStep> {
        let n = self.weights.len();
        if losses.len() != n {
            bail!("GradNorm balances {n} tasks, got {} losses", losses.len());
        }
        let values: Vec<f64> = losses.iter().map(|l| l.double_value(&[])).collect();
        if values.iter().any(|v| !v.is_finite()) {
            bail!("GradNorm got a non-finite task loss: {values:?}");
        }
        let raw_norms: Vec<f64> = losses
            .iter()
            .map(|l| -> Result<f64> {
                let g = Tensor::f_run_backward(&[l], &[shared], true, false)?;
                Ok(g[0].norm().double_value(&[]))
            })
            .collect::<Result<_>>()?;
        let initial = self.initial_losses.get_or_insert_with(|| values.clone());
        // A task that starts at 0 has nothing to learn: its rate is 1, neutral.
        let rates: Vec<f64> = values
            .iter()
            .zip(initial.iter())
            .map(|(l, l0)| if *l0 > 0.0 { l / l0 } else { 1.0 })
            .collect();
        let mean_rate = rates.iter().sum::<f64>() / n as f64;
        let grad_norms: Vec<f64> = raw_norms
            .iter()
            .zip(&self.weights)
            .map(|(g, w)| g * w)
            .collect();
        let mean_norm = grad_norms.iter().sum::<f64>() / n as f64;
        let targets: Vec<f64> = rates
            .iter()
            .map(|r| {
                let rel = if mean_rate > 0.0 { r / mean_rate } else { 1.0 };
                mean_norm * rel.powf(self.alpha)
            })
            .collect();
        let used = self.weights.clone();
        self.t += 1;
        let (b1, b2, eps): (f64, f64, f64) = (0.9, 0.999, 1e-8);
        let c1 = 1.0 - b1.powi(self.t as i32);
        let c2 = 1.0 - b2.powi(self.t as i32);
        for i in 0..n {
            let diff = grad_norms[i] - targets[i];
            let grad = if diff == 0.0 {
                0.0
            } else {
                diff.signum() * raw_norms[i]
            };
            self.m[i] = b1 * self.m[i] + (1.0 - b1) * grad;
            self.v[i] = b2 * self.v[i] + (1.0 - b2) * grad * grad;
            let step = self.lr * (self.m[i] / c1) / ((self.v[i] / c2).sqrt() + eps);
            // Weights stay positive: a task is never switched off or inverted.
            self.weights[i] = (self.weights[i] - step).max(1e-3);
        }
        let sum: f64 = self.weights.iter().sum();
        for w in &mut self.weights {
            *w *= n as f64 / sum;
        }
        Ok(GradNormStep {
            weights: used,
            grad_norms,
            targets,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use tch::Kind;

    /// Standard normal draws (Box-Muller) as a double tensor of the given shape.
    fn gaussian(rng: &mut ChaCha8Rng, shape: [i64; 2]) -> Tensor {
        let n = (shape[0] * shape[1]) as usize;
        let v: Vec<f64> = (0..n)
            .map(|_| {
                let (u, w): (f64, f64) = (1.0 - rng.gen::<f64>(), rng.gen());
                (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * w).cos()
            })
            .collect();
        Tensor::from_slice(&v).view(shape)
    }

    /// Two regression tasks on a shared linear layer whose losses differ in scale by ~100x.
    struct TwoTasks {
        x: Tensor,
        y: [Tensor; 2],
        shared: Tensor,
        heads: [Tensor; 2],
    }

    impl TwoTasks {
        fn new() -> TwoTasks {
            // A private generator: libtorch's global one is shared with the tests running
            // beside this one, which made the draws (and the 100x scale gap) vary run to run.
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            let mut randn = |shape: [i64; 2]| gaussian(&mut rng, shape);
            let x = randn([64, 8]);
            // Noisy targets: the losses level off above 0, as real ones do.
            let mut y = |scale: f64| (x.matmul(&randn([8, 1])) + randn([64, 1]) * 0.5) * scale;
            let y = [y(1.0), y(10.0)];
            let mut p = || (randn([8, 1]) * 0.3).set_requires_grad(true);
            let heads = [p(), p()];
            TwoTasks {
                shared: (randn([8, 8]) * 0.3).set_requires_grad(true),
                heads,
                x,
                y,
            }
        }

        fn losses(&self) -> Vec<Tensor> {
            let h = self.x.matmul(&self.shared);
            (0..2)
                .map(|i| {
                    (h.matmul(&self.heads[i]) - &self.y[i])
                        .square()
                        .mean(Kind::Double)
                })
                .collect()
        }

        fn params(&self) -> Vec<Tensor> {
            let mut p = vec![self.shared.shallow_clone()];
            p.extend(self.heads.iter().map(|h| h.shallow_clone()));
            p
        }
    }

    /// How far the gradient norms are from their targets, scale-free: the log of the ratio
    /// of the two norms against the log of the ratio of the two targets.
    fn log_gap(s: &GradNormStep) -> f64 {
        ((s.grad_norms[0] / s.grad_norms[1]).ln() - (s.targets[0] / s.targets[1]).ln()).abs()
    }

    #[test]
    fn a_corrupt_saved_state_is_refused() {
        let good = GradNorm::new(2, 1.5, 0.01);
        assert!(good.validate(2).is_ok());
        assert!(good.validate(3).is_err());
        let json = serde_json::to_value(&good).unwrap();
        let broken = |key: &str, v: serde_json::Value| {
            let mut j = json.clone();
            j[key] = v;
            serde_json::from_value::<GradNorm>(j).unwrap().validate(2)
        };
        assert!(broken("m", serde_json::json!([])).is_err());
        assert!(broken("weights", serde_json::json!([])).is_err());
        assert!(broken("weights", serde_json::json!([2.5, -0.5])).is_err());
        assert!(broken("initial_losses", serde_json::json!([1.0])).is_err());
    }

    /// With the network held still, the training rates are equal, so both targets are the mean
    /// norm: GradNorm must equalise the weighted gradient norms, which means weighting the
    /// task with the 100x larger loss far less, with the weights summing to 2 throughout.
    #[test]
    fn equalises_the_gradient_norms_of_two_tasks_whose_losses_differ_by_100x() {
        let t = TwoTasks::new();
        let l = t.losses();
        let ratio = l[1].double_value(&[]) / l[0].double_value(&[]);
        assert!(
            ratio > 50.0,
            "the tasks should differ in scale, got {ratio}"
        );
        let mut gn = GradNorm::new(2, 1.5, 0.01);
        let first = gn.step(&l, &t.shared).unwrap();
        let mut last = first.clone();
        for _ in 0..600 {
            last = gn.step(&t.losses(), &t.shared).unwrap();
            let sum: f64 = gn.weights.iter().sum();
            assert!((sum - 2.0).abs() < 1e-9, "weights sum to {sum}");
        }
        assert!(log_gap(&first) > 1.0, "{first:?}");
        assert!(
            log_gap(&last) < 0.1,
            "gap {} -> {}",
            log_gap(&first),
            log_gap(&last)
        );
        assert!(gn.weights[0] > 5.0 * gn.weights[1], "{:?}", gn.weights);
    }

    /// Trained jointly (the network by its Adam, the weights by theirs, as in `dpvl train`),
    /// the norms still approach their targets, which now follow the training rates.
    #[test]
    fn tracks_the_targets_while_the_network_trains() {
        let t = TwoTasks::new();
        let params = t.params();
        let mut adam = crate::adam::Adam::new(&params);
        let mut gn = GradNorm::new(2, 1.5, 0.01);
        let mut gaps = vec![];
        for _ in 0..300 {
            for p in &params {
                let mut g = p.grad();
                if g.defined() {
                    let _ = g.zero_();
                }
            }
            let l = t.losses();
            let total = gn.weighted_total(&l);
            let s = gn.step(&l, &t.shared).unwrap();
            total.backward();
            adam.step(&params, 0.003);
            assert!((gn.weights.iter().sum::<f64>() - 2.0).abs() < 1e-9);
            gaps.push(log_gap(&s));
        }
        let mean = |g: &[f64]| g.iter().sum::<f64>() / g.len() as f64;
        // Late in training the gap widens again (to ~0.6 here): the norms shrink 100x as the
        // network converges, and the weights' Adam, remembering larger gradients, slows down.
        let (early, middle) = (mean(&gaps[..10]), mean(&gaps[50..150]));
        assert!(middle < 0.3 * early, "gap {early} -> {middle}");
        let start = TwoTasks::new().losses()[1].double_value(&[]);
        let end = t.losses()[1].double_value(&[]);
        assert!(
            end < 0.5 * start,
            "the network should train: {start} -> {end}"
        );
    }

    #[test]
    fn rejects_a_wrong_task_count_and_non_finite_losses() {
        let w = Tensor::ones([2], (Kind::Double, tch::Device::Cpu)).set_requires_grad(true);
        let l = (&w * 2.0).sum(Kind::Double);
        let mut gn = GradNorm::new(2, 1.5, 0.01);
        assert!(gn.step(std::slice::from_ref(&l), &w).is_err());
        let nan = &l * f64::NAN;
        assert!(gn.step(&[l, nan], &w).is_err());
        assert_eq!(gn.weights, vec![1.0, 1.0]);
    }
}
