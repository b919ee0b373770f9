//! A z-buffer rasteriser with the BOP renderer's pixel convention: pixel (i, j) is covered by
//! a triangle when the point (i + 0.5, j + 0.5) of K's image plane is inside it (top-left fill
//! rule on shared edges). Depth and vertex attributes are interpolated perspective-correctly
//! (linearly in 1/z). Shading is Lambert plus ambient with one directional light.

use dpvl_data::Mesh;
use dpvl_geometry::{Camera, Pose};
use nalgebra::Vector3;

/// Points closer than this (mm) to the camera plane are not rendered.
pub const NEAR_MM: f64 = 10.0;

/// An object placed in the scene.
#[derive(Clone, Copy)]
pub struct RenderInstance<'a> {
    pub mesh: &'a Mesh,
    pub pose: Pose,
    /// Multiplies the vertex colours (per-instance colour randomisation); 1 keeps them.
    pub tint: [f32; 3],
    /// Used where the mesh has no vertex colours.
    pub base_color: [u8; 3],
    /// Skip triangles facing away from the camera. Exact only for closed meshes wound
    /// outwards (see [`closed_and_outward`]), where they are always hidden.
    pub cull_back_faces: bool,
}

impl<'a> RenderInstance<'a> {
    pub fn new(mesh: &'a Mesh, pose: Pose) -> Self {
        RenderInstance {
            mesh,
            pose,
            tint: [1.0; 3],
            base_color: [180, 180, 180],
            cull_back_faces: false,
        }
    }
}

/// A directional light in camera coordinates.
#[derive(Clone, Copy, Debug)]
pub struct Light {
    /// Unit vector from the surface towards the light.
    pub direction: Vector3<f64>,
    pub ambient: f32,
    pub diffuse: f32,
}

impl Default for Light {
    fn default() -> Self {
        // From behind and above the camera.
        Light {
            direction: Vector3::new(0.0, -0.5, -1.0).normalize(),
            ambient: 0.35,
            diffuse: 0.75,
        }
    }
}

/// What one render produces, row-major, `width * height` each.
#[derive(Clone, Debug)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<[u8; 3]>,
    /// Camera z in mm; 0 where nothing was drawn.
    pub depth: Vec<f32>,
    /// 0 where nothing was drawn, else the instance's index + 1.
    pub instance: Vec<u16>,
}

impl Frame {
    fn new(width: u32, height: u32) -> Frame {
        let n = (width * height) as usize;
        Frame {
            width,
            height,
            rgb: vec![[0; 3]; n],
            depth: vec![0.0; n],
            instance: vec![0; n],
        }
    }

    /// The visible mask of instance `k` (0-based).
    pub fn visible_mask(&self, k: usize) -> Vec<bool> {
        self.instance.iter().map(|&i| i as usize == k + 1).collect()
    }
}

/// Whether every edge of the mesh is shared by exactly two triangles that traverse it in
/// opposite directions (closed and consistently wound), with positive volume (wound
/// outwards). Then back faces are never visible and can be culled.
pub fn closed_and_outward(mesh: &Mesh) -> bool {
    let mut edges = std::collections::HashMap::with_capacity(mesh.faces.len() * 3);
    for f in &mesh.faces {
        for k in 0..3 {
            *edges.entry((f[k], f[(k + 1) % 3])).or_insert(0u32) += 1;
        }
    }
    let closed = edges
        .iter()
        .all(|(&(a, b), &n)| n == 1 && edges.get(&(b, a)) == Some(&1));
    let v = |i: u32| {
        let p = mesh.vertices[i as usize];
        Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
    };
    let volume: f64 = mesh
        .faces
        .iter()
        .map(|f| v(f[0]).dot(&v(f[1]).cross(&v(f[2]))))
        .sum();
    closed && volume > 0.0
}

/// A projected vertex: screen position, 1/z, and camera-space normal.
#[derive(Clone, Copy)]
struct ScreenVertex {
    x: f64,
    y: f64,
    inv_z: f64,
    z: f64,
    /// Camera coordinates.
    p: Vector3<f64>,
}

fn project_mesh(cam: &Camera, mesh: &Mesh, pose: &Pose) -> Vec<ScreenVertex> {
    mesh.vertices
        .iter()
        .map(|v| {
            let p = pose.transform(&Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64));
            ScreenVertex {
                x: cam.fx * p.x / p.z + cam.cx,
                y: cam.fy * p.y / p.z + cam.cy,
                inv_z: 1.0 / p.z,
                z: p.z,
                p,
            }
        })
        .collect()
}

/// The edge function's bias for the top-left rule: pixels exactly on a top or left edge are
/// inside, on other edges outside, so that shared edges are drawn once.
fn is_top_left(ax: f64, ay: f64, bx: f64, by: f64) -> bool {
    let (dx, dy) = (bx - ax, by - ay);
    (dy == 0.0 && dx > 0.0) || dy < 0.0
}

/// Calls `visit(i, j, w0, w1, w2)` for each pixel centre inside the triangle (any winding),
/// with barycentric weights summing to 1, over pixels with `i` in `cols` and `j` in `rows`.
fn rasterise_triangle(
    v: [&ScreenVertex; 3],
    cols: (i64, i64),
    rows: (i64, i64),
    mut visit: impl FnMut(i64, i64, f64, f64, f64),
) {
    let [a, b, c] = v;
    let area = (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x);
    if area == 0.0 || !area.is_finite() {
        return;
    }
    // Orient counter-clockwise in screen space (y down) so that the edge tests share a sign.
    let (b, c, area) = if area < 0.0 {
        (c, b, -area)
    } else {
        (b, c, area)
    };
    let min_x = a.x.min(b.x).min(c.x);
    let max_x = a.x.max(b.x).max(c.x);
    let min_y = a.y.min(b.y).min(c.y);
    let max_y = a.y.max(b.y).max(c.y);
    let i0 = ((min_x - 0.5).ceil() as i64).max(cols.0);
    let i1 = ((max_x - 0.5).floor() as i64).min(cols.1);
    let j0 = ((min_y - 0.5).ceil() as i64).max(rows.0);
    let j1 = ((max_y - 0.5).floor() as i64).min(rows.1);
    if i0 > i1 || j0 > j1 {
        return;
    }
    let edges = [(b, c), (c, a), (a, b)];
    let top_left = edges.map(|(p, q)| is_top_left(p.x, p.y, q.x, q.y));
    for j in j0..=j1 {
        let py = j as f64 + 0.5;
        for i in i0..=i1 {
            let px = i as f64 + 0.5;
            let mut w = [0.0; 3];
            let mut inside = true;
            for (k, (p, q)) in edges.iter().enumerate() {
                let e = (q.x - p.x) * (py - p.y) - (q.y - p.y) * (px - p.x);
                if e < 0.0 || (e == 0.0 && !top_left[k]) {
                    inside = false;
                    break;
                }
                w[k] = e;
            }
            if inside {
                visit(i, j, w[0] / area, w[1] / area, w[2] / area);
            }
        }
    }
}

/// Triangles with a vertex nearer than [`NEAR_MM`] are skipped rather than clipped: our
/// poses keep objects at 400 mm or more, and a pose that reaches the camera plane is not a
/// useful training image.
fn usable(sv: &[ScreenVertex], f: &[u32; 3]) -> bool {
    f.iter().all(|&i| {
        sv[i as usize].z >= NEAR_MM && sv[i as usize].x.is_finite() && sv[i as usize].y.is_finite()
    })
}

/// Renders the instances into one frame with mutual occlusion.
pub fn render(cam: &Camera, instances: &[RenderInstance], light: &Light) -> Frame {
    render_with_silhouettes(cam, instances, light, &[]).0
}

/// Renders the frame and, in the same pass, the full silhouette of each instance whose index
/// is in `silhouettes_of` (returned in that order).
pub fn render_with_silhouettes(
    cam: &Camera,
    instances: &[RenderInstance],
    light: &Light,
    silhouettes_of: &[usize],
) -> (Frame, Vec<Silhouette>) {
    let mut frame = Frame::new(cam.width, cam.height);
    let (w, h) = (cam.width as i64, cam.height as i64);
    let mut silhouettes = vec![None; silhouettes_of.len()];
    for (k, inst) in instances.iter().enumerate() {
        let sv = project_mesh(cam, inst.mesh, &inst.pose);
        let slot = silhouettes_of.iter().position(|&s| s == k);
        let mut canvas = slot.and_then(|_| Canvas::new(cam, &sv, &inst.mesh.faces));
        let normals: Option<Vec<Vector3<f64>>> = inst.mesh.normals.as_ref().map(|ns| {
            ns.iter()
                .map(|n| inst.pose.r * Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64))
                .collect()
        });
        let (cols, rows) = canvas
            .as_ref()
            .map_or(((0, w - 1), (0, h - 1)), |c| (c.cols, c.rows));
        for f in &inst.mesh.faces {
            if !usable(&sv, f) {
                continue;
            }
            let [ia, ib, ic] = f.map(|i| i as usize);
            let (a, b, c) = (&sv[ia], &sv[ib], &sv[ic]);
            if inst.cull_back_faces && faces_away(a, b, c) {
                continue;
            }
            let (pa, pb, pc) = (a.p, b.p, c.p);
            let face_n = (pb - pa)
                .cross(&(pc - pa))
                .try_normalize(1e-12)
                .unwrap_or(Vector3::z());
            let colors = inst.mesh.colors.as_ref().map(|c| [c[ia], c[ib], c[ic]]);
            rasterise_triangle([a, b, c], cols, rows, |i, j, w0, w1, w2| {
                if let Some(c) = canvas.as_mut() {
                    c.mark(i, j);
                    if i < 0 || j < 0 || i >= w || j >= h {
                        return;
                    }
                }
                // w0, w1, w2 weight a, b, c (the vertices opposite edges bc, ca, ab).
                // Perspective-correct weights: screen weights divided by z, renormalised.
                let (q0, q1, q2) = (w0 * a.inv_z, w1 * b.inv_z, w2 * c.inv_z);
                let s = q0 + q1 + q2;
                let z = 1.0 / s;
                let idx = (j * w + i) as usize;
                let d = frame.depth[idx];
                if d != 0.0 && z as f32 >= d {
                    return;
                }
                let (q0, q1, q2) = (q0 / s, q1 / s, q2 / s);
                let mut n = match &normals {
                    Some(ns) => (ns[ia] * q0 + ns[ib] * q1 + ns[ic] * q2)
                        .try_normalize(1e-12)
                        .unwrap_or(face_n),
                    None => face_n,
                };
                // Light the side that faces the camera.
                let view = -(pa * q0 + pb * q1 + pc * q2);
                if n.dot(&view) < 0.0 {
                    n = -n;
                }
                let lambert = (n.dot(&light.direction).max(0.0)) as f32;
                let shade = light.ambient + light.diffuse * lambert;
                let base: [f32; 3] = match &colors {
                    Some([ca, cb, cc]) => std::array::from_fn(|ch| {
                        ca[ch] as f32 * q0 as f32
                            + cb[ch] as f32 * q1 as f32
                            + cc[ch] as f32 * q2 as f32
                    }),
                    None => inst.base_color.map(|v| v as f32),
                };
                frame.depth[idx] = z as f32;
                frame.instance[idx] = (k + 1) as u16;
                frame.rgb[idx] = std::array::from_fn(|ch| {
                    (base[ch] * inst.tint[ch] * shade).round().clamp(0.0, 255.0) as u8
                });
            });
        }
        if let Some(slot) = slot {
            silhouettes[slot] =
                Some(canvas.map_or_else(|| Silhouette::empty(cam), |c| c.finish(cam)));
        }
    }
    let silhouettes = silhouettes
        .into_iter()
        .map(|s| s.unwrap_or_else(|| Silhouette::empty(cam)))
        .collect();
    (frame, silhouettes)
}

/// The full (unoccluded) silhouette of one object.
#[derive(Clone, Debug)]
pub struct Silhouette {
    /// `width * height`, clipped to the image.
    pub mask: Vec<bool>,
    /// BOP's `[x_min, y_min, x_max - x_min, y_max - y_min]`, not clipped to the image (it runs
    /// past the border for a truncated object, as BOP's `bbox_obj` does); `None` when no pixel
    /// centre is covered.
    pub bbox: Option<[i64; 4]>,
    /// Covered pixels, inside the image and out of it (BOP's `px_count_all` counts both, over
    /// a canvas three times the image size).
    pub pixel_count_all: u64,
}

impl Silhouette {
    fn empty(cam: &Camera) -> Silhouette {
        Silhouette {
            mask: vec![false; (cam.width * cam.height) as usize],
            bbox: None,
            pixel_count_all: 0,
        }
    }
}

/// The part of a canvas three times the image's size, centred on it (as bop_toolkit renders
/// for `scene_gt_info.json`), that one object can reach.
struct Canvas {
    cols: (i64, i64),
    rows: (i64, i64),
    covered: Vec<bool>,
}

impl Canvas {
    fn new(cam: &Camera, sv: &[ScreenVertex], faces: &[[u32; 3]]) -> Option<Canvas> {
        let (w, h) = (cam.width as i64, cam.height as i64);
        let (mut lo_x, mut lo_y, mut hi_x, mut hi_y) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        // The vertices that usable triangles can use (a superset of the drawn ones is fine).
        for v in sv
            .iter()
            .filter(|v| v.z >= NEAR_MM && v.x.is_finite() && v.y.is_finite())
        {
            lo_x = lo_x.min(v.x);
            hi_x = hi_x.max(v.x);
            lo_y = lo_y.min(v.y);
            hi_y = hi_y.max(v.y);
        }
        if faces.is_empty() {
            return None;
        }
        let cols = (
            (lo_x.floor() as i64).max(-w),
            (hi_x.ceil() as i64).min(2 * w - 1),
        );
        let rows = (
            (lo_y.floor() as i64).max(-h),
            (hi_y.ceil() as i64).min(2 * h - 1),
        );
        if lo_x > hi_x || cols.0 > cols.1 || rows.0 > rows.1 {
            return None;
        }
        let n = ((cols.1 - cols.0 + 1) * (rows.1 - rows.0 + 1)) as usize;
        Some(Canvas {
            cols,
            rows,
            covered: vec![false; n],
        })
    }

    fn mark(&mut self, i: i64, j: i64) {
        let cw = self.cols.1 - self.cols.0 + 1;
        self.covered[((j - self.rows.0) * cw + (i - self.cols.0)) as usize] = true;
    }

    /// The covered pixels, as (column, row) of the image (possibly outside it).
    fn covered_pixels(&self) -> impl Iterator<Item = (i64, i64)> + '_ {
        let cw = (self.cols.1 - self.cols.0 + 1) as usize;
        self.covered
            .iter()
            .enumerate()
            .filter(|(_, &c)| c)
            .map(move |(idx, _)| {
                (
                    (idx % cw) as i64 + self.cols.0,
                    (idx / cw) as i64 + self.rows.0,
                )
            })
    }

    fn finish(self, cam: &Camera) -> Silhouette {
        let (w, h) = (cam.width as i64, cam.height as i64);
        let mut mask = vec![false; (w * h) as usize];
        let (mut x0, mut y0, mut x1, mut y1) = (i64::MAX, i64::MAX, i64::MIN, i64::MIN);
        let mut count = 0;
        for (i, j) in self.covered_pixels() {
            count += 1;
            x0 = x0.min(i);
            x1 = x1.max(i);
            y0 = y0.min(j);
            y1 = y1.max(j);
            if (0..w).contains(&i) && (0..h).contains(&j) {
                mask[(j * w + i) as usize] = true;
            }
        }
        let bbox = (count > 0).then(|| [x0, y0, x1 - x0, y1 - y0]);
        Silhouette {
            mask,
            bbox,
            pixel_count_all: count,
        }
    }
}

/// The silhouette of one object alone.
pub fn silhouette(cam: &Camera, mesh: &Mesh, pose: &Pose) -> Silhouette {
    silhouette_canvas(cam, mesh, pose, false)
        .map_or_else(|| Silhouette::empty(cam), |c| c.finish(cam))
}

/// The pixels one object alone covers, on the part of the canvas it can reach (`None` when it
/// reaches none).
fn silhouette_canvas(
    cam: &Camera,
    mesh: &Mesh,
    pose: &Pose,
    cull_back_faces: bool,
) -> Option<Canvas> {
    let sv = project_mesh(cam, mesh, pose);
    let mut canvas = Canvas::new(cam, &sv, &mesh.faces)?;
    let (cols, rows) = (canvas.cols, canvas.rows);
    for f in mesh.faces.iter().filter(|f| usable(&sv, f)) {
        let [a, b, c] = f.map(|i| &sv[i as usize]);
        if cull_back_faces && faces_away(a, b, c) {
            continue;
        }
        rasterise_triangle([a, b, c], cols, rows, |i, j, _, _, _| canvas.mark(i, j));
    }
    Some(canvas)
}

/// Whether an outward-wound triangle faces away from the camera: its signed area on screen
/// (x right, y down) is not negative.
fn faces_away(a: &ScreenVertex, b: &ScreenVertex, c: &ScreenVertex) -> bool {
    (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x) >= 0.0
}

/// How many of the silhouette's pixels inside the image fall inside `mask` (`width * height`,
/// row-major), and how many outside it: [`silhouette`]'s mask against `mask`, without drawing
/// the whole image, for searches that render the object many times. `cull_back_faces` skips
/// the triangles facing away, which halves the work and changes nothing where
/// [`closed_and_outward`] holds: a closed surface's front faces alone cover its outline.
pub fn silhouette_overlap(
    cam: &Camera,
    mesh: &Mesh,
    pose: &Pose,
    mask: &[bool],
    cull_back_faces: bool,
) -> (u64, u64) {
    let [outside, inside] = count_covered(cam, mesh, pose, cull_back_faces, |i| {
        mask.get(i).copied().unwrap_or(false) as usize
    });
    (inside, outside)
}

/// How many of the silhouette's pixels inside the image carry each label: `labels` is
/// `width * height`, row-major, values below `N` (a pixel past its end counts as label 0).
/// [`silhouette_overlap`] with more than two kinds of pixel, for searches that treat some
/// pixels outside the mask differently from others.
pub fn silhouette_label_counts<const N: usize>(
    cam: &Camera,
    mesh: &Mesh,
    pose: &Pose,
    labels: &[u8],
    cull_back_faces: bool,
) -> [u64; N] {
    count_covered(cam, mesh, pose, cull_back_faces, |i| {
        labels.get(i).map_or(0, |&l| (l as usize).min(N - 1))
    })
}

fn count_covered<const N: usize>(
    cam: &Camera,
    mesh: &Mesh,
    pose: &Pose,
    cull_back_faces: bool,
    label: impl Fn(usize) -> usize,
) -> [u64; N] {
    const { assert!(N > 0, "at least one label") };
    let mut counts = [0u64; N];
    let Some(canvas) = silhouette_canvas(cam, mesh, pose, cull_back_faces) else {
        return counts;
    };
    let (w, h) = (cam.width as i64, cam.height as i64);
    for (i, j) in canvas.covered_pixels() {
        if (0..w).contains(&i) && (0..h).contains(&j) {
            counts[label((j * w + i) as usize)] += 1;
        }
    }
    counts
}

/// Draws the outline of `mask` onto `img` in `color` (pixels of the mask with a 4-neighbour
/// outside it), for checking rendered masks against photos.
pub fn draw_outline(img: &mut image::RgbImage, mask: &[bool], color: [u8; 3]) {
    let (w, h) = img.dimensions();
    let at = |x: i64, y: i64| {
        // A mask of another size draws nothing where it has no pixel, rather than panicking.
        x >= 0
            && y >= 0
            && x < w as i64
            && y < h as i64
            && mask
                .get(y as usize * w as usize + x as usize)
                .copied()
                .unwrap_or(false)
    };
    for y in 0..h as i64 {
        for x in 0..w as i64 {
            if at(x, y) && !(at(x - 1, y) && at(x + 1, y) && at(x, y - 1) && at(x, y + 1)) {
                img.put_pixel(x as u32, y as u32, image::Rgb(color));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_outline_traces_the_mask_border_and_a_mask_of_another_size_cannot_panic() {
        let mut img = image::RgbImage::new(8, 8);
        let mut mask = vec![false; 64];
        for y in 2..6 {
            for x in 2..6 {
                mask[y * 8 + x] = true;
            }
        }
        draw_outline(&mut img, &mask, [0, 255, 0]);
        let green = |x, y| img.get_pixel(x, y).0 == [0, 255, 0];
        assert!(green(2, 2) && green(5, 3) && !green(3, 3) && !green(0, 0));
        // A 4x4 mask on the 8x8 image: drawn where it has pixels, nothing past its end.
        let mut other = image::RgbImage::new(8, 8);
        draw_outline(&mut other, &[true; 16], [255, 0, 0]);
        assert!(other.get_pixel(7, 7).0 == [0, 0, 0]);
    }

    fn ape() -> Mesh {
        Mesh::parse_ply(
            include_bytes!("../../../assets/models/obj_000001.ply"),
            "ape",
        )
        .unwrap()
    }

    fn pose() -> Pose {
        Pose::from_axis_angle(
            &Vector3::new(2.0, 0.5, -0.3),
            Vector3::new(30.0, -20.0, 700.0),
        )
    }

    #[test]
    fn the_silhouettes_overlap_counts_what_its_mask_shows() {
        let (m, cam) = (ape(), Camera::LINEMOD);
        // Partly out of the image, so that the clipping is tested too.
        let mut p = pose();
        p.t.x = 385.0;
        let s = silhouette(&cam, &m, &p);
        let n = s.mask.iter().filter(|&&b| b).count() as u64;
        assert!(
            n > 500 && s.pixel_count_all > n,
            "{n} of {}",
            s.pixel_count_all
        );
        // A mask of the columns left of one through the object.
        let cut = s.bbox.unwrap()[0] as usize + 15;
        let half: Vec<bool> = (0..s.mask.len())
            .map(|i| i % (cam.width as usize) < cut)
            .collect();
        let inside = s.mask.iter().zip(&half).filter(|(a, b)| **a && **b).count() as u64;
        assert!(inside > 0 && inside < n);
        for cull in [false, true] {
            assert_eq!(
                silhouette_overlap(&cam, &m, &p, &half, cull),
                (inside, n - inside)
            );
            // A mask of the wrong size never panics: what it lacks counts as outside.
            assert_eq!(silhouette_overlap(&cam, &m, &p, &[], cull), (0, n));
            // Three labels: the left part 2, the next 10 columns 1, the rest 0.
            let labels: Vec<u8> = (0..s.mask.len())
                .map(|i| match i % (cam.width as usize) {
                    c if c < cut => 2,
                    c if c < cut + 10 => 1,
                    _ => 0,
                })
                .collect();
            let band = s
                .mask
                .iter()
                .enumerate()
                .filter(|(i, &b)| b && (cut..cut + 10).contains(&(i % cam.width as usize)))
                .count() as u64;
            assert!(band > 0);
            assert_eq!(
                silhouette_label_counts::<3>(&cam, &m, &p, &labels, cull),
                [n - inside - band, band, inside]
            );
        }
    }

    #[test]
    fn culling_back_faces_changes_no_overlap_of_a_closed_mesh_and_would_of_an_open_one() {
        let m = ape();
        let cam = Camera::LINEMOD;
        let mask: Vec<bool> = (0..cam.width * cam.height)
            .map(|i| (i % cam.width) % 7 < 4)
            .collect();
        // Without the faces on one side the mesh is open: culling then leaves holes where
        // its inside shows, which is why the searches cull only where closed_and_outward holds.
        let mut open = m.clone();
        open.faces.retain(|f| m.vertices[f[0] as usize][2] < 0.0);
        assert!(!closed_and_outward(&open));
        // Views from all sides, so that every part of the mesh is a back face in some.
        let mut open_differs = 0;
        for k in 0..12 {
            let a = k as f64 * 0.55;
            let mut p = pose();
            p.r = nalgebra::Rotation3::from_euler_angles(a, 2.0 * a, -a).into_inner();
            let all = silhouette_overlap(&cam, &m, &p, &mask, false);
            assert!(all.0 + all.1 > 1000, "{all:?}");
            assert_eq!(
                silhouette_overlap(&cam, &m, &p, &mask, true),
                all,
                "view {k}"
            );
            let culled = silhouette_overlap(&cam, &open, &p, &mask, true);
            open_differs += (culled != silhouette_overlap(&cam, &open, &p, &mask, false)) as usize;
        }
        assert!(open_differs > 0);
    }

    #[test]
    fn culling_back_faces_of_a_closed_mesh_changes_nothing() {
        let m = ape();
        assert!(closed_and_outward(&m));
        let cam = Camera::LINEMOD;
        let plain = RenderInstance::new(&m, pose());
        let culled = RenderInstance {
            cull_back_faces: true,
            ..plain
        };
        let (a, sa) = render_with_silhouettes(&cam, &[plain], &Light::default(), &[0]);
        let (b, sb) = render_with_silhouettes(&cam, &[culled], &Light::default(), &[0]);
        assert_eq!(a.instance, b.instance);
        assert_eq!(a.rgb, b.rgb);
        assert_eq!(sa[0].mask, sb[0].mask);
        assert!(a.instance.iter().filter(|&&i| i == 1).count() > 1000);
        // Reversing the winding makes the mesh inward: no longer safe to cull.
        let mut inv = m.clone();
        inv.faces.iter_mut().for_each(|f| f.swap(1, 2));
        assert!(!closed_and_outward(&inv));
    }

    #[test]
    fn nearer_objects_occlude_farther_ones_and_masks_agree() {
        let m = ape();
        let cam = Camera::LINEMOD;
        let far = RenderInstance::new(&m, pose());
        let mut near_pose = pose();
        near_pose.t.z -= 200.0;
        near_pose.t.x += 15.0;
        let near = RenderInstance::new(&m, near_pose);
        let (f, sil) = render_with_silhouettes(&cam, &[far, near], &Light::default(), &[0, 1]);
        let (vis_far, vis_near) = (f.visible_mask(0), f.visible_mask(1));
        // The near one is whole, the far one partly hidden, and visible pixels are a subset
        // of the full silhouette.
        assert_eq!(vis_near, sil[1].mask);
        let (n_far, n_full) = (
            vis_far.iter().filter(|&&v| v).count(),
            sil[0].mask.iter().filter(|&&v| v).count(),
        );
        assert!(n_far < n_full && n_far > 0);
        assert!(vis_far.iter().zip(&sil[0].mask).all(|(v, m)| !v || *m));
        // Depth is the nearer surface: where the near ape is drawn, depth is below 600 mm.
        for (d, &i) in f.depth.iter().zip(&f.instance) {
            if i == 2 {
                assert!(*d < 600.0);
            }
        }
        // The stand-alone silhouette is the same as the one made in the render pass.
        assert_eq!(silhouette(&cam, &m, &pose()).mask, sil[0].mask);
    }

    #[test]
    fn poses_behind_the_camera_draw_nothing() {
        let m = ape();
        let cam = Camera::LINEMOD;
        let mut behind = pose();
        behind.t.z = -700.0;
        let f = render(&cam, &[RenderInstance::new(&m, behind)], &Light::default());
        assert!(f.instance.iter().all(|&i| i == 0));
        let s = silhouette(&cam, &m, &behind);
        assert!(s.bbox.is_none() && s.pixel_count_all == 0);
        // Straddling the camera plane: the triangles behind are skipped, no panic.
        let mut straddle = pose();
        straddle.t = Vector3::new(0.0, 0.0, 5.0);
        let _ = render(
            &cam,
            &[RenderInstance::new(&m, straddle)],
            &Light::default(),
        );
    }

    #[test]
    fn pixel_centres_decide_coverage() {
        // A square from x = 10.5 to 20.5 (image plane) covers pixel columns 10..=19: the
        // centre of column 20 (20.5) is on the right edge, which the top-left rule excludes.
        let cam = Camera {
            fx: 100.0,
            fy: 100.0,
            cx: 0.0,
            cy: 0.0,
            width: 40,
            height: 40,
        };
        let z = 100.0f32;
        let mesh = Mesh {
            vertices: vec![
                [10.5, 10.5, z],
                [20.5, 10.5, z],
                [20.5, 20.5, z],
                [10.5, 20.5, z],
            ],
            normals: None,
            colors: None,
            faces: vec![[0, 1, 2], [0, 2, 3]],
        };
        let s = silhouette(&cam, &mesh, &Pose::identity());
        assert_eq!(s.bbox, Some([10, 10, 9, 9]));
        assert_eq!(s.pixel_count_all, 100);
    }
}
