//! Gradient (eq. 2.28) by central differences of the smoothed image: the
//! magnitude is the edge strength, the direction tells the Hough transform
//! along which line the circle centre lies (gradient-directed voting).

/// Per-pixel gradient components and magnitude (borders are zero).
#[derive(Debug, Default, Clone)]
pub struct Gradient {
    pub gx: Vec<f32>,
    pub gy: Vec<f32>,
    pub mag: Vec<f32>,
}

impl Gradient {
    /// Computes the gradient of `img` (`w` x `h`) into `self` (buffers reused).
    pub fn compute(&mut self, img: &[f32], w: usize, h: usize) {
        for b in [&mut self.gx, &mut self.gy, &mut self.mag] {
            b.clear();
            b.resize(w * h, 0.0);
        }
        if w < 3 || h < 3 {
            return;
        }
        for v in 1..h - 1 {
            let row = v * w;
            for u in 1..w - 1 {
                let i = row + u;
                let gx = 0.5 * (img[i + 1] - img[i - 1]);
                let gy = 0.5 * (img[i + w] - img[i - w]);
                self.gx[i] = gx;
                self.gy[i] = gy;
                self.mag[i] = (gx * gx + gy * gy).sqrt();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ramp_has_its_slope_as_gradient() {
        let (w, h) = (6, 5);
        let img: Vec<f32> = (0..w * h).map(|i| 3.0 * (i % w) as f32).collect();
        let mut g = Gradient::default();
        g.compute(&img, w, h);
        let i = 2 + w * 2;
        assert_eq!((g.gx[i], g.gy[i], g.mag[i]), (3.0, 0.0, 3.0));
        assert_eq!(g.mag[0], 0.0);
    }
}
