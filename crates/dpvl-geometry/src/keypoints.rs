//! The object's keypoints (paper Sec. 3.5, following PVNet): 8 points by farthest point
//! sampling on the model's vertices, then the bounding-box centre, always in that order.

use nalgebra::{Point2, Vector3};

/// 3D keypoints in model coordinates (mm): the FPS points, then the centre.
pub type Keypoints3d = Vec<Vector3<f64>>;
/// 2D keypoints in image-plane coordinates (pixels), in the same order as [`Keypoints3d`].
pub type Keypoints2d = Vec<Point2<f64>>;

/// The number of FPS keypoints PVNet and the paper use.
pub const FPS_KEYPOINTS: usize = 8;

/// The centre of the axis-aligned bounding box, `(max + min) / 2`. `None` for no points.
pub fn bounding_box_centre(points: &[Vector3<f64>]) -> Option<Vector3<f64>> {
    let first = points.first()?;
    let (mut lo, mut hi) = (*first, *first);
    for p in points {
        lo = lo.inf(p);
        hi = hi.sup(p);
    }
    Some((lo + hi) / 2.0)
}

/// Greedy farthest point sampling of `count` points, starting from the point farthest from
/// `start_from` (PVNet starts from the bounding-box centre). Returns indices into `points`;
/// fewer than `count` when there are fewer distinct points. Non-finite points are never picked.
pub fn farthest_point_sampling(
    points: &[Vector3<f64>],
    count: usize,
    start_from: &Vector3<f64>,
) -> Vec<usize> {
    let finite = |p: &Vector3<f64>| p.iter().all(|v| v.is_finite());
    // Distance from each point to the chosen set; the start point seeds it.
    let mut dist: Vec<f64> = points
        .iter()
        .map(|p| {
            if finite(p) {
                (p - start_from).norm_squared()
            } else {
                f64::NEG_INFINITY
            }
        })
        .collect();
    let mut chosen = Vec::with_capacity(count);
    while chosen.len() < count {
        let Some((best, &d)) = dist
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1).then(b.0.cmp(&a.0)))
        else {
            break;
        };
        // Once every remaining point coincides with a chosen one there is nothing new.
        if !chosen.is_empty() && d <= 0.0 || d == f64::NEG_INFINITY {
            break;
        }
        chosen.push(best);
        let c = points[best];
        // The start point only picks the first sample; it is not part of the set.
        let first = chosen.len() == 1;
        for (di, p) in dist.iter_mut().zip(points) {
            if *di > f64::NEG_INFINITY {
                let d = (p - c).norm_squared();
                *di = if first { d } else { di.min(d) };
            }
        }
    }
    chosen
}

/// The 9 keypoints of an object: 8 FPS points, then the bounding-box centre.
/// Errors when the mesh has fewer than 8 distinct finite vertices.
pub fn object_keypoints(vertices: &[Vector3<f64>]) -> Result<Keypoints3d, String> {
    let finite: Vec<Vector3<f64>> = vertices
        .iter()
        .filter(|p| p.iter().all(|v| v.is_finite()))
        .copied()
        .collect();
    let centre = bounding_box_centre(&finite).ok_or("the model has no finite vertices")?;
    let picked = farthest_point_sampling(&finite, FPS_KEYPOINTS, &centre);
    if picked.len() < FPS_KEYPOINTS {
        return Err(format!(
            "the model has only {} distinct vertices, {} are needed",
            picked.len(),
            FPS_KEYPOINTS
        ));
    }
    let mut kps: Keypoints3d = picked.iter().map(|&i| finite[i]).collect();
    kps.push(centre);
    Ok(kps)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cube_corners_and_inside() -> Vec<Vector3<f64>> {
        let mut pts = vec![];
        // A cube of side 2: corners are at least 2 apart, and the interior points are less
        // than 2 from every corner, so FPS must take all corners first.
        for x in [-1.0, 1.0] {
            for y in [-1.0, 1.0] {
                for z in [-1.0, 1.0] {
                    pts.push(Vector3::new(x, y, z));
                }
            }
        }
        for i in 0..50 {
            let f = (i as f64 / 50.0 - 0.5) * 0.2;
            pts.push(Vector3::new(f, -f, f * 0.5));
        }
        pts
    }

    #[test]
    fn fps_of_a_box_picks_its_corners_then_the_centre() {
        let pts = cube_corners_and_inside();
        let kps = object_keypoints(&pts).unwrap();
        assert_eq!(kps.len(), 9);
        for k in &kps[..8] {
            assert_eq!((k.x.abs(), k.y.abs(), k.z.abs()), (1.0, 1.0, 1.0));
        }
        let mut uniq: Vec<_> = kps[..8].iter().map(|k| (k.x, k.y, k.z)).collect();
        uniq.dedup();
        uniq.sort_by(|a, b| a.partial_cmp(b).unwrap());
        uniq.dedup();
        assert_eq!(uniq.len(), 8);
        assert_eq!(kps[8], Vector3::zeros());
    }

    #[test]
    fn fps_starts_farthest_from_the_centre_and_is_greedy() {
        let pts = vec![
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(10.0, 0.0, 0.0),
            Vector3::new(-3.0, 0.0, 0.0),
            Vector3::new(4.0, 0.0, 0.0),
        ];
        let centre = bounding_box_centre(&pts).unwrap();
        assert_eq!(centre, Vector3::new(3.5, 0.0, 0.0));
        let idx = farthest_point_sampling(&pts, 3, &centre);
        // -3 is 6.5 from the centre, 10 is 6.5 too: ties go to the lower index (10 is index 1).
        assert_eq!(idx, vec![1, 2, 3]);
    }

    #[test]
    fn too_few_points_is_an_error_not_a_panic() {
        assert!(object_keypoints(&[]).is_err());
        let same = vec![Vector3::new(1.0, 1.0, 1.0); 100];
        assert!(object_keypoints(&same).is_err());
        let nan = vec![Vector3::new(f64::NAN, 0.0, 0.0); 10];
        assert!(object_keypoints(&nan).is_err());
    }
}
