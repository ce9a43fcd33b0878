//! The camera device layer: what the station needs of a video-capture node and nothing more.
//!
//! [`CameraDevice`] is implemented for real nodes over V4L2 ([`super::v4l2::V4l2Device`]) and by the
//! simulation's fake devices (`sim::fake_camera`), which read a TOML scenario. The station's own
//! camera ([`super::streamed::StreamedCamera`]) drives either through the same calls.
//!
//! Time: a buffer's `timestamp` is on the device's clock, and [`CameraDevice::now`] reads that
//! clock. For V4L2 it is `CLOCK_MONOTONIC` (the clock of Rust's `Instant` on Linux); a fake device
//! uses the station clock. What the stamp marks is the driver's business: uvcvideo flags it
//! start-of-exposure, but with its default `hwtimestamps=0` it is the host's time when the
//! frame's first USB packet arrived (`uvc_video_clock_decode`/`uvc_video_decode_start` in
//! `drivers/media/usb/uvc/uvc_video.c`): after the exposure, the sensor's readout and the camera's
//! encoder. The station therefore never takes a stamp as the start of exposure: it subtracts the
//! camera's measured latency (`cubeqc cameras latency`) and proves stillness by the image.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::time::Duration;
use thiserror::Error;

/// A capture mode: pixel format, size and frame rate.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Mode {
    /// Four-character code (`MJPG`, `YUYV`, `GREY`).
    pub fourcc: String,
    pub width_px: u32,
    pub height_px: u32,
    /// Frames per second (0: the device did not say).
    pub fps: u32,
}

impl fmt::Display for Mode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} {}×{}", self.fourcc, self.width_px, self.height_px)?;
        if self.fps > 0 {
            write!(f, " at {} fps", self.fps)?;
        }
        Ok(())
    }
}

impl Mode {
    /// Parses `MJPG 3264x2448 15` (frame rate optional).
    pub fn parse(s: &str) -> Result<Self, String> {
        let mut w = s.split_whitespace();
        let fourcc = w.next().ok_or_else(|| format!("`{s}`: expected `FOURCC WIDTHxHEIGHT [FPS]`"))?.to_string();
        let size = w.next().ok_or_else(|| format!("`{s}`: expected `FOURCC WIDTHxHEIGHT [FPS]`"))?;
        let (wd, ht) =
            size.split_once(['x', '×']).ok_or_else(|| format!("`{s}`: size `{size}` is not WIDTHxHEIGHT"))?;
        let num = |v: &str| v.parse::<u32>().map_err(|_| format!("`{s}`: `{v}` is not a whole number"));
        let fps = w.next().map(num).transpose()?.unwrap_or(0);
        if fourcc.len() != 4 {
            return Err(format!("`{s}`: `{fourcc}` is not a four-character code"));
        }
        Ok(Self { fourcc, width_px: num(wd)?, height_px: num(ht)?, fps })
    }

    /// Same format and size (the frame rate is compared separately).
    pub fn same_size(&self, other: &Mode) -> bool {
        self.fourcc == other.fourcc && self.width_px == other.width_px && self.height_px == other.height_px
    }
}

/// Which physical device answered.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Identity {
    /// The node that was opened (`/dev/video2`, or `fake:PATH`).
    pub node: String,
    /// The link's name under `/dev/v4l/by-path/` (the USB port the camera is plugged into).
    pub by_path: Option<String>,
    /// The link's name under `/dev/v4l/by-id/` (vendor, product, serial).
    pub by_id: Option<String>,
    pub serial: Option<String>,
    /// The card name the driver reports (`HD USB Camera`).
    pub card: String,
    /// The USB bus and port of the hub the camera hangs from (`3-1`): cameras on one hub share
    /// its bandwidth.
    pub bus: Option<String>,
    /// A video-capture node (a UVC camera's second node carries metadata only).
    pub capture: bool,
    /// The chain of USB hubs from the root port down to the camera's own hub (`3-1/3-1.4`):
    /// cameras whose chains share a link share that link's bandwidth.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hub: Option<String>,
}

impl Identity {
    /// The USB link this camera's stream travels through up to the root port: the first hub
    /// below the root port (`3-1` of `3-1/3-1.4`), or the root port itself for a camera plugged
    /// straight into the PC. Cameras of one link share its bandwidth, whatever hubs lie below.
    pub fn upstream_link(&self) -> Option<String> {
        match &self.hub {
            Some(chain) => chain.split('/').next().filter(|s| !s.is_empty()).map(str::to_string),
            None => self.bus.clone(),
        }
    }
}

/// One control as the device describes it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ControlInfo {
    /// The kernel's name (`exposure_time_absolute`), as `v4l2-ctl --list-ctrls` prints it.
    pub name: String,
    pub value: i64,
    pub min: i64,
    pub max: i64,
    /// The step written values are rounded to (`VIDIOC_QUERYCTRL`'s `step`; 1 for most).
    #[serde(default = "one")]
    pub step: i64,
}

fn one() -> i64 {
    1
}

/// One dequeued buffer.
#[derive(Clone, Debug)]
pub struct Buffer {
    pub bytes: Vec<u8>,
    /// The driver's frame counter since the stream started (gaps: frames it dropped).
    pub sequence: u64,
    /// The driver's stamp on the device's clock (see the module's docs for what it marks).
    pub timestamp: Duration,
    /// The driver flagged the buffer as damaged (`V4L2_BUF_FLAG_ERROR`: uvcvideo sets it when a
    /// packet of the frame was lost or flagged in error, `uvc_video_decode_start`).
    pub error: bool,
}

/// What a device call can fail with. The station adds the camera's number and source.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum DeviceError {
    #[error("cannot open {node}: {cause}")]
    Open { node: String, cause: String },
    #[error("{node} is not a video-capture node ({why})")]
    NotCapture { node: String, why: String },
    #[error("USB bandwidth exhausted (stream refused)")]
    Bandwidth,
    #[error("no control `{name}`; this camera offers: {offered}")]
    UnknownControl { name: String, offered: String },
    #[error("control {name}: {cause}")]
    Control { name: String, cause: String },
    #[error("no frame within {0} ms")]
    Timeout(u64),
    /// ENODEV (unplugged) or EIO (the camera stopped answering) from a queue call.
    #[error("the device is gone ({0})")]
    Gone(String),
    #[error("{0}")]
    Io(String),
}

/// A video-capture node: formats, identity, controls, streaming and dequeued buffers.
pub trait CameraDevice: Send {
    fn identity(&self) -> &Identity;
    /// The modes the device offers.
    fn modes(&mut self) -> Result<Vec<Mode>, DeviceError>;
    /// Asks for `mode`; returns the mode read back (which can differ: the station compares).
    fn set_mode(&mut self, mode: &Mode) -> Result<Mode, DeviceError>;
    /// Every control with its range and present value.
    fn controls(&mut self) -> Result<Vec<ControlInfo>, DeviceError>;
    fn get_control(&mut self, name: &str) -> Result<i64, DeviceError>;
    fn set_control(&mut self, name: &str, value: i64) -> Result<(), DeviceError>;
    /// Starts streaming; [`DeviceError::Bandwidth`] when the bus refuses the stream.
    fn stream_on(&mut self) -> Result<(), DeviceError>;
    fn stream_off(&mut self) -> Result<(), DeviceError>;
    fn streaming(&self) -> bool;
    /// The oldest filled buffer, waiting up to `timeout` (station time) for one.
    fn dequeue(&mut self, timeout: Duration) -> Result<Buffer, DeviceError>;
    /// Now, on the clock of the buffers' timestamps.
    fn now(&self) -> Duration;
    /// The capture backend, for the log and the run record (`V4L2 (uvcvideo)`).
    fn backend(&self) -> String;
}

/// Controls that switch an automatic mode: set before the manual values they would override.
pub const AUTOMATIC_CONTROLS: [&str; 7] = [
    "auto_exposure",
    "exposure_auto",
    "white_balance_automatic",
    "white_balance_temperature_auto",
    "focus_automatic_continuous",
    "focus_auto",
    "exposure_dynamic_framerate",
];

/// Whether `name` switches an automatic mode.
pub fn is_automatic(name: &str) -> bool {
    AUTOMATIC_CONTROLS.contains(&name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn modes_parse_with_and_without_a_frame_rate() {
        let m = Mode::parse("MJPG 3264x2448 15").unwrap();
        assert_eq!((m.fourcc.as_str(), m.width_px, m.height_px, m.fps), ("MJPG", 3264, 2448, 15));
        assert_eq!(Mode::parse("YUYV 640x480").unwrap().fps, 0);
        assert!(Mode::parse("MJPG").unwrap_err().contains("expected `FOURCC WIDTHxHEIGHT [FPS]`"));
        assert!(Mode::parse("MJPG 3264").unwrap_err().contains("size `3264` is not WIDTHxHEIGHT"));
        assert!(Mode::parse("MJPEG 10x10").unwrap_err().contains("four-character"));
        assert_eq!(m.to_string(), "MJPG 3264×2448 at 15 fps");
    }
}
