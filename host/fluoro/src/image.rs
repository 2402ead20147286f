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
