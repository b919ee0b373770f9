//! Depth from the silhouette, a refinement after PnP (not in the paper). PnP on the 9 voted
//! keypoints places the object well across the image but poorly in depth: depth shows only
//! in the keypoints' spread, so a few pixels of keypoint error become several percent of the
//! distance, and that, not the rotation, is what fails ADD(-S) (docs/EXPERIMENTS.md). The
//! predicted mask measures the object's extent over hundreds of boundary pixels instead. This
//! keeps PnP's rotation and the direction of its translation (the projected centre), and picks
//! the distance along that ray whose rendered silhouette best explains the predicted mask
//! ([`refine_depth`]); then it turns the object and moves it along its ray where the
//! silhouette fits better still, held by the keypoints ([`refine_pose`]), which corrects
//! about half of PnP's rotation error. Its starts are screened ([`screen_starts`]) from both
//! PnP modes' poses and those with one keypoint left out ([`leave_one_out_poses`]), and the
//! best of their searches is kept ([`best_fit`]).

use dpvl_data::Mesh;
use dpvl_geometry::crop::mask_box;
use dpvl_geometry::pnp::solve_pnp;
use dpvl_geometry::{Camera, Pose};
use dpvl_render::outline::ClosedMesh;
use dpvl_render::raster::silhouette_label_counts;
use nalgebra::{Point2, Rotation3, Vector3};
use rayon::prelude::*;

/// The object's mesh as the searches render it, prepared once, because each search renders
/// it hundreds of times: a closed, outward-wound mesh is counted from its contour edges alone
/// ([`ClosedMesh`]: the same pixels as filling its front faces, 2.1-2.9x faster at the
/// searches' 128 pixels), any other by filling every face.
#[derive(Clone, Debug)]
pub struct SilhouetteModel {
    shape: Shape,
}

/// The mesh once, as the silhouette is counted from it.
#[derive(Clone, Debug)]
enum Shape {
    /// Closed and wound outwards (`closed_and_outward`): its front faces alone cover its
    /// outline, and where they change is its contour.
    Closed(ClosedMesh),
    /// Any other mesh: every face filled.
    Open(Mesh),
}

impl SilhouetteModel {
    pub fn new(mesh: Mesh) -> SilhouetteModel {
        let shape = match ClosedMesh::new(mesh) {
            Ok(closed) => Shape::Closed(closed),
            Err(open) => Shape::Open(open),
        };
        SilhouetteModel { shape }
    }

    pub fn mesh(&self) -> &Mesh {
        match &self.shape {
            Shape::Closed(c) => c.mesh(),
            Shape::Open(m) => m,
        }
    }

    /// Whether the mesh is closed and wound outwards: counted from its contour, its back
    /// faces never drawn.
    pub fn is_closed(&self) -> bool {
        matches!(self.shape, Shape::Closed(_))
    }

    /// How many of the silhouette's pixels at `pose` carry each of `labels`' 3 labels.
    fn label_counts(&self, cam: &Camera, pose: &Pose, labels: &[u8]) -> [u64; 3] {
        match &self.shape {
            Shape::Closed(c) => c.label_counts::<3>(cam, pose, labels),
            Shape::Open(m) => silhouette_label_counts::<3>(cam, m, pose, labels, false),
        }
    }
}

/// How far (as a factor of PnP's distance) the search looks, and how finely.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DepthSearch {
    /// The nearest and farthest distance tried, as factors of PnP's.
    pub range: (f64, f64),
    /// The coarse grid's number of factors (log-spaced over `range`).
    pub coarse: usize,
    /// The fine grid's number of factors around the coarse best, one coarse step either side.
    pub fine: usize,
    /// A silhouette pixel outside the mask costs this much against one inside it gains: below
    /// 1, because an occluder hides part of the silhouette from the mask; above 0, or the
    /// nearest distance (the largest silhouette) would always win.
    pub outside_cost: f64,
    /// A silhouette pixel outside the mask counts only within this share of the mask box's
    /// longer side from the mask; farther ones are taken for hidden by an occluder. Without
    /// it, where an occluder hides more than 1 / (1 + outside_cost) of the outline (56% at
    /// 0.8), a smaller silhouette (a farther object) sheds more cost on the hidden side than it
    /// loses on the seen side, and the search moves an occluded object away. Infinity counts
    /// every pixel outside (the search before this).
    pub outside_band: f64,
    /// Masks with fewer pixels than this are left to PnP alone.
    pub min_mask_pixels: usize,
    /// The search runs at a reduced resolution where the mask's box is wider or taller than
    /// this many pixels: a render costs in proportion to the silhouette's area, and a box of
    /// this size already measures its scale to well under 1%.
    pub max_side: u32,
    /// After the distance, a local search of the rotation and distance together
    /// ([`refine_pose`]); `None` keeps PnP's rotation.
    pub pose: Option<PoseSearch>,
}

/// The local search of [`refine_pose`]: a pattern search over the rotation (three small turns
/// about the object's centre) and the distance, which halves its steps when no neighbour
/// scores better.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseSearch {
    /// The first and the smallest turn tried, in degrees.
    pub rotation_step_deg: (f64, f64),
    /// The first step of the distance, as a fraction of it.
    pub depth_step: f64,
    /// What a squared pixel of keypoint reprojection error costs, in silhouette pixels: the
    /// keypoints hold the rotation where the silhouette cannot tell (a symmetric outline).
    pub keypoint_weight: f64,
    /// A keypoint further than this from its vote (px) costs no more: a wrong vote must not
    /// pull the pose.
    pub keypoint_cap_px: f64,
    /// At most this many rounds of 8 renders.
    pub max_rounds: usize,
    /// Also consider the other PnP mode's pose (plain or uncertainty) as a start: where the
    /// two disagree, one of them is often nearer the truth, and the fit tells which
    /// (docs/EXPERIMENTS.md, "Two starts").
    pub from_both_pnp_modes: bool,
    /// Also consider PnP's poses with each of the 9 keypoints left out in turn: where one vote
    /// is far off (a part of the object hidden or mistaken), the pose without it is often the
    /// one to start from.
    pub leave_one_out: bool,
    /// Search from this many of the candidate starts (the PnP modes' poses, then the
    /// leave-one-out ones), the ones the objective ranks highest at the asked pose's distance
    /// on the silhouette ([`screen_starts`]); the best fit of their searches is kept.
    pub starts: usize,
}

impl Default for PoseSearch {
    fn default() -> Self {
        PoseSearch {
            // Halving down to 0.5 degrees (0.25 before): the same scores for a seventh fewer
            // renders (docs/EXPERIMENTS.md, "Two starts"). Capping the rounds at 15 scored
            // the same on the held-out sets but stopped short of the truth in this module's
            // test of a clean turned pose, so the cap stays at 30.
            rotation_step_deg: (4.0, 0.5),
            depth_step: 0.02,
            // Tuned on the first 50 upright held-out apes (plain / uncertainty PnP's ADD(-S)
            // and 2D projection, docs/EXPERIMENTS.md): a plateau from 0.03 to 0.3, 1 and 3
            // worse (the keypoints then hold PnP's rotation error).
            keypoint_weight: 0.1,
            keypoint_cap_px: 20.0,
            max_rounds: 30,
            from_both_pnp_modes: true,
            // Screening 11 candidates for 2 searches: the ape 48 -> 52% ADD(-S), the driller
            // 62 -> 69% and 69 -> 73% 2D projection on the upright held-out photos, for longer
            // searches (docs/EXPERIMENTS.md, "Leave-one-out starts").
            leave_one_out: true,
            starts: 2,
        }
    }
}

impl PoseSearch {
    /// The search from the asked PnP mode's pose alone: no other candidates, one search (the
    /// fastest; `--silhouette-one-start`).
    pub fn one_start(self) -> PoseSearch {
        PoseSearch {
            from_both_pnp_modes: false,
            leave_one_out: false,
            starts: 1,
            ..self
        }
    }
}

impl Default for DepthSearch {
    fn default() -> Self {
        DepthSearch {
            range: (0.7, 1.4),
            coarse: 24,
            fine: 12,
            // Tuned on the first 50 upright held-out apes (uncertainty PnP's ADD(-S)): 20% at
            // 0.4, 42% at 0.6, 44% at 0.8, 34% at 1.0 (docs/EXPERIMENTS.md).
            outside_cost: 0.8,
            // 0.1 with the corrected voting: over 500 upright held-out images each, the ape 260
            // -> 273 within ADD(-S) and 401 -> 417 within 5 px, the driller 355 -> 370 and
            // 361 -> 378 (0.2 was tried on the ape's 150 val photos alone, and was no better;
            // docs/EXPERIMENTS.md, "Occlusion").
            outside_band: 0.1,
            min_mask_pixels: 50,
            max_side: 128,
            pose: Some(PoseSearch::default()),
        }
    }
}

/// How well the object at `pose` explains the predicted visible mask, labelled by
/// [`label_outline`]: the silhouette's pixels inside the mask, less `outside_cost` for each
/// outside it near enough to count.
pub fn silhouette_agreement(
    cam: &Camera,
    model: &SilhouetteModel,
    pose: &Pose,
    labels: &[u8],
    outside_cost: f64,
) -> f64 {
    let [_far, near, inside] = model.label_counts(cam, pose, labels);
    inside as f64 - outside_cost * near as f64
}

/// A pixel far outside the mask (not counted), outside it near enough to count, or in it.
pub const FAR: u8 = 0;
pub const NEAR: u8 = 1;
pub const IN: u8 = 2;

/// `mask` (`width * height`) labelled [`IN`], [`NEAR`] (outside it, within `band` pixels of
/// it) or [`FAR`]. Distances are chamfer distances (steps of 1 and sqrt 2), within 8% of the
/// Euclidean.
pub fn label_outline(mask: &[bool], width: usize, band: f64) -> Vec<u8> {
    if !band.is_finite() {
        return mask.iter().map(|&m| if m { IN } else { NEAR }).collect();
    }
    let w = width.max(1);
    let h = mask.len() / w;
    let mut d: Vec<f64> = mask
        .iter()
        .map(|&m| if m { 0.0 } else { f64::INFINITY })
        .collect();
    let diag = std::f64::consts::SQRT_2;
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let mut v = d[i];
            if x > 0 {
                v = v.min(d[i - 1] + 1.0);
            }
            if y > 0 {
                v = v.min(d[i - w] + 1.0);
                if x > 0 {
                    v = v.min(d[i - w - 1] + diag);
                }
                if x + 1 < w {
                    v = v.min(d[i - w + 1] + diag);
                }
            }
            d[i] = v;
        }
    }
    for y in (0..h).rev() {
        for x in (0..w).rev() {
            let i = y * w + x;
            let mut v = d[i];
            if x + 1 < w {
                v = v.min(d[i + 1] + 1.0);
            }
            if y + 1 < h {
                v = v.min(d[i + w] + 1.0);
                if x + 1 < w {
                    v = v.min(d[i + w + 1] + diag);
                }
                if x > 0 {
                    v = v.min(d[i + w - 1] + diag);
                }
            }
            d[i] = v;
        }
    }
    d.iter()
        .map(|&v| match v {
            0.0 => IN,
            v if v <= band => NEAR,
            _ => FAR,
        })
        .collect()
}

/// The camera and labelled mask the searches score on: [`working_resolution`], then
/// [`label_outline`] with the search's band. `None` when the reduced mask is empty (a thin
/// mask the block rule erases): every candidate would then score 0, and the first would win.
fn outline_at_working_resolution(
    cam: &Camera,
    mask: &[bool],
    search: &DepthSearch,
) -> Option<(Camera, Vec<u8>)> {
    let (small, small_mask) = working_resolution(cam, mask, search.max_side);
    let w = small.width as usize;
    let b = mask_box(&small_mask, w)?;
    let side = (b[2] - b[0]).max(b[3] - b[1]);
    let labels = label_outline(&small_mask, w, search.outside_band * side);
    Some((small, labels))
}

/// PnP's `pose` moved along its own ray to the distance whose silhouette best explains `mask`;
/// `None` when the mask is too small to say, `mask` is not the camera's size, or every
/// distance tried scores the same (the silhouette cannot tell them apart).
pub fn refine_depth(
    cam: &Camera,
    model: &SilhouetteModel,
    pose: &Pose,
    mask: &[bool],
    search: &DepthSearch,
) -> Option<Pose> {
    let (lo, hi) = search.range;
    let range_ok = lo > 0.0 && lo < 1.0 && hi > 1.0 && hi.is_finite();
    if !(range_ok && search.coarse >= 2 && can_refine(cam, pose, mask, search)) {
        return None;
    }
    let at = |f: f64| Pose {
        r: pose.r,
        t: pose.t * f,
    };
    let (cam, labels) = outline_at_working_resolution(cam, mask, search)?;
    let score = |f: &f64| silhouette_agreement(&cam, model, &at(*f), &labels, search.outside_cost);
    let step = (hi / lo).ln() / (search.coarse - 1) as f64;
    let coarse = (0..search.coarse).map(|i| lo * (step * i as f64).exp());
    // PnP's own distance is a candidate too, so the search never makes the fit worse.
    let coarse = scored(coarse.chain([1.0]).collect(), &score);
    // A silhouette that scores the same at every distance says nothing of it (a mesh that
    // draws no pixel there: a point cloud, a model in metres, another object's); the first of
    // the equals would move the pose to the nearest distance tried.
    if coarse.iter().all(|c| c.1 == coarse[0].1) {
        return None;
    }
    let best = highest(coarse)?;
    let fine = (0..search.fine).map(|i| {
        let u = -1.0 + 2.0 * (i as f64 + 0.5) / search.fine as f64;
        best.0 * (step * u).exp()
    });
    let best = best_of(fine.chain([best.0]).collect(), &score)?;
    Some(at(best.0))
}

/// Voted keypoints to hold the rotation: the model's points and the image points they were
/// voted at (px).
pub struct KeypointFit<'a> {
    pub model: &'a [Vector3<f64>],
    pub image: &'a [Point2<f64>],
    /// The point the turns are about (model frame, mm): the object's centre, so that a turn
    /// does not move it.
    pub centre: Vector3<f64>,
}

/// A pose from [`refine_pose`], with its score: the silhouette's agreement less the keypoints'
/// cost, comparable between searches on the same mask and keypoints.
#[derive(Clone, Copy, Debug)]
pub struct PoseFit {
    pub pose: Pose,
    pub score: f64,
}

/// What [`refine_pose`] maximises on one mask and one set of voted keypoints: the
/// silhouette's agreement with the mask (in full-resolution pixels, whatever resolution it is
/// rendered at) less `keypoint_weight` times the keypoints' squared reprojection errors, each
/// capped so that one badly voted keypoint cannot outweigh the outline.
pub struct PoseObjective<'a> {
    cam: Camera,
    /// The mask at `cam`'s resolution, labelled by [`label_outline`].
    labels: Vec<u8>,
    model: &'a SilhouetteModel,
    keypoints: &'a KeypointFit<'a>,
    full: Camera,
    area: f64,
    cap: f64,
    outside_cost: f64,
    keypoint_weight: f64,
}

impl<'a> PoseObjective<'a> {
    /// The objective on `mask` (the camera's size), at the working resolution `search` asks
    /// for; `None` when the mask is not the camera's size or too small to judge a silhouette by.
    pub fn new(
        cam: &Camera,
        model: &'a SilhouetteModel,
        mask: &[bool],
        keypoints: &'a KeypointFit<'a>,
        search: &DepthSearch,
        ps: &PoseSearch,
    ) -> Option<Self> {
        if !mask_can_judge(cam, mask, search) {
            return None;
        }
        let (small, labels) = outline_at_working_resolution(cam, mask, search)?;
        Some(PoseObjective {
            area: (cam.width as f64 / small.width as f64).powi(2),
            cam: small,
            labels,
            model,
            keypoints,
            full: *cam,
            cap: ps.keypoint_cap_px.powi(2),
            outside_cost: search.outside_cost,
            keypoint_weight: ps.keypoint_weight,
        })
    }

    /// Higher is better: comparable between poses on the same mask and keypoints.
    pub fn score(&self, p: &Pose) -> f64 {
        let outline =
            silhouette_agreement(&self.cam, self.model, p, &self.labels, self.outside_cost);
        let reprojection: f64 = self
            .keypoints
            .model
            .iter()
            .zip(self.keypoints.image)
            .map(|(x, u)| {
                self.full
                    .project(&p.transform(x))
                    .map_or(self.cap, |q| (q - u).norm_squared().min(self.cap))
            })
            .sum();
        outline * self.area - self.keypoint_weight * reprojection
    }
}

/// `pose` (already at its silhouette's distance, [`refine_depth`]) turned and moved along its
/// ray to where the silhouette explains `mask` best, less what the keypoints' reprojection
/// error costs; `None` when the mask is too small to say. PnP's rotation is 11-12 degrees off
/// on the shipped ape's held-out images, and that error also biases the distance the outline
/// gives.
pub fn refine_pose(
    cam: &Camera,
    model: &SilhouetteModel,
    pose: &Pose,
    mask: &[bool],
    keypoints: &KeypointFit,
    search: &DepthSearch,
    ps: &PoseSearch,
) -> Option<PoseFit> {
    if !can_refine(cam, pose, mask, search) || keypoints.model.len() != keypoints.image.len() {
        return None;
    }
    let objective = PoseObjective::new(cam, model, mask, keypoints, search, ps)?;
    let score = |p: &Pose| objective.score(p);
    let (mut turn, min_turn) = (
        ps.rotation_step_deg.0.to_radians(),
        ps.rotation_step_deg.1.to_radians(),
    );
    let mut depth = ps.depth_step;
    let mut best = (*pose, score(pose));
    for _ in 0..ps.max_rounds {
        if turn < min_turn {
            break;
        }
        let neighbours: Vec<Pose> = (0..8)
            .map(|i| {
                let sign = if i % 2 == 0 { 1.0 } else { -1.0 };
                match i / 2 {
                    3 => Pose {
                        r: best.0.r,
                        t: best.0.t * (1.0 + sign * depth),
                    },
                    axis => {
                        let mut v = Vector3::zeros();
                        v[axis] = sign * turn;
                        turn_about(&best.0, &keypoints.centre, &v)
                    }
                }
            })
            .collect();
        match best_of(neighbours, &score) {
            Some(n) if n.1 > best.1 => best = n,
            _ => {
                turn /= 2.0;
                depth /= 2.0;
            }
        }
    }
    Some(PoseFit {
        pose: best.0,
        score: best.1,
    })
}

/// Plain PnP's pose on each `model.len() - 1` of the keypoints (one left out in turn), those
/// in front of the camera: candidate starts for [`refine_pose`] where one vote is far off.
pub fn leave_one_out_poses(
    model: &[Vector3<f64>],
    image: &[Point2<f64>],
    cam: &Camera,
) -> Vec<Pose> {
    (0..model.len().min(image.len()))
        .filter_map(|out| {
            let (m, i): (Vec<Vector3<f64>>, Vec<Point2<f64>>) = model
                .iter()
                .zip(image)
                .enumerate()
                .filter(|(k, _)| *k != out)
                .map(|(_, (x, u))| (*x, *u))
                .unzip();
            solve_pnp(&m, &i, cam, None)
                .ok()
                .filter(|p| p.is_finite() && p.t.z > 0.0)
        })
        .collect()
}

/// Which of `candidates` to search from: the indices of the `keep` that `objective` ranks
/// highest once each is moved along its own ray to `depth` (mm, the first candidate's distance
/// on the silhouette), the earlier of equals first; all of them, in order, when there are no
/// more than `keep`. Scoring a start costs one render, a search a few hundred.
pub fn screen_starts(
    objective: &PoseObjective,
    candidates: &[Pose],
    depth: f64,
    keep: usize,
) -> Vec<usize> {
    if candidates.len() <= keep {
        return (0..candidates.len()).collect();
    }
    let mut scored: Vec<(usize, f64)> = candidates
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let moved = Pose {
                r: p.r,
                t: p.t * (depth / p.t.z),
            };
            (i, objective.score(&moved))
        })
        .collect();
    // Stable: on a tie the earlier candidate (the asked PnP mode's) stays ahead.
    scored.sort_by(|a, b| b.1.total_cmp(&a.1));
    scored.into_iter().take(keep).map(|(i, _)| i).collect()
}

/// The best of several searches' ends (one per start): the highest score, the earliest of
/// equals, so that on a tie the start given first (the one the screen ranked highest) wins.
pub fn best_fit(fits: impl IntoIterator<Item = PoseFit>) -> Option<PoseFit> {
    fits.into_iter().fold(None, |best, f| match best {
        Some(b) if b.score >= f.score => Some(b),
        _ => Some(f),
    })
}

/// Whether `mask` (the camera's size) has pixels enough to judge a silhouette by, and `pose`
/// is a finite pose in front of the camera: what both searches need.
fn can_refine(cam: &Camera, pose: &Pose, mask: &[bool], search: &DepthSearch) -> bool {
    mask_can_judge(cam, mask, search) && pose.is_finite() && pose.t.z > 0.0
}

/// Whether `mask` is the camera's size and has pixels enough to judge a silhouette by.
fn mask_can_judge(cam: &Camera, mask: &[bool], search: &DepthSearch) -> bool {
    mask.len() == (cam.width * cam.height) as usize
        && mask.iter().filter(|m| **m).count() >= search.min_mask_pixels.max(1)
}

/// `pose` turned by the axis-angle `v` (camera frame) about the model point `centre`.
fn turn_about(pose: &Pose, centre: &Vector3<f64>, v: &Vector3<f64>) -> Pose {
    let r = Rotation3::new(*v).into_inner() * pose.r;
    let c = pose.transform(centre);
    Pose {
        r,
        t: c - r * centre,
    }
}

/// `cam` and `mask` at 1/k of their resolution, k the smallest integer that brings the mask's
/// box within `max_side` pixels: a reduced pixel is the block of k x k whose centre it shares
/// (K scaled by 1/k), and it is in the mask when at least half of its block is.
fn working_resolution(cam: &Camera, mask: &[bool], max_side: u32) -> (Camera, Vec<bool>) {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let side = mask_box(mask, w).map_or(1.0, |b| (b[2] - b[0]).max(b[3] - b[1]));
    let k = (side as usize).div_ceil(max_side.max(1) as usize).max(1);
    if k == 1 {
        return (*cam, mask.to_vec());
    }
    let (sw, sh) = (w / k, h / k);
    let mut small = vec![false; sw * sh];
    for (j, row) in small.chunks_mut(sw.max(1)).enumerate() {
        for (i, out) in row.iter_mut().enumerate() {
            let n = (0..k)
                .flat_map(|dy| (0..k).map(move |dx| (j * k + dy) * w + i * k + dx))
                .filter(|&p| mask[p])
                .count();
            *out = 2 * n >= k * k;
        }
    }
    let f = 1.0 / k as f64;
    let small_cam = Camera {
        fx: cam.fx * f,
        fy: cam.fy * f,
        cx: cam.cx * f,
        cy: cam.cy * f,
        width: sw as u32,
        height: sh as u32,
    };
    (small_cam, small)
}

/// The candidate with the highest score (the first of equals). The renders run in parallel:
/// this runs after the network, whose threads are idle by then.
fn best_of<T: Sync>(candidates: Vec<T>, score: &(impl Fn(&T) -> f64 + Sync)) -> Option<(T, f64)> {
    highest(scored(candidates, score))
}

/// Each candidate with its score, scored in parallel.
fn scored<T: Sync>(candidates: Vec<T>, score: &(impl Fn(&T) -> f64 + Sync)) -> Vec<(T, f64)> {
    let scores: Vec<f64> = candidates.par_iter().map(score).collect();
    candidates.into_iter().zip(scores).collect()
}

/// The candidate with the highest score, the first of equals.
fn highest<T>(scored: Vec<(T, f64)>) -> Option<(T, f64)> {
    scored
        .into_iter()
        .fold(None, |best: Option<(T, f64)>, c| match best {
            Some(b) if b.1 >= c.1 => Some(b),
            _ => Some(c),
        })
}

#[cfg(test)]
mod tests {
    use super::*;
    use dpvl_render::raster::silhouette;
    use nalgebra::{Matrix3, Rotation3, Vector3};

    fn ape() -> Mesh {
        crate::assets::ape_mesh()
    }

    fn ape_model() -> SilhouetteModel {
        let m = SilhouetteModel::new(ape());
        // The embedded ape is closed: the searches below count its contour.
        assert!(m.is_closed());
        m
    }

    fn pose(z: f64) -> Pose {
        Pose {
            r: *Rotation3::from_euler_angles(2.0, 0.4, -0.3).matrix(),
            t: Vector3::new(40.0, -30.0, z),
        }
    }

    #[test]
    fn a_pose_too_far_or_too_near_comes_back_to_the_silhouettes_distance() {
        let cam = Camera::LINEMOD;
        let (mesh, model) = (ape(), ape_model());
        let truth = pose(800.0);
        let mask = silhouette(&cam, &mesh, &truth).mask;
        for off in [0.9, 0.95, 1.06, 1.15] {
            let start = Pose {
                r: truth.r,
                t: truth.t * off,
            };
            let r = refine_depth(&cam, &model, &start, &mask, &DepthSearch::default())
                .expect("a refinement");
            let z = r.t.z;
            assert!(
                (z - 800.0).abs() < 0.005 * 800.0,
                "from {:.0} mm: {z:.1} mm",
                start.t.z
            );
            // Along the ray: the projected centre does not move.
            let c = |p: &Pose| cam.project(&p.t).unwrap();
            assert!((c(&r) - c(&start)).norm() < 1e-9);
        }
    }

    /// The ape's silhouette at `truth` with the left `num / den` of its box hidden, as an
    /// occluder on that side would leave the visible mask.
    fn left_hidden(cam: &Camera, truth: &Pose, num: i64, den: i64) -> Vec<bool> {
        let s = silhouette(cam, &ape(), truth);
        let [x0, _, w, _] = s.bbox.unwrap();
        let cut = x0 + w * num / den;
        s.mask
            .iter()
            .enumerate()
            .map(|(i, &m)| m && (i as i64 % cam.width as i64) >= cut)
            .collect()
    }

    #[test]
    fn an_occluded_mask_still_gives_the_distance() {
        // A third of the silhouette hidden (its left part): the mask is smaller, but a pixel
        // of silhouette outside it costs no more than one inside gains, so the distance holds.
        let cam = Camera::LINEMOD;
        let model = ape_model();
        let truth = pose(1000.0);
        let mask = left_hidden(&cam, &truth, 1, 3);
        let start = Pose {
            r: truth.r,
            t: truth.t * 1.08,
        };
        let r = refine_depth(&cam, &model, &start, &mask, &DepthSearch::default()).unwrap();
        assert!((r.t.z - 1000.0).abs() < 0.02 * 1000.0, "{:.1} mm", r.t.z);
    }

    #[test]
    fn a_mostly_hidden_outline_keeps_its_distance_with_the_band() {
        // Only the right 35% of the silhouette shows: most of its outline is hidden, and
        // counting every hidden pixel outside the mask pulls the object away; counting only
        // those near the mask keeps it.
        let cam = Camera::LINEMOD;
        let model = ape_model();
        let truth = pose(1000.0);
        let mask = left_hidden(&cam, &truth, 65, 100);
        let depth = |band: f64| {
            let search = DepthSearch {
                outside_band: band,
                ..DepthSearch::default()
            };
            refine_depth(&cam, &model, &truth, &mask, &search)
                .unwrap()
                .t
                .z
        };
        let (all, near) = (depth(f64::INFINITY), depth(0.1));
        assert!(all > 1020.0, "every hidden pixel counted: {all:.1} mm");
        assert!((near - 1000.0).abs() < 10.0, "the band: {near:.1} mm");
    }

    #[test]
    fn the_outline_labels_mark_the_band_around_the_mask() {
        // One pixel of mask at (5, 5) in a 12 x 10 image.
        let mut mask = vec![false; 120];
        mask[5 * 12 + 5] = true;
        let labels = label_outline(&mask, 12, 2.0);
        let at = |x: usize, y: usize| labels[y * 12 + x];
        assert_eq!(at(5, 5), IN);
        assert_eq!((at(7, 5), at(5, 3), at(6, 6)), (NEAR, NEAR, NEAR));
        // 3 px along a row and 2 sqrt 2 on the diagonal plus one more step are beyond 2 px.
        assert_eq!((at(8, 5), at(7, 7), at(0, 0)), (FAR, FAR, FAR));
        // At 1.5 px the diagonal neighbour (sqrt 2) is near and the one 2 px along a row is
        // not: 4-neighbour steps would put the diagonal at 2.
        let labels = label_outline(&mask, 12, 1.5);
        assert_eq!((labels[6 * 12 + 6], labels[5 * 12 + 7]), (NEAR, FAR));
        assert!(label_outline(&mask, 12, f64::INFINITY)
            .iter()
            .all(|&l| l != FAR));
    }

    /// The rotation error between two poses, in degrees.
    fn degrees_apart(a: &Pose, b: &Pose) -> f64 {
        let c = ((a.r.transpose() * b.r).trace() - 1.0) / 2.0;
        c.clamp(-1.0, 1.0).acos().to_degrees()
    }

    /// The mesh's 9 keypoints and where `truth` puts them in the image: perfect votes.
    fn keypoints_seen(
        cam: &Camera,
        mesh: &Mesh,
        truth: &Pose,
    ) -> (Vec<Vector3<f64>>, Vec<Point2<f64>>) {
        let model = dpvl_geometry::object_keypoints(&mesh.vertices_f64())
            .unwrap()
            .to_vec();
        let image = model
            .iter()
            .map(|x| cam.project(&truth.transform(x)).unwrap())
            .collect();
        (model, image)
    }

    #[test]
    fn a_turned_pose_comes_back_to_the_silhouette_and_keypoints() {
        let cam = Camera::LINEMOD;
        let (mesh, sm) = (ape(), ape_model());
        let truth = pose(800.0);
        let mask = silhouette(&cam, &mesh, &truth).mask;
        let (model, mut image) = keypoints_seen(&cam, &mesh, &truth);
        // One vote far off: capped, it must not pull the pose.
        image[2].x += 60.0;
        let fit = KeypointFit {
            model: &model,
            image: &image,
            centre: model[8],
        };
        let turned = turn_about(&truth, &model[8], &Vector3::new(0.06, -0.05, 0.04));
        let start = Pose {
            r: turned.r,
            t: turned.t * 1.04,
        };
        assert!(degrees_apart(&start, &truth) > 4.0);
        let s = DepthSearch::default();
        let r = refine_pose(&cam, &sm, &start, &mask, &fit, &s, &PoseSearch::default())
            .expect("a refinement")
            .pose;
        let (deg, dz) = (degrees_apart(&r, &truth), (r.t.z / truth.t.z - 1.0).abs());
        assert!(
            deg < 1.0 && dz < 0.005,
            "{deg:.2} deg, depth {:.2}%",
            100.0 * dz
        );
        // A turn about the centre leaves the centre where it was.
        let v = Vector3::new(0.3, 0.2, -0.1);
        let c = |p: &Pose| p.transform(&model[8]);
        assert!((c(&turn_about(&truth, &model[8], &v)) - c(&truth)).norm() < 1e-9);
    }

    #[test]
    fn of_two_starts_the_one_that_ends_nearer_the_truth_scores_higher() {
        // What the predictor's two starts (plain and uncertainty PnP) rely on: the score ranks
        // the searches' ends, so that keeping the higher one keeps the better pose. One start
        // 6 degrees off, one 92 degrees off (beyond what the local search recovers from).
        let cam = Camera::LINEMOD;
        let (mesh, sm) = (ape(), ape_model());
        let truth = pose(700.0);
        let mask = silhouette(&cam, &mesh, &truth).mask;
        let (model, image) = keypoints_seen(&cam, &mesh, &truth);
        let fit = KeypointFit {
            model: &model,
            image: &image,
            centre: model[8],
        };
        let (s, ps) = (DepthSearch::default(), PoseSearch::default());
        let end = |v: Vector3<f64>| {
            let start = turn_about(&truth, &model[8], &v);
            refine_pose(&cam, &sm, &start, &mask, &fit, &s, &ps).unwrap()
        };
        let near = end(Vector3::new(0.08, 0.06, 0.0));
        let far = end(Vector3::new(0.0, 1.6, 0.0));
        let (dn, df) = (
            degrees_apart(&near.pose, &truth),
            degrees_apart(&far.pose, &truth),
        );
        assert!(dn < 1.0 && df > 5.0, "{dn:.2} and {df:.2} deg");
        assert!(
            near.score > far.score,
            "{} against {}",
            near.score,
            far.score
        );
    }

    #[test]
    fn a_vote_far_off_is_left_out_by_one_start_and_the_screen_keeps_that_one() {
        let cam = Camera::LINEMOD;
        let (mesh, sm) = (ape(), ape_model());
        let truth = pose(700.0);
        let mask = silhouette(&cam, &mesh, &truth).mask;
        let (model, mut image) = keypoints_seen(&cam, &mesh, &truth);
        let bad = 3;
        image[bad] += nalgebra::Vector2::new(18.0, -14.0);
        let all = solve_pnp(&model, &image, &cam, None).unwrap();
        let starts = leave_one_out_poses(&model, &image, &cam);
        assert_eq!(starts.len(), 9);
        // Without the bad vote PnP is exact; with it, it is off.
        let without = &starts[bad];
        assert!(degrees_apart(without, &truth) < 1e-6);
        assert!((without.t - truth.t).norm() < 1e-6);
        let off = degrees_apart(&all, &truth);
        assert!(off > 2.0, "PnP on all 9 only {off:.2} deg off");
        // The screen, at the distance of the first (all-9) start, keeps the start without the
        // bad vote among 2 of the 10.
        let fit = KeypointFit {
            model: &model,
            image: &image,
            centre: model[8],
        };
        let (s, ps) = (DepthSearch::default(), PoseSearch::default());
        let objective = PoseObjective::new(&cam, &sm, &mask, &fit, &s, &ps).expect("a mask");
        // A mask too small to judge by, or not the camera's size, has no objective.
        let empty = vec![false; mask.len()];
        assert!(PoseObjective::new(&cam, &sm, &empty, &fit, &s, &ps).is_none());
        assert!(PoseObjective::new(&cam, &sm, &mask[1..], &fit, &s, &ps).is_none());
        let first = refine_depth(&cam, &sm, &all, &mask, &s).unwrap();
        let mut candidates = vec![all];
        candidates.extend(starts.iter().copied());
        let kept = screen_starts(&objective, &candidates, first.t.z, 2);
        assert!(kept.contains(&(1 + bad)), "kept {kept:?}");
        // And the search from it ends nearer the truth than the search from PnP's pose.
        let end = |p: &Pose| {
            let p = refine_depth(&cam, &sm, p, &mask, &s).unwrap();
            refine_pose(&cam, &sm, &p, &mask, &fit, &s, &ps).unwrap()
        };
        let (from_all, from_without) = (end(&all), end(without));
        let (da, dw) = (
            degrees_apart(&from_all.pose, &truth),
            degrees_apart(&from_without.pose, &truth),
        );
        assert!(dw < 1.0 && dw < da, "{dw:.2} against {da:.2} deg");
        assert!(best_fit([from_all, from_without]).unwrap().score == from_without.score);
        // With no more candidates than starts, all are kept, in order.
        assert_eq!(
            screen_starts(&objective, &candidates[..2], first.t.z, 2),
            [0, 1]
        );
    }

    #[test]
    fn the_best_fit_is_the_highest_score_and_the_first_of_equals() {
        let at = |z: f64, score: f64| PoseFit {
            pose: pose(z),
            score,
        };
        let z = |f: Option<PoseFit>| f.map(|f| f.pose.t.z);
        assert_eq!(
            z(best_fit([at(1.0, 5.0), at(2.0, 7.0), at(3.0, 6.0)])),
            Some(2.0)
        );
        assert_eq!(z(best_fit([at(1.0, 5.0), at(2.0, 5.0)])), Some(1.0));
        assert_eq!(z(best_fit([at(1.0, 5.0)])), Some(1.0));
        assert_eq!(z(best_fit([])), None);
    }

    #[test]
    fn a_tiny_or_misshapen_mask_is_left_to_pnp() {
        let cam = Camera::LINEMOD;
        let model = ape_model();
        let mut mask = vec![false; (cam.width * cam.height) as usize];
        mask[1000] = true;
        let s = DepthSearch::default();
        assert!(refine_depth(&cam, &model, &pose(800.0), &mask, &s).is_none());
        assert!(refine_depth(&cam, &model, &pose(800.0), &[true; 10], &s).is_none());
        let behind = Pose {
            r: Matrix3::identity(),
            t: Vector3::new(0.0, 0.0, -500.0),
        };
        let full = vec![true; mask.len()];
        assert!(refine_depth(&cam, &model, &behind, &full, &s).is_none());
    }

    /// A mesh whose silhouette scores the same at every distance tried says nothing of the
    /// distance: PnP's stands, where the first of the equal scores moved the pose to 0.68 of
    /// it. The ape in metres (a thousandth of its size: no pixel at any distance), and the ape
    /// far from the mask.
    #[test]
    fn a_silhouette_that_cannot_tell_distances_apart_leaves_pnp_s() {
        let cam = Camera::LINEMOD;
        let truth = pose(800.0);
        let mask = silhouette(&cam, &ape(), &truth).mask;
        let s = DepthSearch {
            pose: None,
            ..DepthSearch::default()
        };
        let mut metres = ape();
        for v in &mut metres.vertices {
            for c in v.iter_mut() {
                *c *= 1e-3;
            }
        }
        let metres = SilhouetteModel::new(metres);
        assert_eq!(refine_depth(&cam, &metres, &truth, &mask, &s), None);
        // The mask in the image's top-left corner, the ape at the bottom right.
        let mut corner = vec![false; mask.len()];
        for y in 0..30 {
            for x in 0..30 {
                corner[y * cam.width as usize + x] = true;
            }
        }
        let far_off = Pose {
            r: truth.r,
            t: Vector3::new(250.0, 180.0, 800.0),
        };
        assert_eq!(
            refine_depth(&cam, &ape_model(), &far_off, &corner, &s),
            None
        );
        // The real ape at its mask still moves a pose that is off.
        let off = Pose {
            r: truth.r,
            t: truth.t * 1.1,
        };
        assert!(refine_depth(&cam, &ape_model(), &off, &mask, &s).is_some());
    }
}
