//! Image files and camera frames decoded to grey [`Frame`]s for the analysis, without OpenCV's
//! generic `imread`.
//!
//! The analysis needs one grey channel (8 or 16 bit). Decoding straight to it is where a batch spends
//! most of its time, so each format takes its fastest route:
//!
//! - **PNG** with the `png` crate, row by row into the grey buffer (colour rows converted as they
//!   arrive, with OpenCV's fixed-point BGR→grey weights). On the standard 8-megapixel faces this is
//!   about four times faster than OpenCV's libpng path, for files written by either encoder.
//! - **JPEG** with libjpeg-turbo's TurboJPEG 3 API, to the luma plane directly (`TJPF_GRAY`: a colour
//!   JPEG's chroma is never upsampled or converted). This is the same library OpenCV uses, minus the
//!   colour conversion and the copies.
//! - anything else (TIFF, BMP, …) through OpenCV ([`crate::analysis::cv::imdecode`] of the bytes read).
//!
//! Decoding only a region was measured and rejected for JPEG: on the standard faces (quality 95,
//! sensor noise) a 1/8-scaled decode still costs two thirds of a full one (the entropy decoding of
//! every block dominates and no scaling avoids it), and a cropped full-resolution decode must
//! entropy-decode every row above the region too; the two together cost more than one full decode
//! (`cargo bench --bench decode`). For PNG every row must be inflated and unfiltered to reach the
//! next, and the face is found on the whole frame, so nothing can be skipped either.

use crate::frame::{Frame, FrameData};
use std::path::Path;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum CodecError {
    #[error("cannot read {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("cannot read {path}: {message}")]
    Corrupt { path: String, message: String },
    #[error("cannot read {path}: {message}")]
    Unsupported { path: String, message: String },
    #[error("{0}")]
    Cv(#[from] crate::analysis::cv::CvError),
}

/// The formats recognised by their first bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    Png,
    Jpeg,
    Other,
}

impl Format {
    pub fn sniff(bytes: &[u8]) -> Self {
        if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
            Format::Png
        } else if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
            Format::Jpeg
        } else {
            Format::Other
        }
    }
}

/// Reads an image file as one grey channel (8-bit, or 16-bit for 16-bit PNG and other deep
/// formats).
pub fn read_gray(path: &Path) -> Result<Frame, CodecError> {
    use std::io::Read;
    let name = path.display().to_string();
    let io = |source| CodecError::Io { path: name.clone(), source };
    let mut bytes = FILE_BUFFER.with(|b| std::mem::take(&mut *b.borrow_mut()));
    bytes.clear();
    std::fs::File::open(path).and_then(|mut f| f.read_to_end(&mut bytes)).map_err(io)?;
    let result = match Format::sniff(&bytes) {
        Format::Png => decode_png_gray(&bytes, &name),
        Format::Jpeg => decode_jpeg_gray(&bytes, &name),
        // The bytes are in memory already: OpenCV decodes them there instead of reading the file again.
        Format::Other => {
            crate::analysis::cv::imdecode(&bytes, &name).map(|f| gray_of_frame(&f)).map_err(CodecError::from)
        }
    };
    FILE_BUFFER.with(|b| *b.borrow_mut() = bytes);
    result
}

thread_local! {
    /// The last file's bytes and the last analysed frame's samples, kept per thread: a batch worker
    /// reads frames of the same size over and over, and a fresh 8-megapixel buffer per face costs
    /// thousands of page faults (measured: about a fifth of the time per face).
    static FILE_BUFFER: std::cell::RefCell<Vec<u8>> = const { std::cell::RefCell::new(Vec::new()) };
    static SAMPLE_BUFFER: std::cell::RefCell<Vec<u8>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Gives a frame's 8-bit buffer back for the next decode on this thread.
pub fn recycle(frame: Frame) {
    if let FrameData::U8(v) = frame.into_data() {
        SAMPLE_BUFFER.with(|b| {
            let mut b = b.borrow_mut();
            if v.capacity() > b.capacity() {
                *b = v;
            }
        });
    }
}

/// A zeroed-or-stale buffer of `n` bytes, reusing the recycled one when it is large enough. Every
/// byte is overwritten by the decoder before it is read.
fn sample_buffer(n: usize) -> Vec<u8> {
    let mut v = SAMPLE_BUFFER.with(|b| std::mem::take(&mut *b.borrow_mut()));
    if v.capacity() < n {
        return vec![0u8; n];
    }
    v.resize(n, 0);
    v
}

/// Decodes an encoded image held in memory (a file's bytes, a camera's MJPEG frame).
pub fn decode_gray(bytes: &[u8], name: &str) -> Result<Frame, CodecError> {
    match Format::sniff(bytes) {
        Format::Png => decode_png_gray(bytes, name),
        Format::Jpeg => decode_jpeg_gray(bytes, name),
        Format::Other => Err(CodecError::Unsupported {
            path: name.to_string(),
            message: "neither PNG nor JPEG data (a file of another format is read through its path)".into(),
        }),
    }
}

/// Grey luma with OpenCV's fixed-point weights (`COLOR_BGR2GRAY`: 0.299 R + 0.587 G + 0.114 B,
/// in units of 2⁻¹⁴, rounded).
#[inline]
fn luma(r: u32, g: u32, b: u32) -> u32 {
    (r * 4899 + g * 9617 + b * 1868 + (1 << 13)) >> 14
}

/// A frame of any layout reduced to one channel (BGR or BGRA order, as OpenCV delivers).
fn gray_of_frame(frame: &Frame) -> Frame {
    let ch = frame.channels();
    if ch == 1 {
        return frame.clone();
    }
    let data = match frame.data() {
        FrameData::U8(v) => {
            FrameData::U8(v.chunks_exact(ch).map(|p| luma(p[2] as u32, p[1] as u32, p[0] as u32) as u8).collect())
        }
        FrameData::U16(v) => {
            FrameData::U16(v.chunks_exact(ch).map(|p| luma(p[2] as u32, p[1] as u32, p[0] as u32) as u16).collect())
        }
    };
    // One channel of the same size always fits.
    Frame::new(frame.width(), frame.height(), 1, data).unwrap_or_else(|_| frame.clone())
}

fn png_error(name: &str, e: png::DecodingError) -> CodecError {
    let message = match &e {
        png::DecodingError::IoError(io) if io.kind() == std::io::ErrorKind::UnexpectedEof => {
            "the PNG file is truncated".to_string()
        }
        png::DecodingError::IoError(io) => format!("PNG data unreadable ({io})"),
        png::DecodingError::Format(f) => format!("corrupt PNG ({f})"),
        png::DecodingError::LimitsExceeded => "the PNG image is larger than the decoder's memory limit".into(),
        other => format!("PNG: {other}"),
    };
    CodecError::Corrupt { path: name.to_string(), message }
}

/// Decodes a PNG to one grey channel. Palette and low bit depths are expanded to 8 bits, 16-bit
/// samples stay 16-bit, colour is converted row by row, alpha is dropped.
pub fn decode_png_gray(bytes: &[u8], name: &str) -> Result<Frame, CodecError> {
    let mut decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder.read_info().map_err(|e| png_error(name, e))?;
    let (width, height) = (reader.info().width as usize, reader.info().height as usize);
    let interlaced = reader.info().interlaced;
    let (color, depth) = reader.output_color_type();
    let channels = color.samples();
    let deep = depth == png::BitDepth::Sixteen;
    let corrupt = |message: String| CodecError::Corrupt { path: name.to_string(), message };
    let bad_size = || corrupt(format!("PNG size {width}×{height} does not match its data"));

    if channels == 1 && !deep && !interlaced {
        // The common case: grey 8-bit, decoded in place.
        let mut data = sample_buffer(width * height);
        let info = reader.next_frame(&mut data).map_err(|e| png_error(name, e))?;
        if info.line_size != width {
            return Err(bad_size());
        }
        return Frame::gray8(width, height, data).map_err(|e| corrupt(e.to_string()));
    }

    // Everything else: rows (or the whole de-interlaced image) converted to one channel. The
    // sample order in PNG is R, G, B(, A); 16-bit samples are big-endian.
    let bytes_per_sample = if deep { 2 } else { 1 };
    let row_bytes = width * channels * bytes_per_sample;
    let sample = |row: &[u8], i: usize| -> u32 {
        if deep {
            u16::from_be_bytes([row[2 * i], row[2 * i + 1]]) as u32
        } else {
            row[i] as u32
        }
    };
    let grey_of_row = |row: &[u8], out: &mut dyn FnMut(u32)| {
        for x in 0..width {
            let v = match channels {
                1 | 2 => sample(row, x * channels),
                _ => luma(sample(row, x * channels), sample(row, x * channels + 1), sample(row, x * channels + 2)),
            };
            out(v);
        }
    };
    let (mut grey8, mut grey16) = (Vec::new(), Vec::new());
    if deep {
        grey16.reserve_exact(width * height);
    } else {
        grey8.reserve_exact(width * height);
    }
    let mut push = |v: u32| if deep { grey16.push(v as u16) } else { grey8.push(v as u8) };
    if interlaced {
        let size = reader.output_buffer_size().ok_or_else(bad_size)?;
        let mut buf = vec![0u8; size];
        let info = reader.next_frame(&mut buf).map_err(|e| png_error(name, e))?;
        if info.line_size < row_bytes {
            return Err(bad_size());
        }
        for row in buf.chunks_exact(info.line_size).take(height) {
            grey_of_row(&row[..row_bytes], &mut push);
        }
    } else {
        while let Some(row) = reader.next_row().map_err(|e| png_error(name, e))? {
            let data = row.data();
            if data.len() < row_bytes {
                return Err(bad_size());
            }
            grey_of_row(&data[..row_bytes], &mut push);
        }
    }
    if grey8.len().max(grey16.len()) != width * height {
        return Err(corrupt("the PNG file is truncated".into()));
    }
    let data = if deep { FrameData::U16(grey16) } else { FrameData::U8(grey8) };
    Frame::new(width, height, 1, data).map_err(|e| corrupt(e.to_string()))
}

/// A TurboJPEG decompressor, one per thread (creating one allocates its tables).
struct Decompressor(turbojpeg_sys::tjhandle);

impl Decompressor {
    fn new() -> Option<Self> {
        // SAFETY: tj3Init has no preconditions; a null handle means failure and is not kept.
        let h = unsafe { turbojpeg_sys::tj3Init(turbojpeg_sys::TJINIT_TJINIT_DECOMPRESS as i32) };
        (!h.is_null()).then_some(Self(h))
    }

    fn error(&self) -> (String, bool) {
        // SAFETY: the handle is valid for the lifetime of `self`; the error string is owned by it
        // and copied before any other call.
        unsafe {
            let msg = std::ffi::CStr::from_ptr(turbojpeg_sys::tj3GetErrorStr(self.0)).to_string_lossy().into_owned();
            let fatal = turbojpeg_sys::tj3GetErrorCode(self.0) != turbojpeg_sys::TJERR_TJERR_WARNING as i32;
            (msg, fatal)
        }
    }

    fn decode_gray(&mut self, bytes: &[u8], name: &str) -> Result<Frame, CodecError> {
        use turbojpeg_sys as tj;
        let corrupt = |message: String| CodecError::Corrupt { path: name.to_string(), message };
        // SAFETY: `bytes` outlives each call and its length is passed with it; the destination
        // buffer holds exactly width × height grey samples, the size TurboJPEG writes for TJPF_GRAY
        // at the pitch given, without scaling or cropping (both reset before the call).
        unsafe {
            if tj::tj3DecompressHeader(self.0, bytes.as_ptr(), bytes.len() as _) != 0 {
                return Err(corrupt(format!("corrupt JPEG header ({})", self.error().0)));
            }
            let get = |p: tj::TJPARAM| tj::tj3Get(self.0, p as i32);
            let (w, h) = (get(tj::TJPARAM_TJPARAM_JPEGWIDTH), get(tj::TJPARAM_TJPARAM_JPEGHEIGHT));
            let precision = get(tj::TJPARAM_TJPARAM_PRECISION);
            if w <= 0 || h <= 0 {
                return Err(corrupt(format!("JPEG of size {w}×{h}")));
            }
            if precision != 8 {
                return Err(CodecError::Unsupported {
                    path: name.to_string(),
                    message: format!(
                        "{precision}-bit JPEG (8-bit JPEG is supported; store deeper images as 16-bit PNG)"
                    ),
                });
            }
            tj::tj3SetScalingFactor(self.0, tj::tjscalingfactor { num: 1, denom: 1 });
            tj::tj3SetCroppingRegion(self.0, tj::tjregion { x: 0, y: 0, w: 0, h: 0 });
            let (wu, hu) = (w as usize, h as usize);
            let mut data = sample_buffer(wu * hu);
            let r =
                tj::tj3Decompress8(self.0, bytes.as_ptr(), bytes.len() as _, data.as_mut_ptr(), w, tj::TJPF_TJPF_GRAY);
            if r != 0 {
                // A warning is a damaged stream too (a truncated file comes back grey-filled):
                // a measurement on it would be wrong, so it is refused like an error.
                let (msg, fatal) = self.error();
                let what = if fatal { "corrupt JPEG" } else { "damaged or truncated JPEG" };
                return Err(corrupt(format!("{what} ({msg})")));
            }
            Frame::gray8(wu, hu, data).map_err(|e| corrupt(e.to_string()))
        }
    }
}

impl Drop for Decompressor {
    fn drop(&mut self) {
        // SAFETY: the handle came from tj3Init and is destroyed once.
        unsafe { turbojpeg_sys::tj3Destroy(self.0) }
    }
}

thread_local! {
    static DECOMPRESSOR: std::cell::RefCell<Option<Decompressor>> = const { std::cell::RefCell::new(None) };
}

/// Decodes a baseline or progressive 8-bit JPEG (grey or colour) to its luma plane.
pub fn decode_jpeg_gray(bytes: &[u8], name: &str) -> Result<Frame, CodecError> {
    DECOMPRESSOR.with(|cell| {
        let mut slot = cell.borrow_mut();
        if slot.is_none() {
            *slot = Decompressor::new();
        }
        match slot.as_mut() {
            Some(d) => d.decode_gray(bytes, name),
            None => Err(CodecError::Unsupported {
                path: name.to_string(),
                message: "the JPEG decoder could not be initialised".into(),
            }),
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{ImageBuffer, Luma, Rgb};

    fn gradient(w: u32, h: u32) -> ImageBuffer<Luma<u8>, Vec<u8>> {
        ImageBuffer::from_fn(w, h, |x, y| Luma([((x * 7 + y * 3) % 251) as u8]))
    }

    fn png_bytes<P: image::PixelWithColorType>(img: &ImageBuffer<P, Vec<P::Subpixel>>) -> Vec<u8>
    where
        [P::Subpixel]: image::EncodableLayout,
    {
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    }

    #[test]
    fn grey_png_decodes_to_the_same_samples() {
        let img = gradient(37, 23);
        let f = decode_gray(&png_bytes(&img), "g.png").unwrap();
        assert_eq!((f.width(), f.height(), f.channels()), (37, 23, 1));
        assert_eq!(f.as_gray8().unwrap(), img.as_raw().as_slice());
    }

    #[test]
    fn colour_png_converts_with_opencv_weights() {
        // Hand-worked: (R, G, B) = (200, 100, 50): 0.299·200 + 0.587·100 + 0.114·50 = 124.2, and
        // OpenCV's fixed point gives (979_800 + 961_700 + 93_400 + 8_192) >> 14 = 124.
        let img: ImageBuffer<Rgb<u8>, Vec<u8>> = ImageBuffer::from_pixel(5, 4, Rgb([200, 100, 50]));
        let f = decode_gray(&png_bytes(&img), "c.png").unwrap();
        assert!(f.as_gray8().unwrap().iter().all(|&v| v == 124), "{:?}", f.as_gray8());
    }

    #[test]
    fn sixteen_bit_png_stays_sixteen_bit() {
        let img: ImageBuffer<Luma<u16>, Vec<u16>> =
            ImageBuffer::from_fn(9, 6, |x, y| Luma([(x * 1000 + y * 7) as u16]));
        let f = decode_gray(&png_bytes(&img), "d.png").unwrap();
        match f.data() {
            FrameData::U16(v) => assert_eq!(v, img.as_raw()),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_tiff_file_is_read_through_opencv_and_a_text_file_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let img = gradient(31, 17);
        let tif = dir.path().join("g.tif");
        img.save_with_format(&tif, image::ImageFormat::Tiff).unwrap();
        let f = read_gray(&tif).unwrap();
        assert_eq!(f.as_gray8().unwrap(), img.as_raw().as_slice());
        let txt = dir.path().join("n.png");
        std::fs::write(&txt, "this is not an image\n").unwrap();
        let e = read_gray(&txt).unwrap_err().to_string();
        assert!(e.contains("cannot read") && e.contains("n.png"), "{e}");
    }

    #[test]
    fn truncated_and_foreign_data_are_refused_with_a_reason() {
        let bytes = png_bytes(&gradient(300, 200));
        let e = decode_gray(&bytes[..bytes.len() / 2], "t.png").unwrap_err().to_string();
        assert!(e.contains("t.png") && e.contains("truncated"), "{e}");
        let e = decode_gray(b"not an image", "n.txt").unwrap_err().to_string();
        assert!(e.contains("neither PNG nor JPEG"), "{e}");
    }

    #[test]
    fn jpeg_decodes_close_to_the_original_and_truncation_is_refused() {
        let img = ImageBuffer::<Luma<u8>, _>::from_fn(64, 48, |x, _| Luma([if x < 32 { 40 } else { 200 }]));
        let mut out = std::io::Cursor::new(Vec::new());
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 95).encode_image(&img).unwrap();
        let bytes = out.into_inner();
        let f = decode_gray(&bytes, "j.jpg").unwrap();
        assert_eq!((f.width(), f.height()), (64, 48));
        // Flat areas away from the step come back within a few grey levels at quality 95.
        let g = f.as_gray8().unwrap();
        assert!((g[10 * 64 + 5] as i32 - 40).abs() <= 3 && (g[10 * 64 + 60] as i32 - 200).abs() <= 3);
        let e = decode_gray(&bytes[..bytes.len() / 2], "j.jpg").unwrap_err().to_string();
        assert!(e.contains("truncated") || e.contains("corrupt"), "{e}");
    }
}
