//! Training (paper Sec. 3.3-4.1): L = L_seg + L_vf + lambda * L_pv with Adam, PVNet's
//! schedule, batches prepared on worker threads, a CSV log of every loss component (the proxy
//! voting distance too, even at lambda = 0, as the paper's Fig. 4), and atomic checkpoints that
//! a killed run resumes from exactly. A run asked to stop (`RunOptions::stop`, which the CLI
//! sets on Ctrl-C) saves a checkpoint after the step it is in and ends with [`Interrupted`].

use crate::adam::{cosine_learning_rate, learning_rate, warmed_up, Adam};
use crate::checkpoint::{self, Meta};
use crate::gradnorm::GradNorm;
use crate::loss::{proxy_voting_loss, segmentation_loss, vector_loss};
use crate::network::{to_channels_last, PvNet};
use crate::precision::Precision;
use crate::samples::{
    make_batch, Batch, BatchSize, TrainingSet, MAX_BATCH_PIXELS, MAX_WINDOW_SIDE,
};
use anyhow::{bail, Context, Result};
use dpvl_data::augment::AugmentConfig;
pub use dpvl_data::augment::Photometric;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;
use tch::{nn, Device, Tensor};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct TrainConfig {
    /// DPVL's weight (the paper: 1e-3).
    pub lambda: f64,
    pub epochs: usize,
    pub batch: usize,
    pub size: BatchSize,
    pub lr: f64,
    pub lr_decay: f64,
    pub lr_every_epochs: usize,
    pub lr_min: f64,
    pub seed: u64,
    /// Steps between checkpoints.
    pub checkpoint_every: usize,
    pub augment: bool,
    /// The share of training crops placed anywhere in the image rather than around the object
    /// (see [`AugmentConfig::background_crops`]).
    #[serde(default)]
    pub background_crops: f64,
    /// How the segmentation and vector-field tasks are weighted against each other.
    #[serde(default)]
    pub balance: Balance,
    /// GradNorm's asymmetry alpha (used with [`Balance::GradNorm`]).
    #[serde(default = "default_gradnorm_alpha")]
    pub gradnorm_alpha: f64,
    /// The learning rate of GradNorm's task weights.
    #[serde(default = "default_gradnorm_lr")]
    pub gradnorm_lr: f64,
    /// Whether the smooth-L1 vector loss is trained; without it the vector field learns from
    /// DPVL alone (the paper's Sec. 3.4 reports that this does not converge).
    #[serde(default = "default_true")]
    pub vector_loss: bool,
    /// Steps over which the learning rate rises linearly to its value (0: none).
    #[serde(default)]
    pub warmup_steps: usize,
    /// With a value, the learning rate follows a cosine from `lr` to `lr_min` over this many
    /// steps instead of PVNet's epoch decay.
    #[serde(default)]
    pub cosine_steps: Option<usize>,
    /// Without `cosine_steps`, size the cosine to the run's budget when it starts: the steps
    /// to `max_steps` or the epochs' end, or, with a deadline, as many as the speed measured
    /// over the first steps fits before it (the fewer). The length found is stored in the
    /// checkpoint's `cosine_steps`, so a resumed run stays on the same curve, and beyond it
    /// the rate holds at `lr_min`. The zoom-in study's finding: one cosine over the whole
    /// budget beat PVNet's decay and every shorter cosine at 45 minutes (docs/EXPERIMENTS.md,
    /// "The recipe the study picks").
    #[serde(default)]
    pub cosine_to_budget: bool,
    /// Colour jitter, channel gains and sensor noise (runs from before it have PVNet's jitter
    /// and neither of the others).
    #[serde(default)]
    pub photometric: Photometric,
    /// Whether the network has the amodal head, trained on the whole silhouettes (false for
    /// runs saved before the field existed).
    #[serde(default)]
    pub amodal: bool,
}

impl TrainConfig {
    /// The learning rate of `step` (in `epoch`): the schedule, under the warm-up.
    pub fn learning_rate(&self, step: usize, epoch: usize) -> f64 {
        let scheduled = match self.cosine_steps {
            Some(n) => cosine_learning_rate(self.lr, self.lr_min, n, step),
            // Not sized yet (the first steps of a run with a deadline): `train` follows the
            // cosine over the run's steps until then, of which this is the start.
            None if self.cosine_to_budget => self.lr,
            None => learning_rate(
                self.lr,
                self.lr_decay,
                self.lr_every_epochs,
                self.lr_min,
                epoch,
            ),
        };
        warmed_up(scheduled, step, self.warmup_steps)
    }
}

fn default_gradnorm_alpha() -> f64 {
    1.5
}

fn default_gradnorm_lr() -> f64 {
    0.01
}

fn default_true() -> bool {
    true
}

/// Task balancing (paper Sec. 3.3). The two tasks are the segmentation and the vector field;
/// DPVL rides on the vector task (`L_vf + lambda L_pv`), because it is a loss on the same
/// output, the vectors, and the paper balances "these two tasks". Balancing DPVL as a third
/// task would let GradNorm undo lambda, the weight the paper's ablation is about.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Balance {
    /// `L_seg + L_vf + lambda L_pv`, as clean-pvnet trains.
    #[default]
    Fixed,
    /// GradNorm's learnable task weights.
    GradNorm,
}

impl std::str::FromStr for Balance {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Balance> {
        match s {
            "fixed" => Ok(Balance::Fixed),
            "gradnorm" => Ok(Balance::GradNorm),
            other => bail!("--balance '{other}': expected fixed or gradnorm"),
        }
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            lambda: 1e-3,
            epochs: 100,
            batch: 16,
            size: BatchSize::Random,
            lr: 1e-3,
            lr_decay: 0.85,
            lr_every_epochs: 5,
            lr_min: 1e-5,
            seed: 0,
            checkpoint_every: 100,
            augment: true,
            background_crops: 0.25,
            balance: Balance::Fixed,
            gradnorm_alpha: default_gradnorm_alpha(),
            gradnorm_lr: default_gradnorm_lr(),
            vector_loss: true,
            warmup_steps: 0,
            cosine_steps: None,
            cosine_to_budget: false,
            photometric: Photometric::default(),
            amodal: false,
        }
    }
}

/// The object a run learns, stored in its checkpoints.
#[derive(Clone, Debug)]
pub struct ObjectSpec {
    pub obj_id: u32,
    pub diameter: f64,
    pub symmetric: bool,
    /// The mesh's axis-aligned box (mm): min corner, then max corner.
    pub model_box: [[f64; 3]; 2],
}

/// One step's numbers, as logged.
#[derive(Clone, Debug, Serialize)]
pub struct StepRecord {
    pub step: usize,
    pub epoch: usize,
    pub lr: f64,
    pub seg: f64,
    pub vector: f64,
    pub proxy_voting: f64,
    /// Mean distance (px) from the keypoints to the foreground pixels' lines.
    pub proxy_distance_px: f64,
    pub total: f64,
    pub images_per_s: f64,
    /// The task weights this step used (1 and 1 with fixed balancing).
    pub weight_seg: f64,
    pub weight_vector: f64,
}

const LOG_HEADER: &str = "step,epoch,lr,seg,vector,proxy_voting,proxy_distance_px,total,images_per_s,weight_seg,weight_vector";

/// A network with its variables in a fixed order (sorted by name, so that optimiser state
/// lines up across runs).
pub struct Model {
    pub vs: nn::VarStore,
    pub net: PvNet,
}

impl Model {
    /// A freshly initialised network; the same seed gives the same weights.
    ///
    /// The weights are drawn from our own generator, not libtorch's: that one is shared by the
    /// whole process, so two models built at once (tests, experiments) would draw from each
    /// other's stream. The distributions are PyTorch's defaults: convolutions uniform in
    /// +/- 1/sqrt(fan_in) (kaiming_uniform with a = sqrt(5)), BN scale 1 and shift 0.
    pub fn new(device: Device, seed: u64) -> Model {
        Model::with_amodal(device, seed, false)
    }

    /// As [`Model::new`], with the amodal head when `amodal`.
    pub fn with_amodal(device: Device, seed: u64, amodal: bool) -> Model {
        let vs = nn::VarStore::new(device);
        let net = PvNet::with_amodal(&vs.root(), amodal);
        let model = Model { vs, net };
        model.initialise(seed);
        model
    }

    fn initialise(&self, seed: u64) {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        // The amodal head draws last, so that a network with it starts from the same shared
        // weights as one without for the same seed.
        let mut vars = self.variables();
        vars.sort_by_key(|(n, _)| n.starts_with("amodal."));
        let is_bn = |name: &str| {
            let prefix = name.rsplit_once('.').map_or("", |p| p.0);
            vars.iter()
                .any(|(n, _)| n == &format!("{prefix}.running_mean"))
        };
        tch::no_grad(|| {
            for (name, var) in &vars {
                let mut var = var.shallow_clone();
                let n = var.numel();
                let values: Vec<f32> =
                    if name.ends_with("running_mean") || (is_bn(name) && name.ends_with(".bias")) {
                        vec![0.0; n]
                    } else if name.ends_with("running_var")
                        || (is_bn(name) && name.ends_with(".weight"))
                    {
                        vec![1.0; n]
                    } else {
                        // A conv weight [out, in, k, k], or the head's bias (fan-in 32).
                        let s = var.size();
                        let fan_in = if s.len() == 4 { s[1] * s[2] * s[3] } else { 32 };
                        let bound = 1.0 / (fan_in as f32).sqrt();
                        (0..n).map(|_| rng.gen_range(-bound..bound)).collect()
                    };
                let t = Tensor::from_slice(&values)
                    .view(var.size().as_slice())
                    .to_kind(var.kind())
                    .to_device(var.device());
                var.copy_(&t);
            }
        });
    }

    /// Sets what the network computes in: `precision`, and channels-last memory layout for the
    /// images and the 4-D weights (PyTorch's `model.to(memory_format=torch.channels_last)`).
    /// Call it before the optimiser is made, so that its moments take the same layout.
    pub fn set_precision(&mut self, precision: Precision, channels_last: bool) {
        self.net.precision = precision;
        if self.net.channels_last == channels_last {
            return;
        }
        self.net.channels_last = channels_last;
        tch::no_grad(|| {
            for (_, mut var) in self.variables() {
                if var.dim() == 4 {
                    let data = if channels_last {
                        to_channels_last(&var)
                    } else {
                        var.contiguous()
                    };
                    var.set_data(&data);
                }
            }
        });
    }

    /// Trainable parameters, sorted by name.
    pub fn parameters(&self) -> Vec<(String, Tensor)> {
        let trainable: Vec<Tensor> = self.vs.trainable_variables();
        let mut named: Vec<(String, Tensor)> = self
            .vs
            .variables()
            .into_iter()
            .filter(|(_, t)| trainable.iter().any(|p| p.data_ptr() == t.data_ptr()))
            .collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        named
    }

    /// Every variable (parameters and BN statistics), sorted by name.
    pub fn variables(&self) -> Vec<(String, Tensor)> {
        let mut v: Vec<(String, Tensor)> = self.vs.variables().into_iter().collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// Whether two models hold exactly the same values.
    pub fn same_values(&self, other: &Model) -> bool {
        let (a, b) = (self.variables(), other.variables());
        a.len() == b.len() && a.iter().zip(&b).all(|(x, y)| x.0 == y.0 && x.1.equal(&y.1))
    }

    /// Copies `model.*` tensors of a checkpoint into the variables; every one must be there.
    pub fn load_weights(
        &mut self,
        tensors: &std::collections::HashMap<String, Tensor>,
        source: &Path,
    ) -> Result<()> {
        self.load_weights_keeping(tensors, source, false)
    }

    /// A warm start: as [`Model::load_weights`], except that an amodal head the file lacks
    /// (a file from a network without one) keeps its fresh initialisation, and a head this
    /// network lacks is left in the file.
    pub fn load_warm_start(
        &mut self,
        tensors: &std::collections::HashMap<String, Tensor>,
        source: &Path,
    ) -> Result<()> {
        self.load_weights_keeping(tensors, source, true)
    }

    fn load_weights_keeping(
        &mut self,
        tensors: &std::collections::HashMap<String, Tensor>,
        source: &Path,
        new_amodal_head: bool,
    ) -> Result<()> {
        let file_has_amodal = tensors.keys().any(|k| k.starts_with("model.amodal."));
        // A warm start may drop the head (its keys are then left unread); a strict load may not.
        if file_has_amodal && !self.net.has_amodal() && !new_amodal_head {
            bail!(
                "{}: its network has the amodal head, this one has not",
                source.display()
            );
        }
        let keep_head = new_amodal_head && !file_has_amodal;
        tch::no_grad(|| -> Result<()> {
            for (name, mut var) in self.variables() {
                if keep_head && name.starts_with("amodal.") {
                    continue;
                }
                let src = tensors
                    .get(&format!("model.{name}"))
                    .with_context(|| format!("{}: no weights for {name}", source.display()))?;
                if src.size() != var.size() {
                    bail!(
                        "{}: {name} has shape {:?}, expected {:?}",
                        source.display(),
                        src.size(),
                        var.size()
                    );
                }
                // fp32 as trained, or bf16 / fp16 as shipped; anything else is not weights.
                use tch::Kind;
                if ![Kind::Float, Kind::Double, Kind::BFloat16, Kind::Half].contains(&src.kind()) {
                    bail!(
                        "{}: {name} is stored as {:?}, not as floating-point weights",
                        source.display(),
                        src.kind()
                    );
                }
                if !checkpoint::all_finite(src) {
                    bail!(
                        "{}: {name} holds NaN or infinite values (a run that diverged?)",
                        source.display()
                    );
                }
                var.copy_(&src.to_device(var.device()));
            }
            Ok(())
        })
    }
}

/// The settings of `now` that differ from `saved` in a way that changes what the steps already
/// run did, as `name: saved -> now`. The number of epochs and the checkpoint interval only
/// say how long to go on and how often to save, so a resumed run may extend them.
pub fn changed_settings(saved: &TrainConfig, now: &TrainConfig) -> Result<Vec<String>> {
    let neutral = |c: &TrainConfig| TrainConfig {
        epochs: 1,
        checkpoint_every: 1,
        ..c.clone()
    };
    let (a, b) = (
        serde_json::to_value(neutral(saved))?,
        serde_json::to_value(neutral(now))?,
    );
    let (Some(a), Some(b)) = (a.as_object(), b.as_object()) else {
        bail!("a training configuration is not a JSON object");
    };
    Ok(a.iter()
        .filter(|(k, v)| b.get(*k) != Some(v))
        .map(|(k, v)| {
            format!(
                "{k}: {v} -> {}",
                b.get(k).unwrap_or(&serde_json::Value::Null)
            )
        })
        .collect())
}

/// What a resume that changes the schedule's kind should do instead, since
/// `cosine_to_budget: true -> false` alone does not say which flag it came from.
fn schedule_hint(saved: &TrainConfig, now: &TrainConfig) -> String {
    let steps = |c: &TrainConfig| c.cosine_steps;
    match (saved.cosine_to_budget, now.cosine_to_budget, steps(saved)) {
        (true, false, n) => format!(
            ". This run's cosine was sized to its budget when it started ({}); resume without --cosine-steps and --schedule to stay on it",
            n.map_or("its length not yet measured".to_string(), |n| format!("{n} steps"))
        ),
        (false, b, Some(n)) if b || steps(now) != Some(n) => format!(
            ". This run follows the cosine of --cosine-steps {n}; resume with --cosine-steps {n} and without --schedule"
        ),
        (false, false, None) if steps(now).is_some() => {
            ". This run follows PVNet's decay; resume without --cosine-steps".to_string()
        }
        (false, true, None) => {
            ". This run follows PVNet's decay; resume without --schedule, or with --schedule pvnet"
                .to_string()
        }
        _ => String::new(),
    }
}

/// Where a run keeps its files.
pub fn checkpoint_path(run: &Path) -> PathBuf {
    run.join("checkpoint.safetensors")
}

pub fn log_path(run: &Path) -> PathBuf {
    run.join("log.csv")
}

/// The loss terms of one batch.
pub struct Losses {
    /// The segmentation task: the visible mask's cross-entropy, plus the whole silhouette's
    /// for a network with the amodal head (one task for GradNorm, one column of the log).
    pub seg: Tensor,
    pub vector: Tensor,
    pub proxy_voting: Tensor,
    /// The mean proxy distance (px), detached.
    pub proxy_distance: Tensor,
}

impl Losses {
    pub fn of(net: &PvNet, b: &Batch, train: bool) -> Result<Losses> {
        let out = net.forward_t(&b.images, train)?;
        let (proxy_voting, proxy_distance) =
            proxy_voting_loss(&out.vectors, &b.keypoints, &b.masks);
        let mut seg = segmentation_loss(&out.segmentation, &b.masks);
        match (&out.amodal, &b.full_masks) {
            (Some(logits), Some(whole)) => seg += segmentation_loss(logits, whole),
            (None, None) => {}
            (Some(_), None) => bail!("an amodal network needs the whole silhouettes in its batch"),
            (None, Some(_)) => {
                bail!("whole silhouettes given to a network without the amodal head")
            }
        }
        Ok(Losses {
            seg,
            vector: vector_loss(&out.vectors, &b.vectors, &b.masks),
            proxy_voting,
            proxy_distance,
        })
    }

    /// The vector-field task's loss: `L_vf + lambda L_pv`, or `lambda L_pv` alone.
    pub fn vector_task(&self, lambda: f64, with_vector_loss: bool) -> Tensor {
        let pv = &self.proxy_voting * lambda;
        if with_vector_loss {
            &self.vector + pv
        } else {
            pv
        }
    }

    /// (seg, vector, proxy voting, mean proxy distance) as numbers.
    pub fn values(&self) -> [f64; 4] {
        let f = |t: &Tensor| t.double_value(&[]);
        [
            f(&self.seg),
            f(&self.vector),
            f(&self.proxy_voting),
            f(&self.proxy_distance),
        ]
    }
}

/// The loss of one batch with fixed weights, `L_seg + L_vf + lambda L_pv`, and its parts
/// (seg, vector, proxy voting, mean proxy distance).
pub fn losses(net: &PvNet, b: &Batch, lambda: f64, train: bool) -> Result<(Tensor, [f64; 4])> {
    let l = Losses::of(net, b, train)?;
    Ok((&l.seg + l.vector_task(lambda, true), l.values()))
}

fn steps_per_epoch(set: &TrainingSet, batch: usize) -> usize {
    set.samples.len().div_ceil(batch.max(1)).max(1)
}

/// The training speed that sizes a cosine to a deadline: timed over [`ProbeTimer::STEPS`]
/// steps after the first [`ProbeTimer::SKIP`] of a run (or of its resumption), which are slower
/// while the allocator and the kernels warm up.
struct ProbeTimer {
    start: usize,
    since: Option<Instant>,
}

impl ProbeTimer {
    const SKIP: usize = 3;
    const STEPS: usize = 20;

    fn new(start: usize) -> Self {
        ProbeTimer { start, since: None }
    }

    /// Called after each step, with the steps `done` in all: the mean seconds per step once
    /// the probe's steps have run, else `None`.
    fn seconds_per_step(&mut self, done: usize) -> Option<f64> {
        let ran = done - self.start;
        if ran == Self::SKIP {
            self.since = Some(Instant::now());
        }
        let since = self.since?;
        (ran == Self::SKIP + Self::STEPS)
            .then(|| since.elapsed().as_secs_f64().max(1e-9) / Self::STEPS as f64)
    }
}

/// How to run a training, beyond what the run is (those settings are in [`TrainConfig`]).
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// Continue the run's checkpoint when it has one.
    pub resume: bool,
    pub device: Device,
    /// Stop after this many steps in all (resumed ones included).
    pub max_steps: Option<usize>,
    pub deadline: Option<Instant>,
    /// ImageNet weights for the backbone (torchvision's resnet18 names), for a fresh run.
    pub backbone_weights: Option<PathBuf>,
    /// A dpvl checkpoint or exported weights to start a fresh run from (all of the network;
    /// the optimiser starts anew).
    pub init_weights: Option<PathBuf>,
    /// Held-out data scored into `val_log.csv` at each epoch's end, at the run's last step, and
    /// when its time budget runs out.
    pub validation: Option<Validation>,
    /// What the network computes in (the default: `auto`'s choice for the CPU).
    pub precision: Precision,
    /// Channels-last memory layout for images and weights.
    pub channels_last: bool,
    /// Set (by a signal handler) to stop the run: it finishes the step it is in, saves a
    /// checkpoint of it and returns [`Interrupted`], so that nothing trained is lost.
    pub stop: Option<Arc<AtomicBool>>,
}

/// The error of a run stopped through [`RunOptions::stop`] before its end: its checkpoint holds
/// every step it ran, and resuming it goes on exactly as if it had never stopped.
#[derive(Debug, Clone, PartialEq)]
pub struct Interrupted {
    /// The steps run in all, which the checkpoint holds.
    pub step: usize,
    pub checkpoint: PathBuf,
}

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "step {} is saved in {}",
            self.step,
            self.checkpoint.display()
        )
    }
}

impl std::error::Error for Interrupted {}

/// Held-out crops scored after every epoch and when a run stops (the paper's Fig. 4 plots the
/// proxy-voting distance per epoch on training and held-out data): `crops` unaugmented crops
/// around the object (at most one per sample), the same ones each time, in evaluation mode.
#[derive(Clone)]
pub struct Validation {
    pub set: std::sync::Arc<TrainingSet>,
    pub crops: usize,
}

impl std::fmt::Debug for Validation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Validation({} crops of {} samples)",
            self.crops,
            self.set.samples.len()
        )
    }
}

pub fn val_log_path(run: &Path) -> PathBuf {
    run.join("val_log.csv")
}

const VAL_HEADER: &str = "epoch,step,seg,vector,proxy_voting,proxy_distance_px";

/// Mean loss terms (seg, vector, proxy voting, proxy distance) over the validation crops.
pub fn validation_losses(model: &Model, v: &Validation, size: BatchSize) -> Result<[f64; 4]> {
    let size = match size {
        BatchSize::Random => BatchSize::Fixed(256, 256),
        fixed => fixed,
    };
    let device = model.vs.device();
    let mut sum = [0f64; 4];
    // More crops than the set has would score its images again and again: an absurd count
    // would make every epoch's end a hang that no budget stops.
    let n = v.crops.min(v.set.samples.len()).max(1);
    for i in 0..n {
        let b = make_batch(&v.set, 0, i, 1, size, None)?.to_device(device);
        let l = tch::no_grad(|| Losses::of(&model.net, &b, false))?;
        for (s, x) in sum.iter_mut().zip(l.values()) {
            *s += x;
        }
    }
    Ok(sum.map(|s| s / n as f64))
}

/// Moves a log that a fresh start under `--resume` would write over (no checkpoint goes with
/// it: it was moved away, or the run was killed before its first) to a name of its own, so
/// that no step's record is lost, and says where.
pub fn set_aside(path: &Path) -> Result<()> {
    if !path.exists() {
        return Ok(());
    }
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    let aside = (0..)
        .map(|n| match n {
            0 => path.with_file_name(format!("{name}.orphaned")),
            n => path.with_file_name(format!("{name}.orphaned.{n}")),
        })
        .find(|p| !p.exists())
        .expect("a free name");
    std::fs::rename(path, &aside)
        .with_context(|| format!("cannot move {} aside", path.display()))?;
    eprintln!(
        "{} had no checkpoint to go with it: kept as {}",
        path.display(),
        aside.display()
    );
    Ok(())
}

/// Keeps the header and the rows of `path` whose first column (a step, or with `step_col` 1 an
/// epoch's last step) is below `start`: the rest belong to steps that will be run again.
fn truncate_log(path: &Path, header: &str, step_col: usize, start: usize) -> Result<()> {
    let mut kept = String::from(header);
    kept.push('\n');
    if start > 0 {
        if let Ok(text) = std::fs::read_to_string(path) {
            for line in text.lines().skip(1) {
                if line
                    .split(',')
                    .nth(step_col)
                    .and_then(|s| s.parse::<usize>().ok())
                    .is_some_and(|s| s < start)
                {
                    kept += line;
                    kept.push('\n');
                }
            }
        }
    }
    // Through a temporary file and a rename: a run killed here keeps its whole log.
    let tmp = path.with_extension("csv.tmp");
    std::fs::write(&tmp, kept)
        .and_then(|()| std::fs::rename(&tmp, path))
        .with_context(|| format!("cannot write {}", path.display()))
}

impl Default for RunOptions {
    fn default() -> Self {
        RunOptions {
            resume: false,
            device: Device::Cpu,
            max_steps: None,
            deadline: None,
            backbone_weights: None,
            init_weights: None,
            validation: None,
            precision: crate::precision::resolve(
                crate::precision::PrecisionChoice::Auto,
                Device::Cpu,
                crate::precision::cpu_has_bf16(),
            )
            .0,
            channels_last: true,
            stop: None,
        }
    }
}

/// What differs between the object a checkpoint was trained on and the one a resume gives
/// (its id or keypoints): switching mid-run would train the later steps towards other
/// keypoints.
fn changed_object(meta: &Meta, object: &ObjectSpec, set: &TrainingSet) -> Option<String> {
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-6 * a.abs().max(b.abs()).max(1.0);
    if meta.obj_id != object.obj_id {
        return Some(format!("object {}, not {}", meta.obj_id, object.obj_id));
    }
    let same_keypoints = meta.keypoints_3d.len() == set.keypoints_3d.len()
        && meta
            .keypoints_3d
            .iter()
            .zip(set.keypoints_3d.iter())
            .all(|(a, b)| close(a[0], b.x) && close(a[1], b.y) && close(a[2], b.z));
    if !same_keypoints {
        return Some("other keypoints: another mesh".into());
    }
    // The diameter and symmetry only score the run, and differ by where they are read
    // (BOP rounds its models_info diameters; a set dpvl wrote holds the mesh's own).
    None
}

/// Refuses a batch that cannot fit in memory, before it is allocated: the batch's images and
/// vector targets are Rust allocations, which abort rather than fail when memory runs out.
/// (Random windows are at most 480x640.)
pub fn check_batch_size(batch: usize, size: &BatchSize) -> Result<()> {
    let (h, w) = size.fixed().unwrap_or((480, 640));
    // Saturating: a batch of 2^52 64x64 windows would wrap to 0 px and pass.
    let pixels = (batch as u64).saturating_mul(h as u64 * w as u64);
    if pixels > MAX_BATCH_PIXELS {
        bail!(
            "a batch of {batch} windows of {h}x{w} is {:.0} Mpx, more than the {:.0} Mpx one step may hold: use a smaller --batch or --size",
            pixels as f64 / 1e6,
            MAX_BATCH_PIXELS as f64 / 1e6
        );
    }
    Ok(())
}

/// Trains, or continues a run when `opts.resume` is set and the run has a checkpoint. Stops
/// after the configured epochs, at `max_steps`, or at the deadline, whichever comes first,
/// always with a final checkpoint; asked to stop before that (`opts.stop`), it checkpoints the
/// step it was in and fails with [`Interrupted`]. `on_step(record, total_steps)` reports
/// progress.
pub fn train(
    set: &TrainingSet,
    object: &ObjectSpec,
    cfg: &TrainConfig,
    run: &Path,
    opts: &RunOptions,
    mut on_step: impl FnMut(&StepRecord, usize),
) -> Result<Model> {
    let (resume, device, max_steps, deadline) =
        (opts.resume, opts.device, opts.max_steps, opts.deadline);
    if cfg.batch == 0 || cfg.epochs == 0 || cfg.checkpoint_every == 0 {
        bail!("batch, epochs and checkpoint interval must be at least 1");
    }
    if max_steps == Some(0) {
        bail!("--max-steps must be at least 1");
    }
    if !(0.0..=1.0).contains(&cfg.background_crops) {
        bail!(
            "the share of background crops must be in [0, 1], got {}",
            cfg.background_crops
        );
    }
    cfg.photometric.check().map_err(anyhow::Error::msg)?;
    if !(cfg.lr.is_finite() && cfg.lr > 0.0) {
        bail!("--lr must be a positive number, got {}", cfg.lr);
    }
    if !(cfg.lr_decay.is_finite() && cfg.lr_decay > 0.0 && cfg.lr_decay <= 1.0) {
        bail!(
            "the learning-rate decay must be in (0, 1], got {}",
            cfg.lr_decay
        );
    }
    if !(cfg.lr_min.is_finite() && cfg.lr_min >= 0.0 && cfg.lr_min <= cfg.lr) {
        bail!(
            "the learning-rate floor must be between 0 and --lr ({}), got {}",
            cfg.lr,
            cfg.lr_min
        );
    }
    if cfg.lr_every_epochs == 0 {
        bail!("--lr-every-epochs must be at least 1");
    }
    if cfg.cosine_steps == Some(0) {
        bail!("--cosine-steps must be at least 1");
    }
    if !cfg.lambda.is_finite() || cfg.lambda < 0.0 {
        bail!("lambda must be a non-negative number, got {}", cfg.lambda);
    }
    if !cfg.vector_loss && cfg.lambda == 0.0 {
        bail!("without the vector loss, lambda must be positive: nothing would train the vectors");
    }
    if cfg.balance == Balance::GradNorm
        && !(cfg.gradnorm_alpha.is_finite() && cfg.gradnorm_lr > 0.0 && cfg.gradnorm_lr.is_finite())
    {
        bail!(
            "GradNorm needs a finite alpha and a positive learning rate, got alpha {} and lr {}",
            cfg.gradnorm_alpha,
            cfg.gradnorm_lr
        );
    }
    if let BatchSize::Fixed(h, w) = cfg.size {
        if h % 8 != 0 || w % 8 != 0 || h == 0 || w == 0 || h.max(w) > MAX_WINDOW_SIDE {
            bail!("--size {h}x{w}: both sides must be positive multiples of 8, at most {MAX_WINDOW_SIDE}");
        }
    }
    if let BatchSize::Zoom(rule) = &cfg.size {
        rule.validate().map_err(anyhow::Error::msg)?;
    }
    check_batch_size(cfg.batch, &cfg.size)?;
    // Checked before anything is written: a batch without its target would fail only at the
    // first step, a validation set without it only after the first epoch.
    let mut sets = std::iter::once(set).chain(opts.validation.as_ref().map(|v| &*v.set));
    if sets.any(|s| s.full_masks != cfg.amodal) {
        bail!(match cfg.amodal {
            true => "an amodal run needs the whole silhouettes of its training and validation sets (TrainingSet::with_full_masks)",
            false => "whole silhouettes were loaded for a run without the amodal head",
        });
    }
    std::fs::create_dir_all(run).with_context(|| format!("cannot create {}", run.display()))?;
    let mut model = Model::with_amodal(device, cfg.seed, cfg.amodal);
    model.set_precision(opts.precision, opts.channels_last);
    let (names, params): (Vec<String>, Vec<Tensor>) = model.parameters().into_iter().unzip();
    let mut adam = Adam::new(&params);
    let ckpt = checkpoint_path(run);
    let mut start = 0;
    let mut gradnorm = (cfg.balance == Balance::GradNorm)
        .then(|| GradNorm::new(2, cfg.gradnorm_alpha, cfg.gradnorm_lr));
    // The run's settings with its cosine's length once sized (`cosine_to_budget`): what the
    // learning rate follows and what the checkpoints store.
    let mut sched = cfg.clone();
    if resume && !ckpt.is_file() {
        // Starting afresh: logs without a checkpoint are kept, not written over.
        set_aside(&log_path(run))?;
        set_aside(&val_log_path(run))?;
    }
    if resume && ckpt.is_file() {
        let (meta, tensors) = checkpoint::load(&ckpt)?;
        if let Some(what) = changed_object(&meta, object, set) {
            bail!(
                "{} was trained on another object ({what}); resume it with the same object and mesh, or choose another --out",
                ckpt.display()
            );
        }
        let saved: TrainConfig = serde_json::from_value(meta.config.clone())
            .with_context(|| format!("{}: unreadable config", ckpt.display()))?;
        if sched.cosine_to_budget && sched.cosine_steps.is_none() {
            sched.cosine_steps = saved.cosine_steps;
        }
        let changed = changed_settings(&saved, &sched)?;
        if !changed.is_empty() {
            bail!(
                "{} was trained with other settings: {}. Resume with the same ones (only --epochs, --max-steps, --minutes and --checkpoint-every may change){}",
                ckpt.display(),
                changed.join(", "),
                schedule_hint(&saved, &sched)
            );
        }
        model.load_weights(&tensors, &ckpt)?;
        tch::no_grad(|| -> Result<()> {
            for (i, n) in names.iter().enumerate() {
                let m = tensors
                    .get(&format!("adam.m.{n}"))
                    .with_context(|| format!("{}: no optimiser state for {n}", ckpt.display()))?;
                let v = tensors
                    .get(&format!("adam.v.{n}"))
                    .with_context(|| format!("{}: no optimiser state for {n}", ckpt.display()))?;
                if m.size() != adam.m[i].size() || v.size() != adam.v[i].size() {
                    bail!(
                        "{}: the optimiser state for {n} has shape {:?}, the network {:?}",
                        ckpt.display(),
                        m.size(),
                        adam.m[i].size()
                    );
                }
                adam.m[i].copy_(&m.to_device(device));
                adam.v[i].copy_(&v.to_device(device));
            }
            Ok(())
        })?;
        adam.t = meta.adam_t;
        start = meta.step;
        if gradnorm.is_some() {
            let g = meta.gradnorm.clone().with_context(|| {
                format!(
                    "{}: a GradNorm run without its task weights",
                    ckpt.display()
                )
            })?;
            g.validate(2)
                .map_err(|e| anyhow::anyhow!("{}: {e}", ckpt.display()))?;
            gradnorm = Some(g);
        }
    } else if !resume && ckpt.is_file() {
        bail!(
            "{} already holds a run; pass --resume to continue it, or choose another --out",
            run.display()
        );
    } else if let Some(theirs) = (!resume)
        .then(|| {
            [log_path(run), val_log_path(run)]
                .into_iter()
                .find(|p| p.exists())
        })
        .flatten()
    {
        // A fresh run starts its logs anew, and these may be someone's own.
        bail!(
            "{} exists but no checkpoint goes with it (someone else's file, or a run stopped before its first checkpoint); remove it or choose another --out",
            theirs.display()
        );
    } else if let Some(w) = &opts.init_weights {
        let (_, tensors) = checkpoint::load(w)?;
        model.load_warm_start(&tensors, w)?;
    } else if let Some(w) = &opts.backbone_weights {
        crate::weights::load_backbone(&mut model, w)?;
    }
    let per_epoch = steps_per_epoch(set, cfg.batch);
    // Saturating: an absurd --epochs means "until --max-steps or --minutes", not 0 steps.
    let total_steps = cfg
        .epochs
        .saturating_mul(per_epoch)
        .min(max_steps.unwrap_or(usize::MAX));
    // Sized now unless the deadline may end the run first and the probe has steps to run in:
    // then until the probe, the rate follows the cosine over the steps (`provisional`).
    let probe_fits = total_steps > start + ProbeTimer::SKIP + ProbeTimer::STEPS;
    if sched.cosine_to_budget && sched.cosine_steps.is_none() && !(deadline.is_some() && probe_fits)
    {
        sched.cosine_steps = Some(total_steps.max(1));
    }
    let provisional = total_steps.max(1);
    // A resumed run given more steps than its cosine was sized to (with a deadline, how many
    // it gets is not known yet).
    let beyond = |n: usize| cfg.cosine_to_budget && deadline.is_none() && n < total_steps;
    if let Some(n) = sched.cosine_steps.filter(|&n| start > 0 && beyond(n)) {
        eprintln!(
            "the run's cosine was sized to {n} steps when it started; the steps after it train at the floor, {:e}",
            cfg.lr_min
        );
    }
    let log = log_path(run);
    truncate_log(&log, LOG_HEADER, 0, start)?;
    let val_log = val_log_path(run);
    if opts.validation.is_some() {
        // Its step column is the step after the epoch's last, so rows before `start` stay.
        truncate_log(&val_log, VAL_HEADER, 1, start + 1)?;
    }
    let mut log_file = std::fs::OpenOptions::new().append(true).open(&log)?;

    let aug = cfg.augment.then(|| AugmentConfig {
        background_crops: cfg.background_crops,
        photometric: cfg.photometric,
        ..Default::default()
    });
    let meta_at = |cfg: &TrainConfig,
                   next_step: usize,
                   adam_t: i64,
                   gradnorm: &Option<GradNorm>|
     -> Result<Meta> {
        let c = set.samples[0].camera;
        Ok(Meta {
            format: checkpoint::FORMAT.into(),
            obj_id: object.obj_id,
            keypoints_3d: set.keypoints_3d.iter().map(|k| [k.x, k.y, k.z]).collect(),
            diameter: object.diameter,
            symmetric: object.symmetric,
            model_box: Some(object.model_box),
            camera_k: c.k_row_major(),
            image_size: set.image_size,
            config: serde_json::to_value(cfg)?,
            step: next_step,
            adam_t,
            gradnorm: gradnorm.clone(),
            precision: opts.precision,
            zoom_input: None,
        })
    };
    // What loading checks, checked before the first step: a checkpoint the run could not read
    // back would leave hours of training unusable.
    meta_at(&sched, start, adam.t, &gradnorm)?
        .check()
        .map_err(|e| {
            anyhow::anyhow!(
                "cannot train object {}: its checkpoints could not be read back ({e})",
                object.obj_id
            )
        })?;
    let save = |model: &Model,
                adam: &Adam,
                gradnorm: &Option<GradNorm>,
                cfg: &TrainConfig,
                next_step: usize|
     -> Result<()> {
        let mut named: Vec<(String, Tensor)> = model
            .variables()
            .into_iter()
            .map(|(n, t)| (format!("model.{n}"), t))
            .collect();
        for (i, n) in names.iter().enumerate() {
            named.push((format!("adam.m.{n}"), adam.m[i].shallow_clone()));
            named.push((format!("adam.v.{n}"), adam.v[i].shallow_clone()));
        }
        let meta = meta_at(cfg, next_step, adam.t, gradnorm)?;
        checkpoint::save(&ckpt, &meta, &named)
    };

    let mut interrupted = None;
    std::thread::scope(|scope| -> Result<()> {
        let (send, receive) = std::sync::mpsc::sync_channel::<Result<Batch>>(2);
        let producer = scope.spawn(move || {
            for step in start..total_steps {
                let b = make_batch(set, cfg.seed, step, cfg.batch, cfg.size, aug.as_ref());
                if send.send(b).is_err() {
                    break;
                }
            }
        });
        let mut last_saved = start;
        let mut probe = ProbeTimer::new(start);
        for step in start..total_steps {
            let t0 = Instant::now();
            let batch = match receive.recv().context("the batch producer stopped")? {
                Ok(b) => b.to_device(device),
                Err(e) => {
                    // The steps since the last checkpoint are not lost to the data's fault.
                    if step > last_saved {
                        save(&model, &adam, &gradnorm, &sched, step)?;
                    }
                    return Err(e.context(format!(
                        "training stopped before step {step}: {} holds the steps before it",
                        ckpt.display()
                    )));
                }
            };
            let epoch = step / per_epoch;
            let lr = match sched.cosine_steps {
                None if sched.cosine_to_budget => warmed_up(
                    cosine_learning_rate(sched.lr, sched.lr_min, provisional, step),
                    step,
                    sched.warmup_steps,
                ),
                _ => sched.learning_rate(step, epoch),
            };
            for p in &params {
                let mut g = p.grad();
                if g.defined() {
                    let _ = g.zero_();
                }
            }
            let l = Losses::of(&model.net, &batch, true)?;
            let [seg, vector, pv, dist] = l.values();
            let tasks = [
                l.seg.shallow_clone(),
                l.vector_task(cfg.lambda, cfg.vector_loss),
            ];
            let (total, weights) = match &mut gradnorm {
                None => (&tasks[0] + &tasks[1], [1.0, 1.0]),
                Some(g) => {
                    let total = g.weighted_total(&tasks);
                    let s = g.step(&tasks, model.net.last_shared_weight())?;
                    (total, [s.weights[0], s.weights[1]])
                }
            };
            let total_v = total.double_value(&[]);
            if !total_v.is_finite() {
                let kept = match ckpt.is_file() {
                    true => format!(
                        "The last good checkpoint, {}, is from step {last_saved}",
                        ckpt.display()
                    ),
                    false => "No checkpoint had been written yet".to_string(),
                };
                bail!(
                    "the loss is {total_v} at step {step} (seg {seg}, vector {vector}, proxy voting {pv}); training stopped. {kept}"
                );
            }
            crate::network::guard_memory("the backward pass", || {
                total.backward();
                Ok(())
            })?;
            adam.step(&params, lr);
            let rec = StepRecord {
                step,
                epoch,
                lr,
                seg,
                vector,
                proxy_voting: pv,
                proxy_distance_px: dist,
                total: total_v,
                images_per_s: cfg.batch as f64 / t0.elapsed().as_secs_f64(),
                weight_seg: weights[0],
                weight_vector: weights[1],
            };
            writeln!(
                log_file,
                "{},{},{},{},{},{},{},{},{},{},{}",
                rec.step,
                rec.epoch,
                rec.lr,
                rec.seg,
                rec.vector,
                rec.proxy_voting,
                rec.proxy_distance_px,
                rec.total,
                rec.images_per_s,
                rec.weight_seg,
                rec.weight_vector
            )?;
            on_step(&rec, total_steps);
            let done = step + 1;
            if let (Some(d), None, true) = (deadline, sched.cosine_steps, cfg.cosine_to_budget) {
                if let Some(per_step) = probe.seconds_per_step(done) {
                    let left = d.saturating_duration_since(Instant::now()).as_secs_f64();
                    let fits = done + (left / per_step) as usize;
                    sched.cosine_steps = Some(fits.min(total_steps).max(done + 1));
                }
            }
            let out_of_time = deadline.is_some_and(|d| Instant::now() >= d);
            // Checked once per step, after it: a step is never cut in half. A run at its end
            // (its last step, or its deadline) ends as it would have anyway.
            let stop_asked = done < total_steps
                && !out_of_time
                && opts.stop.as_ref().is_some_and(|s| s.load(Ordering::SeqCst));
            if let Some(v) = &opts.validation {
                // Also when the time runs out, so that a run budgeted in minutes ends with the
                // held-out loss of the weights it saves, not that of the last epoch's end.
                if done % per_epoch == 0 || done == total_steps || out_of_time {
                    let [vs, vv, vp, vd] = match validation_losses(&model, v, cfg.size) {
                        Ok(losses) => losses,
                        Err(e) => {
                            save(&model, &adam, &gradnorm, &sched, done)?;
                            return Err(e.context(format!(
                                "the held-out validation after step {done} failed: {} holds every step",
                                ckpt.display()
                            )));
                        }
                    };
                    let mut f = std::fs::OpenOptions::new().append(true).open(&val_log)?;
                    writeln!(f, "{epoch},{done},{vs},{vv},{vp},{vd}")?;
                }
            }
            if done % cfg.checkpoint_every == 0 || done == total_steps || out_of_time || stop_asked
            {
                save(&model, &adam, &gradnorm, &sched, done)?;
                last_saved = done;
            }
            if stop_asked {
                interrupted = Some(done);
                break;
            }
            if out_of_time {
                break;
            }
        }
        drop(receive);
        let _ = producer.join();
        Ok(())
    })?;
    if let Some(step) = interrupted {
        return Err(Interrupted {
            step,
            checkpoint: ckpt,
        }
        .into());
    }
    Ok(model)
}

/// Running intersection and union of the object class over several images.
#[derive(Default)]
struct Iou {
    intersection: u64,
    union: u64,
}

impl Iou {
    /// Adds one image: `images` `[1, 3, H, W]`, `mask` its ground truth over the top-left
    /// `h x w` pixels (the rest is padding, not scored).
    fn add(
        &mut self,
        model: &Model,
        images: &Tensor,
        (h, w): (i64, i64),
        mask: impl Iterator<Item = bool>,
    ) -> Result<()> {
        let pred = tch::no_grad(|| {
            model
                .net
                .forward_t(&images.to_device(model.vs.device()), false)
        })?
        .segmentation
        .argmax(1, false)
        .narrow(1, 0, h)
        .narrow(2, 0, w)
        .flatten(0, -1)
        .to_device(Device::Cpu);
        for (p, m) in Vec::<i64>::try_from(&pred)?.iter().zip(mask) {
            let p = *p == 1;
            self.intersection += (p && m) as u64;
            self.union += (p || m) as u64;
        }
        Ok(())
    }

    fn value(&self) -> f64 {
        if self.union == 0 {
            1.0
        } else {
            self.intersection as f64 / self.union as f64
        }
    }
}

/// Segmentation IoU (object class, argmax) on crops of `size` around the object, made as
/// training batches are but without augmentation (`count` of them, samples drawn with a fixed
/// seed): the network's accuracy in the regime it was trained in.
pub fn segmentation_iou_crops(
    model: &Model,
    set: &TrainingSet,
    count: usize,
    size: BatchSize,
) -> Result<f64> {
    let mut iou = Iou::default();
    for i in 0..count {
        let b = make_batch(set, 0, i, 1, size, None)?;
        let mask = Vec::<f32>::try_from(b.masks.flatten(0, -1))?;
        let (h, w) = (b.images.size()[2], b.images.size()[3]);
        iou.add(model, &b.images, (h, w), mask.iter().map(|&m| m > 0.5))?;
    }
    Ok(iou.value())
}

/// Segmentation IoU (object class, argmax) over whole images of `set` (its first `count`
/// samples, in order), as a check on held-out data.
pub fn segmentation_iou(model: &Model, set: &TrainingSet, count: usize) -> Result<f64> {
    let mut iou = Iou::default();
    for i in 0..count.min(set.samples.len()) {
        let s = set.load_or_next(i)?;
        let (w, h) = s.image.dimensions();
        let (w, h) = (w as i64, h as i64);
        let raw = s.image.as_raw();
        let planar: Vec<f32> = (0..3)
            .flat_map(|c| raw.iter().skip(c).step_by(3).map(|&v| v as f32 / 255.0))
            .collect();
        // The network takes sides that are multiples of its stride (8): pad right and below.
        let x = Tensor::from_slice(&planar)
            .view([1, 3, h, w])
            .constant_pad_nd([0, (8 - w % 8) % 8, 0, (8 - h % 8) % 8]);
        iou.add(model, &x, (h, w), s.mask.iter().copied())?;
    }
    Ok(iou.value())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Weights load from fp32, bf16 or fp16 tensors; integer or non-finite ones are refused
    /// with the tensor's name.
    #[test]
    fn weights_are_checked_on_load() {
        let source = Model::new(Device::Cpu, 1);
        let saved =
            |f: &dyn Fn(&str, Tensor) -> Tensor| -> std::collections::HashMap<String, Tensor> {
                source
                    .variables()
                    .into_iter()
                    .map(|(n, t)| (format!("model.{n}"), f(&n, t.copy())))
                    .collect()
            };
        let path = Path::new("w.safetensors");
        let mut m = Model::new(Device::Cpu, 2);
        m.load_weights(&saved(&|_, t| t.to_kind(tch::Kind::BFloat16)), path)
            .unwrap();
        let a = &m.vs.variables()["conv8s.0.weight"];
        let b = &source.vs.variables()["conv8s.0.weight"];
        let rel = ((a - b).abs().max() / b.abs().max()).double_value(&[]);
        assert!(
            rel < 1e-2,
            "bf16 weights load to within bf16's precision: {rel}"
        );
        let nan = saved(&|n, t| {
            if n == "conv8s.0.weight" {
                t * f64::NAN
            } else {
                t
            }
        });
        let e = m.load_weights(&nan, path).unwrap_err().to_string();
        assert!(e.contains("conv8s.0.weight") && e.contains("NaN"), "{e}");
        let ints = saved(&|n, t| {
            if n == "convraw.3.bias" {
                t.to_kind(tch::Kind::Int)
            } else {
                t
            }
        });
        let e = m.load_weights(&ints, path).unwrap_err().to_string();
        assert!(
            e.contains("convraw.3.bias") && e.contains("not as floating-point"),
            "{e}"
        );
    }

    /// A warm start of an amodal network from a file without the head: every shared weight
    /// is the file's and the head keeps its fresh draw. A strict load refuses the same file,
    /// and a network without the head refuses a file with one, unless warm-started. The head
    /// leaves the shared weights' initialisation as it is.
    #[test]
    fn an_amodal_warm_start_takes_the_shared_weights_and_a_fresh_head() {
        let source = Model::new(Device::Cpu, 1);
        let file = |m: &Model| -> std::collections::HashMap<String, Tensor> {
            m.variables()
                .into_iter()
                .map(|(n, t)| (format!("model.{n}"), t.copy()))
                .collect()
        };
        let path = Path::new("w.safetensors");
        let fresh = Model::with_amodal(Device::Cpu, 2, true);
        let mut m = Model::with_amodal(Device::Cpu, 2, true);
        m.load_warm_start(&file(&source), path).unwrap();
        let (mine, theirs, new) = (
            m.vs.variables(),
            source.vs.variables(),
            fresh.vs.variables(),
        );
        assert_eq!(mine.len(), theirs.len() + 2, "the head's weight and bias");
        for (name, t) in &mine {
            match theirs.get(name) {
                Some(s) => assert!(t.equal(s), "{name} is not the file's"),
                None => {
                    assert!(name.starts_with("amodal."), "{name}");
                    assert!(t.equal(&new[name]), "{name} is not the fresh draw");
                    assert!(t.abs().sum(tch::Kind::Double).double_value(&[]) > 0.0);
                }
            }
        }
        let e = Model::with_amodal(Device::Cpu, 2, true)
            .load_weights(&file(&source), path)
            .unwrap_err()
            .to_string();
        assert!(e.contains("amodal"), "{e}");
        let e = Model::new(Device::Cpu, 3)
            .load_weights(&file(&m), path)
            .unwrap_err()
            .to_string();
        assert!(e.contains("amodal head"), "{e}");
        // A warm start may drop the head: the rest is the file's.
        let mut plain = Model::new(Device::Cpu, 3);
        plain.load_warm_start(&file(&m), path).unwrap();
        assert!(plain.same_values(&source));
        // The head draws after the shared weights: the same seed, the same start.
        let with_head = Model::with_amodal(Device::Cpu, 7, true).vs.variables();
        for (name, t) in Model::new(Device::Cpu, 7).vs.variables() {
            assert!(t.equal(&with_head[&name]), "{name} moved with the head");
        }
    }

    /// The amodal head's cross-entropy on the whole silhouettes joins the segmentation task,
    /// and a batch without them is refused rather than trained without its target.
    #[test]
    fn the_amodal_loss_joins_the_segmentation_task() {
        let m = Model::with_amodal(Device::Cpu, 4, true);
        let opts = (tch::Kind::Float, Device::Cpu);
        let (b, h, w) = (2, 32, 32);
        let masks = Tensor::rand([b, h, w], opts)
            .gt(0.7)
            .to_kind(tch::Kind::Float);
        let whole = (&masks + Tensor::rand([b, h, w], opts).gt(0.5)).clamp(0.0, 1.0);
        let mut batch = Batch {
            images: Tensor::rand([b, 3, h, w], opts),
            masks: masks.shallow_clone(),
            vectors: Tensor::zeros([b, 18, h, w], opts),
            keypoints: Tensor::rand([b, 9, 2], opts) * 32.0,
            full_masks: Some(whole.shallow_clone()),
        };
        let l = Losses::of(&m.net, &batch, false).unwrap();
        let out = m.net.forward_t(&batch.images, false).unwrap();
        let want = crate::loss::segmentation_loss(&out.segmentation, &masks)
            + crate::loss::segmentation_loss(out.amodal.as_ref().unwrap(), &whole);
        let (got, want) = (l.seg.double_value(&[]), want.double_value(&[]));
        assert!((got - want).abs() < 1e-6 * want, "{got} against {want}");
        assert_eq!(out.amodal.unwrap().size(), vec![b, 2, h, w]);
        batch.full_masks = None;
        assert!(Losses::of(&m.net, &batch, false).is_err());
        let plain = Model::new(Device::Cpu, 4);
        assert!(plain
            .net
            .forward_t(&batch.images, false)
            .unwrap()
            .amodal
            .is_none());
        batch.full_masks = Some(whole);
        assert!(Losses::of(&plain.net, &batch, false).is_err());
    }

    #[test]
    fn initialisation_depends_on_the_seed_only() {
        // Built concurrently, as tests and experiments do: each seed still gives its weights.
        let (a, b) = std::thread::scope(|s| {
            let a = s.spawn(|| Model::new(Device::Cpu, 5));
            let b = s.spawn(|| Model::new(Device::Cpu, 5));
            let _noise = s.spawn(|| Tensor::rand([1000], (tch::Kind::Float, Device::Cpu)));
            (a.join().unwrap(), b.join().unwrap())
        });
        assert!(a.same_values(&b));
        assert!(!a.same_values(&Model::new(Device::Cpu, 6)));
        let vars = a.vs.variables();
        assert!(vars["resnet18_8s.bn1.weight"]
            .equal(&Tensor::ones([64], (tch::Kind::Float, Device::Cpu))));
        let w = &vars["resnet18_8s.layer1.0.conv1.weight"];
        let bound = 1.0 / (64.0f64 * 9.0).sqrt();
        assert!(w.abs().max().double_value(&[]) <= bound);
        assert!(w.std(true).double_value(&[]) > bound / 3.0);
    }
}
