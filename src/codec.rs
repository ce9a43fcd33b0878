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
//! - anything else (TIFF, BMP, …) through OpenCV ([`crate::cv::imdecode`] of the bytes read).
//!
//! Decoding only a region was measured and rejected for JPEG: on the standard faces (quality 95,
//! sensor noise) a 1/8-scaled decode still costs two thirds of a full one (the entropy decoding of
//! every block dominates and no scaling avoids it), and a cropped full-resolution decode must
//! entropy-decode every row above the region too; the two together cost more than one full decode
//! (`cargo bench --bench decode`). For PNG every row must be inflated and unfiltered to reach the
//! next, and the face is found on the whole frame, so nothing can be skipped either.
//!
//! Hostile files: every route checks the size the file's header claims against [`Limits`] before
//! it allocates anything for the pixels (a PNG of a few MB may claim 60 000 × 60 000 pixels, a
//! JPEG of a few hundred bytes 65 000 × 65 000), and only regular files within the byte limit are
//! read ([`crate::files`]). A decode then holds at most the file, the grey frame and, for
//! interlaced or colour PNG, one converted copy: about `max_file_bytes + 10 × max_pixels` bytes.

use crate::frame::{Frame, FrameData};
use serde::{Deserialize, Serialize};
use std::path::Path;
use thiserror::Error;

/// What an image may claim before anything is allocated for it (`[limits]` of
/// `config/analysis.toml`). The defaults hold the paper's 8-megapixel faces (3264 × 2448) four
/// times over, and keep a decode under about 450 MB.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    /// Width × height.
    pub max_pixels: u64,
    /// Bytes of an image file.
    pub max_file_bytes: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Self { max_pixels: 32_000_000, max_file_bytes: 128 << 20 }
    }
}

impl Limits {
    /// Refuses a claimed size beyond `max_pixels`, naming the format, the size and the limit.
    fn check(&self, width: u64, height: u64, format: &str, name: &str) -> Result<(), CodecError> {
        let pixels = width.saturating_mul(height);
        if pixels > self.max_pixels {
            return Err(CodecError::TooLarge {
                path: name.to_string(),
                message: format!(
                    "the {format} header claims {width} × {height} pixels ({:.1} megapixels), more than \
                     limits.max_pixels = {:.1} megapixels: refused before decoding",
                    pixels as f64 / 1e6,
                    self.max_pixels as f64 / 1e6
                ),
            });
        }
        Ok(())
    }
}

/// The limit OpenCV's decoders keep themselves (`OPENCV_IO_MAX_IMAGE_PIXELS`, read once when OpenCV
/// first decodes): the default [`Limits::max_pixels`]. Called by the command line before any thread
/// starts; the product's own header check runs first for every format it can read the size of.
pub fn set_opencv_limit() {
    if std::env::var_os("OPENCV_IO_MAX_IMAGE_PIXELS").is_none() {
        std::env::set_var("OPENCV_IO_MAX_IMAGE_PIXELS", Limits::default().max_pixels.to_string());
    }
}

#[derive(Debug, Error)]
pub enum CodecError {
    #[error("{0}")]
    File(#[from] crate::files::FileError),
    #[error("cannot read {path}: {message}")]
    TooLarge { path: String, message: String },
    #[error("cannot read {path}: {message}")]
    Corrupt { path: String, message: String },
    #[error("cannot read {path}: {message}")]
    Unsupported { path: String, message: String },
    #[error("{0}")]
    Cv(#[from] crate::cv::CvError),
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
/// formats). Only a regular file within `limits.max_file_bytes` is read.
pub fn read_gray(path: &Path, limits: &Limits) -> Result<Frame, CodecError> {
    let name = path.display().to_string();
    let mut bytes = FILE_BUFFER.with(|b| std::mem::take(&mut *b.borrow_mut()));
    let result = crate::files::read_limited(path, limits.max_file_bytes, "limits.max_file_bytes", &mut bytes)
        .map_err(CodecError::from)
        .and_then(|()| decode_file_bytes(&bytes, &name, limits));
    if bytes.capacity() > KEEP_FILE_BUFFER_BYTES {
        // A large file's buffer is not kept for the next one.
        bytes = Vec::new();
    }
    FILE_BUFFER.with(|b| *b.borrow_mut() = bytes);
    result
}

/// Decodes an image file's bytes, whatever its format: PNG and JPEG by the product's decoders,
/// anything else by OpenCV from the bytes in memory (not read again), once the size its header
/// claims is within the limits.
pub fn decode_file_bytes(bytes: &[u8], name: &str, limits: &Limits) -> Result<Frame, CodecError> {
    // A decoder that panics on a file it should have refused (a bug of a library) costs that face,
    // never the batch.
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| decode_unguarded(bytes, name, limits))).unwrap_or_else(
        |_| {
            Err(CodecError::Corrupt {
                path: name.to_string(),
                message: "the image decoder failed on this file (a damaged or crafted file)".into(),
            })
        },
    )
}

/// [`decode_file_bytes`] without its guard against a decoder's panic: what the fuzz target and the
/// regression tests call, so that such a panic shows.
pub fn decode_unguarded(bytes: &[u8], name: &str, limits: &Limits) -> Result<Frame, CodecError> {
    match Format::sniff(bytes) {
        Format::Png => decode_png_gray(bytes, name, limits),
        Format::Jpeg => decode_jpeg_gray(bytes, name, limits),
        Format::Other => {
            other_dimensions(bytes).map_or(Ok(()), |(f, w, h)| limits.check(w, h, f, name))?;
            crate::cv::imdecode(bytes, name).map(|f| gray_of_frame(&f)).map_err(CodecError::from)
        }
    }
}

/// A file buffer up to this size is kept for the next file on the thread (the standard faces are
/// a few MB); a larger one is freed.
const KEEP_FILE_BUFFER_BYTES: usize = 64_000_000;

/// The size a TIFF or BMP header claims (formats OpenCV decodes), without decoding; none for a
/// format whose header is not known here (OpenCV's own limit applies to it).
fn other_dimensions(bytes: &[u8]) -> Option<(&'static str, u64, u64)> {
    if bytes.starts_with(b"BM") && bytes.len() >= 26 {
        // BITMAPINFOHEADER: width and height (signed; negative height: top-down) at 18 and 22.
        let w = i32::from_le_bytes(bytes[18..22].try_into().ok()?).unsigned_abs() as u64;
        let h = i32::from_le_bytes(bytes[22..26].try_into().ok()?).unsigned_abs() as u64;
        return Some(("BMP", w, h));
    }
    if bytes.starts_with(b"II*\0") || bytes.starts_with(b"MM\0*") {
        let d = image::codecs::tiff::TiffDecoder::new(std::io::Cursor::new(bytes)).ok()?;
        let (w, h) = image::ImageDecoder::dimensions(&d);
        return Some(("TIFF", w as u64, h as u64));
    }
    None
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
pub fn decode_gray(bytes: &[u8], name: &str, limits: &Limits) -> Result<Frame, CodecError> {
    match Format::sniff(bytes) {
        Format::Png => decode_png_gray(bytes, name, limits),
        Format::Jpeg => decode_jpeg_gray(bytes, name, limits),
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
pub fn decode_png_gray(bytes: &[u8], name: &str, limits: &Limits) -> Result<Frame, CodecError> {
    // The decoder's own buffers (rows, chunks) stay within the file limit too.
    let png_limits = png::Limits { bytes: limits.max_file_bytes.max(1 << 20) as usize };
    let mut decoder = png::Decoder::new_with_limits(std::io::Cursor::new(bytes), png_limits);
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder.read_info().map_err(|e| png_error(name, e))?;
    let (width, height) = (reader.info().width as usize, reader.info().height as usize);
    limits.check(width as u64, height as u64, "PNG", name)?;
    // The decoder expands a palette that is not whole RGB entries by indexing past its end (found
    // by fuzzing): such a file is refused here.
    if let Some(p) = reader.info().palette.as_deref() {
        if p.is_empty() || p.len() % 3 != 0 || p.len() > 768 {
            return Err(CodecError::Corrupt {
                path: name.to_string(),
                message: format!("corrupt PNG (a palette of {} bytes is not 1 to 256 RGB entries)", p.len()),
            });
        }
    }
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

    fn decode_gray(&mut self, bytes: &[u8], name: &str, limits: &Limits) -> Result<Frame, CodecError> {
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
            limits.check(w as u64, h as u64, "JPEG", name)?;
            // TurboJPEG's own guards: the same pixel limit, the memory of a progressive image's
            // coefficients, and the number of scans (a crafted progressive file can have thousands).
            let set = |p: tj::TJPARAM, v: i32| tj::tj3Set(self.0, p as i32, v);
            set(tj::TJPARAM_TJPARAM_MAXPIXELS, limits.max_pixels.min(i32::MAX as u64) as i32);
            set(tj::TJPARAM_TJPARAM_MAXMEMORY, ((limits.max_pixels * 8) >> 20).clamp(64, i32::MAX as u64) as i32);
            set(tj::TJPARAM_TJPARAM_SCANLIMIT, 500);
            let colorspace = get(tj::TJPARAM_TJPARAM_COLORSPACE);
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
            if colorspace == tj::TJCS_TJCS_CMYK as i32 || colorspace == tj::TJCS_TJCS_YCCK as i32 {
                // TurboJPEG has no CMYK → grey conversion: decode the four inks and take the luma of
                // the colour they print.
                let mut cmyk = vec![0u8; wu * hu * 4];
                let r = tj::tj3Decompress8(
                    self.0,
                    bytes.as_ptr(),
                    bytes.len() as _,
                    cmyk.as_mut_ptr(),
                    w * 4,
                    tj::TJPF_TJPF_CMYK,
                );
                if r != 0 {
                    let (msg, fatal) = self.error();
                    let what = if fatal { "corrupt JPEG" } else { "damaged or truncated JPEG" };
                    return Err(corrupt(format!("{what} ({msg})")));
                }
                let inverted = adobe_inverted(bytes);
                let data = cmyk.chunks_exact(4).map(|p| grey_of_cmyk(p, inverted)).collect();
                return Frame::gray8(wu, hu, data).map_err(|e| corrupt(e.to_string()));
            }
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

/// Whether a CMYK JPEG stores its inks inverted (0 = full ink), as Adobe applications and most
/// other writers do: marked by an Adobe APP14 segment.
fn adobe_inverted(bytes: &[u8]) -> bool {
    bytes.windows(9).take(64 * 1024).any(|w| w[0] == 0xFF && w[1] == 0xEE && &w[4..9] == b"Adobe")
}

/// Grey of a CMYK pixel: R = (1 − C)(1 − K) and likewise G, B, then OpenCV's luma weights.
fn grey_of_cmyk(p: &[u8], inverted: bool) -> u8 {
    let ink = |v: u8| if inverted { 255 - v as u32 } else { v as u32 };
    let (c, m, y, k) = (ink(p[0]), ink(p[1]), ink(p[2]), ink(p[3]));
    let channel = |x: u32| (255 - x) * (255 - k) / 255;
    luma(channel(c), channel(m), channel(y)) as u8
}

/// Decodes a baseline or progressive 8-bit JPEG (grey, colour or CMYK) to its luma plane.
pub fn decode_jpeg_gray(bytes: &[u8], name: &str, limits: &Limits) -> Result<Frame, CodecError> {
    DECOMPRESSOR.with(|cell| {
        let mut slot = cell.borrow_mut();
        if slot.is_none() {
            *slot = Decompressor::new();
        }
        match slot.as_mut() {
            Some(d) => d.decode_gray(bytes, name, limits),
            None => Err(CodecError::Unsupported {
                path: name.to_string(),
                message: "the JPEG decoder could not be initialised".into(),
            }),
        }
    })
}

/// Encodes an 8-bit grey plane as a baseline grey JPEG (what an MJPG camera delivers; the
/// simulation's fake cameras use it). libjpeg-turbo's compressor, several times faster than a
/// pure-Rust encoder on 8 Mpx frames.
pub fn encode_jpeg_gray(pixels: &[u8], width: usize, height: usize, quality: u8) -> Result<Vec<u8>, String> {
    if pixels.len() != width * height || width == 0 || height == 0 {
        return Err(format!("{} samples do not make a {width}×{height} grey frame", pixels.len()));
    }
    // SAFETY: the handle is created and destroyed here; the source buffer holds width × height
    // samples (checked above) with a pitch of width; tj3Compress8 allocates the output buffer,
    // which is copied and then freed with tj3Free.
    unsafe {
        let h = turbojpeg_sys::tj3Init(turbojpeg_sys::TJINIT_TJINIT_COMPRESS as i32);
        if h.is_null() {
            return Err("the JPEG encoder could not be initialised".into());
        }
        turbojpeg_sys::tj3Set(h, turbojpeg_sys::TJPARAM_TJPARAM_QUALITY as i32, quality.clamp(1, 100) as i32);
        turbojpeg_sys::tj3Set(h, turbojpeg_sys::TJPARAM_TJPARAM_SUBSAMP as i32, turbojpeg_sys::TJSAMP_TJSAMP_GRAY);
        let mut out: *mut u8 = std::ptr::null_mut();
        let mut size: turbojpeg_sys::size_t = 0;
        let rc = turbojpeg_sys::tj3Compress8(
            h,
            pixels.as_ptr(),
            width as i32,
            width as i32,
            height as i32,
            turbojpeg_sys::TJPF_TJPF_GRAY,
            &mut out,
            &mut size,
        );
        let result = if rc == 0 && !out.is_null() {
            Ok(std::slice::from_raw_parts(out, size as usize).to_vec())
        } else {
            Err(std::ffi::CStr::from_ptr(turbojpeg_sys::tj3GetErrorStr(h)).to_string_lossy().into_owned())
        };
        if !out.is_null() {
            turbojpeg_sys::tj3Free(out as *mut std::ffi::c_void);
        }
        turbojpeg_sys::tj3Destroy(h);
        result
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{ImageBuffer, Luma, Rgb};

    #[test]
    fn a_grey_jpeg_encodes_and_decodes_within_a_few_levels() {
        let img = gradient(64, 48);
        let bytes = encode_jpeg_gray(img.as_raw(), 64, 48, 95).unwrap();
        assert_eq!(&bytes[..2], &[0xFF, 0xD8], "a JPEG starts with SOI");
        let f = decode_jpeg_gray(&bytes, "enc.jpg", &Limits::default()).unwrap();
        let worst = f.as_gray8().unwrap().iter().zip(img.as_raw()).map(|(a, b)| (*a as i32 - *b as i32).abs()).max();
        // A sharp sawtooth pattern at quality 95: a few grey levels at its steps.
        assert!(worst.unwrap() <= 40, "{worst:?}");
        assert!(encode_jpeg_gray(&[0; 10], 4, 4, 90).unwrap_err().contains("4×4"));
    }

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
        let f = decode_gray(&png_bytes(&img), "g.png", &Limits::default()).unwrap();
        assert_eq!((f.width(), f.height(), f.channels()), (37, 23, 1));
        assert_eq!(f.as_gray8().unwrap(), img.as_raw().as_slice());
    }

    #[test]
    fn colour_png_converts_with_opencv_weights() {
        // Hand-worked: (R, G, B) = (200, 100, 50): 0.299·200 + 0.587·100 + 0.114·50 = 124.2, and
        // OpenCV's fixed point gives (979_800 + 961_700 + 93_400 + 8_192) >> 14 = 124.
        let img: ImageBuffer<Rgb<u8>, Vec<u8>> = ImageBuffer::from_pixel(5, 4, Rgb([200, 100, 50]));
        let f = decode_gray(&png_bytes(&img), "c.png", &Limits::default()).unwrap();
        assert!(f.as_gray8().unwrap().iter().all(|&v| v == 124), "{:?}", f.as_gray8());
    }

    #[test]
    fn sixteen_bit_png_stays_sixteen_bit() {
        let img: ImageBuffer<Luma<u16>, Vec<u16>> =
            ImageBuffer::from_fn(9, 6, |x, y| Luma([(x * 1000 + y * 7) as u16]));
        let f = decode_gray(&png_bytes(&img), "d.png", &Limits::default()).unwrap();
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
        let f = read_gray(&tif, &Limits::default()).unwrap();
        assert_eq!(f.as_gray8().unwrap(), img.as_raw().as_slice());
        let txt = dir.path().join("n.png");
        std::fs::write(&txt, "this is not an image\n").unwrap();
        let e = read_gray(&txt, &Limits::default()).unwrap_err().to_string();
        assert!(e.contains("cannot read") && e.contains("n.png"), "{e}");
    }

    #[test]
    fn truncated_and_foreign_data_are_refused_with_a_reason() {
        let bytes = png_bytes(&gradient(300, 200));
        let e = decode_gray(&bytes[..bytes.len() / 2], "t.png", &Limits::default()).unwrap_err().to_string();
        assert!(e.contains("t.png") && e.contains("truncated"), "{e}");
        let e = decode_gray(b"not an image", "n.txt", &Limits::default()).unwrap_err().to_string();
        assert!(e.contains("neither PNG nor JPEG"), "{e}");
    }

    #[test]
    fn jpeg_decodes_close_to_the_original_and_truncation_is_refused() {
        let img = ImageBuffer::<Luma<u8>, _>::from_fn(64, 48, |x, _| Luma([if x < 32 { 40 } else { 200 }]));
        let mut out = std::io::Cursor::new(Vec::new());
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 95).encode_image(&img).unwrap();
        let bytes = out.into_inner();
        let f = decode_gray(&bytes, "j.jpg", &Limits::default()).unwrap();
        assert_eq!((f.width(), f.height()), (64, 48));
        // Flat areas away from the step come back within a few grey levels at quality 95.
        let g = f.as_gray8().unwrap();
        assert!((g[10 * 64 + 5] as i32 - 40).abs() <= 3 && (g[10 * 64 + 60] as i32 - 200).abs() <= 3);
        let e = decode_gray(&bytes[..bytes.len() / 2], "j.jpg", &Limits::default()).unwrap_err().to_string();
        assert!(e.contains("truncated") || e.contains("corrupt"), "{e}");
    }

    /// A PNG chunk with its CRC (ISO 3309 CRC-32, computed bit by bit).
    fn chunk(kind: &[u8; 4], data: &[u8]) -> Vec<u8> {
        let mut crc = 0xFFFF_FFFFu32;
        for &b in kind.iter().chain(data) {
            crc ^= b as u32;
            for _ in 0..8 {
                crc = if crc & 1 == 1 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
            }
        }
        let mut out = (data.len() as u32).to_be_bytes().to_vec();
        out.extend_from_slice(kind);
        out.extend_from_slice(data);
        out.extend_from_slice(&(!crc).to_be_bytes());
        out
    }

    #[test]
    fn a_png_header_claiming_60000_by_60000_pixels_is_refused_before_decoding() {
        // Signature, IHDR (60 000 × 60 000, 8-bit grey), a few bytes of IDAT, IEND: 60 bytes that
        // would need 3.6 GB.
        let mut ihdr = Vec::new();
        ihdr.extend_from_slice(&60_000u32.to_be_bytes());
        ihdr.extend_from_slice(&60_000u32.to_be_bytes());
        ihdr.extend_from_slice(&[8, 0, 0, 0, 0]);
        let mut bytes = b"\x89PNG\r\n\x1a\n".to_vec();
        bytes.extend(chunk(b"IHDR", &ihdr));
        bytes.extend(chunk(b"IDAT", &[0x78, 0x9C, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01]));
        bytes.extend(chunk(b"IEND", &[]));
        let e = decode_gray(&bytes, "huge.png", &Limits::default()).unwrap_err().to_string();
        assert_eq!(
            e,
            "cannot read huge.png: the PNG header claims 60000 × 60000 pixels (3600.0 megapixels), more than \
             limits.max_pixels = 32.0 megapixels: refused before decoding"
        );
        // The same with a limit of the caller's.
        let small = Limits { max_pixels: 100, ..Limits::default() };
        let e = decode_gray(&png_bytes(&gradient(11, 10)), "g.png", &small).unwrap_err().to_string();
        assert!(e.contains("11 × 10 pixels"), "{e}");
    }

    #[test]
    fn a_jpeg_frame_header_claiming_65000_by_65000_pixels_is_refused_before_decoding() {
        let mut jpeg = std::io::Cursor::new(Vec::new());
        gradient(16, 16).write_to(&mut jpeg, image::ImageFormat::Jpeg).unwrap();
        let mut bytes = jpeg.into_inner();
        // The frame header (SOF0 or SOF2): FF C0/C2, length, precision, then height and width.
        let sof = bytes.windows(2).position(|w| w[0] == 0xFF && (w[1] == 0xC0 || w[1] == 0xC2)).unwrap();
        bytes[sof + 5..sof + 7].copy_from_slice(&65_000u16.to_be_bytes());
        bytes[sof + 7..sof + 9].copy_from_slice(&65_000u16.to_be_bytes());
        bytes.truncate(900);
        let e = decode_gray(&bytes, "huge.jpg", &Limits::default()).unwrap_err().to_string();
        assert!(e.contains("the JPEG header claims 65000 × 65000 pixels (4225.0 megapixels)"), "{e}");
    }

    #[test]
    fn a_bmp_header_claiming_too_many_pixels_is_refused_before_opencv_sees_it() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("huge.bmp");
        let mut bmp = std::io::Cursor::new(Vec::new());
        gradient(8, 8).write_to(&mut bmp, image::ImageFormat::Bmp).ok();
        let mut bytes = bmp.into_inner();
        if bytes.len() < 26 {
            // Without the image crate's BMP encoder: a hand-written 54-byte header is enough.
            bytes = b"BM".to_vec();
            bytes.resize(54, 0);
        }
        bytes[18..22].copy_from_slice(&50_000i32.to_le_bytes());
        bytes[22..26].copy_from_slice(&(-50_000i32).to_le_bytes());
        std::fs::write(&path, &bytes).unwrap();
        let e = read_gray(&path, &Limits::default()).unwrap_err().to_string();
        assert!(e.contains("the BMP header claims 50000 × 50000 pixels"), "{e}");
    }

    #[test]
    fn a_cmyk_pixel_prints_the_grey_of_its_inks() {
        // Hand-worked: no ink is white; full black is black; cyan 128 alone leaves R at
        // 127·255/255 = 127, G and B at 255: (622 173 + 2 452 335 + 476 340 + 8 192) >> 14
        // = 3 559 040 / 16 384 = 217.2 → 217.
        assert_eq!(grey_of_cmyk(&[0, 0, 0, 0], false), 255);
        assert_eq!(grey_of_cmyk(&[0, 0, 0, 255], false), 0);
        assert_eq!(grey_of_cmyk(&[128, 0, 0, 0], false), 217);
        // Adobe's inverted inks: 255 means none.
        assert_eq!(grey_of_cmyk(&[255, 255, 255, 255], true), 255);
        assert_eq!(grey_of_cmyk(&[127, 255, 255, 255], true), 217);
    }

    #[test]
    fn a_palette_that_is_not_whole_rgb_entries_is_refused_not_a_panic() {
        // Found by fuzzing (`fuzz/run.sh`, target codec): a palette PNG whose PLTE holds 4 bytes.
        let mut ihdr = 2u32.to_be_bytes().to_vec();
        ihdr.extend_from_slice(&1u32.to_be_bytes());
        ihdr.extend_from_slice(&[8, 3, 0, 0, 0]);
        let mut bytes = b"\x89PNG\r\n\x1a\n".to_vec();
        bytes.extend(chunk(b"IHDR", &ihdr));
        bytes.extend(chunk(b"PLTE", &[10, 20, 30, 40]));
        // zlib of the one row: filter 0, indices 0 and 1.
        bytes.extend(chunk(
            b"IDAT",
            &[0x78, 0x01, 0x01, 0x03, 0x00, 0xFC, 0xFF, 0x00, 0x00, 0x01, 0x00, 0x02, 0x00, 0x02],
        ));
        bytes.extend(chunk(b"IEND", &[]));
        let e = decode_file_bytes(&bytes, "pal.png", &Limits::default()).unwrap_err().to_string();
        assert_eq!(e, "cannot read pal.png: corrupt PNG (a palette of 4 bytes is not 1 to 256 RGB entries)");
    }
}
