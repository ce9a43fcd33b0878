//! Real cameras over V4L2 (the `v4l` crate on the kernel's ioctls), and the identity of a node
//! read from sysfs and the `/dev/v4l` links that udev makes:
//!
//! - `/dev/v4l/by-path/…-video-index0`: the USB port the camera is plugged into. It stays the same
//!   across reboots and replugging into the same port, so it is the recommended name of a camera.
//! - `/dev/v4l/by-id/…`: vendor, product and serial (identical cheap cameras often share one).
//! - `/sys/class/video4linux/videoN/name`: the card name; `…/device` leads to the USB interface,
//!   whose parent holds the camera's `serial` and whose grandparent is the hub (the shared bus).
//!
//! Buffer timestamps are `CLOCK_MONOTONIC`. uvcvideo flags them start-of-exposure but, with its
//! default `hwtimestamps=0`, stamps the arrival of the frame's first USB packet (see
//! [`super::device`]).

use super::device::{Buffer, CameraDevice, ControlInfo, DeviceError, Identity, Mode};
use std::path::{Path, PathBuf};
use std::time::Duration;
use v4l::buffer::Type;
use v4l::io::traits::{CaptureStream, Stream as _};
use v4l::video::Capture;

/// The kernel's name of a control (`v4l2-ctl --list-ctrls`): its description in lower case, every
/// run of other characters one underscore (`Exposure Time, Absolute` → `exposure_time_absolute`).
pub fn kernel_name(description: &str) -> String {
    let mut out = String::new();
    for c in description.chars() {
        if c.is_ascii_alphanumeric() {
            out.push(c.to_ascii_lowercase());
        } else if !out.ends_with('_') {
            out.push('_');
        }
    }
    out.trim_matches('_').to_string()
}

/// Now on `CLOCK_MONOTONIC`, the clock of V4L2 buffer timestamps.
pub fn monotonic_now() -> Duration {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes into the timespec it is given and nothing else.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    if rc != 0 {
        return Duration::ZERO;
    }
    Duration::new(ts.tv_sec.max(0) as u64, ts.tv_nsec.clamp(0, 999_999_999) as u32)
}

fn read_trimmed(p: &Path) -> Option<String> {
    std::fs::read_to_string(p).ok().map(|s| s.trim().to_string()).filter(|s| !s.is_empty())
}

/// The names of the links in `dir` that resolve to `node`.
fn links_to(dir: &Path, node: &Path) -> Option<String> {
    let entries = std::fs::read_dir(dir).ok()?;
    let mut names: Vec<String> = entries
        .flatten()
        .filter(|e| std::fs::canonicalize(e.path()).ok().as_deref() == Some(node))
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names.into_iter().next()
}

/// The identity of a node from sysfs and the udev links (no device is opened).
pub fn identify(node: &Path) -> Identity {
    let canonical = std::fs::canonicalize(node).unwrap_or_else(|_| node.to_path_buf());
    let name = canonical.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let sys = Path::new("/sys/class/video4linux").join(&name);
    let interface = std::fs::canonicalize(sys.join("device")).ok();
    let usb_device = interface.as_ref().and_then(|i| i.parent().map(Path::to_path_buf));
    let serial = usb_device.as_ref().and_then(|d| read_trimmed(&d.join("serial")));
    let bus = usb_device.as_ref().and_then(|d| {
        let hub = d.parent()?.file_name()?.to_string_lossy().into_owned();
        // A camera straight on a root hub (`usb3`) shares bus 3.
        Some(hub.strip_prefix("usb").map(str::to_string).unwrap_or(hub))
    });
    let hub = usb_device.as_deref().and_then(hub_chain);
    Identity {
        hub,
        node: canonical.display().to_string(),
        by_path: links_to(Path::new("/dev/v4l/by-path"), &canonical),
        by_id: links_to(Path::new("/dev/v4l/by-id"), &canonical),
        serial,
        card: read_trimmed(&sys.join("name")).unwrap_or_default(),
        bus,
        capture: false,
    }
}

/// The chain of USB ports from the root port down to the device, from the device's sysfs path
/// (`/sys/devices/pci0000:00/0000:00:14.0/usb3/3-1/3-1.4` → `3-1/3-1.4`): every component after
/// the root hub (`usbN`). Its first element is the link up to the root port that the device's
/// stream shares with every device below it.
pub fn hub_chain(usb_device: &Path) -> Option<String> {
    let parts: Vec<String> = usb_device.components().map(|c| c.as_os_str().to_string_lossy().into_owned()).collect();
    let root = parts.iter().rposition(|p| p.strip_prefix("usb").is_some_and(|n| n.parse::<u32>().is_ok()))?;
    let chain: Vec<&str> = parts[root + 1..].iter().map(String::as_str).filter(|p| !p.contains(':')).collect();
    (!chain.is_empty()).then(|| chain.join("/"))
}

/// Every video node the kernel has (`/dev/videoN`), in number order.
pub fn nodes() -> Vec<PathBuf> {
    let mut v: Vec<(u32, PathBuf)> = std::fs::read_dir("/sys/class/video4linux")
        .map(|d| {
            d.flatten()
                .filter_map(|e| {
                    let n = e.file_name().to_string_lossy().into_owned();
                    let k = n.strip_prefix("video")?.parse::<u32>().ok()?;
                    Some((k, PathBuf::from("/dev").join(n)))
                })
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v.into_iter().map(|(_, p)| p).collect()
}

/// A real video-capture node.
pub struct V4l2Device {
    device: v4l::Device,
    identity: Identity,
    driver: String,
    stream: Option<v4l::io::mmap::Stream<'static>>,
    /// The first buffer, dequeued when streaming started.
    pending: Option<Buffer>,
    buffers: u32,
}

fn io(e: std::io::Error) -> DeviceError {
    DeviceError::Io(e.to_string())
}

impl V4l2Device {
    /// Opens `node` and refuses it unless it is a video-capture node.
    pub fn open(node: &Path) -> Result<Self, DeviceError> {
        let shown = node.display().to_string();
        let meta =
            std::fs::metadata(node).map_err(|e| DeviceError::Open { node: shown.clone(), cause: e.to_string() })?;
        use std::os::unix::fs::FileTypeExt;
        if !meta.file_type().is_char_device() {
            return Err(DeviceError::NotCapture { node: shown, why: "not a character device".into() });
        }
        let device = v4l::Device::with_path(node)
            .map_err(|e| DeviceError::Open { node: shown.clone(), cause: e.to_string() })?;
        let caps = device.query_caps().map_err(|e| DeviceError::NotCapture {
            node: shown.clone(),
            why: format!("it does not answer VIDIOC_QUERYCAP: {e}"),
        })?;
        let mut identity = identify(node);
        identity.capture = caps.capabilities.contains(v4l::capability::Flags::VIDEO_CAPTURE)
            && caps.capabilities.contains(v4l::capability::Flags::STREAMING);
        if identity.card.is_empty() {
            identity.card = caps.card.clone();
        }
        if !identity.capture {
            let why = if caps.capabilities.contains(v4l::capability::Flags::META_CAPTURE) {
                "a metadata node: the camera's frames are on its other node"
            } else {
                "it cannot stream video frames"
            };
            return Err(DeviceError::NotCapture { node: shown, why: why.into() });
        }
        Ok(Self { device, identity, driver: caps.driver, stream: None, pending: None, buffers: 4 })
    }

    fn control_id(&self, name: &str) -> Result<(u32, Vec<ControlInfo>), DeviceError> {
        let descs = self.device.query_controls().map_err(io)?;
        let mut offered = Vec::new();
        let mut found = None;
        for d in &descs {
            if matches!(d.typ, v4l::control::Type::CtrlClass) {
                continue;
            }
            let k = kernel_name(&d.name);
            if k == name {
                found = Some(d.id);
            }
            offered.push(ControlInfo {
                name: k,
                value: d.default,
                min: d.minimum,
                max: d.maximum,
                step: d.step.max(1) as i64,
            });
        }
        match found {
            Some(id) => Ok((id, offered)),
            None => Err(DeviceError::UnknownControl {
                name: name.into(),
                offered: offered.iter().map(|c| c.name.as_str()).collect::<Vec<_>>().join(", "),
            }),
        }
    }

    fn take(&mut self, timeout: Duration) -> Result<Buffer, DeviceError> {
        let stream = self.stream.as_mut().ok_or_else(|| DeviceError::Io("not streaming".into()))?;
        stream.set_timeout(timeout);
        let timeout_ms = timeout.as_millis() as u64;
        let queue_error = |e| match queue_error(e) {
            DeviceError::Timeout(_) => DeviceError::Timeout(timeout_ms),
            other => other,
        };
        let (bytes, meta) = CaptureStream::next(stream).map_err(queue_error)?;
        Ok(buffer_from(bytes, meta))
    }
}

/// What a failed queue call means: ENODEV (unplugged) and EIO (uvcvideo's answer once the
/// camera stopped answering, `uvc_queue.c`) are a camera gone; ENOSPC the bus refusing the stream.
pub fn queue_error(e: std::io::Error) -> DeviceError {
    match (e.kind(), e.raw_os_error()) {
        (std::io::ErrorKind::TimedOut, _) => DeviceError::Timeout(0),
        (_, Some(libc::ENODEV)) => DeviceError::Gone("ENODEV: unplugged".into()),
        (_, Some(libc::EIO)) => DeviceError::Gone("EIO: the camera stopped answering".into()),
        (_, Some(libc::ENOSPC)) => DeviceError::Bandwidth,
        _ => io(e),
    }
}

/// The mode a device reads back (`VIDIOC_G_FMT`, `VIDIOC_G_PARM`): its frame interval as a rate.
pub fn mode_from(got: &v4l::Format, params: &v4l::video::capture::Parameters) -> Mode {
    let fps = if params.interval.numerator > 0 {
        (params.interval.denominator as f64 / params.interval.numerator as f64).round() as u32
    } else {
        0
    };
    Mode { fourcc: got.fourcc.str().unwrap_or("????").to_string(), width_px: got.width, height_px: got.height, fps }
}

/// A control's value as a number: integers, booleans and menu indices are; strings and
/// compound controls are not.
pub fn control_number(v: &v4l::control::Value) -> Option<i64> {
    match v {
        v4l::control::Value::Integer(v) => Some(*v),
        v4l::control::Value::Boolean(b) => Some(*b as i64),
        _ => None,
    }
}

/// A dequeued buffer as the station keeps it: the bytes the driver says it used, the sequence,
/// the stamp and the ERROR flag.
pub fn buffer_from(bytes: &[u8], meta: &v4l::buffer::Metadata) -> Buffer {
    let used = (meta.bytesused as usize).min(bytes.len());
    Buffer {
        bytes: bytes[..used].to_vec(),
        sequence: meta.sequence as u64,
        timestamp: Duration::new(
            meta.timestamp.sec.max(0) as u64,
            (meta.timestamp.usec.clamp(0, 999_999) * 1000) as u32,
        ),
        error: meta.flags.contains(v4l::buffer::Flags::ERROR),
    }
}

/// What a buffer's stamp marks, from its flags (`V4L2_BUF_FLAG_TSTAMP_SRC_*`).
pub fn stamps_start_of_exposure(flags: v4l::buffer::Flags) -> bool {
    (flags & v4l::buffer::Flags::TSTAMP_SRC_MASK) == v4l::buffer::Flags::TSTAMP_SRC_SOE
}

impl CameraDevice for V4l2Device {
    fn identity(&self) -> &Identity {
        &self.identity
    }

    fn modes(&mut self) -> Result<Vec<Mode>, DeviceError> {
        let mut out = Vec::new();
        for f in self.device.enum_formats().map_err(io)? {
            let fourcc = f.fourcc.str().unwrap_or("????").to_string();
            for size in self.device.enum_framesizes(f.fourcc).map_err(io)? {
                for d in size.size.to_discrete() {
                    let rates = self.device.enum_frameintervals(f.fourcc, d.width, d.height).unwrap_or_default();
                    let mut fps: Vec<u32> = rates
                        .iter()
                        .filter_map(|r| match &r.interval {
                            v4l::frameinterval::FrameIntervalEnum::Discrete(fr) if fr.numerator > 0 => {
                                Some((fr.denominator as f64 / fr.numerator as f64).round() as u32)
                            }
                            _ => None,
                        })
                        .collect();
                    if fps.is_empty() {
                        fps.push(0);
                    }
                    for r in fps {
                        out.push(Mode { fourcc: fourcc.clone(), width_px: d.width, height_px: d.height, fps: r });
                    }
                }
            }
        }
        Ok(out)
    }

    fn set_mode(&mut self, mode: &Mode) -> Result<Mode, DeviceError> {
        let cc: [u8; 4] = mode
            .fourcc
            .as_bytes()
            .try_into()
            .map_err(|_| DeviceError::Io(format!("`{}` is not a four-character code", mode.fourcc)))?;
        let asked = v4l::Format::new(mode.width_px, mode.height_px, v4l::FourCC::new(&cc));
        self.device.set_format(&asked).map_err(io)?;
        if mode.fps > 0 {
            self.device.set_params(&v4l::video::capture::Parameters::with_fps(mode.fps)).map_err(io)?;
        }
        let got = self.device.format().map_err(io)?;
        let params = self.device.params().map_err(io)?;
        Ok(mode_from(&got, &params))
    }

    fn controls(&mut self) -> Result<Vec<ControlInfo>, DeviceError> {
        let descs = self.device.query_controls().map_err(io)?;
        let mut out = Vec::new();
        for d in descs {
            if matches!(d.typ, v4l::control::Type::CtrlClass | v4l::control::Type::Button) {
                continue;
            }
            let Some(value) = self.device.control(d.id).ok().and_then(|c| control_number(&c.value)) else {
                continue;
            };
            out.push(ControlInfo {
                name: kernel_name(&d.name),
                value,
                min: d.minimum,
                max: d.maximum,
                step: d.step.max(1) as i64,
            });
        }
        Ok(out)
    }

    fn get_control(&mut self, name: &str) -> Result<i64, DeviceError> {
        let (id, _) = self.control_id(name)?;
        let c =
            self.device.control(id).map_err(|e| DeviceError::Control { name: name.into(), cause: e.to_string() })?;
        control_number(&c.value)
            .ok_or_else(|| DeviceError::Control { name: name.into(), cause: format!("not a number ({:?})", c.value) })
    }

    fn set_control(&mut self, name: &str, value: i64) -> Result<(), DeviceError> {
        let (id, _) = self.control_id(name)?;
        self.device
            .set_control(v4l::control::Control { id, value: v4l::control::Value::Integer(value) })
            .map_err(|e| DeviceError::Control { name: name.into(), cause: e.to_string() })
    }

    fn stream_on(&mut self) -> Result<(), DeviceError> {
        if self.stream.is_some() {
            return Ok(());
        }
        let stream = v4l::io::mmap::Stream::with_buffers(&self.device, Type::VideoCapture, self.buffers).map_err(io)?;
        self.stream = Some(stream);
        // The first `next` queues every buffer and starts the stream: ENOSPC (the bus refuses
        // the bandwidth) comes from here. Its frame is kept for the first dequeue.
        match self.take(Duration::from_secs(5)) {
            Ok(b) => {
                self.pending = Some(b);
                Ok(())
            }
            Err(e) => {
                if let Some(mut s) = self.stream.take() {
                    let _ = s.stop();
                }
                Err(e)
            }
        }
    }

    fn stream_off(&mut self) -> Result<(), DeviceError> {
        self.pending = None;
        if let Some(mut s) = self.stream.take() {
            s.stop().map_err(io)?;
        }
        Ok(())
    }

    fn streaming(&self) -> bool {
        self.stream.is_some()
    }

    fn dequeue(&mut self, timeout: Duration) -> Result<Buffer, DeviceError> {
        if let Some(b) = self.pending.take() {
            return Ok(b);
        }
        self.take(timeout)
    }

    fn now(&self) -> Duration {
        monotonic_now()
    }

    fn backend(&self) -> String {
        format!("V4L2 ({})", self.driver)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_names_follow_v4l2_ctl() {
        // Names as uvcvideo describes them and as `v4l2-ctl --list-ctrls` prints them.
        assert_eq!(kernel_name("Exposure Time, Absolute"), "exposure_time_absolute");
        assert_eq!(kernel_name("White Balance, Automatic"), "white_balance_automatic");
        assert_eq!(kernel_name("Auto Exposure"), "auto_exposure");
        assert_eq!(kernel_name("Power Line Frequency"), "power_line_frequency");
    }

    #[test]
    fn a_file_that_is_no_device_is_refused_as_no_capture_node() {
        let f = tempfile::NamedTempFile::new().unwrap();
        match V4l2Device::open(f.path()) {
            Err(DeviceError::NotCapture { why, .. }) => assert!(why.contains("not a character device")),
            Err(e) => panic!("unexpected error {e}"),
            Ok(_) => panic!("a plain file opened as a camera"),
        }
        // /dev/null is a character device that answers no V4L2 ioctl.
        match V4l2Device::open(Path::new("/dev/null")) {
            Err(DeviceError::NotCapture { why, .. }) => assert!(why.contains("VIDIOC_QUERYCAP"), "{why}"),
            Err(e) => panic!("unexpected error {e}"),
            Ok(_) => panic!("/dev/null opened as a camera"),
        }
    }

    #[test]
    fn the_monotonic_clock_advances_with_instant() {
        let a = monotonic_now();
        std::thread::sleep(Duration::from_millis(5));
        let b = monotonic_now();
        assert!(b > a && b - a >= Duration::from_millis(5));
    }

    /// Structures as an ELP camera's driver fills them (uvcvideo), recorded by hand from the
    /// kernel's definitions: no device needed.
    #[test]
    fn recorded_buffers_formats_and_controls_read_as_the_station_keeps_them() {
        use v4l::buffer::{Flags, Metadata};
        // A buffer uvcvideo flagged ERROR (a lost packet), stamped start-of-exposure, with 3 of
        // its 8 bytes used.
        let meta = Metadata {
            bytesused: 3,
            flags: Flags::MAPPED | Flags::QUEUED | Flags::ERROR | Flags::TIMESTAMP_MONOTONIC | Flags::TSTAMP_SRC_SOE,
            field: 1,
            timestamp: v4l::Timestamp { sec: 12, usec: 345_678 },
            sequence: 41,
        };
        let b = buffer_from(&[1, 2, 3, 4, 5, 6, 7, 8], &meta);
        assert_eq!((b.bytes.as_slice(), b.sequence, b.error), (&[1u8, 2, 3][..], 41, true));
        assert_eq!(b.timestamp, Duration::new(12, 345_678_000));
        assert!(stamps_start_of_exposure(meta.flags));
        assert!(!stamps_start_of_exposure(Flags::TIMESTAMP_MONOTONIC));
        let clean = Metadata { flags: Flags::MAPPED | Flags::DONE, bytesused: 99, ..meta };
        let b = buffer_from(&[0; 8], &clean);
        assert!(!b.error && b.bytes.len() == 8, "bytesused beyond the buffer is cut to it");
        // The mode read back: MJPG 3264 × 2448 at an interval of 1/15 s; 2/61 is 30.5 fps → 31.
        let f = v4l::Format::new(3264, 2448, v4l::FourCC::new(b"MJPG"));
        let mut p = v4l::video::capture::Parameters::with_fps(15);
        assert_eq!(mode_from(&f, &p).to_string(), "MJPG 3264×2448 at 15 fps");
        p.interval = v4l::Fraction::new(2, 61);
        assert_eq!(mode_from(&f, &p).fps, 31);
        p.interval = v4l::Fraction::new(0, 1);
        assert_eq!(mode_from(&f, &p).fps, 0, "a device that states no interval");
        // Controls: integers, booleans and menus (auto_exposure is a menu read as its index).
        assert_eq!(control_number(&v4l::control::Value::Integer(156)), Some(156));
        assert_eq!(control_number(&v4l::control::Value::Boolean(true)), Some(1));
        assert_eq!(control_number(&v4l::control::Value::String("x".into())), None);
        // Queue errors: unplugged, gone silent, bandwidth, a timeout.
        let e = |n| std::io::Error::from_raw_os_error(n);
        assert_eq!(queue_error(e(libc::ENODEV)), DeviceError::Gone("ENODEV: unplugged".into()));
        assert_eq!(queue_error(e(libc::EIO)), DeviceError::Gone("EIO: the camera stopped answering".into()));
        assert_eq!(queue_error(e(libc::ENOSPC)), DeviceError::Bandwidth);
        assert!(matches!(queue_error(std::io::ErrorKind::TimedOut.into()), DeviceError::Timeout(_)));
    }

    #[test]
    fn the_hub_chain_is_read_from_the_sysfs_path_and_its_first_link_is_shared() {
        let chain = |p: &str| hub_chain(Path::new(p));
        // Behind two cascaded hubs: 3-1 at the root port, 3-1.4 below it.
        let deep = chain("/sys/devices/pci0000:00/0000:00:14.0/usb3/3-1/3-1.4/3-1.4.2");
        assert_eq!(deep.as_deref(), Some("3-1/3-1.4/3-1.4.2"));
        let beside = chain("/sys/devices/pci0000:00/0000:00:14.0/usb3/3-1/3-1.2");
        // Straight on a root port: a link of its own.
        let alone = chain("/sys/devices/pci0000:00/0000:00:14.0/usb3/3-2");
        let link = |c: Option<String>| Identity { hub: c, ..Default::default() }.upstream_link();
        assert_eq!(link(deep), Some("3-1".into()));
        assert_eq!(link(beside), Some("3-1".into()));
        assert_eq!(link(alone), Some("3-2".into()));
        // The interface directory (`3-1.4:1.0`) is not a hub.
        assert_eq!(chain("/sys/devices/pci0000:00/0000:00:14.0/usb3/3-1/3-1.4:1.0").as_deref(), Some("3-1"));
        assert_eq!(chain("/sys/devices/virtual/video4linux"), None);
    }

    /// The real device path on a virtual capture node (`modprobe vivid`): skipped, saying so,
    /// where the machine has none.
    #[test]
    fn a_vivid_node_opens_negotiates_and_streams_where_one_exists() {
        let vivid = nodes().into_iter().find(|n| {
            let name = n.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default();
            std::fs::read_to_string(Path::new("/sys/class/video4linux").join(name).join("name"))
                .is_ok_and(|s| s.contains("vivid"))
        });
        let Some(node) = vivid else {
            eprintln!("skipped: no vivid node on this machine (modprobe vivid makes one)");
            return;
        };
        let mut d = V4l2Device::open(&node).unwrap();
        assert!(!d.modes().unwrap().is_empty());
        let got = d.set_mode(&Mode { fourcc: "YUYV".into(), width_px: 640, height_px: 480, fps: 0 }).unwrap();
        assert_eq!((got.width_px, got.height_px), (640, 480));
        d.stream_on().unwrap();
        let a = d.dequeue(Duration::from_secs(2)).unwrap();
        let b = d.dequeue(Duration::from_secs(2)).unwrap();
        assert!(b.timestamp > a.timestamp && !b.bytes.is_empty());
        d.stream_off().unwrap();
    }
}
