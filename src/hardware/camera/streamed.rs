//! The station's camera over a [`CameraDevice`]: the mode asked and read back, every control set
//! and proven, and a capture that takes the first frame exposed at least `settle_ms` after the
//! stage's READY.
//!
//! Opening ([`StreamedCamera::open`]):
//! 1. the identity the source expects (`expect_path`, `expect_serial`), else refused;
//! 2. the mode (format, size, frame rate) asked and read back, else refused with both modes;
//! 3. the configured controls: automatic modes first (they would override the manual values),
//!    then the rest; each read back, a mismatch refused with the value asked and the value got;
//! 4. in continuous streaming, the stream started and the controls read again (some cameras turn
//!    automatic exposure back on when streaming starts).
//!
//! Capturing ([`Camera::capture`]): buffers whose exposure began before READY + `settle_ms` are
//! discarded (drivers keep several frames queued whatever the application asks); timestamps that
//! stop advancing are a fault, never a guess. In `per_capture` streaming the camera streams only
//! while it captures, holding one of its bus's permits.

use super::device::{is_automatic, Buffer, CameraDevice, ControlInfo, DeviceError, Identity, Mode};
use super::{CameraError, CameraSource, FrameInfo, Shot};
use crate::frame::Frame;
use crate::hardware::clock::Clock;
use serde::{Deserialize, Serialize};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

/// When the cameras stream.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Streaming {
    /// From open to close: the fastest capture, the most USB bandwidth.
    #[default]
    Continuous,
    /// Only while capturing, at most `streams_per_bus` cameras of one bus at a time.
    PerCapture,
}

impl Streaming {
    pub fn name(self) -> &'static str {
        match self {
            Streaming::Continuous => "continuous",
            Streaming::PerCapture => "per_capture",
        }
    }
}

/// The streams one USB bus allows at once (cameras that share a hub share one of these).
pub struct BusPermits {
    limit: usize,
    used: Mutex<usize>,
    cv: Condvar,
}

impl BusPermits {
    pub fn new(limit: usize) -> Arc<Self> {
        Arc::new(Self { limit: limit.max(1), used: Mutex::new(0), cv: Condvar::new() })
    }

    fn acquire(self: &Arc<Self>) -> Permit {
        let mut used = self.used.lock().unwrap_or_else(|p| p.into_inner());
        while *used >= self.limit {
            used = self.cv.wait(used).unwrap_or_else(|p| p.into_inner());
        }
        *used += 1;
        Permit(self.clone())
    }
}

struct Permit(Arc<BusPermits>);

impl Drop for Permit {
    fn drop(&mut self) {
        let mut used = self.0.used.lock().unwrap_or_else(|p| p.into_inner());
        *used = used.saturating_sub(1);
        self.0.cv.notify_one();
    }
}

/// How the station captures, for every camera.
#[derive(Clone)]
pub struct CaptureOptions {
    /// The first frame taken began its exposure at least this long after READY.
    pub settle: Duration,
    /// Longest wait for one buffer (station time).
    pub timeout: Duration,
    pub streaming: Streaming,
    /// Per-capture streaming: the permits of the camera's bus.
    pub permits: Option<Arc<BusPermits>>,
    pub clock: Arc<dyn Clock>,
}

/// Buffers discarded in one capture before the camera is declared stuck.
pub const MAX_DISCARDED: u32 = 64;
/// Consecutive buffers with a timestamp that does not advance before it is a fault.
pub const FROZEN_AFTER: u32 = 3;

/// A camera's settings as they were proven: what a run and a calibration record.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraSettings {
    pub camera: usize,
    pub identity: Identity,
    pub backend: String,
    pub mode: Mode,
    pub streaming: Streaming,
    /// Every control the device has, with its value.
    pub controls: Vec<ControlInfo>,
    /// 12 hex digits over the mode and the configured controls' values (the settings that move
    /// an edge); equal hashes mean equal settings.
    pub hash: String,
}

/// The hash of a mode and controls: SHA-256 over `FOURCC WxH fps;name=value;…` (names sorted).
pub fn settings_hash(mode: &Mode, controls: &[(String, i64)]) -> String {
    use sha2::Digest;
    let mut sorted: Vec<&(String, i64)> = controls.iter().collect();
    sorted.sort();
    let mut text = format!("{} {}x{} {}", mode.fourcc, mode.width_px, mode.height_px, mode.fps);
    for (n, v) in sorted {
        text.push_str(&format!(";{n}={v}"));
    }
    let digest = sha2::Sha256::digest(text.as_bytes());
    digest.iter().take(6).map(|b| format!("{b:02x}")).collect()
}

/// Whether `id` is the device `source` expects: a video-capture node, at the expected by-path
/// link, with the expected serial.
pub fn check_identity(camera: usize, source: &CameraSource, id: &Identity) -> Result<(), CameraError> {
    let failed = |message: String| CameraError::Failed { camera, source_name: source.source.clone(), message };
    if !id.capture {
        return Err(failed(format!("{} is not a video-capture node", id.node)));
    }
    if let Some(want) = &source.expect_path {
        let got = id.by_path.as_deref().unwrap_or("no by-path link");
        if got != want.as_str() {
            return Err(failed(format!("identity: expected path {want}, this device is at {got}")));
        }
    }
    if let Some(want) = &source.expect_serial {
        let got = id.serial.as_deref().unwrap_or("no serial");
        if got != want.as_str() {
            return Err(failed(format!("identity: expected serial {want}, this device has {got}")));
        }
    }
    Ok(())
}

/// A camera on a device, set up and proven.
pub struct StreamedCamera {
    camera: usize,
    source: CameraSource,
    device: Box<dyn CameraDevice>,
    opts: CaptureOptions,
    mode: Mode,
    last_timestamp: Option<Duration>,
}

impl StreamedCamera {
    /// Sets camera `camera` up on `device` as `source` asks, or refuses it with the cause.
    pub fn open(
        camera: usize,
        source: &CameraSource,
        device: Box<dyn CameraDevice>,
        opts: CaptureOptions,
    ) -> Result<Self, CameraError> {
        let mut cam = Self { camera, source: source.clone(), device, opts, mode: source.mode(), last_timestamp: None };
        cam.check_identity()?;
        cam.apply_mode()?;
        cam.apply_controls()?;
        if cam.opts.streaming == Streaming::Continuous {
            cam.start_stream()?;
            cam.verify("after streaming started")?;
        }
        let hash = cam.settings().hash;
        tracing::info!(
            "camera {camera}: {} through {}, {}, controls {hash}",
            cam.device.identity().node,
            cam.device.backend(),
            cam.mode,
        );
        Ok(cam)
    }

    fn failed(&self, message: String) -> CameraError {
        CameraError::Failed { camera: self.camera, source_name: self.source.source.clone(), message }
    }

    fn check_identity(&self) -> Result<(), CameraError> {
        check_identity(self.camera, &self.source, self.device.identity())
    }

    fn apply_mode(&mut self) -> Result<(), CameraError> {
        let asked = self.source.mode();
        let got = self.device.set_mode(&asked).map_err(|e| self.failed(format!("mode {asked}: {e}")))?;
        if !got.same_size(&asked) {
            return Err(self.failed(format!("mode: asked {asked}, the camera delivers {got}")));
        }
        if asked.fps > 0 && got.fps > 0 && got.fps != asked.fps {
            return Err(self.failed(format!("mode: asked {asked}, the camera delivers {got}")));
        }
        self.mode = Mode { fps: if got.fps > 0 { got.fps } else { asked.fps }, ..got };
        Ok(())
    }

    fn apply_controls(&mut self) -> Result<(), CameraError> {
        let (auto, manual): (Vec<_>, Vec<_>) = self.source.controls.iter().partition(|(n, _)| is_automatic(n));
        for (name, value) in auto.into_iter().chain(manual) {
            self.device.set_control(name, *value).map_err(|e| self.failed(e.to_string()))?;
        }
        self.verify("")
    }

    /// Reads every configured control back; a value other than the one asked is refused.
    fn verify(&mut self, when: &str) -> Result<(), CameraError> {
        let wanted: Vec<(String, i64)> = self.source.controls.iter().map(|(n, v)| (n.clone(), *v)).collect();
        for (name, value) in wanted {
            let got = self.device.get_control(&name).map_err(|e| self.failed(e.to_string()))?;
            if got != value {
                let when = if when.is_empty() { String::new() } else { format!(" {when}") };
                return Err(CameraError::Settings {
                    camera: self.camera,
                    source_name: self.source.source.clone(),
                    message: format!("control {name}: asked {value}, got {got}{when}"),
                });
            }
        }
        Ok(())
    }

    fn start_stream(&mut self) -> Result<(), CameraError> {
        self.device.stream_on().map_err(|e| match e {
            DeviceError::Bandwidth => CameraError::Bandwidth {
                camera: self.camera,
                bus: self.device.identity().bus.clone().unwrap_or_else(|| "unknown".into()),
                others: Vec::new(),
            },
            e => self.failed(format!("stream start: {e}")),
        })
    }

    /// The settings as the device reports them now.
    pub fn settings(&mut self) -> CameraSettings {
        let controls = self.device.controls().unwrap_or_default();
        let configured: Vec<(String, i64)> = self
            .source
            .controls
            .keys()
            .map(|n| (n.clone(), controls.iter().find(|c| &c.name == n).map_or(i64::MIN, |c| c.value)))
            .collect();
        CameraSettings {
            camera: self.camera,
            identity: self.device.identity().clone(),
            backend: self.device.backend(),
            mode: self.mode.clone(),
            streaming: self.opts.streaming,
            hash: settings_hash(&self.mode, &configured),
            controls,
        }
    }

    pub fn identity(&self) -> &Identity {
        self.device.identity()
    }

    /// The first buffer exposed at or after `threshold` (device clock); older ones are counted.
    fn fresh_buffer(&mut self, threshold: Duration) -> Result<(Buffer, u32), CameraError> {
        let mut discarded = 0u32;
        let mut frozen = 0u32;
        loop {
            let b = self.device.dequeue(self.opts.timeout).map_err(|e| match e {
                DeviceError::Timeout(ms) => CameraError::Timeout {
                    camera: self.camera,
                    source_name: self.source.source.clone(),
                    timeout_ms: ms,
                },
                e => self.failed(e.to_string()),
            })?;
            if let Some(last) = self.last_timestamp {
                if b.timestamp <= last {
                    frozen += 1;
                    if frozen >= FROZEN_AFTER {
                        return Err(CameraError::Stale {
                            camera: self.camera,
                            source_name: self.source.source.clone(),
                            message: format!(
                                "frame timestamps do not advance ({FROZEN_AFTER} buffers at {:.3} s): no frame can be proven to follow the stage's stop",
                                b.timestamp.as_secs_f64()
                            ),
                        });
                    }
                } else {
                    frozen = 0;
                }
            }
            self.last_timestamp = Some(b.timestamp);
            if b.timestamp >= threshold {
                return Ok((b, discarded));
            }
            discarded += 1;
            if discarded >= MAX_DISCARDED {
                return Err(CameraError::Stale {
                    camera: self.camera,
                    source_name: self.source.source.clone(),
                    message: format!("{discarded} buffers in a row exposed before the stage's stop"),
                });
            }
        }
    }

    fn decode(&self, b: &Buffer) -> Result<Frame, CameraError> {
        let (w, h) = (self.mode.width_px as usize, self.mode.height_px as usize);
        let frame = match self.mode.fourcc.as_str() {
            "MJPG" | "JPEG" => crate::codec::decode_jpeg_gray(&b.bytes, &self.source.source, &Default::default())
                .map_err(|e| self.failed(format!("frame {}: {e}", b.sequence)))?,
            "GREY" => {
                Frame::gray8(w, h, b.bytes.clone()).map_err(|e| self.failed(format!("frame {}: {e}", b.sequence)))?
            }
            "YUYV" => {
                let y: Vec<u8> = b.bytes.iter().step_by(2).copied().collect();
                Frame::gray8(w, h, y).map_err(|e| self.failed(format!("frame {}: {e}", b.sequence)))?
            }
            other => return Err(self.failed(format!("cannot decode format {other}"))),
        };
        if (frame.width(), frame.height()) != (w, h) {
            return Err(self.failed(format!(
                "mode: asked {}, frame {} decodes to {}×{}",
                self.mode,
                b.sequence,
                frame.width(),
                frame.height()
            )));
        }
        Ok(frame)
    }
}

/// Fraction of pixels at full scale, on a sparse grid.
pub fn clipped_fraction(frame: &Frame) -> f64 {
    let (w, h) = (frame.width(), frame.height());
    if w == 0 || h == 0 {
        return 0.0;
    }
    let (mut clipped, mut n) = (0usize, 0usize);
    for row in (0..h).step_by((h / 128).max(1)) {
        for col in (0..w).step_by((w / 128).max(1)) {
            if frame.gray_at(col, row) >= 254.5 {
                clipped += 1;
            }
            n += 1;
        }
    }
    clipped as f64 / n.max(1) as f64
}

impl crate::hardware::Camera for StreamedCamera {
    fn capture(&mut self, ready_at: Duration) -> Result<Shot, CameraError> {
        let since_ready = self.opts.clock.elapsed().saturating_sub(ready_at);
        let ready_dev = self.device.now().saturating_sub(since_ready);
        let threshold = ready_dev + self.opts.settle;
        let permit = match (&self.opts.streaming, &self.opts.permits) {
            (Streaming::PerCapture, Some(p)) => Some(p.acquire()),
            _ => None,
        };
        if !self.device.streaming() {
            self.start_stream()?;
            if self.opts.streaming == Streaming::PerCapture {
                if let Err(e) = self.verify("after streaming started") {
                    // Nothing is measured with settings other than those proven.
                    let _ = self.device.stream_off();
                    return Err(e);
                }
            }
        }
        let taken = self.fresh_buffer(threshold);
        if self.opts.streaming == Streaming::PerCapture {
            let _ = self.device.stream_off();
        }
        drop(permit);
        let (b, discarded) = taken?;
        let frame = self.decode(&b)?;
        let clipped = clipped_fraction(&frame);
        let frame = super::check_frame(self.camera, &self.source.source, frame)?;
        Ok(Shot {
            frame,
            info: FrameInfo {
                sequence: Some(b.sequence),
                timestamp_us: Some(b.timestamp.as_micros() as u64),
                exposed_after_ready_ms: Some(b.timestamp.saturating_sub(ready_dev).as_secs_f64() * 1000.0),
                stale_discarded: discarded,
                clipped_fraction: clipped,
            },
        })
    }

    fn describe(&self) -> String {
        format!("camera {} ({})", self.camera, self.source.source)
    }

    fn verify_settings(&mut self) -> Result<(), CameraError> {
        self.verify("since the last check")
    }

    fn settings(&mut self) -> Option<CameraSettings> {
        Some(StreamedCamera::settings(self))
    }
}
