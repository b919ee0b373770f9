//! Silhouette pixel counts of a closed mesh from its contour alone, for the silhouette
//! searches after PnP (not in the paper; `dpvl::silhouette_depth`), which render one object
//! hundreds of times per image. The rasteriser fills every front face, thousands of them a
//! pixel or less across at the searches' resolution; but on a closed, outward-wound mesh the
//! number of front faces over a point changes only where it crosses a contour edge (an edge
//! between a front and a back face), since an edge between two front faces adds one on one
//! side and takes one away on the other. So one scanline pass over the few hundred contour
//! edges gives the same pixels: those where that count is above zero. Same pixel convention
//! as [`crate::raster`]: pixel (i, j) is covered when (i + 0.5, j + 0.5) is inside, a centre
//! on a left or top edge counting as inside.

use crate::raster::{closed_and_outward, silhouette_label_counts, NEAR_MM};
use dpvl_data::Mesh;
use dpvl_geometry::{Camera, Pose};
use nalgebra::Vector3;

/// An edge of the mesh with the face that traverses it from `from` to `to` and the face that
/// traverses it the other way.
#[derive(Clone, Copy, Debug)]
struct Edge {
    from: u32,
    to: u32,
    faces: [u32; 2],
}

/// A closed, outward-wound mesh with its edges and the two faces beside each, found once.
#[derive(Clone, Debug)]
pub struct ClosedMesh {
    mesh: Mesh,
    edges: Vec<Edge>,
}

impl ClosedMesh {
    /// The mesh back (`Err`) unless it is closed and wound outwards ([`closed_and_outward`]):
    /// on an open mesh the count of front faces also changes along its borders.
    pub fn new(mesh: Mesh) -> Result<ClosedMesh, Mesh> {
        if !closed_and_outward(&mesh) {
            return Err(mesh);
        }
        let mut first = std::collections::HashMap::with_capacity(mesh.faces.len() * 3 / 2);
        let mut edges = Vec::with_capacity(mesh.faces.len() * 3 / 2);
        for (fi, f) in mesh.faces.iter().enumerate() {
            for k in 0..3 {
                let (a, b) = (f[k], f[(k + 1) % 3]);
                // Closed: each edge is met once in each direction.
                match first.remove(&(b, a)) {
                    Some(other) => edges.push(Edge {
                        from: b,
                        to: a,
                        faces: [other, fi as u32],
                    }),
                    None => {
                        first.insert((a, b), fi as u32);
                    }
                }
            }
        }
        Ok(ClosedMesh { mesh, edges })
    }

    pub fn mesh(&self) -> &Mesh {
        &self.mesh
    }

    /// How many of the silhouette's pixels inside the image carry each label, as
    /// [`silhouette_label_counts`] with back faces culled counts them (`labels` is `width *
    /// height`, values below `N`; a pixel past its end counts as label 0).
    pub fn label_counts<const N: usize>(
        &self,
        cam: &Camera,
        pose: &Pose,
        labels: &[u8],
    ) -> [u64; N] {
        const { assert!(N > 0, "at least one label") };
        let Some(screen) = project(cam, &self.mesh, pose) else {
            // A vertex at or behind the near plane: the rasteriser skips its triangles, which
            // leaves the surface open there.
            return silhouette_label_counts::<N>(cam, &self.mesh, pose, labels, true);
        };
        // Front faces have a negative signed area on screen (x right, y down), as the
        // rasteriser's culling decides it; degenerate ones are drawn by neither.
        let front: Vec<bool> = self
            .mesh
            .faces
            .iter()
            .map(|f| {
                let [a, b, c] = f.map(|i| screen[i as usize]);
                (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]) < 0.0
            })
            .collect();
        let (w, h) = (cam.width as i64, cam.height as i64);
        // (row, x, +1 or -1): where a row's pixel centres cross a contour edge, and whether the
        // count of front faces rises or falls there, left to right.
        let mut crossings: Vec<(i64, f64, i32)> = Vec::new();
        for e in &self.edges {
            let (f0, f1) = (front[e.faces[0] as usize], front[e.faces[1] as usize]);
            if f0 == f1 {
                continue;
            }
            // As its front face goes round it.
            let (p, q) = match f0 {
                true => (screen[e.from as usize], screen[e.to as usize]),
                false => (screen[e.to as usize], screen[e.from as usize]),
            };
            let (rise, top, bottom) = match p[1] < q[1] {
                true => (1, p, q),
                false => (-1, q, p),
            };
            // Rows whose centre y is in [top, bottom): a vertex on a row counts once, and a
            // centre on a top edge is inside, on a bottom edge outside.
            let j0 = ((top[1] - 0.5).ceil() as i64).max(0);
            let j1 = ((bottom[1] - 0.5).ceil() as i64).min(h);
            let slope = (bottom[0] - top[0]) / (bottom[1] - top[1]);
            for j in j0..j1 {
                let x = top[0] + (j as f64 + 0.5 - top[1]) * slope;
                crossings.push((j, x, rise));
            }
        }
        crossings.sort_unstable_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)));
        let mut counts = [0u64; N];
        let mut add_span = |j: i64, x0: f64, x1: f64| {
            // Centres at or right of x0 and left of x1: a centre on a left edge is inside.
            let i0 = ((x0 - 0.5).ceil() as i64).max(0);
            let i1 = ((x1 - 0.5).ceil() as i64).min(w);
            for i in i0..i1 {
                let l = labels.get((j * w + i) as usize).map_or(0, |&l| l as usize);
                counts[l.min(N - 1)] += 1;
            }
        };
        let mut k = 0;
        while k < crossings.len() {
            let j = crossings[k].0;
            let (mut layers, mut start) = (0i32, 0.0);
            while k < crossings.len() && crossings[k].0 == j {
                let (_, x, rise) = crossings[k];
                let before = layers;
                layers += rise;
                if before <= 0 && layers > 0 {
                    start = x;
                } else if before > 0 && layers <= 0 {
                    add_span(j, start, x);
                }
                k += 1;
            }
        }
        counts
    }
}

/// The mesh's vertices on the image plane (px), or `None` when one is nearer than
/// [`NEAR_MM`] or projects a billion pixels or more away (or to no point).
fn project(cam: &Camera, mesh: &Mesh, pose: &Pose) -> Option<Vec<[f64; 2]>> {
    // One test for all of them after the loop, which then has no branch to keep it from
    // vectorising. Beyond a billion pixels the two counters' rounding could part (the
    // rasteriser's edge functions overflow there): such poses go to the rasteriser.
    let mut ok = true;
    let screen = mesh
        .vertices
        .iter()
        .map(|v| {
            let p = pose.transform(&Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64));
            let s = [cam.fx * p.x / p.z + cam.cx, cam.fy * p.y / p.z + cam.cy];
            ok &= p.z >= NEAR_MM && s[0].abs() < 1e9 && s[1].abs() < 1e9;
            s
        })
        .collect();
    ok.then_some(screen)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    fn ape() -> Mesh {
        Mesh::parse_ply(
            include_bytes!("../../../assets/models/obj_000001.ply"),
            "ape",
        )
        .unwrap()
    }

    /// Labels in stripes and rings, so that a pixel counted in the wrong place shows.
    fn labels(cam: &Camera) -> Vec<u8> {
        (0..cam.width * cam.height)
            .map(|i| ((i % cam.width / 7 + i / cam.width / 5) % 3) as u8)
            .collect()
    }

    /// The contour's counts are the rasteriser's, pixel for pixel, over many views, at the
    /// searches' working resolution and at the full one, with the object across the image's
    /// border too.
    #[test]
    fn the_contour_counts_the_rasterisers_pixels() {
        let closed = ClosedMesh::new(ape()).expect("the embedded ape is closed");
        let full = Camera::LINEMOD;
        let small = Camera {
            fx: full.fx / 4.0,
            fy: full.fy / 4.0,
            cx: full.cx / 4.0,
            cy: full.cy / 4.0,
            width: full.width / 4,
            height: full.height / 4,
        };
        let mut compared = 0;
        for cam in [full, small] {
            let labels = labels(&cam);
            for k in 0..40 {
                let a = k as f64 * 0.37;
                let r = *Rotation3::from_euler_angles(a, 2.0 * a + 0.3, -1.3 * a).matrix();
                // Across the image, some views past its left, right, top and bottom borders.
                let t = Vector3::new(
                    -330.0 + 17.0 * k as f64,
                    -250.0 + 13.0 * k as f64,
                    420.0 + 25.0 * k as f64,
                );
                let pose = Pose { r, t };
                let want = silhouette_label_counts::<3>(&cam, closed.mesh(), &pose, &labels, true);
                let got = closed.label_counts::<3>(&cam, &pose, &labels);
                assert_eq!(got, want, "view {k} at {}x{}", cam.width, cam.height);
                compared += (want.iter().sum::<u64>() > 0) as usize;
            }
        }
        assert!(compared > 60, "only {compared} views showed the ape");
    }

    /// An open mesh is refused: its borders change the count of front faces too.
    #[test]
    fn an_open_mesh_is_refused() {
        let mut open = ape();
        open.faces.pop();
        assert!(ClosedMesh::new(open).is_err());
    }
}
