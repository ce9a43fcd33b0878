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
}
