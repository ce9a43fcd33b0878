//! A fake camera's scenario: what the device is and how it misbehaves, read from TOML. Every key
//! but `by_path` is optional; unknown keys are refused. The defaults are those of a cheap UVC
//! camera under uvcvideo (`drivers/media/usb/uvc`), not those of an ideal one:
//!
//! | key | meaning |
//! |---|---|
//! | `by_path` | the link's name under `/dev/v4l/by-path/` (what `expect_path` names) |
//! | `by_id`, `serial`, `card` | identity |
//! | `bus` | the hub the camera hangs from (`3-1`) |
//! | `hub` | the chain of hubs up to the root port (`"3-1/3-1.4"`): cameras whose chains share a first link share its bandwidth |
//! | `capture` | false: a metadata node (refused as no video-capture node) |
//! | `formats` | modes offered, `"MJPG 3264x2448 15"` |
//! | `delivers` | a mode it falls back to whatever is asked |
//! | `controls` | name → `{ value, min, max }` (default: an ELP 8 MP camera's) |
//! | `ignores` | controls whose writes it drops |
//! | `clamps` | name → `[min, max]` it silently clamps writes to |
//! | `rounds` | name → step a written value is rounded to (from the control's minimum, as `uvc_ctrl_set` does), reported as the control's step |
//! | `readback` | `"cached"` (default): controls that are not auto-update read back the last value written or read, whatever the camera does since (uvcvideo answers them from `uvc_ctrl_get`'s cache; only `UVC_CTRL_FLAG_AUTO_UPDATE` controls are read from the camera); `"live"`: every read asks the camera |
//! | `firmware_sets` | name → value the camera's firmware sets at every stream start (`{ auto_exposure = 3 }`): under `cached` readback only the image shows it |
//! | `auto_exposure_after_streamon` | the same as `firmware_sets = { auto_exposure = 3 }` |
//! | `stamp` | `"first_packet"` (default): the stamp is the exposure's start plus the exposure plus `stamp_lag_ms`, as uvcvideo with `hwtimestamps=0` stamps the arrival of a frame's first packet (`uvc_video_decode_start`); `"exposure_start"`: the ideal stamp |
//! | `stamp_lag_ms` | readout + encoder + USB delay of the first packet after the exposure (default 40) |
//! | `queued_frames` | buffers the driver fills and holds while nobody dequeues (frames exposed before the stop) |
//! | `frozen_timestamps` | every buffer carries the stream's first stamp |
//! | `corrupt_every` | every Nth frame delivered is a truncated JPEG (cut at a random byte) |
//! | `error_every` | every Nth buffer carries `V4L2_BUF_FLAG_ERROR` (every second of them with 0 bytes) |
//! | `first_frame_bad` | the first frame after each stream start is garbage (stripes) |
//! | `unplug_after_frames` | after N frames delivered (counted from the first stream start) the camera is gone: ENODEV, or EIO with `unplug_error = "eio"` |
//! | `replug_after_ms` | the camera comes back this long after it went, at the same by-path, under a new node |
//! | `sees` | the camera position whose view it renders (default its own): `sees = 5` at camera 2's port is camera 5 plugged into camera 2's cable |
//! | `bus_streams_max` | streams its bus carries at once (one more: ENOSPC at stream start) |
//! | `exposure_drift_per_frame` | relative change of the light level per frame |
//! | `covered_after_frames` | the lens is covered once this many frames were delivered (`cameras identify`) |

use crate::hardware::camera::device::Mode;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::Path;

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
fn default_lag() -> f64 {
    40.0
}

/// One control of a scenario.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FakeControl {
    pub value: i64,
    pub min: i64,
    pub max: i64,
}

/// What a buffer's stamp marks.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StampKind {
    /// The host's time at the frame's first USB packet (uvcvideo, `hwtimestamps=0`).
    #[default]
    FirstPacket,
    /// The exact start of exposure (an ideal camera).
    ExposureStart,
}

/// Where a control's read comes from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Readback {
    /// uvcvideo's cache for controls that are not auto-update.
    #[default]
    Cached,
    /// The camera's present value.
    Live,
}

/// What a gone camera's queue calls answer.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UnplugError {
    #[default]
    Enodev,
    Eio,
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
    #[serde(default)]
    pub hub: Option<String>,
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
    pub rounds: BTreeMap<String, i64>,
    #[serde(default)]
    pub readback: Readback,
    #[serde(default)]
    pub firmware_sets: BTreeMap<String, i64>,
    #[serde(default)]
    pub auto_exposure_after_streamon: bool,
    #[serde(default)]
    pub stamp: StampKind,
    #[serde(default = "default_lag")]
    pub stamp_lag_ms: f64,
    #[serde(default)]
    pub queued_frames: u32,
    #[serde(default)]
    pub frozen_timestamps: bool,
    #[serde(default)]
    pub corrupt_every: u64,
    #[serde(default)]
    pub error_every: u64,
    #[serde(default)]
    pub first_frame_bad: bool,
    #[serde(default)]
    pub unplug_after_frames: Option<u64>,
    #[serde(default)]
    pub replug_after_ms: Option<u64>,
    #[serde(default)]
    pub unplug_error: UnplugError,
    #[serde(default)]
    pub sees: Option<usize>,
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

/// Controls uvcvideo reads from the camera at every read (`UVC_CTRL_FLAG_AUTO_UPDATE` in
/// `uvc_ctrl.c`): the camera itself changes them. Every other control reads back from the cache.
pub const AUTO_UPDATE: [&str; 4] =
    ["exposure_time_absolute", "white_balance_temperature", "focus_absolute", "iris_absolute"];

/// The exposure time a frame's grey levels are rendered for (100 µs units).
pub const NOMINAL_EXPOSURE: i64 = 156;

impl Scenario {
    pub fn load(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("cannot read camera scenario {}: {e}", path.display()))?;
        let mut s: Scenario =
            toml::from_str(&text).map_err(|e| format!("camera scenario {}: {}", path.display(), e.message()))?;
        for f in s.formats.iter().chain(s.delivers.iter()) {
            Mode::parse(f).map_err(|e| format!("camera scenario {}: {e}", path.display()))?;
        }
        if !(0.0..=2000.0).contains(&s.stamp_lag_ms) {
            return Err(format!(
                "camera scenario {}: stamp_lag_ms {} must lie in 0‥2000",
                path.display(),
                s.stamp_lag_ms
            ));
        }
        if let Some((name, step)) = s.rounds.iter().find(|(_, step)| **step < 1) {
            return Err(format!("camera scenario {}: rounds.{name} = {step} must be 1 or more", path.display()));
        }
        if s.auto_exposure_after_streamon {
            s.firmware_sets.entry("auto_exposure".into()).or_insert(3);
        }
        Ok(s)
    }

    /// A written value as the camera keeps it: rounded to its step from the minimum
    /// (`DIV_ROUND_CLOSEST` in `uvc_ctrl_set`), clamped where the scenario says so.
    pub fn kept(&self, name: &str, value: i64, min: i64) -> i64 {
        let v = match self.rounds.get(name) {
            Some(&step) if step > 1 => {
                let off = value - min;
                min + (off + step / 2).div_euclid(step) * step
            }
            _ => value,
        };
        match self.clamps.get(name) {
            Some([lo, hi]) => v.clamp(*lo, *hi),
            None => v,
        }
    }
}
