//! Grey images: the one pixel container of the pipeline (row-major `f32`
//! on the 8-bit scale, `u` = column = lateral, `v` = row = depth), PNG in
//! (8 or 16 bit; 16-bit values are scaled by 1/257 so every stage sees the
//! 0..255 scale the thesis's thresholds are written for) and 8-bit PNG out.

use std::fmt;
use std::path::Path;

/// Largest accepted side (pixels): bounds the memory a hostile PNG header
/// can make us allocate.
pub const MAX_SIDE_PX: usize = 8192;

/// A grey image, pixel `(u, v)` at `pixels[u + width * v]`.
#[derive(Debug, Clone, PartialEq)]
pub struct GreyImage {
    width: usize,
    height: usize,
    pixels: Vec<f32>,
}

/// Why an image was refused.
#[derive(Debug)]
#[non_exhaustive]
pub enum ImageError {
    /// The file could not be read.
    Io {
        path: String,
        source: std::io::Error,
    },
    /// The bytes are not a PNG the decoder accepts (truncated, bad CRC, not PNG).
    BadPng { reason: String },
    /// Zero width or height, or a side above [`MAX_SIDE_PX`].
    BadSize { width: usize, height: usize },
    /// Pixel count does not match width x height.
    LengthMismatch { expected: usize, got: usize },
}

impl fmt::Display for ImageError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Io { path, source } => write!(f, "cannot read {path}: {source}"),
            Self::BadPng { reason } => write!(
                f,
                "not a usable PNG ({reason}): give 8- or 16-bit grey (or RGB) PNG frames"
            ),
            Self::BadSize { width, height } => write!(
                f,
                "image size {width}x{height} refused: each side must be 1..={MAX_SIDE_PX} px"
            ),
            Self::LengthMismatch { expected, got } => {
                write!(f, "{got} pixels given for an image of {expected}")
            }
        }
    }
}

impl std::error::Error for ImageError {}

fn check_size(width: usize, height: usize) -> Result<(), ImageError> {
    if width == 0 || height == 0 || width > MAX_SIDE_PX || height > MAX_SIDE_PX {
        return Err(ImageError::BadSize { width, height });
    }
    Ok(())
}

impl GreyImage {
    /// An image of `width` x `height` filled with `value`.
    pub fn filled(width: usize, height: usize, value: f32) -> Result<Self, ImageError> {
        check_size(width, height)?;
        Ok(Self {
            width,
            height,
            pixels: vec![value; width * height],
        })
    }

    /// Wraps row-major pixels.
    pub fn from_pixels(width: usize, height: usize, pixels: Vec<f32>) -> Result<Self, ImageError> {
        check_size(width, height)?;
        if pixels.len() != width * height {
            return Err(ImageError::LengthMismatch {
                expected: width * height,
                got: pixels.len(),
            });
        }
        Ok(Self {
            width,
            height,
            pixels,
        })
    }

    pub fn width(&self) -> usize {
        self.width
    }
    pub fn height(&self) -> usize {
        self.height
    }
    pub fn pixels(&self) -> &[f32] {
        &self.pixels
    }
    pub fn pixels_mut(&mut self) -> &mut [f32] {
        &mut self.pixels
    }
    /// Pixel `(u, v)`; `None` outside.
    pub fn get(&self, u: usize, v: usize) -> Option<f32> {
        (u < self.width && v < self.height).then(|| self.pixels[u + self.width * v])
    }

    /// Decodes a PNG (grey, grey+alpha, RGB, RGBA, palette; 1..16 bit).
    /// Colour is reduced to Rec. 601 luma, alpha is dropped.
    pub fn decode_png(bytes: &[u8]) -> Result<Self, ImageError> {
        let bad = |e: png::DecodingError| ImageError::BadPng {
            reason: e.to_string(),
        };
        let mut decoder = png::Decoder::new(bytes);
        // Palette and low bit depths expanded to 8 bit; 16 bit kept.
        decoder.set_transformations(png::Transformations::EXPAND);
        let mut reader = decoder.read_info().map_err(bad)?;
        let (w, h) = {
            let info = reader.info();
            (info.width as usize, info.height as usize)
        };
        check_size(w, h)?;
        let mut buf = vec![0u8; reader.output_buffer_size()];
        let frame = reader.next_frame(&mut buf).map_err(bad)?;
        let (color, depth) = (frame.color_type, frame.bit_depth);
        let bytes = &buf[..frame.buffer_size()];
        let channels = match color {
            png::ColorType::Grayscale => 1,
            png::ColorType::GrayscaleAlpha => 2,
            png::ColorType::Rgb => 3,
            png::ColorType::Rgba => 4,
            png::ColorType::Indexed => {
                return Err(ImageError::BadPng {
                    reason: "palette not expanded".into(),
                })
            }
        };
        let sample: Box<dyn Fn(usize) -> f32> = match depth {
            png::BitDepth::Sixteen => Box::new(|i: usize| {
                f32::from(u16::from_be_bytes([bytes[2 * i], bytes[2 * i + 1]])) / 257.0
            }),
            png::BitDepth::Eight => Box::new(|i: usize| f32::from(bytes[i])),
            other => {
                return Err(ImageError::BadPng {
                    reason: format!("bit depth {other:?} after expansion"),
                })
            }
        };
        let needed = w
            * h
            * channels
            * if depth == png::BitDepth::Sixteen {
                2
            } else {
                1
            };
        if bytes.len() < needed {
            return Err(ImageError::BadPng {
                reason: format!("{} bytes of pixel data, {needed} needed", bytes.len()),
            });
        }
        let mut pixels = Vec::with_capacity(w * h);
        for p in 0..w * h {
            let s = p * channels;
            let value = if channels >= 3 {
                0.299 * sample(s) + 0.587 * sample(s + 1) + 0.114 * sample(s + 2)
            } else {
                sample(s)
            };
            pixels.push(value);
        }
        Self::from_pixels(w, h, pixels)
    }

    /// Reads and decodes a PNG file.
    pub fn read_png(path: &Path) -> Result<Self, ImageError> {
        let bytes = std::fs::read(path).map_err(|source| ImageError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::decode_png(&bytes)
    }

    /// Encodes as an 8-bit grey PNG (values rounded and clamped to 0..=255).
    pub fn encode_png8(&self) -> Vec<u8> {
        let data: Vec<u8> = self
            .pixels
            .iter()
            .map(|&p| p.round().clamp(0.0, 255.0) as u8)
            .collect();
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, self.width as u32, self.height as u32);
            enc.set_color(png::ColorType::Grayscale);
            enc.set_depth(png::BitDepth::Eight);
            // Writing into a Vec with a valid header cannot fail; the sizes
            // were checked at construction.
            let mut w = enc.write_header().expect("PNG header into a Vec");
            w.write_image_data(&data).expect("PNG data into a Vec");
        }
        out
    }

    /// Writes [`Self::encode_png8`] to `path`.
    pub fn write_png8(&self, path: &Path) -> std::io::Result<()> {
        std::fs::write(path, self.encode_png8())
    }
}

/// An axis-aligned pixel rectangle (`u0`, `v0` inclusive corner).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct Rect {
    pub u0: usize,
    pub v0: usize,
    pub width: usize,
    pub height: usize,
}

impl Rect {
    /// The whole image.
    pub fn full(width: usize, height: usize) -> Self {
        Self {
            u0: 0,
            v0: 0,
            width,
            height,
        }
    }

    /// A square of side `side_px` centred on `(u, v)`, clipped to a
    /// `width` x `height` image (never empty when the centre is inside).
    pub fn around(u: f64, v: f64, side_px: f64, width: usize, height: usize) -> Self {
        let half = (side_px / 2.0).max(1.0);
        let lo = |c: f64, n: usize| (c - half).floor().clamp(0.0, n as f64 - 1.0) as usize;
        let hi = |c: f64, n: usize| ((c + half).ceil().clamp(1.0, n as f64)) as usize;
        let (u0, u1) = (lo(u, width), hi(u, width));
        let (v0, v1) = (lo(v, height), hi(v, height));
        Self {
            u0,
            v0,
            width: u1.saturating_sub(u0).max(1),
            height: v1.saturating_sub(v0).max(1),
        }
        .clip(width, height)
    }

    /// This rectangle clipped to a `width` x `height` image.
    pub fn clip(self, width: usize, height: usize) -> Self {
        let u0 = self.u0.min(width.saturating_sub(1));
        let v0 = self.v0.min(height.saturating_sub(1));
        Self {
            u0,
            v0,
            width: self.width.min(width - u0),
            height: self.height.min(height - v0),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png8_round_trip() {
        let img = GreyImage::from_pixels(3, 2, vec![0.0, 10.0, 255.0, 1.0, 2.0, 3.0]).unwrap();
        let back = GreyImage::decode_png(&img.encode_png8()).unwrap();
        assert_eq!(back, img);
    }

    #[test]
    fn png16_is_scaled_to_8_bit_range() {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, 2, 1);
            enc.set_color(png::ColorType::Grayscale);
            enc.set_depth(png::BitDepth::Sixteen);
            let mut w = enc.write_header().unwrap();
            w.write_image_data(&[0xff, 0xff, 0x01, 0x01]).unwrap();
        }
        let img = GreyImage::decode_png(&out).unwrap();
        assert_eq!(img.pixels(), &[255.0, 1.0]);
    }

    #[test]
    fn bad_png_is_refused_with_a_reason() {
        let err = GreyImage::decode_png(b"not a png at all").unwrap_err();
        assert!(matches!(err, ImageError::BadPng { .. }), "{err}");
        assert!(err.to_string().contains("PNG"), "{err}");
        let good = GreyImage::filled(8, 8, 7.0).unwrap().encode_png8();
        let truncated = GreyImage::decode_png(&good[..good.len() - 20]).unwrap_err();
        assert!(
            matches!(truncated, ImageError::BadPng { .. }),
            "{truncated}"
        );
    }

    #[test]
    fn rect_around_is_clipped() {
        let r = Rect::around(2.0, 50.0, 20.0, 30, 55);
        assert_eq!((r.u0, r.v0), (0, 40));
        assert_eq!((r.width, r.height), (12, 15));
    }
}
