//! `dpvl train`: trains the network on BOP datasets, with a progress bar (losses, learning
//! rate, images per second, ETA), a CSV log and checkpoints in the run folder.

use super::common::{bar, minutes_budget, parse_size, resolve_object, RunFlags};
use anyhow::{bail, Result};
use dpvl_geometry::object_keypoints;
use dpvl_net::samples::{BatchSize, TrainingSet};
use dpvl_net::train::{train, Photometric, RunOptions, TrainConfig};
use std::path::PathBuf;
use std::time::Instant;

/// `dpvl train`'s arguments.
#[derive(clap::Args)]
pub struct Args {
    /// BOP datasets (synthetic from `dpvl synth`, or real with masks from `dpvl render-gt`).
    #[arg(long, num_args = 1.., required = true)]
    pub data: Vec<PathBuf>,
    /// The object: an id in the first dataset's models/, or a model file (PLY).
    #[arg(long)]
    pub object: String,
    /// The run folder (checkpoint, log.csv, curves.png).
    #[arg(long)]
    pub out: PathBuf,
    /// DPVL's weight; 0 trains plain PVNet.
    #[arg(long = "lambda", default_value_t = 1e-3)]
    pub lambda: f64,
    #[arg(long, default_value_t = 100)]
    pub epochs: usize,
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// Training crops: zoomN, zoom-in windows on the visible box (side 1.2-1.6x the box,
    /// shifted up to 10%, rotated up to 30 degrees) resized to N x N, the recipe of the
    /// shipped models and of the zoom-in study (docs/EXPERIMENTS.md); HxW at the image's
    /// scale (multiples of 8); or "random" (clean-pvnet's per-batch sizes).
    #[arg(long, default_value = "zoom96")]
    pub size: String,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Steps between checkpoints.
    #[arg(long, default_value_t = 100)]
    pub checkpoint_every: usize,
    /// Continue the run in --out from its checkpoint.
    #[arg(long)]
    pub resume: bool,
    #[command(flatten)]
    pub run: RunFlags,
    /// Stop (with a checkpoint) after this many minutes (the cosine schedule is sized to
    /// them).
    #[arg(long)]
    pub minutes: Option<f64>,
    /// Stop (with a checkpoint) after this many steps in all.
    #[arg(long)]
    pub max_steps: Option<usize>,
    /// ImageNet weights of torchvision's resnet18 (.pth or .safetensors).
    #[arg(long)]
    pub backbone_weights: Option<PathBuf>,
    /// Start from the whole network of a dpvl checkpoint or exported weights (a warm
    /// start: the optimiser and the step count begin anew).
    #[arg(long, conflicts_with = "backbone_weights")]
    pub init: Option<PathBuf>,
    /// Train without augmentation.
    #[arg(long)]
    pub no_augment: bool,
    /// The share of crops placed anywhere in the image instead of around the object, so
    /// that the network learns to reject background (with zoomN: the negative windows).
    /// Default: 0.1 with zoomN (the shipped models' recipe), 0.25 otherwise.
    #[arg(long, alias = "negatives")]
    pub background_crops: Option<f64>,
    /// Colour jitter as brightness,contrast,saturation,hue (torchvision's ColorJitter ranges;
    /// PVNet's by default). Larger ranges, with --channel-gain and --noise, are for the gap
    /// between renders and a real camera.
    #[arg(long, default_value = "0.1,0.1,0.05,0.05", value_parser = parse_jitter)]
    pub jitter: [f32; 4],
    /// Scale each colour channel by its own factor in 1 +/- G (a camera's colour cast).
    #[arg(long, default_value_t = 0.0)]
    pub channel_gain: f32,
    /// Gaussian sensor noise: each sample draws a sigma in [0, SIGMA] 8-bit levels.
    #[arg(long, default_value_t = 0.0)]
    pub noise: f32,
    /// Task balancing between segmentation and the vector field (with DPVL): fixed
    /// weights of 1, or GradNorm's learnable weights (paper Sec. 3.3).
    #[arg(long, default_value = "fixed")]
    pub balance: dpvl_net::train::Balance,
    /// GradNorm's asymmetry alpha.
    #[arg(long, default_value_t = 1.5)]
    pub gradnorm_alpha: f64,
    /// Epochs between learning-rate decays (x0.85, PVNet's schedule). On a small training
    /// set an epoch is a few steps, so raise this there.
    #[arg(long, default_value_t = 5)]
    pub lr_every_epochs: usize,
    /// Steps over which the learning rate rises linearly from lr/N to lr, for large batches
    /// with a scaled learning rate (0: none).
    #[arg(long, default_value_t = 0)]
    pub warmup_steps: usize,
    /// The learning rate's schedule. cosine: from --lr to --lr-min along one cosine sized to
    /// the run when it starts (to --max-steps or the epochs' end, or to the steps the speed
    /// measured over its first steps fits in --minutes), so that the run ends annealed;
    /// the zoom-in study's pick (docs/EXPERIMENTS.md, "The recipe the study picks"). pvnet:
    /// x0.85 every --lr-every-epochs. Default: cosine for a new run, the run's own on
    /// --resume.
    #[arg(long, value_enum)]
    pub schedule: Option<Schedule>,
    /// The cosine's length in steps instead of the run's budget (then --lr-min is held).
    #[arg(long)]
    pub cosine_steps: Option<usize>,
    /// The learning rate's floor, for either schedule.
    #[arg(long, default_value_t = 1e-5)]
    pub lr_min: f64,
    /// Add the amodal head: a second mask of the object's whole silhouette, hidden parts
    /// included, trained on the datasets' `mask/` (which `dpvl synth` writes), for the
    /// silhouette fit to judge occluded objects by. With --init from a file without the head,
    /// the head starts fresh and the rest warm. Experimental: its one warm start so far made
    /// the ape worse (docs/EXPERIMENTS.md, "An amodal head").
    #[arg(long)]
    pub amodal: bool,
    /// Train segmentation + lambda * DPVL only, without the smooth-L1 vector loss (the
    /// paper's Sec. 3.4 claim that this does not converge); pass a larger --lambda with it.
    #[arg(long)]
    pub no_vector_loss: bool,
    /// Held-out BOP datasets: their losses on unaugmented crops at each epoch's end and when
    /// the run stops (`val_log.csv`), and after training the segmentation IoU on their whole
    /// images (`val.json`).
    #[arg(long, num_args = 1..)]
    pub val: Vec<PathBuf>,
    /// How many held-out images to score (for both the losses and the IoU).
    #[arg(long, default_value_t = 50)]
    pub val_count: usize,
}

/// `--schedule`'s choices.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Schedule {
    Cosine,
    Pvnet,
}

/// Whether the cosine is sized to the run's budget (`TrainConfig::cosine_to_budget`):
/// `--schedule`, else the resumed run's own choice, else the cosine; an explicit
/// `--cosine-steps` sets the length itself.
fn cosine_to_budget(a: &Args) -> Result<bool> {
    if a.cosine_steps.is_some() {
        if a.schedule == Some(Schedule::Pvnet) {
            bail!("--cosine-steps is the cosine's length: it does not go with --schedule pvnet");
        }
        return Ok(false);
    }
    let ckpt = dpvl_net::train::checkpoint_path(&a.out);
    let schedule = match a.schedule {
        Some(s) => s,
        // A run saved before the choice existed has none in its config: PVNet's decay, or its
        // --cosine-steps, which the resume must repeat.
        None if a.resume && ckpt.is_file() => {
            match dpvl_net::checkpoint::load_meta(&ckpt)?
                .config
                .get("cosine_to_budget")
                .and_then(|v| v.as_bool())
            {
                Some(true) => Schedule::Cosine,
                _ => Schedule::Pvnet,
            }
        }
        None => Schedule::Cosine,
    };
    Ok(schedule == Schedule::Cosine)
}

/// `--jitter`'s four comma-separated numbers (their ranges are checked with the rest of the
/// run's settings).
fn parse_jitter(s: &str) -> Result<[f32; 4], String> {
    super::common::parse_numbers(s, "brightness,contrast,saturation,hue")
}

/// What a run writes at its end besides its logs and checkpoint: the held-out segmentation
/// report and the training curves.
const VAL_REPORT: &str = "val.json";
const CURVES: &str = "curves.png";

pub fn run(a: Args, interrupt: &crate::interrupt::Interrupt) -> Result<()> {
    let size = parse_size(&a.size)?;
    let background_crops = a.background_crops.unwrap_or(match size {
        BatchSize::Zoom(_) => 0.1,
        _ => 0.25,
    });
    let config = TrainConfig {
        lambda: a.lambda,
        epochs: a.epochs,
        batch: a.batch,
        size,
        lr: a.lr,
        seed: a.seed,
        checkpoint_every: a.checkpoint_every,
        augment: !a.no_augment,
        background_crops,
        balance: a.balance,
        gradnorm_alpha: a.gradnorm_alpha,
        lr_every_epochs: a.lr_every_epochs,
        vector_loss: !a.no_vector_loss,
        warmup_steps: a.warmup_steps,
        cosine_steps: a.cosine_steps,
        cosine_to_budget: cosine_to_budget(&a)?,
        lr_min: a.lr_min,
        photometric: Photometric {
            brightness: a.jitter[0],
            contrast: a.jitter[1],
            saturation: a.jitter[2],
            hue: a.jitter[3],
            channel_gain: a.channel_gain,
            noise: a.noise,
        },
        amodal: a.amodal,
        ..Default::default()
    };
    config.photometric.check().map_err(anyhow::Error::msg)?;
    if !a.val.is_empty() && a.val_count == 0 {
        bail!("--val-count must be at least 1 when --val is given");
    }
    let (device, precision) = a.run.resolve()?;
    let budget = a
        .minutes
        .map(|m| minutes_budget("--minutes", m))
        .transpose()?;
    // Written at a run's end, after its checkpoint, and written over by a fresh one: beside no
    // checkpoint they are someone else's, or a run's whose checkpoint was moved away. As the
    // logs are, refused by a fresh start and set aside by --resume.
    let ckpt = dpvl_net::train::checkpoint_path(&a.out);
    if !ckpt.is_file() {
        for p in [VAL_REPORT, CURVES].map(|f| a.out.join(f)) {
            match (a.resume, p.exists()) {
                (_, false) => {}
                (true, true) => dpvl_net::train::set_aside(&p)?,
                (false, true) => bail!(
                    "{} exists but no checkpoint goes with it (someone else's file, or a run's whose checkpoint was moved away); remove it, pass --resume to keep it aside and start afresh, or choose another --out",
                    p.display()
                ),
            }
        }
    }
    let (mesh, object) = resolve_object(&a.object, &a.data)?;
    let kps = object_keypoints(&mesh.vertices_f64()).map_err(anyhow::Error::msg)?;
    let whole = |set: TrainingSet| match a.amodal {
        true => set.with_full_masks(),
        false => Ok(set),
    };
    let set = whole(TrainingSet::open(&a.data, object.obj_id, kps)?)?;
    let val = if a.val.is_empty() {
        None
    } else {
        let kps = set.keypoints_3d.clone();
        Some(std::sync::Arc::new(whole(TrainingSet::open(
            &a.val,
            object.obj_id,
            kps,
        )?)?))
    };
    // More held-out images than the set has would score the same images again and again, and
    // an absurd count would make every epoch's end a hang that no --minutes budget stops.
    let val_count = match &val {
        Some(v) if a.val_count > v.samples.len() => {
            eprintln!(
                "--val-count {}: the held-out set has {} instances of the object, so {} are scored",
                a.val_count,
                v.samples.len(),
                v.samples.len()
            );
            v.samples.len()
        }
        _ => a.val_count,
    };
    let mut opts = RunOptions {
        resume: a.resume,
        device,
        max_steps: a.max_steps,
        deadline: budget.map(|b| Instant::now() + b),
        backbone_weights: a.backbone_weights.clone(),
        init_weights: a.init.clone(),
        // The held-out losses after every epoch, into val_log.csv.
        validation: val.as_ref().map(|v| dpvl_net::train::Validation {
            set: v.clone(),
            crops: val_count,
        }),
        precision,
        channels_last: true,
        stop: None,
    };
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
    let pb = bar(0, "train");
    let start = Instant::now();
    let mut last = None;
    let on_stop = "training stopped by a signal (rerun with --resume to go on)";
    let trained = interrupt.while_training(on_stop, |stop| {
        opts.stop = Some(stop);
        train(&set, &object, &config, &a.out, &opts, |r, total| {
            pb.set_length(total as u64);
            pb.set_position(r.step as u64 + 1);
            let weights = if config.balance == dpvl_net::train::Balance::GradNorm {
                format!(" w {:.2}/{:.2}", r.weight_seg, r.weight_vector)
            } else {
                String::new()
            };
            pb.set_message(format!(
                "seg {:.4} vec {:.4} pv {:.3} ({:.1} px){weights} lr {:.1e} {:.1} img/s",
                r.seg, r.vector, r.proxy_voting, r.proxy_distance_px, r.lr, r.images_per_s
            ));
            last = Some(r.clone());
        })
    });
    pb.finish_and_clear();
    let model = trained?;
    if let Some(val) = &val {
        let iou = dpvl_net::train::segmentation_iou(&model, val, val_count)?;
        // And on crops like the training ones, when training used one fixed size.
        let crops = match config.size.fixed() {
            Some((h, w)) => Some((
                h,
                w,
                dpvl_net::train::segmentation_iou_crops(&model, val, val_count, config.size)?,
            )),
            None => None,
        };
        let report = serde_json::json!({
            "segmentation_iou_whole_images": iou,
            "images": val_count,
            "segmentation_iou_crops": crops.map(|c| c.2),
            "crop_size": crops.map(|c| format!("{}x{}", c.0, c.1)),
            "data": a.val,
        });
        std::fs::write(
            a.out.join(VAL_REPORT),
            serde_json::to_string_pretty(&report)?,
        )?;
        println!("held-out segmentation IoU {iou:.3} on {val_count} whole images");
        if let Some((h, w, c)) = crops {
            println!("held-out segmentation IoU {c:.3} on {val_count} {h}x{w} crops around the object (as in training, unaugmented)");
        }
    }
    let plot =
        crate::plot::plot_training_log(&dpvl_net::train::log_path(&a.out), &a.out.join(CURVES));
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
