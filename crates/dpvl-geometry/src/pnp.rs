//! Perspective-n-Point: EPnP (Lepetit, Moreno-Noguer and Fua, IJCV 2009), which the paper uses
//! to turn voted keypoints into a pose, followed by Levenberg-Marquardt refinement of the
//! reprojection error, optionally weighted per point by a 2x2 information matrix (PVNet's
//! uncertainty-driven PnP weights it by the inverse voting covariance).
//!
//! EPnP writes every 3D point as a barycentric combination of 4 control points (the centroid
//! and the principal axes), so that the projection equations become linear in the 12 camera
//! coordinates of the control points. Their solution lies in the null space of `M^T M`; the
//! betas that combine its 4 smallest eigenvectors come from the control points' distances,
//! by the paper's three linearisations, each polished by Gauss-Newton. All in f64.

use crate::camera::Camera;
use crate::pose::Pose;
use nalgebra::{
    Matrix2, Matrix3, Matrix6, Point2, SMatrix, SVector, SymmetricEigen, Vector3, Vector6,
};

/// Why no pose could be computed. Degenerate input is always an error, never a silent pose.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum PnpError {
    #[error("PnP needs at least 4 correspondences, got {0}")]
    TooFewPoints(usize),
    #[error("{0} 3D points but {1} 2D points")]
    LengthMismatch(usize, usize),
    #[error("a correspondence or the camera has a non-finite value")]
    NonFinite,
    #[error("the 3D points are degenerate: {0}")]
    Degenerate(&'static str),
    #[error("no solution puts the points in front of the camera")]
    NoSolution,
    #[error("{0}")]
    OutOfRange(&'static str),
    #[error("{0} 3D points but {1} weights")]
    WeightCount(usize, usize),
    #[error("weight {0} is not a symmetric positive definite 2x2 matrix")]
    BadWeight(usize),
}

/// The largest coordinate (mm or px) and focal length PnP accepts. Its sums of squares must
/// stay far from overflow: 1e200 is finite, its square is not, and nalgebra's decompositions
/// never converge on infinities.
const MAX_MAGNITUDE: f64 = 1e9;
/// The smallest focal length (px) PnP accepts: below it the normalised coordinates overflow.
const MIN_FOCAL: f64 = 1e-3;
/// Iteration caps of the eigen and singular value decompositions (they converge in tens).
const MAX_DECOMPOSITION_ITERATIONS: usize = 10_000;

type Vec12 = SVector<f64, 12>;
type Mat12 = SMatrix<f64, 12, 12>;
type Mat6x10 = SMatrix<f64, 6, 10>;

const PAIRS: [(usize, usize); 6] = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)];

fn check_input(
    points_3d: &[Vector3<f64>],
    points_2d: &[Point2<f64>],
    cam: &Camera,
) -> Result<(), PnpError> {
    if points_3d.len() != points_2d.len() {
        return Err(PnpError::LengthMismatch(points_3d.len(), points_2d.len()));
    }
    if points_3d.len() < 4 {
        return Err(PnpError::TooFewPoints(points_3d.len()));
    }
    let finite_3d = points_3d.iter().all(|p| p.iter().all(|v| v.is_finite()));
    let finite_2d = points_2d.iter().all(|p| p.x.is_finite() && p.y.is_finite());
    let finite_cam = [cam.fx, cam.fy, cam.cx, cam.cy]
        .iter()
        .all(|v| v.is_finite());
    if !(finite_3d && finite_2d && finite_cam) || cam.fx <= 0.0 || cam.fy <= 0.0 {
        return Err(PnpError::NonFinite);
    }
    let small = |v: f64| v.abs() <= MAX_MAGNITUDE;
    if !points_3d.iter().all(|p| p.iter().all(|&v| small(v))) {
        return Err(PnpError::OutOfRange(
            "a 3D point is farther than 1e9 mm from the origin",
        ));
    }
    if !points_2d.iter().all(|p| small(p.x) && small(p.y)) {
        return Err(PnpError::OutOfRange("a 2D point is beyond 1e9 px"));
    }
    let focal_ok = |f: f64| (MIN_FOCAL..=MAX_MAGNITUDE).contains(&f);
    if !(focal_ok(cam.fx) && focal_ok(cam.fy) && small(cam.cx) && small(cam.cy)) {
        return Err(PnpError::OutOfRange(
            "the camera's focal lengths must be within 1e-3 to 1e9 px and its principal point within 1e9 px",
        ));
    }
    Ok(())
}

/// EPnP alone, without refinement.
pub fn epnp(
    points_3d: &[Vector3<f64>],
    points_2d: &[Point2<f64>],
    cam: &Camera,
) -> Result<Pose, PnpError> {
    check_input(points_3d, points_2d, cam)?;
    let n = points_3d.len();

    // Control points: the centroid and one step along each principal axis.
    let centroid = points_3d.iter().sum::<Vector3<f64>>() / n as f64;
    let mut cov = Matrix3::zeros();
    for p in points_3d {
        let d = p - centroid;
        cov += d * d.transpose();
    }
    let eig = SymmetricEigen::try_new(cov / n as f64, f64::EPSILON, MAX_DECOMPOSITION_ITERATIONS)
        .ok_or(PnpError::Degenerate(
        "the 3D points' covariance has no eigenvectors",
    ))?;
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let lmax = eig.eigenvalues[order[0]];
    if lmax <= 1e-18 {
        return Err(PnpError::Degenerate("all 3D points coincide"));
    }
    if eig.eigenvalues[order[1]] <= 1e-10 * lmax {
        return Err(PnpError::Degenerate("the 3D points are collinear"));
    }
    let mut axes = [Vector3::zeros(); 3];
    let mut scales = [0.0; 3];
    for (slot, &i) in order.iter().enumerate() {
        axes[slot] = eig.eigenvectors.column(i).into_owned();
        // A planar set has no third axis; a small step keeps the barycentric system invertible.
        scales[slot] = eig.eigenvalues[i].max(1e-8 * lmax).sqrt();
    }
    let control_w = [
        centroid,
        centroid + axes[0] * scales[0],
        centroid + axes[1] * scales[1],
        centroid + axes[2] * scales[2],
    ];
    let alphas: Vec<[f64; 4]> = points_3d
        .iter()
        .map(|p| {
            let d = p - centroid;
            let a1 = axes[0].dot(&d) / scales[0];
            let a2 = axes[1].dot(&d) / scales[1];
            let a3 = axes[2].dot(&d) / scales[2];
            [1.0 - a1 - a2 - a3, a1, a2, a3]
        })
        .collect();

    // M^T M in normalised image coordinates. Each point adds two rows, r1 = [a_j, 0, -a_j x]
    // and r2 = [0, a_j, -a_j y] per control point j; only their non-zero products are added.
    let mut mtm = Mat12::zeros();
    for (a, uv) in alphas.iter().zip(points_2d) {
        let x = (uv.x - cam.cx) / cam.fx;
        let y = (uv.y - cam.cy) / cam.fy;
        let xy2 = x * x + y * y;
        for j in 0..4 {
            for k in 0..4 {
                let aa = a[j] * a[k];
                let (r, c) = (3 * j, 3 * k);
                mtm[(r, c)] += aa;
                mtm[(r + 1, c + 1)] += aa;
                mtm[(r, c + 2)] -= aa * x;
                mtm[(r + 2, c)] -= aa * x;
                mtm[(r + 1, c + 2)] -= aa * y;
                mtm[(r + 2, c + 1)] -= aa * y;
                mtm[(r + 2, c + 2)] += aa * xy2;
            }
        }
    }
    let null = null_space(&mtm).ok_or(PnpError::NoSolution)?;

    let (l, rho) = distance_constraints(&null, &control_w);
    let mut best: Option<(f64, Pose)> = None;
    // Far objects make the null space nearly 4-dimensional, and then the distance constraints
    // alone can pull Gauss-Newton to a wrong combination: judge every candidate, raw and
    // polished, by its reprojection error.
    let approximations = [
        betas_approx_1(&l, &rho),
        betas_approx_2(&l, &rho),
        betas_approx_3(&l, &rho),
    ];
    for betas in approximations
        .into_iter()
        .flatten()
        .map(|b| gauss_newton_betas(&l, &rho, b))
    {
        for pose in poses_from_betas(&betas, &null, &alphas, points_3d) {
            let err = reprojection_error(&pose, points_3d, points_2d, cam);
            if err.is_finite() && best.as_ref().is_none_or(|(e, _)| err < *e) {
                best = Some((err, pose));
            }
        }
    }
    best.map(|(_, p)| p).ok_or(PnpError::NoSolution)
}

/// The eigenvectors of the 4 smallest eigenvalues of `M^T M`, smallest first.
///
/// nalgebra's symmetric eigensolver is fast but, on some far-object cases found by the tests,
/// returned the 4th eigenvector in the slot of the 1st. Each vector is therefore checked
/// against its eigenvalue, and the slower SVD (right on all of them) is used when the check
/// fails. (A subspace inverse iteration was tried as well: slower, because of nalgebra's
/// generic triangular solves.)
fn null_space(mtm: &Mat12) -> Option<[Vec12; 4]> {
    let scale = mtm.trace().max(f64::MIN_POSITIVE);
    let eig = SymmetricEigen::try_new(*mtm, f64::EPSILON, MAX_DECOMPOSITION_ITERATIONS)?;
    let mut idx: [usize; 12] = std::array::from_fn(|i| i);
    idx.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let null: [Vec12; 4] = std::array::from_fn(|i| eig.eigenvectors.column(idx[i]).into_owned());
    let consistent = (0..4).all(|i| {
        let v = &null[i];
        (mtm * v - v * eig.eigenvalues[idx[i]]).norm() <= 1e-9 * scale
    });
    if consistent {
        return Some(null);
    }
    let svd = mtm.try_svd(false, true, f64::EPSILON, MAX_DECOMPOSITION_ITERATIONS)?;
    let vt = svd.v_t?;
    idx.sort_by(|&a, &b| svd.singular_values[a].total_cmp(&svd.singular_values[b]));
    Some(std::array::from_fn(|i| vt.row(idx[i]).transpose()))
}

/// L (6x10) and rho (6): the squared distances between control points, as linear functions of
/// the products of betas `[b11, b12, b22, b13, b23, b33, b14, b24, b34, b44]`.
fn distance_constraints(null: &[Vec12; 4], control_w: &[Vector3<f64>; 4]) -> (Mat6x10, [f64; 6]) {
    let mut l = Mat6x10::zeros();
    let mut rho = [0.0; 6];
    for (row, &(a, b)) in PAIRS.iter().enumerate() {
        let dv: [Vector3<f64>; 4] = std::array::from_fn(|i| {
            Vector3::new(
                null[i][3 * a] - null[i][3 * b],
                null[i][3 * a + 1] - null[i][3 * b + 1],
                null[i][3 * a + 2] - null[i][3 * b + 2],
            )
        });
        let vals = [
            dv[0].dot(&dv[0]),
            2.0 * dv[0].dot(&dv[1]),
            dv[1].dot(&dv[1]),
            2.0 * dv[0].dot(&dv[2]),
            2.0 * dv[1].dot(&dv[2]),
            dv[2].dot(&dv[2]),
            2.0 * dv[0].dot(&dv[3]),
            2.0 * dv[1].dot(&dv[3]),
            2.0 * dv[2].dot(&dv[3]),
            dv[3].dot(&dv[3]),
        ];
        for (c, v) in vals.iter().enumerate() {
            l[(row, c)] = *v;
        }
        rho[row] = (control_w[a] - control_w[b]).norm_squared();
    }
    (l, rho)
}

/// Least squares on the chosen columns of L.
fn solve_columns<const C: usize>(
    l: &Mat6x10,
    rho: &[f64; 6],
    cols: [usize; C],
) -> Option<[f64; C]> {
    let sub = SMatrix::<f64, 6, C>::from_fn(|r, c| l[(r, cols[c])]);
    let x = least_squares(&sub, &SVector::<f64, 6>::from_column_slice(rho))?;
    Some(std::array::from_fn(|i| x[i]))
}

/// Least squares for the small systems of EPnP: normal equations with Cholesky (fast, and
/// these systems are well conditioned), falling back to an SVD when Cholesky fails.
fn least_squares<const C: usize>(
    a: &SMatrix<f64, 6, C>,
    b: &SVector<f64, 6>,
) -> Option<SVector<f64, C>> {
    let x = match (a.transpose() * a).cholesky() {
        Some(chol) => chol.solve(&(a.transpose() * b)),
        None => {
            let d = nalgebra::DMatrix::<f64>::from_fn(6, C, |r, c| a[(r, c)]);
            let x = d
                .try_svd(true, true, f64::EPSILON, MAX_DECOMPOSITION_ITERATIONS)?
                .solve(&nalgebra::DVector::from_column_slice(b.as_slice()), 1e-12)
                .ok()?;
            SVector::<f64, C>::from_fn(|i, _| x[i])
        }
    };
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// One null vector, through b11, b12, b13, b14 (EPnP's N = 4 linearisation).
fn betas_approx_1(l: &Mat6x10, rho: &[f64; 6]) -> Option<[f64; 4]> {
    let b = solve_columns(l, rho, [0, 1, 3, 6])?;
    let sign = if b[0] < 0.0 { -1.0 } else { 1.0 };
    let b0 = (sign * b[0]).sqrt();
    if b0 == 0.0 {
        return None;
    }
    Some([b0, sign * b[1] / b0, sign * b[2] / b0, sign * b[3] / b0])
}

/// beta1 and beta2 from b11, b12, b22 (the first three unknowns of both the N = 2 and N = 3
/// linearisations): square roots of the diagonal terms, with b11's sign deciding which
/// branch and b12's the relative sign.
fn first_two_betas(b11: f64, b12: f64, b22: f64) -> (f64, f64) {
    let (b0, b1) = if b11 < 0.0 {
        ((-b11).sqrt(), if b22 < 0.0 { (-b22).sqrt() } else { 0.0 })
    } else {
        (b11.sqrt(), if b22 > 0.0 { b22.sqrt() } else { 0.0 })
    };
    (if b12 < 0.0 { -b0 } else { b0 }, b1)
}

/// Two null vectors, through b11, b12, b22.
fn betas_approx_2(l: &Mat6x10, rho: &[f64; 6]) -> Option<[f64; 4]> {
    let b = solve_columns(l, rho, [0, 1, 2])?;
    let (b0, b1) = first_two_betas(b[0], b[1], b[2]);
    Some([b0, b1, 0.0, 0.0])
}

/// Three null vectors, through b11, b12, b22, b13, b23.
fn betas_approx_3(l: &Mat6x10, rho: &[f64; 6]) -> Option<[f64; 4]> {
    let b = solve_columns(l, rho, [0, 1, 2, 3, 4])?;
    let (b0, b1) = first_two_betas(b[0], b[1], b[2]);
    if b0 == 0.0 {
        return None;
    }
    Some([b0, b1, b[3] / b0, 0.0])
}

fn beta_products(b: &[f64; 4]) -> SVector<f64, 10> {
    SVector::<f64, 10>::from_column_slice(&[
        b[0] * b[0],
        b[0] * b[1],
        b[1] * b[1],
        b[0] * b[2],
        b[1] * b[2],
        b[2] * b[2],
        b[0] * b[3],
        b[1] * b[3],
        b[2] * b[3],
        b[3] * b[3],
    ])
}

/// Gauss-Newton on the 4 betas against the 6 distance constraints.
fn gauss_newton_betas(l: &Mat6x10, rho: &[f64; 6], mut b: [f64; 4]) -> [f64; 4] {
    let rho = SVector::<f64, 6>::from_column_slice(rho);
    for _ in 0..5 {
        let r = rho - l * beta_products(&b);
        let d = |coeffs: [f64; 10]| l * SVector::<f64, 10>::from_column_slice(&coeffs);
        let j = SMatrix::<f64, 6, 4>::from_columns(&[
            d([2.0 * b[0], b[1], 0.0, b[2], 0.0, 0.0, b[3], 0.0, 0.0, 0.0]),
            d([0.0, b[0], 2.0 * b[1], 0.0, b[2], 0.0, 0.0, b[3], 0.0, 0.0]),
            d([0.0, 0.0, 0.0, b[0], b[1], 2.0 * b[2], 0.0, 0.0, b[3], 0.0]),
            d([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, b[0], b[1], b[2], 2.0 * b[3]]),
        ]);
        let Some(delta) = least_squares(&j, &r) else {
            break;
        };
        let next: [f64; 4] = std::array::from_fn(|i| b[i] + delta[i]);
        if !next.iter().all(|v| v.is_finite()) {
            break;
        }
        b = next;
    }
    b
}

fn poses_from_betas(
    betas: &[f64; 4],
    null: &[Vec12; 4],
    alphas: &[[f64; 4]],
    points_3d: &[Vector3<f64>],
) -> Vec<Pose> {
    let x: Vec12 = (0..4).map(|i| null[i] * betas[i]).sum();
    let control_c: [Vector3<f64>; 4] =
        std::array::from_fn(|j| Vector3::new(x[3 * j], x[3 * j + 1], x[3 * j + 2]));
    let mut pc: Vec<Vector3<f64>> = alphas
        .iter()
        .map(|a| (0..4).map(|j| control_c[j] * a[j]).sum())
        .collect();
    // The null space has no sign: choose the one that puts the points in front.
    if pc.iter().map(|p| p.z).sum::<f64>() < 0.0 {
        pc.iter_mut().for_each(|p| *p = -*p);
    }
    procrustes(points_3d, &pc)
}

/// Rotations and translations that best map `src` onto `dst` (Horn / Kabsch, no scale).
///
/// When the best orthogonal fit is a reflection, `dst` is (nearly) a mirror image of the
/// object: far from the camera, noise easily flips the depth order of the estimated camera
/// points (the Necker ambiguity of weak perspective). Then two rotations are returned: the
/// proper Kabsch fit, and the fit with the depth axis mirrored back (what OpenCV's EPnP does);
/// the caller keeps whichever reprojects better.
fn procrustes(src: &[Vector3<f64>], dst: &[Vector3<f64>]) -> Vec<Pose> {
    let n = src.len() as f64;
    let cs = src.iter().sum::<Vector3<f64>>() / n;
    let cd = dst.iter().sum::<Vector3<f64>>() / n;
    let mut h = Matrix3::zeros();
    for (s, d) in src.iter().zip(dst) {
        h += (d - cd) * (s - cs).transpose();
    }
    let Some(svd) = h.try_svd(true, true, f64::EPSILON, MAX_DECOMPOSITION_ITERATIONS) else {
        return vec![];
    };
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return vec![];
    };
    let uv = u * vt;
    let rotations = if uv.determinant() < 0.0 {
        let mirror = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
        let k = svd.singular_values.imin();
        let mut fix = Matrix3::identity();
        fix[(k, k)] = -1.0;
        vec![u * fix * vt, mirror * uv]
    } else {
        vec![uv]
    };
    rotations
        .into_iter()
        .map(|r| Pose::new(r, cd - r * cs))
        .filter(Pose::is_finite)
        .collect()
}

/// Mean reprojection error in pixels; infinite when a point falls behind the camera.
pub fn reprojection_error(
    pose: &Pose,
    points_3d: &[Vector3<f64>],
    points_2d: &[Point2<f64>],
    cam: &Camera,
) -> f64 {
    let mut sum = 0.0;
    for (p, uv) in points_3d.iter().zip(points_2d) {
        match cam.project(&pose.transform(p)) {
            Some(q) => sum += (q - uv).norm(),
            None => return f64::INFINITY,
        }
    }
    sum / points_3d.len().max(1) as f64
}

fn weighted_cost(
    pose: &Pose,
    points_3d: &[Vector3<f64>],
    points_2d: &[Point2<f64>],
    cam: &Camera,
    weights: Option<&[Matrix2<f64>]>,
) -> f64 {
    let mut cost = 0.0;
    for (i, (p, uv)) in points_3d.iter().zip(points_2d).enumerate() {
        let Some(q) = cam.project(&pose.transform(p)) else {
            return f64::INFINITY;
        };
        let r = q - uv;
        cost += match weights {
            Some(w) => r.dot(&(w[i] * r)),
            None => r.norm_squared(),
        };
    }
    cost
}

/// Levenberg-Marquardt on the (optionally weighted) squared reprojection error, starting at
/// `pose`. `weights[i]` is the 2x2 information matrix of point `i` (for example the inverse of
/// its voting covariance). Returns the starting pose when it cannot improve it.
pub fn refine_pose(
    pose: &Pose,
    points_3d: &[Vector3<f64>],
    points_2d: &[Point2<f64>],
    cam: &Camera,
    weights: Option<&[Matrix2<f64>]>,
    max_iterations: usize,
) -> Pose {
    if weights.is_some_and(|w| w.len() != points_3d.len()) {
        return *pose;
    }
    let mut pose = *pose;
    let mut cost = weighted_cost(&pose, points_3d, points_2d, cam, weights);
    if !cost.is_finite() {
        return pose;
    }
    let mut mu = 1e-3;
    for _ in 0..max_iterations {
        let mut h = Matrix6::<f64>::zeros();
        let mut g = Vector6::<f64>::zeros();
        for (i, (p, uv)) in points_3d.iter().zip(points_2d).enumerate() {
            let rp = pose.r * p;
            let pc = rp + pose.t;
            let iz = 1.0 / pc.z;
            let r = Point2::new(cam.fx * pc.x * iz + cam.cx, cam.fy * pc.y * iz + cam.cy) - uv;
            // d(projection)/d(camera point), then the point's motion under (omega, delta t):
            // d pc = omega x rp + delta t.
            let jp = SMatrix::<f64, 2, 3>::new(
                cam.fx * iz,
                0.0,
                -cam.fx * pc.x * iz * iz,
                0.0,
                cam.fy * iz,
                -cam.fy * pc.y * iz * iz,
            );
            let skew = Matrix3::new(0.0, rp.z, -rp.y, -rp.z, 0.0, rp.x, rp.y, -rp.x, 0.0);
            let mut j = SMatrix::<f64, 2, 6>::zeros();
            j.fixed_view_mut::<2, 3>(0, 0).copy_from(&(jp * skew));
            j.fixed_view_mut::<2, 3>(0, 3).copy_from(&jp);
            let w = weights.map_or(Matrix2::identity(), |w| w[i]);
            let jtw = j.transpose() * w;
            h += jtw * j;
            g += jtw * r;
        }
        let mut improved = false;
        for _ in 0..10 {
            let mut a = h;
            for d in 0..6 {
                a[(d, d)] += mu * h[(d, d)].max(1e-12);
            }
            let Some(chol) = a.cholesky() else {
                mu *= 10.0;
                continue;
            };
            let delta = chol.solve(&(-g));
            let omega = Vector3::new(delta[0], delta[1], delta[2]);
            let candidate = Pose::new(
                *nalgebra::Rotation3::new(omega).matrix() * pose.r,
                pose.t + Vector3::new(delta[3], delta[4], delta[5]),
            );
            let c = weighted_cost(&candidate, points_3d, points_2d, cam, weights);
            if c.is_finite() && c <= cost {
                // 1e-10 relative is far below pixel noise; going further only spends time.
                let converged = cost - c <= 1e-10 * cost.max(1e-300) || delta.norm() < 1e-10;
                pose = candidate;
                cost = c;
                mu = (mu / 3.0).max(1e-12);
                improved = !converged;
                break;
            }
            mu *= 4.0;
        }
        if !improved {
            break;
        }
    }
    pose
}

/// EPnP followed by refinement: the pose solver of the pipeline.
pub fn solve_pnp(
    points_3d: &[Vector3<f64>],
    points_2d: &[Point2<f64>],
    cam: &Camera,
    weights: Option<&[Matrix2<f64>]>,
) -> Result<Pose, PnpError> {
    if let Some(w) = weights {
        if w.len() != points_3d.len() {
            return Err(PnpError::WeightCount(points_3d.len(), w.len()));
        }
        if !w.iter().all(|m| m.iter().all(|v| v.is_finite())) {
            return Err(PnpError::NonFinite);
        }
        // An information matrix: symmetric with positive eigenvalues (a zero or negative
        // weight would let the refinement run away from the point or towards a saddle).
        let spd = |m: &Matrix2<f64>| {
            (m[(0, 1)] - m[(1, 0)]).abs() <= 1e-9 * m.abs().max().max(1e-300)
                && m[(0, 0)] > 0.0
                && m.determinant() > 0.0
        };
        if let Some(i) = w.iter().position(|m| !spd(m)) {
            return Err(PnpError::BadWeight(i));
        }
    }
    let initial = epnp(points_3d, points_2d, cam)?;
    Ok(refine_pose(
        &initial, points_3d, points_2d, cam, weights, 20,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Inputs that once spun nalgebra's decompositions forever (their squares overflow) are
    /// errors now, as are weights of the wrong count or sign.
    #[test]
    fn absurd_magnitudes_and_weights_are_errors_not_hangs() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (_, p3, p2) = case(&mut rng);
        let cam = Camera::LINEMOD;
        let mut far_2d = p2.clone();
        far_2d[0] = Point2::new(1e200, 1e200);
        assert!(matches!(
            solve_pnp(&p3, &far_2d, &cam, None),
            Err(PnpError::OutOfRange(_))
        ));
        let huge_3d: Vec<_> = p3.iter().map(|p| p * 1e160).collect();
        assert!(matches!(
            solve_pnp(&huge_3d, &p2, &cam, None),
            Err(PnpError::OutOfRange(_))
        ));
        for (fx, cx) in [(1e-200, cam.cx), (cam.fx, 1e300)] {
            let c = Camera { fx, cx, ..cam };
            assert!(matches!(
                solve_pnp(&p3, &p2, &c, None),
                Err(PnpError::OutOfRange(_))
            ));
        }
        let w = vec![Matrix2::identity(); 8];
        let e = solve_pnp(&p3, &p2, &cam, Some(&w)).unwrap_err();
        assert!(e.to_string().contains("9 3D points but 8 weights"), "{e}");
        for bad in [
            Matrix2::zeros(),
            -Matrix2::identity(),
            Matrix2::new(1.0, 2.0, 0.0, 1.0),
        ] {
            let mut w = vec![Matrix2::identity(); 9];
            w[4] = bad;
            assert!(matches!(
                solve_pnp(&p3, &p2, &cam, Some(&w)),
                Err(PnpError::BadWeight(4))
            ));
        }
    }

    /// An LM-O-like case: 9 points within a 10 cm object, 0.4 to 1.5 m away.
    fn case(rng: &mut ChaCha8Rng) -> (Pose, Vec<Vector3<f64>>, Vec<Point2<f64>>) {
        let cam = Camera::LINEMOD;
        let pts: Vec<Vector3<f64>> = (0..9)
            .map(|_| Vector3::from_fn(|_, _| rng.gen_range(-50.0..50.0)))
            .collect();
        let axis = Vector3::from_fn(|_, _| rng.gen_range(-1.0..1.0)).normalize();
        let z = rng.gen_range(400.0..1500.0);
        let pose = Pose::from_axis_angle(
            &(axis * rng.gen_range(0.0..std::f64::consts::PI)),
            Vector3::new(
                rng.gen_range(-0.2..0.2) * z,
                rng.gen_range(-0.15..0.15) * z,
                z,
            ),
        );
        let uv = pts
            .iter()
            .map(|p| cam.project(&pose.transform(p)).unwrap())
            .collect();
        (pose, pts, uv)
    }

    #[test]
    fn epnp_recovers_noise_free_poses() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..1000 {
            let (gt, p3, p2) = case(&mut rng);
            for pose in [
                epnp(&p3, &p2, &Camera::LINEMOD).unwrap(),
                solve_pnp(&p3, &p2, &Camera::LINEMOD, None).unwrap(),
            ] {
                assert!(
                    pose.rotation_error_deg(&gt) < 1e-6,
                    "{}",
                    pose.rotation_error_deg(&gt)
                );
                assert!(pose.translation_error(&gt) < 1e-6 * gt.t.z);
            }
        }
    }

    #[test]
    fn refinement_lowers_the_reprojection_error_under_noise() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let cam = Camera::LINEMOD;
        let (mut worse, mut total) = (0, 0);
        for _ in 0..200 {
            let (_, p3, mut p2) = case(&mut rng);
            for p in &mut p2 {
                p.x += rng.gen_range(-1.5..1.5);
                p.y += rng.gen_range(-1.5..1.5);
            }
            let raw = epnp(&p3, &p2, &cam).unwrap();
            let refined = refine_pose(&raw, &p3, &p2, &cam, None, 20);
            let (a, b) = (
                weighted_cost(&raw, &p3, &p2, &cam, None),
                weighted_cost(&refined, &p3, &p2, &cam, None),
            );
            assert!(b <= a + 1e-9);
            worse += (b > a * 0.999) as usize;
            total += 1;
        }
        // EPnP is not a least-squares optimum, so refinement should almost always help.
        assert!(
            worse * 5 < total,
            "refinement rarely helped: {worse}/{total}"
        );
    }

    #[test]
    fn weights_pull_the_pose_towards_the_trusted_points() {
        // One badly wrong point: with a low weight it stops dragging the pose.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let cam = Camera::LINEMOD;
        let (gt, p3, mut p2) = case(&mut rng);
        p2[0].x += 25.0;
        let plain = solve_pnp(&p3, &p2, &cam, None).unwrap();
        let mut w = vec![Matrix2::identity(); 9];
        w[0] = Matrix2::identity() * 1e-6;
        let weighted = solve_pnp(&p3, &p2, &cam, Some(&w)).unwrap();
        assert!(weighted.rotation_error_deg(&gt) < plain.rotation_error_deg(&gt) / 10.0);
    }

    #[test]
    fn degenerate_input_is_an_error() {
        let cam = Camera::LINEMOD;
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let (_, p3, p2) = case(&mut rng);
        assert_eq!(
            epnp(&p3[..3], &p2[..3], &cam),
            Err(PnpError::TooFewPoints(3))
        );
        assert_eq!(
            epnp(&p3, &p2[..8], &cam),
            Err(PnpError::LengthMismatch(9, 8))
        );
        let mut nan = p2.clone();
        nan[4].y = f64::NAN;
        assert_eq!(epnp(&p3, &nan, &cam), Err(PnpError::NonFinite));
        let line: Vec<_> = (0..9)
            .map(|i| Vector3::new(i as f64, 2.0 * i as f64, 0.5))
            .collect();
        assert!(matches!(
            epnp(&line, &p2, &cam),
            Err(PnpError::Degenerate(_))
        ));
        let same = vec![Vector3::new(1.0, 2.0, 3.0); 9];
        assert!(matches!(
            epnp(&same, &p2, &cam),
            Err(PnpError::Degenerate(_))
        ));
        let bad_w = vec![Matrix2::identity() * f64::NAN; 9];
        assert_eq!(
            solve_pnp(&p3, &p2, &cam, Some(&bad_w)),
            Err(PnpError::NonFinite)
        );
    }
}
