//! Grey images for calibration: PNG input (8 or 16 bit grey, with or
//! without alpha), output of the synthetic renders, and the bilinear and
//! bicubic sampling the detector and the control-point refinement use.
//! Intensities are `f32` in `[0, 1]` (white = 1).

use std::fmt;
use std::path::Path;

/// A grey image, row major, `data[x + width * y]`.
#[derive(Debug, Clone, PartialEq)]
pub struct GreyImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

/// Why an image was refused.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum ImageError {
    /// The file could not be read or written.
    Io { path: String, reason: String },
    /// Not a valid PNG file.
    BadPng { path: String, reason: String },
    /// A PNG the calibration does not read (colour, palette, sub-byte depth).
    Unsupported { path: String, what: String },
}

impl fmt::Display for ImageError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ImageError::Io { path, reason } => write!(f, "{path}: {reason}"),
            ImageError::BadPng { path, reason } => {
                write!(
                    f,
                    "{path}: not a readable PNG ({reason}); re-export the image"
                )
            }
            ImageError::Unsupported { path, what } => write!(
                f,
                "{path}: {what} is not supported; export 8- or 16-bit greyscale PNG"
            ),
        }
    }
}

impl std::error::Error for ImageError {}

impl GreyImage {
    /// A uniform image.
    pub fn filled(width: usize, height: usize, value: f32) -> GreyImage {
        GreyImage {
            width,
            height,
            data: vec![value; width * height],
        }
    }

    /// Pixel value at integer coordinates, clamped to the border.
    #[inline]
    pub fn at(&self, x: isize, y: isize) -> f32 {
        let xc = x.clamp(0, self.width as isize - 1) as usize;
        let yc = y.clamp(0, self.height as isize - 1) as usize;
        self.data[xc + self.width * yc]
    }

    /// Reads a PNG file.
    pub fn load_png(path: impl AsRef<Path>) -> Result<GreyImage, ImageError> {
        let path = path.as_ref();
        let name = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|e| ImageError::Io {
            path: name.clone(),
            reason: e.to_string(),
        })?;
        Self::decode_png(&bytes, &name)
    }

    /// Decodes PNG bytes (`name` is for the messages).
    pub fn decode_png(bytes: &[u8], name: &str) -> Result<GreyImage, ImageError> {
        let bad = |e: png::DecodingError| ImageError::BadPng {
            path: name.to_string(),
            reason: e.to_string(),
        };
        let decoder = png::Decoder::new(bytes);
        let mut reader = decoder.read_info().map_err(bad)?;
        let info = reader.info();
        let (width, height) = (info.width as usize, info.height as usize);
        let (colour, depth) = (info.color_type, info.bit_depth);
        let channels = match colour {
            png::ColorType::Grayscale => 1,
            png::ColorType::GrayscaleAlpha => 2,
            other => {
                return Err(ImageError::Unsupported {
                    path: name.to_string(),
                    what: format!("colour type {other:?}"),
                })
            }
        };
        let bytes_per_sample = match depth {
            png::BitDepth::Eight => 1,
            png::BitDepth::Sixteen => 2,
            other => {
                return Err(ImageError::Unsupported {
                    path: name.to_string(),
                    what: format!("bit depth {other:?}"),
                })
            }
        };
        if width == 0 || height == 0 || width.saturating_mul(height) > 64 << 20 {
            return Err(ImageError::Unsupported {
                path: name.to_string(),
                what: format!("size {width}x{height}"),
            });
        }
        let mut buf = vec![0u8; reader.output_buffer_size()];
        let frame = reader.next_frame(&mut buf).map_err(bad)?;
        let line = frame.line_size;
        let mut data = Vec::with_capacity(width * height);
        for y in 0..height {
            let row = &buf[y * line..(y + 1) * line];
            for x in 0..width {
                let o = x * channels * bytes_per_sample;
                let v = if bytes_per_sample == 1 {
                    row[o] as f32 / 255.0
                } else {
                    u16::from_be_bytes([row[o], row[o + 1]]) as f32 / 65535.0
                };
                data.push(v);
            }
        }
        Ok(GreyImage {
            width,
            height,
            data,
        })
    }

    /// Writes an 8- or 16-bit grey PNG (values clamped to `[0, 1]`, rounded).
    pub fn save_png(&self, path: impl AsRef<Path>, sixteen_bit: bool) -> Result<(), ImageError> {
        let path = path.as_ref();
        let name = path.display().to_string();
        let io = |e: String| ImageError::Io {
            path: name.clone(),
            reason: e,
        };
        let file = std::fs::File::create(path).map_err(|e| io(e.to_string()))?;
        let mut enc = png::Encoder::new(
            std::io::BufWriter::new(file),
            self.width as u32,
            self.height as u32,
        );
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(if sixteen_bit {
            png::BitDepth::Sixteen
        } else {
            png::BitDepth::Eight
        });
        let mut writer = enc.write_header().map_err(|e| io(e.to_string()))?;
        let bytes: Vec<u8> = if sixteen_bit {
            self.data
                .iter()
                .flat_map(|v| ((v.clamp(0.0, 1.0) * 65535.0).round() as u16).to_be_bytes())
                .collect()
        } else {
            self.data
                .iter()
                .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
                .collect()
        };
        writer
            .write_image_data(&bytes)
            .map_err(|e| io(e.to_string()))?;
        writer.finish().map_err(|e| io(e.to_string()))
    }

    /// Bilinear sample at `(x, y)` (pixel centres at integers), border clamped.
    pub fn bilinear(&self, x: f64, y: f64) -> f64 {
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let (xi, yi) = (x0 as isize, y0 as isize);
        let p = |dx, dy| self.at(xi + dx, yi + dy) as f64;
        (1.0 - fy) * ((1.0 - fx) * p(0, 0) + fx * p(1, 0))
            + fy * ((1.0 - fx) * p(0, 1) + fx * p(1, 1))
    }

    /// Bicubic (Catmull-Rom) sample at `(x, y)`, border clamped: smooth
    /// enough for the Newton-Raphson correlation of the refinement.
    pub fn bicubic(&self, x: f64, y: f64) -> f64 {
        if !(x.is_finite() && y.is_finite()) {
            return 0.0;
        }
        let x = x.clamp(-2.0, self.width as f64 + 1.0);
        let y = y.clamp(-2.0, self.height as f64 + 1.0);
        let (x0, y0) = (x.floor(), y.floor());
        let (tx, ty) = (x - x0, y - y0);
        let (xi, yi) = (x0 as isize, y0 as isize);
        let wx = catmull_rom(tx);
        let wy = catmull_rom(ty);
        let mut acc = 0.0;
        for (j, wyj) in wy.iter().enumerate() {
            let mut row = 0.0;
            for (i, wxi) in wx.iter().enumerate() {
                row += wxi * self.at(xi + i as isize - 1, yi + j as isize - 1) as f64;
            }
            acc += wyj * row;
        }
        acc
    }
}

impl GreyImage {
    /// [`GreyImage::bicubic`] and its gradient `(d/dx, d/dy)`.
    pub fn bicubic_grad(&self, x: f64, y: f64) -> (f64, f64, f64) {
        if !(x.is_finite() && y.is_finite()) {
            return (0.0, 0.0, 0.0);
        }
        let x = x.clamp(-2.0, self.width as f64 + 1.0);
        let y = y.clamp(-2.0, self.height as f64 + 1.0);
        let (x0, y0) = (x.floor(), y.floor());
        let (tx, ty) = (x - x0, y - y0);
        let (xi, yi) = (x0 as isize, y0 as isize);
        let (wx, dwx) = (catmull_rom(tx), catmull_rom_d(tx));
        let (wy, dwy) = (catmull_rom(ty), catmull_rom_d(ty));
        let (mut v, mut gx, mut gy) = (0.0, 0.0, 0.0);
        for j in 0..4 {
            let (mut row, mut drow) = (0.0, 0.0);
            for i in 0..4 {
                let p = self.at(xi + i as isize - 1, yi + j as isize - 1) as f64;
                row += wx[i] * p;
                drow += dwx[i] * p;
            }
            v += wy[j] * row;
            gx += wy[j] * drow;
            gy += dwy[j] * row;
        }
        (v, gx, gy)
    }
}

/// Cubic B-spline interpolation of an image (Unser's prefilter, mirrored
/// borders): exact at the pixel centres, smooth (C2), and far closer to the
/// band-limited signal between them than Catmull-Rom on sharp, lightly
/// blurred edges; the control-point refinement reads the raw image with it.
#[derive(Debug, Clone)]
pub struct SplineImage {
    pub width: usize,
    pub height: usize,
    coef: Vec<f64>,
}

fn prefilter(line: &mut [f64]) {
    let n = line.len();
    if n < 2 {
        return;
    }
    let z = 3f64.sqrt() - 2.0;
    for v in line.iter_mut() {
        *v *= 6.0;
    }
    // Causal initialisation for the mirrored signal: exact for short lines,
    // truncated where z^k < 1e-14 for long ones.
    let sum = if n <= 28 {
        let z2n = z.powi(2 * n as i32 - 2);
        let (mut zk, mut acc) = (z, line[0] + z.powi(n as i32 - 1) * line[n - 1]);
        let iz = 1.0 / z;
        let mut z2 = z2n * iz;
        for v in line.iter().take(n - 1).skip(1) {
            acc += (zk + z2) * v;
            zk *= z;
            z2 *= iz;
        }
        acc / (1.0 - z2n)
    } else {
        let (mut acc, mut zk) = (line[0], z);
        for v in line.iter().take(28).skip(1) {
            acc += zk * v;
            zk *= z;
        }
        acc
    };
    line[0] = sum;
    for k in 1..n {
        line[k] += z * line[k - 1];
    }
    line[n - 1] = (z / (z * z - 1.0)) * (line[n - 1] + z * line[n - 2]);
    for k in (0..n - 1).rev() {
        line[k] = z * (line[k + 1] - line[k]);
    }
}

fn bspline(t: f64) -> [f64; 4] {
    let u = 1.0 - t;
    let t2 = t * t;
    let t3 = t2 * t;
    [
        u * u * u / 6.0,
        (3.0 * t3 - 6.0 * t2 + 4.0) / 6.0,
        (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) / 6.0,
        t3 / 6.0,
    ]
}

fn bspline_d(t: f64) -> [f64; 4] {
    let u = 1.0 - t;
    [
        -u * u / 2.0,
        (3.0 * t * t - 4.0 * t) / 2.0,
        (-3.0 * t * t + 2.0 * t + 1.0) / 2.0,
        t * t / 2.0,
    ]
}

impl SplineImage {
    /// The spline coefficients of an image.
    pub fn new(img: &GreyImage) -> SplineImage {
        let (w, h) = (img.width, img.height);
        let mut coef: Vec<f64> = img.data.iter().map(|&v| v as f64).collect();
        for y in 0..h {
            prefilter(&mut coef[y * w..(y + 1) * w]);
        }
        let mut col = vec![0.0; h];
        for x in 0..w {
            for y in 0..h {
                col[y] = coef[x + w * y];
            }
            prefilter(&mut col);
            for y in 0..h {
                coef[x + w * y] = col[y];
            }
        }
        SplineImage {
            width: w,
            height: h,
            coef,
        }
    }

    #[inline]
    fn c(&self, x: isize, y: isize) -> f64 {
        let mirror = |i: isize, n: usize| -> usize {
            let n = n as isize;
            if n == 1 {
                return 0;
            }
            let period = 2 * (n - 1);
            let m = i.rem_euclid(period);
            (if m < n { m } else { period - m }) as usize
        };
        self.coef[mirror(x, self.width) + self.width * mirror(y, self.height)]
    }

    /// Value and gradient `(d/dx, d/dy)` at `(x, y)` (pixel centres at integers).
    pub fn sample_grad(&self, x: f64, y: f64) -> (f64, f64, f64) {
        if !(x.is_finite() && y.is_finite()) {
            return (0.0, 0.0, 0.0);
        }
        let x = x.clamp(-1.0, self.width as f64);
        let y = y.clamp(-1.0, self.height as f64);
        let (x0, y0) = (x.floor(), y.floor());
        let (tx, ty) = (x - x0, y - y0);
        let (xi, yi) = (x0 as isize, y0 as isize);
        let (wx, dwx) = (bspline(tx), bspline_d(tx));
        let (wy, dwy) = (bspline(ty), bspline_d(ty));
        let (mut v, mut gx, mut gy) = (0.0, 0.0, 0.0);
        let interior =
            xi >= 1 && yi >= 1 && xi + 2 < self.width as isize && yi + 2 < self.height as isize;
        for j in 0..4 {
            let (mut row, mut drow) = (0.0, 0.0);
            for i in 0..4 {
                let p = if interior {
                    self.coef[(xi + i as isize - 1) as usize
                        + self.width * (yi + j as isize - 1) as usize]
                } else {
                    self.c(xi + i as isize - 1, yi + j as isize - 1)
                };
                row += wx[i] * p;
                drow += dwx[i] * p;
            }
            v += wy[j] * row;
            gx += wy[j] * drow;
            gy += dwy[j] * row;
        }
        (v, gx, gy)
    }
}

fn catmull_rom_d(t: f64) -> [f64; 4] {
    let t2 = t * t;
    [
        0.5 * (-3.0 * t2 + 4.0 * t - 1.0),
        0.5 * (9.0 * t2 - 10.0 * t),
        0.5 * (-9.0 * t2 + 8.0 * t + 1.0),
        0.5 * (3.0 * t2 - 2.0 * t),
    ]
}

fn catmull_rom(t: f64) -> [f64; 4] {
    let t2 = t * t;
    let t3 = t2 * t;
    [
        0.5 * (-t3 + 2.0 * t2 - t),
        0.5 * (3.0 * t3 - 5.0 * t2 + 2.0),
        0.5 * (-3.0 * t3 + 4.0 * t2 + t),
        0.5 * (t3 - t2),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trip_8_and_16_bit() {
        let mut img = GreyImage::filled(7, 5, 0.25);
        img.data[3 + 7 * 2] = 0.9;
        let dir = std::env::temp_dir().join(format!("navi-fluoro-img-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for sixteen in [false, true] {
            let p = dir.join(format!("t{sixteen}.png"));
            img.save_png(&p, sixteen).unwrap();
            let back = GreyImage::load_png(&p).unwrap();
            assert_eq!((back.width, back.height), (7, 5));
            let tol = if sixteen { 1e-4 } else { 3e-3 };
            for (a, b) in back.data.iter().zip(&img.data) {
                assert!((a - b).abs() < tol);
            }
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn bad_png_refused_with_name() {
        let e = GreyImage::decode_png(b"\x89PNG\r\n\x1a\nnot really", "view3.png").unwrap_err();
        assert!(matches!(e, ImageError::BadPng { .. }));
        assert!(e.to_string().contains("view3.png"));
        let e = GreyImage::decode_png(b"", "empty.png").unwrap_err();
        assert!(e.to_string().contains("empty.png"));
    }

    #[test]
    fn colour_png_refused() {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, 2, 2);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut w = enc.write_header().unwrap();
            w.write_image_data(&[0u8; 12]).unwrap();
        }
        let e = GreyImage::decode_png(&out, "rgb.png").unwrap_err();
        assert!(matches!(e, ImageError::Unsupported { .. }), "{e}");
    }

    #[test]
    fn spline_interpolates_pixels_and_ramps() {
        let mut img = GreyImage::filled(12, 9, 0.0);
        for y in 0..9 {
            for x in 0..12 {
                img.data[x + 12 * y] = ((x * 7 + y * 3) % 5) as f32 * 0.2;
            }
        }
        let sp = SplineImage::new(&img);
        for y in 0..9 {
            for x in 0..12 {
                let v = sp.sample_grad(x as f64, y as f64).0;
                assert!((v - img.data[x + 12 * y] as f64).abs() < 1e-6, "({x},{y})");
            }
        }
        // A ramp far from the (mirrored) borders.
        let mut ramp = GreyImage::filled(40, 30, 0.0);
        for y in 0..30 {
            for x in 0..40 {
                ramp.data[x + 40 * y] = 0.01 * x as f32 + 0.02 * y as f32;
            }
        }
        let sp = SplineImage::new(&ramp);
        let (v, gx, gy) = sp.sample_grad(20.3, 14.6);
        assert!((v - (0.01 * 20.3 + 0.02 * 14.6)).abs() < 1e-5);
        assert!((gx - 0.01).abs() < 1e-5 && (gy - 0.02).abs() < 1e-5);
    }

    #[test]
    fn interpolation_reproduces_linear_ramps() {
        let mut img = GreyImage::filled(10, 10, 0.0);
        for y in 0..10 {
            for x in 0..10 {
                img.data[x + 10 * y] = 0.05 * x as f32 + 0.02 * y as f32;
            }
        }
        for &(x, y) in &[(3.3, 4.7), (5.5, 2.25)] {
            let want = 0.05 * x + 0.02 * y;
            assert!((img.bilinear(x, y) - want).abs() < 1e-6);
            assert!((img.bicubic(x, y) - want).abs() < 1e-6);
            let (v, gx, gy) = img.bicubic_grad(x, y);
            assert!(
                (v - want).abs() < 1e-6 && (gx - 0.05).abs() < 1e-6 && (gy - 0.02).abs() < 1e-6
            );
        }
    }
}
