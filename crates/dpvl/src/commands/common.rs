//! What every command may use: progress bars, time budgets, device, precision and size
//! parsing, the inference flags that `predict`, `eval` and `demo` share, and the object and
//! synthetic sets that the training commands share. No command module imports another; they
//! meet here.

use crate::silhouette_depth::{DepthSearch, PoseSearch};
use anyhow::{bail, Context, Result};
use dpvl_data::bop::read_models_info;
use dpvl_data::{BopDataset, Mesh};
use dpvl_net::precision::{self, Precision, PrecisionChoice};
use dpvl_net::samples::BatchSize;
use dpvl_net::train::ObjectSpec;
use dpvl_render::background::Backgrounds;
use dpvl_render::dataset::{write_synthetic_dataset, SynthJob};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
use std::time::Duration;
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
    let most = dpvl_net::samples::MAX_WINDOW_SIDE;
    if h == 0 || w == 0 || h % 8 != 0 || w % 8 != 0 || h.max(w) > most {
        bail!("--size {s}: both sides must be positive multiples of 8, at most {most}");
    }
    Ok(BatchSize::Fixed(h, w))
}

/// A clap parser for a share (`--truncation`, `--min-component-share`): a finite number from 0
/// to 1, so that NaN cannot slip through a clamp into every sample.
pub fn parse_share(s: &str) -> std::result::Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if (0.0..=1.0).contains(&v) => Ok(v),
        Ok(v) => Err(format!("{v} is not a share: expected a number from 0 to 1")),
        Err(e) => Err(e.to_string()),
    }
}

/// A clap parser for a locator scale: above 0 and at most 2, as the predictor takes it (checked
/// here too, so that a bad one is a usage error, not one per image).
pub fn parse_locator_scale(s: &str) -> std::result::Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if crate::predict::is_locator_scale(v) => Ok(v),
        Ok(v) => Err(format!("{v}: expected a number above 0 and at most 2")),
        Err(e) => Err(e.to_string()),
    }
}

/// A clap parser for a band: a number above 0, `inf` included.
pub fn parse_band(s: &str) -> std::result::Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v > 0.0 => Ok(v),
        Ok(v) => Err(format!("{v}: expected a number above 0 (inf: no band)")),
        Err(e) => Err(e.to_string()),
    }
}

/// A clap parser for a threshold on a share: a number, 0 or more, `inf` included.
pub fn parse_threshold(s: &str) -> std::result::Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v >= 0.0 => Ok(v),
        Ok(v) => Err(format!("{v}: expected a number, 0 or more (inf: always)")),
        Err(e) => Err(e.to_string()),
    }
}

/// A clap parser for a weight: a finite number, 0 or more.
pub fn parse_weight(s: &str) -> std::result::Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(v),
        Ok(v) => Err(format!("{v}: expected a finite number, 0 or more")),
        Err(e) => Err(e.to_string()),
    }
}

/// A zoom-in window's side (`--zoom-input`): what the network's input may be.
pub fn parse_zoom_input(s: &str) -> std::result::Result<u32, String> {
    let n: u32 = s
        .parse()
        .map_err(|_| format!("'{s}' is not a whole number of pixels"))?;
    dpvl_geometry::crop::check_input(n)?;
    Ok(n)
}

/// A clap parser for a count of runs, steps or images that must not be 0 (a benchmark of 0
/// runs would print a median of nothing as 0 ms, or a rate of infinity).
pub fn parse_count(s: &str) -> std::result::Result<usize, String> {
    match parse_repeats(s)? {
        0 => Err("must be at least 1".into()),
        n => Ok(n),
    }
}

/// A clap parser for a limit that 0 would make empty (`--max-images 0`, `--max-steps 0`):
/// refused at once rather than after the work before it.
pub fn parse_nonzero(s: &str) -> std::result::Result<usize, String> {
    match s.parse::<usize>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(e) => Err(e.to_string()),
    }
}

/// A clap parser's core for `N` comma-separated numbers (`--jitter`, `--box`); `names` says
/// what they are in the message when the count is wrong.
pub fn parse_numbers<T: std::str::FromStr, const N: usize>(
    s: &str,
    names: &str,
) -> std::result::Result<[T; N], String>
where
    T::Err: std::fmt::Display,
{
    let v: Vec<T> = s
        .split(',')
        .map(|x| x.trim().parse::<T>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| format!("'{s}': {e}"))?;
    let n = v.len();
    v.try_into()
        .map_err(|_| format!("'{s}': expected {N} numbers ({names}), got {n}"))
}

/// Refuses a training or held-out set size that no dataset can hold, naming its flag.
pub fn check_image_counts(train_images: usize, test_images: usize) -> Result<()> {
    for (flag, count) in [
        ("--train-images", train_images),
        ("--test-images", test_images),
    ] {
        dpvl_render::dataset::check_count(count).map_err(|e| anyhow::anyhow!("{flag}: {e}"))?;
    }
    Ok(())
}

/// The most repetitions a benchmark takes: far more than any timing needs, and few enough
/// that counting them cannot overflow or allocate absurdly.
pub const MAX_REPEATS: usize = 100_000;

/// A count of repetitions that may be 0 (a warm-up), at most [`MAX_REPEATS`].
pub fn parse_repeats(s: &str) -> std::result::Result<usize, String> {
    match s.parse::<usize>() {
        Ok(n) if n > MAX_REPEATS => Err(format!("{n}: at most {MAX_REPEATS}")),
        Ok(n) => Ok(n),
        Err(e) => Err(e.to_string()),
    }
}

/// A minutes flag (`flag`, for the message) as a time budget: a positive, finite number, capped at a year so that adding
/// it to a clock reading cannot overflow.
pub fn minutes_budget(flag: &str, minutes: f64) -> Result<Duration> {
    if !(minutes.is_finite() && minutes > 0.0) {
        bail!("{flag} must be a positive number");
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

/// An error when `output` is one of `inputs` (the same file, however it is spelled, or a hard
/// link to it).
pub fn refuse_to_overwrite(output: &Path, inputs: &[&Path]) -> Result<()> {
    let same = |a: &Path, b: &Path| match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y || same_inode(&x, &y),
        _ => false,
    };
    if let Some(input) = inputs.iter().find(|i| same(output, i)) {
        bail!(
            "{} would overwrite the input {}; choose another --out",
            output.display(),
            input.display()
        );
    }
    Ok(())
}

#[cfg(unix)]
fn same_inode(a: &Path, b: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (a.metadata(), b.metadata()) {
        (Ok(x), Ok(y)) => x.dev() == y.dev() && x.ino() == y.ino(),
        _ => false,
    }
}

#[cfg(not(unix))]
fn same_inode(_: &Path, _: &Path) -> bool {
    false
}

/// A progress bar for a stage of a long job: position, message, elapsed time and ETA.
pub fn bar(len: usize, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len as u64);
    pb.set_style(
        ProgressStyle::with_template(&format!(
            "{what} {{bar:30}} {{pos}}/{{len}} {{msg}} [{{elapsed_precise}} < {{eta_precise}}]"
        ))
        .expect("valid template"),
    );
    pb
}

/// The inference settings shared by `predict`, `eval` and `demo`.
#[derive(clap::Args, Clone, Debug)]
pub struct PredictFlags {
    /// plain: EPnP + refinement; uncertainty: refinement weighted by the voting covariances.
    #[arg(long, value_enum, default_value_t = crate::predict::PnpMode::Plain)]
    pub pnp: crate::predict::PnpMode,
    /// Fewer predicted object pixels than this: "not found".
    #[arg(long, default_value_t = 30)]
    pub min_foreground: usize,
    /// Keep only mask regions with at least this share of the largest region's pixels (0 keeps all).
    #[arg(long, default_value_t = 0.0, value_parser = parse_share)]
    pub min_component_share: f64,
    /// For a checkpoint trained on zoom-in crops: run the network on the whole image instead
    /// of locating the object and zooming in (for comparison).
    #[arg(long)]
    pub no_zoom: bool,
    /// Zoom-in: how many of the locator's mask regions (largest first) to zoom in on; the one
    /// whose votes agree best (the mean inlier ratio) is kept.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u16).range(1..=64))]
    pub locator_candidates: u16,
    /// Zoom-in: how many times the window may be redrawn on the zoomed mask's own box (0: the
    /// locator's box only).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u16).range(0..=8))]
    pub zoom_refinements: u16,
    /// Zoom-in: the image scales the locator looks at, comma-separated (default: the one the
    /// checkpoint was trained with).
    #[arg(long, value_delimiter = ',', value_parser = parse_locator_scale)]
    pub locator_scales: Vec<f64>,
    /// Zoom-in: the window's side in pixels (default: the one the model file gives, else its
    /// training input). A larger side shows the object at more detail than the network was
    /// trained on (docs/EXPERIMENTS.md, "A larger window at inference").
    #[arg(long, value_parser = parse_zoom_input, conflicts_with = "no_zoom")]
    pub zoom_input: Option<u32>,
    /// Zoom-in: how many more windows on the found object (other scales and rotations) join
    /// the vote, 0 to 6 (test-time augmentation).
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u8).range(0..=6))]
    pub test_time_windows: u8,
    /// Keep PnP's distance as it is. By default, wherever the object's mesh is known (eval's
    /// dataset, predict's --model, the demo), the object moves along PnP's ray to the distance
    /// at which its rendered silhouette fits the predicted mask best: PnP on 9 keypoints gets
    /// the depth wrong by several percent, which is what fails ADD(-S).
    #[arg(long)]
    pub no_silhouette_depth: bool,
    /// Keep PnP's rotation: refine the distance alone. By default the object is then also
    /// turned (and moved along its ray) to where its silhouette fits the mask best, held by
    /// the keypoints' reprojection error: a local search of 8 renders a round, which corrects
    /// about half of PnP's rotation error (docs/EXPERIMENTS.md).
    #[arg(long)]
    pub no_silhouette_pose: bool,
    /// The silhouette's pose search: what a squared pixel of keypoint error costs, in
    /// silhouette pixels (default: `PoseSearch`'s).
    #[arg(long, value_parser = parse_weight, conflicts_with_all = ["no_silhouette_pose", "no_silhouette_depth"])]
    pub silhouette_keypoint_weight: Option<f64>,
    /// The silhouette's searches: a silhouette pixel outside the mask costs only within this
    /// share of the mask box's side from the mask; farther ones are taken for hidden by an
    /// occluder (`inf`: every pixel outside costs, as before 0.1 became the default).
    #[arg(long, value_parser = parse_band, conflicts_with = "no_silhouette_depth")]
    pub silhouette_outside_band: Option<f64>,
    /// The silhouette's pose search: start from --pnp's pose alone (the fastest). By default
    /// it ranks the PnP modes' poses and the 9 with one keypoint left out, searches from the
    /// best 2 and keeps the better fit (2.5x the time of one start, docs/BENCHMARKS.md).
    #[arg(long, conflicts_with_all = ["no_silhouette_pose", "no_silhouette_depth"])]
    pub silhouette_one_start: bool,
    /// The silhouette's pose search: search from the two PnP modes' poses alone, without the
    /// ones with a keypoint left out (the search before those, for comparison).
    #[arg(long, conflicts_with_all = ["no_silhouette_pose", "no_silhouette_depth", "silhouette_one_start"])]
    pub silhouette_no_leave_one_out: bool,
    /// The silhouette's pose search: search from this many of the ranked starts (default:
    /// `PoseSearch`'s, 2; at most as many as there are candidates), each costing about as
    /// much as the first. 1 still ranks the candidates and searches from the best, where
    /// --silhouette-one-start searches from --pnp's pose alone.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=11), conflicts_with_all = ["no_silhouette_pose", "no_silhouette_depth", "silhouette_one_start"])]
    pub silhouette_starts: Option<u32>,
    /// For a model with the amodal head (`train --amodal`): the silhouette searches judge by
    /// its whole mask when the visible mask has fewer than this share of its pixels, else by
    /// the visible mask (0: never the whole mask; inf, the default: whenever the whole mask is
    /// at least as large as the visible one).
    #[arg(long, value_parser = parse_threshold, conflicts_with = "no_silhouette_depth")]
    pub silhouette_whole_below: Option<f64>,
    #[command(flatten)]
    pub run: RunFlags,
}

impl PredictFlags {
    pub fn options(&self) -> crate::predict::PredictOptions {
        crate::predict::PredictOptions {
            pnp: self.pnp,
            min_foreground: self.min_foreground,
            min_component_share: self.min_component_share,
            zoom: !self.no_zoom,
            locator_candidates: self.locator_candidates as usize,
            zoom_refinements: self.zoom_refinements as usize,
            locator_scales: self.locator_scales.clone(),
            zoom_input: self.zoom_input,
            test_time_windows: self.test_time_windows as usize,
            silhouette_depth: (!self.no_silhouette_depth).then(|| DepthSearch {
                pose: (!self.no_silhouette_pose).then(|| {
                    let d = PoseSearch::default();
                    let ps = PoseSearch {
                        keypoint_weight: self
                            .silhouette_keypoint_weight
                            .unwrap_or(d.keypoint_weight),
                        leave_one_out: !self.silhouette_no_leave_one_out,
                        starts: self.silhouette_starts.map_or(d.starts, |n| n as usize),
                        ..d
                    };
                    if self.silhouette_one_start {
                        ps.one_start()
                    } else {
                        ps
                    }
                }),
                outside_band: self
                    .silhouette_outside_band
                    .unwrap_or(DepthSearch::default().outside_band),
                ..Default::default()
            }),
            whole_mask_below: self
                .silhouette_whole_below
                .unwrap_or(crate::predict::PredictOptions::default().whole_mask_below),
            ..Default::default()
        }
    }
}

/// Where and in what precision the network runs.
#[derive(clap::Args, Clone, Debug)]
pub struct RunFlags {
    /// cpu or cuda.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// fp32, bf16 (autocast: convolutions in bfloat16, fp32 weights and losses), or auto:
    /// bf16 on CUDA and on CPUs with AMX-BF16 or AVX512-BF16, fp32 elsewhere.
    #[arg(long, default_value = "auto")]
    pub precision: PrecisionChoice,
}

impl RunFlags {
    /// The device, and the precision chosen for it (said on stderr).
    pub fn resolve(&self) -> Result<(Device, Precision)> {
        let device = parse_device(&self.device)?;
        Ok((device, resolve_precision(self.precision, device)))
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
            let id = crate::synth::object_id_from_path(&p).unwrap_or(1);
            (p, id)
        }
    };
    let mesh = Mesh::read_ply(&path)?;
    let spec = object_spec(&mesh, &path, id)?;
    Ok((mesh, spec))
}

/// The id, diameter and symmetry of object `id` whose mesh, read from `path`, is `mesh`: the
/// diameter and symmetries from a `models_info.json` beside the file when it lists the id (BOP
/// gives them there), else the mesh's own diameter and no symmetry.
pub fn object_spec(mesh: &Mesh, path: &Path, id: u32) -> Result<ObjectSpec> {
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
    Ok(ObjectSpec {
        obj_id: id,
        diameter,
        symmetric,
        model_box: mesh_box(mesh),
    })
}

/// The marker [`synth_once`] writes last into a finished set, holding its settings.
const SYNTH_STAMP: &str = ".dpvl-experiment-data";

/// What [`synth_once`] records of a set: its count, seed and other settings.
pub fn synth_stamp(job: &SynthJob, settings: &str) -> String {
    format!("count {} seed {}{settings}\n", job.count, job.seed)
}

/// Whether `dir` holds a finished set of [`synth_once`]'s made with these settings (`Some(true)`)
/// or with others (`Some(false)`); `None` when it holds no finished set.
fn made_with(dir: &Path, job: &SynthJob, settings: &str) -> Option<bool> {
    let stamp = std::fs::read_to_string(dir.join(SYNTH_STAMP)).ok()?;
    Some(stamp == synth_stamp(job, settings))
}

/// Whether `dir` exists and holds anything: a folder a command may not take for its own.
pub fn holds_files(dir: &Path) -> Result<bool> {
    holds_files_besides(dir, None)
}

/// [`holds_files`], not counting the temporary file of `marker` that [`write_whole`] leaves
/// when killed before its rename: the folder's first write, so it holds nothing else.
pub fn holds_files_besides(dir: &Path, marker: Option<&str>) -> Result<bool> {
    if !dir.exists() {
        return Ok(false);
    }
    let entries =
        std::fs::read_dir(dir).with_context(|| format!("cannot read {}", dir.display()))?;
    let torn = marker.map(|m| whole_tmp(&dir.join(m)));
    Ok(entries
        .filter_map(|e| e.ok())
        .any(|e| torn.as_ref() != Some(&e.path())))
}

/// Where [`write_whole`] writes `path` before its rename.
fn whole_tmp(path: &Path) -> PathBuf {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    PathBuf::from(tmp)
}

/// Writes `text` to `path` whole or not at all (a temporary file, then a rename): a stamp or
/// marker torn by a kill would read as another command's, or other settings'.
pub fn write_whole(path: &Path, text: &str) -> Result<()> {
    let tmp = whole_tmp(path);
    std::fs::write(&tmp, text)
        .and_then(|()| std::fs::rename(&tmp, path))
        .with_context(|| format!("cannot write {}", path.display()))
}

/// Removes everything in `dir` but its `marker`, the file that says the folder is a
/// command's own: a kill part way leaves the marker, so that the rerun still takes the
/// folder for its own and clears the rest, where it refused a folder of files and no marker.
pub fn clear_all_but(dir: &Path, marker: &str) -> Result<()> {
    // A link is replaced by a folder of its own with the marker, as removing the folder did:
    // what it points to is not ours to empty.
    if std::fs::symlink_metadata(dir).is_ok_and(|m| m.file_type().is_symlink()) {
        let kept = std::fs::read(dir.join(marker)).ok();
        std::fs::remove_file(dir)
            .and_then(|()| std::fs::create_dir(dir))
            .with_context(|| format!("cannot replace the link {}", dir.display()))?;
        if let Some(bytes) = kept {
            std::fs::write(dir.join(marker), bytes)
                .with_context(|| format!("cannot write in {}", dir.display()))?;
        }
        return Ok(());
    }
    let entries =
        std::fs::read_dir(dir).with_context(|| format!("cannot read {}", dir.display()))?;
    for e in entries {
        let e = e.with_context(|| format!("cannot read {}", dir.display()))?;
        if e.file_name() == marker {
            continue;
        }
        let p = e.path();
        // Not following a link: removing one removes the link, never what it points to.
        if e.file_type().is_ok_and(|t| t.is_dir()) {
            std::fs::remove_dir_all(&p)
        } else {
            std::fs::remove_file(&p)
        }
        .with_context(|| format!("cannot remove {}", p.display()))?;
    }
    Ok(())
}

/// Writes a synthetic set unless `dir` already holds a finished one made with the same
/// settings (a marker written last records them).
pub fn synth_once(dir: &Path, job: &SynthJob, what: &str, settings: &str) -> Result<()> {
    if made_with(dir, job, settings) == Some(true) {
        return Ok(());
    }
    let marker = dir.join(SYNTH_STAMP);
    let stamp = synth_stamp(job, settings);
    // Only a set this function began may be removed: its stamp is written before the first
    // image (and replaced once the set is finished), so a folder without one is not ours.
    if !marker.is_file() && holds_files_besides(dir, Some(SYNTH_STAMP))? {
        bail!(
            "{} holds files but no {SYNTH_STAMP}: dpvl did not write it (or an older dpvl was stopped while writing it); nothing was removed: remove it yourself, or choose another --out",
            dir.display()
        );
    }
    // A set of ours with something of the user's put inside it later is not ours to remove.
    if let Some(f) = dpvl_render::dataset::first_foreign_file(dir, SYNTH_STAMP)? {
        bail!(
            "{} holds {}, which dpvl did not write; nothing was removed: move it out, or choose another folder",
            dir.display(),
            f.display()
        );
    }
    // What writing would refuse, refused before the old set is removed: an absurd count must
    // not cost the set there is. (The room is counted with the old set still on the disk.)
    dpvl_render::dataset::check_job(dir, job)?;
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    // Unfinished first, then cleared around the stamp: a kill part way leaves a set that is
    // ours and unfinished, neither a finished one with half its files nor a folder of files
    // without a stamp, which would be refused.
    write_whole(&marker, "unfinished\n")?;
    clear_all_but(dir, SYNTH_STAMP)?;
    let pb = bar(job.count, what);
    write_synthetic_dataset(dir, job, |d| pb.set_position(d as u64))
        .with_context(|| format!("writing {}", dir.display()))?;
    pb.finish_and_clear();
    write_whole(&marker, &stamp)
}

/// The background photos split 5:1 into training and held-out ones.
pub fn split_backgrounds(dir: Option<&Path>) -> Result<(Backgrounds, Backgrounds)> {
    let Some(dir) = dir else {
        return Ok((Backgrounds::Procedural, Backgrounds::Procedural));
    };
    let Backgrounds::Photos(files) = Backgrounds::from_folder(dir).map_err(anyhow::Error::msg)?
    else {
        unreachable!("a folder gives photos");
    };
    if files.len() < 6 {
        bail!(
            "{}: at least 6 photos are needed to hold some out",
            dir.display()
        );
    }
    let (mut train, mut held) = (vec![], vec![]);
    for (i, f) in files.into_iter().enumerate() {
        if i % 6 == 5 { &mut held } else { &mut train }.push(f);
    }
    Ok((Backgrounds::Photos(train), Backgrounds::Photos(held)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Instant;

    /// `count` images of the ape on procedural backgrounds.
    fn ape_job(target: &dpvl_render::compose::SceneObject, count: usize) -> SynthJob<'_> {
        SynthJob {
            cfg: Default::default(),
            count,
            seed: 0,
            target,
            distractors: &[],
            backgrounds: &Backgrounds::Procedural,
        }
    }

    /// Clearing a folder of a command's own keeps its marker to the end, so that a kill part
    /// way leaves a folder still marked as the command's (its rerun clears the rest); a link,
    /// inside it or the folder itself, goes as a link, and what it points to is kept.
    #[test]
    fn clearing_keeps_the_marker_and_follows_no_link() {
        let dir = std::env::temp_dir().join(format!("dpvl-clear-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let (own, outside) = (dir.join("own"), dir.join("outside"));
        std::fs::create_dir_all(own.join("train/000000/rgb")).unwrap();
        std::fs::create_dir_all(&outside).unwrap();
        std::fs::write(outside.join("keep.txt"), "theirs").unwrap();
        std::fs::write(own.join("train/000000/rgb/000000.png"), "x").unwrap();
        std::fs::write(own.join("camera.json"), "{}").unwrap();
        std::fs::write(own.join(".marker"), "ours").unwrap();
        std::os::unix::fs::symlink(&outside, own.join("link")).unwrap();
        clear_all_but(&own, ".marker").unwrap();
        let names = |d: &Path| -> Vec<_> {
            std::fs::read_dir(d)
                .unwrap()
                .map(|e| e.unwrap().file_name())
                .collect()
        };
        assert_eq!(names(&own), [".marker"]);
        assert_eq!(
            std::fs::read_to_string(own.join(".marker")).unwrap(),
            "ours"
        );
        assert_eq!(
            std::fs::read_to_string(outside.join("keep.txt")).unwrap(),
            "theirs"
        );
        // A folder that is itself a link: replaced by a folder of its own, with the marker;
        // the folder it pointed to keeps everything.
        let linked = dir.join("linked");
        std::fs::write(outside.join(".marker"), "ours").unwrap();
        std::os::unix::fs::symlink(&outside, &linked).unwrap();
        clear_all_but(&linked, ".marker").unwrap();
        assert!(!std::fs::symlink_metadata(&linked)
            .unwrap()
            .file_type()
            .is_symlink());
        assert_eq!(names(&linked), [".marker"]);
        assert_eq!(
            std::fs::read_to_string(outside.join("keep.txt")).unwrap(),
            "theirs"
        );
        // A stamp is replaced whole, its temporary file renamed away.
        write_whole(&own.join(".marker"), "new\n").unwrap();
        assert_eq!(
            std::fs::read_to_string(own.join(".marker")).unwrap(),
            "new\n"
        );
        assert!(!own.join(".marker.tmp").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A count that writing would refuse is refused before the old set is removed.
    #[test]
    fn synth_once_keeps_the_old_set_when_the_new_one_cannot_be_made() {
        let dir = std::env::temp_dir().join(format!("dpvl-synth-once-{}", std::process::id()));
        let old = dir.join("train/000000/scene_gt.json");
        std::fs::create_dir_all(old.parent().unwrap()).unwrap();
        std::fs::write(&old, "the old set").unwrap();
        std::fs::write(dir.join(SYNTH_STAMP), "count 5 seed 0\n").unwrap();
        let target = dpvl_render::compose::SceneObject::new(1, crate::assets::ape_mesh()).unwrap();
        let job = ape_job(&target, 2_000_000);
        let e = synth_once(&dir, &job, "test", "").unwrap_err();
        assert!(format!("{e:#}").contains("2000000 images"), "{e:#}");
        assert_eq!(std::fs::read_to_string(&old).unwrap(), "the old set");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A folder that holds files but no stamp of this function's was not written by it (a
    /// user's folder given as an --out, or photos inside it): nothing is removed. Nor is a set
    /// with a stamp that holds a file of the user's besides its own. An empty one, or one with
    /// a stamp and nothing else (a set begun or finished with other settings), is made again.
    #[test]
    fn synth_once_removes_only_a_set_it_began() {
        let dir = std::env::temp_dir().join(format!("dpvl-synth-own-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("my_notes.txt"), "mine").unwrap();
        let target = dpvl_render::compose::SceneObject::new(1, crate::assets::ape_mesh()).unwrap();
        let job = ape_job(&target, 1);
        let e = synth_once(&dir, &job, "test", "").unwrap_err();
        assert!(format!("{e:#}").contains("nothing was removed"), "{e:#}");
        assert_eq!(
            std::fs::read_to_string(dir.join("my_notes.txt")).unwrap(),
            "mine"
        );
        // A set killed while it was written holds the "unfinished" stamp; with the note
        // beside it, still refused.
        std::fs::write(dir.join(SYNTH_STAMP), "unfinished\n").unwrap();
        let e = synth_once(&dir, &job, "test", "").unwrap_err();
        assert!(
            format!("{e:#}").contains("my_notes.txt, which dpvl did not write"),
            "{e:#}"
        );
        assert!(dir.join("my_notes.txt").is_file());
        // And a scene of the user's inside its train/.
        std::fs::remove_file(dir.join("my_notes.txt")).unwrap();
        let theirs = dir.join("train/000001/scene_gt.json");
        std::fs::create_dir_all(theirs.parent().unwrap()).unwrap();
        std::fs::write(&theirs, "{}").unwrap();
        let e = synth_once(&dir, &job, "test", "").unwrap_err();
        assert!(
            format!("{e:#}").contains("000001, which dpvl did not write"),
            "{e:#}"
        );
        assert!(theirs.is_file());
        // The set alone: made again.
        std::fs::remove_dir_all(dir.join("train/000001")).unwrap();
        synth_once(&dir, &job, "test", "").unwrap();
        assert_eq!(made_with(&dir, &job, ""), Some(true));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_share_is_a_finite_number_from_0_to_1() {
        assert_eq!(parse_share("0.25"), Ok(0.25));
        assert_eq!(parse_share("0"), Ok(0.0));
        assert_eq!(parse_share("1"), Ok(1.0));
        for bad in ["NaN", "nan", "-0.1", "1.5", "inf", "x"] {
            assert!(parse_share(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn a_weight_is_finite_and_not_negative_and_a_count_not_zero() {
        assert_eq!(parse_weight("0.3"), Ok(0.3));
        assert_eq!(parse_weight("0"), Ok(0.0));
        for bad in ["NaN", "-0.1", "inf", "x"] {
            assert!(parse_weight(bad).is_err(), "{bad}");
        }
        assert_eq!(parse_count("3"), Ok(3));
        assert!(parse_count("0").is_err() && parse_count("-1").is_err());
        assert!(parse_count("100001").is_err() && parse_count("100000").is_ok());
        assert_eq!(parse_repeats("0"), Ok(0));
        assert!(parse_repeats("18446744073709551615").is_err());
        assert_eq!(parse_nonzero("1000000"), Ok(1_000_000));
        assert!(parse_nonzero("0").is_err() && parse_nonzero("-1").is_err());
    }

    #[test]
    fn a_window_side_is_bounded() {
        assert!(parse_size("2048x2048").is_ok());
        let e = parse_size("65536x65536").unwrap_err().to_string();
        assert!(e.contains("at most 2048"), "{e}");
    }

    /// `train` and `demo` both take their budget from here.
    #[test]
    fn a_minutes_budget_is_positive_finite_and_bounded() {
        assert_eq!(
            minutes_budget("--minutes", 1.5).unwrap(),
            Duration::from_secs(90)
        );
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let e = minutes_budget("--minutes", bad).unwrap_err().to_string();
            assert!(
                e.contains("--minutes must be a positive number"),
                "{bad}: {e}"
            );
        }
        // An absurd budget still leaves a clock reading it can be added to.
        let b = minutes_budget("--minutes", 1e300).unwrap();
        assert!(Instant::now().checked_add(b).is_some());
    }
}
