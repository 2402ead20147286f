//! Circle Hough transform over a radius interval (thesis 2.6.4, Algorithm 3).
//!
//! Every edge pixel (gradient magnitude above [`HoughParams::edge_factor`]
//! times the mean magnitude) votes, weighted by its magnitude, at distance
//! `r` along and against its gradient direction for every radius of the
//! interval (the gradient-directed form of "drawing circles": the same
//! maxima, without the votes that cannot be a centre); edges are thinned by
//! non-maximum suppression along the gradient first (as Canny, and so
//! OpenCV, do); all radii add into one image, as in the thesis. The accumulator is Gaussian smoothed
//! (sigma 1), its maximum is the centre, refined to sub-pixel by a parabola
//! through the maximum and its neighbours in each axis. The radius is then
//! the peak of a histogram of the distances of the edge pixels whose gradient
//! points at that centre; centre and radius are refined by a weighted
//! least-squares circle fit to those edges (an addition to the thesis: it
//! averages every edge of the circle instead of trusting one accumulator
//! cell), and the *support* (the fraction of 32 angular sectors holding such
//! an edge at that radius) says whether a circle is there at all.

use crate::gaussian;
use crate::gradient::Gradient;

/// Number of angular sectors for the support measure.
pub const SUPPORT_SECTORS: usize = 32;

/// Parameters of one circle search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HoughParams {
    /// Radius interval searched (pixels), `r_min_px <= r_max_px`.
    pub r_min_px: f64,
    pub r_max_px: f64,
    /// Radius step of the votes (pixels).
    pub r_step_px: f64,
    /// Edge pixels: magnitude above this factor times the mean magnitude.
    pub edge_factor: f32,
    /// Sigma of the accumulator smoothing (pixels).
    pub accumulator_sigma_px: f32,
    /// Minimum fraction of sectors with a supporting edge for a detection.
    pub min_support: f64,
}

impl Default for HoughParams {
    fn default() -> Self {
        Self {
            r_min_px: 10.0,
            r_max_px: 20.0,
            r_step_px: 1.0,
            edge_factor: 2.0,
            accumulator_sigma_px: 1.0,
            min_support: 0.5,
        }
    }
}

/// A circle found by [`detect`], in the searched image's pixel frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Circle {
    pub center_px: [f64; 2],
    pub radius_px: f64,
    /// Fraction of angular sectors with a supporting edge (0..=1).
    pub support: f64,
    /// Smoothed accumulator maximum (vote weight).
    pub peak: f64,
}

/// Buffers reused between frames (no allocation per frame once warm).
#[derive(Debug, Default)]
pub struct Workspace {
    acc: Vec<f32>,
    scratch: Vec<f32>,
    edges: Vec<Edge>,
    kernel: Vec<f32>,
    kernel_sigma: f32,
}

/// Searches the gradient image `g` (`w` x `h`) for the strongest circle.
/// Returns the best candidate even when its support is low (the caller
/// decides with `min_support`); `None` only when there is no edge at all.
pub fn detect(
    g: &Gradient,
    w: usize,
    h: usize,
    p: &HoughParams,
    ws: &mut Workspace,
) -> Option<Circle> {
    let n = w * h;
    if n == 0 || g.mag.len() != n || w < 3 || h < 3 {
        return None;
    }
    let mean_mag = g.mag.iter().sum::<f32>() / n as f32;
    let edge_thr = mean_mag * p.edge_factor;
    if !mean_mag.is_finite() || mean_mag <= 0.0 {
        return None;
    }
    ws.acc.clear();
    ws.acc.resize(n, 0.0);
    let radii: Vec<f32> = {
        let step = p.r_step_px.max(0.25);
        let count = ((p.r_max_px - p.r_min_px) / step).floor().max(0.0) as usize + 1;
        (0..count)
            .map(|k| (p.r_min_px + k as f64 * step) as f32)
            .collect()
    };
    let (wf, hf) = ((w - 1) as f32, (h - 1) as f32);
    let acc = &mut ws.acc;
    for v in 1..h - 1 {
        for u in 1..w - 1 {
            let i = u + w * v;
            if !is_edge(g, w, i, edge_thr) {
                continue;
            }
            let m = g.mag[i];
            let (dx, dy) = (g.gx[i] / m, g.gy[i] / m);
            for &r in &radii {
                for s in [r, -r] {
                    let x = u as f32 + s * dx;
                    let y = v as f32 + s * dy;
                    if !(x >= 0.0 && y >= 0.0 && x < wf && y < hf) {
                        continue;
                    }
                    // Nearest cell: the accumulator is smoothed and the
                    // centre refined by the circle fit, so splitting votes
                    // bilinearly (4 writes) buys nothing measurable.
                    acc[(x + 0.5) as usize + w * (y + 0.5) as usize] += m;
                }
            }
        }
    }
    if ws.kernel.is_empty() || ws.kernel_sigma != p.accumulator_sigma_px {
        ws.kernel = gaussian::kernel(p.accumulator_sigma_px);
        ws.kernel_sigma = p.accumulator_sigma_px;
    }
    gaussian::blur(acc, w, h, &ws.kernel, &mut ws.scratch);
    let (imax, &peak) = acc.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1))?;
    if !peak.is_finite() || peak <= 0.0 {
        return None;
    }
    let (um, vm) = (imax % w, imax / w);
    let refine = |lo: f32, c: f32, hi: f32| -> f64 {
        let den = lo - 2.0 * c + hi;
        if den < 0.0 {
            f64::from((0.5 * (lo - hi) / den).clamp(-0.5, 0.5))
        } else {
            0.0
        }
    };
    let du = if um > 0 && um + 1 < w {
        refine(acc[imax - 1], peak, acc[imax + 1])
    } else {
        0.0
    };
    let dv = if vm > 0 && vm + 1 < h {
        refine(acc[imax - w], peak, acc[imax + w])
    } else {
        0.0
    };
    let (cu, cv) = (um as f64 + du, vm as f64 + dv);
    let (center_px, radius_px, support) = radius_and_support(g, w, h, edge_thr, [cu, cv], p, ws);
    Some(Circle {
        center_px,
        radius_px,
        support,
        peak: f64::from(peak),
    })
}

/// Edge pixel test: magnitude above `thr` and a local maximum along the
/// gradient direction (quantised to 0, 45, 90, 135 degrees), the
/// non-maximum suppression of Canny: edges one pixel thin, a third of the
/// votes of a thick edge band, the same centre. `i` must not be on the border.
#[inline]
fn is_edge(g: &Gradient, w: usize, i: usize, thr: f32) -> bool {
    let m = g.mag[i];
    if m <= thr {
        return false;
    }
    let (ax, ay) = (g.gx[i].abs(), g.gy[i].abs());
    // tan(22.5 deg) = 0.4142.
    let step = if ay <= 0.4142 * ax {
        1
    } else if ax <= 0.4142 * ay {
        w
    } else if (g.gx[i] > 0.0) == (g.gy[i] > 0.0) {
        w + 1
    } else {
        w - 1
    };
    m >= g.mag[i - step] && m >= g.mag[i + step]
}

/// An edge pixel near the candidate circle.
#[derive(Debug, Clone, Copy)]
struct Edge {
    u: f64,
    v: f64,
    gx: f64,
    gy: f64,
    m: f64,
}

/// Distance to `c` and the cosine of the angle between gradient and radius
/// (positive: brighter outside, as at a dark lumen's edge).
fn radial(e: &Edge, c: [f64; 2]) -> (f64, f64) {
    let (ru, rv) = (e.u - c[0], e.v - c[1]);
    let d = ru.hypot(rv);
    if d == 0.0 {
        return (0.0, 0.0);
    }
    (d, (e.gx * ru + e.gy * rv) / (e.m * d))
}

/// Radial edges: gradient within ~25 degrees of the radius direction.
const RADIAL_COS: f64 = 0.9;
/// Half-width of the band around the radius that counts as the circle (px).
const BAND_PX: f64 = 1.5;

/// Radius, refined centre and support around the Hough centre `c`:
/// 1. radius: peak (parabola-refined) of a histogram of the distances of
///    the radial edges, weighted by magnitude, one histogram per polarity
///    (dark inside or bright inside); the stronger polarity is the circle's
///    and only its edges count from here on (speckle edges of the other
///    polarity in the band would bias the fit);
/// 2. centre and radius refined by a weighted least-squares circle fit
///    (Kasa) to the radial edges within the band, twice (the accumulator
///    peak is quantised by the votes' spread; the fit averages every edge
///    of the circle), kept only if it stays within 2 px of the peak;
/// 3. support: the fraction of sectors holding a band edge.
fn radius_and_support(
    g: &Gradient,
    w: usize,
    h: usize,
    edge_thr: f32,
    c: [f64; 2],
    p: &HoughParams,
    ws: &mut Workspace,
) -> ([f64; 2], f64, f64) {
    const BIN_PX: f64 = 0.5;
    let (rlo, rhi) = (p.r_min_px - 1.0, p.r_max_px + 1.0);
    let reach = rhi + 2.0;
    ws.edges.clear();
    let u_lo = (c[0] - reach).floor().max(1.0) as usize;
    let u_hi = ((c[0] + reach).ceil() as usize).min(w - 2);
    let v_lo = (c[1] - reach).floor().max(1.0) as usize;
    let v_hi = ((c[1] + reach).ceil() as usize).min(h - 2);
    for v in v_lo..=v_hi {
        for u in u_lo..=u_hi {
            let i = u + w * v;
            if is_edge(g, w, i, edge_thr) {
                ws.edges.push(Edge {
                    u: u as f64,
                    v: v as f64,
                    gx: f64::from(g.gx[i]),
                    gy: f64::from(g.gy[i]),
                    m: f64::from(g.mag[i]),
                });
            }
        }
    }
    let nbins = ((rhi - rlo) / BIN_PX).ceil() as usize + 1;
    let mut hists = [vec![0.0f64; nbins], vec![0.0f64; nbins]];
    for e in &ws.edges {
        let (d, cos) = radial(e, c);
        if d >= rlo && d <= rhi && cos.abs() >= RADIAL_COS {
            hists[usize::from(cos < 0.0)]
                [(((d - rlo) / BIN_PX).round() as usize).min(nbins - 1)] += e.m;
        }
    }
    let peak_of = |h: &[f64]| h.iter().cloned().fold(0.0, f64::max);
    let (hist, polarity) = if peak_of(&hists[0]) >= peak_of(&hists[1]) {
        (&hists[0], 1.0)
    } else {
        (&hists[1], -1.0)
    };
    let Some((bmax, &hmax)) = hist.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)) else {
        return (c, p.r_min_px, 0.0);
    };
    if !hmax.is_finite() || hmax <= 0.0 {
        return (c, p.r_min_px, 0.0);
    }
    let mut r = rlo + bmax as f64 * BIN_PX;
    if bmax > 0 && bmax + 1 < nbins {
        let (lo, c0, hi) = (hist[bmax - 1], hist[bmax], hist[bmax + 1]);
        let den = lo - 2.0 * c0 + hi;
        if den < 0.0 {
            r += BIN_PX * (0.5 * (lo - hi) / den).clamp(-0.5, 0.5);
        }
    }
    let mut centre = c;
    for _ in 0..2 {
        match fit_circle(&ws.edges, centre, r, polarity) {
            Some((fc, fr)) if (fc[0] - c[0]).hypot(fc[1] - c[1]) <= 2.0 => {
                centre = fc;
                r = fr;
            }
            _ => break,
        }
    }
    let r = r.clamp(p.r_min_px, p.r_max_px);
    let mut covered = [false; SUPPORT_SECTORS];
    for e in &ws.edges {
        let (d, cos) = radial(e, centre);
        if (d - r).abs() <= BAND_PX && cos * polarity >= RADIAL_COS {
            let angle = (e.v - centre[1]).atan2(e.u - centre[0]) + std::f64::consts::PI;
            let s = ((angle / std::f64::consts::TAU * SUPPORT_SECTORS as f64) as usize)
                .min(SUPPORT_SECTORS - 1);
            covered[s] = true;
        }
    }
    let support = covered.iter().filter(|&&x| x).count() as f64 / SUPPORT_SECTORS as f64;
    (centre, r, support)
}

/// Weighted Kasa fit (minimise sum w (x^2 + y^2 + D x + E y + F)^2) to the
/// radial edges of `polarity` within the band around (`c`, `r`); coordinates relative to
/// `c` for conditioning. `None` with fewer than 8 edges or a singular system.
fn fit_circle(edges: &[Edge], c: [f64; 2], r: f64, polarity: f64) -> Option<([f64; 2], f64)> {
    use nalgebra::{Matrix3, Vector3};
    let (mut a, mut b, mut n) = (Matrix3::<f64>::zeros(), Vector3::<f64>::zeros(), 0usize);
    for e in edges {
        let (d, cos) = radial(e, c);
        if (d - r).abs() > BAND_PX || cos * polarity < RADIAL_COS {
            continue;
        }
        let (x, y) = (e.u - c[0], e.v - c[1]);
        let row = Vector3::new(x, y, 1.0);
        a += e.m * row * row.transpose();
        b += e.m * row * -(x * x + y * y);
        n += 1;
    }
    if n < 8 {
        return None;
    }
    let s = a.lu().solve(&b)?;
    let (cx, cy) = (-s[0] / 2.0, -s[1] / 2.0);
    let r2 = cx * cx + cy * cy - s[2];
    (r2 > 0.0 && cx.is_finite() && cy.is_finite()).then(|| ([c[0] + cx, c[1] + cy], r2.sqrt()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A disc of value 200 on 20 with an anti-aliased edge (coverage by
    /// 8x8 supersampling), smoothed with sigma 1 as the pipeline does.
    fn disc(w: usize, h: usize, c: [f64; 2], r: f64) -> Gradient {
        let mut img = vec![0.0f32; w * h];
        for v in 0..h {
            for u in 0..w {
                let mut inside = 0;
                for a in 0..8 {
                    for b in 0..8 {
                        let x = u as f64 + (a as f64 + 0.5) / 8.0 - 0.5 - c[0];
                        let y = v as f64 + (b as f64 + 0.5) / 8.0 - 0.5 - c[1];
                        inside += i32::from(x * x + y * y <= r * r);
                    }
                }
                img[u + w * v] = 20.0 + 180.0 * inside as f32 / 64.0;
            }
        }
        let mut s = Vec::new();
        gaussian::blur(&mut img, w, h, &gaussian::kernel(1.0), &mut s);
        let mut g = Gradient::default();
        g.compute(&img, w, h);
        g
    }

    #[test]
    fn exact_circles_are_found_to_sub_pixel() {
        let p = HoughParams {
            r_min_px: 12.0,
            r_max_px: 22.0,
            ..HoughParams::default()
        };
        let mut ws = Workspace::default();
        let mut worst: f64 = 0.0;
        for (k, (cu, cv, r)) in [
            (40.3, 35.7, 15.0),
            (31.55, 44.2, 18.4),
            (45.9, 30.05, 13.2),
            (38.0, 38.0, 20.0),
        ]
        .into_iter()
        .enumerate()
        {
            let g = disc(80, 72, [cu, cv], r);
            let c = detect(&g, 80, 72, &p, &mut ws).expect("circle");
            let err = (c.center_px[0] - cu).hypot(c.center_px[1] - cv);
            worst = worst.max(err);
            assert!(
                err < 0.15,
                "case {k}: centre {:?} vs ({cu}, {cv})",
                c.center_px
            );
            assert!(
                (c.radius_px - r).abs() < 0.5,
                "case {k}: radius {}",
                c.radius_px
            );
            assert!(c.support > 0.95, "case {k}: support {}", c.support);
        }
        println!("worst sub-pixel centre error {worst:.3} px");
    }

    #[test]
    fn a_flat_image_has_no_circle_and_a_line_has_low_support() {
        let p = HoughParams::default();
        let mut ws = Workspace::default();
        let mut g = Gradient::default();
        g.compute(&vec![7.0; 50 * 50], 50, 50);
        assert!(detect(&g, 50, 50, &p, &mut ws).is_none());
        let step: Vec<f32> = (0..50 * 50)
            .map(|i| if i % 50 < 25 { 10.0 } else { 200.0 })
            .collect();
        g.compute(&step, 50, 50);
        let c = detect(&g, 50, 50, &p, &mut ws).expect("an edge gives a candidate");
        assert!(c.support < p.min_support, "support {}", c.support);
    }
}
