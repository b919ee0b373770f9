//! The network against PyTorch's: dpvl's weights, loaded by name into the reference network
//! of `bench/pvnet_torch.py`, must give the same outputs in eval and in train mode (batch
//! norm on batch statistics), the same loss, the same gradient for every parameter and the
//! same BN running statistics after one training step's forward pass. Shapes and parameter
//! counts cannot see a wrong dilation, stride, activation or skip connection; this can.
//!
//! PyTorch's side is `bench/torch_parity.py`, run from the project's `.venv` (which
//! `scripts/setup.sh` makes, and which the network links against anyway).

use dpvl_net::precision::Precision;
use dpvl_net::samples::Batch;
use dpvl_net::train::{losses, Model};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::PathBuf;
use tch::{Device, Kind, Tensor};

fn uniform(rng: &mut ChaCha8Rng, shape: &[i64], lo: f32, hi: f32) -> Tensor {
    let n: i64 = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.gen_range(lo..hi)).collect();
    Tensor::from_slice(&v).view(shape)
}

/// Batch norm away from its initial state (scale 1, shift 0, statistics 0 and 1), where a
/// missing or misplaced BN would change nothing in eval mode.
fn perturb_batch_norms(model: &Model, rng: &mut ChaCha8Rng) {
    let vars = model.variables();
    let is_bn = |name: &str| {
        let prefix = name.rsplit_once('.').map_or("", |p| p.0);
        vars.iter()
            .any(|(n, _)| n == &format!("{prefix}.running_mean"))
    };
    tch::no_grad(|| {
        for (name, var) in &vars {
            let range = if name.ends_with("running_mean")
                || (is_bn(name) && name.ends_with(".bias"))
            {
                (-0.2, 0.2)
            } else if name.ends_with("running_var") || (is_bn(name) && name.ends_with(".weight")) {
                (0.6, 1.5)
            } else {
                continue;
            };
            let t = uniform(rng, &var.size(), range.0, range.1);
            var.shallow_clone().copy_(&t);
        }
    });
}

/// An input batch with an elliptic object, random keypoints and random target vectors,
/// 64x48 so that a transposed height and width would show.
fn batch(rng: &mut ChaCha8Rng) -> Batch {
    let (b, h, w) = (2i64, 48i64, 64i64);
    let images = uniform(rng, &[b, 3, h, w], 0.0, 1.0);
    let mask: Vec<f32> = (0..b * h * w)
        .map(|i| {
            let (x, y) = ((i % w) as f32 + 0.5, ((i / w) % h) as f32 + 0.5);
            let e = ((x - 30.0) / 18.0).powi(2) + ((y - 26.0) / 12.0).powi(2);
            (e < 1.0) as u8 as f32
        })
        .collect();
    let keypoints = uniform(rng, &[b, 9, 2], 0.0, 1.0) * Tensor::from_slice(&[w as f32, h as f32]);
    Batch {
        images,
        masks: Tensor::from_slice(&mask).view([b, h, w]),
        vectors: uniform(rng, &[b, 18, h, w], -1.0, 1.0),
        keypoints,
        full_masks: None,
    }
}

#[test]
fn outputs_loss_gradients_and_statistics_match_pytorch() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let python = root.join(".venv/bin/python");
    assert!(
        python.is_file(),
        "{} is missing: run scripts/setup.sh",
        python.display()
    );
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    let mut model = Model::new(Device::Cpu, 11);
    model.set_precision(Precision::Fp32, false);
    perturb_batch_norms(&model, &mut rng);
    let b = batch(&mut rng);
    let lambda = 0.5;

    let mut named: Vec<(String, Tensor)> = model
        .variables()
        .into_iter()
        .map(|(n, t)| (format!("model.{n}"), t.copy()))
        .collect();
    let eval = tch::no_grad(|| model.net.forward_t(&b.images, false)).unwrap();
    let (loss, _) = losses(&model.net, &b, lambda, true).unwrap();
    loss.backward();
    for (n, p) in model.parameters() {
        named.push((format!("grad.{n}"), p.grad().copy()));
    }
    for (n, v) in model.variables() {
        if n.ends_with("running_mean") || n.ends_with("running_var") {
            named.push((format!("after.{n}"), v.copy()));
        }
    }
    // The train-mode outputs again (the weights are unchanged: no optimiser step): the
    // forward pass above updated the BN statistics, which train mode does not read.
    let train = tch::no_grad(|| model.net.forward_t(&b.images, true)).unwrap();
    named.extend([
        ("input".to_string(), b.images.shallow_clone()),
        ("masks".into(), b.masks.shallow_clone()),
        ("vectors".into(), b.vectors.shallow_clone()),
        ("keypoints".into(), b.keypoints.shallow_clone()),
        ("lambda".into(), Tensor::from_slice(&[lambda as f32])),
        ("eval.seg".into(), eval.segmentation),
        ("eval.vectors".into(), eval.vectors),
        ("train.seg".into(), train.segmentation),
        ("train.vectors".into(), train.vectors),
        (
            "loss".into(),
            loss.detach().to_kind(Kind::Float).reshape([1]),
        ),
    ]);
    let dir = std::env::temp_dir().join(format!("dpvl-parity-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("parity.safetensors");
    let dense: Vec<(String, Tensor)> = named
        .into_iter()
        .map(|(n, t)| (n, t.contiguous()))
        .collect();
    Tensor::write_safetensors(&dense, &file).unwrap();

    let out = std::process::Command::new(&python)
        .arg(root.join("bench/torch_parity.py"))
        .arg(&file)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    eprintln!("{r}");
    let get = |k: &str| {
        r[k].as_f64()
            .unwrap_or_else(|| panic!("{k} missing in {r}"))
    };
    // Relative to the largest value. Both sides run the same libtorch kernels in the same order
    // and agree bit for bit today; the bounds leave room for another kernel choice only.
    // A layer4 dilated by 2 instead of 4 gives 2e-3 in eval mode, a swapped skip 0.3.
    for k in [
        "eval.seg",
        "eval.vectors",
        "train.seg",
        "train.vectors",
        "loss",
        "statistic",
    ] {
        assert!(
            get(k) < 1e-5,
            "{k} differs from PyTorch's by {}: {r}",
            get(k)
        );
    }
    assert!(
        get("gradient") < 1e-4,
        "gradients differ from PyTorch's: {r}"
    );
    assert_eq!(get("gradients") as usize, model.parameters().len());
    assert_eq!(get("statistics") as usize, 2 * 25);
    std::fs::remove_dir_all(&dir).unwrap();
}
