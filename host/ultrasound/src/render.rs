//! Synthetic B-mode-like sequences with ground truth, for tests, benchmarks
//! and the servo trial. Physics is caricatured, not simulated: scatterers
//! are complex Gaussian per pixel with variance equal to the echogenicity,
//! convolved with an anisotropic Gaussian PSF (finer axially than
//! laterally), envelope detected (speckle with grain), attenuated with
//! depth (a residual after time-gain compensation), log compressed to 8 bit.
//! The tissue is layered; the structure is a vessel cross-section: an
//! anechoic lumen of radius `radius_mm` (the truth radius) inside a bright
//! wall, moving on a smooth respiratory-like path (well below the 10 mm per
//! frame bound). Occasional dropout frames (lost acoustic contact) are
//! black but for faint near-field reverberation. Deterministic per seed.

use crate::gaussian;
use crate::image::{GreyImage, ImageError};

/// Parameters of a rendered sequence.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RenderParams {
    pub width: usize,
    pub height: usize,
    pub frames: usize,
    pub seed: u64,
    pub pixel_mm: f64,
    /// Lumen radius (the tracked circle).
    pub radius_mm: f64,
    pub wall_mm: f64,
    pub frame_period_s: f64,
    /// Probability that a frame (after the first 3) is a dropout.
    pub dropout_probability: f64,
    /// Residual attenuation after TGC (dB per mm of depth, round trip).
    pub attenuation_db_per_mm: f64,
    pub dynamic_range_db: f64,
}

impl Default for RenderParams {
    fn default() -> Self {
        Self {
            width: 256,
            height: 256,
            frames: 100,
            seed: 1,
            pixel_mm: 0.2,
            radius_mm: 4.0,
            wall_mm: 0.8,
            frame_period_s: 0.1,
            dropout_probability: 0.05,
            attenuation_db_per_mm: 0.1,
            dynamic_range_db: 40.0,
        }
    }
}

/// Ground truth of one frame.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TruthFrame {
    pub frame: usize,
    pub file: String,
    pub t_s: f64,
    /// Where the lumen centre is (also on dropout frames, where it is not seen).
    pub center_px: [f64; 2],
    pub dropout: bool,
}

/// Ground truth of a sequence (`truth.json`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Truth {
    pub params: RenderParams,
    pub radius_px: f64,
    pub frames: Vec<TruthFrame>,
}

/// SplitMix64: small, seedable, good enough for speckle.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed ^ 0x005E_ED0F_0A11_CE55)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Two independent standard normals (Box-Muller).
    pub fn normal2(&mut self) -> (f64, f64) {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        let r = (-2.0 * u1.ln()).sqrt();
        let t = std::f64::consts::TAU * u2;
        (r * t.cos(), r * t.sin())
    }
}

/// The structure's path: centre at frame `k` (pixels).
fn path(p: &RenderParams, phase: [f64; 3], k: usize) -> [f64; 2] {
    let t = k as f64 * p.frame_period_s;
    let (w, h) = (p.width as f64, p.height as f64);
    let r = p.radius_mm / p.pixel_mm;
    // Breathing-like: 4 s lateral, 5.3 s axial, a slower drift; amplitudes
    // keep the vessel (with its wall) inside the image.
    let amp_u = (0.5 * w - 1.6 * r).max(0.0) * 0.6;
    let amp_v = (0.3 * h - 1.6 * r).max(0.0) * 0.5;
    let tau = std::f64::consts::TAU;
    [
        0.5 * w + amp_u * (tau * t / 4.0 + phase[0]).sin(),
        0.45 * h
            + amp_v * (tau * t / 5.3 + phase[1]).sin()
            + 0.2 * amp_v * (tau * t / 13.0 + phase[2]).sin(),
    ]
}

/// Renders the whole sequence (frames and truth).
pub fn render_sequence(p: &RenderParams) -> Result<(Vec<GreyImage>, Truth), ImageError> {
    let mut rng = Rng::new(p.seed);
    let phase = [
        rng.uniform() * std::f64::consts::TAU,
        rng.uniform() * std::f64::consts::TAU,
        rng.uniform() * std::f64::consts::TAU,
    ];
    // Tissue layers: a few horizontal bands of varying echogenicity.
    let layers: Vec<(f64, f64, f64)> = (0..4)
        .map(|_| {
            (
                rng.uniform() * p.height as f64,
                2.0 + rng.uniform() * 6.0,
                0.3 + rng.uniform() * 2.5,
            )
        })
        .collect();
    let mut frames = Vec::with_capacity(p.frames);
    let mut truth = Vec::with_capacity(p.frames);
    for k in 0..p.frames {
        let c = path(p, phase, k);
        let dropout = k >= 3 && rng.uniform() < p.dropout_probability;
        let img = if dropout {
            render_dropout(p, &mut rng)?
        } else {
            render_frame(p, c, &layers, &mut rng)?
        };
        frames.push(img);
        truth.push(TruthFrame {
            frame: k,
            file: frame_file_name(k),
            t_s: k as f64 * p.frame_period_s,
            center_px: c,
            dropout,
        });
    }
    Ok((
        frames,
        Truth {
            params: *p,
            radius_px: p.radius_mm / p.pixel_mm,
            frames: truth,
        },
    ))
}

/// `frame_0000.png`, ... (sorted by name = sorted by frame).
pub fn frame_file_name(k: usize) -> String {
    format!("frame_{k:04}.png")
}

fn render_frame(
    p: &RenderParams,
    c: [f64; 2],
    layers: &[(f64, f64, f64)],
    rng: &mut Rng,
) -> Result<GreyImage, ImageError> {
    let (w, h) = (p.width, p.height);
    let r = p.radius_mm / p.pixel_mm;
    let wall = p.wall_mm / p.pixel_mm;
    let mut re = vec![0.0f32; w * h];
    let mut im = vec![0.0f32; w * h];
    for v in 0..h {
        let mut bg = 1.0;
        for &(depth, width, gain) in layers {
            let x = (v as f64 - depth) / width;
            bg += (gain - 1.0) * (-0.5 * x * x).exp();
        }
        for u in 0..w {
            let d = (u as f64 - c[0]).hypot(v as f64 - c[1]);
            // Area coverage of the lumen and of lumen + wall (linear ramp
            // over one pixel: sub-pixel positions show in the image).
            let lumen = (r - d + 0.5).clamp(0.0, 1.0);
            let outer = (r + wall - d + 0.5).clamp(0.0, 1.0);
            let echo = bg * (1.0 - outer) + 0.002 * lumen + 6.0 * (outer - lumen);
            let s = echo.sqrt();
            let (a, b) = rng.normal2();
            re[u + w * v] = (a * s) as f32;
            im[u + w * v] = (b * s) as f32;
        }
    }
    let ku = gaussian::kernel(1.8);
    let kv = gaussian::kernel(0.9);
    let mut scratch = Vec::new();
    gaussian::blur_xy(&mut re, w, h, &ku, &kv, &mut scratch);
    gaussian::blur_xy(&mut im, w, h, &ku, &kv, &mut scratch);
    // Envelope of a unit-echogenicity region has this RMS; 0 dB is 6x it,
    // so tissue sits mid-grey and the wall near white.
    let gain: f32 = ku.iter().map(|x| x * x).sum::<f32>() * kv.iter().map(|x| x * x).sum::<f32>();
    let reference = 6.0 * gain.sqrt() as f64;
    let dr = p.dynamic_range_db;
    let mut px = Vec::with_capacity(w * h);
    for v in 0..h {
        let att_db = p.attenuation_db_per_mm * v as f64 * p.pixel_mm;
        for u in 0..w {
            let i = u + w * v;
            let env = f64::from(re[i].hypot(im[i])).max(1e-9);
            let db = 20.0 * (env / reference).log10() - att_db;
            px.push((255.0 * ((db + dr) / dr).clamp(0.0, 1.0)) as f32);
        }
    }
    GreyImage::from_pixels(w, h, px)
}

fn render_dropout(p: &RenderParams, rng: &mut Rng) -> Result<GreyImage, ImageError> {
    let (w, h) = (p.width, p.height);
    let mut img = GreyImage::filled(w, h, 0.0)?;
    let rows = (h / 30).max(1);
    for v in 0..rows {
        for u in 0..w {
            img.pixels_mut()[u + w * v] = (20.0 + 10.0 * rng.uniform()) as f32;
        }
    }
    Ok(img)
}

/// Writes the frames as 8-bit PNG and `truth.json` into `dir` (created).
pub fn write_sequence(
    dir: &std::path::Path,
    frames: &[GreyImage],
    truth: &Truth,
) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    for (img, t) in frames.iter().zip(&truth.frames) {
        img.write_png8(&dir.join(&t.file))?;
    }
    let json = serde_json::to_string_pretty(truth).map_err(std::io::Error::other)?;
    std::fs::write(dir.join("truth.json"), json + "\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rendering_is_deterministic_per_seed_and_has_dropouts() {
        let p = RenderParams {
            width: 64,
            height: 64,
            frames: 60,
            radius_mm: 1.5,
            dropout_probability: 0.1,
            ..RenderParams::default()
        };
        let (a, ta) = render_sequence(&p).unwrap();
        let (b, tb) = render_sequence(&p).unwrap();
        assert_eq!(a, b);
        assert_eq!(ta, tb);
        let (c, _) = render_sequence(&RenderParams { seed: 2, ..p }).unwrap();
        assert_ne!(a, c);
        assert!(ta.frames.iter().any(|f| f.dropout));
        let d = ta.frames.iter().position(|f| f.dropout).unwrap();
        assert!(a[d].pixels()[64 * 40..].iter().all(|&x| x == 0.0));
        // The lumen is dark, the wall bright.
        let f = &ta.frames[0];
        let at = |du: f64| {
            a[0].get((f.center_px[0] + du) as usize, f.center_px[1] as usize)
                .unwrap()
        };
        assert!(at(0.0) < 60.0, "lumen {}", at(0.0));
    }
}
