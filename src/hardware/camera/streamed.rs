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
//! Capturing ([`Camera::capture`]) takes consecutive buffers after the stage's READY and measures
//! one only when three proofs hold:
//! 1. **its stamp**, less the camera's latency (measured by `cubeqc cameras latency`, else one
//!    frame period plus the exposure), lies `settle_ms` or more after READY: drivers keep frames
//!    queued whatever the application asks, and uvcvideo stamps a frame's first USB packet, not
//!    its exposure (frames older are counted *stale*);
//! 2. **its image** agrees with the frame before it within `cameras.still_px` and its edges lie
//!    inside the stamped focus band ([`super::still`]): a frame exposed while the stage moved is
//!    displaced and smeared (counted *moving*);
//! 3. **its light**: the platform's and the face's grey stay inside `cameras.level_band` of the
//!    levels stamped at commissioning. uvcvideo answers most control reads from its cache, so a
//!    camera whose firmware switched automatic exposure on again shows it only here: a `camera
//!    settings` fault.
//!
//! A buffer flagged ERROR, empty, or whose JPEG does not decode cleanly is skipped and counted
//! (*damaged*); `cameras.max_damaged_in_row` in a row are a camera fault. Timestamps that stop
//! advancing are a fault, never a guess. ENODEV or EIO is [`CameraError::Gone`]; the camera is
//! then reopened at its by-path link by [`Camera::reconnect`] once it is back. In `per_capture`
//! streaming the camera streams only while it captures, holding one of its USB link's permits,
//! and the first frame after each stream start is never measured.

use super::device::{is_automatic, Buffer, CameraDevice, ControlInfo, DeviceError, Identity, Mode};
use super::still::{self, CameraStamp, Look};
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
    /// Two consecutive frames agree within this (px at full scale) when the cube is at rest.
    pub still_px: f64,
    /// Damaged buffers in a row that make a camera fault.
    pub max_damaged_in_row: u32,
    /// The band the platform's and the face's grey may move around their stamps.
    pub level_band: f64,
}

impl CaptureOptions {
    /// The options of `[cameras]` for cameras on `clock`.
    pub fn from_config(cfg: &crate::station::config::CamerasConfig, clock: Arc<dyn Clock>) -> Self {
        Self {
            settle: Duration::from_millis(cfg.settle_ms),
            timeout: Duration::from_millis(cfg.timeout_ms),
            streaming: cfg.streaming,
            permits: None,
            clock,
            still_px: cfg.still_px,
            max_damaged_in_row: cfg.max_damaged_in_row,
            level_band: cfg.level_band,
        }
    }
}

/// Buffers discarded in one capture before the camera is declared stuck.
pub const MAX_DISCARDED: u32 = 64;
/// Frames in one capture that find no still partner before the cube is declared never at rest.
pub const MAX_MOVING: u32 = 24;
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
    /// What commissioning stamped for this camera.
    stamp: CameraStamp,
    /// Opens the device again at its by-path link (None: a device that cannot come back).
    reopen: Option<Reopen>,
    /// The device answered ENODEV or EIO: nothing is captured until it is reopened.
    gone: Option<String>,
    /// Controls the camera rounded: (name, asked, kept), logged once.
    rounded: Vec<(String, i64, i64)>,
}

/// How a camera's device is opened again after a replug.
pub type Reopen = Box<dyn FnMut() -> Result<Box<dyn CameraDevice>, DeviceError> + Send>;

/// The kernel's names of `auto_exposure`'s menu (`v4l2_ctrl_get_menu`, V4L2_CID_EXPOSURE_AUTO).
pub fn auto_exposure_name(value: i64) -> &'static str {
    match value {
        0 => "Auto Mode",
        1 => "Manual Mode",
        2 => "Shutter Priority Mode",
        3 => "Aperture Priority Mode",
        _ => "unknown mode",
    }
}

impl StreamedCamera {
    /// Sets camera `camera` up on `device` as `source` asks, or refuses it with the cause.
    pub fn open(
        camera: usize,
        source: &CameraSource,
        device: Box<dyn CameraDevice>,
        opts: CaptureOptions,
    ) -> Result<Self, CameraError> {
        let mut cam = Self {
            camera,
            source: source.clone(),
            device,
            opts,
            mode: source.mode(),
            last_timestamp: None,
            stamp: CameraStamp::default(),
            reopen: None,
            gone: None,
            rounded: Vec::new(),
        };
        cam.set_up()?;
        let hash = cam.settings().hash;
        tracing::info!(
            "camera {camera}: {} through {}, {}, controls {hash}",
            cam.device.identity().node,
            cam.device.backend(),
            cam.mode,
        );
        Ok(cam)
    }

    /// Identity, mode, controls and (continuous streaming) the stream, each proven.
    fn set_up(&mut self) -> Result<(), CameraError> {
        self.check_identity()?;
        self.apply_mode()?;
        self.apply_controls()?;
        self.check_manual_exposure()?;
        if self.opts.streaming == Streaming::Continuous {
            self.start_stream()?;
            self.verify("after streaming started")?;
        }
        Ok(())
    }

    /// How the device is opened again after it was unplugged.
    pub fn with_reopen(mut self, reopen: Reopen) -> Self {
        self.reopen = Some(reopen);
        self
    }

    /// A camera whose automatic exposure is on measures nothing: the light of every face would
    /// be the camera's choice.
    fn check_manual_exposure(&mut self) -> Result<(), CameraError> {
        let has = self.device.controls().map(|c| c.iter().any(|c| c.name == "auto_exposure")).unwrap_or(false);
        if !has {
            return Ok(());
        }
        let v = self.device.get_control("auto_exposure").map_err(|e| self.failed(e.to_string()))?;
        if v == 1 {
            return Ok(());
        }
        Err(CameraError::Settings {
            camera: self.camera,
            source_name: self.source.source.clone(),
            message: format!("auto_exposure is {v} ({}): set controls.auto_exposure = 1", auto_exposure_name(v)),
        })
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

    /// Reads every configured control back; a value other than the one asked, beyond the
    /// control's step, is refused. A value the camera rounded to its step is kept and said once.
    fn verify(&mut self, when: &str) -> Result<(), CameraError> {
        let wanted: Vec<(String, i64)> = self.source.controls.iter().map(|(n, v)| (n.clone(), *v)).collect();
        let steps: Vec<ControlInfo> = self.device.controls().unwrap_or_default();
        for (name, value) in wanted {
            let got = self.device.get_control(&name).map_err(|e| self.failed(e.to_string()))?;
            let step = steps.iter().find(|c| c.name == name).map_or(1, |c| c.step.max(1));
            if got == value {
                continue;
            }
            if step > 1 && (got - value).abs() * 2 <= step {
                if !self.rounded.iter().any(|(n, _, _)| n == &name) {
                    tracing::info!("camera {}: control {name}: asked {value}, camera rounds to {got}", self.camera);
                    self.rounded.push((name.clone(), value, got));
                }
                continue;
            }
            let when = if when.is_empty() { String::new() } else { format!(" {when}") };
            return Err(CameraError::Settings {
                camera: self.camera,
                source_name: self.source.source.clone(),
                message: format!("control {name}: asked {value}, got {got}{when}"),
            });
        }
        Ok(())
    }

    /// Controls the camera rounded to its step: (name, asked, kept).
    pub fn rounded(&self) -> &[(String, i64, i64)] {
        &self.rounded
    }

    fn start_stream(&mut self) -> Result<(), CameraError> {
        self.device.stream_on().map_err(|e| match e {
            DeviceError::Bandwidth => CameraError::Bandwidth {
                camera: self.camera,
                bus: self.device.identity().upstream_link().unwrap_or_else(|| "unknown".into()),
                others: Vec::new(),
            },
            DeviceError::Gone(why) => self.gone_error(&why),
            e => self.failed(format!("stream start: {e}")),
        })
    }

    fn gone_error(&self, why: &str) -> CameraError {
        CameraError::Gone {
            camera: self.camera,
            source_name: self.source.source.clone(),
            by_path: self.device.identity().by_path.clone().unwrap_or_else(|| self.device.identity().node.clone()),
            cause: why.to_string(),
        }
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

    /// The latency from the start of a frame's exposure to its stamp: measured at
    /// commissioning, else one frame period plus the exposure (what a `first_packet` stamp is at
    /// least late by).
    pub fn latency(&mut self) -> Duration {
        if let Some(ms) = self.stamp.latency_ms {
            return Duration::from_secs_f64(ms.max(0.0) / 1000.0);
        }
        let period = Duration::from_secs_f64(1.0 / self.mode.fps.max(1) as f64);
        let exposure = self
            .device
            .get_control("exposure_time_absolute")
            .map(|units| Duration::from_micros(units.max(0) as u64 * 100))
            .unwrap_or(period);
        period + exposure.min(period)
    }

    /// The next buffer.
    fn next_buffer(&mut self) -> Result<Buffer, CameraError> {
        self.device.dequeue(self.opts.timeout).map_err(|e| match e {
            DeviceError::Timeout(ms) => {
                CameraError::Timeout { camera: self.camera, source_name: self.source.source.clone(), timeout_ms: ms }
            }
            DeviceError::Gone(why) => self.gone_error(&why),
            e => self.failed(e.to_string()),
        })
    }

    fn stale(&self, message: String) -> CameraError {
        CameraError::Stale { camera: self.camera, source_name: self.source.source.clone(), message }
    }

    /// The first frame proven fresh after `threshold` (device clock): its stamp less the
    /// latency after it, damaged buffers skipped, and its image agreeing with the frame before.
    fn fresh_frame(&mut self, threshold: Duration, skip_first: bool, of_a_face: bool) -> Result<Fresh, CameraError> {
        let latency = self.latency();
        let mut info = FrameInfo::default();
        let (mut frozen, mut damaged_in_row, mut unmatched) = (0u32, 0u32, 0u32);
        let mut previous: Option<Look> = None;
        let mut skip = skip_first;
        loop {
            let b = self.next_buffer()?;
            if let Some(last) = self.last_timestamp {
                if b.timestamp <= last {
                    frozen += 1;
                    if frozen >= FROZEN_AFTER {
                        return Err(self.stale(format!(
                            "frame timestamps do not advance ({FROZEN_AFTER} buffers at {:.3} s): no frame can be proven to follow the stage's stop",
                            b.timestamp.as_secs_f64()
                        )));
                    }
                } else {
                    frozen = 0;
                }
            }
            self.last_timestamp = Some(b.timestamp);
            if skip {
                // The first frame after a stream start: often garbage on UVC cameras.
                skip = false;
                continue;
            }
            let decoded = if b.error {
                Err("flagged in error by the driver".to_string())
            } else if b.bytes.is_empty() {
                Err("empty".to_string())
            } else {
                self.decode(&b)
            };
            let frame = match decoded {
                Ok(f) => f,
                Err(why) => {
                    info.damaged_skipped += 1;
                    damaged_in_row += 1;
                    previous = None;
                    if damaged_in_row >= self.opts.max_damaged_in_row.max(1) {
                        return Err(self.failed(format!(
                            "{damaged_in_row} damaged frames in a row (cameras.max_damaged_in_row), the last frame {}: {why}",
                            b.sequence
                        )));
                    }
                    continue;
                }
            };
            damaged_in_row = 0;
            let (w, h) = (self.mode.width_px as usize, self.mode.height_px as usize);
            if (frame.width(), frame.height()) != (w, h) {
                return Err(self.failed(format!(
                    "mode: asked {}, frame {} decodes to {}×{}",
                    self.mode,
                    b.sequence,
                    frame.width(),
                    frame.height()
                )));
            }
            if b.timestamp.saturating_sub(latency) < threshold {
                info.stale_discarded += 1;
                previous = None;
                if info.stale_discarded >= MAX_DISCARDED {
                    return Err(self
                        .stale(format!("{} buffers in a row exposed before the stage's stop", info.stale_discarded)));
                }
                continue;
            }
            let look = still::look(&frame);
            let in_focus = match (self.stamp.edge_px, look.outline) {
                (Some([lo, hi]), Some(o)) if of_a_face => (lo..=hi).contains(&o.edge_px),
                _ => true,
            };
            match previous {
                Some(p) if in_focus && still::agree(&p, &look, self.opts.still_px) => {
                    return Ok(Fresh { buffer: b, frame, look, info });
                }
                Some(_) => {
                    info.moving_discarded += 1;
                    unmatched += 1;
                }
                None => unmatched += 1,
            }
            if unmatched >= MAX_MOVING {
                return Err(self.stale(format!(
                    "{unmatched} frames after the stage's stop and no two in a row agree within {} px (cameras.still_px): the cube never came to rest, or the focus left its band",
                    self.opts.still_px
                )));
            }
            previous = Some(look);
        }
    }

    /// The platform's and the face's grey against the stamped levels.
    fn check_level(&self, look: &Look) -> Result<(), CameraError> {
        let Some([bg0, face0]) = self.stamp.levels else { return Ok(()) };
        let band = self.opts.level_band;
        let moved = |from: f64, to: f64| format!("image level moved from {from:.0} to {to:.0}");
        let why = if (look.background - bg0).abs() > band {
            Some(format!("platform {}", moved(bg0, look.background)))
        } else {
            look.face.filter(|f| (f - face0).abs() > band).map(|f| format!("face {}", moved(face0, f)))
        };
        match why {
            Some(why) => Err(CameraError::Settings {
                camera: self.camera,
                source_name: self.source.source.clone(),
                message: format!("{why} (band ±{band:.0}): automatic exposure on again?"),
            }),
            None => Ok(()),
        }
    }

    /// Opens the device again at its by-path link after it was gone, and proves it as at the
    /// first opening: identity, mode, controls, stream; its level is proven again by the next
    /// capture. Ok(None): it is not back yet.
    pub fn reopen(&mut self) -> Result<Option<String>, CameraError> {
        if self.gone.is_none() {
            return Ok(None);
        }
        let Some(reopen) = self.reopen.as_mut() else {
            return Err(self.failed("gone, and this device cannot be opened again".into()));
        };
        match reopen() {
            Err(DeviceError::Open { .. }) => Ok(None),
            Err(e) => Err(self.failed(e.to_string())),
            Ok(device) => {
                self.device = device;
                self.last_timestamp = None;
                self.set_up()?;
                self.gone = None;
                let id = self.device.identity();
                Ok(Some(format!(
                    "camera {}: back at {} ({}), proven",
                    self.camera,
                    id.by_path.as_deref().unwrap_or("its node"),
                    id.node
                )))
            }
        }
    }

    /// A capture after READY at `ready_at` (station time), every proof held; `of_a_face`: the
    /// frame shows a cube, and its focus and levels are held to their stamps too.
    fn capture_proven(&mut self, ready_at: Duration, of_a_face: bool) -> Result<Shot, CameraError> {
        let since_ready = self.opts.clock.elapsed().saturating_sub(ready_at);
        let ready_dev = self.device.now().saturating_sub(since_ready);
        let permit = match (&self.opts.streaming, &self.opts.permits) {
            (Streaming::PerCapture, Some(p)) => Some(p.acquire()),
            _ => None,
        };
        let mut started_now = false;
        if !self.device.streaming() {
            self.start_stream()?;
            started_now = true;
            if self.opts.streaming == Streaming::PerCapture {
                if let Err(e) = self.verify("after streaming started") {
                    // Nothing is measured with settings other than those proven.
                    let _ = self.device.stream_off();
                    return Err(e);
                }
            }
        }
        // A stream started now: frames are fresh only from its start on, and its first frame
        // is never measured.
        let mut threshold = ready_dev + self.opts.settle;
        if started_now {
            threshold = threshold.max(self.device.now());
        }
        let taken = self.fresh_frame(threshold, started_now, of_a_face);
        if self.opts.streaming == Streaming::PerCapture {
            let _ = self.device.stream_off();
        }
        drop(permit);
        let Fresh { buffer: b, frame, look, mut info } = taken?;
        if of_a_face {
            self.check_level(&look)?;
        }
        let clipped = clipped_fraction(&frame);
        let frame = super::check_frame(self.camera, &self.source.source, frame)?;
        let started = b.timestamp.saturating_sub(self.latency());
        info.sequence = Some(b.sequence);
        info.timestamp_us = Some(b.timestamp.as_micros() as u64);
        info.exposed_after_ready_ms = Some(started.saturating_sub(ready_dev).as_secs_f64() * 1000.0);
        info.clipped_fraction = clipped;
        Ok(Shot { frame, info })
    }

    /// What commissioning stamped for this camera (levels, focus band, view, latency).
    pub fn set_stamp(&mut self, stamp: CameraStamp) {
        self.stamp = stamp;
    }

    /// A coarse look at one fresh frame now, of whatever is in view (its empty imaging point:
    /// no focus or level held to a face's stamps).
    pub fn look_now(&mut self) -> Result<(Frame, Look), CameraError> {
        let shot = self.capture_proven(self.opts.clock.elapsed(), false)?;
        let look = still::look(&shot.frame);
        Ok((shot.frame, look))
    }

    /// The buffer's pixels; Err(why) for a damaged one.
    fn decode(&self, b: &Buffer) -> Result<Frame, String> {
        let (w, h) = (self.mode.width_px as usize, self.mode.height_px as usize);
        match self.mode.fourcc.as_str() {
            "MJPG" | "JPEG" => crate::codec::decode_jpeg_gray(&b.bytes, &self.source.source, &Default::default())
                .map_err(|e| e.to_string()),
            "GREY" => Frame::gray8(w, h, b.bytes.clone()).map_err(|e| e.to_string()),
            "YUYV" => {
                let y: Vec<u8> = b.bytes.iter().step_by(2).copied().collect();
                Frame::gray8(w, h, y).map_err(|e| e.to_string())
            }
            other => Err(format!("cannot decode format {other}")),
        }
    }
}

/// A frame proven fresh, with what was learned on the way.
struct Fresh {
    buffer: Buffer,
    frame: Frame,
    look: Look,
    info: FrameInfo,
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
        if let Some(why) = self.gone.clone() {
            return Err(self.gone_error(&why));
        }
        let shot = self.capture_proven(ready_at, true);
        if let Err(CameraError::Gone { cause, .. }) = &shot {
            self.gone = Some(cause.clone());
            let _ = self.device.stream_off();
        }
        shot
    }

    fn describe(&self) -> String {
        format!("camera {} ({})", self.camera, self.source.source)
    }

    fn verify_settings(&mut self) -> Result<(), CameraError> {
        if let Some(why) = self.gone.clone() {
            return Err(self.gone_error(&why));
        }
        self.verify("since the last check")
    }

    fn set_stamp(&mut self, stamp: CameraStamp) {
        StreamedCamera::set_stamp(self, stamp)
    }

    fn probe(&mut self, n: usize) -> Result<Vec<(Duration, f64)>, CameraError> {
        if !self.device.streaming() {
            self.start_stream()?;
        }
        let mut out = Vec::with_capacity(n);
        for _ in 0..n * 2 {
            if out.len() >= n {
                break;
            }
            let b = self.next_buffer()?;
            if b.error || b.bytes.is_empty() {
                continue;
            }
            let Ok(frame) = self.decode(&b) else { continue };
            // The device's clock to the station's.
            let station = (b.timestamp + self.opts.clock.elapsed()).saturating_sub(self.device.now());
            out.push((station, super::mean_grey(&frame)));
        }
        if self.opts.streaming == Streaming::PerCapture {
            let _ = self.device.stream_off();
        }
        Ok(out)
    }

    fn reconnect(&mut self) -> Result<Option<String>, CameraError> {
        self.reopen()
    }

    fn view(&mut self) -> Result<Option<Vec<u8>>, CameraError> {
        if self.stamp.view.is_none() {
            return Ok(None);
        }
        let (frame, _) = self.look_now()?;
        Ok(Some(still::thumbnail(&frame)))
    }

    fn settings(&mut self) -> Option<CameraSettings> {
        Some(StreamedCamera::settings(self))
    }
}
