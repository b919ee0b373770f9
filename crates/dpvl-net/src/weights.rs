//! ImageNet weights for the backbone: torchvision's `resnet18` state dict, from a `.pth`
//! (torch.save) or `.safetensors` file. Keys are torchvision's (`layer1.0.conv1.weight`, ...)
//! or already prefixed with `resnet18_8s.`; torchvision's classifier (`fc.*`) does not fit
//! PVNet's fc conv and is skipped, as are BN batch counters.

use crate::train::Model;
use anyhow::{bail, Result};
use std::path::Path;
use tch::Tensor;

/// Copies every matching backbone tensor into `model`; returns how many were loaded.
pub fn load_backbone(model: &mut Model, path: &Path) -> Result<usize> {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    let tensors: Vec<(String, Tensor)> = match ext {
        "safetensors" => Tensor::read_safetensors(path),
        _ => Tensor::loadz_multi(path),
    }
    .map_err(|e| anyhow::anyhow!("{}: cannot read weights ({e})", path.display()))?;
    let vars = model.vs.variables();
    let mut loaded = 0;
    tch::no_grad(|| -> Result<()> {
        for (name, t) in &tensors {
            if name.ends_with("num_batches_tracked") || name.starts_with("fc.") {
                continue;
            }
            let ours = if name.starts_with("resnet18_8s.") {
                name.clone()
            } else {
                format!("resnet18_8s.{name}")
            };
            let Some(var) = vars.get(&ours) else { continue };
            if var.size() != t.size() {
                bail!(
                    "{}: {name} has shape {:?}, the network expects {:?}",
                    path.display(),
                    t.size(),
                    var.size()
                );
            }
            var.shallow_clone()
                .copy_(&t.to_kind(var.kind()).to_device(var.device()));
            loaded += 1;
        }
        Ok(())
    })?;
    if loaded == 0 {
        bail!(
            "{}: no tensor has a resnet18 name (conv1.weight, layer1.0.conv1.weight, ...)",
            path.display()
        );
    }
    Ok(loaded)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn torchvision_layout_weights_load_into_the_backbone() {
        let source = Model::new(Device::Cpu, 1);
        // A file in torchvision's layout: unprefixed names, its own fc, BN counters.
        let mut named: Vec<(String, Tensor)> = source
            .variables()
            .into_iter()
            .filter_map(|(n, t)| {
                n.strip_prefix("resnet18_8s.")
                    .filter(|k| !k.starts_with("fc."))
                    .map(|k| (k.to_string(), t.randn_like()))
            })
            .collect();
        named.push((
            "fc.weight".into(),
            Tensor::zeros([1000, 512], (Kind::Float, Device::Cpu)),
        ));
        named.push(("bn1.num_batches_tracked".into(), Tensor::from(7i64)));
        let dir = std::env::temp_dir().join(format!("dpvl-w-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("resnet18.safetensors");
        Tensor::write_safetensors(&named, &file).unwrap();
        let mut model = Model::new(Device::Cpu, 2);
        let n = load_backbone(&mut model, &file).unwrap();
        assert_eq!(n, named.len() - 2);
        let vars = model.vs.variables();
        for (k, t) in &named[..named.len() - 2] {
            assert!(vars[&format!("resnet18_8s.{k}")].equal(t), "{k} not loaded");
        }
        // The decoder keeps its own initialisation (a model built with the same seed).
        let same_seed = Model::new(Device::Cpu, 2);
        assert!(vars["conv8s.0.weight"].equal(&same_seed.vs.variables()["conv8s.0.weight"]));
        // A file with nothing useful, or no weights at all, is an error.
        Tensor::write_safetensors(
            &[(
                "something.else",
                Tensor::zeros([2], (Kind::Float, Device::Cpu)),
            )],
            &file,
        )
        .unwrap();
        assert!(load_backbone(&mut model, &file).is_err());
        std::fs::write(&file, b"garbage").unwrap();
        assert!(load_backbone(&mut model, &file).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
