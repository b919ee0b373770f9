//! Where one training step's time goes: forward, the three losses, backward and Adam, at batch
//! 8 on 128x128 synthetic tensors, mean of 8 steps after 4. A profiling aid for the bf16 work
//! (`dpvl bench train` gives the whole step against PyTorch):
//!
//! ```text
//! cargo run --release -p dpvl-net --example step_phases -- bf16   # or fp32
//! ```

use dpvl_net::adam::Adam;
use dpvl_net::loss::{proxy_voting_loss, segmentation_loss, vector_loss};
use dpvl_net::precision::Precision;
use dpvl_net::train::Model;
use std::time::Instant;
use tch::{Device, Kind, Tensor};

fn main() {
    let precision = match std::env::args().nth(1).as_deref() {
        Some("fp32") => Precision::Fp32,
        _ => Precision::Bf16,
    };
    let mut model = Model::new(Device::Cpu, 0);
    model.set_precision(precision, true);
    let params: Vec<Tensor> = model.parameters().into_iter().map(|(_, t)| t).collect();
    let mut adam = Adam::new(&params);
    let (b, h, w) = (8i64, 128i64, 128i64);
    let opts = (Kind::Float, Device::Cpu);
    let masks = Tensor::rand([b, h, w], opts).lt(0.3).to_kind(Kind::Float);
    let images = Tensor::rand([b, 3, h, w], opts);
    let targets = Tensor::randn([b, 18, h, w], opts) * masks.unsqueeze(1);
    let keypoints = Tensor::rand([b, 9, 2], opts) * 128.0;
    let mut totals = [0f64; 4];
    let (warmup, steps) = (4, 8);
    for i in 0..warmup + steps {
        for p in &params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
        let t0 = Instant::now();
        let out = model.net.forward_t(&images, true).expect("valid input");
        let t1 = Instant::now();
        let (pv, _) = proxy_voting_loss(&out.vectors, &keypoints, &masks);
        let loss = segmentation_loss(&out.segmentation, &masks)
            + vector_loss(&out.vectors, &targets, &masks)
            + pv * 1e-3;
        let _ = loss.double_value(&[]);
        let t2 = Instant::now();
        loss.backward();
        let t3 = Instant::now();
        adam.step(&params, 1e-3);
        let t4 = Instant::now();
        if i >= warmup {
            for (s, d) in totals.iter_mut().zip([t1 - t0, t2 - t1, t3 - t2, t4 - t3]) {
                *s += d.as_secs_f64() * 1e3 / steps as f64;
            }
        }
    }
    let [f, l, bw, a] = totals;
    println!(
        "{precision}: forward {f:.0} ms, losses {l:.0} ms, backward {bw:.0} ms, Adam {a:.0} ms; step {:.0} ms",
        f + l + bw + a
    );
}
