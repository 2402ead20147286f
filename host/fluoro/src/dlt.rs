//! Camera matrix from a 3D calibration object by the Direct Linear Transform
//! (thesis 3.3-3.4, Hartley-Zisserman 7.1): at least 6 known points and their
//! ideal (undistorted) pixels, Hartley normalisation (centroid to the origin,
//! mean distance sqrt(3) in 3D and sqrt(2) in 2D), the unit singular vector of
//! the smallest singular value, de-normalised. [`decompose`] splits the 3x4
//! matrix into `K R [I | -C]` (eq. 48) by an RQ decomposition with positive
//! focal lengths and a proper rotation; [`compose`] is its inverse.
//!
//! This is the thesis's fall-back for a real fluoroscope, where a 3D object
//! (metal spheres at several depths) replaces the planar board. A planar or
//! collinear object leaves a family of camera matrices: it is refused.
// `!(x > min)` is meant: a NaN must fail every check, and it does not
// fail `x <= min`.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use core::fmt;
use nalgebra::{DMatrix, Matrix3, Matrix3x4, Matrix4, Vector2, Vector3, Vector4};

/// A 3x4 camera (projection) matrix: ideal pixel ~ `P` (world point, 1).
pub type ProjectionMatrix = Matrix3x4<f64>;

/// Fewest points DLT accepts: P has 11 degrees of freedom, each point gives 2
/// equations (5.5 points, rounded up).
pub const MIN_DLT_POINTS: usize = 6;

/// Smallest ratio of the object's thinnest to its widest extent (singular
/// values of the centred points) below which it counts as planar: a sheet
/// 1 mm thick over 1 m leaves the camera matrix ill-determined.
pub const MIN_THICKNESS_RATIO: f64 = 1e-3;

/// Smallest ratio of the object's second to its widest extent below which it
/// counts as collinear.
pub const MIN_WIDTH_RATIO: f64 = 1e-3;

/// Why no camera matrix was computed.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum DltError {
    /// Fewer points than the 6 a camera matrix needs.
    TooFewPoints { given: usize, min: usize },
    /// As many 3D points as pixels are needed.
    LengthMismatch { points: usize, pixels: usize },
    /// A coordinate is NaN or infinite (0-based point index).
    NonFinite { index: usize },
    /// The object is (nearly) planar: thickness / width below the minimum.
    Coplanar { thickness_ratio: f64, min: f64 },
    /// The object is (nearly) a line.
    Collinear { width_ratio: f64, min: f64 },
    /// Every pixel (nearly) the same: the image points carry no geometry.
    DegeneratePixels,
    /// The solution is not a finite camera (its left 3x3 block is singular:
    /// the camera centre is at infinity, or the data are inconsistent).
    NotAFiniteCamera,
}

impl fmt::Display for DltError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::TooFewPoints { given, min } => write!(
                f,
                "DLT needs at least {min} known 3D points with their pixels, got {given}; add points of the calibration object"
            ),
            Self::LengthMismatch { points, pixels } => write!(
                f,
                "{points} 3D points but {pixels} pixels: give one pixel per point, in the same order"
            ),
            Self::NonFinite { index } => {
                write!(f, "point {index} has a coordinate that is not a finite number")
            }
            Self::Coplanar {
                thickness_ratio,
                min,
            } => write!(
                f,
                "the calibration points are (nearly) coplanar (thickness/width {thickness_ratio:.2e} < {min:.0e}): DLT needs a 3D object; put points at several depths, or calibrate from board images instead"
            ),
            Self::Collinear { width_ratio, min } => write!(
                f,
                "the calibration points are (nearly) collinear (width ratio {width_ratio:.2e} < {min:.0e}): spread them over a volume"
            ),
            Self::DegeneratePixels => write!(
                f,
                "the image points all coincide: check the pixel list (same point picked for every object point?)"
            ),
            Self::NotAFiniteCamera => write!(
                f,
                "the DLT solution is not a finite camera (singular 3x3 block): check the point correspondences"
            ),
        }
    }
}

impl std::error::Error for DltError {}

/// Hartley's similarity for `D`-dimensional points: centroid to the origin,
/// mean distance `sqrt(D)`. Returns (scale, centroid): x' = scale (x - c).
fn normalisation<const D: usize>(
    points: impl Iterator<Item = nalgebra::SVector<f64, D>> + Clone,
) -> Option<(f64, nalgebra::SVector<f64, D>)> {
    let n = points.clone().count() as f64;
    let centroid = points
        .clone()
        .fold(nalgebra::SVector::<f64, D>::zeros(), |a, p| a + p)
        / n;
    let mean_distance = points.map(|p| (p - centroid).norm()).sum::<f64>() / n;
    if !(mean_distance.is_finite() && mean_distance > 0.0) {
        return None;
    }
    Some(((D as f64).sqrt() / mean_distance, centroid))
}

/// Singular values of the centred points, descending (extent of the object
/// along its principal axes).
pub fn principal_extents(points_mm: &[Vector3<f64>]) -> Vector3<f64> {
    if points_mm.is_empty() {
        return Vector3::zeros();
    }
    let n = points_mm.len() as f64;
    let c = points_mm.iter().fold(Vector3::zeros(), |a, p| a + p) / n;
    let scatter = points_mm
        .iter()
        .fold(Matrix3::zeros(), |a, p| a + (p - c) * (p - c).transpose());
    let mut s: Vec<f64> = scatter
        .symmetric_eigenvalues()
        .iter()
        .map(|v| v.max(0.0).sqrt())
        .collect();
    s.sort_by(|a, b| b.total_cmp(a));
    Vector3::new(s[0], s[1], s[2])
}

/// Checks a 3D point set for DLT: count, finiteness, not planar, not a line.
pub fn check_object(points_mm: &[Vector3<f64>]) -> Result<(), DltError> {
    if points_mm.len() < MIN_DLT_POINTS {
        return Err(DltError::TooFewPoints {
            given: points_mm.len(),
            min: MIN_DLT_POINTS,
        });
    }
    if let Some(index) = points_mm
        .iter()
        .position(|p| !p.iter().all(|v| v.is_finite()))
    {
        return Err(DltError::NonFinite { index });
    }
    let s = principal_extents(points_mm);
    if !(s[0] > 0.0) {
        return Err(DltError::Collinear {
            width_ratio: 0.0,
            min: MIN_WIDTH_RATIO,
        });
    }
    let width_ratio = s[1] / s[0];
    if width_ratio < MIN_WIDTH_RATIO {
        return Err(DltError::Collinear {
            width_ratio,
            min: MIN_WIDTH_RATIO,
        });
    }
    let thickness_ratio = s[2] / s[0];
    if thickness_ratio < MIN_THICKNESS_RATIO {
        return Err(DltError::Coplanar {
            thickness_ratio,
            min: MIN_THICKNESS_RATIO,
        });
    }
    Ok(())
}

/// The camera matrix from `points_mm` (world) and their ideal pixels
/// `pixels` (undistorted first), scaled so `|P[2, 0..3]| = 1` with the
/// camera facing the points (positive depth).
pub fn dlt(
    points_mm: &[Vector3<f64>],
    pixels: &[Vector2<f64>],
) -> Result<ProjectionMatrix, DltError> {
    if points_mm.len() != pixels.len() {
        return Err(DltError::LengthMismatch {
            points: points_mm.len(),
            pixels: pixels.len(),
        });
    }
    check_object(points_mm)?;
    if let Some(index) = pixels.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        return Err(DltError::NonFinite { index });
    }
    let (s3, c3) = normalisation(points_mm.iter().copied()).ok_or(DltError::Collinear {
        width_ratio: 0.0,
        min: MIN_WIDTH_RATIO,
    })?;
    let (s2, c2) = normalisation(pixels.iter().copied()).ok_or(DltError::DegeneratePixels)?;
    // T3: world -> normalised world; T2: pixel -> normalised pixel.
    let t3 = Matrix4::new(
        s3,
        0.0,
        0.0,
        -s3 * c3.x, //
        0.0,
        s3,
        0.0,
        -s3 * c3.y, //
        0.0,
        0.0,
        s3,
        -s3 * c3.z, //
        0.0,
        0.0,
        0.0,
        1.0,
    );
    let t2 = Matrix3::new(
        s2,
        0.0,
        -s2 * c2.x, //
        0.0,
        s2,
        -s2 * c2.y, //
        0.0,
        0.0,
        1.0,
    );
    // Eq. 42 with w = 1: two rows per point.
    let n = points_mm.len();
    let mut a = DMatrix::<f64>::zeros(2 * n, 12);
    for (i, (x, u)) in points_mm.iter().zip(pixels).enumerate() {
        let xn = s3 * (x - c3);
        let un = s2 * (u - c2);
        let xh = [xn.x, xn.y, xn.z, 1.0];
        for k in 0..4 {
            // Row 1: 0^T, -X^T, v X^T.
            a[(2 * i, 4 + k)] = -xh[k];
            a[(2 * i, 8 + k)] = un.y * xh[k];
            // Row 2: X^T, 0^T, -u X^T.
            a[(2 * i + 1, k)] = xh[k];
            a[(2 * i + 1, 8 + k)] = -un.x * xh[k];
        }
    }
    let svd = a.svd(false, true);
    let v_t = svd.v_t.ok_or(DltError::NotAFiniteCamera)?;
    // Sorted descending: the last row of V^T is the null vector.
    let p = v_t.row(v_t.nrows() - 1);
    let pn = Matrix3x4::from_fn(|r, c| p[4 * r + c]);
    let t2_inv = t2.try_inverse().ok_or(DltError::DegeneratePixels)?;
    let mut pm = t2_inv * pn * t3;
    let m = pm.fixed_view::<3, 3>(0, 0).into_owned();
    let scale = m.row(2).norm();
    if !(scale.is_finite() && scale > 0.0) || m.determinant().abs() < f64::EPSILON * scale.powi(3) {
        return Err(DltError::NotAFiniteCamera);
    }
    pm /= scale;
    // Sign: the points in front of the camera (positive depth).
    let depth_sum: f64 = points_mm
        .iter()
        .map(|x| (pm * Vector4::new(x.x, x.y, x.z, 1.0)).z)
        .sum();
    if depth_sum < 0.0 {
        pm = -pm;
    }
    Ok(pm)
}

/// `P = K R [I | -C]` split (eq. 48).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decomposition {
    /// Intrinsics, upper triangular, `K[2][2] = 1`, positive focal lengths.
    pub k: Matrix3<f64>,
    /// World-to-camera rotation (`det = +1`).
    pub camera_from_world: Matrix3<f64>,
    /// Camera centre in world coordinates, mm.
    pub center_mm: Vector3<f64>,
}

/// RQ decomposition of a 3x3 matrix: `m = r q`, `r` upper triangular with a
/// positive diagonal, `q` orthogonal (det `q` = sign of det `m`).
fn rq(m: &Matrix3<f64>) -> (Matrix3<f64>, Matrix3<f64>) {
    // Flip rows of m, QR of its transpose, flip back (the usual trick).
    let flip = Matrix3::new(0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0);
    let qr = (flip * m).transpose().qr();
    let (q_t, r_t) = (qr.q(), qr.r());
    let mut r = flip * r_t.transpose() * flip;
    let mut q = flip * q_t.transpose();
    // Positive diagonal: r D, D q with D = diag(sign).
    for i in 0..3 {
        if r[(i, i)] < 0.0 {
            for row in 0..3 {
                r[(row, i)] = -r[(row, i)];
            }
            for col in 0..3 {
                q[(i, col)] = -q[(i, col)];
            }
        }
    }
    (r, q)
}

/// Splits a finite camera matrix into `K`, `R`, `C`; `P` is taken up to
/// scale (and sign, so that `det R = +1`).
pub fn decompose(p: &ProjectionMatrix) -> Result<Decomposition, DltError> {
    if !p.iter().all(|v| v.is_finite()) {
        return Err(DltError::NonFinite { index: 0 });
    }
    let mut m = p.fixed_view::<3, 3>(0, 0).into_owned();
    let mut p4 = p.column(3).into_owned();
    let det = m.determinant();
    let norm = m.norm();
    if !(det.abs() > 1e-12 * norm.powi(3)) {
        return Err(DltError::NotAFiniteCamera);
    }
    // K has a positive determinant, so det R = +1 needs det M > 0.
    if det < 0.0 {
        m = -m;
        p4 = -p4;
    }
    let (mut k, r) = rq(&m);
    let m_inv = m.try_inverse().ok_or(DltError::NotAFiniteCamera)?;
    let center_mm = -m_inv * p4;
    k /= k[(2, 2)];
    Ok(Decomposition {
        k,
        camera_from_world: r,
        center_mm,
    })
}

/// `K R [I | -C]` (eq. 48).
pub fn compose(
    k: &Matrix3<f64>,
    camera_from_world: &Matrix3<f64>,
    center_mm: &Vector3<f64>,
) -> ProjectionMatrix {
    let mut rt = Matrix3x4::zeros();
    rt.fixed_view_mut::<3, 3>(0, 0).copy_from(camera_from_world);
    rt.set_column(3, &(-camera_from_world * center_mm));
    k * rt
}

/// The ideal pixel of a world point, `None` at or behind the camera plane.
pub fn project(p: &ProjectionMatrix, point_mm: &Vector3<f64>) -> Option<Vector2<f64>> {
    let x = p * Vector4::new(point_mm.x, point_mm.y, point_mm.z, 1.0);
    // A camera matrix from `dlt` or `compose` has positive depth in front.
    let m = p.fixed_view::<3, 3>(0, 0);
    let depth = x.z * m.determinant().signum();
    (depth > 0.0 && x.iter().all(|v| v.is_finite())).then(|| Vector2::new(x.x / x.z, x.y / x.z))
}

/// `P` scaled to unit Frobenius norm with a positive `det M`: a canonical
/// form to compare two camera matrices known up to scale.
pub fn normalised(p: &ProjectionMatrix) -> ProjectionMatrix {
    let m = p.fixed_view::<3, 3>(0, 0).determinant();
    let s = p.norm() * if m < 0.0 { -1.0 } else { 1.0 };
    p / s
}
