//! The one place that speaks OpenCV. Everything here takes and returns the product's own types
//! (`Frame`, `Gray8`, plain vectors); no `Mat` leaves this module.

use crate::frame::{Frame, FrameData};
use opencv::core::{self, Mat, Point, Scalar, Size, Vec3f, Vec4i, Vector};
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc, videoio};
use std::path::Path;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum CvError {
    #[error("OpenCV: {0}")]
    OpenCv(#[from] opencv::Error),
    #[error("cannot read {path}: not an image OpenCV can decode (or the file is truncated)")]
    Unreadable { path: String },
    #[error("unsupported image type: {0}")]
    Unsupported(String),
}

type Result<T> = std::result::Result<T, CvError>;

/// An 8-bit single-channel image.
#[derive(Clone, Debug, PartialEq)]
pub struct Gray8 {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl Gray8 {
    pub fn at(&self, x: usize, y: usize) -> u8 {
        self.data[y * self.width + x]
    }

    pub fn view(&self) -> GrayRef<'_> {
        GrayRef { width: self.width, height: self.height, data: &self.data }
    }
}

/// A borrowed 8-bit single-channel image: a frame's own samples when the frame is 8-bit grey, so
/// a full frame is never copied just to be looked at.
#[derive(Clone, Copy, Debug)]
pub struct GrayRef<'a> {
    pub width: usize,
    pub height: usize,
    pub data: &'a [u8],
}

impl GrayRef<'_> {
    pub fn at(&self, x: usize, y: usize) -> u8 {
        self.data[y * self.width + x]
    }
}

/// The frame's 8-bit grey samples: borrowed when it is 8-bit grey, converted otherwise.
pub fn gray8_samples(frame: &Frame) -> Result<std::borrow::Cow<'_, [u8]>> {
    match frame.as_gray8() {
        Some(v) => Ok(std::borrow::Cow::Borrowed(v)),
        None => Ok(std::borrow::Cow::Owned(to_gray8(frame)?.data)),
    }
}

/// A contour found in a binary image, with its parent in the two-level hierarchy.
#[derive(Clone, Debug)]
pub struct Contour {
    /// Boundary pixel centres (pixel-centre convention of [`crate::frame`]).
    pub points: Vec<[i32; 2]>,
    pub area_px: f64,
    /// Index of the enclosing contour, for holes.
    pub parent: Option<usize>,
    /// Bounding box: x, y, width, height.
    pub bbox: [i32; 4],
}

fn mat_of(data: &[u8], width: usize, height: usize) -> Result<opencv::boxed_ref::BoxedRef<'_, Mat>> {
    Ok(Mat::new_rows_cols_with_data(height as i32, width as i32, data)?)
}

fn gray_of(m: &Mat) -> Result<Gray8> {
    let m = if m.is_continuous() { m.clone() } else { m.try_clone()? };
    Ok(Gray8 { width: m.cols() as usize, height: m.rows() as usize, data: m.data_bytes()?.to_vec() })
}

/// Reads an image file as stored (8 or 16 bit, grey or colour).
pub fn imread(path: &Path) -> Result<Frame> {
    let unreadable = || CvError::Unreadable { path: path.display().to_string() };
    let p = path.to_str().ok_or_else(unreadable)?;
    let m = imgcodecs::imread(p, imgcodecs::IMREAD_UNCHANGED)?;
    if m.empty() || m.rows() < 1 || m.cols() < 1 {
        return Err(unreadable());
    }
    frame_of(&m)
}

/// Decodes an image file's bytes already in memory, as stored (`name` for messages).
pub fn imdecode(bytes: &[u8], name: &str) -> Result<Frame> {
    let unreadable = || CvError::Unreadable { path: name.to_string() };
    let buf = Mat::from_slice(bytes)?;
    let m = imgcodecs::imdecode(&buf, imgcodecs::IMREAD_UNCHANGED)?;
    if m.empty() || m.rows() < 1 || m.cols() < 1 {
        return Err(unreadable());
    }
    frame_of(&m)
}

/// How OpenCV's `imread` is asked to decode, for comparisons with the product's codec.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ImreadMode {
    /// `IMREAD_COLOR`, the default of `cv2.imread(path)`: always 8-bit BGR.
    Color,
    /// `IMREAD_UNCHANGED`: as stored (grey stays grey).
    Unchanged,
}

/// Decodes a file with OpenCV's `imread` and drops the result; returns its width and height.
/// The reference for the codec's speed (benchmarks).
pub fn imread_only(path: &Path, mode: ImreadMode) -> Result<[usize; 2]> {
    let unreadable = || CvError::Unreadable { path: path.display().to_string() };
    let p = path.to_str().ok_or_else(unreadable)?;
    let flag = match mode {
        ImreadMode::Color => imgcodecs::IMREAD_COLOR,
        ImreadMode::Unchanged => imgcodecs::IMREAD_UNCHANGED,
    };
    let m = imgcodecs::imread(p, flag)?;
    if m.empty() {
        return Err(unreadable());
    }
    Ok([m.cols() as usize, m.rows() as usize])
}

/// Copies a `Mat` (8- or 16-bit, 1, 3 or 4 channels) into a [`Frame`].
fn frame_of(m: &Mat) -> Result<Frame> {
    let (w, h, ch) = (m.cols() as usize, m.rows() as usize, m.channels() as usize);
    let m = if m.is_continuous() { m.clone() } else { m.try_clone()? };
    let data = match m.depth() {
        core::CV_8U => FrameData::U8(m.data_bytes()?.to_vec()),
        core::CV_16U => FrameData::U16(m.data_typed::<u16>().map(|s| s.to_vec()).or_else(|_| {
            // Multi-channel 16-bit: reinterpret the bytes.
            m.data_bytes().map(|b| b.chunks_exact(2).map(|c| u16::from_ne_bytes([c[0], c[1]])).collect())
        })?),
        d => return Err(CvError::Unsupported(format!("pixel depth {d} (8- and 16-bit images are supported)"))),
    };
    Frame::new(w, h, ch, data).map_err(|e| CvError::Unsupported(e.to_string()))
}

/// A video source: a camera by device index or path, a video file, or an image sequence
/// (`img_%04d.png`), read with OpenCV's VideoCapture.
pub struct VideoSource {
    cap: videoio::VideoCapture,
    live: bool,
    buffered: usize,
    name: String,
}

impl VideoSource {
    /// Opens `source`: a number is a device index, `/dev/…` a device path, anything else a file or
    /// image-sequence pattern. Live devices are asked for `width`×`height` in `fourcc` (e.g. MJPG)
    /// with the smallest buffer the driver allows.
    pub fn open(source: &str, width: u32, height: u32, fourcc: &str) -> Result<Self> {
        let live_index = source.parse::<i32>().ok();
        let live = live_index.is_some() || source.starts_with("/dev/");
        // The backend is pinned, never CAP_ANY (which on some builds picks GStreamer, where most
        // settings are ignored): V4L2 for a device, the image-sequence reader for a `%` pattern,
        // FFmpeg for a video file.
        let backend = if live {
            videoio::CAP_V4L2
        } else if source.contains('%') {
            videoio::CAP_IMAGES
        } else {
            videoio::CAP_FFMPEG
        };
        let cap = match live_index {
            Some(i) => videoio::VideoCapture::new(i, backend)?,
            None => videoio::VideoCapture::from_file(source, backend)?,
        };
        let mut v = Self { cap, live, buffered: 4, name: source.to_string() };
        if !v.cap.is_opened()? {
            return Err(CvError::Unreadable { path: format!("{source} (no such camera, video or image sequence)") });
        }
        tracing::info!("{source}: OpenCV backend {}", v.cap.get_backend_name().unwrap_or_default());
        if live {
            let code: Vec<char> = fourcc.chars().chain("    ".chars()).take(4).collect();
            let f = videoio::VideoWriter::fourcc(code[0], code[1], code[2], code[3])?;
            v.cap.set(videoio::CAP_PROP_FOURCC, f as f64)?;
            v.cap.set(videoio::CAP_PROP_FRAME_WIDTH, width as f64)?;
            v.cap.set(videoio::CAP_PROP_FRAME_HEIGHT, height as f64)?;
            if v.cap.set(videoio::CAP_PROP_BUFFERSIZE, 1.0)? {
                v.buffered = 1;
            }
            // An MJPG camera's compressed frame is asked for as it is (V4L2 hands the buffer over
            // when conversion is off), so that it is decoded straight to grey by the product's
            // codec rather than to BGR by OpenCV. A backend that ignores this keeps converting.
            if fourcc.eq_ignore_ascii_case("MJPG") {
                let _ = v.cap.set(videoio::CAP_PROP_CONVERT_RGB, 0.0)?;
            }
        }
        Ok(v)
    }

    /// A fresh frame: on a live camera the frames the driver buffered before this call are dropped;
    /// a file gives its next frame and starts again after the last.
    pub fn read(&mut self) -> Result<Captured> {
        if self.live {
            for _ in 0..self.buffered {
                self.cap.grab()?;
            }
        }
        let mut m = Mat::default();
        if !self.cap.read(&mut m)? || m.empty() {
            if self.live {
                return Err(CvError::Unreadable { path: format!("{}: the camera delivered no frame", self.name) });
            }
            self.cap.set(videoio::CAP_PROP_POS_FRAMES, 0.0)?;
            if !self.cap.read(&mut m)? || m.empty() {
                return Err(CvError::Unreadable { path: format!("{}: no frame in the file", self.name) });
            }
        }
        // A single row of bytes starting with a JPEG marker is the camera's compressed frame.
        if m.rows() == 1 && m.depth() == core::CV_8U && m.channels() == 1 {
            let bytes = m.data_bytes()?;
            if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
                return Ok(Captured::Jpeg(bytes.to_vec()));
            }
        }
        Ok(Captured::Frame(frame_of(&m)?))
    }
}

/// What a video source delivered: a decoded frame, or an MJPG camera's compressed frame.
#[derive(Debug)]
pub enum Captured {
    Frame(Frame),
    Jpeg(Vec<u8>),
}

/// Writes frames as an MJPG AVI (for test sources and for recording).
pub fn write_mjpg(path: &Path, frames: &[Gray8], fps: f64) -> Result<()> {
    let p = path.to_str().ok_or_else(|| CvError::Unreadable { path: path.display().to_string() })?;
    let first = frames.first().ok_or_else(|| CvError::Unsupported("no frames to write".into()))?;
    let fourcc = videoio::VideoWriter::fourcc('M', 'J', 'P', 'G')?;
    let size = Size::new(first.width as i32, first.height as i32);
    let mut w = videoio::VideoWriter::new(p, fourcc, fps, size, false)?;
    if !w.is_opened()? {
        return Err(CvError::Unreadable { path: format!("{p} (cannot open for writing)") });
    }
    for f in frames {
        let m = mat_of(&f.data, f.width, f.height)?;
        w.write(&m)?;
    }
    w.release()?;
    Ok(())
}

/// Converts any frame to 8-bit grey (BGR luma weights; 16-bit scaled by 1/257).
pub fn to_gray8(frame: &Frame) -> Result<Gray8> {
    let (w, h, ch) = (frame.width(), frame.height(), frame.channels());
    let m: Mat = match frame.data() {
        FrameData::U8(v) => {
            if ch == 1 {
                return Ok(Gray8 { width: w, height: h, data: v.clone() });
            }
            mat_of(v, w * ch, h)?.reshape(ch as i32, h as i32)?.try_clone()?
        }
        FrameData::U16(v) => {
            let flat = Mat::new_rows_cols_with_data(h as i32, (w * ch) as i32, v.as_slice())?;
            let shaped = flat.reshape(ch as i32, h as i32)?;
            let mut eight = Mat::default();
            shaped.convert_to(&mut eight, core::CV_MAKETYPE(core::CV_8U, ch as i32), 1.0 / 257.0, 0.0)?;
            eight
        }
    };
    if ch == 1 {
        return gray_of(&m);
    }
    let mut g = Mat::default();
    let code = if ch == 4 { imgproc::COLOR_BGRA2GRAY } else { imgproc::COLOR_BGR2GRAY };
    imgproc::cvt_color_def(&m, &mut g, code)?;
    gray_of(&g)
}

/// Shrinks by an integer factor, keeping one pixel of each block (nearest: reads only 1/factor² of
/// the frame; the coarse pass needs location, not grey-level precision).
///
/// The pixels kept are those of OpenCV's `resize` with `INTER_NEAREST` (source index
/// `⌊i / (dst/src)⌋`, clamped), read straight from the borrowed frame without a copy.
pub fn downscale(img: GrayRef<'_>, factor: usize) -> Result<Gray8> {
    let (w, h) = ((img.width / factor.max(1)).max(1), (img.height / factor.max(1)).max(1));
    if img.data.len() < img.width * img.height || img.width == 0 || img.height == 0 {
        return Err(CvError::Unsupported(format!(
            "{}×{} image with {} samples",
            img.width,
            img.height,
            img.data.len()
        )));
    }
    let index = |dst: usize, src: usize| -> Vec<usize> {
        let inverse = 1.0 / (dst as f64 / src as f64);
        (0..dst).map(|i| ((i as f64 * inverse).floor() as usize).min(src - 1)).collect()
    };
    let (xs, ys) = (index(w, img.width), index(h, img.height));
    let mut data = Vec::with_capacity(w * h);
    for &y in &ys {
        let row = &img.data[y * img.width..(y + 1) * img.width];
        data.extend(xs.iter().map(|&x| row[x]));
    }
    Ok(Gray8 { width: w, height: h, data })
}

/// OpenCV's nearest-neighbour `resize` by the same factor (the reference for [`downscale`]).
pub fn downscale_opencv(img: GrayRef<'_>, factor: usize) -> Result<Gray8> {
    let src = mat_of(img.data, img.width, img.height)?;
    let mut dst = Mat::default();
    let size = Size::new((img.width / factor).max(1) as i32, (img.height / factor).max(1) as i32);
    imgproc::resize(&src, &mut dst, size, 0.0, 0.0, imgproc::INTER_NEAREST)?;
    gray_of(&dst)
}

/// A rectangular copy of part of an image.
pub fn crop(img: GrayRef<'_>, x: usize, y: usize, w: usize, h: usize) -> Gray8 {
    let mut data = Vec::with_capacity(w * h);
    for row in y..y + h {
        data.extend_from_slice(&img.data[row * img.width + x..row * img.width + x + w]);
    }
    Gray8 { width: w, height: h, data }
}

/// Gaussian smoothing with an odd kernel size (sigma derived by OpenCV).
pub fn gaussian_blur(img: &Gray8, ksize: i32) -> Result<Gray8> {
    let src = mat_of(&img.data, img.width, img.height)?;
    let mut dst = Mat::default();
    imgproc::gaussian_blur_def(&src, &mut dst, Size::new(ksize, ksize), 0.0)?;
    gray_of(&dst)
}

/// Otsu's threshold of an image.
pub fn otsu_threshold(img: &Gray8) -> Result<f64> {
    let src = mat_of(&img.data, img.width, img.height)?;
    let mut dst = Mat::default();
    Ok(imgproc::threshold(&src, &mut dst, 0.0, 255.0, imgproc::THRESH_BINARY | imgproc::THRESH_OTSU)?)
}

/// 255 where the value is above `level`, else 0.
pub fn binarize(img: &Gray8, level: f64) -> Result<Gray8> {
    let src = mat_of(&img.data, img.width, img.height)?;
    let mut dst = Mat::default();
    imgproc::threshold(&src, &mut dst, level, 255.0, imgproc::THRESH_BINARY)?;
    gray_of(&dst)
}

/// Contours of a binary image: outer boundaries and, with `holes`, the boundaries of holes in them.
pub fn find_contours(binary: &Gray8, holes: bool) -> Result<Vec<Contour>> {
    let src = mat_of(&binary.data, binary.width, binary.height)?;
    let mut contours: Vector<Vector<Point>> = Vector::new();
    let mut hierarchy: Vector<Vec4i> = Vector::new();
    let mode = if holes { imgproc::RETR_CCOMP } else { imgproc::RETR_EXTERNAL };
    imgproc::find_contours_with_hierarchy_def(&src, &mut contours, &mut hierarchy, mode, imgproc::CHAIN_APPROX_NONE)?;
    let mut out = Vec::with_capacity(contours.len());
    for (i, c) in contours.iter().enumerate() {
        let area_px = imgproc::contour_area_def(&c)?;
        let r = imgproc::bounding_rect(&c)?;
        let parent = hierarchy.get(i).ok().and_then(|h| usize::try_from(h[3]).ok());
        out.push(Contour {
            points: c.iter().map(|p| [p.x, p.y]).collect(),
            area_px,
            parent,
            bbox: [r.x, r.y, r.width, r.height],
        });
    }
    Ok(out)
}

/// Standard Hough lines `(rho_px, theta_rad, votes)` through the given points drawn into a
/// `width × height` image, for angles in the given `[min, max]` ranges (radians in `0‥π`), strongest first.
pub fn hough_lines(
    points: &[[i32; 2]],
    width: usize,
    height: usize,
    theta_step_rad: f64,
    min_votes: i32,
    theta_ranges: &[(f64, f64)],
) -> Result<Vec<(f64, f64, f64)>> {
    let mut img = Mat::new_rows_cols_with_default(height as i32, width as i32, core::CV_8UC1, Scalar::all(0.0))?;
    {
        let data = img.data_bytes_mut()?;
        for p in points {
            if p[0] >= 0 && p[1] >= 0 && (p[0] as usize) < width && (p[1] as usize) < height {
                data[p[1] as usize * width + p[0] as usize] = 255;
            }
        }
    }
    let mut out = Vec::new();
    for &(lo, hi) in theta_ranges {
        let mut lines: Vector<Vec3f> = Vector::new();
        imgproc::hough_lines(&img, &mut lines, 1.0, theta_step_rad, min_votes, 0.0, 0.0, lo, hi)?;
        out.extend(lines.iter().map(|l| (l[0] as f64, l[1] as f64, l[2] as f64)));
    }
    out.sort_by(|a, b| b.2.total_cmp(&a.2));
    Ok(out)
}

/// Hough circles `(x, y, r)` in px, strongest first, with radius in `r_min‥r_max`.
pub fn hough_circles(img: &Gray8, r_min: i32, r_max: i32, edge_threshold: f64, votes: f64) -> Result<Vec<[f64; 3]>> {
    let src = mat_of(&img.data, img.width, img.height)?;
    let mut circles: Vector<Vec3f> = Vector::new();
    let min_dist = (img.width.max(img.height)) as f64;
    imgproc::hough_circles(
        &src,
        &mut circles,
        imgproc::HOUGH_GRADIENT,
        1.0,
        min_dist,
        edge_threshold,
        votes,
        r_min,
        r_max,
    )?;
    Ok(circles.iter().map(|c| [c[0] as f64, c[1] as f64, c[2] as f64]).collect())
}

/// Writes an 8-bit grey image (format from the extension).
pub fn imwrite(path: &Path, img: &Gray8) -> Result<()> {
    let src = mat_of(&img.data, img.width, img.height)?;
    write_mat(path, &src)
}

fn write_mat(path: &Path, m: &impl core::ToInputArray) -> Result<()> {
    let p = path.to_str().ok_or_else(|| CvError::Unsupported(format!("path {}", path.display())))?;
    if imgcodecs::imwrite_def(p, m)? {
        Ok(())
    } else {
        Err(CvError::Unsupported(format!("cannot write {}", path.display())))
    }
}

/// How many threads OpenCV's own parallel loops may use (0: its default, one per core). A batch
/// that already keeps every core busy with one face per worker sets 1: OpenCV's threads would only
/// compete with the workers.
pub fn set_threads(n: usize) -> Result<()> {
    core::set_num_threads(if n == 0 { -1 } else { n as i32 })?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn downscale_keeps_the_pixels_opencv_keeps() {
        // Sizes divisible by the factor and not (the last partial block is dropped by both).
        for (w, h, k) in [(3264, 2448, 4), (1001, 777, 4), (640, 480, 3), (97, 13, 8), (5, 5, 1)] {
            let data: Vec<u8> = (0..w * h).map(|i| ((i * 2654435761usize) >> 13) as u8).collect();
            let img = GrayRef { width: w, height: h, data: &data };
            assert_eq!(downscale(img, k).unwrap(), downscale_opencv(img, k).unwrap(), "{w}×{h} by {k}");
        }
    }
}

/// The inner corners of a chessboard plate found in an image, and how sharp its edges are.
#[derive(Clone, Debug, PartialEq)]
pub struct Chessboard {
    /// Row-major over the inner corners (pixel-centre convention), refined to sub-pixel.
    pub corners_px: Vec<[f64; 2]>,
    /// The average width of the edges' rise from 10 % to 90 % of the contrast, px.
    pub edge_width_px: f64,
}

/// Which of OpenCV's chessboard detectors found a board.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Detector {
    /// `findChessboardCorners`: quads from an adaptive threshold (fast on clean plates).
    Quads,
    /// `findChessboardCornersSB`: the localized Radon transform (robust to blur, noise,
    /// uneven light and strong perspective, as in hand-held photographs).
    Sector,
}

impl Detector {
    pub fn opencv_name(self) -> &'static str {
        match self {
            Detector::Quads => "findChessboardCorners",
            Detector::Sector => "findChessboardCornersSB",
        }
    }
}

/// What a search for a `cols` × `rows` board found.
#[derive(Clone, Debug, PartialEq)]
pub enum BoardSearch {
    Found(Chessboard, Detector),
    /// Next to no contrast: a covered lens, no light, an empty field. The spread of grey levels.
    Blank {
        spread: f64,
    },
    /// A chessboard runs over the frame's border: `seen` inner corners (across, down) are
    /// visible, and the side(s) it touches.
    CutOff {
        seen: [usize; 2],
        sides: Vec<&'static str>,
    },
    /// A whole chessboard larger than asked: `seen` inner corners (across, down), as when
    /// targets.csv counts inner corners where it should count squares.
    OtherSize {
        seen: [usize; 2],
    },
    /// Only part of the board found, away from the frame's border: `seen` inner corners of it
    /// (the rest too dark, blurred, glaring or covered).
    Partial {
        seen: [usize; 2],
    },
    /// Contrast but no chessboard either detector can find.
    NotFound,
}

/// Grey-level spread (10th to 90th percentile) under which a frame is taken as blank.
pub const BLANK_SPREAD: f64 = 12.0;

/// Searches the `cols` × `rows` inner corners of a chessboard with both of OpenCV's detectors
/// (on a copy reduced 4× for frames 1600 px wide or more), refines them at full resolution with
/// `cornerSubPix`, and when neither finds the board tells a blank frame, a board cut off by the
/// frame's border and a board of another size from no board at all.
pub fn search_chessboard(img: GrayRef<'_>, cols: usize, rows: usize) -> Result<BoardSearch> {
    use opencv::calib3d;
    let factor = if img.width >= 1600 { 4 } else { 1 };
    let small = if factor > 1 {
        downscale(img, factor)?
    } else {
        Gray8 { width: img.width, height: img.height, data: img.data.to_vec() }
    };
    let spread = {
        let mut hist = [0usize; 256];
        small.data.iter().for_each(|&v| hist[v as usize] += 1);
        let at = |q: f64| {
            let want = (q * small.data.len() as f64) as usize;
            let mut sum = 0;
            hist.iter().position(|&n| {
                sum += n;
                sum > want
            })
        };
        at(0.9).unwrap_or(0) as f64 - at(0.1).unwrap_or(0) as f64
    };
    if spread < BLANK_SPREAD {
        return Ok(BoardSearch::Blank { spread });
    }
    let small_mat = mat_of(&small.data, small.width, small.height)?;
    let pattern = Size::new(cols as i32, rows as i32);
    let mut found = Vector::<core::Point2f>::new();
    let quads = calib3d::CALIB_CB_ADAPTIVE_THRESH | calib3d::CALIB_CB_NORMALIZE_IMAGE;
    let sector = calib3d::CALIB_CB_NORMALIZE_IMAGE | calib3d::CALIB_CB_EXHAUSTIVE | calib3d::CALIB_CB_ACCURACY;
    let detector =
        if calib3d::find_chessboard_corners(&small_mat, pattern, &mut found, quads)? && found.len() == cols * rows {
            Detector::Quads
        } else if calib3d::find_chessboard_corners_sb(&small_mat, pattern, &mut found, sector)?
            && found.len() == cols * rows
        {
            Detector::Sector
        } else {
            return what_is_there(&small_mat, &small, [cols, rows]);
        };
    let board = refine(img, &found, factor, pattern)?;
    Ok(BoardSearch::Found(board, detector))
}

/// Neither detector found the board asked for: the largest board the sector detector sees.
fn what_is_there(small: &impl core::ToInputArray, pixels: &Gray8, asked: [usize; 2]) -> Result<BoardSearch> {
    let (width, height) = (pixels.width, pixels.height);
    use opencv::calib3d;
    let mut corners = Vector::<core::Point2f>::new();
    let mut meta = Mat::default();
    let flags = calib3d::CALIB_CB_NORMALIZE_IMAGE | calib3d::CALIB_CB_EXHAUSTIVE | calib3d::CALIB_CB_LARGER;
    if !calib3d::find_chessboard_corners_sb_with_meta(small, Size::new(3, 3), &mut corners, flags, &mut meta)?
        || corners.len() < 9
    {
        return Ok(BoardSearch::NotFound);
    }
    // The meta array has one element per inner corner of the board found, rows × cols.
    let seen = [meta.cols().max(0) as usize, meta.rows().max(0) as usize];
    let (mut x0, mut y0, mut x1, mut y1) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
    for p in corners.iter() {
        (x0, y0, x1, y1) = (x0.min(p.x), y0.min(p.y), x1.max(p.x), y1.max(p.y));
    }
    // A whole board keeps one square of white around its outer corners inside the frame.
    let square = ((x1 - x0) / (seen[0].max(2) - 1) as f32).min((y1 - y0) / (seen[1].max(2) - 1) as f32).max(2.0);
    // What the detector took for corners must be a chessboard's: at each, the diagonal quadrants
    // alike and the two diagonals apart (a saddle). A grid of circles or dots gives points whose
    // surroundings are alike all round.
    if !saddles(pixels, &corners, square) {
        return Ok(BoardSearch::NotFound);
    }
    let (w, h) = (width as f32, height as f32);
    let sides: Vec<&'static str> = [
        (x0 < 1.5 * square, "left"),
        (x1 > w - 1.5 * square, "right"),
        (y0 < 1.5 * square, "top"),
        (y1 > h - 1.5 * square, "bottom"),
    ]
    .into_iter()
    .filter_map(|(t, s)| t.then_some(s))
    .collect();
    // Either orientation: the detectors find a board turned by 90° too.
    let sorted = |v: [usize; 2]| [v[0].min(v[1]), v[0].max(v[1])];
    let (s, a) = (sorted(seen), sorted(asked));
    // Said the way round it was asked for (across the longer side first when it was).
    let seen = if (asked[0] >= asked[1]) == (seen[0] >= seen[1]) { seen } else { [seen[1], seen[0]] };
    Ok(if !sides.is_empty() {
        BoardSearch::CutOff { seen, sides }
    } else if s[0] >= a[0] && s[1] >= a[1] {
        BoardSearch::OtherSize { seen }
    } else {
        BoardSearch::Partial { seen }
    })
}

/// Whether most of `corners` are chessboard corners: the grey at a third of a square along each
/// diagonal is light on one diagonal and dark on the other, by at least a quarter of the frame's
/// spread of grey.
fn saddles(img: &Gray8, corners: &Vector<core::Point2f>, square: f32) -> bool {
    let at = |x: f32, y: f32| -> f64 {
        let (c, r) = (x.round() as i64, y.round() as i64);
        if c < 0 || r < 0 || c >= img.width as i64 || r >= img.height as i64 {
            return f64::NAN;
        }
        img.data[r as usize * img.width + c as usize] as f64
    };
    let mut sorted = img.data.clone();
    sorted.sort_unstable();
    let q = |f: f64| sorted[((sorted.len() - 1) as f64 * f) as usize] as f64;
    let spread = q(0.95) - q(0.05);
    let o = square / 3.0;
    let (mut good, mut n) = (0usize, 0usize);
    for p in corners.iter() {
        let (a, b) = (at(p.x + o, p.y + o) + at(p.x - o, p.y - o), at(p.x + o, p.y - o) + at(p.x - o, p.y + o));
        if a.is_nan() || b.is_nan() {
            continue;
        }
        n += 1;
        if (a - b).abs() / 2.0 > 0.25 * spread {
            good += 1;
        }
    }
    n > 0 && good * 2 > n
}

/// Back to full-resolution pixel centres (a reduced pixel k covers full pixels k·f … k·f + f − 1),
/// then `cornerSubPix` and the edges' sharpness at full resolution.
fn refine(img: GrayRef<'_>, found: &Vector<core::Point2f>, factor: usize, pattern: Size) -> Result<Chessboard> {
    use opencv::calib3d;
    let full = mat_of(img.data, img.width, img.height)?;
    let f = factor as f32;
    let mut corners = Vector::<core::Point2f>::new();
    for p in found.iter() {
        corners.push(core::Point2f::new((p.x + 0.5) * f - 0.5, (p.y + 0.5) * f - 0.5));
    }
    // A search window well inside one square: a quarter of the corners' spacing.
    let spacing = {
        let a = corners.get(0)?;
        let b = corners.get(1)?;
        ((a.x - b.x).hypot(a.y - b.y) as f64).max(8.0)
    };
    let half = ((spacing / 4.0) as i32).clamp(3, 40);
    let criteria = core::TermCriteria::new(core::TermCriteria_COUNT + core::TermCriteria_EPS, 100, 1e-4)?;
    imgproc::corner_sub_pix(&full, &mut corners, Size::new(half, half), Size::new(-1, -1), criteria)?;
    let mut sharpness = Mat::default();
    let s = calib3d::estimate_chessboard_sharpness(&full, pattern, &corners, 0.8, false, &mut sharpness)?;
    Ok(Chessboard { corners_px: corners.iter().map(|p| [p.x as f64, p.y as f64]).collect(), edge_width_px: s[0] })
}

/// The board when [`search_chessboard`] finds it, None otherwise.
pub fn find_chessboard(img: GrayRef<'_>, cols: usize, rows: usize) -> Result<Option<Chessboard>> {
    Ok(match search_chessboard(img, cols, rows)? {
        BoardSearch::Found(b, _) => Some(b),
        _ => None,
    })
}
