//! The silhouette's depth refinement under real occlusion: LM-O's annotated scenes, each
//! object's visible mask rendered with the other annotated objects in front of it (the split
//! ships no masks), and the ground-truth pose moved 8% nearer or farther along its ray, as
//! PnP's depth error typically is (docs/EXPERIMENTS.md). The refinement must bring the
//! distance back.

use dpvl::silhouette_depth::{refine_depth, DepthSearch, SilhouetteModel};
use dpvl_data::testdata::lmo_dir;
use dpvl_data::BopDataset;
use dpvl_geometry::Pose;
use dpvl_render::{render, Light, RenderInstance};

#[test]
fn real_visible_masks_bring_a_wrong_distance_back() {
    let Some(lmo) = lmo_dir() else { return };
    let ds = BopDataset::open(&lmo).unwrap();
    let search = DepthSearch::default();
    let meshes = ds.read_meshes().unwrap();
    for obj in [1, 8] {
        // Both meshes are closed, so the search counts their contours (as in predict).
        let model = SilhouetteModel::new(meshes[&obj].clone());
        assert!(model.is_closed(), "object {obj}");
        let mut errors = vec![];
        let mut n = 0;
        for scene in &ds.scenes {
            for im in scene.images.values() {
                let cam = ds.camera(im).unwrap();
                if !im.instances.iter().any(|g| g.obj_id == obj) {
                    continue;
                }
                let instances: Vec<RenderInstance> = im
                    .instances
                    .iter()
                    .map(|g| RenderInstance::new(&meshes[&g.obj_id], g.pose))
                    .collect();
                let frame = render(&cam, &instances, &Light::default());
                for (k, g) in im.instances.iter().enumerate() {
                    let visib = im.info.as_ref().map_or(0.0, |i| i[k].visib_fract);
                    if g.obj_id != obj || visib < 0.5 {
                        continue;
                    }
                    let mask = frame.visible_mask(k);
                    let off = if n % 2 == 0 { 0.92 } else { 1.08 };
                    n += 1;
                    let start = Pose {
                        r: g.pose.r,
                        t: g.pose.t * off,
                    };
                    let r = refine_depth(&cam, &model, &start, &mask, &search).expect("refined");
                    errors.push((r.t.z / g.pose.t.z - 1.0).abs());
                }
            }
        }
        errors.sort_by(f64::total_cmp);
        assert!(
            errors.len() >= 10,
            "object {obj}: {} instances",
            errors.len()
        );
        let median = errors[errors.len() / 2];
        let within_3 = errors.iter().filter(|&&e| e < 0.03).count();
        eprintln!(
            "object {obj}: {} instances, median depth error {:.2}% (from 8%), {within_3} within 3%",
            errors.len(),
            100.0 * median
        );
        assert!(
            median < 0.015,
            "object {obj}: median {:.2}%",
            100.0 * median
        );
        assert!(
            within_3 * 10 >= errors.len() * 8,
            "object {obj}: {within_3} of {} within 3%",
            errors.len()
        );
    }
}
