//! `dpvl predict`: one image (pose JSON on stdout and an overlay PNG), or a folder of images
//! (one JSON per image, a summary, a progress bar).

use super::common::{bar, refuse_to_overwrite, PredictFlags};
use crate::overlay::write_overlay;
use crate::predict::{read_camera, read_pose, PredictOptions, Prediction, Predictor};
use crate::silhouette_depth::SilhouetteModel;
use anyhow::{bail, Context, Result};
use dpvl_data::bop::read_rgb;
use dpvl_data::Mesh;
use dpvl_geometry::{Camera, Pose};
use dpvl_net::precision::Precision;
use nalgebra::Point2;
use serde::Serialize;
use std::path::{Path, PathBuf};

#[derive(Serialize)]
pub struct KeypointJson {
    pub x: f64,
    pub y: f64,
    pub inlier_ratio: f64,
}

#[derive(Serialize)]
pub struct GtErrorsJson {
    pub rotation_deg: f64,
    pub translation_mm: f64,
    /// Mean distance between the 9 keypoints projected with the estimate and with the GT.
    pub keypoint_projection_px: f64,
}

/// What `predict` prints for one image.
#[derive(Serialize)]
pub struct PredictionJson {
    pub image: String,
    pub obj_id: u32,
    pub found: bool,
    /// Why there is no pose, when `found` is false.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    #[serde(rename = "R", skip_serializing_if = "Option::is_none")]
    pub r: Option<[f64; 9]>,
    /// mm, camera frame (BOP's cam_t_m2c).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub t: Option<[f64; 3]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub score: Option<f64>,
    pub keypoints: Vec<KeypointJson>,
    pub foreground_pixels: usize,
    /// A zoom-in model's box of the object (x0, y0, x1, y1 px): the locator's, or `--box`
    /// as the zoomed mask redrew it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub located: Option<[f64; 4]>,
    pub timings_ms: crate::predict::Timings,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gt_errors: Option<GtErrorsJson>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub overlay: Option<String>,
}

pub fn to_json(
    predictor: &Predictor,
    image: &Path,
    p: &Prediction,
    camera: &Camera,
    gt: Option<&Pose>,
) -> PredictionJson {
    let est = p.estimate.as_ref().ok();
    let (r, t) = est.map(|e| e.pose.to_bop()).unzip();
    let gt_errors = est.zip(gt).map(|(e, g)| {
        let proj = |pose: &Pose| -> Vec<Option<Point2<f64>>> {
            predictor
                .keypoints_3d
                .iter()
                .map(|k| camera.project(&pose.transform(k)))
                .collect()
        };
        let (a, b) = (proj(&e.pose), proj(g));
        let d: Vec<f64> = a
            .iter()
            .zip(&b)
            .map(|(x, y)| match (x, y) {
                (Some(x), Some(y)) => (x - y).norm(),
                _ => f64::INFINITY,
            })
            .collect();
        GtErrorsJson {
            rotation_deg: e.pose.rotation_error_deg(g),
            translation_mm: e.pose.translation_error(g),
            keypoint_projection_px: d.iter().sum::<f64>() / d.len() as f64,
        }
    });
    PredictionJson {
        image: image.display().to_string(),
        obj_id: predictor.meta.obj_id,
        found: est.is_some(),
        reason: p.estimate.as_ref().err().cloned(),
        r,
        t,
        score: est.map(|e| e.score),
        keypoints: est
            .map(|e| {
                e.keypoints
                    .iter()
                    .map(|k| KeypointJson {
                        x: k.location.x,
                        y: k.location.y,
                        inlier_ratio: k.inlier_ratio,
                    })
                    .collect()
            })
            .unwrap_or_default(),
        foreground_pixels: p.foreground_pixels,
        located: p.located,
        timings_ms: p.timings,
        gt_errors,
        overlay: None,
    }
}

/// The camera of an image: `--camera`, or the training camera when the sizes agree.
fn camera_for(
    predictor: &Predictor,
    camera: Option<&Path>,
    image: &Path,
    size: (u32, u32),
) -> Result<Camera> {
    let (cam, whose) = match camera {
        Some(c) => (read_camera(c, size)?, format!("the camera {}", c.display())),
        None => (
            predictor.training_camera()?,
            "the checkpoint's camera".to_string(),
        ),
    };
    if (cam.width, cam.height) != size {
        bail!(
            "{} is {}x{}, but {whose} is for {}x{} images; pass this image's camera with --camera K.json",
            image.display(),
            size.0,
            size.1,
            cam.width,
            cam.height
        );
    }
    Ok(cam)
}

/// `dpvl predict`'s arguments.
#[derive(clap::Args)]
pub struct Args {
    /// A checkpoint written by `dpvl train`.
    #[arg(long)]
    pub checkpoint: PathBuf,
    #[arg(long, conflicts_with = "images")]
    pub image: Option<PathBuf>,
    #[arg(long)]
    pub images: Option<PathBuf>,
    /// The camera: `{"cam_K": [9]}` or `{"fx","fy","cx","cy"}` (+ "width", "height").
    /// Default: the checkpoint's training camera.
    #[arg(long)]
    pub camera: Option<PathBuf>,
    /// The true pose `{"cam_R_m2c": [9], "cam_t_m2c": [3]}`: drawn in green, errors reported.
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// The overlay PNG (--image; default I_dpvl.png next to it) or the output folder
    /// (--images; default DIR/dpvl_predictions).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// The object's mesh (PLY, mm, the one the model was trained on): with it, the distance
    /// PnP gives is refined on the silhouette (see --no-silhouette-depth).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// More model files of the same object and windows whose outputs are averaged with
    /// --checkpoint's (an ensemble; one more network run per file).
    #[arg(long, num_args = 1..)]
    pub ensemble: Vec<PathBuf>,
    /// With --image: the object's box in the image, `X0,Y0,X1,Y1` in pixels (from a detector
    /// of your own): a zoom-in model looks there instead of locating the object itself.
    #[arg(long = "box", value_parser = parse_box, allow_hyphen_values = true,
          conflicts_with_all = ["images", "no_zoom"])]
    pub object_box: Option<[f64; 4]>,
    #[command(flatten)]
    pub flags: PredictFlags,
}

/// `--box`'s four comma-separated numbers (whether they make a box in the image is checked
/// against the image).
fn parse_box(s: &str) -> Result<[f64; 4], String> {
    super::common::parse_numbers(s, "x0,y0,x1,y1")
}

/// The checkpoint, with the mesh for the silhouette's depth refinement when --model gives one.
fn load_predictor(a: &Args, device: tch::Device, precision: Precision) -> Result<Predictor> {
    let mut predictor = Predictor::load(&a.checkpoint, device, precision)?;
    for e in &a.ensemble {
        predictor.add_partner(e, device, precision)?;
    }
    if let Some(path) = &a.model {
        let mesh = Mesh::read_ply(path)?;
        let (theirs, trained) = (mesh.diameter(), predictor.meta.diameter);
        // Another object's mesh, or one in other units, moves every pose to where its
        // silhouette fits the mask, with nothing to say it is wrong.
        if !(0.5..=2.0).contains(&(theirs / trained)) {
            eprintln!(
                "warning: --model {} is {theirs:.4} units across, but {} was trained on object {} of {trained:.1} mm: another object's mesh, or one not in millimetres? The silhouette's refinement (on by default) places the object by this mesh.",
                path.display(),
                a.checkpoint.display(),
                predictor.meta.obj_id
            );
        }
        predictor.silhouette_model = Some(SilhouetteModel::new(mesh));
    }
    Ok(predictor)
}

pub fn run(a: Args) -> Result<()> {
    let (device, precision) = a.flags.run.resolve()?;
    match (&a.image, &a.images) {
        (Some(image), None) => {
            // Refused before the network runs: a wrong --out should cost no time.
            let overlay_path = a.out.clone().unwrap_or_else(|| {
                let stem = image.file_stem().unwrap_or_default().to_string_lossy();
                image.with_file_name(format!("{stem}_dpvl.png"))
            });
            let is_png = overlay_path
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("png"));
            if overlay_path.is_dir() || !is_png {
                bail!(
                    "--out {}: with --image, --out is the overlay to write, a .png file (a folder is for --images)",
                    overlay_path.display()
                );
            }
            let inputs = [
                Some(image),
                Some(&a.checkpoint),
                a.camera.as_ref(),
                a.gt.as_ref(),
                a.model.as_ref(),
            ];
            let inputs = inputs.into_iter().chain(a.ensemble.iter().map(Some));
            let inputs: Vec<&Path> = inputs.into_iter().flatten().map(|p| p.as_path()).collect();
            refuse_to_overwrite(&overlay_path, &inputs)?;
            let predictor = load_predictor(&a, device, precision)?;
            if a.object_box.is_some() && predictor.zoom.is_none() {
                bail!(
                    "--box is for a zoom-in model; {} sees the whole image",
                    a.checkpoint.display()
                );
            }
            let gt = a.gt.as_deref().map(read_pose).transpose()?;
            let img = read_rgb(image)?;
            let camera = camera_for(&predictor, a.camera.as_deref(), image, img.dimensions())?;
            // A true pose under which a keypoint does not project gives no keypoint error (it was
            // written as null, like a missing one): a pose in another frame or unit, not the truth.
            if let (Some(g), Some(path)) = (&gt, &a.gt) {
                if let Some(k) = predictor
                    .keypoints_3d
                    .iter()
                    .position(|k| camera.project(&g.transform(k)).is_none())
                {
                    bail!(
                        "--gt {}: the pose puts keypoint {k} behind the camera (t in mm, model to camera?)",
                        path.display()
                    );
                }
            }
            let options = PredictOptions {
                given_box: a.object_box,
                ..a.flags.options()
            };
            let p = predictor.predict(&img, &camera, &options)?;
            write_overlay(&predictor, &img, &camera, &p, gt.as_ref(), &overlay_path)?;
            let mut j = to_json(&predictor, image, &p, &camera, gt.as_ref());
            j.overlay = Some(overlay_path.display().to_string());
            println!("{}", serde_json::to_string_pretty(&j)?);
            Ok(())
        }
        (None, Some(dir)) => {
            if a.gt.is_some() {
                bail!("--gt is for one --image");
            }
            predict_folder(&a, dir, device, precision)
        }
        _ => bail!("give either --image I.png or --images DIR"),
    }
}

/// Marks a folder as `predict --images`'s own, so that a rerun may replace its outputs.
const PREDICTIONS_MARKER: &str = ".dpvl-predictions";

/// The names of each image's outputs: its file stem, or its whole file name (`a_png`,
/// `a_jpg`) where two images share a stem, then `_2`, `_3`... where a name is still taken
/// (`a_png.png` beside those two) or is the summary's, so that no result overwrites another.
fn output_stems(files: &[PathBuf]) -> Vec<String> {
    let mut used: std::collections::HashSet<String> = ["summary".to_string()].into();
    readable_stems(files)
        .into_iter()
        .map(|s| {
            let (mut name, mut n) = (s.clone(), 1);
            while used.contains(&name) {
                n += 1;
                name = format!("{s}_{n}");
            }
            used.insert(name.clone());
            name
        })
        .collect()
}

/// Each image's file stem, or its file name with the dot made `_` where stems repeat.
fn readable_stems(files: &[PathBuf]) -> Vec<String> {
    let stem = |f: &PathBuf| {
        f.file_stem()
            .unwrap_or_default()
            .to_string_lossy()
            .to_string()
    };
    let mut count = std::collections::HashMap::new();
    for f in files {
        *count.entry(stem(f)).or_insert(0usize) += 1;
    }
    files
        .iter()
        .map(|f| {
            let s = stem(f);
            if count[&s] > 1 {
                f.file_name()
                    .unwrap_or_default()
                    .to_string_lossy()
                    .replace('.', "_")
            } else {
                s
            }
        })
        .collect()
}

#[derive(Serialize)]
struct FolderSummary {
    images: usize,
    found: usize,
    not_found: usize,
    failed: Vec<(String, String)>,
    mean_timings_ms: crate::predict::Timings,
}

fn predict_folder(
    a: &Args,
    dir: &Path,
    device: tch::Device,
    precision: dpvl_net::precision::Precision,
) -> Result<()> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read the folder {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| ["png", "jpg", "jpeg"].contains(&e.to_ascii_lowercase().as_str()))
        })
        .collect();
    files.sort();
    if files.is_empty() {
        bail!("{}: no .png or .jpg images", dir.display());
    }
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| dir.join("dpvl_predictions"));
    // Its overlays would be images to the next run there, and each a file that run's
    // outputs may not replace: the rerun of this same command would be refused.
    if out
        .canonicalize()
        .is_ok_and(|o| dir.canonicalize().is_ok_and(|d| o == d))
    {
        bail!(
            "--out {} is the --images folder: the overlays written there would be taken for images by a rerun; choose another --out (the default is {})",
            out.display(),
            dir.join("dpvl_predictions").display()
        );
    }
    // A folder an earlier `predict` wrote may be written again; in any other an existing file
    // is the user's, such as their own a.json.
    let ours = out.join(PREDICTIONS_MARKER).is_file();
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let predictor = load_predictor(a, device, precision)?;
    let pb = bar(files.len(), "predict");
    let mut summary = FolderSummary {
        images: files.len(),
        found: 0,
        not_found: 0,
        failed: vec![],
        mean_timings_ms: Default::default(),
    };
    let mut timed = 0usize;
    let stems = output_stems(&files);
    let mut inputs: Vec<&Path> = files.iter().map(|f| f.as_path()).collect();
    inputs.push(a.checkpoint.as_path());
    inputs.extend(a.camera.as_deref());
    inputs.extend(a.model.as_deref());
    inputs.extend(a.ensemble.iter().map(|e| e.as_path()));
    for name in stems
        .iter()
        .flat_map(|s| [format!("{s}.json"), format!("{s}_overlay.png")])
        .chain(["summary.json".to_string()])
    {
        let path = out.join(name);
        refuse_to_overwrite(&path, &inputs)?;
        if !ours && path.exists() {
            bail!(
                "{} exists and was not written by `dpvl predict`; choose another --out (a new or empty folder)",
                path.display()
            );
        }
    }
    std::fs::write(
        out.join(PREDICTIONS_MARKER),
        "written by dpvl predict; a rerun may replace its outputs here\n",
    )
    .with_context(|| format!("cannot write into {}", out.display()))?;
    for (f, stem) in files.iter().zip(&stems) {
        // One bad file is reported in the summary; the others still run.
        let one = || -> Result<PredictionJson> {
            let img = read_rgb(f)?;
            let camera = camera_for(&predictor, a.camera.as_deref(), f, img.dimensions())?;
            let p = predictor.predict(&img, &camera, &a.flags.options())?;
            let overlay_path = out.join(format!("{stem}_overlay.png"));
            write_overlay(&predictor, &img, &camera, &p, None, &overlay_path)?;
            let mut j = to_json(&predictor, f, &p, &camera, None);
            j.overlay = Some(overlay_path.display().to_string());
            Ok(j)
        };
        match one() {
            Ok(j) => {
                if j.found {
                    summary.found += 1;
                } else {
                    summary.not_found += 1;
                }
                let t = &mut summary.mean_timings_ms;
                t.network_ms += j.timings_ms.network_ms;
                t.voting_ms += j.timings_ms.voting_ms;
                t.pnp_ms += j.timings_ms.pnp_ms;
                timed += 1;
                dpvl_data::bop::write_json(&out.join(format!("{stem}.json")), &j)?;
            }
            Err(e) => summary
                .failed
                .push((f.display().to_string(), format!("{e:#}"))),
        }
        pb.set_message(format!("{} found", summary.found));
        pb.inc(1);
    }
    pb.finish_and_clear();
    if timed > 0 {
        let t = &mut summary.mean_timings_ms;
        t.network_ms /= timed as f64;
        t.voting_ms /= timed as f64;
        t.pnp_ms /= timed as f64;
    }
    dpvl_data::bop::write_json(&out.join("summary.json"), &summary)?;
    println!(
        "{} images: {} found, {} not found, {} failed; mean network {:.0} ms, voting {:.1} ms, PnP {:.2} ms; JSON and overlays in {}",
        summary.images,
        summary.found,
        summary.not_found,
        summary.failed.len(),
        summary.mean_timings_ms.network_ms,
        summary.mean_timings_ms.voting_ms,
        summary.mean_timings_ms.pnp_ms,
        out.display()
    );
    for (f, e) in &summary.failed {
        eprintln!("{f}: {e}");
    }
    // A batch in which nothing could even be tried is a failure, for scripts that check.
    if summary.failed.len() == summary.images {
        bail!(
            "none of the {} images could be predicted on (each error is above and in {})",
            summary.images,
            out.join("summary.json").display()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_image_gets_its_own_output_name() {
        let files: Vec<PathBuf> = ["a.png", "a.jpg", "a_png.png", "summary.png", "b.png"]
            .iter()
            .map(PathBuf::from)
            .collect();
        let names = output_stems(&files);
        let unique: std::collections::HashSet<&String> = names.iter().collect();
        assert_eq!(unique.len(), files.len(), "{names:?}");
        assert!(!names.contains(&"summary".to_string()), "{names:?}");
        assert_eq!(names[4], "b", "a lone stem keeps its plain name");
        assert_eq!(names[0], "a_png");
        assert_eq!(names[1], "a_jpg");
    }
}
