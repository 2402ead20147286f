//! Zhang's initialisation of a planar calibration: one homography per view
//! (normalised DLT), the intrinsics from the image of the absolute conic
//! (with zero skew as a constraint, as the LM then frees it), the board
//! poses from the homographies. When the closed form is not usable (too few
//! or too similar views, strong distortion) the principal point is put at
//! the image centre and only the focal lengths are solved for (OpenCV's
//! `initIntrinsicParams2D`).

use nalgebra::{
    DMatrix, Isometry3, Matrix3, Rotation3, SymmetricEigen, Translation3, UnitQuaternion, Vector3,
};

/// Homography `image ~ H [x, y, 1]` from board points (mm) to pixels, by the
/// normalised DLT; `None` for fewer than 4 points or a degenerate set.
pub fn homography(board: &[[f64; 2]], image: &[[f64; 2]]) -> Option<Matrix3<f64>> {
    let n = board.len();
    if n < 4 || image.len() != n {
        return None;
    }
    let norm = |pts: &[[f64; 2]]| -> Option<Matrix3<f64>> {
        let (mut mx, mut my) = (0.0, 0.0);
        for p in pts {
            mx += p[0];
            my += p[1];
        }
        mx /= n as f64;
        my /= n as f64;
        let d = pts
            .iter()
            .map(|p| (p[0] - mx).hypot(p[1] - my))
            .sum::<f64>()
            / n as f64;
        if d <= 0.0 || !d.is_finite() {
            return None;
        }
        let s = std::f64::consts::SQRT_2 / d;
        Some(Matrix3::new(
            s,
            0.0,
            -s * mx,
            0.0,
            s,
            -s * my,
            0.0,
            0.0,
            1.0,
        ))
    };
    let tb = norm(board)?;
    let ti = norm(image)?;
    let mut ata = nalgebra::SMatrix::<f64, 9, 9>::zeros();
    for (b, i) in board.iter().zip(image) {
        let pb = tb * Vector3::new(b[0], b[1], 1.0);
        let pi = ti * Vector3::new(i[0], i[1], 1.0);
        let (x, y, u, v) = (pb[0], pb[1], pi[0], pi[1]);
        let r1 = nalgebra::SVector::<f64, 9>::from([-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u]);
        let r2 = nalgebra::SVector::<f64, 9>::from([0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v]);
        ata += r1 * r1.transpose() + r2 * r2.transpose();
    }
    let eig = SymmetricEigen::new(ata);
    let (k, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    // The second-smallest eigenvalue must be clearly above the smallest.
    let mut ev: Vec<f64> = eig.eigenvalues.iter().copied().collect();
    ev.sort_by(f64::total_cmp);
    if ev[1] <= 1e-9 * ev[8].max(1e-300) {
        return None;
    }
    let h = eig.eigenvectors.column(k);
    let hn = Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]);
    let hm = ti.try_inverse()? * hn * tb;
    let s = hm[(2, 2)];
    if s.abs() < 1e-300 {
        return None;
    }
    Some(hm / s)
}

fn v_ij(h: &Matrix3<f64>, i: usize, j: usize) -> [f64; 6] {
    let hi = h.column(i);
    let hj = h.column(j);
    [
        hi[0] * hj[0],
        hi[0] * hj[1] + hi[1] * hj[0],
        hi[1] * hj[1],
        hi[2] * hj[0] + hi[0] * hj[2],
        hi[2] * hj[1] + hi[1] * hj[2],
        hi[2] * hj[2],
    ]
}

fn sane(k: &Matrix3<f64>, image_size: [u32; 2]) -> bool {
    let (w, h) = (image_size[0] as f64, image_size[1] as f64);
    k.iter().all(|v| v.is_finite())
        && k[(0, 0)] > 0.05 * w
        && k[(1, 1)] > 0.05 * w
        && k[(0, 2)] > 0.0
        && k[(0, 2)] < w
        && k[(1, 2)] > 0.0
        && k[(1, 2)] < h
        && (k[(0, 0)] / k[(1, 1)]).ln().abs() < 0.5
}

/// Intrinsics from the homographies of three or more views (see the module doc).
pub fn intrinsics(hs: &[Matrix3<f64>], image_size: [u32; 2]) -> Option<Matrix3<f64>> {
    if let Some(k) = zhang_closed_form(hs).filter(|k| sane(k, image_size)) {
        return Some(k);
    }
    let k = focal_only(hs, image_size)?;
    sane(&k, image_size).then_some(k)
}

fn zhang_closed_form(hs: &[Matrix3<f64>]) -> Option<Matrix3<f64>> {
    if hs.len() < 2 {
        return None;
    }
    let mut rows = Vec::new();
    for h in hs {
        // Scale each homography for conditioning.
        let h = h / h.column(0).norm().max(1e-300);
        let v12 = v_ij(&h, 0, 1);
        let v11 = v_ij(&h, 0, 0);
        let v22 = v_ij(&h, 1, 1);
        rows.push(v12);
        rows.push(std::array::from_fn(|k| v11[k] - v22[k]));
    }
    // Zero skew: B12 = 0.
    let w = rows
        .iter()
        .map(|r| r.iter().map(|v| v * v).sum::<f64>())
        .sum::<f64>()
        .sqrt();
    rows.push([0.0, w, 0.0, 0.0, 0.0, 0.0]);
    let v = DMatrix::from_fn(rows.len(), 6, |r, c| rows[r][c]);
    let vtv = v.transpose() * &v;
    let eig = SymmetricEigen::new(vtv);
    let (k, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let mut b: Vec<f64> = eig.eigenvectors.column(k).iter().copied().collect();
    if b[0] < 0.0 {
        b.iter_mut().for_each(|x| *x = -*x);
    }
    let (b11, b12, b22, b13, b23, b33) = (b[0], b[1], b[2], b[3], b[4], b[5]);
    let den = b11 * b22 - b12 * b12;
    if den <= 0.0 || b11 <= 0.0 {
        return None;
    }
    let v0 = (b12 * b13 - b11 * b23) / den;
    let lambda = b33 - (b13 * b13 + v0 * (b12 * b13 - b11 * b23)) / b11;
    if lambda / b11 <= 0.0 {
        return None;
    }
    let alpha = (lambda / b11).sqrt();
    let beta = (lambda * b11 / den).sqrt();
    let gamma = -b12 * alpha * alpha * beta / lambda;
    let u0 = gamma * v0 / beta - b13 * alpha * alpha / lambda;
    Some(Matrix3::new(alpha, gamma, u0, 0.0, beta, v0, 0.0, 0.0, 1.0))
}

fn focal_only(hs: &[Matrix3<f64>], image_size: [u32; 2]) -> Option<Matrix3<f64>> {
    let (cx, cy) = (
        (image_size[0] as f64 - 1.0) / 2.0,
        (image_size[1] as f64 - 1.0) / 2.0,
    );
    let t = Matrix3::new(1.0, 0.0, -cx, 0.0, 1.0, -cy, 0.0, 0.0, 1.0);
    let (mut ata, mut atb) = (
        nalgebra::Matrix2::<f64>::zeros(),
        nalgebra::Vector2::<f64>::zeros(),
    );
    for h in hs {
        let h = t * h;
        let h = h / h.column(0).norm().max(1e-300);
        let (a1, a2) = (h.column(0), h.column(1));
        let rows = [
            ([a1[0] * a2[0], a1[1] * a2[1]], -a1[2] * a2[2]),
            (
                [a1[0] * a1[0] - a2[0] * a2[0], a1[1] * a1[1] - a2[1] * a2[1]],
                -(a1[2] * a1[2] - a2[2] * a2[2]),
            ),
        ];
        for (r, b) in rows {
            let rv = nalgebra::Vector2::new(r[0], r[1]);
            ata += rv * rv.transpose();
            atb += rv * b;
        }
    }
    let s = ata.try_inverse()? * atb;
    if s[0] <= 0.0 || s[1] <= 0.0 {
        return None;
    }
    Some(Matrix3::new(
        1.0 / s[0].sqrt(),
        0.0,
        cx,
        0.0,
        1.0 / s[1].sqrt(),
        cy,
        0.0,
        0.0,
        1.0,
    ))
}

/// `camera_T_board` from a homography and the intrinsics.
pub fn pose_from_homography(h: &Matrix3<f64>, k: &Matrix3<f64>) -> Option<Isometry3<f64>> {
    let m = k.try_inverse()? * h;
    let mut lambda = 1.0 / m.column(0).norm();
    if !lambda.is_finite() {
        return None;
    }
    // The board must be in front of the camera.
    if m[(2, 2)] * lambda < 0.0 {
        lambda = -lambda;
    }
    let r1 = m.column(0) * lambda;
    let r2 = m.column(1) * lambda;
    let r3 = r1.cross(&r2);
    let t = m.column(2) * lambda;
    let r = Matrix3::from_columns(&[r1, r2, r3]);
    let svd = r.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut rot = u * vt;
    if rot.determinant() < 0.0 {
        let mut u2 = u;
        u2.column_mut(2).neg_mut();
        rot = u2 * vt;
    }
    Some(Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rot)),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::board::pose_from_params;
    use nalgebra::Point3;

    #[test]
    fn recovers_k_and_poses_without_distortion() {
        let k = Matrix3::new(800.0, 0.0, 320.0, 0.0, 780.0, 250.0, 0.0, 0.0, 1.0);
        let board: Vec<[f64; 2]> = (0..30)
            .map(|i| [(i % 6) as f64 * 10.0, (i / 6) as f64 * 10.0])
            .collect();
        let poses = [
            pose_from_params(&[0.3, 0.1, 0.05, -20.0, -20.0, 250.0]),
            pose_from_params(&[-0.2, 0.35, -0.1, -30.0, -10.0, 300.0]),
            pose_from_params(&[0.1, -0.3, 0.2, -10.0, -25.0, 280.0]),
            pose_from_params(&[-0.35, -0.2, 0.0, -25.0, -15.0, 260.0]),
        ];
        let mut hs = Vec::new();
        for p in &poses {
            let img: Vec<[f64; 2]> = board
                .iter()
                .map(|b| {
                    let q = k * (p * Point3::new(b[0], b[1], 0.0)).coords;
                    [q[0] / q[2], q[1] / q[2]]
                })
                .collect();
            hs.push(homography(&board, &img).unwrap());
        }
        let ke = intrinsics(&hs, [640, 480]).unwrap();
        assert!((ke - k).abs().max() < 1e-5, "{ke}");
        let pe = pose_from_homography(&hs[1], &ke).unwrap();
        assert!(
            (pe.to_homogeneous() - poses[1].to_homogeneous())
                .abs()
                .max()
                < 1e-6
        );
    }

    #[test]
    fn homography_refuses_collinear_points() {
        let board: Vec<[f64; 2]> = (0..6).map(|i| [i as f64, 0.0]).collect();
        assert!(homography(&board, &board).is_none());
    }
}
