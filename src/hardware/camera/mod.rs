//! Cameras. A device (a V4L2 node named by `/dev/v4l/by-path/…`, or a simulated `fake:` scenario)
//! is a [`device::CameraDevice`] driven by [`streamed::StreamedCamera`]: mode, controls and fresh
//! frames proven. [`OpenCvCamera`] reads video files and image sequences (replays) with OpenCV's
//! VideoCapture on a thread of its own (`camera-N`), so that a stuck decoder becomes a timeout
//! instead of a hung station. Every captured frame is checked for being black (lens cap, light
//! off, sensor dead).

pub mod device;
pub mod still;
pub mod streamed;
pub mod v4l2;

use super::Camera;
use crate::cv::{Captured, VideoSource};
use crate::frame::Frame;
use serde::{Deserialize, Serialize};
use std::sync::mpsc;
use std::time::Duration;
use thiserror::Error;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum CameraError {
    #[error("camera {camera} ({source_name}): no frame within {timeout_ms} ms")]
    Timeout { camera: usize, source_name: String, timeout_ms: u64 },
    #[error("camera {camera} ({source_name}): black frame (mean grey {mean:.1}): lens cap, light or sensor")]
    Black { camera: usize, source_name: String, mean: f64 },
    #[error("camera {camera} ({source_name}): {message}")]
    Failed { camera: usize, source_name: String, message: String },
    /// A control read back with another value than the one set (a `camera settings` fault).
    #[error("camera {camera} ({source_name}): {message}")]
    Settings { camera: usize, source_name: String, message: String },
    /// The bus refused the stream (ENOSPC at stream start).
    #[error("camera {camera}: USB bandwidth exhausted (stream refused), {}", sharing(bus, others))]
    Bandwidth { camera: usize, bus: String, others: Vec<usize> },
    /// The device answered ENODEV or EIO: unplugged, or it stopped answering.
    #[error("camera {camera} ({source_name}): gone from {by_path} ({cause}): plug it in again; the station reopens it when it is back")]
    Gone { camera: usize, source_name: String, by_path: String, cause: String },
    /// No frame can be proven to have been exposed after the stage's stop.
    #[error("camera {camera} ({source_name}): {message}")]
    Stale { camera: usize, source_name: String, message: String },
}

fn sharing(bus: &str, others: &[usize]) -> String {
    if others.is_empty() {
        return format!("alone on bus {bus}");
    }
    let list: Vec<String> = others.iter().map(|c| c.to_string()).collect();
    format!("shares bus {bus} with camera{} {}", if others.len() > 1 { "s" } else { "" }, list.join(", "))
}

impl CameraError {
    pub fn camera(&self) -> usize {
        match self {
            CameraError::Timeout { camera, .. }
            | CameraError::Black { camera, .. }
            | CameraError::Failed { camera, .. }
            | CameraError::Settings { camera, .. }
            | CameraError::Bandwidth { camera, .. }
            | CameraError::Stale { camera, .. }
            | CameraError::Gone { camera, .. } => *camera,
        }
    }

    /// The cause without the camera's name (for `camera N: FAIL cause`).
    pub fn cause(&self) -> String {
        let full = self.to_string();
        let prefix = format!("camera {}", self.camera());
        let rest = full.strip_prefix(&prefix).unwrap_or(&full);
        let rest = match rest.strip_prefix(" (") {
            Some(r) => r.split_once("): ").map_or(r, |(_, c)| c),
            None => rest.strip_prefix(": ").unwrap_or(rest),
        };
        rest.to_string()
    }
}

/// What is known of a captured frame besides its pixels.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FrameInfo {
    /// The driver's sequence number (None: a source without one). Drivers start counting again
    /// at every stream start.
    pub sequence: Option<u64>,
    /// The buffer's start of exposure on the device's clock, µs (unique per camera, unlike the
    /// sequence in per-capture streaming).
    pub timestamp_us: Option<u64>,
    /// Start of the frame's exposure after the stage's READY (its stamp less the camera's
    /// latency; None: unknown).
    pub exposed_after_ready_ms: Option<f64>,
    /// Buffers discarded as exposed before READY + settle (their stamp less the latency).
    pub stale_discarded: u32,
    /// Frames discarded because they did not agree with the frame before (the cube moving).
    #[serde(default)]
    pub moving_discarded: u32,
    /// Damaged buffers skipped (ERROR flag, empty, a JPEG that does not decode cleanly).
    #[serde(default)]
    pub damaged_skipped: u32,
    /// Fraction of pixels at full scale.
    pub clipped_fraction: f64,
}

/// A captured frame and what is known of it.
#[derive(Clone, Debug)]
pub struct Shot {
    pub frame: Frame,
    pub info: FrameInfo,
}

impl Shot {
    /// A frame from a source that knows nothing of its exposure (files, stills, renders).
    pub fn plain(frame: Frame) -> Self {
        let clipped_fraction = streamed::clipped_fraction(&frame);
        Self { frame, info: FrameInfo { clipped_fraction, ..Default::default() } }
    }
}

/// Where a camera's frames come from, as written in `config/station.toml`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSource {
    /// `sim`; a device (`/dev/v4l/by-path/…-video-index0`, recommended, or `/dev/videoN`); a
    /// simulated device `fake:SCENARIO.toml`; a video file or an image sequence (replays).
    pub source: String,
    /// The by-path link name this camera must be found at (whatever `source` says).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub expect_path: Option<String>,
    /// The serial number this camera must report.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub expect_serial: Option<String>,
    /// Controls by their kernel names (`v4l2-ctl --list-ctrls`), set at open and proven.
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub controls: std::collections::BTreeMap<String, i64>,
    #[serde(default = "default_width")]
    pub width_px: u32,
    #[serde(default = "default_height")]
    pub height_px: u32,
    #[serde(default = "default_fourcc")]
    pub fourcc: String,
    /// Frames per second asked (0: the device's default).
    #[serde(default = "default_fps")]
    pub fps: u32,
}

fn default_width() -> u32 {
    3264
}
fn default_height() -> u32 {
    2448
}
fn default_fourcc() -> String {
    "MJPG".into()
}
fn default_fps() -> u32 {
    15
}

/// What a source names.
#[derive(Clone, Debug, PartialEq)]
pub enum SourceKind {
    /// The simulated station renders the frames.
    Sim,
    /// A simulated device from a scenario file.
    Fake(std::path::PathBuf),
    /// A video node (`/dev/…`).
    Device(std::path::PathBuf),
    /// A video file or an image sequence, read with OpenCV.
    File(String),
}

impl CameraSource {
    pub fn sim() -> Self {
        Self {
            source: "sim".into(),
            expect_path: None,
            expect_serial: None,
            fps: default_fps(),
            controls: Default::default(),
            width_px: default_width(),
            height_px: default_height(),
            fourcc: default_fourcc(),
        }
    }
    /// A source named by `source` with the default mode.
    pub fn named(source: &str) -> Self {
        Self { source: source.into(), ..Self::sim() }
    }
    pub fn kind(&self) -> SourceKind {
        let s = self.source.as_str();
        if s == "sim" {
            SourceKind::Sim
        } else if let Some(p) = s.strip_prefix("fake:") {
            SourceKind::Fake(p.into())
        } else if s.starts_with("/dev/") {
            SourceKind::Device(s.into())
        } else if !s.is_empty() && s.chars().all(|c| c.is_ascii_digit()) {
            SourceKind::Device(format!("/dev/video{s}").into())
        } else {
            SourceKind::File(s.into())
        }
    }
    /// The mode asked.
    pub fn mode(&self) -> device::Mode {
        device::Mode { fourcc: self.fourcc.clone(), width_px: self.width_px, height_px: self.height_px, fps: self.fps }
    }
    pub fn is_sim(&self) -> bool {
        self.source == "sim"
    }
}

/// A frame is black when its mean grey is below this (the black platform alone reads about 12).
pub const BLACK_MEAN: f64 = 4.0;

/// Mean grey of a frame on a sparse grid of samples (fast on 8 Mpx).
pub fn mean_grey(frame: &Frame) -> f64 {
    let (w, h) = (frame.width(), frame.height());
    if w == 0 || h == 0 {
        return 0.0;
    }
    let (mut sum, mut n) = (0.0, 0usize);
    for row in (0..h).step_by((h / 64).max(1)) {
        for col in (0..w).step_by((w / 64).max(1)) {
            sum += frame.gray_at(col, row) as f64;
            n += 1;
        }
    }
    sum / n.max(1) as f64
}

/// Checks a captured frame; a black one becomes [`CameraError::Black`].
pub fn check_frame(camera: usize, source_name: &str, frame: Frame) -> Result<Frame, CameraError> {
    let mean = mean_grey(&frame);
    if mean < BLACK_MEAN {
        return Err(CameraError::Black { camera, source_name: source_name.to_string(), mean });
    }
    Ok(frame)
}

type Reply = Result<Frame, String>;

/// A camera read through OpenCV on its own thread.
pub struct OpenCvCamera {
    camera: usize,
    source: CameraSource,
    requests: mpsc::Sender<mpsc::Sender<Reply>>,
    timeout: Duration,
}

impl OpenCvCamera {
    /// Opens camera `camera` (1‥6) from `source`; fails at once when the source cannot be opened.
    pub fn open(camera: usize, source: &CameraSource, timeout: Duration) -> Result<Self, CameraError> {
        let failed = |message: String| CameraError::Failed { camera, source_name: source.source.clone(), message };
        let (req_tx, req_rx) = mpsc::channel::<mpsc::Sender<Reply>>();
        let (open_tx, open_rx) = mpsc::channel::<Result<(), String>>();
        let s = source.clone();
        std::thread::Builder::new()
            .name(format!("camera-{camera}"))
            .spawn(move || {
                let mut video = match VideoSource::open(&s.source, s.width_px, s.height_px, &s.fourcc) {
                    Ok(v) => {
                        let _ = open_tx.send(Ok(()));
                        v
                    }
                    Err(e) => {
                        let _ = open_tx.send(Err(e.to_string()));
                        return;
                    }
                };
                let name = s.source.clone();
                for reply in req_rx {
                    let frame = match video.read() {
                        Ok(Captured::Frame(f)) => Ok(f),
                        Ok(Captured::Jpeg(bytes)) => crate::codec::decode_jpeg_gray(&bytes, &name, &Default::default())
                            .map_err(|e| e.to_string()),
                        Err(e) => Err(e.to_string()),
                    };
                    let _ = reply.send(frame);
                }
            })
            .map_err(|e| failed(format!("cannot start its thread: {e}")))?;
        match open_rx.recv_timeout(timeout.max(Duration::from_secs(5))) {
            Ok(Ok(())) => Ok(Self { camera, source: source.clone(), requests: req_tx, timeout }),
            Ok(Err(e)) => Err(failed(e)),
            Err(_) => Err(CameraError::Timeout {
                camera,
                source_name: source.source.clone(),
                timeout_ms: timeout.as_millis() as u64,
            }),
        }
    }
}

impl Camera for OpenCvCamera {
    fn capture(&mut self, _ready_at: Duration) -> Result<Shot, CameraError> {
        let name = self.source.source.clone();
        let failed = |message: String| CameraError::Failed { camera: self.camera, source_name: name.clone(), message };
        let (tx, rx) = mpsc::channel();
        self.requests.send(tx).map_err(|_| failed("its capture thread has ended".into()))?;
        match rx.recv_timeout(self.timeout) {
            Ok(Ok(frame)) => check_frame(self.camera, &name, frame).map(Shot::plain),
            Ok(Err(e)) => Err(failed(e)),
            Err(_) => Err(CameraError::Timeout {
                camera: self.camera,
                source_name: name.clone(),
                timeout_ms: self.timeout.as_millis() as u64,
            }),
        }
    }

    fn describe(&self) -> String {
        format!("camera {} ({})", self.camera, self.source.source)
    }
}

/// A camera that hands out a fixed set of frames in turn (replays, benchmarks, demonstrations).
pub struct StillCamera {
    pub camera: usize,
    pub frames: Vec<std::sync::Arc<Frame>>,
    next: usize,
}

impl StillCamera {
    pub fn new(camera: usize, frames: Vec<std::sync::Arc<Frame>>) -> Self {
        Self { camera, frames, next: 0 }
    }
}

impl Camera for StillCamera {
    fn capture(&mut self, _ready_at: Duration) -> Result<Shot, CameraError> {
        let f = self.frames.get(self.next % self.frames.len().max(1)).ok_or_else(|| CameraError::Failed {
            camera: self.camera,
            source_name: "still frames".into(),
            message: "no frames to hand out".into(),
        })?;
        self.next += 1;
        Ok(Shot::plain(Frame::clone(f)))
    }

    fn describe(&self) -> String {
        format!("camera {} ({} still frames)", self.camera, self.frames.len())
    }
}
