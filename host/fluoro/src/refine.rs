//! The thesis's control-point refinement (4.3, eqs. 66-68). With the
//! current calibration, the neighbourhood of each circle is resampled into
//! a fronto-parallel ("frontal") view of the board: every frontal sample, a
//! board point in mm, is projected through the pose, the distortion and `K`
//! and the raw image is read there (bicubic). In that view the circle is a
//! circle again whatever the perspective, so a template disc is correlated
//! with it by Newton-Raphson (Gauss-Newton) over the shift `u, v`, the shape
//! terms `ux, uy, vx, vy` and the intensity scale and offset `a, b`,
//! minimising `C = sum (a f(x_i, y_i) + b - g(x'_i, y'_i))^2`. The circle's
//! centre on the board is the template centre plus `(u, v)`; projecting it
//! back gives the image of the true centre (not the centre of the imaged
//! ellipse). The caller recalibrates with the new points and repeats.

use crate::board::{pose_from_array, Pattern};
use crate::calib::ViewPoints;
use crate::camera::Camera;
use crate::image::{GreyImage, SplineImage};
use crate::render::project_board_point;
use nalgebra::{Isometry3, SMatrix, SVector};

/// Half-size of the correlation window as a fraction of the pitch.
const HALF_WINDOW_PITCH: f64 = 0.45;

/// The frontal view of one image: board coordinates (mm) to raw image
/// intensity, sampled on demand (the raw image is interpolated once, at
/// the warped template points, rather than resampled into a frontal image
/// and interpolated again: the second interpolation of a sharp edge biases
/// the centre by a few hundredths of a pixel).
struct Frontal {
    proj: BoardProjector,
    pose: Isometry3<f64>,
    raw: SplineImage,
}

/// Board point (mm) to observed pixel with plain arithmetic (the hot path).
struct BoardProjector {
    r: [[f64; 3]; 3],
    t: [f64; 3],
    k: [[f64; 3]; 3],
    dist: crate::distortion::Distortion,
}

impl BoardProjector {
    fn new(cam: &Camera, pose: &Isometry3<f64>) -> BoardProjector {
        let m = pose.to_homogeneous();
        BoardProjector {
            r: std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)])),
            t: [m[(0, 3)], m[(1, 3)], m[(2, 3)]],
            k: cam.K,
            dist: cam.distortion,
        }
    }

    #[inline]
    fn project(&self, x: f64, y: f64) -> Option<[f64; 2]> {
        let r = &self.r;
        let qx = r[0][0] * x + r[0][1] * y + self.t[0];
        let qy = r[1][0] * x + r[1][1] * y + self.t[1];
        let qz = r[2][0] * x + r[2][1] * y + self.t[2];
        if qz <= 0.0 {
            return None;
        }
        let [xd, yd] = self.dist.apply(qx / qz, qy / qz);
        let k = &self.k;
        Some([
            k[0][0] * xd + k[0][1] * yd + k[0][2],
            k[1][1] * yd + k[1][2],
        ])
    }
}

impl Frontal {
    /// Raw pixel of a board point, `None` outside the image.
    fn pixel(&self, x_mm: f64, y_mm: f64) -> Option<[f64; 2]> {
        let px = self.proj.project(x_mm, y_mm)?;
        let inside = px[0] >= 1.0
            && px[1] >= 1.0
            && px[0] <= self.raw.width as f64 - 2.0
            && px[1] <= self.raw.height as f64 - 2.0;
        inside.then_some(px)
    }

    /// 2x2 Jacobian d(pixel)/d(board mm) at a board point.
    fn jacobian(&self, x_mm: f64, y_mm: f64) -> Option<[[f64; 2]; 2]> {
        let e = 1e-3;
        let px = self.pixel(x_mm + e, y_mm)?;
        let mx = self.pixel(x_mm - e, y_mm)?;
        let py = self.pixel(x_mm, y_mm + e)?;
        let my = self.pixel(x_mm, y_mm - e)?;
        Some([
            [(px[0] - mx[0]) / (2.0 * e), (py[0] - my[0]) / (2.0 * e)],
            [(px[1] - mx[1]) / (2.0 * e), (py[1] - my[1]) / (2.0 * e)],
        ])
    }

    /// Intensity and its gradient per board mm (`j` is the local Jacobian;
    /// it is used for the gradient only, so its slow variation over the
    /// window costs Newton-Raphson a little speed, not accuracy).
    fn sample(&self, x_mm: f64, y_mm: f64, j: &[[f64; 2]; 2]) -> Option<(f64, f64, f64)> {
        let px = self.pixel(x_mm, y_mm)?;
        let (v, gu, gv) = self.raw.sample_grad(px[0], px[1]);
        Some((v, gu * j[0][0] + gv * j[1][0], gu * j[0][1] + gv * j[1][1]))
    }
}

/// Template intensity: 0 inside the disc, 1 outside, with an edge about one
/// sample wide (a smooth edge widens Newton-Raphson's basin; a symmetric
/// edge profile does not move the centre).
fn template(dx: f64, dy: f64, radius_mm: f64, step_mm: f64) -> f64 {
    let d = (dx * dx + dy * dy).sqrt() - radius_mm;
    1.0 / (1.0 + (-1.7 * d / step_mm).exp())
}

/// Correlation result for one circle: board-frame shift `(u, v)` in mm.
fn correlate(
    fr: &Frontal,
    centre_mm: [f64; 2],
    half_mm: f64,
    step_mm: f64,
    radius_mm: f64,
    pitch_mm: f64,
) -> Option<[f64; 2]> {
    let h = step_mm;
    let jac = fr.jacobian(centre_mm[0], centre_mm[1])?;
    let m = (half_mm / h).floor() as i64;
    let mut samples = Vec::with_capacity(((2 * m + 1) * (2 * m + 1)) as usize);
    for j in -m..=m {
        for i in -m..=m {
            let (dx, dy) = (i as f64 * h, j as f64 * h);
            samples.push((dx, dy, template(dx, dy, radius_mm, h)));
        }
    }
    // Initial a, b by linear least squares at zero shift.
    let (mut sff, mut sf, mut sg, mut sfg) = (0.0, 0.0, 0.0, 0.0);
    let n = samples.len() as f64;
    for &(dx, dy, f) in &samples {
        let g = fr.sample(centre_mm[0] + dx, centre_mm[1] + dy, &jac)?.0;
        sff += f * f;
        sf += f;
        sg += g;
        sfg += f * g;
    }
    let det = n * sff - sf * sf;
    if det.abs() < 1e-12 {
        return None;
    }
    let a0 = (n * sfg - sf * sg) / det;
    let b0 = (sg - a0 * sf) / n;
    if a0 <= 0.0 {
        return None;
    }
    // p = [u, v, ux, uy, vx, vy, a, b]. Plain arrays: this is the hot loop.
    let mut p = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, a0, b0];
    for _ in 0..50 {
        let mut jtj = [[0.0f64; 8]; 8];
        let mut jtr = [0.0f64; 8];
        for &(dx, dy, f) in &samples {
            let xp = centre_mm[0] + dx + p[0] + p[2] * dx + p[3] * dy;
            let yp = centre_mm[1] + dy + p[1] + p[4] * dx + p[5] * dy;
            let (g, gx, gy) = fr.sample(xp, yp, &jac)?;
            let r = p[6] * f + p[7] - g;
            let jr = [-gx, -gy, -gx * dx, -gx * dy, -gy * dx, -gy * dy, f, 1.0];
            for a in 0..8 {
                for b in a..8 {
                    jtj[a][b] += jr[a] * jr[b];
                }
                jtr[a] += jr[a] * r;
            }
        }
        let jtj_upper = jtj;
        for (a, row) in jtj.iter_mut().enumerate() {
            for (b, v) in row.iter_mut().enumerate().take(a) {
                *v = jtj_upper[b][a];
            }
        }
        // A disc is symmetric under rotation, so the rotation part of the
        // shape terms, uy - vx, is not measurable and Newton-Raphson cycles
        // along it: a penalty residual sqrt(rho) (uy - vx) holds it at zero
        // (rho of the size of the shape terms' curvature). It does not
        // bias (u, v), whose curvature it does not touch.
        let rho = 0.25 * (jtj[2][2] + jtj[3][3] + jtj[4][4] + jtj[5][5]);
        let rot = p[3] - p[4];
        jtj[3][3] += rho;
        jtj[4][4] += rho;
        jtj[3][4] -= rho;
        jtj[4][3] -= rho;
        jtr[3] += rho * rot;
        jtr[4] -= rho * rot;
        let a = SMatrix::<f64, 8, 8>::from_fn(|r, c| jtj[r][c]);
        let step = a.cholesky()?.solve(&(-SVector::<f64, 8>::from(jtr)));
        for (pi, si) in p.iter_mut().zip(step.iter()) {
            *pi += si;
        }
        if !p.iter().all(|v| v.is_finite())
            || p[0].abs() > 0.25 * pitch_mm
            || p[1].abs() > 0.25 * pitch_mm
            || p[6] <= 0.0
        {
            return None;
        }
        // 2e-6 of the pitch is well under 1e-4 px.
        if step[0].abs() < 2e-6 * pitch_mm && step[1].abs() < 2e-6 * pitch_mm {
            return Some([p[0], p[1]]);
        }
    }
    None
}

/// Mean distance (px) between grid neighbours of a view.
fn mean_step_px(points: &[[f64; 2]], pattern: &Pattern) -> f64 {
    let (mut s, mut n) = (0.0, 0.0);
    for k in 0..points.len() {
        let (c, r) = (k % pattern.cols, k / pattern.cols);
        if c + 1 < pattern.cols {
            let q = points[k + 1];
            s += (q[0] - points[k][0]).hypot(q[1] - points[k][1]);
            n += 1.0;
        }
        if r + 1 < pattern.rows {
            let q = points[k + pattern.cols];
            s += (q[0] - points[k][0]).hypot(q[1] - points[k][1]);
            n += 1.0;
        }
    }
    if n > 0.0 {
        s / n
    } else {
        1.0
    }
}

/// Circle radius (mm) from the dark area around one circle in the frontal view.
fn radius_mm_of(fr: &Frontal, c: [f64; 2], half_mm: f64, step_mm: f64) -> Option<f64> {
    let h = step_mm;
    let jac = fr.jacobian(c[0], c[1])?;
    let m = (half_mm / h).floor() as i64;
    let mut vals = Vec::new();
    for j in -m..=m {
        for i in -m..=m {
            vals.push(fr.sample(c[0] + i as f64 * h, c[1] + j as f64 * h, &jac)?.0);
        }
    }
    let mut sorted = vals.clone();
    sorted.sort_by(f64::total_cmp);
    let dark = sorted[sorted.len() / 20];
    let light = sorted[sorted.len() * 19 / 20];
    if light - dark <= 1e-3 {
        return None;
    }
    let area: f64 = vals
        .iter()
        .map(|g| ((light - g) / (light - dark)).clamp(0.0, 1.0))
        .sum::<f64>()
        * h
        * h;
    Some((area / std::f64::consts::PI).sqrt())
}

/// One refinement pass: new control points for every view (a point whose
/// correlation fails keeps its previous position).
pub fn refine_points(
    cam: &Camera,
    images: &[&GreyImage],
    views: &[ViewPoints],
    pattern: &Pattern,
) -> Vec<ViewPoints> {
    let half_mm = HALF_WINDOW_PITCH * pattern.pitch_mm;
    let frontals: Vec<Option<(Frontal, f64)>> = views
        .iter()
        .zip(images)
        .enumerate()
        .map(|(v, (view, raw))| {
            let pose = cam.board_in_camera.get(v).map(pose_from_array)?;
            // About one template sample per raw pixel.
            let step_mm = pattern.pitch_mm / mean_step_px(&view.points_px, pattern).max(1.0);
            Some((
                Frontal {
                    proj: BoardProjector::new(cam, &pose),
                    pose,
                    raw: SplineImage::new(raw),
                },
                step_mm,
            ))
        })
        .collect();
    // One radius for the board: the median over a spread of circles.
    let mut radii = Vec::new();
    for (fr, step_mm) in frontals.iter().flatten() {
        for k in (0..pattern.len()).step_by(5) {
            if let Some(r) = radius_mm_of(fr, pattern.point(k), half_mm, *step_mm) {
                radii.push(r);
            }
        }
    }
    radii.sort_by(f64::total_cmp);
    let radius_mm = radii
        .get(radii.len() / 2)
        .copied()
        .unwrap_or(0.3 * pattern.pitch_mm);
    views
        .iter()
        .zip(&frontals)
        .map(|(view, fr)| {
            let mut points = view.points_px.clone();
            if let Some((fr, step_mm)) = fr {
                for (k, point) in points.iter_mut().enumerate() {
                    let c = pattern.point(k);
                    if let Some([u, w]) =
                        correlate(fr, c, half_mm, *step_mm, radius_mm, pattern.pitch_mm)
                    {
                        if let Some(px) = project_board_point(cam, &fr.pose, [c[0] + u, c[1] + w]) {
                            *point = px;
                        }
                    }
                }
            }
            ViewPoints {
                name: view.name.clone(),
                points_px: points,
            }
        })
        .collect()
}
