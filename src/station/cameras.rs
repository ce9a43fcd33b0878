//! Opening the station's cameras from `[cameras]`: each source's device, names that hold (a node
//! that is not a video-capture node, an identity other than the expected one, two cameras on one
//! device: each refused by name and cause), the bus each camera shares, and every camera set up
//! and proven by [`StreamedCamera::open`]. `cubeqc cameras check` and the station open cameras
//! through the same [`open_cameras`].

use crate::hardware::camera::device::{CameraDevice, DeviceError, Identity};
use crate::hardware::camera::streamed::{
    check_identity, BusPermits, CaptureOptions, Reopen, StreamedCamera, Streaming,
};
use crate::hardware::camera::v4l2::V4l2Device;
use crate::hardware::camera::{CameraError, CameraSource, OpenCvCamera, SourceKind};
use crate::hardware::clock::Clock;
use crate::hardware::Camera;
use crate::station::config::CamerasConfig;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// Devices the station's own code does not open (the simulation's `fake:` devices).
pub trait ExtraDevices {
    /// Opens `path` of a `fake:` source as camera `camera`; None when this opener has none.
    fn open_fake(&self, camera: usize, path: &Path) -> Option<Result<Box<dyn CameraDevice>, DeviceError>>;
    /// What opens it again after it was unplugged.
    fn reopen_fake(&self, camera: usize, path: &Path) -> Option<Reopen>;
}

/// What opens a source's device again once it is back: a V4L2 node at the by-path link it was
/// found at (a replug gives it a new `/dev/videoN`, the link follows), a fake through its opener.
fn reopener(camera: usize, source: &CameraSource, id: &Identity, extra: Option<&dyn ExtraDevices>) -> Option<Reopen> {
    match source.kind() {
        SourceKind::Device(p) => {
            let link = id.by_path.as_ref().map(|l| Path::new("/dev/v4l/by-path").join(l)).unwrap_or(p);
            Some(Box::new(move || V4l2Device::open(&resolve(&link)).map(|d| Box::new(d) as Box<dyn CameraDevice>)))
        }
        SourceKind::Fake(p) => extra.and_then(|x| x.reopen_fake(camera, &p)),
        _ => None,
    }
}

/// The node a device source names: by-path links resolved (the recommended name), the node
/// itself otherwise.
pub fn resolve(path: &Path) -> PathBuf {
    std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf())
}

fn device_error(camera: usize, source: &CameraSource, e: DeviceError) -> CameraError {
    CameraError::Failed { camera, source_name: source.source.clone(), message: e.to_string() }
}

/// Opens the device of a source that names one (not `sim`, not a file).
pub fn open_device(
    camera: usize,
    source: &CameraSource,
    extra: Option<&dyn ExtraDevices>,
) -> Result<Box<dyn CameraDevice>, CameraError> {
    match source.kind() {
        SourceKind::Device(p) => V4l2Device::open(&resolve(&p))
            .map(|d| Box::new(d) as Box<dyn CameraDevice>)
            .map_err(|e| device_error(camera, source, e)),
        SourceKind::Fake(p) => match extra.and_then(|x| x.open_fake(camera, &p)) {
            Some(r) => r.map_err(|e| device_error(camera, source, e)),
            None => Err(CameraError::Failed {
                camera,
                source_name: source.source.clone(),
                message: "fake devices exist only on the simulated station (simulate = true) and in `cubeqc cameras`"
                    .into(),
            }),
        },
        SourceKind::Sim | SourceKind::File(_) => {
            Err(CameraError::Failed { camera, source_name: source.source.clone(), message: "names no device".into() })
        }
    }
}

/// What one camera's opening gave.
pub struct Opened {
    pub camera: usize,
    pub result: Result<Box<dyn Camera>, CameraError>,
    /// The device's identity where one was opened.
    pub identity: Option<Identity>,
}

/// Whether two identities are one device: the same node, or the same by-path link.
fn same_device(a: &Identity, b: &Identity) -> bool {
    a.node == b.node || (a.by_path.is_some() && a.by_path == b.by_path)
}

/// A configured camera's device as opened, before it is set up.
type OpenedDevice<'a> = (usize, &'a CameraSource, Result<Box<dyn CameraDevice>, CameraError>);

/// Opens every camera whose source is not `sim` (those the simulated station renders itself):
/// devices, fakes and files. Each camera's result is returned, in camera order, so that a check
/// reports all of them; the station stops at the first refusal.
pub fn open_cameras(cfg: &CamerasConfig, clock: Arc<dyn Clock>, extra: Option<&dyn ExtraDevices>) -> Vec<Opened> {
    let timeout = Duration::from_millis(cfg.timeout_ms);
    let mut devices: Vec<OpenedDevice> = Vec::new();
    let mut out = Vec::new();
    for (i, src) in cfg.sources.iter().enumerate() {
        let camera = i + 1;
        match src.kind() {
            SourceKind::Sim => {}
            SourceKind::File(_) => {
                let wall = Duration::from_millis(cfg.timeout_ms).div_f64(clock.speed().max(1.0));
                let r = OpenCvCamera::open(camera, src, wall).map(|c| Box::new(c) as Box<dyn Camera>);
                out.push(Opened { camera, result: r, identity: None });
            }
            SourceKind::Device(_) | SourceKind::Fake(_) => devices.push((camera, src, open_device(camera, src, extra))),
        }
    }
    // A device other than the one expected is refused first; then, of two cameras on one
    // device, the later one.
    let mut seen: Vec<(usize, Identity)> = Vec::new();
    for (camera, src, r) in devices.iter_mut() {
        let Ok(d) = r else { continue };
        let id = d.identity().clone();
        if let Err(e) = check_identity(*camera, src, &id) {
            *r = Err(e);
            continue;
        }
        if let Some((other, _)) = seen.iter().find(|(_, s)| same_device(s, &id)) {
            *r = Err(CameraError::Failed {
                camera: *camera,
                source_name: id.node.clone(),
                message: format!(
                    "resolves to the same device as camera {other} ({})",
                    id.by_path.as_deref().unwrap_or(&id.node)
                ),
            });
            continue;
        }
        seen.push((*camera, id));
    }
    let mut permits: BTreeMap<String, Arc<BusPermits>> = BTreeMap::new();
    // Cameras share the bandwidth of the USB link up to the root port, whatever hubs lie below.
    let bus_of = |id: &Identity| id.upstream_link().unwrap_or_else(|| id.node.clone());
    let mut streaming_on: BTreeMap<String, Vec<usize>> = BTreeMap::new();
    for (camera, src, r) in devices {
        let (result, identity) = match r {
            Err(e) => (Err(e), None),
            Ok(d) => {
                let id = d.identity().clone();
                let bus = bus_of(&id);
                let opts = CaptureOptions {
                    timeout,
                    permits: (cfg.streaming == Streaming::PerCapture).then(|| {
                        permits.entry(bus.clone()).or_insert_with(|| BusPermits::new(cfg.streams_per_bus)).clone()
                    }),
                    ..CaptureOptions::from_config(cfg, clock.clone())
                };
                let reopen = reopener(camera, src, &id, extra);
                let opened = StreamedCamera::open(camera, src, d, opts).map(|c| match reopen {
                    Some(r) => c.with_reopen(r),
                    None => c,
                });
                let r = match opened {
                    Err(CameraError::Bandwidth { camera, bus, .. }) => Err(CameraError::Bandwidth {
                        camera,
                        others: streaming_on.get(&bus).cloned().unwrap_or_default(),
                        bus,
                    }),
                    Err(e) => Err(e),
                    Ok(c) => {
                        if cfg.streaming == Streaming::Continuous {
                            streaming_on.entry(bus).or_default().push(camera);
                        }
                        Ok(Box::new(c) as Box<dyn Camera>)
                    }
                };
                (r, Some(id))
            }
        };
        out.push(Opened { camera, result, identity });
    }
    out.sort_by_key(|o| o.camera);
    out
}
