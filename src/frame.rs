//! The product's own image type.
//!
//! A [`Frame`] is a row-major image of 1, 3 or 4 channels (grey, BGR, BGRA as OpenCV delivers them),
//! 8 or 16 bits per sample. Everything outside the OpenCV wrapper speaks `Frame`.
//!
//! Pixel-centre convention (used everywhere in the product): the pixel in column `c`, row `r` has its
//! centre at image coordinates `(x, y) = (c, r)` in pixels and covers `[c − ½, c + ½) × [r − ½, r + ½)`;
//! `x` grows to the right, `y` grows downwards. This is OpenCV's convention for contour and Hough
//! coordinates, so its results need no shift.

use thiserror::Error;

/// Sample storage of a [`Frame`].
#[derive(Clone, Debug, PartialEq)]
pub enum FrameData {
    U8(Vec<u8>),
    U16(Vec<u16>),
}

#[derive(Debug, Error, PartialEq)]
pub enum FrameError {
    #[error("frame buffer holds {got} samples, {width}×{height}×{channels} needs {expected}")]
    SizeMismatch { width: usize, height: usize, channels: usize, expected: usize, got: usize },
    #[error("unsupported channel count {0} (1, 3 or 4 are supported)")]
    Channels(usize),
}

/// An image as captured or loaded: dimensions, channel count and samples.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    width: usize,
    height: usize,
    channels: usize,
    data: FrameData,
}

impl Frame {
    pub fn new(width: usize, height: usize, channels: usize, data: FrameData) -> Result<Self, FrameError> {
        if !matches!(channels, 1 | 3 | 4) {
            return Err(FrameError::Channels(channels));
        }
        let expected = width * height * channels;
        let got = match &data {
            FrameData::U8(v) => v.len(),
            FrameData::U16(v) => v.len(),
        };
        if got != expected {
            return Err(FrameError::SizeMismatch { width, height, channels, expected, got });
        }
        Ok(Self { width, height, channels, data })
    }

    /// An 8-bit single-channel frame.
    pub fn gray8(width: usize, height: usize, data: Vec<u8>) -> Result<Self, FrameError> {
        Self::new(width, height, 1, FrameData::U8(data))
    }

    pub fn width(&self) -> usize {
        self.width
    }
    pub fn height(&self) -> usize {
        self.height
    }
    pub fn channels(&self) -> usize {
        self.channels
    }
    pub fn data(&self) -> &FrameData {
        &self.data
    }

    /// The samples, giving the frame up (to reuse its buffer).
    pub fn into_data(self) -> FrameData {
        self.data
    }
    pub fn bit_depth(&self) -> u32 {
        match self.data {
            FrameData::U8(_) => 8,
            FrameData::U16(_) => 16,
        }
    }

    /// The 8-bit grey samples when the frame is 8-bit single-channel.
    pub fn as_gray8(&self) -> Option<&[u8]> {
        match &self.data {
            FrameData::U8(v) if self.channels == 1 => Some(v),
            _ => None,
        }
    }

    /// Grey value at a pixel scaled to 0‥255 (colour frames use the BGR luma weights).
    pub fn gray_at(&self, col: usize, row: usize) -> f32 {
        let i = (row * self.width + col) * self.channels;
        let sample = |k: usize| match &self.data {
            FrameData::U8(v) => v[i + k] as f32,
            FrameData::U16(v) => v[i + k] as f32 * (255.0 / 65535.0),
        };
        if self.channels == 1 {
            sample(0)
        } else {
            0.114 * sample(0) + 0.587 * sample(1) + 0.299 * sample(2)
        }
    }
}

/// A small 8-bit grey copy of a frame for display: every `step`-th pixel of every `step`-th row.
#[derive(Clone, Debug, PartialEq)]
pub struct Preview {
    pub width: usize,
    pub height: usize,
    /// Frame pixels per preview pixel.
    pub step: usize,
    pub pixels: Vec<u8>,
}

impl Frame {
    /// A preview whose longer side is at most `max_side` pixels.
    pub fn preview(&self, max_side: usize) -> Preview {
        let step = self.width.max(self.height).div_ceil(max_side.max(1)).max(1);
        let (w, h) = (self.width.div_ceil(step), self.height.div_ceil(step));
        let mut pixels = Vec::with_capacity(w * h);
        for r in 0..h {
            for c in 0..w {
                pixels.push(self.gray_at(c * step, r * step).round().clamp(0.0, 255.0) as u8);
            }
        }
        Preview { width: w, height: h, step, pixels }
    }

    /// An 8-bit grey crop `[x0, x0 + w) × [y0, y0 + h)`, clipped to the frame (for magnifiers).
    pub fn crop_gray8(&self, x0: usize, y0: usize, w: usize, h: usize) -> Preview {
        let (x1, y1) = ((x0 + w).min(self.width), (y0 + h).min(self.height));
        let (x0, y0) = (x0.min(x1), y0.min(y1));
        let mut pixels = Vec::with_capacity((x1 - x0) * (y1 - y0));
        for r in y0..y1 {
            for c in x0..x1 {
                pixels.push(self.gray_at(c, r).round().clamp(0.0, 255.0) as u8);
            }
        }
        Preview { width: x1 - x0, height: y1 - y0, step: 1, pixels }
    }
}

/// Why a frame could not be written.
#[derive(Debug, Error)]
pub enum WriteError {
    #[error("{0}")]
    Io(#[from] std::io::Error),
    #[error("{0}")]
    Encode(String),
}

/// Writes an 8-bit grey frame as PNG (fast compression) or, with a quality, JPEG.
pub fn write_image(frame: &Frame, path: &std::path::Path, jpeg_quality: Option<u8>) -> Result<(), WriteError> {
    use image::codecs::jpeg::JpegEncoder;
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    use image::{ExtendedColorType, ImageEncoder};
    let enc_err = |e: image::ImageError| WriteError::Encode(e.to_string());
    let pixels = frame.as_gray8().ok_or_else(|| WriteError::Encode("only 8-bit grey frames are written".into()))?;
    let w = std::io::BufWriter::new(std::fs::File::create(path)?);
    let (width, height) = (frame.width() as u32, frame.height() as u32);
    match jpeg_quality {
        Some(q) => JpegEncoder::new_with_quality(w, q.clamp(1, 100))
            .write_image(pixels, width, height, ExtendedColorType::L8)
            .map_err(enc_err),
        None => PngEncoder::new_with_quality(w, CompressionType::Fast, FilterType::Sub)
            .write_image(pixels, width, height, ExtendedColorType::L8)
            .map_err(enc_err),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_wrong_sizes() {
        assert!(matches!(Frame::gray8(4, 4, vec![0; 15]), Err(FrameError::SizeMismatch { expected: 16, got: 15, .. })));
        assert!(Frame::new(2, 2, 2, FrameData::U8(vec![0; 8])).is_err());
        let f = Frame::new(2, 1, 3, FrameData::U16(vec![0, 0, 65535, 0, 0, 0])).unwrap();
        assert!((f.gray_at(0, 0) - 0.299 * 255.0).abs() < 1e-3);
    }

    #[test]
    fn previews_and_crops() {
        let f = Frame::gray8(10, 4, (0..40).collect()).unwrap();
        let p = f.preview(5);
        assert_eq!((p.width, p.height, p.step), (5, 2, 2));
        assert_eq!(p.pixels, [0, 2, 4, 6, 8, 20, 22, 24, 26, 28]);
        let c = f.crop_gray8(8, 2, 5, 5);
        assert_eq!((c.width, c.height), (2, 2));
        assert_eq!(c.pixels, [28, 29, 38, 39]);
    }
}
