//! Embedding dpvl: estimate the ape's pose with the shipped model.
//!
//! ```text
//! cargo run --release --example estimate                      # on a freshly synthesised image
//! cargo run --release --example estimate -- MODEL IMAGE.png   # on your own (LINEMOD camera)
//! ```
//!
//! Without an image it renders one of the embedded ape at a random pose on a procedural
//! background, so that the answer can be checked against the truth.

use anyhow::{Context, Result};
use dpvl::{Camera, Device, Estimator};
use dpvl_render::background::Backgrounds;
use dpvl_render::compose::{SceneObject, SynthConfig};
use dpvl_render::dataset::{write_synthetic_dataset, SynthJob};

fn main() -> Result<()> {
    run(std::env::args().skip(1).collect())
}

/// The example with its arguments: `[MODEL [IMAGE]]`.
fn run(args: Vec<String>) -> Result<()> {
    let mut args = args.into_iter();
    let model = args
        .next()
        .unwrap_or_else(|| dpvl::assets::SHIPPED_APE.to_string());
    let est = Estimator::load(&model, Device::Cpu)?;
    let (image, camera, truth) = match args.next() {
        Some(path) => {
            // dpvl's reader, as `dpvl predict` reads an image: a pipe or device is refused
            // unread (`image::open` would wait on it), and a grayscale file is named as such.
            let image = dpvl_data::bop::read_rgb(std::path::Path::new(&path))?;
            (image, Camera::LINEMOD, None)
        }
        None => synthetic_image()?,
    };
    match est.explain(&image, &camera)? {
        Ok(found) => {
            let (r, t) = found.pose.to_bop();
            println!("pose, model to camera: R (row-major) {r:.4?}, t {t:.1?} mm");
            println!(
                "score {:.2}; network {:.0} ms, voting {:.1} ms, PnP {:.2} ms",
                found.score,
                found.timings.network_ms,
                found.timings.voting_ms,
                found.timings.pnp_ms
            );
            if let Some(gt) = truth {
                println!(
                    "against the truth: {:.1} deg, {:.1} mm",
                    found.pose.rotation_error_deg(&gt),
                    found.pose.translation_error(&gt)
                );
            }
        }
        Err(reason) => println!("{reason}"),
    }
    Ok(())
}

/// One synthetic image of the embedded ape (procedural background, random occluders), its
/// camera and its true pose.
fn synthetic_image() -> Result<(dpvl::image::RgbImage, Camera, Option<dpvl::Pose>)> {
    let dir = std::env::temp_dir().join(format!("dpvl-example-{}", std::process::id()));
    let target = SceneObject::new(dpvl::assets::APE_ID, dpvl::assets::ape_mesh())
        .map_err(anyhow::Error::msg)?;
    let job = SynthJob {
        cfg: SynthConfig::default(),
        count: 1,
        seed: 2_000_017,
        target: &target,
        distractors: &[],
        backgrounds: &Backgrounds::Procedural,
    };
    write_synthetic_dataset(&dir, &job, |_| {})?;
    let ds = dpvl_data::BopDataset::open(&dir)?;
    let (scene, im, _, gt) = ds
        .instances()
        .next()
        .context("the synthetic image is empty")?;
    let image = dpvl_data::bop::read_rgb(&scene.rgb_path(im.im_id)?)?;
    let (w, h) = image.dimensions();
    let camera = Camera::from_k(&im.cam_k, w, h).map_err(anyhow::Error::msg)?;
    let pose = gt.pose;
    std::fs::remove_dir_all(&dir)?;
    Ok((image, camera, Some(pose)))
}

#[cfg(test)]
mod tests {
    /// The example as a user runs it, without arguments (`cargo test` passes its own).
    #[test]
    fn runs_on_a_synthetic_image() {
        super::run(vec![]).unwrap();
    }
}
