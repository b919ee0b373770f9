//! One synthetic training image (PVNet's data, paper Sec. 4.1): the target object at a random
//! pose over a background, alone ("render" mode) or with distractors ("paste" mode: other
//! meshes and random primitives, some placed in front of the target to occlude it). Lighting
//! and colours are randomised and the object's edges are blended into the background.

use crate::background::Backgrounds;
use crate::poses::{pose_at, random_rotation, sample_pose, PoseSampling};
use crate::raster::{
    closed_and_outward, render_with_silhouettes, Light, RenderInstance, Silhouette,
};
use dpvl_data::{GtInfo, Mesh};
use dpvl_geometry::{Camera, Pose};
use image::RgbImage;
use nalgebra::Vector3;
use rand::Rng;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// The target alone on a background.
    Render,
    /// The target with distractors and primitives that may occlude it.
    Paste,
}

/// A mesh with its BOP object id and bounding sphere.
#[derive(Clone, Debug)]
pub struct SceneObject {
    pub obj_id: u32,
    pub mesh: Mesh,
    pub centre: Vector3<f64>,
    pub radius: f64,
    /// See [`closed_and_outward`]: back faces can be culled.
    pub closed: bool,
}

impl SceneObject {
    /// Errors for a mesh with no triangles or no finite vertices.
    pub fn new(obj_id: u32, mesh: Mesh) -> Result<SceneObject, String> {
        if mesh.faces.is_empty() {
            return Err(format!("object {obj_id}: the mesh has no triangles"));
        }
        let v = mesh.vertices_f64();
        let centre = dpvl_geometry::keypoints::bounding_box_centre(&v)
            .ok_or(format!("object {obj_id}: empty mesh"))?;
        let radius = v.iter().map(|p| (p - centre).norm()).fold(0.0, f64::max);
        if !(radius.is_finite() && radius > 0.0) {
            return Err(format!("object {obj_id}: the mesh is degenerate"));
        }
        let closed = closed_and_outward(&mesh);
        Ok(SceneObject {
            obj_id,
            mesh,
            centre,
            radius,
            closed,
        })
    }
}

#[derive(Clone, Debug)]
pub struct SynthConfig {
    pub mode: Mode,
    pub camera: Camera,
    pub poses: PoseSampling,
    /// How many of the distractor meshes to place (paste mode), inclusive range.
    pub distractors: (usize, usize),
    /// How many random primitives to place (paste mode), inclusive range.
    pub primitives: (usize, usize),
    /// The chance that each distractor is placed in front of the target.
    pub occlude_probability: f64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            mode: Mode::Paste,
            camera: Camera::LINEMOD,
            poses: PoseSampling::default(),
            distractors: (1, 3),
            primitives: (0, 3),
            occlude_probability: 0.5,
        }
    }
}

impl SynthConfig {
    /// Why these settings cannot make an image, if they cannot (see [`PoseSampling::check`]):
    /// [`synthesize`] would panic in a random draw instead.
    pub fn check(&self) -> Result<(), String> {
        self.poses.check()?;
        if !(0.0..=1.0).contains(&self.occlude_probability) {
            return Err(format!(
                "occlusion chance {}: expected a share between 0 and 1",
                self.occlude_probability
            ));
        }
        Ok(())
    }
}

/// The least share of the target that occluders may leave visible.
pub const MIN_VISIBLE: f64 = 0.3;

/// One annotated object of a synthetic image.
#[derive(Clone, Debug)]
pub struct SynthInstance {
    pub obj_id: u32,
    pub pose: Pose,
    pub mask: Vec<bool>,
    pub mask_visib: Vec<bool>,
    pub info: GtInfo,
}

#[derive(Clone, Debug)]
pub struct SynthImage {
    pub rgb: RgbImage,
    /// mm, 0 where only background.
    pub depth: Vec<f32>,
    /// The target first, then the annotated distractors (primitives are not annotated).
    pub instances: Vec<SynthInstance>,
}

/// BOP's `[x, y, w, h]` (no +1) of a mask, or `[-1, -1, -1, -1]` when empty (bop_toolkit's
/// convention for an invisible object).
pub fn mask_bbox(mask: &[bool], width: u32) -> [i64; 4] {
    let (mut x0, mut y0, mut x1, mut y1) = (i64::MAX, i64::MAX, i64::MIN, i64::MIN);
    for (i, _) in mask.iter().enumerate().filter(|(_, &m)| m) {
        let (x, y) = ((i as u32 % width) as i64, (i as u32 / width) as i64);
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if x0 > x1 {
        [-1; 4]
    } else {
        [x0, y0, x1 - x0, y1 - y0]
    }
}

/// A GT info entry as bop_toolkit computes it: the visible fraction is over all silhouette
/// pixels, truncated ones included, and an object with no visible pixel has no boxes.
pub fn gt_info(silhouette: &Silhouette, visib: &[bool], width: u32) -> GtInfo {
    let all_in_image = silhouette.mask.iter().filter(|&&m| m).count() as u64;
    let vis = visib.iter().filter(|&&m| m).count() as u64;
    GtInfo {
        bbox_obj: if vis > 0 {
            silhouette.bbox.unwrap_or([-1; 4])
        } else {
            [-1; 4]
        },
        bbox_visib: mask_bbox(visib, width),
        px_count_all: silhouette.pixel_count_all,
        px_count_valid: all_in_image,
        px_count_visib: vis,
        visib_fract: if silhouette.pixel_count_all > 0 {
            vis as f64 / silhouette.pixel_count_all as f64
        } else {
            0.0
        },
    }
}

/// A box, cylinder or sphere of random size (20 to 120 mm) and colour, with normals.
pub fn random_primitive<R: Rng>(rng: &mut R) -> Mesh {
    let color = [
        rng.gen_range(0..=255u8),
        rng.gen_range(0..=255u8),
        rng.gen_range(0..=255u8),
    ];
    let s = [
        rng.gen_range(10.0..60.0f32),
        rng.gen_range(10.0..60.0f32),
        rng.gen_range(10.0..60.0f32),
    ];
    let (mut v, mut n, mut f) = (vec![], vec![], vec![]);
    match rng.gen_range(0..3) {
        0 => {
            // A box: 6 faces with their own vertices so that normals stay flat.
            for axis in 0..3 {
                for sign in [-1.0f32, 1.0] {
                    let (u, w) = ((axis + 1) % 3, (axis + 2) % 3);
                    let base = v.len() as u32;
                    for (a, b) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                        let mut p = [0.0f32; 3];
                        p[axis] = sign * s[axis];
                        p[u] = a * s[u];
                        p[w] = b * s[w];
                        v.push(p);
                        let mut nn = [0.0f32; 3];
                        nn[axis] = sign;
                        n.push(nn);
                    }
                    f.push([base, base + 1, base + 2]);
                    f.push([base, base + 2, base + 3]);
                }
            }
        }
        kind => {
            // A sphere (kind 1) or a cylinder (kind 2) as a latitude-longitude grid.
            let (rings, segs) = (12u32, 20u32);
            for i in 0..=rings {
                let t = i as f32 / rings as f32;
                let phi = std::f32::consts::PI * t;
                for j in 0..segs {
                    let th = std::f32::consts::TAU * j as f32 / segs as f32;
                    let (p, nn) = if kind == 1 {
                        let d = [phi.sin() * th.cos(), phi.sin() * th.sin(), phi.cos()];
                        ([d[0] * s[0], d[1] * s[0], d[2] * s[0]], d)
                    } else {
                        (
                            [th.cos() * s[0], th.sin() * s[0], (t * 2.0 - 1.0) * s[1]],
                            [th.cos(), th.sin(), 0.0],
                        )
                    };
                    v.push(p);
                    n.push(nn);
                }
            }
            for i in 0..rings {
                for j in 0..segs {
                    let a = i * segs + j;
                    let b = i * segs + (j + 1) % segs;
                    f.push([a, a + segs, b]);
                    f.push([b, a + segs, b + segs]);
                }
            }
        }
    }
    let colors = Some(vec![color; v.len()]);
    Mesh {
        vertices: v,
        normals: Some(n),
        colors,
        faces: f,
    }
}

fn random_light<R: Rng>(rng: &mut R) -> Light {
    let dir = Vector3::new(
        rng.gen_range(-1.0..1.0),
        rng.gen_range(-1.0..1.0),
        rng.gen_range(-1.0..-0.2),
    );
    Light {
        direction: dir.normalize(),
        ambient: rng.gen_range(0.2..0.5),
        diffuse: rng.gen_range(0.5..1.0),
    }
}

fn tint<R: Rng>(rng: &mut R, amount: f32) -> [f32; 3] {
    let base = rng.gen_range(1.0 - amount..1.0 + amount);
    std::array::from_fn(|_| base * rng.gen_range(1.0 - amount / 2.0..1.0 + amount / 2.0))
}

/// Synthesises one image. `target` is annotated first; `distractors` are other objects,
/// annotated too when placed.
pub fn synthesize<R: Rng>(
    rng: &mut R,
    cfg: &SynthConfig,
    target: &SceneObject,
    distractors: &[SceneObject],
    backgrounds: &Backgrounds,
) -> SynthImage {
    let cam = &cfg.camera;
    let target_pose = sample_pose(rng, &cfg.poses, cam, &target.centre, target.radius);
    // (mesh, pose, annotated object id, may cull back faces)
    let mut placed: Vec<(&Mesh, Pose, Option<u32>, bool)> = vec![(
        &target.mesh,
        target_pose,
        Some(target.obj_id),
        target.closed,
    )];
    let primitives: Vec<Mesh>;
    if cfg.mode == Mode::Paste {
        let target_c = target_pose.transform(&target.centre);
        let target_uv = cam
            .project(&target_c)
            .unwrap_or(nalgebra::Point2::new(cam.cx, cam.cy));
        let target_r_px = cam.fx * target.radius / target_c.z.max(1.0);
        let place = |rng: &mut R, centre: &Vector3<f64>, radius: f64| -> Pose {
            if rng.gen_bool(cfg.occlude_probability) {
                // In front of the target, its disc overlapping the edge of the target's disc
                // so that it covers part of it.
                let dist = target_c.norm() * rng.gen_range(0.6..0.9);
                let r_px = cam.fx * radius / dist;
                let off = target_r_px * rng.gen_range(0.3..1.0) + r_px * rng.gen_range(0.5..1.0);
                let a = rng.gen_range(0.0..std::f64::consts::TAU);
                let u = target_uv.x + off * a.cos();
                let v = target_uv.y + off * a.sin();
                pose_at(
                    cam,
                    random_rotation(rng),
                    centre,
                    u,
                    v,
                    dist.max(cfg.poses.distance_mm.0 * 0.5),
                )
            } else {
                // Anywhere in view, in any orientation.
                let p = sample_pose(
                    rng,
                    &PoseSampling {
                        truncation: 0.5,
                        ..cfg.poses.clone()
                    },
                    cam,
                    centre,
                    radius,
                );
                let c = p.transform(centre);
                let r = random_rotation(rng);
                Pose::new(r, c - r * centre)
            }
        };
        let n_d = rng
            .gen_range(cfg.distractors.0..=cfg.distractors.1.max(cfg.distractors.0))
            .min(distractors.len());
        let mut order: Vec<usize> = (0..distractors.len()).collect();
        for i in (1..order.len()).rev() {
            order.swap(i, rng.gen_range(0..=i));
        }
        for &i in order.iter().take(n_d) {
            let d = &distractors[i];
            let pose = place(rng, &d.centre, d.radius);
            placed.push((&d.mesh, pose, Some(d.obj_id), d.closed));
        }
        let n_p = rng.gen_range(cfg.primitives.0..=cfg.primitives.1.max(cfg.primitives.0));
        primitives = (0..n_p).map(|_| random_primitive(rng)).collect();
        for m in &primitives {
            let pose = place(rng, &Vector3::zeros(), 60.0);
            placed.push((m, pose, None, false));
        }
    }
    let tint_amount = if cfg.mode == Mode::Paste { 0.25 } else { 0.15 };
    let instances: Vec<RenderInstance> = placed
        .iter()
        .map(|(m, p, _, closed)| RenderInstance {
            tint: tint(rng, tint_amount),
            cull_back_faces: *closed,
            ..RenderInstance::new(m, *p)
        })
        .collect();
    let light = random_light(rng);
    let mut instances = instances;
    let (frame, silhouettes, annotated_idx) = loop {
        let annotated_idx: Vec<usize> = (0..instances.len())
            .filter(|&k| placed[k].2.is_some())
            .collect();
        let (frame, silhouettes) = render_with_silhouettes(cam, &instances, &light, &annotated_idx);
        // PVNet's composites occlude the target partly, not wholly: while less than
        // MIN_VISIBLE of it shows, drop the last object placed.
        let visible = frame.instance.iter().filter(|&&i| i == 1).count() as f64;
        let all = silhouettes[0].pixel_count_all.max(1) as f64;
        if visible / all >= MIN_VISIBLE || instances.len() == 1 {
            break (frame, silhouettes, annotated_idx);
        }
        instances.pop();
    };
    let background = backgrounds.sample(rng, cam.width, cam.height);
    let rgb = composite(&frame.rgb, &frame.instance, background, cam.width);
    let annotated = annotated_idx
        .iter()
        .zip(silhouettes)
        .map(|(&k, sil)| {
            let (_, pose, id, _) = placed[k];
            let visib = frame.visible_mask(k);
            let info = gt_info(&sil, &visib, cam.width);
            SynthInstance {
                obj_id: id.expect("annotated"),
                pose,
                mask: sil.mask,
                mask_visib: visib,
                info,
            }
        })
        .collect();
    SynthImage {
        rgb,
        depth: frame.depth,
        instances: annotated,
    }
}

/// Pastes the rendered pixels onto the background. Object pixels next to background get
/// partly blended, so that the network cannot find objects by their hard cut-out edges.
fn composite(rgb: &[[u8; 3]], instance: &[u16], mut bg: RgbImage, width: u32) -> RgbImage {
    let height = bg.height();
    let fg = |x: i64, y: i64| -> bool {
        x >= 0
            && y >= 0
            && x < width as i64
            && y < height as i64
            && instance[(y as u32 * width + x as u32) as usize] != 0
    };
    for y in 0..height {
        for x in 0..width {
            let idx = (y * width + x) as usize;
            if instance[idx] == 0 {
                continue;
            }
            let (xi, yi) = (x as i64, y as i64);
            let edge = !(fg(xi - 1, yi) && fg(xi + 1, yi) && fg(xi, yi - 1) && fg(xi, yi + 1));
            let alpha = if edge { 0.6 } else { 1.0 };
            let b = bg.get_pixel(x, y).0;
            let c = rgb[idx];
            bg.put_pixel(
                x,
                y,
                image::Rgb(std::array::from_fn(|k| {
                    (alpha * c[k] as f32 + (1.0 - alpha) * b[k] as f32).round() as u8
                })),
            );
        }
    }
    bg
}
