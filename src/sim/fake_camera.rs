//! Fake camera devices: a [`CameraDevice`] driven by a TOML scenario that renders the simulated
//! cube as the `sim` source does, and misbehaves as real UVC cameras do. A camera source
//! `fake:PATH` opens one; the station drives it through the same
//! [`StreamedCamera`](crate::hardware::camera::streamed::StreamedCamera) as a V4L2 node.
//!
//! The scenario (every key but `by_path` optional; unknown keys are refused):
//!
//! | key | meaning |
//! |---|---|
//! | `by_path` | the link's name under `/dev/v4l/by-path/` (what `expect_path` names) |
//! | `by_id`, `serial`, `card`, `bus` | identity; cameras with one `bus` share its bandwidth |
//! | `capture` | false: a metadata node (refused as no video-capture node) |
//! | `formats` | modes offered, `"MJPG 3264x2448 15"` |
//! | `delivers` | a mode it falls back to whatever is asked |
//! | `controls` | name → `{ value, min, max }` (default: an ELP 8 MP camera's) |
//! | `ignores` | controls whose writes it drops |
//! | `clamps` | name → `[min, max]` it silently clamps writes to |
//! | `auto_exposure_after_streamon` | turns automatic exposure back on when streaming starts |
//! | `queued_frames` | buffers the driver fills and holds while nobody dequeues (frames exposed before the stop) |
//! | `frozen_timestamps` | every buffer carries the stream's start time |
//! | `bus_streams_max` | streams its bus carries at once (one more: ENOSPC at stream start) |
//! | `exposure_drift_per_frame` | relative change of the light level per frame |
//! | `covered_after_frames` | the lens is covered once this many frames were delivered (`cameras identify`) |
//!
//! Time is the station clock: a frame `k` is exposed from `t_on + k / fps` for one frame period,
//! and its timestamp is that start (as uvcvideo stamps the start of exposure). Frames exposed before
//! the stage's last stop show what the camera saw before it (its previous frame): measuring one
//! would measure the cube that was there before. Which frames were such is kept as the fakes'
//! own truth ([`FakeTruth`]).

use crate::frame::Frame;
use crate::hardware::camera::device::{Buffer, CameraDevice, ControlInfo, DeviceError, Identity, Mode};
use crate::hardware::clock::Clock;
use serde::Deserialize;
use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

fn default_true() -> bool {
    true
}
fn default_card() -> String {
    "HD USB Camera".into()
}
fn default_bus() -> String {
    "1-1".into()
}
fn default_formats() -> Vec<String> {
    vec!["MJPG 3264x2448 15".into(), "MJPG 1600x1200 30".into(), "YUYV 640x480 30".into()]
}

/// One control of a scenario.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FakeControl {
    pub value: i64,
    pub min: i64,
    pub max: i64,
}

/// What a fake device is and how it misbehaves.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub by_path: String,
    #[serde(default)]
    pub by_id: Option<String>,
    #[serde(default)]
    pub serial: Option<String>,
    #[serde(default = "default_card")]
    pub card: String,
    #[serde(default = "default_bus")]
    pub bus: String,
    #[serde(default = "default_true")]
    pub capture: bool,
    #[serde(default = "default_formats")]
    pub formats: Vec<String>,
    #[serde(default)]
    pub delivers: Option<String>,
    #[serde(default)]
    pub controls: Option<BTreeMap<String, FakeControl>>,
    #[serde(default)]
    pub ignores: Vec<String>,
    #[serde(default)]
    pub clamps: BTreeMap<String, [i64; 2]>,
    #[serde(default)]
    pub auto_exposure_after_streamon: bool,
    #[serde(default)]
    pub queued_frames: u32,
    #[serde(default)]
    pub frozen_timestamps: bool,
    #[serde(default)]
    pub bus_streams_max: Option<usize>,
    #[serde(default)]
    pub exposure_drift_per_frame: f64,
    #[serde(default)]
    pub covered_after_frames: Option<u64>,
}

/// The controls of an ELP 8 MP camera as `v4l2-ctl --list-ctrls` shows them after power-up:
/// automatic exposure and white balance on.
pub fn elp_controls() -> BTreeMap<String, FakeControl> {
    let c = |value, min, max| FakeControl { value, min, max };
    BTreeMap::from([
        ("brightness".into(), c(0, -64, 64)),
        ("contrast".into(), c(32, 0, 64)),
        ("gain".into(), c(0, 0, 100)),
        ("white_balance_automatic".into(), c(1, 0, 1)),
        ("white_balance_temperature".into(), c(4600, 2800, 6500)),
        ("power_line_frequency".into(), c(1, 0, 2)),
        ("sharpness".into(), c(3, 0, 6)),
        ("backlight_compensation".into(), c(1, 0, 2)),
        ("auto_exposure".into(), c(3, 0, 3)),
        ("exposure_time_absolute".into(), c(156, 1, 5000)),
    ])
}

/// The exposure time a frame's grey levels are rendered for (100 µs units).
pub const NOMINAL_EXPOSURE: i64 = 156;

impl Scenario {
    pub fn load(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("cannot read camera scenario {}: {e}", path.display()))?;
        let s: Scenario =
            toml::from_str(&text).map_err(|e| format!("camera scenario {}: {}", path.display(), e.message()))?;
        for f in s.formats.iter().chain(s.delivers.iter()) {
            Mode::parse(f).map_err(|e| format!("camera scenario {}: {e}", path.display()))?;
        }
        Ok(s)
    }
}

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
    /// Whether camera `camera`'s frame stamped `timestamp_us` was exposed before the stage's
    /// stop that preceded its delivery.
    pub fn exposed_before_stop(&self, camera: usize, timestamp_us: u64) -> bool {
        self.stale.lock().map(|m| m.get(&camera).is_some_and(|s| s.contains(&timestamp_us))).unwrap_or(false)
    }
}

/// The buses of the fake devices: streams running per bus.
#[derive(Default)]
pub struct FakeBuses {
    streams: Mutex<HashMap<String, usize>>,
}

/// What renders a fake device's frames.
pub trait FakeScene: Send + Sync {
    /// The frame station camera `camera` sees now.
    fn render(&self, camera: usize) -> Result<Frame, String>;
    /// Station time of the stage's last stop (frames exposed before show the previous view).
    fn stopped_at(&self) -> Duration;
}

/// Opens `fake:` scenarios for the station's cameras, with one set of buses and one truth.
#[derive(Clone)]
pub struct FakeOpener {
    pub scene: Arc<dyn FakeScene>,
    pub clock: Arc<dyn Clock>,
    pub buses: Arc<FakeBuses>,
    pub truth: Arc<FakeTruth>,
}

impl FakeOpener {
    pub fn new(scene: Arc<dyn FakeScene>, clock: Arc<dyn Clock>) -> Self {
        Self { scene, clock, buses: Arc::default(), truth: Arc::default() }
    }

    /// Opens scenario `path` as station camera `camera`.
    pub fn open(&self, camera: usize, path: &Path) -> Result<Box<dyn CameraDevice>, DeviceError> {
        let node = format!("fake:{}", path.display());
        let scenario = Scenario::load(path).map_err(|cause| DeviceError::Open { node: node.clone(), cause })?;
        Ok(Box::new(FakeDevice::new(camera, node, scenario, self.clone())))
    }
}

/// A fake device.
pub struct FakeDevice {
    camera: usize,
    identity: Identity,
    scenario: Scenario,
    opener: FakeOpener,
    controls: BTreeMap<String, FakeControl>,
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
            mode,
            stream_on_at: None,
            next_k: 0,
            queue: VecDeque::new(),
            previous: None,
            delivered: 0,
        }
    }

    fn period(&self) -> Duration {
        Duration::from_secs_f64(1.0 / self.mode.fps.max(1) as f64)
    }

    fn exposure_start(&self, k: u64) -> Duration {
        self.stream_on_at.unwrap_or_default() + self.period().mul_f64(k as f64)
    }

    /// The driver fills free buffers with the frames completed by `now`; beyond its buffers it
    /// drops frames.
    fn fill(&mut self, now: Duration) {
        while self.queue.len() < self.scenario.queued_frames as usize && self.exposure_start(self.next_k + 1) <= now {
            self.queue.push_back(self.next_k);
            self.next_k += 1;
        }
    }

    /// The index of the frame being exposed at `now`.
    fn frame_at(&self, now: Duration) -> u64 {
        let since = now.saturating_sub(self.stream_on_at.unwrap_or_default());
        (since.as_secs_f64() / self.period().as_secs_f64()).floor() as u64
    }

    /// The bytes of frame `k`, delivered with `timestamp`.
    fn render(&mut self, k: u64, timestamp: Duration) -> Result<Vec<u8>, DeviceError> {
        let start = self.exposure_start(k);
        if start < self.opener.scene.stopped_at() {
            self.opener.truth.mark(self.camera, timestamp);
            if let Some(p) = &self.previous {
                return Ok(p.clone());
            }
        }
        let mut frame = self.opener.scene.render(self.camera).map_err(DeviceError::Io)?;
        let exposure = self.controls.get("exposure_time_absolute").map_or(NOMINAL_EXPOSURE, |c| c.value);
        let mut gain = exposure as f64 / NOMINAL_EXPOSURE as f64;
        gain *= 1.0 + self.scenario.exposure_drift_per_frame * self.delivered as f64;
        if self.scenario.covered_after_frames.is_some_and(|c| self.delivered >= c) {
            gain = 0.02;
        }
        if (gain - 1.0).abs() > 1e-9 {
            frame = scale(&frame, gain);
        }
        let bytes = encode(&frame, &self.mode)?;
        if start >= self.opener.scene.stopped_at() {
            self.previous = Some(bytes.clone());
        }
        Ok(bytes)
    }
}

fn scale(frame: &Frame, gain: f64) -> Frame {
    let Some(px) = frame.as_gray8() else { return frame.clone() };
    let lut: Vec<u8> = (0..256).map(|v| (v as f64 * gain).round().clamp(0.0, 255.0) as u8).collect();
    let out: Vec<u8> = px.iter().map(|&v| lut[v as usize]).collect();
    Frame::gray8(frame.width(), frame.height(), out).unwrap_or_else(|_| frame.clone())
}

/// The bytes a camera in `mode` delivers for `frame`.
fn encode(frame: &Frame, mode: &Mode) -> Result<Vec<u8>, DeviceError> {
    let px = frame.as_gray8().ok_or_else(|| DeviceError::Io("the rendered frame is not 8-bit grey".into()))?;
    match mode.fourcc.as_str() {
        "GREY" => Ok(px.to_vec()),
        "YUYV" => Ok(px.iter().flat_map(|&y| [y, 128]).collect()),
        _ => crate::codec::encode_jpeg_gray(px, frame.width(), frame.height(), 92).map_err(DeviceError::Io),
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
        Ok(self
            .controls
            .iter()
            .map(|(n, c)| ControlInfo { name: n.clone(), value: c.value, min: c.min, max: c.max })
            .collect())
    }

    fn get_control(&mut self, name: &str) -> Result<i64, DeviceError> {
        self.controls.get(name).map(|c| c.value).ok_or_else(|| DeviceError::UnknownControl {
            name: name.into(),
            offered: self.controls.keys().cloned().collect::<Vec<_>>().join(", "),
        })
    }

    fn set_control(&mut self, name: &str, value: i64) -> Result<(), DeviceError> {
        let offered = self.controls.keys().cloned().collect::<Vec<_>>().join(", ");
        let ignored = self.scenario.ignores.iter().any(|i| i == name);
        let clamp = self.scenario.clamps.get(name).copied();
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
        c.value = match clamp {
            Some([lo, hi]) => value.clamp(lo, hi),
            None => value,
        };
        Ok(())
    }

    fn stream_on(&mut self) -> Result<(), DeviceError> {
        if self.stream_on_at.is_some() {
            return Ok(());
        }
        if let Some(max) = self.scenario.bus_streams_max {
            let mut s = self.opener.buses.streams.lock().map_err(|_| DeviceError::Io("bus lock".into()))?;
            let n = s.entry(self.scenario.bus.clone()).or_default();
            if *n >= max {
                return Err(DeviceError::Bandwidth);
            }
            *n += 1;
        } else if let Ok(mut s) = self.opener.buses.streams.lock() {
            *s.entry(self.scenario.bus.clone()).or_default() += 1;
        }
        if self.scenario.auto_exposure_after_streamon {
            if let Some(c) = self.controls.get_mut("auto_exposure") {
                c.value = c.max;
            }
        }
        self.stream_on_at = Some(self.opener.clock.elapsed());
        self.next_k = 0;
        self.queue.clear();
        Ok(())
    }

    fn stream_off(&mut self) -> Result<(), DeviceError> {
        if self.stream_on_at.take().is_some() {
            if let Ok(mut s) = self.opener.buses.streams.lock() {
                if let Some(n) = s.get_mut(&self.scenario.bus) {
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
        if self.stream_on_at.is_none() {
            return Err(DeviceError::Io("not streaming".into()));
        }
        let clock = self.opener.clock.clone();
        let now = clock.elapsed();
        self.fill(now);
        let k = match self.queue.pop_front() {
            Some(k) => k,
            None => {
                // No buffer filled: the next frame the driver captures is the first to complete.
                let k = self.next_k.max(self.frame_at(now));
                let done = self.exposure_start(k + 1);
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
        let timestamp = if self.scenario.frozen_timestamps { self.exposure_start(0) } else { self.exposure_start(k) };
        let bytes = self.render(k, timestamp)?;
        self.delivered += 1;
        Ok(Buffer { bytes, sequence: k, timestamp })
    }

    fn now(&self) -> Duration {
        self.opener.clock.elapsed()
    }

    fn backend(&self) -> String {
        "fake device".into()
    }
}

/// The world as the fake cameras see it.
pub struct WorldScene(pub crate::sim::station::SharedWorld);

impl FakeScene for WorldScene {
    fn render(&self, camera: usize) -> Result<Frame, String> {
        crate::sim::station::World::render(&self.0, camera)
    }
    fn stopped_at(&self) -> Duration {
        self.0.lock().map(|w| w.stopped_at).unwrap_or_default()
    }
}

/// The world of the station's configuration with a cube at each imaging point and the stage at
/// rest: what fake cameras show to `cubeqc cameras` outside a running station.
pub fn still_scene(cfg: &crate::station::StationConfig) -> Result<WorldScene, crate::station::devices::DeviceError> {
    let world_cfg = crate::config::load_or_default(&cfg.sim.world, crate::sim::SimConfig::load)?;
    let mut world =
        crate::sim::station::World::new(world_cfg, cfg.sim.seed, cfg.sim.station_seed, cfg.valve_geometry());
    for position in [crate::station::carousel::POINT1_POSITION, crate::station::carousel::POINT2_POSITION] {
        let platform = world.platform_at(position);
        world.load(platform);
    }
    Ok(WorldScene(Arc::new(Mutex::new(world))))
}

impl crate::station::cameras::ExtraDevices for FakeOpener {
    fn open_fake(&self, camera: usize, path: &Path) -> Option<Result<Box<dyn CameraDevice>, DeviceError>> {
        Some(self.open(camera, path))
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
        fn stopped_at(&self) -> Duration {
            *self.1.lock().unwrap()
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
        let (mut d, clock, scene, truth) = device("queued_frames = 3");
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
}
