//! Adam (Kingma and Ba), written out so that its moments live in plain tensors that a
//! checkpoint saves and restores exactly (tch's optimiser hides its state), and PVNet's
//! learning-rate schedule: x0.85 every 5 epochs down to 1e-5 (the paper's).

use tch::Tensor;

pub struct Adam {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Updates taken so far (for the bias corrections).
    pub t: i64,
    /// First and second moments, one per parameter, in the parameters' order.
    pub m: Vec<Tensor>,
    pub v: Vec<Tensor>,
}

impl Adam {
    pub fn new(params: &[Tensor]) -> Adam {
        Adam {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            t: 0,
            m: params.iter().map(|p| p.zeros_like()).collect(),
            v: params.iter().map(|p| p.zeros_like()).collect(),
        }
    }

    /// One update of every parameter that has a gradient.
    pub fn step(&mut self, params: &[Tensor], lr: f64) {
        self.t += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let c1 = 1.0 - b1.powi(self.t as i32);
        let c2 = 1.0 - b2.powi(self.t as i32);
        tch::no_grad(|| {
            for ((p, m), v) in params.iter().zip(&mut self.m).zip(&mut self.v) {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let _ = m.g_mul_scalar_(b1).g_add_(&(&g * (1.0 - b1)));
                let _ = v.g_mul_scalar_(b2).g_add_(&(g.square() * (1.0 - b2)));
                let update = (&*m / c1) / ((&*v / c2).sqrt() + self.eps) * lr;
                let mut p = p.shallow_clone();
                let _ = p.g_sub_(&update);
            }
        });
    }
}

/// PVNet's schedule as the paper uses it: `lr0 * decay^(epoch / every)`, at least `min`.
pub fn learning_rate(lr0: f64, decay: f64, every_epochs: usize, min: f64, epoch: usize) -> f64 {
    (lr0 * decay.powi((epoch / every_epochs.max(1)) as i32)).max(min)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn adam_minimises_a_quadratic() {
        let x = Tensor::from_slice(&[3.0f64, -2.0]).set_requires_grad(true);
        let mut opt = Adam::new(std::slice::from_ref(&x));
        for _ in 0..2000 {
            let _ = x.shallow_clone().grad().defined().then(|| x.grad().zero_());
            let loss = (&x - Tensor::from_slice(&[1.0f64, 0.5]))
                .square()
                .sum(Kind::Double);
            loss.backward();
            opt.step(std::slice::from_ref(&x), 0.01);
        }
        let v = Vec::<f64>::try_from(&x).unwrap();
        assert!(
            (v[0] - 1.0).abs() < 1e-3 && (v[1] - 0.5).abs() < 1e-3,
            "{v:?}"
        );
        let _ = Device::Cpu;
    }

    #[test]
    fn the_schedule_decays_every_five_epochs_to_a_floor() {
        assert_eq!(learning_rate(1e-3, 0.85, 5, 1e-5, 0), 1e-3);
        assert_eq!(learning_rate(1e-3, 0.85, 5, 1e-5, 4), 1e-3);
        assert!((learning_rate(1e-3, 0.85, 5, 1e-5, 5) - 0.85e-3).abs() < 1e-15);
        assert_eq!(learning_rate(1e-3, 0.85, 5, 1e-5, 10_000), 1e-5);
    }
}
