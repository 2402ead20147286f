//! Separable Gaussian smoothing (eq. 2.27) with replicated borders: used on
//! the thresholded image (sigma 1, before differentiation, which amplifies
//! noise) and on the Hough accumulator (sigma 1, so the peak is the centre of
//! the vote cloud rather than one lucky cell).

/// Normalised kernel of half-width `ceil(3 sigma)` (at least 1).
pub fn kernel(sigma: f32) -> Vec<f32> {
    let sigma = sigma.max(1e-3);
    let r = (3.0 * sigma).ceil().max(1.0) as usize;
    let mut k: Vec<f32> = (0..=2 * r)
        .map(|i| {
            let x = i as f32 - r as f32;
            (-x * x / (2.0 * sigma * sigma)).exp()
        })
        .collect();
    let s: f32 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= s);
    k
}

/// Smooths `img` (`w` x `h`, row-major) in place; `scratch` is reused
/// between calls to avoid allocating per frame.
pub fn blur(img: &mut [f32], w: usize, h: usize, kernel: &[f32], scratch: &mut Vec<f32>) {
    blur_xy(img, w, h, kernel, kernel, scratch);
}

/// [`blur`] with one kernel along `u` (`kernel_u`) and another along `v`.
pub fn blur_xy(
    img: &mut [f32],
    w: usize,
    h: usize,
    kernel_u: &[f32],
    kernel_v: &[f32],
    scratch: &mut Vec<f32>,
) {
    debug_assert_eq!(img.len(), w * h);
    let (kernel, r) = (kernel_u, kernel_u.len() / 2);
    scratch.clear();
    scratch.resize(w * h, 0.0);
    // Horizontal pass img -> scratch.
    for v in 0..h {
        let row = &img[v * w..(v + 1) * w];
        let out = &mut scratch[v * w..(v + 1) * w];
        convolve_line(row, out, kernel, r);
    }
    // Vertical pass scratch -> img, row by row so the inner loop runs along
    // contiguous memory (a column walk would miss the cache every tap).
    let (kernel, r) = (kernel_v, kernel_v.len() / 2);
    for v in 0..h {
        let out = &mut img[v * w..(v + 1) * w];
        out.iter_mut().for_each(|x| *x = 0.0);
        for (j, &kj) in kernel.iter().enumerate() {
            let src_v = (v + j).saturating_sub(r).min(h - 1);
            let src = &scratch[src_v * w..(src_v + 1) * w];
            for (o, &s) in out.iter_mut().zip(src) {
                *o += kj * s;
            }
        }
    }
}

fn convolve_line(src: &[f32], out: &mut [f32], kernel: &[f32], r: usize) {
    let n = src.len();
    let at = |i: isize| src[i.clamp(0, n as isize - 1) as usize];
    for (x, o) in out.iter_mut().enumerate() {
        *o = if x >= r && x + r < n {
            // Interior: no clamping.
            src[x - r..=x + r]
                .iter()
                .zip(kernel)
                .map(|(a, b)| a * b)
                .sum()
        } else {
            kernel
                .iter()
                .enumerate()
                .map(|(j, &kj)| kj * at(x as isize + j as isize - r as isize))
                .sum()
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernel_is_normalised_and_symmetric() {
        let k = kernel(1.0);
        assert_eq!(k.len(), 7);
        assert!((k.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!((k[0] - k[6]).abs() < 1e-9 && k[3] > k[2]);
    }

    #[test]
    fn blur_keeps_constants_and_spreads_an_impulse() {
        let k = kernel(1.0);
        let mut s = Vec::new();
        let mut flat = vec![5.0f32; 20 * 10];
        blur(&mut flat, 20, 10, &k, &mut s);
        assert!(flat.iter().all(|&p| (p - 5.0).abs() < 1e-5));
        let mut imp = vec![0.0f32; 15 * 15];
        imp[7 + 15 * 7] = 1.0;
        blur(&mut imp, 15, 15, &k, &mut s);
        assert!((imp.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        assert!((imp[7 + 15 * 7] - k[3] * k[3]).abs() < 1e-6);
        assert!((imp[8 + 15 * 7] - imp[7 + 15 * 8]).abs() < 1e-7);
    }
}
