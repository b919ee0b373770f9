//! Adam (Kingma and Ba), written out so that its moments live in plain tensors that a
//! checkpoint saves and restores exactly (tch's optimiser hides its state), and PVNet's
//! learning-rate schedules: PVNet's x0.85 every 5 epochs down to 1e-5 (the paper's), and a
//! cosine decay over a known number of steps, for runs whose budget is steps rather than the
//! paper's hundreds of epochs.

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

    /// One update of every parameter that has a gradient, with libtorch's fused Adam kernel
    /// (`torch.optim.Adam(fused=True)`): one pass over each parameter. The dozen separate tensor
    /// operations it replaces took about 250 ms per step on ResNet18's 13M parameters on a
    /// 2-core CPU, as long as the forward pass.
    pub fn step(&mut self, params: &[Tensor], lr: f64) {
        self.t += 1;
        let grads: Vec<Tensor> = params.iter().map(|p| p.grad()).collect();
        let mut ptrs: [Vec<*mut std::ffi::c_void>; 4] = Default::default();
        for (i, g) in grads.iter().enumerate() {
            if !g.defined() {
                continue;
            }
            for (list, t) in ptrs.iter_mut().zip([&params[i], g, &self.m[i], &self.v[i]]) {
                list.push(t.as_ptr() as *mut std::ffi::c_void);
            }
        }
        let mut error = [0u8; 512];
        // SAFETY: the four lists hold live tensors of equal length; the kernel updates the
        // parameters and moments in place, as the loop it replaces did.
        let status = unsafe {
            dpvl_fused_adam(
                ptrs[0].as_mut_ptr(),
                ptrs[1].as_mut_ptr(),
                ptrs[2].as_mut_ptr(),
                ptrs[3].as_mut_ptr(),
                ptrs[0].len() as i32,
                self.t as f64,
                lr,
                self.beta1,
                self.beta2,
                self.eps,
                error.as_mut_ptr() as *mut std::ffi::c_char,
                error.len() as i32,
            )
        };
        if status != 0 {
            // Only a programming error gets here (mismatched shapes or dtypes between a
            // parameter and its moments): say what libtorch said.
            panic!(
                "Adam's fused kernel failed: {}",
                crate::precision::shim_error(&error)
            );
        }
    }
}

extern "C" {
    fn dpvl_fused_adam(
        params: *mut *mut std::ffi::c_void,
        grads: *mut *mut std::ffi::c_void,
        exp_avgs: *mut *mut std::ffi::c_void,
        exp_avg_sqs: *mut *mut std::ffi::c_void,
        n: i32,
        step: f64,
        lr: f64,
        beta1: f64,
        beta2: f64,
        eps: f64,
        error: *mut std::ffi::c_char,
        error_len: i32,
    ) -> i32;
}

/// PVNet's schedule as the paper uses it: `lr0 * decay^(epoch / every)`, at least `min`.
pub fn learning_rate(lr0: f64, decay: f64, every_epochs: usize, min: f64, epoch: usize) -> f64 {
    (lr0 * decay.powi((epoch / every_epochs.max(1)) as i32)).max(min)
}

/// A cosine decay from `lr0` at step 0 to `min` at step `steps`, then `min` (Loshchilov and
/// Hutter's SGDR without restarts). PVNet's epoch decay assumes 240 epochs; a run of a few
/// thousand steps stops with the rate still near `lr0`, and on this project's runs a second,
/// lower-rate run took the held-out vector loss down at once (docs/EXPERIMENTS.md, "a
/// learning-rate anneal"). This puts that anneal inside one run.
pub fn cosine_learning_rate(lr0: f64, min: f64, steps: usize, step: usize) -> f64 {
    if step >= steps {
        return min;
    }
    let t = step as f64 / steps as f64;
    min + (lr0 - min) * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
}

/// A linear warm-up over the first `warmup` steps (Goyal et al.'s remedy for the larger
/// learning rate a larger batch takes): `lr * (step + 1) / warmup`, then `lr`.
pub fn warmed_up(lr: f64, step: usize, warmup: usize) -> f64 {
    if step < warmup {
        lr * (step + 1) as f64 / warmup as f64
    } else {
        lr
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn the_cosine_schedule_falls_from_the_rate_to_the_floor() {
        let (lr0, min, n) = (1e-3, 1e-5, 100);
        assert_eq!(cosine_learning_rate(lr0, min, n, 0), lr0);
        assert!((cosine_learning_rate(lr0, min, n, 50) - (lr0 + min) / 2.0).abs() < 1e-15);
        assert_eq!(cosine_learning_rate(lr0, min, n, 100), min);
        assert_eq!(cosine_learning_rate(lr0, min, n, 1000), min);
        let lrs: Vec<f64> = (0..=n)
            .map(|s| cosine_learning_rate(lr0, min, n, s))
            .collect();
        assert!(lrs.windows(2).all(|w| w[1] < w[0]), "{lrs:?}");
        // Symmetric about the middle: as far below lr0 at step k as above min at n - k.
        for k in 0..=n {
            let (a, b) = (lrs[k], lrs[n - k]);
            assert!((lr0 - a - (b - min)).abs() < 1e-15, "step {k}: {a} {b}");
        }
    }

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

    /// The fused kernel computes Adam as written in the paper (Kingma and Ba, Algorithm 1),
    /// step by step, on parameters of both memory layouts.
    #[test]
    fn the_fused_step_is_adam() {
        let opts = (Kind::Float, Device::Cpu);
        let p = Tensor::randn([4, 3, 2, 2], opts);
        let cl = p.permute([0, 2, 3, 1]).contiguous().permute([0, 3, 1, 2]);
        let params = [p.copy().set_requires_grad(true), cl.set_requires_grad(true)];
        let mut opt = Adam::new(&params);
        let (mut m, mut v) = (p.zeros_like(), p.zeros_like());
        let mut want = p.copy();
        for t in 1..=5 {
            let g = Tensor::randn([4, 3, 2, 2], opts);
            for q in &params {
                let mut grad = q.grad();
                if grad.defined() {
                    let _ = grad.zero_();
                }
                (q * &g).sum(Kind::Float).backward();
            }
            opt.step(&params, 0.01);
            m = &m * 0.9 + &g * 0.1;
            v = &v * 0.999 + g.square() * 0.001;
            let m_hat = &m / (1.0 - 0.9f64.powi(t));
            let v_hat = &v / (1.0 - 0.999f64.powi(t));
            want -= m_hat / (v_hat.sqrt() + 1e-8) * 0.01;
            for q in &params {
                let err = (q.detach() - &want).abs().max().double_value(&[]);
                assert!(err < 1e-6, "step {t}: {err}");
            }
        }
        assert_eq!(opt.t, 5);
    }

    #[test]
    fn the_schedule_decays_every_five_epochs_to_a_floor() {
        assert_eq!(learning_rate(1e-3, 0.85, 5, 1e-5, 0), 1e-3);
        assert_eq!(learning_rate(1e-3, 0.85, 5, 1e-5, 4), 1e-3);
        assert!((learning_rate(1e-3, 0.85, 5, 1e-5, 5) - 0.85e-3).abs() < 1e-15);
        assert_eq!(learning_rate(1e-3, 0.85, 5, 1e-5, 10_000), 1e-5);
        assert_eq!(warmed_up(1e-3, 0, 0), 1e-3);
        assert!((warmed_up(1e-3, 0, 4) - 0.25e-3).abs() < 1e-18);
        assert!((warmed_up(1e-3, 2, 4) - 0.75e-3).abs() < 1e-18);
        assert_eq!(warmed_up(1e-3, 3, 4), 1e-3);
        assert_eq!(warmed_up(1e-3, 400, 4), 1e-3);
    }
}
