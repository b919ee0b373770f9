//! `dpvl synth` and `dpvl render-gt`: the command-line side of the synthetic data engine
//! (`dpvl-render`), with progress bars and one-line summaries.

use anyhow::{bail, Context, Result};
use dpvl_data::{BopDataset, Mesh};
use dpvl_render::background::Backgrounds;
use dpvl_render::compose::{Mode, SceneObject, SynthConfig};
use dpvl_render::dataset::{render_gt as render_gt_masks, write_synthetic_dataset, SynthJob};
use dpvl_render::poses::PoseSampling;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::Path;
use std::time::Instant;

/// Alone on a background, or cut and pasted with occluders.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum SynthMode {
    Render,
    Paste,
}

pub struct SynthOptions {
    pub count: usize,
    pub mode: SynthMode,
    pub seed: u64,
    pub upper_hemisphere: bool,
    /// See [`PoseSampling::upright_deg`].
    pub upright_deg: Option<f64>,
    pub truncation: f64,
    /// See [`SynthConfig::occlude_probability`].
    pub occlusion: f64,
    /// Replace a dataset an earlier synth wrote in the output folder.
    pub overwrite: bool,
}

/// Written first into every dataset synth makes: `--overwrite` clears only a folder that has it,
/// so that a hand-made BOP dataset whose top level happens to be `train`, `models` and
/// `camera.json` is never taken for ours.
pub const SYNTH_MARKER: &str = ".dpvl-synth";

/// Makes sure writing a dataset into `out` destroys nothing it should not: a new or empty
/// folder is used as it is; a non-empty one only with `overwrite`, and only when synth wrote it
/// (its marker is there) and everything in it is what synth writes, which is then removed
/// (so that no old annotation outlives the images it described). The marker is then written
/// anew, before any image, so that a run stopped halfway is still ours to replace.
pub fn prepare_output(out: &Path, overwrite: bool) -> Result<()> {
    clear_output(out, overwrite)?;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    std::fs::write(out.join(SYNTH_MARKER), "written by dpvl synth\n")
        .with_context(|| format!("cannot write {}", out.join(SYNTH_MARKER).display()))
}

fn clear_output(out: &Path, overwrite: bool) -> Result<()> {
    if !out.exists() {
        return Ok(());
    }
    if !out.is_dir() {
        bail!("{} exists and is not a folder", out.display());
    }
    let entries: Vec<String> = std::fs::read_dir(out)
        .with_context(|| format!("cannot read {}", out.display()))?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().to_string())
        .collect();
    if entries.is_empty() {
        return Ok(());
    }
    if !overwrite {
        bail!(
            "{} is not empty; pass --overwrite to replace the dataset dpvl synth wrote there, or choose another --out",
            out.display()
        );
    }
    // Removed below folder by folder whole, so nothing else may be in them.
    if let Some(f) = dpvl_render::dataset::first_foreign_file(out, SYNTH_MARKER)? {
        bail!(
            "--overwrite: {} holds {} that dpvl synth did not write; nothing was removed. Move it out, or choose another --out",
            out.display(),
            f.display()
        );
    }
    if !out.join(SYNTH_MARKER).is_file() {
        bail!(
            "--overwrite: {} has no {SYNTH_MARKER}, so dpvl synth did not write it (or an older dpvl did); nothing was removed. Remove it yourself, or choose another --out",
            out.display()
        );
    }
    crate::commands::common::clear_all_but(out, SYNTH_MARKER)
}

/// The BOP object id in a model's file name (`obj_000005.ply` is 5).
pub fn object_id_from_path(path: &Path) -> Option<u32> {
    path.file_stem()?
        .to_str()?
        .strip_prefix("obj_")?
        .parse()
        .ok()
}

fn progress_bar(len: usize, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len as u64);
    pb.set_style(
        ProgressStyle::with_template(&format!("{what} {{bar:40}} {{pos}}/{{len}} [{{elapsed_precise}} < {{eta_precise}}, {{per_sec}}]"))
            .expect("valid template"),
    );
    pb
}

/// An error naming the first of `inputs` (flag, path) that lies inside `out`, a folder the
/// command `writes` (and may clear); none while `out` does not exist.
pub fn refuse_inputs_inside(out: &Path, inputs: &[(&str, &Path)], writes: &str) -> Result<()> {
    let Ok(out_dir) = out.canonicalize() else {
        return Ok(());
    };
    for (flag, input) in inputs {
        if input.canonicalize().is_ok_and(|i| i.starts_with(&out_dir)) {
            bail!(
                "{flag} {} is inside --out {}, which {writes}; choose another --out",
                input.display(),
                out.display()
            );
        }
    }
    Ok(())
}

/// The target (id from its name, else 1) and the distractors (from their names, else 1000 on),
/// each id once; a word on stderr when the target's size is implausible for millimetres.
pub fn load_objects(
    model: &Path,
    distractors: &[std::path::PathBuf],
) -> Result<(SceneObject, Vec<SceneObject>)> {
    let target = load_object(model, 1)?;
    warn_if_not_millimetres(model, target.mesh.diameter());
    let mut others = Vec::new();
    for (i, p) in distractors.iter().enumerate() {
        let d = load_object(p, 1000 + i as u32)?;
        if d.obj_id == target.obj_id || others.iter().any(|o: &SceneObject| o.obj_id == d.obj_id) {
            bail!(
                "{}: object id {} is used twice; name distractors obj_NNNNNN.ply with distinct ids",
                p.display(),
                d.obj_id
            );
        }
        others.push(d);
    }
    Ok((target, others))
}

fn load_object(path: &Path, fallback_id: u32) -> Result<SceneObject> {
    let mesh = Mesh::read_ply(path)?;
    let id = object_id_from_path(path).unwrap_or(fallback_id);
    SceneObject::new(id, mesh).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

/// A word on stderr when a model's size is implausible for millimetres (BOP's unit): a model in
/// metres renders a 0.1 mm object, invisible at any distance the poses use.
pub fn warn_if_not_millimetres(path: &Path, diameter_mm: f64) {
    if let Some(why) = implausible_size(diameter_mm) {
        eprintln!(
            "warning: {} has a diameter of {diameter_mm:.4} units; {why}",
            path.display()
        );
    }
}

/// Why a diameter (in the file's units, taken as mm) is implausible, if it is.
pub fn implausible_size(diameter_mm: f64) -> Option<&'static str> {
    if diameter_mm < 5.0 {
        Some("dpvl expects millimetres, so this object is under 5 mm across (is the model in metres? scale it by 1000)")
    } else if diameter_mm > 10_000.0 {
        Some("dpvl expects millimetres, so this object is over 10 m across (is the model in micrometres?)")
    } else {
        None
    }
}

pub fn synth(
    model: &Path,
    out: &Path,
    distractors: &[std::path::PathBuf],
    backgrounds: Option<&Path>,
    o: &SynthOptions,
) -> Result<()> {
    if o.count == 0 {
        bail!("--count must be at least 1");
    }
    // Checked here rather than left to the pose sampler, whose random draw would panic on an
    // empty or NaN range.
    if let Some(d) = o.upright_deg {
        if !(d.is_finite() && (0.0..=180.0).contains(&d)) {
            bail!("--upright {d}: expected degrees between 0 and 180");
        }
    }
    // No input may live in the folder synth writes and --overwrite clears: the photos are read
    // one by one as the images are made, so clearing their folder would lose them halfway, and
    // a mesh there would be deleted (and written back under another name).
    let inputs: Vec<(&str, &Path)> = std::iter::once(("--model", model))
        .chain(distractors.iter().map(|d| ("--distractors", d.as_path())))
        .chain(backgrounds.map(|b| ("--backgrounds", b)))
        .collect();
    refuse_inputs_inside(out, &inputs, "synth writes (and --overwrite clears)")?;
    let (target, others) = load_objects(model, distractors)?;
    let backgrounds = match backgrounds {
        Some(dir) => Backgrounds::from_folder(dir).map_err(anyhow::Error::msg)?,
        None => Backgrounds::Procedural,
    };
    let cfg = SynthConfig {
        mode: match o.mode {
            SynthMode::Render => Mode::Render,
            SynthMode::Paste => Mode::Paste,
        },
        poses: PoseSampling {
            upper_hemisphere: o.upper_hemisphere,
            upright_deg: o.upright_deg,
            truncation: o.truncation,
            ..Default::default()
        },
        occlude_probability: o.occlusion,
        ..Default::default()
    };
    let job = SynthJob {
        cfg,
        count: o.count,
        seed: o.seed,
        target: &target,
        distractors: &others,
        backgrounds: &backgrounds,
    };
    // Only now that the inputs are read and the disk can hold the new one: a bad model or
    // count must not cost the old dataset.
    dpvl_render::dataset::check_count(o.count).map_err(|e| anyhow::anyhow!("--count: {e}"))?;
    dpvl_render::dataset::check_job(out, &job)?;
    prepare_output(out, o.overwrite)?;
    let pb = progress_bar(o.count, "synth");
    let start = Instant::now();
    write_synthetic_dataset(out, &job, |done| pb.set_position(done as u64))
        .with_context(|| format!("writing {}", out.display()))?;
    pb.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    println!(
        "wrote {} {} images of object {} to {} in {:.1} s ({:.1} images/s)",
        o.count,
        if matches!(o.mode, SynthMode::Render) {
            "rendered"
        } else {
            "cut-and-paste"
        },
        target.obj_id,
        out.join("train/000000").display(),
        secs,
        o.count as f64 / secs
    );
    // A dataset in which the object never shows trains nothing: say so rather than succeed.
    let ds = dpvl_data::BopDataset::open(out)?;
    let visible: u64 = ds
        .instances()
        .filter(|(_, _, _, g)| g.obj_id == target.obj_id)
        .filter_map(|(_, im, i, _)| im.info.as_ref().map(|info| info[i].px_count_visib))
        .sum();
    if visible == 0 {
        bail!(
            "object {} is not visible in any of the {} images (0 visible pixels): check the model's units (millimetres) and size",
            target.obj_id,
            o.count
        );
    }
    Ok(())
}

pub fn render_gt(
    dataset: &Path,
    out: Option<&Path>,
    overlays: Option<&Path>,
    overwrite: bool,
) -> Result<()> {
    let ds = BopDataset::open(dataset)?;
    let images: usize = ds.scenes.iter().map(|s| s.images.len()).sum();
    let split_dir = ds
        .scenes
        .first()
        .and_then(|s| s.dir.parent())
        .context("the dataset has no scene")?
        .to_path_buf();
    let out = out.map(Path::to_path_buf).unwrap_or(split_dir);
    for scene in &ds.scenes {
        let scene_out = out.join(scene.dir.file_name().unwrap_or_default());
        let own = matches!(
            (scene_out.canonicalize(), scene.dir.canonicalize()),
            (Ok(a), Ok(b)) if a == b
        );
        if !own && scene_out.join("scene_gt.json").is_file() {
            bail!(
                "{} is a scene of another dataset (it has its own scene_gt.json): masks rendered for {} would not match it; choose another --out",
                scene_out.display(),
                scene.dir.display()
            );
        }
    }
    // A real dataset ships its own masks (BOP's full LM-O does), which are not ours to replace;
    // masks render-gt wrote (its marker is in the scene) are, so a killed run goes on.
    if !overwrite {
        if let Some(existing) = existing_masks(&ds, &out) {
            bail!(
                "{} already has masks ({}): they may be the dataset's own; pass --out DIR to write elsewhere, or --overwrite to replace them",
                out.display(),
                existing.display()
            );
        }
    }
    if let Some(dir) = overlays {
        claim_overlays(dir)?;
    }
    let pb = progress_bar(images, "render-gt");
    let summary = render_gt_masks(&ds, &out, |done| pb.set_position(done as u64))?;
    pb.finish_and_clear();
    if let Some(dir) = overlays {
        write_overlays(&ds, &out, dir)?;
    }
    println!(
        "rendered masks of {} instances in {} images into {}{}{}",
        summary.instances,
        summary.images,
        out.display(),
        if summary.wrote_gt_info {
            ", with scene_gt_info.json"
        } else {
            ""
        },
        if summary.empty > 0 {
            format!("; {} instances have no visible pixel", summary.empty)
        } else {
            String::new()
        }
    );
    if summary.near > 0 {
        eprintln!(
            "warning: {} instances reach within {} mm of the camera: the triangles there are not rendered, so their masks miss that part of the object (check their poses)",
            summary.near,
            dpvl_render::raster::NEAR_MM
        );
    }
    Ok(())
}

/// The first mask PNG already under `out`'s scene folders, if any.
fn existing_masks(ds: &BopDataset, out: &Path) -> Option<std::path::PathBuf> {
    ds.scenes.iter().find_map(|scene| {
        let scene_out = out.join(scene.dir.file_name().unwrap_or_default());
        if scene_out
            .join(dpvl_render::dataset::RENDER_GT_MARKER)
            .is_file()
        {
            return None;
        }
        ["mask", "mask_visib"].iter().find_map(|sub| {
            std::fs::read_dir(scene_out.join(sub))
                .ok()?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .find(|p| p.extension().is_some_and(|e| e == "png"))
        })
    })
}

/// In a folder of render-gt's overlays: a rerun may replace them, and only them.
const OVERLAYS_MARKER: &str = ".dpvl-render-gt-overlays";

/// Takes `dir` for overlays, before any mask is rendered: a new or empty folder, or one an
/// earlier render-gt wrote overlays into. Any other folder may hold files of the same names
/// (`SSSSSS_IIIIII.jpg`), which writing would replace.
fn claim_overlays(dir: &Path) -> Result<()> {
    if !dir.join(OVERLAYS_MARKER).is_file() && crate::commands::common::holds_files(dir)? {
        bail!(
            "--overlays {}: the folder holds files that dpvl render-gt did not write; nothing was written. Choose a new or empty folder",
            dir.display()
        );
    }
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    std::fs::write(
        dir.join(OVERLAYS_MARKER),
        "overlays written by dpvl render-gt\n",
    )
    .with_context(|| format!("cannot write into {}", dir.display()))
}

/// The rendered full (green) and visible (yellow) outlines on each photo, as JPEG.
fn write_overlays(ds: &BopDataset, masks_root: &Path, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    for scene in &ds.scenes {
        let masks = dpvl_data::Scene {
            dir: masks_root.join(scene.dir.file_name().unwrap_or_default()),
            ..scene.clone()
        };
        for im in scene.images.values() {
            let mut img = dpvl_data::bop::read_rgb(&scene.rgb_path(im.im_id)?)?;
            for k in 0..im.instances.len() {
                let (full, w, h) = masks.read_mask("mask", im.im_id, k)?;
                let (visib, _, _) = masks.read_mask("mask_visib", im.im_id, k)?;
                if (w, h) != img.dimensions() {
                    bail!(
                        "scene {} image {}: the masks were rendered at {w}x{h} but the photo is {}x{} \
                         (does the dataset root have a camera.json with the photos' size?)",
                        scene.id,
                        im.im_id,
                        img.width(),
                        img.height()
                    );
                }
                dpvl_render::raster::draw_outline(&mut img, &full, [0, 255, 0]);
                dpvl_render::raster::draw_outline(&mut img, &visib, [255, 255, 0]);
            }
            let p = dir.join(format!("{:06}_{:06}.jpg", scene.id, im.im_id));
            img.save(&p)
                .with_context(|| format!("cannot write {}", p.display()))?;
        }
    }
    Ok(())
}
