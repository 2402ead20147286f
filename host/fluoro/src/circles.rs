//! Detection of dark filled circles on a light ground, with sub-pixel
//! centres: Otsu threshold, 8-connected components of the dark pixels, a
//! shape filter (size, fill of the bounding ellipse, elongation), then the
//! intensity-weighted centroid of the background-subtracted darkness around
//! each component. The centroid is the centre of the imaged ellipse, not the
//! image of the circle's centre (they differ under perspective and
//! distortion); the control-point refinement (`refine`) removes that bias.

use crate::image::GreyImage;

/// One detected blob.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Blob {
    /// Sub-pixel centre `[u, v]`.
    pub centre_px: [f64; 2],
    /// Pixels below the threshold.
    pub area_px: f64,
    /// Ratio of the principal axes of the pixel distribution (>= 1).
    pub elongation: f64,
}

/// Otsu's threshold of an image, on 256 bins of `[0, 1]`.
pub fn otsu_threshold(img: &GreyImage) -> f64 {
    let mut hist = [0u64; 256];
    for &v in &img.data {
        hist[(v.clamp(0.0, 1.0) * 255.0).round() as usize] += 1;
    }
    let total: u64 = hist.iter().sum();
    let sum_all: f64 = hist
        .iter()
        .enumerate()
        .map(|(i, &c)| i as f64 * c as f64)
        .sum();
    let (mut w0, mut sum0, mut best, mut best_t) = (0u64, 0.0, -1.0, 127usize);
    for (t, &c) in hist.iter().enumerate() {
        w0 += c;
        if w0 == 0 {
            continue;
        }
        let w1 = total - w0;
        if w1 == 0 {
            break;
        }
        sum0 += t as f64 * c as f64;
        let m0 = sum0 / w0 as f64;
        let m1 = (sum_all - sum0) / w1 as f64;
        let between = w0 as f64 * w1 as f64 * (m0 - m1) * (m0 - m1);
        if between > best {
            best = between;
            best_t = t;
        }
    }
    (best_t as f64 + 0.5) / 255.0
}

/// Dark circular blobs of an image.
pub fn detect_blobs(img: &GreyImage) -> Vec<Blob> {
    let (w, h) = (img.width, img.height);
    if w < 3 || h < 3 {
        return Vec::new();
    }
    let t = otsu_threshold(img) as f32;
    let mut label = vec![0u32; w * h];
    let mut blobs = Vec::new();
    let mut stack = Vec::new();
    let mut pixels: Vec<(usize, usize)> = Vec::new();
    let mut next = 0u32;
    for y0 in 0..h {
        for x0 in 0..w {
            if label[x0 + w * y0] != 0 || img.data[x0 + w * y0] >= t {
                continue;
            }
            next += 1;
            label[x0 + w * y0] = next;
            stack.push((x0, y0));
            pixels.clear();
            let mut touches_border = false;
            while let Some((x, y)) = stack.pop() {
                pixels.push((x, y));
                if x == 0 || y == 0 || x == w - 1 || y == h - 1 {
                    touches_border = true;
                    continue;
                }
                for dy in -1isize..=1 {
                    for dx in -1isize..=1 {
                        let (xn, yn) = ((x as isize + dx) as usize, (y as isize + dy) as usize);
                        let i = xn + w * yn;
                        if label[i] == 0 && img.data[i] < t {
                            label[i] = next;
                            stack.push((xn, yn));
                        }
                    }
                }
            }
            if touches_border || pixels.len() < 12 || pixels.len() > w * h / 8 {
                continue;
            }
            if let Some(b) = measure(img, &label, next, &pixels, t) {
                blobs.push(b);
            }
        }
    }
    blobs
}

/// Shape filter and weighted centroid of one component.
fn measure(
    img: &GreyImage,
    label: &[u32],
    id: u32,
    pixels: &[(usize, usize)],
    t: f32,
) -> Option<Blob> {
    let w = img.width;
    let n = pixels.len() as f64;
    let (mut sx, mut sy) = (0.0, 0.0);
    let (mut x_min, mut x_max, mut y_min, mut y_max) = (usize::MAX, 0, usize::MAX, 0);
    for &(x, y) in pixels {
        sx += x as f64;
        sy += y as f64;
        x_min = x_min.min(x);
        x_max = x_max.max(x);
        y_min = y_min.min(y);
        y_max = y_max.max(y);
    }
    let (mx, my) = (sx / n, sy / n);
    let (mut cxx, mut cyy, mut cxy) = (0.0, 0.0, 0.0);
    for &(x, y) in pixels {
        let (dx, dy) = (x as f64 - mx, y as f64 - my);
        cxx += dx * dx;
        cyy += dy * dy;
        cxy += dx * dy;
    }
    let (cxx, cyy, cxy) = (cxx / n, cyy / n, cxy / n);
    let tr = cxx + cyy;
    let disc = ((cxx - cyy).powi(2) / 4.0 + cxy * cxy).sqrt();
    let (l1, l2) = (tr / 2.0 + disc, tr / 2.0 - disc);
    if l2 <= 0.0 {
        return None;
    }
    let elongation = (l1 / l2).sqrt();
    // A filled ellipse of semi-axes a, b has variances a^2/4, b^2/4 and
    // area pi a b: compare the pixel count with that area.
    let ellipse_area = std::f64::consts::PI * 4.0 * (l1 * l2).sqrt();
    let fill = n / ellipse_area;
    if elongation > 6.0 || !(0.8..=1.25).contains(&fill) {
        return None;
    }
    // Background level: mean of the light pixels of the grown box.
    let grow = 3usize;
    let xa = x_min.saturating_sub(grow);
    let ya = y_min.saturating_sub(grow);
    let xb = (x_max + grow).min(w - 1);
    let yb = (y_max + grow).min(img.height - 1);
    let (mut bg, mut nb) = (0.0, 0.0);
    for y in ya..=yb {
        for x in xa..=xb {
            let v = img.data[x + w * y];
            if v >= t && label[x + w * y] == 0 {
                bg += v as f64;
                nb += 1.0;
            }
        }
    }
    if nb == 0.0 {
        return None;
    }
    let bg = bg / nb;
    let (mut sw, mut swx, mut swy) = (0.0, 0.0, 0.0);
    for y in ya..=yb {
        for x in xa..=xb {
            let l = label[x + w * y];
            if l != 0 && l != id {
                continue;
            }
            let wgt = (bg - img.data[x + w * y] as f64).max(0.0);
            sw += wgt;
            swx += wgt * x as f64;
            swy += wgt * y as f64;
        }
    }
    if sw <= 0.0 {
        return None;
    }
    Some(Blob {
        centre_px: [swx / sw, swy / sw],
        area_px: n,
        elongation,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn disc_image(cx: f64, cy: f64, r: f64) -> GreyImage {
        let mut img = GreyImage::filled(64, 48, 0.9);
        let s = 8;
        for y in 0..48 {
            for x in 0..64 {
                let mut inside = 0;
                for j in 0..s {
                    for i in 0..s {
                        let u = x as f64 - 0.5 + (i as f64 + 0.5) / s as f64;
                        let v = y as f64 - 0.5 + (j as f64 + 0.5) / s as f64;
                        if (u - cx).powi(2) + (v - cy).powi(2) < r * r {
                            inside += 1;
                        }
                    }
                }
                img.data[x + 64 * y] = (0.9 - 0.8 * inside as f64 / (s * s) as f64) as f32;
            }
        }
        img
    }

    #[test]
    fn finds_a_disc_centre_to_a_hundredth_pixel() {
        let img = disc_image(30.37, 20.81, 6.0);
        let blobs = detect_blobs(&img);
        assert_eq!(blobs.len(), 1);
        let c = blobs[0].centre_px;
        assert!(
            (c[0] - 30.37).abs() < 0.01 && (c[1] - 20.81).abs() < 0.01,
            "{c:?}"
        );
    }

    #[test]
    fn ignores_lines_and_border_blobs() {
        let mut img = GreyImage::filled(64, 48, 0.9);
        for x in 5..60 {
            img.data[x + 64 * 10] = 0.1;
            img.data[x + 64 * 11] = 0.1;
        }
        for y in 0..8 {
            for x in 0..8 {
                img.data[x + 64 * y] = 0.1;
            }
        }
        assert!(detect_blobs(&img).is_empty());
    }
}
