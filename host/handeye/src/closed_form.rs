//! The closed forms: the thesis's separable Kronecker/SVD method (2.4.1,
//! eqs. 2.18-2.22, Algorithm 1; Shah 2013) and its simultaneous method
//! (2.4.2, eq. 2.25, Algorithm 2; Li et al. 2010) for `A_i X = Y B_i`, and
//! Park-Martin (1994) for the classic hand-eye `A X = X B`.
//!
//! Thesis notation (3.3): `A_i = ref_in_tool_i` (the inverted tracker pose),
//! `B_i = base_in_ee_i` (the inverted robot pose), `X = base_in_ref`,
//! `Y = ee_in_tool`; then `A_i X = Y B_i = base_in_tool`. This is also
//! OpenCV's `calibrateRobotWorldHandEye` with world = reference, camera =
//! tool, gripper = end-effector (`R_world2cam = R(ref_in_tool)`,
//! `R_base2gripper = R(base_in_ee)`, out `base2world = base_in_ref`,
//! `gripper2cam = ee_in_tool`).

use crate::data::PosePair;
use crate::error::HandEyeError;
use crate::se3::{from_parts, log_so3, mean_rotation, parts, project_to_so3};
use crate::Calibration;
use nalgebra::{DMatrix, DVector, Matrix3, SMatrix, Vector3};

type M9 = SMatrix<f64, 9, 9>;
/// One pose in thesis terms: `(R_A, t_A, R_B, t_B)`.
type ThesisPair = (Matrix3<f64>, Vector3<f64>, Matrix3<f64>, Vector3<f64>);

/// The thesis's `(A_i, B_i)` as rotation matrices and translations.
fn thesis_pairs(poses: &[PosePair]) -> Vec<ThesisPair> {
    poses
        .iter()
        .map(|p| {
            let (ra, ta) = parts(&p.tool_in_ref.inverse());
            let (rb, tb) = parts(&p.ee_in_base.inverse());
            (ra, ta, rb, tb)
        })
        .collect()
}

/// `a (x) b` for 3x3 matrices.
fn kron3(a: &Matrix3<f64>, b: &Matrix3<f64>) -> M9 {
    let mut k = M9::zeros();
    for i in 0..3 {
        for j in 0..3 {
            k.fixed_view_mut::<3, 3>(3 * i, 3 * j)
                .copy_from(&(a[(i, j)] * b));
        }
    }
    k
}

/// `vec^-1`: a column-major 9-vector as a 3x3 matrix.
fn unvec(v: &[f64]) -> Matrix3<f64> {
    Matrix3::from_column_slice(v)
}

/// Least squares `min |M x - b|` by SVD; `None` when `M` is rank deficient.
fn lstsq(
    m: DMatrix<f64>,
    b: DVector<f64>,
    what: &'static str,
) -> Result<DVector<f64>, HandEyeError> {
    let cols = m.ncols();
    let svd = m.svd(true, true);
    let smax = svd.singular_values.max();
    let smin = svd.singular_values.min();
    if smax.is_nan() || smax <= 0.0 || smin < 1e-12 * smax || svd.singular_values.len() < cols {
        return Err(HandEyeError::Singular { what });
    }
    svd.solve(&b, 0.0)
        .map_err(|_| HandEyeError::Singular { what })
}

fn calibration(
    rx: &Matrix3<f64>,
    tx: &Vector3<f64>,
    ry: &Matrix3<f64>,
    ty: &Vector3<f64>,
) -> Calibration {
    // X = base_in_ref; Y = ee_in_tool, so tool_in_ee = Y^-1.
    let ee_in_tool = from_parts(ry, ty);
    Calibration {
        base_in_ref: from_parts(rx, tx),
        tool_in_ee: ee_in_tool.inverse(),
    }
}

/// Translations given the rotations (eq. 2.22): `[R_A  -I] [t_X; t_Y] =
/// R_Y t_B - t_A`, stacked over every pose, least squares.
fn translations(
    pairs: &[ThesisPair],
    ry: &Matrix3<f64>,
) -> Result<(Vector3<f64>, Vector3<f64>), HandEyeError> {
    let n = pairs.len();
    let mut m = DMatrix::zeros(3 * n, 6);
    let mut b = DVector::zeros(3 * n);
    for (i, (ra, ta, _, tb)) in pairs.iter().enumerate() {
        m.view_mut((3 * i, 0), (3, 3)).copy_from(ra);
        m.view_mut((3 * i, 3), (3, 3))
            .copy_from(&(-Matrix3::identity()));
        b.rows_mut(3 * i, 3).copy_from(&(ry * tb - ta));
    }
    let x = lstsq(m, b, "the translation system (eq. 2.22)")?;
    Ok((
        Vector3::new(x[0], x[1], x[2]),
        Vector3::new(x[3], x[4], x[5]),
    ))
}

/// Separable method (Algorithm 1): `K = sum R_B (x) R_A`; `vec(R_X)` and
/// `vec(R_Y)` are the right and left singular vectors of its largest
/// singular value (about `n`), scaled by the determinant's sign and cube
/// root and projected onto SO(3); then the translations by eq. 2.22.
pub fn separable(poses: &[PosePair]) -> Result<Calibration, HandEyeError> {
    let pairs = thesis_pairs(poses);
    let k = pairs
        .iter()
        .fold(M9::zeros(), |acc, (ra, _, rb, _)| acc + kron3(rb, ra));
    let svd = k.svd(true, true);
    let (u, vt) = (
        svd.u.ok_or(HandEyeError::Singular {
            what: "the SVD of K",
        })?,
        svd.v_t.ok_or(HandEyeError::Singular {
            what: "the SVD of K",
        })?,
    );
    // nalgebra does not sort singular values: take the largest.
    let (imax, _) = svd
        .singular_values
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .ok_or(HandEyeError::Singular {
            what: "the SVD of K",
        })?;
    let v: Vec<f64> = vt.row(imax).iter().copied().collect();
    let uu: Vec<f64> = u.column(imax).iter().copied().collect();
    // c = sgn(det) / |det|^(1/3) (eq. after 2.21), then the nearest rotation.
    let rx = project_to_so3(&unvec(&v)).ok_or(HandEyeError::Singular { what: "R_X of K" })?;
    let ry = project_to_so3(&unvec(&uu)).ok_or(HandEyeError::Singular { what: "R_Y of K" })?;
    let (tx, ty) = translations(&pairs, &ry)?;
    Ok(calibration(&rx, &tx, &ry, &ty))
}

/// Simultaneous method (Algorithm 2, eq. 2.25): one linear least-squares
/// system in `[vec(R_X); vec(R_Y); t_X; t_Y]`, rotation blocks then
/// projected onto SO(3) (sign by the determinant); translations as solved.
pub fn simultaneous(poses: &[PosePair]) -> Result<Calibration, HandEyeError> {
    let pairs = thesis_pairs(poses);
    let n = pairs.len();
    let i3 = Matrix3::identity();
    let mut m = DMatrix::zeros(12 * n, 24);
    let mut b = DVector::zeros(12 * n);
    let scale_mm = (pairs
        .iter()
        .map(|p| p.1.norm_squared() + p.3.norm_squared())
        .sum::<f64>()
        / (2 * n) as f64)
        .sqrt()
        .max(1.0);
    for (i, (ra, ta, rb, tb)) in pairs.iter().enumerate() {
        let r0 = 12 * i;
        // (I (x) R_A) vec(R_X) - (R_B^T (x) I) vec(R_Y) = 0   (eq. 2.23)
        m.view_mut((r0, 0), (9, 9)).copy_from(&kron3(&i3, ra));
        m.view_mut((r0, 9), (9, 9))
            .copy_from(&(-kron3(&rb.transpose(), &i3)));
        // (t_B^T (x) I) vec(R_Y) - R_A t_X + t_Y = t_A   (eq. 2.24)
        for j in 0..3 {
            m.view_mut((r0 + 9, 9 + 3 * j), (3, 3))
                .copy_from(&(tb[j] * i3));
        }
        // The translation unknowns are solved in units of `scale_mm`
        // (column scaling: the same least-squares solution, better
        // conditioned; vec(R) entries are O(1), translations O(1000) mm).
        m.view_mut((r0 + 9, 18), (3, 3))
            .copy_from(&(-ra * scale_mm));
        m.view_mut((r0 + 9, 21), (3, 3)).copy_from(&(i3 * scale_mm));
        b.rows_mut(r0 + 9, 3).copy_from(ta);
    }
    let mut x = lstsq(m, b, "the simultaneous system (eq. 2.25)")?;
    for k in 18..24 {
        x[k] *= scale_mm;
    }
    let rx = project_to_so3(&unvec(&x.as_slice()[0..9])).ok_or(HandEyeError::Singular {
        what: "R_X of eq. 2.25",
    })?;
    let ry = project_to_so3(&unvec(&x.as_slice()[9..18])).ok_or(HandEyeError::Singular {
        what: "R_Y of eq. 2.25",
    })?;
    let tx = Vector3::new(x[18], x[19], x[20]);
    let ty = Vector3::new(x[21], x[22], x[23]);
    Ok(calibration(&rx, &tx, &ry, &ty))
}

/// Park-Martin for `A X = X B` with `X = tool_in_ee`, over every pair of
/// poses `i < j` (as OpenCV's `calibrateHandEye` forms them): `A =
/// ee_in_base_j^-1 ee_in_base_i` (the end-effector's motion), `B =
/// tool_in_ref_j^-1 tool_in_ref_i` (the tool's motion seen by the tracker).
/// `R_X = (M^T M)^-1/2 M^T` with `M = sum log(R_B) log(R_A)^T` (the nearest
/// rotation, sign by the determinant), then `(R_A - I) t_X = R_X t_B - t_A`
/// by least squares. `base_in_ref` follows as the mean of
/// `tool_in_ref_i tool_in_ee^-1 ee_in_base_i^-1`.
pub fn park_martin(poses: &[PosePair]) -> Result<Calibration, HandEyeError> {
    let n = poses.len();
    let mut m = Matrix3::zeros();
    let mut motions = Vec::with_capacity(n * (n - 1) / 2);
    for i in 0..n {
        for j in i + 1..n {
            let a = poses[j].ee_in_base.inverse() * poses[i].ee_in_base;
            let b = poses[j].tool_in_ref.inverse() * poses[i].tool_in_ref;
            let (ra, ta) = parts(&a);
            let (rb, tb) = parts(&b);
            m += log_so3(&rb) * log_so3(&ra).transpose();
            motions.push((ra, ta, tb));
        }
    }
    let rx = project_to_so3(&m.transpose()).ok_or(HandEyeError::Singular {
        what: "Park-Martin's rotation (M = sum beta alpha^T)",
    })?;
    // Normal equations of the stacked (R_A - I) t_X = R_X t_B - t_A: a 3x3
    // system, so every pair can be used without a 3n^2 x 3 matrix.
    let mut ata = Matrix3::zeros();
    let mut atb = Vector3::zeros();
    for (ra, ta, tb) in &motions {
        let c = ra - Matrix3::identity();
        ata += c.transpose() * c;
        atb += c.transpose() * (rx * tb - ta);
    }
    let tx = ata
        .try_inverse()
        .filter(|inv| inv.iter().all(|v| v.is_finite()))
        .ok_or(HandEyeError::Singular {
            what: "Park-Martin's translation",
        })?
        * atb;
    let tool_in_ee = from_parts(&rx, &tx);
    Ok(Calibration {
        base_in_ref: base_in_ref_given_tool(poses, &tool_in_ee)?,
        tool_in_ee,
    })
}

/// `base_in_ref` for a known `tool_in_ee`: chordal mean of the rotations
/// and mean of the translations of `tool_in_ref_i tool_in_ee^-1 ee_in_base_i^-1`.
pub fn base_in_ref_given_tool(
    poses: &[PosePair],
    tool_in_ee: &nalgebra::Isometry3<f64>,
) -> Result<nalgebra::Isometry3<f64>, HandEyeError> {
    let each: Vec<_> = poses
        .iter()
        .map(|p| parts(&(p.tool_in_ref * tool_in_ee.inverse() * p.ee_in_base.inverse())))
        .collect();
    let r = mean_rotation(each.iter().map(|(r, _)| *r)).ok_or(HandEyeError::Singular {
        what: "the mean of base_in_ref",
    })?;
    let t = each.iter().fold(Vector3::zeros(), |acc, (_, t)| acc + t) / each.len() as f64;
    Ok(from_parts(&r, &t))
}
