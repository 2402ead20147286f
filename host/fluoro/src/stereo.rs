//! Two-view geometry on known camera matrices (thesis 3.7-3.9): the
//! fundamental matrix `F = [e']x P' P+` (eq. 54), the epipolar line of a
//! picked point in the other view (and where it crosses the image), linear
//! (DLT) triangulation, and its refinement: Hartley-Zisserman's optimal
//! correction (HZ 12.5, Algorithm 12.1: the real roots of a 6th-degree
//! polynomial give the pixel pair nearest the measured one that satisfies
//! the epipolar constraint; Sampson's first-order correction, HZ 12.4, is
//! the fall-back), the linear intersection of the corrected rays, then a
//! Gauss-Newton polish of the point on the same cost (the sum of squared
//! reprojection errors in both views).
//!
//! Pixels are ideal (undistorted): undistort picked pixels with the camera
//! model first. Every function refuses, with a reason, two views from the
//! same place and points the two rays cannot fix (rays nearly parallel).
// `!(x > min)` is meant: a NaN must fail every check, and it does not
// fail `x <= min`.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use crate::dlt::{project, ProjectionMatrix};
use core::fmt;
use nalgebra::{Matrix3, Matrix4, Vector2, Vector3, Vector4};

/// Smallest angle between the two rays at a triangulated point: below it the
/// depth is undetermined (a point on the baseline, or views from one place).
pub const MIN_RAY_ANGLE_DEG: f64 = 0.5;

/// Smallest baseline relative to the distance of the point, below which the
/// two views count as taken from the same place.
pub const MIN_BASELINE_RATIO: f64 = 1e-6;

/// Gauss-Newton iterations of the refinement (it converges in 2-3 from
/// the Sampson-corrected start).
pub const REFINE_ITERATIONS: usize = 10;

/// Why two views gave no answer.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum StereoError {
    /// A number (pixel or matrix entry) is not finite.
    NonFinite,
    /// A camera matrix has no finite centre (its 3x3 block is singular).
    NotAFiniteCamera,
    /// The two camera centres coincide: no baseline, no depth.
    NoBaseline { baseline_mm: f64 },
    /// The rays through the two pixels are (nearly) parallel at the point.
    RaysNearlyParallel { angle_deg: f64, min_deg: f64 },
    /// The triangulated point is at infinity or behind a camera (0 = a, 1 = b).
    BehindCamera { view: usize },
}

impl fmt::Display for StereoError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NonFinite => write!(f, "a pixel or camera matrix entry is not a finite number"),
            Self::NotAFiniteCamera => write!(
                f,
                "a camera matrix has no finite centre (singular left 3x3 block): check the camera file"
            ),
            Self::NoBaseline { baseline_mm } => write!(
                f,
                "the two views were taken from the same place (baseline {baseline_mm:.3e} mm): rotate the C-arm between the two images (20-40 deg)"
            ),
            Self::RaysNearlyParallel { angle_deg, min_deg } => write!(
                f,
                "the two rays meet at {angle_deg:.3} deg (< {min_deg} deg): the depth is undetermined; take the second view from a wider angle, or the point lies on the baseline"
            ),
            Self::BehindCamera { view } => write!(
                f,
                "the triangulated point is behind camera {} or at infinity: the two pixels do not show the same point (check them against the epipolar line)",
                if *view == 0 { "a" } else { "b" }
            ),
        }
    }
}

impl std::error::Error for StereoError {}

fn finite(p: &ProjectionMatrix) -> Result<(), StereoError> {
    if p.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(StereoError::NonFinite)
    }
}

/// The camera centre `C` (world, mm) of a finite camera: `P (C, 1) = 0`.
pub fn camera_center_mm(p: &ProjectionMatrix) -> Result<Vector3<f64>, StereoError> {
    finite(p)?;
    let m = p.fixed_view::<3, 3>(0, 0).into_owned();
    let inv = m.try_inverse().ok_or(StereoError::NotAFiniteCamera)?;
    let c = -inv * p.column(3);
    if c.iter().all(|v| v.is_finite()) {
        Ok(c)
    } else {
        Err(StereoError::NotAFiniteCamera)
    }
}

/// `[v]x`, the cross-product matrix.
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Eq. 54: `F = [e']x P_b P_a+`, with `e' = P_b C_a` the epipole in view b,
/// so that `x_b^T F x_a = 0` for corresponding pixels. Scaled to unit norm.
pub fn fundamental_matrix(
    camera_a: &ProjectionMatrix,
    camera_b: &ProjectionMatrix,
) -> Result<Matrix3<f64>, StereoError> {
    let ca = camera_center_mm(camera_a)?;
    let cb = camera_center_mm(camera_b)?;
    let baseline_mm = (ca - cb).norm();
    let scale = ca.norm().max(cb.norm()).max(1.0);
    if !(baseline_mm > MIN_BASELINE_RATIO * scale) {
        return Err(StereoError::NoBaseline { baseline_mm });
    }
    let e_b = camera_b * Vector4::new(ca.x, ca.y, ca.z, 1.0);
    // P+ by SVD (P P^T mixes pixel and mm scales: its inverse loses ~6
    // digits). A finite camera has full row rank.
    let pinv = camera_a
        .pseudo_inverse(1e-12 * camera_a.norm())
        .map_err(|_| StereoError::NotAFiniteCamera)?;
    let f = skew(&e_b) * camera_b * pinv;
    let n = f.norm();
    if !(n.is_finite() && n > 0.0) {
        return Err(StereoError::NoBaseline { baseline_mm });
    }
    Ok(f / n)
}

/// A line `a u + b v + c = 0` in an image, `a^2 + b^2 = 1` (so `a u + b v +
/// c` is the signed distance in px).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageLine {
    pub a: f64,
    pub b: f64,
    pub c: f64,
}

impl ImageLine {
    /// Signed distance of a pixel from the line, px.
    pub fn distance_px(&self, uv: &Vector2<f64>) -> f64 {
        self.a * uv.x + self.b * uv.y + self.c
    }

    /// Where the line crosses the image `[0, w] x [0, h]` (px): the two end
    /// points of the visible segment, or `None` when it misses the image.
    pub fn clip(&self, image_size: [u32; 2]) -> Option<[Vector2<f64>; 2]> {
        let (w, h) = (f64::from(image_size[0]), f64::from(image_size[1]));
        let mut hits: Vec<Vector2<f64>> = Vec::with_capacity(4);
        let eps = 1e-9 * (w + h);
        if self.b.abs() > 1e-15 {
            for u in [0.0, w] {
                let v = -(self.a * u + self.c) / self.b;
                if (-eps..=h + eps).contains(&v) {
                    hits.push(Vector2::new(u, v.clamp(0.0, h)));
                }
            }
        }
        if self.a.abs() > 1e-15 {
            for v in [0.0, h] {
                let u = -(self.b * v + self.c) / self.a;
                if (-eps..=w + eps).contains(&u) {
                    hits.push(Vector2::new(u.clamp(0.0, w), v));
                }
            }
        }
        // Corners are found twice; keep the two farthest apart.
        let mut best: Option<([Vector2<f64>; 2], f64)> = None;
        for i in 0..hits.len() {
            for j in i + 1..hits.len() {
                let d = (hits[i] - hits[j]).norm();
                if best.is_none_or(|(_, bd)| d > bd) {
                    best = Some(([hits[i], hits[j]], d));
                }
            }
        }
        best.map(|(pair, _)| pair)
    }
}

/// The epipolar line in view b of pixel `uv_a` of view a: `l' = F x`.
pub fn epipolar_line(f: &Matrix3<f64>, uv_a: &Vector2<f64>) -> Result<ImageLine, StereoError> {
    if !(uv_a.iter().chain(f.iter()).all(|v| v.is_finite())) {
        return Err(StereoError::NonFinite);
    }
    let l = f * Vector3::new(uv_a.x, uv_a.y, 1.0);
    let n = l.x.hypot(l.y);
    // At the epipole F x = 0: every line passes through it.
    if !(n > 0.0) {
        return Err(StereoError::RaysNearlyParallel {
            angle_deg: 0.0,
            min_deg: MIN_RAY_ANGLE_DEG,
        });
    }
    Ok(ImageLine {
        a: l.x / n,
        b: l.y / n,
        c: l.z / n,
    })
}

/// Linear (DLT) triangulation (HZ 12.2): the null vector of the 4x4 system
/// `u p3 - p1, v p3 - p2` of both views, each row scaled to unit norm.
pub fn triangulate_linear(
    camera_a: &ProjectionMatrix,
    camera_b: &ProjectionMatrix,
    uv_a: &Vector2<f64>,
    uv_b: &Vector2<f64>,
) -> Result<Vector3<f64>, StereoError> {
    finite(camera_a)?;
    finite(camera_b)?;
    if !uv_a.iter().chain(uv_b.iter()).all(|v| v.is_finite()) {
        return Err(StereoError::NonFinite);
    }
    let mut a = Matrix4::zeros();
    for (k, (p, uv)) in [(camera_a, uv_a), (camera_b, uv_b)].into_iter().enumerate() {
        for (j, coord) in [uv.x, uv.y].into_iter().enumerate() {
            let row = p.row(2) * coord - p.row(j);
            let n = row.norm();
            a.set_row(2 * k + j, &(row / if n > 0.0 { n } else { 1.0 }));
        }
    }
    let svd = a.svd(false, true);
    let v_t = svd.v_t.ok_or(StereoError::NonFinite)?;
    let x = v_t.row(3);
    if !(x[3].abs() > 1e-300) {
        return Err(StereoError::BehindCamera { view: 0 });
    }
    let p = Vector3::new(x[0] / x[3], x[1] / x[3], x[2] / x[3]);
    if p.iter().all(|v| v.is_finite()) {
        Ok(p)
    } else {
        Err(StereoError::BehindCamera { view: 0 })
    }
}

/// Sampson's first-order correction (HZ 12.4): the pixel pair moved the
/// least (to first order) onto `x_b^T F x_a = 0`.
pub fn sampson_correct(
    f: &Matrix3<f64>,
    uv_a: &Vector2<f64>,
    uv_b: &Vector2<f64>,
) -> (Vector2<f64>, Vector2<f64>) {
    let xa = Vector3::new(uv_a.x, uv_a.y, 1.0);
    let xb = Vector3::new(uv_b.x, uv_b.y, 1.0);
    let fxa = f * xa;
    let ftxb = f.transpose() * xb;
    let err = xb.dot(&fxa);
    let denom = fxa.x * fxa.x + fxa.y * fxa.y + ftxb.x * ftxb.x + ftxb.y * ftxb.y;
    if !(denom > 0.0) {
        return (*uv_a, *uv_b);
    }
    let k = err / denom;
    (
        Vector2::new(uv_a.x - k * ftxb.x, uv_a.y - k * ftxb.y),
        Vector2::new(uv_b.x - k * fxa.x, uv_b.y - k * fxa.y),
    )
}

/// Reprojection error of a point in one view, px (infinite behind it).
pub fn reprojection_error_px(
    p: &ProjectionMatrix,
    point_mm: &Vector3<f64>,
    uv: &Vector2<f64>,
) -> f64 {
    project(p, point_mm).map_or(f64::INFINITY, |q| (q - uv).norm())
}

/// A triangulated point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Triangulation {
    /// The refined point (world, mm).
    pub point_mm: Vector3<f64>,
    /// The linear (DLT) solution it started from.
    pub linear_mm: Vector3<f64>,
    /// Reprojection error of the refined point in view a and b, px.
    pub reprojection_px: [f64; 2],
    /// Angle between the two rays at the point, deg.
    pub ray_angle_deg: f64,
}

/// Residuals (4) and their Jacobian (4x3) of the reprojection in both views.
fn residuals(
    cams: [&ProjectionMatrix; 2],
    uvs: [&Vector2<f64>; 2],
    x: &Vector3<f64>,
) -> Option<(Vector4<f64>, nalgebra::Matrix4x3<f64>)> {
    let mut r = Vector4::zeros();
    let mut j = nalgebra::Matrix4x3::zeros();
    let xh = Vector4::new(x.x, x.y, x.z, 1.0);
    for k in 0..2 {
        let p = cams[k];
        let h = p * xh;
        if !(h.z.abs() > 1e-12) {
            return None;
        }
        let (u, v) = (h.x / h.z, h.y / h.z);
        r[2 * k] = u - uvs[k].x;
        r[2 * k + 1] = v - uvs[k].y;
        for c in 0..3 {
            j[(2 * k, c)] = (p[(0, c)] - u * p[(2, c)]) / h.z;
            j[(2 * k + 1, c)] = (p[(1, c)] - v * p[(2, c)]) / h.z;
        }
    }
    Some((r, j))
}

/// Triangulates a picked pixel pair: linear, Sampson-corrected, then the
/// point that minimises the squared reprojection error of both views.
pub fn triangulate(
    camera_a: &ProjectionMatrix,
    camera_b: &ProjectionMatrix,
    uv_a: &Vector2<f64>,
    uv_b: &Vector2<f64>,
) -> Result<Triangulation, StereoError> {
    let f = fundamental_matrix(camera_a, camera_b)?;
    let linear_mm = triangulate_linear(camera_a, camera_b, uv_a, uv_b)?;
    let (ca, cb) = (camera_center_mm(camera_a)?, camera_center_mm(camera_b)?);
    let ray_angle_deg = |x: &Vector3<f64>| {
        let (ra, rb) = ((x - ca).normalize(), (x - cb).normalize());
        ra.dot(&rb).clamp(-1.0, 1.0).acos().to_degrees()
    };
    let angle = ray_angle_deg(&linear_mm);
    if !(angle >= MIN_RAY_ANGLE_DEG) {
        return Err(StereoError::RaysNearlyParallel {
            angle_deg: angle,
            min_deg: MIN_RAY_ANGLE_DEG,
        });
    }
    // HZ's optimal correction (Sampson's if it fails), whose rays meet;
    // then Gauss-Newton on the point polishes the last digits.
    let (sa, sb) =
        optimal_correction(&f, uv_a, uv_b).unwrap_or_else(|_| sampson_correct(&f, uv_a, uv_b));
    let mut x = triangulate_linear(camera_a, camera_b, &sa, &sb).unwrap_or(linear_mm);
    let cams = [camera_a, camera_b];
    let uvs = [uv_a, uv_b];
    let cost =
        |x: &Vector3<f64>| residuals(cams, uvs, x).map_or(f64::INFINITY, |(r, _)| r.norm_squared());
    if cost(&linear_mm) < cost(&x) {
        x = linear_mm;
    }
    for _ in 0..REFINE_ITERATIONS {
        let Some((r, j)) = residuals(cams, uvs, &x) else {
            break;
        };
        let jtj = j.transpose() * j;
        let Some(step) = jtj.try_inverse().map(|inv| -inv * j.transpose() * r) else {
            break;
        };
        let next = x + step;
        if !(cost(&next) <= cost(&x)) {
            break;
        }
        let small = step.norm() <= 1e-12 * (1.0 + x.norm());
        x = next;
        if small {
            break;
        }
    }
    for (view, p) in cams.iter().enumerate() {
        if project(p, &x).is_none() {
            return Err(StereoError::BehindCamera { view });
        }
    }
    Ok(Triangulation {
        point_mm: x,
        linear_mm,
        reprojection_px: [
            reprojection_error_px(camera_a, &x, uv_a),
            reprojection_error_px(camera_b, &x, uv_b),
        ],
        ray_angle_deg: ray_angle_deg(&x),
    })
}

/// Polynomial product (coefficients lowest degree first).
fn poly_mul(a: &[f64], b: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; a.len() + b.len() - 1];
    for (i, x) in a.iter().enumerate() {
        for (j, y) in b.iter().enumerate() {
            out[i + j] += x * y;
        }
    }
    out
}

fn poly_add(a: &[f64], b: &[f64], scale_b: f64) -> Vec<f64> {
    let mut out = vec![0.0; a.len().max(b.len())];
    for (i, x) in a.iter().enumerate() {
        out[i] += x;
    }
    for (i, y) in b.iter().enumerate() {
        out[i] += scale_b * y;
    }
    out
}

/// Real roots of a polynomial (lowest degree first) by the eigenvalues of
/// its companion matrix; imaginary parts below `1e-6 |root|` count as real
/// (the cost is evaluated at each candidate anyway).
fn real_roots(coeffs: &[f64]) -> Vec<f64> {
    let scale = coeffs.iter().fold(0.0f64, |m, c| m.max(c.abs()));
    if !(scale > 0.0) {
        return Vec::new();
    }
    let mut c: Vec<f64> = coeffs.iter().map(|v| v / scale).collect();
    while c.len() > 1 && c.last().is_some_and(|v| v.abs() < 1e-14) {
        c.pop();
    }
    let n = c.len() - 1;
    if n == 0 {
        return Vec::new();
    }
    let lead = c[n];
    let mut m = nalgebra::DMatrix::<f64>::zeros(n, n);
    for i in 1..n {
        m[(i, i - 1)] = 1.0;
    }
    for i in 0..n {
        m[(i, n - 1)] = -c[i] / lead;
    }
    let Some(schur) = nalgebra::linalg::Schur::try_new(m, 1e-14, 10_000) else {
        return Vec::new();
    };
    schur
        .complex_eigenvalues()
        .iter()
        .filter(|z| z.im.abs() <= 1e-6 * (1.0 + z.re.abs()))
        .map(|z| z.re)
        .collect()
}

/// Hartley-Zisserman's optimal triangulation correction (HZ Algorithm
/// 12.1): the pixel pair closest (sum of squared image distances) to the
/// measured one that satisfies `x_b^T F x_a = 0` exactly, from the real
/// roots of a 6th-degree polynomial. The two corrected pixels' rays meet.
pub fn optimal_correction(
    f: &Matrix3<f64>,
    uv_a: &Vector2<f64>,
    uv_b: &Vector2<f64>,
) -> Result<(Vector2<f64>, Vector2<f64>), StereoError> {
    if !(f
        .iter()
        .chain(uv_a.iter())
        .chain(uv_b.iter())
        .all(|v| v.is_finite()))
    {
        return Err(StereoError::NonFinite);
    }
    // (i)-(ii): the measured pixels to the origin, F <- T_b^-T F T_a^-1.
    let t_a_inv = Matrix3::new(1.0, 0.0, uv_a.x, 0.0, 1.0, uv_a.y, 0.0, 0.0, 1.0);
    let t_b_inv = Matrix3::new(1.0, 0.0, uv_b.x, 0.0, 1.0, uv_b.y, 0.0, 0.0, 1.0);
    let f1 = t_b_inv.transpose() * f * t_a_inv;
    // (iii): epipoles, F e = 0 and e'^T F = 0, scaled so e1^2 + e2^2 = 1.
    let svd = f1.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(StereoError::NoBaseline { baseline_mm: 0.0 });
    };
    let smallest = (0..3)
        .min_by(|&i, &j| svd.singular_values[i].total_cmp(&svd.singular_values[j]))
        .unwrap_or(2);
    let e = v_t.row(smallest).transpose().into_owned();
    let e_b = u.column(smallest).into_owned();
    let (na, nb) = (e.x.hypot(e.y), e_b.x.hypot(e_b.y));
    if !(na > 1e-300 && nb > 1e-300) {
        // An epipole at the measured pixel itself: every line passes there.
        return Err(StereoError::RaysNearlyParallel {
            angle_deg: 0.0,
            min_deg: MIN_RAY_ANGLE_DEG,
        });
    }
    let e = e / na;
    let e_b = e_b / nb;
    // (iv)-(v): rotate the epipoles onto the x axis.
    let r_a = Matrix3::new(e.x, e.y, 0.0, -e.y, e.x, 0.0, 0.0, 0.0, 1.0);
    let r_b = Matrix3::new(e_b.x, e_b.y, 0.0, -e_b.y, e_b.x, 0.0, 0.0, 0.0, 1.0);
    let f2 = r_b * f1 * r_a.transpose();
    // (vi): F = [[f f' d, -f' c, -f' d], [-f b, a, b], [-f d, c, d]].
    let (fa, fb) = (e.z, e_b.z);
    let (a, b, c, d) = (f2[(1, 1)], f2[(1, 2)], f2[(2, 1)], f2[(2, 2)]);
    // (vii): g(t) = t((at+b)^2 + f'^2(ct+d)^2)^2 - (ad-bc)(1+f^2t^2)^2(at+b)(ct+d).
    let atb = [b, a];
    let ctd = [d, c];
    let q = poly_add(&poly_mul(&atb, &atb), &poly_mul(&ctd, &ctd), fb * fb);
    let left = poly_mul(&[0.0, 1.0], &poly_mul(&q, &q));
    let one_f = [1.0, 0.0, fa * fa];
    let right = poly_mul(&poly_mul(&one_f, &one_f), &poly_mul(&atb, &ctd));
    let g = poly_add(&left, &right, -(a * d - b * c));
    // (viii)-(ix): the cost at each real root and at t = infinity.
    let cost = |t: f64| {
        let (l1, l2) = (a * t + b, c * t + d);
        t * t / (1.0 + fa * fa * t * t) + l2 * l2 / (l1 * l1 + fb * fb * l2 * l2)
    };
    let mut best_t = f64::INFINITY;
    let mut best_cost = if fa != 0.0 {
        1.0 / (fa * fa) + c * c / (a * a + fb * fb * c * c)
    } else {
        f64::INFINITY
    };
    if !best_cost.is_finite() {
        best_cost = f64::INFINITY;
    }
    for t in real_roots(&g) {
        let s = cost(t);
        if s.is_finite() && s < best_cost {
            best_cost = s;
            best_t = t;
        }
    }
    // (x): the lines at t and their points closest to the origin.
    let (la, lb) = if best_t.is_finite() {
        let t = best_t;
        (
            Vector3::new(t * fa, 1.0, -t),
            Vector3::new(-fb * (c * t + d), a * t + b, c * t + d),
        )
    } else {
        // t = infinity: l = (f, 0, -1), l' = (-f' c, a, c).
        (Vector3::new(fa, 0.0, -1.0), Vector3::new(-fb * c, a, c))
    };
    let closest = |l: Vector3<f64>| Vector3::new(-l.x * l.z, -l.y * l.z, l.x * l.x + l.y * l.y);
    // (xi): back to pixels.
    let xa = t_a_inv * r_a.transpose() * closest(la);
    let xb = t_b_inv * r_b.transpose() * closest(lb);
    if !(xa.z.abs() > 1e-300 && xb.z.abs() > 1e-300) {
        return Err(StereoError::BehindCamera { view: 0 });
    }
    let (ca, cb) = (
        Vector2::new(xa.x / xa.z, xa.y / xa.z),
        Vector2::new(xb.x / xb.z, xb.y / xb.z),
    );
    if ca.iter().chain(cb.iter()).all(|v| v.is_finite()) {
        Ok((ca, cb))
    } else {
        Err(StereoError::NonFinite)
    }
}
