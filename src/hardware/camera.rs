//! Cameras. [`OpenCvCamera`] reads a device (index or path), a video file or an image sequence with
//! OpenCV's VideoCapture on a thread of its own (`camera-N`), so that a hung driver becomes a
//! timeout instead of a hung station. Every captured frame is checked for being black (lens cap,
//! light off, sensor dead).

use super::Camera;
use crate::analysis::cv::{Captured, VideoSource};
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
}

/// Where a camera's frames come from, as written in `config/station.toml`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSource {
    /// `sim`, a device index (`0`), a device path (`/dev/video2`), a video file or an image sequence.
    pub source: String,
    #[serde(default = "default_width")]
    pub width_px: u32,
    #[serde(default = "default_height")]
    pub height_px: u32,
    #[serde(default = "default_fourcc")]
    pub fourcc: String,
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

impl CameraSource {
    pub fn sim() -> Self {
        Self { source: "sim".into(), width_px: default_width(), height_px: default_height(), fourcc: default_fourcc() }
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
    fn capture(&mut self) -> Result<Frame, CameraError> {
        let name = self.source.source.clone();
        let failed = |message: String| CameraError::Failed { camera: self.camera, source_name: name.clone(), message };
        let (tx, rx) = mpsc::channel();
        self.requests.send(tx).map_err(|_| failed("its capture thread has ended".into()))?;
        match rx.recv_timeout(self.timeout) {
            Ok(Ok(frame)) => check_frame(self.camera, &name, frame),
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
    fn capture(&mut self) -> Result<Frame, CameraError> {
        let f = self.frames.get(self.next % self.frames.len().max(1)).ok_or_else(|| CameraError::Failed {
            camera: self.camera,
            source_name: "still frames".into(),
            message: "no frames to hand out".into(),
        })?;
        self.next += 1;
        Ok(Frame::clone(f))
    }

    fn describe(&self) -> String {
        format!("camera {} ({} still frames)", self.camera, self.frames.len())
    }
}
