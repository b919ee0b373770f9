//! The rasteriser against LM-O's real annotations: every GT instance of the development split
//! rendered with its GT pose and the dataset's K.

use dpvl_data::testdata::lmo_dir;
use dpvl_data::BopDataset;
use dpvl_render::compose::gt_info;
use dpvl_render::{render, silhouette, Light, RenderInstance};

#[test]
fn rendered_masks_match_lmo_boxes_and_visible_fractions() {
    let Some(lmo) = lmo_dir() else { return };
    let ds = BopDataset::open(&lmo).unwrap();
    let meshes = ds.read_meshes().unwrap();
    let (mut n, mut bbox_ok, mut visib_ok) = (0, 0, 0);
    let mut worst: Vec<(f64, u32, u32, f64, f64)> = vec![];
    for scene in &ds.scenes {
        for im in scene.images.values() {
            let cam = ds.camera(im).unwrap();
            let instances: Vec<RenderInstance> = im
                .instances
                .iter()
                .map(|g| RenderInstance::new(&meshes[&g.obj_id], g.pose))
                .collect();
            let frame = render(&cam, &instances, &Light::default());
            if let Ok(dir) = std::env::var("DPVL_OVERLAYS") {
                let mut img = dpvl_data::bop::read_rgb(&scene.rgb_path(im.im_id).unwrap()).unwrap();
                for (k, g) in im.instances.iter().enumerate() {
                    let sil = silhouette(&cam, &meshes[&g.obj_id], &g.pose);
                    dpvl_render::raster::draw_outline(&mut img, &sil.mask, [0, 255, 0]);
                    dpvl_render::raster::draw_outline(
                        &mut img,
                        &frame.visible_mask(k),
                        [255, 255, 0],
                    );
                }
                img.save(format!("{dir}/{:06}.png", im.im_id)).unwrap();
            }
            for (k, g) in im.instances.iter().enumerate() {
                let info = &im.info.as_ref().unwrap()[k];
                let ours = gt_info(
                    &silhouette(&cam, &meshes[&g.obj_id], &g.pose),
                    &frame.visible_mask(k),
                    cam.width,
                );
                n += 1;
                if ours
                    .bbox_obj
                    .iter()
                    .zip(&info.bbox_obj)
                    .all(|(a, b)| (a - b).abs() <= 1)
                {
                    bbox_ok += 1;
                } else {
                    eprintln!(
                        "bbox differs: image {} obj {}: ours {:?} BOP {:?}",
                        im.im_id, g.obj_id, ours.bbox_obj, info.bbox_obj
                    );
                }
                let fract = ours.visib_fract;
                let diff = (fract - info.visib_fract).abs();
                if diff <= 0.05 {
                    visib_ok += 1;
                }
                worst.push((diff, im.im_id, g.obj_id, fract, info.visib_fract));
            }
        }
    }
    let below = worst.iter().filter(|w| w.3 < w.4 - 0.05).count();
    let mut by_obj: std::collections::BTreeMap<u32, (usize, usize)> = Default::default();
    for w in &worst {
        let e = by_obj.entry(w.2).or_default();
        e.0 += 1;
        e.1 += (w.0 <= 0.05) as usize;
    }
    eprintln!("ours below BOP by more than 0.05: {below}; per object (n, within 0.05): {by_obj:?}");
    worst.sort_by(|a, b| b.0.total_cmp(&a.0));
    for w in worst.iter().take(8) {
        eprintln!(
            "visib_fract: image {} obj {}: ours {:.3} BOP {:.3}",
            w.1, w.2, w.3, w.4
        );
    }
    let (b, v) = (bbox_ok as f64 / n as f64, visib_ok as f64 / n as f64);
    let not_below = 1.0 - below as f64 / n as f64;
    eprintln!("{n} instances: bbox_obj within 1 px {:.1}%, visib_fract within 0.05 {:.1}%, not below BOP by more than 0.05 {:.1}%", 100.0 * b, 100.0 * v, 100.0 * not_below);
    assert!(b >= 0.95, "bbox agreement {b}");
    // LM-O's visible fractions come from the real depth images, and count occlusion by
    // objects that are not among the 8 models: the benchvise in the middle of scene 2 hides
    // much of the eggbox and glue behind it, and other clutter hides the rest. A z-buffer over
    // the 8 models therefore sees more, never less: our fraction is at least BOP's (less 0.05)
    // on nearly every instance, and equal (within 0.05) on fewer than half (44.8% when this
    // test was written; 90% is not reachable without the benchvise's model).
    assert!(
        not_below >= 0.95,
        "our visible fraction is below BOP's on {below} instances"
    );
    assert!(v >= 0.40, "visible-fraction agreement {v}");
}
