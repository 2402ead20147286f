//! Two-view geometry on known camera matrices (thesis 3.7-3.9): the
//! fundamental matrix `F = [e']x P' P+` (eq. 54), the epipolar line of a
//! picked point in the other view (and where it crosses the image), linear
//! (DLT) triangulation, and its refinement: Sampson's first-order correction
//! of the two pixels onto the epipolar constraint (Hartley-Zisserman 12.4),
//! then Gauss-Newton on the point to minimise the sum of squared reprojection
//! errors in both views, the cost of HZ's optimal triangulation (12.5), which
//! it solves by a 6th-degree polynomial; here the cameras are known, so the
//! 3-parameter minimisation reaches the same minimum directly.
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
    let (sa, sb) = sampson_correct(&f, uv_a, uv_b);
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
