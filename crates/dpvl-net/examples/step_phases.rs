use dpvl_net::adam::Adam;
use dpvl_net::precision::Precision;
use dpvl_net::samples::Batch;
use dpvl_net::train::{losses, Model};
use std::time::Instant;
use tch::{Device, Kind, Tensor};
fn main() {
    let prec = if std::env::args().nth(1).as_deref() == Some("fp32") {
        Precision::Fp32
    } else {
        Precision::Bf16
    };
    let mut model = Model::new(Device::Cpu, 0);
    model.set_precision(prec, true);
    let params: Vec<Tensor> = model.parameters().into_iter().map(|(_, t)| t).collect();
    let mut adam = Adam::new(&params);
    let (b, h, w) = (8i64, 128i64, 128i64);
    let opts = (Kind::Float, Device::Cpu);
    let masks = Tensor::rand([b, h, w], opts).lt(0.3).to_kind(Kind::Float);
    let data = Batch {
        images: Tensor::rand([b, 3, h, w], opts),
        vectors: Tensor::randn([b, 18, h, w], opts) * masks.unsqueeze(1),
        keypoints: Tensor::rand([b, 9, 2], opts) * 128.0,
        masks,
    };
    let mut acc = [0f64; 4];
    for i in 0..12 {
        for p in &params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
        let t0 = Instant::now();
        let out = model.net.forward_t(&data.images, true).unwrap();
        let t1 = Instant::now();
        let (loss, _) = losses(&model.net, &data, 1e-3, true).unwrap();
        let _ = out;
        let t2 = Instant::now();
        loss.backward();
        let t3 = Instant::now();
        adam.step(&params, 1e-3);
        let t4 = Instant::now();
        if i >= 4 {
            acc[0] += (t1 - t0).as_secs_f64();
            acc[1] += (t2 - t1).as_secs_f64();
            acc[2] += (t3 - t2).as_secs_f64();
            acc[3] += (t4 - t3).as_secs_f64();
        }
    }
    println!(
        "{prec}: forward {:.0} ms, forward+losses {:.0} ms, backward {:.0} ms, adam {:.0} ms",
        acc[0] / 8e-3,
        acc[1] / 8e-3,
        acc[2] / 8e-3,
        acc[3] / 8e-3
    );
}
