//! `dpvl train`: trains the network on BOP datasets, with a progress bar (losses, learning
//! rate, images per second, ETA), a CSV log and checkpoints in the run folder.

use crate::synth::object_id_from_path;
use anyhow::{bail, Context, Result};
use dpvl_data::bop::read_models_info;
use dpvl_data::{BopDataset, Mesh};
use dpvl_geometry::object_keypoints;
use dpvl_net::precision::{self, Precision, PrecisionChoice};
use dpvl_net::samples::{BatchSize, TrainingSet};
use dpvl_net::train::{train, ObjectSpec, RunOptions, TrainConfig};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::time::{Duration, Instant};
use tch::Device;

/// `HxW`, `random`, or `zoomN`: zoom-in windows (the default crop rule) at N x N.
pub fn parse_size(s: &str) -> Result<BatchSize> {
    if s == "random" {
        return Ok(BatchSize::Random);
    }
    if let Some(n) = s.strip_prefix("zoom") {
        let input: u32 = n
            .parse()
            .with_context(|| format!("--size '{s}': expected zoomN, e.g. zoom96"))?;
        let rule = dpvl_geometry::CropRule {
            input,
            ..Default::default()
        };
        rule.validate()
            .map_err(|e| anyhow::anyhow!("--size {s}: {e}"))?;
        return Ok(BatchSize::Zoom(rule));
    }
    let (h, w) = s
        .split_once('x')
        .with_context(|| format!("--size '{s}': expected HxW (e.g. 256x256) or 'random'"))?;
    let (h, w): (u32, u32) = (
        h.parse().with_context(|| format!("--size '{s}'"))?,
        w.parse().with_context(|| format!("--size '{s}'"))?,
    );
    if h == 0 || w == 0 || h % 8 != 0 || w % 8 != 0 {
        bail!("--size {s}: both sides must be positive multiples of 8");
    }
    Ok(BatchSize::Fixed(h, w))
}

/// `--minutes` as a time budget: a positive, finite number, capped at a year so that adding
/// it to a clock reading cannot overflow.
pub fn minutes_budget(minutes: f64) -> Result<Duration> {
    if !(minutes.is_finite() && minutes > 0.0) {
        bail!("--minutes must be a positive number");
    }
    Ok(Duration::from_secs_f64((minutes * 60.0).min(3.15e7)))
}

/// The precision `choice` comes to on `device`, said on stderr with the reason.
pub fn resolve_precision(choice: PrecisionChoice, device: Device) -> Precision {
    let (p, why) = precision::resolve(choice, device, precision::cpu_has_bf16());
    eprintln!("dpvl: precision {p} ({why})");
    p
}

pub fn parse_device(s: &str) -> Result<Device> {
    match s {
        "cpu" => Ok(Device::Cpu),
        "cuda" if tch::Cuda::is_available() => Ok(Device::Cuda(0)),
        "cuda" => bail!("--device cuda: no CUDA device is available here (libtorch sees none); use --device cpu"),
        other => bail!("--device '{other}': expected cpu or cuda"),
    }
}

/// The mesh, id, diameter and symmetry of `--object`: a model file, or an id looked up in the
/// first dataset's `models/`.
pub fn resolve_object(object: &str, data: &[PathBuf]) -> Result<(Mesh, ObjectSpec)> {
    let (path, id) = match object.parse::<u32>() {
        Ok(id) => {
            let first = data.first().context("--data is empty")?;
            (BopDataset::open(first)?.model_path(id, false)?, id)
        }
        Err(_) => {
            let p = PathBuf::from(object);
            let id = object_id_from_path(&p).unwrap_or(1);
            (p, id)
        }
    };
    let mesh = Mesh::read_ply(&path)?;
    let info = path
        .parent()
        .map(|d| d.join("models_info.json"))
        .filter(|p| p.is_file());
    let (diameter, symmetric) = match info
        .map(|p| read_models_info(&p))
        .transpose()?
        .and_then(|m| m.get(&id).cloned())
    {
        Some(i) => (i.diameter, i.is_symmetric()),
        None => (mesh.diameter(), false),
    };
    let model_box = mesh_box(&mesh);
    Ok((
        mesh,
        ObjectSpec {
            obj_id: id,
            diameter,
            symmetric,
            model_box,
        },
    ))
}

/// The mesh's axis-aligned box: min corner, then max corner.
pub fn mesh_box(mesh: &Mesh) -> [[f64; 3]; 2] {
    let mut b = [[f64::MAX; 3], [f64::MIN; 3]];
    for v in &mesh.vertices {
        for a in 0..3 {
            b[0][a] = b[0][a].min(v[a] as f64);
            b[1][a] = b[1][a].max(v[a] as f64);
        }
    }
    b
}

pub struct TrainArgs {
    pub data: Vec<PathBuf>,
    pub object: String,
    pub out: PathBuf,
    pub config: TrainConfig,
    pub device: String,
    pub precision: PrecisionChoice,
    pub resume: bool,
    pub minutes: Option<f64>,
    pub max_steps: Option<usize>,
    pub backbone_weights: Option<PathBuf>,
    /// A checkpoint or exported weights to warm-start from.
    pub init: Option<PathBuf>,
    /// Held-out datasets for a segmentation IoU after training.
    pub val: Vec<PathBuf>,
    pub val_count: usize,
}

pub fn run(a: TrainArgs) -> Result<()> {
    let device = parse_device(&a.device)?;
    if !a.val.is_empty() && a.val_count == 0 {
        bail!("--val-count must be at least 1 when --val is given");
    }
    let precision = resolve_precision(a.precision, device);
    let budget = a.minutes.map(minutes_budget).transpose()?;
    let (mesh, object) = resolve_object(&a.object, &a.data)?;
    let kps = object_keypoints(&mesh.vertices_f64()).map_err(anyhow::Error::msg)?;
    let set = TrainingSet::open(&a.data, object.obj_id, kps)?;
    let val = if a.val.is_empty() {
        None
    } else {
        let kps = set.keypoints_3d.clone();
        Some(std::sync::Arc::new(TrainingSet::open(
            &a.val,
            object.obj_id,
            kps,
        )?))
    };
    let opts = RunOptions {
        resume: a.resume,
        device,
        max_steps: a.max_steps,
        deadline: budget.map(|b| Instant::now() + b),
        backbone_weights: a.backbone_weights.clone(),
        init_weights: a.init.clone(),
        // The held-out losses after every epoch, into val_log.csv.
        validation: val.as_ref().map(|v| dpvl_net::train::Validation {
            set: v.clone(),
            crops: a.val_count,
        }),
        precision,
        channels_last: true,
    };
    let ckpt = dpvl_net::train::checkpoint_path(&a.out);
    eprintln!(
        "training object {} on {} instances ({}x{} images), {} on {:?}",
        object.obj_id,
        set.samples.len(),
        set.image_size.0,
        set.image_size.1,
        match (a.resume, ckpt.is_file()) {
            (true, true) => "resuming".to_string(),
            (true, false) => format!(
                "starting fresh (--resume, but {} has no checkpoint)",
                a.out.display()
            ),
            _ => "starting".to_string(),
        },
        device
    );
    let pb = ProgressBar::new(0);
    pb.set_style(
        ProgressStyle::with_template(
            "train {bar:30} {pos}/{len} {msg} [{elapsed_precise} < {eta_precise}]",
        )
        .expect("valid template"),
    );
    let start = Instant::now();
    let mut last = None;
    let model = train(&set, &object, &a.config, &a.out, &opts, |r, total| {
        pb.set_length(total as u64);
        pb.set_position(r.step as u64 + 1);
        let weights = if a.config.balance == dpvl_net::train::Balance::GradNorm {
            format!(" w {:.2}/{:.2}", r.weight_seg, r.weight_vector)
        } else {
            String::new()
        };
        pb.set_message(format!(
            "seg {:.4} vec {:.4} pv {:.3} ({:.1} px){weights} lr {:.1e} {:.1} img/s",
            r.seg, r.vector, r.proxy_voting, r.proxy_distance_px, r.lr, r.images_per_s
        ));
        last = Some(r.clone());
    })?;
    pb.finish_and_clear();
    if let Some(val) = &val {
        let iou = dpvl_net::train::segmentation_iou(&model, val, a.val_count)?;
        let n = a.val_count.min(val.samples.len());
        // And on crops like the training ones, when training used one fixed size.
        let crops = match a.config.size.fixed() {
            Some((h, w)) => Some((
                h,
                w,
                dpvl_net::train::segmentation_iou_crops(&model, val, a.val_count, a.config.size)?,
            )),
            None => None,
        };
        let report = serde_json::json!({
            "segmentation_iou_whole_images": iou,
            "images": n,
            "segmentation_iou_crops": crops.map(|c| c.2),
            "crop_size": crops.map(|c| format!("{}x{}", c.0, c.1)),
            "data": a.val,
        });
        std::fs::write(
            a.out.join("val.json"),
            serde_json::to_string_pretty(&report)?,
        )?;
        println!("held-out segmentation IoU {iou:.3} on {n} whole images");
        if let Some((h, w, c)) = crops {
            println!("held-out segmentation IoU {c:.3} on {n} {h}x{w} crops around the object (as in training, unaugmented)");
        }
    }
    let plot = crate::plot::plot_training_log(
        &dpvl_net::train::log_path(&a.out),
        &a.out.join("curves.png"),
    );
    match last {
        Some(r) => println!(
            "trained to step {} in {:.1} min: seg {:.4}, vector {:.4}, proxy voting {:.3} ({:.2} px); checkpoint {}{}",
            r.step + 1,
            start.elapsed().as_secs_f64() / 60.0,
            r.seg,
            r.vector,
            r.proxy_voting,
            r.proxy_distance_px,
            dpvl_net::train::checkpoint_path(&a.out).display(),
            match plot {
                Ok(p) => format!(", curves {}", p.display()),
                Err(e) => format!(" (no plot: {e})"),
            }
        ),
        None => println!("nothing to do: {} is already trained to its last step", a.out.display()),
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `train` and `demo` both take their budget from here.
    #[test]
    fn a_minutes_budget_is_positive_finite_and_bounded() {
        assert_eq!(minutes_budget(1.5).unwrap(), Duration::from_secs(90));
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let e = minutes_budget(bad).unwrap_err().to_string();
            assert!(
                e.contains("--minutes must be a positive number"),
                "{bad}: {e}"
            );
        }
        // An absurd budget still leaves a clock reading it can be added to.
        let b = minutes_budget(1e300).unwrap();
        assert!(Instant::now().checked_add(b).is_some());
    }
}
