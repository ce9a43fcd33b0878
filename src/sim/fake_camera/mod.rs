//! Fake camera devices: a [`CameraDevice`] driven by a TOML scenario ([`scenario`]) that renders
//! what the simulated world shows (through the narrow [`FakeScene`], never the world itself) and
//! behaves as a cheap UVC camera under uvcvideo does, unkind parts included. A camera source
//! `fake:PATH` opens one; the station drives it through the same
//! [`StreamedCamera`](crate::hardware::camera::streamed::StreamedCamera) as a V4L2 node.
//!
//! Time is the station clock. Frame `k` is exposed from `t_on + k / fps` for the exposure time
//! (`exposure_time_absolute`, 100 µs units, at most one frame period). Its buffer is stamped, as
//! uvcvideo stamps it with `hwtimestamps=0`, when its first packet reaches the host: the
//! exposure's start plus the exposure plus `stamp_lag_ms` (or the exposure's start for
//! `stamp = "exposure_start"`), and can be dequeued from then, no sooner than a frame period after
//! its start. A frame exposed entirely before the stage's last move shows the view before it; one
//! whose exposure overlaps the move is rendered displaced and smeared along the platform's path
//! ([`picture::smeared`]). Which delivered frames began before the stop is kept as the fakes' own
//! truth ([`FakeTruth`]), for the simulation's report only: the station never reads it.

pub mod picture;
pub mod scenario;

pub use picture::Motion;
pub use scenario::{elp_controls, FakeControl, Readback, Scenario, StampKind, UnplugError, NOMINAL_EXPOSURE};

use crate::frame::Frame;
use crate::hardware::camera::device::{Buffer, CameraDevice, ControlInfo, DeviceError, Identity, Mode};
use crate::hardware::clock::Clock;
use rand::{Rng, SeedableRng};
use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// The light level automatic exposure drives a frame to, relative to the nominal exposure: the
/// camera's firmware brightens the dark platform scene (what `firmware_sets` shows in the image).
pub const AUTO_EXPOSURE_GAIN: f64 = 1.45;

/// Which delivered frames were exposed before the stage's stop, per camera and buffer timestamp
/// (µs; sequence numbers start again at every stream start, timestamps do not).
#[derive(Default)]
pub struct FakeTruth {
    stale: Mutex<HashMap<usize, HashSet<u64>>>,
}

impl FakeTruth {
    fn mark(&self, camera: usize, timestamp: Duration) {
        if let Ok(mut m) = self.stale.lock() {
            m.entry(camera).or_default().insert(timestamp.as_micros() as u64);
        }
    }
    /// Whether camera `camera`'s frame stamped `timestamp_us` began its exposure before the
    /// stage's stop that preceded its delivery.
    pub fn exposed_before_stop(&self, camera: usize, timestamp_us: u64) -> bool {
        self.stale.lock().map(|m| m.get(&camera).is_some_and(|s| s.contains(&timestamp_us))).unwrap_or(false)
    }
}

/// The buses of the fake devices: streams running per bus.
#[derive(Default)]
pub struct FakeBuses {
    streams: Mutex<HashMap<String, usize>>,
}

/// A camera's plug, by its by-path link: whether it is there, and the frames it delivered over
/// every opening (an unplug counts from the station's first stream start, across reopenings).
#[derive(Clone, Copy, Debug, Default)]
struct Plug {
    delivered: u64,
    gone_at: Option<Duration>,
    returns_at: Option<Duration>,
    unplugged: bool,
    /// Times the node was created again (a replug gives a new `/dev/videoN`).
    generation: u32,
}

/// What renders a fake device's frames.
pub trait FakeScene: Send + Sync {
    /// The frame station camera `camera` sees now.
    fn render(&self, camera: usize) -> Result<Frame, String>;
    /// The stage's last move (frames exposed before its end show it).
    fn motion(&self) -> Motion;
    /// The fraction of the time from `from` to `to` (station time) that the board's indicator LED
    /// in the cameras' view was lit (`cubeqc cameras latency`); 0 where there is none.
    fn indicator(&self, _from: Duration, _to: Duration) -> f64 {
        0.0
    }
}

/// Opens `fake:` scenarios for the station's cameras, with one set of buses and one truth.
#[derive(Clone)]
pub struct FakeOpener {
    pub scene: Arc<dyn FakeScene>,
    pub clock: Arc<dyn Clock>,
    pub buses: Arc<FakeBuses>,
    pub truth: Arc<FakeTruth>,
    plugs: Arc<Mutex<HashMap<String, Plug>>>,
}

impl FakeOpener {
    pub fn new(scene: Arc<dyn FakeScene>, clock: Arc<dyn Clock>) -> Self {
        Self { scene, clock, buses: Arc::default(), truth: Arc::default(), plugs: Arc::default() }
    }

    /// Opens scenario `path` as station camera `camera`; a camera that is unplugged and not back
    /// yet is not there (ENOENT, as its node is gone).
    pub fn open(&self, camera: usize, path: &Path) -> Result<Box<dyn CameraDevice>, DeviceError> {
        let node = format!("fake:{}", path.display());
        let scenario = Scenario::load(path).map_err(|cause| DeviceError::Open { node: node.clone(), cause })?;
        let plug = self.plug(&scenario.by_path);
        let now = self.clock.elapsed();
        let node = match plug {
            p if p.gone_at.is_some() && p.returns_at.is_none_or(|r| now < r) => {
                return Err(DeviceError::Open {
                    node,
                    cause: "No such file or directory (the camera is unplugged)".into(),
                })
            }
            p if p.gone_at.is_some() => {
                let generation = p.generation + 1;
                self.update_plug(&scenario.by_path, |p| {
                    p.gone_at = None;
                    p.returns_at = None;
                    p.generation = generation;
                });
                format!("{node} (video{})", 2 * (camera + 5 * generation as usize))
            }
            p if p.generation > 0 => format!("{node} (video{})", 2 * (camera + 5 * p.generation as usize)),
            _ => node,
        };
        Ok(Box::new(FakeDevice::new(camera, node, scenario, self.clone())))
    }

    fn plug(&self, by_path: &str) -> Plug {
        self.plugs.lock().map(|m| m.get(by_path).copied().unwrap_or_default()).unwrap_or_default()
    }

    fn update_plug(&self, by_path: &str, f: impl FnOnce(&mut Plug)) {
        if let Ok(mut m) = self.plugs.lock() {
            f(m.entry(by_path.to_string()).or_default());
        }
    }
}

/// A fake device.
pub struct FakeDevice {
    camera: usize,
    identity: Identity,
    scenario: Scenario,
    opener: FakeOpener,
    /// The camera's own values.
    controls: BTreeMap<String, FakeControl>,
    /// uvcvideo's cache: the last value written or read of each control.
    cache: BTreeMap<String, i64>,
    mode: Mode,
    /// Station time the stream started, None while not streaming.
    stream_on_at: Option<Duration>,
    /// The next frame index the driver fills a free buffer with.
    next_k: u64,
    queue: VecDeque<u64>,
    /// The last frame rendered after a stop: what a frame exposed before the next stop shows.
    previous: Option<Vec<u8>>,
    /// Frames delivered since the device was opened (the light drifts with them).
    delivered: u64,
    /// Frames delivered since the last stream start.
    since_stream_on: u64,
    /// The first stamp of the stream (frozen timestamps).
    first_stamp: Option<Duration>,
}

impl FakeDevice {
    fn new(camera: usize, node: String, scenario: Scenario, opener: FakeOpener) -> Self {
        let identity = Identity {
            node,
            by_path: Some(scenario.by_path.clone()),
            by_id: scenario.by_id.clone(),
            serial: scenario.serial.clone(),
            card: scenario.card.clone(),
            bus: Some(scenario.bus.clone()),
            capture: scenario.capture,
            hub: scenario.hub.clone(),
        };
        let controls = scenario.controls.clone().unwrap_or_else(elp_controls);
        let mode = scenario.formats.first().and_then(|f| Mode::parse(f).ok()).unwrap_or(Mode {
            fourcc: "MJPG".into(),
            width_px: 3264,
            height_px: 2448,
            fps: 15,
        });
        Self {
            camera,
            identity,
            scenario,
            opener,
            controls,
            cache: BTreeMap::new(),
            mode,
            stream_on_at: None,
            next_k: 0,
            queue: VecDeque::new(),
            previous: None,
            delivered: 0,
            since_stream_on: 0,
            first_stamp: None,
        }
    }

    fn period(&self) -> Duration {
        Duration::from_secs_f64(1.0 / self.mode.fps.max(1) as f64)
    }

    /// The exposure time, at most one frame period.
    fn exposure(&self) -> Duration {
        let units = self.controls.get("exposure_time_absolute").map_or(NOMINAL_EXPOSURE, |c| c.value);
        Duration::from_micros(units.max(1) as u64 * 100).min(self.period())
    }

    fn lag(&self) -> Duration {
        Duration::from_secs_f64(self.scenario.stamp_lag_ms / 1000.0)
    }

    fn exposure_start(&self, k: u64) -> Duration {
        self.stream_on_at.unwrap_or_default() + self.period().mul_f64(k as f64)
    }

    /// When frame `k`'s buffer is complete: its first packet after the exposure and the lag, and
    /// no sooner than a frame period after its start (the sensor reads out over the period).
    fn available(&self, k: u64) -> Duration {
        self.exposure_start(k) + self.period().max(self.exposure() + self.lag())
    }

    /// The stamp of frame `k`.
    fn stamp(&self, k: u64) -> Duration {
        match self.scenario.stamp {
            StampKind::ExposureStart => self.exposure_start(k),
            StampKind::FirstPacket => self.exposure_start(k) + self.exposure() + self.lag(),
        }
    }

    /// The driver fills free buffers with the frames completed by `now`; beyond its buffers it
    /// drops frames.
    fn fill(&mut self, now: Duration) {
        while self.queue.len() < self.scenario.queued_frames as usize && self.available(self.next_k) <= now {
            self.queue.push_back(self.next_k);
            self.next_k += 1;
        }
    }

    /// The index of the frame being exposed at `now`.
    fn frame_at(&self, now: Duration) -> u64 {
        let since = now.saturating_sub(self.stream_on_at.unwrap_or_default());
        (since.as_secs_f64() / self.period().as_secs_f64()).floor() as u64
    }

    fn auto_exposure_on(&self) -> bool {
        // V4L2_EXPOSURE_MANUAL is 1; every other mode lets the camera choose.
        self.controls.get("auto_exposure").is_some_and(|c| c.value != 1)
    }

    /// The bytes of frame `k`, delivered with `timestamp`.
    fn render(&mut self, k: u64, timestamp: Duration) -> Result<Vec<u8>, DeviceError> {
        let start = self.exposure_start(k);
        let exposure = self.exposure();
        let motion = self.opener.scene.motion();
        if start < motion.end {
            self.opener.truth.mark(self.camera, timestamp);
        }
        if start + exposure <= motion.start {
            if let Some(p) = &self.previous {
                return Ok(p.clone());
            }
        }
        let seen = self.scenario.sees.unwrap_or(self.camera);
        let mut frame = self.opener.scene.render(seen).map_err(DeviceError::Io)?;
        if start < motion.end {
            frame = picture::smeared(&frame, &motion, start, exposure);
        }
        let exposure_units = self.controls.get("exposure_time_absolute").map_or(NOMINAL_EXPOSURE, |c| c.value);
        let mut gain =
            if self.auto_exposure_on() { AUTO_EXPOSURE_GAIN } else { exposure_units as f64 / NOMINAL_EXPOSURE as f64 };
        gain *= 1.0 + self.scenario.exposure_drift_per_frame * self.delivered as f64;
        let lit = self.opener.scene.indicator(start, start + exposure);
        gain *= 1.0 + 0.6 * lit;
        if self.scenario.covered_after_frames.is_some_and(|c| self.delivered >= c) {
            gain = 0.02;
        }
        if (gain - 1.0).abs() > 1e-9 {
            frame = picture::scale(&frame, gain);
        }
        let bytes = picture::encode(&frame, &self.mode)?;
        if start >= motion.end {
            self.previous = Some(bytes.clone());
        }
        Ok(bytes)
    }

    /// Whether the `n`th delivery (1-based) hits a period `every` (0: never).
    fn hits(n: u64, every: u64) -> bool {
        every > 0 && n.is_multiple_of(every)
    }

    /// The camera went at `now`: its plug says until when.
    fn unplug(&mut self, now: Duration) -> DeviceError {
        let returns_at = self.scenario.replug_after_ms.map(|ms| now + Duration::from_millis(ms));
        self.opener.update_plug(&self.scenario.by_path, |p| {
            p.gone_at = Some(now);
            p.returns_at = returns_at;
            p.unplugged = true;
        });
        self.stream_on_at = None;
        self.gone()
    }

    fn gone(&self) -> DeviceError {
        match self.scenario.unplug_error {
            UnplugError::Enodev => DeviceError::Gone("ENODEV: unplugged".into()),
            UnplugError::Eio => DeviceError::Gone("EIO: the camera stopped answering".into()),
        }
    }

    /// The USB link up to the root port whose bandwidth this camera's stream takes.
    fn link(&self) -> String {
        self.identity.upstream_link().unwrap_or_else(|| self.scenario.bus.clone())
    }

    fn is_gone(&self) -> bool {
        self.opener.plug(&self.scenario.by_path).gone_at.is_some()
    }
}

impl CameraDevice for FakeDevice {
    fn identity(&self) -> &Identity {
        &self.identity
    }

    fn modes(&mut self) -> Result<Vec<Mode>, DeviceError> {
        self.scenario.formats.iter().map(|f| Mode::parse(f).map_err(DeviceError::Io)).collect()
    }

    fn set_mode(&mut self, asked: &Mode) -> Result<Mode, DeviceError> {
        let offered = self.modes()?;
        let got = if let Some(d) = &self.scenario.delivers {
            Mode::parse(d).map_err(DeviceError::Io)?
        } else if let Some(m) = offered.iter().find(|m| m.same_size(asked) && (asked.fps == 0 || m.fps == asked.fps)) {
            m.clone()
        } else if let Some(m) = offered.iter().find(|m| m.same_size(asked)) {
            m.clone()
        } else {
            // A driver picks the nearest mode it has (here: its first).
            offered.first().cloned().ok_or_else(|| DeviceError::Io("the device offers no mode".into()))?
        };
        self.mode = got.clone();
        Ok(got)
    }

    fn controls(&mut self) -> Result<Vec<ControlInfo>, DeviceError> {
        let names: Vec<String> = self.controls.keys().cloned().collect();
        let mut out = Vec::new();
        for n in names {
            let value = self.get_control(&n)?;
            let c = &self.controls[&n];
            let step = self.scenario.rounds.get(&n).copied().unwrap_or(1);
            out.push(ControlInfo { name: n, value, min: c.min, max: c.max, step });
        }
        Ok(out)
    }

    fn get_control(&mut self, name: &str) -> Result<i64, DeviceError> {
        let live = self.controls.get(name).map(|c| c.value).ok_or_else(|| DeviceError::UnknownControl {
            name: name.into(),
            offered: self.controls.keys().cloned().collect::<Vec<_>>().join(", "),
        })?;
        if self.scenario.readback == Readback::Live || scenario::AUTO_UPDATE.contains(&name) {
            return Ok(live);
        }
        Ok(*self.cache.entry(name.to_string()).or_insert(live))
    }

    fn set_control(&mut self, name: &str, value: i64) -> Result<(), DeviceError> {
        let offered = self.controls.keys().cloned().collect::<Vec<_>>().join(", ");
        let ignored = self.scenario.ignores.iter().any(|i| i == name);
        let c = self.controls.get_mut(name).ok_or(DeviceError::UnknownControl { name: name.into(), offered })?;
        if value < c.min || value > c.max {
            // The kernel answers ERANGE.
            return Err(DeviceError::Control {
                name: name.into(),
                cause: format!("{value} is out of its range {}‥{}", c.min, c.max),
            });
        }
        if ignored {
            return Ok(());
        }
        let kept = self.scenario.kept(name, value, c.min);
        c.value = kept;
        // uvcvideo caches what the camera accepted (it reads the value back after a write of a
        // rounded control) or, for a plain write, what was written.
        self.cache.insert(name.to_string(), kept);
        Ok(())
    }

    fn stream_on(&mut self) -> Result<(), DeviceError> {
        if self.is_gone() {
            return Err(self.gone());
        }
        if self.stream_on_at.is_some() {
            return Ok(());
        }
        if let Some(max) = self.scenario.bus_streams_max {
            let mut s = self.opener.buses.streams.lock().map_err(|_| DeviceError::Io("bus lock".into()))?;
            let n = s.entry(self.link()).or_default();
            if *n >= max {
                return Err(DeviceError::Bandwidth);
            }
            *n += 1;
        } else if let Ok(mut s) = self.opener.buses.streams.lock() {
            *s.entry(self.link()).or_default() += 1;
        }
        for (name, value) in self.scenario.firmware_sets.clone() {
            if let Some(c) = self.controls.get_mut(&name) {
                c.value = value.clamp(c.min, c.max);
            }
        }
        self.stream_on_at = Some(self.opener.clock.elapsed());
        self.next_k = 0;
        self.since_stream_on = 0;
        self.queue.clear();
        Ok(())
    }

    fn stream_off(&mut self) -> Result<(), DeviceError> {
        if self.stream_on_at.take().is_some() {
            if let Ok(mut s) = self.opener.buses.streams.lock() {
                if let Some(n) = s.get_mut(&self.link()) {
                    *n = n.saturating_sub(1);
                }
            }
        }
        self.queue.clear();
        Ok(())
    }

    fn streaming(&self) -> bool {
        self.stream_on_at.is_some()
    }

    fn dequeue(&mut self, timeout: Duration) -> Result<Buffer, DeviceError> {
        if self.is_gone() {
            return Err(self.gone());
        }
        if self.stream_on_at.is_none() {
            return Err(DeviceError::Io("not streaming".into()));
        }
        let clock = self.opener.clock.clone();
        let now = clock.elapsed();
        let plug = self.opener.plug(&self.scenario.by_path);
        if !plug.unplugged && self.scenario.unplug_after_frames.is_some_and(|n| plug.delivered >= n) {
            return Err(self.unplug(now));
        }
        self.fill(now);
        let k = match self.queue.pop_front() {
            Some(k) => k,
            None => {
                // No buffer filled: the next frame the driver captures is the first to complete.
                let k = self.next_k.max(self.frame_at(now));
                let done = self.available(k);
                let wait = done.saturating_sub(now);
                if wait > timeout {
                    clock.sleep(timeout);
                    return Err(DeviceError::Timeout(timeout.as_millis() as u64));
                }
                clock.sleep(wait);
                self.next_k = k + 1;
                k
            }
        };
        // A buffer is free again: the driver fills it with the next frame to start.
        let now = clock.elapsed();
        self.next_k = self.next_k.max(self.frame_at(now) + 1);
        let stamp = self.stamp(k);
        let timestamp = if self.scenario.frozen_timestamps { *self.first_stamp.get_or_insert(stamp) } else { stamp };
        self.since_stream_on += 1;
        self.delivered += 1;
        self.opener.update_plug(&self.scenario.by_path, |p| p.delivered += 1);
        let n = self.delivered;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(crate::sim::mix_seed(&[self.camera as u64, n, 0xBAD]));
        if self.scenario.first_frame_bad && self.since_stream_on == 1 {
            return Ok(Buffer { bytes: picture::stripes(&self.mode)?, sequence: k, timestamp, error: false });
        }
        if Self::hits(n, self.scenario.error_every) {
            // uvcvideo marks a frame with a lost packet ERROR and still hands it over; some
            // cameras end a frame early and the buffer carries nothing.
            let empty = (n / self.scenario.error_every).is_multiple_of(2);
            let bytes = if empty { Vec::new() } else { self.render(k, timestamp)? };
            return Ok(Buffer { bytes, sequence: k, timestamp, error: !empty });
        }
        let mut bytes = self.render(k, timestamp)?;
        if Self::hits(n, self.scenario.corrupt_every) && bytes.len() > 16 {
            let at = rng.random_range(bytes.len() / 8..bytes.len() * 7 / 8);
            bytes = picture::truncated(bytes, at);
        }
        Ok(Buffer { bytes, sequence: k, timestamp, error: false })
    }

    fn now(&self) -> Duration {
        self.opener.clock.elapsed()
    }

    fn backend(&self) -> String {
        "fake device (uvcvideo-like)".into()
    }
}

impl crate::station::cameras::ExtraDevices for FakeOpener {
    fn open_fake(&self, camera: usize, path: &Path) -> Option<Result<Box<dyn CameraDevice>, DeviceError>> {
        Some(self.open(camera, path))
    }
    fn reopen_fake(&self, camera: usize, path: &Path) -> Option<crate::hardware::camera::streamed::Reopen> {
        let (opener, path) = (self.clone(), path.to_path_buf());
        Some(Box::new(move || opener.open(camera, &path)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Station time that moves only when slept through.
    #[derive(Default)]
    struct ManualClock(Mutex<Duration>);

    impl Clock for ManualClock {
        fn elapsed(&self) -> Duration {
            *self.0.lock().unwrap()
        }
        fn speed(&self) -> f64 {
            1.0
        }
        fn sleep(&self, d: Duration) {
            *self.0.lock().unwrap() += d;
        }
    }

    /// Each render is one grey level higher than the one before.
    struct Counting(Mutex<u8>, Mutex<Duration>);

    impl FakeScene for Counting {
        fn render(&self, _camera: usize) -> Result<Frame, String> {
            let mut n = self.0.lock().unwrap();
            *n += 10;
            Frame::gray8(8, 8, vec![*n; 64]).map_err(|e| e.to_string())
        }
        fn motion(&self) -> Motion {
            let at = *self.1.lock().unwrap();
            Motion { start: at, end: at, travel_px: 0.0 }
        }
    }

    fn device(extra: &str) -> (FakeDevice, Arc<ManualClock>, Arc<Counting>, Arc<FakeTruth>) {
        let clock = Arc::new(ManualClock::default());
        let scene = Arc::new(Counting(Mutex::new(0), Mutex::new(Duration::ZERO)));
        let opener = FakeOpener::new(scene.clone(), clock.clone());
        let truth = opener.truth.clone();
        let text = format!("by_path = \"p\"\nformats = [\"GREY 8x8 10\"]\n{extra}");
        let scenario: Scenario = toml::from_str(&text).unwrap();
        (FakeDevice::new(1, "fake:t".into(), scenario, opener), clock, scene, truth)
    }

    #[test]
    fn queued_buffers_hold_the_frames_exposed_right_after_the_last_dequeue_and_show_the_view_before_the_stop() {
        let (mut d, clock, scene, truth) = device("queued_frames = 3\nstamp = \"exposure_start\"");
        d.set_control("auto_exposure", 1).unwrap();
        d.set_mode(&Mode::parse("GREY 8x8 10").unwrap()).unwrap();
        d.stream_on().unwrap();
        // A fresh frame at rest: frame 0 completes at 100 ms.
        let first = d.dequeue(Duration::from_secs(1)).unwrap();
        assert_eq!((first.sequence, first.timestamp), (0, Duration::ZERO));
        assert_eq!(first.bytes[0], 10);
        // The stage turns; nobody dequeues for 1 s; it stops at 900 ms.
        clock.sleep(Duration::from_millis(1000));
        *scene.1.lock().unwrap() = Duration::from_millis(900);
        let ms = |b: &Buffer| b.timestamp.as_millis();
        let got: Vec<Buffer> = (0..4).map(|_| d.dequeue(Duration::from_secs(1)).unwrap()).collect();
        // The buffer came back at 100 ms, as frame 1 began: the driver filled three buffers with
        // frames 2‥4 and dropped the rest; once a buffer was free again (at 1100 ms) the next frame
        // to start was frame 12 (from 1200 ms).
        assert_eq!(got.iter().map(|b| b.sequence).collect::<Vec<_>>(), [2, 3, 4, 12]);
        assert_eq!(got.iter().map(ms).collect::<Vec<_>>(), [200, 300, 400, 1200]);
        let us = |b: &Buffer| b.timestamp.as_micros() as u64;
        for b in &got[..3] {
            assert!(truth.exposed_before_stop(1, us(b)));
            assert_eq!(b.bytes[0], 10, "a frame exposed before the stop shows the view before it");
        }
        assert!(!truth.exposed_before_stop(1, us(&got[3])));
        assert_eq!(got[3].bytes[0], 20, "the frame after the stop is rendered now");
    }

    #[test]
    fn a_bus_refuses_the_stream_beyond_its_limit_and_frozen_timestamps_stay_at_the_start() {
        let (mut a, clock, _, _) = device("bus_streams_max = 1\nfrozen_timestamps = true");
        let opener = a.opener.clone();
        let scenario: Scenario = toml::from_str("by_path = \"q\"\nbus_streams_max = 1").unwrap();
        let mut b = FakeDevice::new(2, "fake:u".into(), scenario, opener);
        a.stream_on().unwrap();
        assert_eq!(b.stream_on(), Err(DeviceError::Bandwidth));
        a.stream_off().unwrap();
        b.stream_on().unwrap();
        b.stream_off().unwrap();
        a.stream_on().unwrap();
        clock.sleep(Duration::from_millis(500));
        let t: Vec<Duration> = (0..3).map(|_| a.dequeue(Duration::from_secs(1)).unwrap().timestamp).collect();
        assert!(t.iter().all(|&x| x == t[0]), "{t:?}");
    }

    #[test]
    fn writes_are_dropped_clamped_or_refused_as_the_scenario_says() {
        let (mut d, _, _, _) = device("ignores = [\"gain\"]\nclamps = { sharpness = [0, 2] }");
        d.set_control("gain", 50).unwrap();
        assert_eq!(d.get_control("gain").unwrap(), 0);
        d.set_control("sharpness", 5).unwrap();
        assert_eq!(d.get_control("sharpness").unwrap(), 2);
        assert!(matches!(d.set_control("contrast", 900), Err(DeviceError::Control { .. })));
        match d.set_control("zoom", 1) {
            Err(DeviceError::UnknownControl { offered, .. }) => assert!(offered.contains("exposure_time_absolute")),
            other => panic!("{other:?}"),
        }
        assert!(toml::from_str::<Scenario>("by_path = \"p\"\nqueued = 1").is_err());
    }

    /// A bright square at rest in the middle of a 200 × 150 frame; the stage's last move ends at
    /// `stop` after 1 s over 400 px.
    struct Square(Duration);

    impl FakeScene for Square {
        fn render(&self, _camera: usize) -> Result<Frame, String> {
            let mut px = vec![12u8; 200 * 150];
            for y in 50..100 {
                for x in 75..125 {
                    px[y * 200 + x] = 180;
                }
            }
            Frame::gray8(200, 150, px).map_err(|e| e.to_string())
        }
        fn motion(&self) -> Motion {
            Motion { start: self.0.saturating_sub(Duration::from_secs(1)), end: self.0, travel_px: 400.0 }
        }
    }

    /// Station time only moves when slept through: every instant of the capture is chosen.
    #[test]
    fn a_frame_exposed_over_the_end_of_the_move_with_a_stamp_past_the_settle_time_is_caught_by_its_image() {
        use crate::hardware::camera::streamed::{CaptureOptions, StreamedCamera, Streaming};
        use crate::hardware::camera::CameraSource;
        use crate::hardware::Camera;
        let clock = Arc::new(ManualClock::default());
        // 10 fps, exposure 15.6 ms, first packet 200 ms after it: 215.6 ms of latency against the
        // 115.6 ms the station assumes without a measurement.
        let text = "by_path = \"p\"\nformats = [\"GREY 200x150 10\"]\nstamp_lag_ms = 200";
        let scenario: Scenario = toml::from_str(text).unwrap();
        let stop = Duration::from_millis(1030);
        let opener = FakeOpener::new(Arc::new(Square(stop)), clock.clone());
        let truth = opener.truth.clone();
        let device = Box::new(FakeDevice::new(1, "fake:t".into(), scenario, opener));
        let mut source = CameraSource::named("fake:t");
        (source.fourcc, source.width_px, source.height_px, source.fps) = ("GREY".into(), 200, 150, 10);
        source.controls = [("auto_exposure".to_string(), 1)].into();
        let opts = CaptureOptions {
            settle: Duration::from_millis(30),
            timeout: Duration::from_secs(2),
            streaming: Streaming::Continuous,
            permits: None,
            clock: clock.clone(),
            still_px: 0.3,
            max_damaged_in_row: 5,
            level_band: 25.0,
        };
        let mut cam = StreamedCamera::open(1, &source, device, opts).unwrap();
        // The stream started at 0: frame 10 is exposed from 1000 ms, over the move's last 30 ms.
        // READY comes at the stop and the capture starts 5 ms later.
        clock.sleep(stop + Duration::from_millis(5));
        let shot = cam.capture(stop).unwrap();
        // Frame 10's stamp (1215.6 ms) less the assumed latency is 1100 ms: after READY + settle,
        // so only its image refuses it: displaced 400 × 3 × 0.03² ≈ 1 px and smeared.
        assert!(shot.info.moving_discarded >= 1, "{:?}", shot.info);
        assert_eq!(shot.info.stale_discarded, 0, "{:?}", shot.info);
        assert!(!truth.exposed_before_stop(1, shot.info.timestamp_us.unwrap()), "{:?}", shot.info);
        assert!(
            shot.info.sequence.unwrap() >= 12,
            "frame 11, the first at rest, is only the reference: {:?}",
            shot.info
        );
    }
}
