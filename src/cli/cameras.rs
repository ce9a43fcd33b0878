//! `cubeqc cameras list|check|identify|focus`: commissioning the six cameras. Each works on real
//! V4L2 devices and on `fake:` scenario sources (which render the simulated cube).

use super::*;
use crate::hardware::camera::device::{CameraDevice, Identity, Mode};
use crate::hardware::camera::still::{self, CameraStamp};
use crate::hardware::camera::streamed::CameraSettings;
use crate::hardware::camera::{v4l2, CameraError, SourceKind};
use crate::hardware::clock::{Clock, SystemClock};
use crate::hardware::Camera;
use crate::station::cameras::{open_cameras, Opened};
use crate::station::StationConfig;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Debug, Subcommand)]
pub enum CamerasCommand {
    /// Every video node (by-path, by-id, serial, card, bus, whether it captures, its MJPG
    /// 3264×2448 frame rates), grouped by bus; then the configuration's fake: sources.
    List {
        #[arg(long, default_value = "config/station.toml")]
        config: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Open every configured camera as the station does (identity, mode, controls set and read
    /// back, streaming within the bus's bandwidth, one frame decoded): one line per camera,
    /// `camera N: ready …` or `camera N: FAIL why`, then `cameras: K of 6 ready`. Exit 0 only when
    /// all are ready.
    Check {
        #[arg(long, default_value = "config/station.toml")]
        config: PathBuf,
        #[arg(long)]
        json: bool,
        /// When every camera is ready, write their settings hashes into this calibration file
        /// (`[camera_settings]`): the settings its campaign was taken with.
        #[arg(long)]
        stamp: Option<PathBuf>,
    },
    /// Cover one lens: names the camera and the node that went dark (exit 1 when none did).
    Identify {
        #[arg(long, default_value = "config/station.toml")]
        config: PathBuf,
        /// Give up after this many seconds.
        #[arg(long, default_value_t = 30.0)]
        timeout_s: f64,
    },
    /// Each camera's delay from a change of light to the buffer stamp that first shows it: the
    /// board's indicator LED (D12) flashes at random phases; `camera N: latency L ms (± J ms over
    /// K flashes), exposure E ms`, written into the configuration's calibration with the settings
    /// hash. Captures then take a frame's stamp less its latency as its start of exposure.
    Latency {
        #[arg(long, default_value = "config/station.toml")]
        config: PathBuf,
        /// Only this camera (1‥6).
        #[arg(long)]
        camera: Option<usize>,
        /// Flashes (about a quarter fall inside an exposure and place it).
        #[arg(long, default_value_t = 40)]
        flashes: usize,
    },
    /// Live edge width of camera N's face (the Gaussian sigma of its edges, px: smaller is
    /// sharper) with the best value held, for turning the varifocal ring.
    Focus {
        /// The camera, 1‥6.
        camera: usize,
        #[arg(long, default_value = "config/station.toml")]
        config: PathBuf,
        /// Stop after this many frames (0: until interrupted).
        #[arg(long, default_value_t = 0)]
        frames: u64,
        /// At the end, stamp the camera's focus band (the edge width of its sharpest frame, as the
        /// capture's coarse look measures it) into this calibration file; needs --frames.
        #[arg(long)]
        stamp: Option<PathBuf>,
    },
}

fn load_config(config: &Path) -> anyhow::Result<StationConfig> {
    Ok(crate::config::load_or_default(config, StationConfig::load)?)
}

/// Opens the configured cameras as the station does, with fakes rendering a still scene.
fn open_all(cfg: &StationConfig, clock: Arc<dyn Clock>) -> anyhow::Result<Vec<Opened>> {
    Ok(open_all_with_scene(cfg, clock)?.0)
}

/// [`open_all`], and the still scene the fakes render (None: no fake camera configured).
fn open_all_with_scene(
    cfg: &StationConfig,
    clock: Arc<dyn Clock>,
) -> anyhow::Result<(Vec<Opened>, Option<Arc<crate::sim::station::WorldScene>>)> {
    let any_fake = cfg.cameras.sources.iter().any(|s| matches!(s.kind(), SourceKind::Fake(_)));
    let scene = Arc::new(crate::sim::station::still_scene(cfg)?);
    let fakes = crate::sim::fake_camera::FakeOpener::new(scene.clone(), clock.clone());
    Ok((open_cameras(&cfg.cameras, clock, Some(&fakes)), any_fake.then_some(scene)))
}

fn identity_text(id: &Identity) -> String {
    let mut parts = vec![id.by_path.as_ref().map_or_else(|| id.node.clone(), |p| format!("by-path {p}"))];
    if let Some(s) = &id.serial {
        parts.push(format!("serial {s}"));
    }
    if let Some(b) = &id.bus {
        parts.push(format!("bus {b}"));
    }
    parts.join(", ")
}

pub(super) fn run_cameras(c: CamerasCommand) -> anyhow::Result<ExitCode> {
    match c {
        CamerasCommand::List { config, json } => list(&config, json),
        CamerasCommand::Check { config, json, stamp } => check(&config, json, stamp.as_deref()),
        CamerasCommand::Identify { config, timeout_s } => identify(&config, timeout_s),
        CamerasCommand::Focus { camera, config, frames, stamp } => focus(&config, camera, frames, stamp.as_deref()),
        CamerasCommand::Latency { config, camera, flashes } => super::latency::latency(&config, camera, flashes),
    }
}

#[derive(serde::Serialize)]
struct ListedNode {
    identity: Identity,
    /// Why it cannot be opened as a camera (None: it captures).
    refused: Option<String>,
    /// Frame rates of MJPG 3264×2448.
    full_mode_fps: Vec<u32>,
}

fn listed(mut device: Result<Box<dyn CameraDevice>, String>, fallback: Identity) -> ListedNode {
    match device.as_mut() {
        Ok(d) => {
            let full = Mode { fourcc: "MJPG".into(), width_px: 3264, height_px: 2448, fps: 0 };
            let mut fps: Vec<u32> =
                d.modes().unwrap_or_default().iter().filter(|m| m.same_size(&full)).map(|m| m.fps).collect();
            fps.sort_unstable();
            fps.dedup();
            ListedNode { identity: d.identity().clone(), refused: None, full_mode_fps: fps }
        }
        Err(e) => ListedNode { identity: fallback, refused: Some(e.clone()), full_mode_fps: Vec::new() },
    }
}

fn list(config: &Path, json: bool) -> anyhow::Result<ExitCode> {
    let mut nodes: Vec<ListedNode> = Vec::new();
    for node in v4l2::nodes() {
        let id = v4l2::identify(&node);
        let d = v4l2::V4l2Device::open(&node).map(|d| Box::new(d) as Box<dyn CameraDevice>).map_err(|e| e.to_string());
        nodes.push(listed(d, id));
    }
    let cfg = load_config(config)?;
    let clock: Arc<dyn Clock> = Arc::new(SystemClock::new());
    let scene = crate::sim::station::still_scene(&cfg)?;
    let fakes = crate::sim::fake_camera::FakeOpener::new(Arc::new(scene), clock);
    for (i, s) in cfg.cameras.sources.iter().enumerate() {
        if let SourceKind::Fake(p) = s.kind() {
            let node = Identity { node: s.source.clone(), ..Default::default() };
            nodes.push(listed(fakes.open(i + 1, &p).map_err(|e| e.to_string()), node));
        }
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&nodes)?);
        return Ok(ExitCode::SUCCESS);
    }
    if nodes.is_empty() {
        println!("no video nodes (/sys/class/video4linux is empty) and no fake: sources in {}", config.display());
    }
    let mut buses: std::collections::BTreeMap<String, Vec<&ListedNode>> = Default::default();
    for n in &nodes {
        buses.entry(n.identity.bus.clone().unwrap_or_else(|| "unknown".into())).or_default().push(n);
    }
    for (bus, ns) in buses {
        println!("bus {bus}: {} node{}", ns.len(), if ns.len() == 1 { "" } else { "s" });
        for n in ns {
            let id = &n.identity;
            let what = match &n.refused {
                Some(why) => format!("no capture: {why}"),
                None if n.full_mode_fps.is_empty() => "captures; no MJPG 3264×2448 mode".into(),
                None => format!(
                    "captures; MJPG 3264×2448 at {} fps",
                    n.full_mode_fps.iter().map(u32::to_string).collect::<Vec<_>>().join(", ")
                ),
            };
            println!("  {}  {}", id.node, what);
            println!(
                "    by-path {}  by-id {}  serial {}  card {}",
                id.by_path.as_deref().unwrap_or("-"),
                id.by_id.as_deref().unwrap_or("-"),
                id.serial.as_deref().unwrap_or("-"),
                if id.card.is_empty() { "-" } else { &id.card },
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

#[derive(serde::Serialize)]
struct CheckLine {
    camera: usize,
    ready: bool,
    /// Why it is not ready.
    cause: Option<String>,
    settings: Option<CameraSettings>,
    /// The frame decoded: sequence, exposure after the check began (ms).
    frame: Option<crate::hardware::FrameInfo>,
    /// Platform and face grey of that frame (None: no face found in it).
    levels: Option<[f64; 2]>,
    /// The coarse look at it (outline, edge width, levels).
    #[serde(skip)]
    look: Option<still::Look>,
    /// The thumbnail of its empty imaging point.
    #[serde(skip)]
    view: Option<Vec<u8>>,
}

impl CheckLine {
    fn new(camera: usize) -> Self {
        Self { camera, ready: false, cause: None, settings: None, frame: None, levels: None, look: None, view: None }
    }
}

fn failed_line(camera: usize, e: CameraError) -> CheckLine {
    CheckLine { cause: Some(e.cause()), ..CheckLine::new(camera) }
}

fn check(config: &Path, json: bool, stamp: Option<&Path>) -> anyhow::Result<ExitCode> {
    let cfg = load_config(config)?;
    let clock: Arc<dyn Clock> = Arc::new(SystemClock::new());
    let (opened, scene) = open_all_with_scene(&cfg, clock.clone())?;
    let analysis = crate::station::controller::camera_analyses(&cfg.analysis)?;
    // The views stamped before, from the calibration the configuration names (none: not compared).
    let stored: BTreeMap<usize, Vec<u8>> = crate::calibration::Calibration::load(&cfg.analysis.calibration, None)
        .map(|c| {
            c.camera_stamps.iter().filter_map(|(k, s)| Some((k.parse::<usize>().ok()?, s.view_bytes()?))).collect()
        })
        .unwrap_or_default();
    let mut lines: Vec<CheckLine> = Vec::new();
    for (i, src) in cfg.cameras.sources.iter().enumerate() {
        if src.is_sim() {
            lines.push(CheckLine {
                cause: Some("source `sim`: rendered by the simulated station, no device to check".into()),
                ..CheckLine::new(i + 1)
            });
        }
    }
    let mut cams: Vec<(Box<dyn Camera>, CheckLine)> = Vec::new();
    for o in opened {
        match o.result {
            Err(e) => lines.push(failed_line(o.camera, e)),
            Ok(mut cam) => match cam.capture(clock.elapsed()) {
                Err(e) => lines.push(failed_line(o.camera, e)),
                Ok(shot) => {
                    let levels = crate::analysis::analyze_face(&shot.frame, &analysis[o.camera.min(6)])
                        .ok()
                        .map(|m| [m.quality.levels[0], m.quality.levels[1]]);
                    let look = still::look(&shot.frame);
                    let line = CheckLine {
                        ready: true,
                        settings: cam.settings(),
                        frame: Some(shot.info),
                        levels,
                        look: Some(look),
                        ..CheckLine::new(o.camera)
                    };
                    cams.push((cam, line));
                }
            },
        }
    }
    // Each camera's view of its empty imaging point (on the simulated still scene the cubes are
    // taken off; on the station the points are as they are).
    if let Some(scene) = &scene {
        scene.empty_imaging_points();
    }
    for (cam, line) in cams.iter_mut() {
        match cam.capture(clock.elapsed()) {
            Ok(shot) => line.view = Some(still::thumbnail(&shot.frame)),
            Err(e) => *line = failed_line(line.camera, e),
        }
    }
    for (_, line) in cams.iter_mut() {
        if let Some(why) = line.view.as_ref().and_then(|v| still::swapped_view(line.camera, v, &stored)) {
            line.ready = false;
            line.cause = Some(why);
        }
    }
    lines.extend(cams.into_iter().map(|(_, l)| l));
    lines.sort_by_key(|l| l.camera);
    let ready = lines.iter().filter(|l| l.ready).count();
    if json {
        println!("{}", serde_json::to_string_pretty(&serde_json::json!({ "cameras": lines, "ready": ready }))?);
    } else {
        for l in &lines {
            match (&l.cause, &l.settings) {
                (Some(why), _) => println!("camera {}: FAIL {why}", l.camera),
                (None, Some(s)) => println!(
                    "camera {}: ready {}, {}, {}, {} controls proven,{} settings {}",
                    l.camera,
                    identity_text(&s.identity),
                    s.backend,
                    s.mode,
                    cfg.cameras.sources.get(l.camera - 1).map_or(0, |src| src.controls.len()),
                    l.levels.map_or(String::new(), |[p, f]| format!(" grey platform {p:.0} face {f:.0},")),
                    s.hash
                ),
                (None, None) => println!("camera {}: ready (a file source)", l.camera),
            }
        }
        println!("cameras: {ready} of {} ready", lines.len());
    }
    let all = ready == lines.len() && !lines.is_empty();
    if let Some(path) = stamp {
        if !all {
            eprintln!("cubeqc: {} not stamped: not every camera is ready", path.display());
            return Ok(ExitCode::from(1));
        }
        stamp_calibration(path, &lines)?;
        eprintln!("stamped the settings, levels and views of {} cameras into {}", lines.len(), path.display());
    }
    Ok(ExitCode::from(if all { 0 } else { 1 }))
}

/// Writes `[camera_settings]`, `[camera_levels]` and `[camera_stamps]` into a calibration file,
/// keeping the rest of it as it is.
fn stamp_calibration(path: &Path, lines: &[CheckLine]) -> anyhow::Result<()> {
    let mut doc = calibration_doc(path)?;
    let old = crate::calibration::Calibration::load(path, None).ok();
    let round = |v: f64| (v * 10.0).round() / 10.0;
    let mut hashes = toml_edit::Table::new();
    let mut levels = toml_edit::Table::new();
    let mut stamps: BTreeMap<String, CameraStamp> = BTreeMap::new();
    for l in lines {
        let key = l.camera.to_string();
        if let Some(s) = &l.settings {
            hashes.insert(&key, toml_edit::value(s.hash.as_str()));
        }
        if let Some([platform, face]) = l.levels {
            let arr: toml_edit::Array = [round(platform), round(face)].into_iter().collect();
            levels.insert(&key, toml_edit::value(arr));
        }
        // A latency measured before with the same settings stays.
        let mut st = old.as_ref().and_then(|c| c.camera_stamps.get(&key)).cloned().unwrap_or_default();
        if st.latency_settings.as_deref() != l.settings.as_ref().map(|s| s.hash.as_str()) {
            st.latency_ms = None;
            st.latency_settings = None;
        }
        if let Some(look) = &l.look {
            st.levels = Some([round(look.background), round(look.face.unwrap_or(look.background))]);
            st.edge_px = look.outline.map(|o| crate::hardware::camera::still::focus_band(o.edge_px));
        }
        if let Some(v) = &l.view {
            st.set_view(v);
        }
        stamps.insert(key, st);
    }
    doc.insert("camera_settings", toml_edit::Item::Table(hashes));
    doc.insert("camera_levels", toml_edit::Item::Table(levels));
    write_stamps(path, doc, &stamps)
}

/// The calibration file at `path` as an editable document (its comments and layout kept).
fn calibration_doc(path: &Path) -> anyhow::Result<toml_edit::DocumentMut> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    text.parse().with_context(|| format!("{} is not a calibration file (TOML)", path.display()))
}

/// `stamps` as the `[camera_stamps]` of `doc`, written to `path` at once; the written file must
/// still load as a calibration.
fn write_stamps(
    path: &Path,
    mut doc: toml_edit::DocumentMut,
    stamps: &BTreeMap<String, CameraStamp>,
) -> anyhow::Result<()> {
    let stamps_text = toml::to_string(&serde_json::json!({ "camera_stamps": stamps }))?;
    let stamps_doc: toml_edit::DocumentMut = stamps_text.parse()?;
    if let Some(item) = stamps_doc.get("camera_stamps") {
        doc.insert("camera_stamps", item.clone());
    }
    crate::config::write_atomic(path, doc.to_string().as_bytes())
        .with_context(|| format!("cannot write {}", path.display()))?;
    crate::calibration::Calibration::load(path, None)?;
    Ok(())
}

fn mean_of(cam: &mut Box<dyn Camera>, clock: &Arc<dyn Clock>) -> Result<f64, CameraError> {
    match cam.capture(clock.elapsed()) {
        Ok(shot) => Ok(crate::hardware::camera::mean_grey(&shot.frame)),
        Err(CameraError::Black { mean, .. }) => Ok(mean),
        Err(e) => Err(e),
    }
}

/// A camera watched by `identify`: its number, identity, the camera and its mean grey uncovered.
type Watched = (usize, Option<Identity>, Box<dyn Camera>, f64);

fn identify(config: &Path, timeout_s: f64) -> anyhow::Result<ExitCode> {
    let cfg = load_config(config)?;
    let clock: Arc<dyn Clock> = Arc::new(SystemClock::new());
    let mut cams: Vec<Watched> = Vec::new();
    for o in open_all(&cfg, clock.clone())? {
        match o.result {
            Ok(mut c) => {
                let base = mean_of(&mut c, &clock)?;
                cams.push((o.camera, o.identity, c, base));
            }
            Err(e) => eprintln!("{e}"),
        }
    }
    if cams.is_empty() {
        anyhow::bail!("no configured camera could be opened: run `cubeqc cameras check` for the causes");
    }
    println!("cover one lens now ({} cameras watched, {timeout_s:.0} s)", cams.len());
    let deadline = Instant::now() + Duration::from_secs_f64(timeout_s.max(0.0));
    while Instant::now() < deadline {
        for (camera, id, cam, base) in cams.iter_mut() {
            let now = mean_of(cam, &clock)?;
            if now < 0.4 * *base {
                let node = id.as_ref().map_or_else(|| "a file source".into(), identity_text);
                println!("camera {camera} went dark (mean grey {base:.0} → {now:.0}): {node}");
                return Ok(ExitCode::SUCCESS);
            }
        }
    }
    println!("no camera went dark within {timeout_s:.0} s");
    Ok(ExitCode::from(1))
}

/// Every camera but `camera` (1‥6) set to `sim`, so that only its device is opened.
pub(super) fn only_camera(cfg: &mut StationConfig, camera: usize) {
    for (i, s) in cfg.cameras.sources.iter_mut().enumerate() {
        if i + 1 != camera {
            *s = crate::hardware::CameraSource::sim();
        }
    }
}

fn focus(config: &Path, camera: usize, frames: u64, stamp: Option<&Path>) -> anyhow::Result<ExitCode> {
    if stamp.is_some() && frames == 0 {
        anyhow::bail!("--stamp needs --frames N: the band is stamped when the focusing ends");
    }
    let mut cfg = load_config(config)?;
    if !(1..=cfg.cameras.sources.len()).contains(&camera) {
        anyhow::bail!("camera {camera}: the configuration has cameras 1‥{}", cfg.cameras.sources.len());
    }
    // Only this camera is opened (the others stay free for their own focusing).
    only_camera(&mut cfg, camera);
    if cfg.cameras.sources[camera - 1].is_sim() {
        anyhow::bail!("camera {camera}: source `sim` has no lens to focus; name its device in [cameras]");
    }
    let analysis = crate::station::controller::camera_analyses(&cfg.analysis)?;
    let clock: Arc<dyn Clock> = Arc::new(SystemClock::new());
    let mut opened = open_all(&cfg, clock.clone())?;
    let o = opened.pop().ok_or_else(|| anyhow::anyhow!("camera {camera} was not opened"))?;
    let mut cam = o.result?;
    let mut best: Option<f64> = None;
    // The coarse look's edge width of the sharpest frame: what a capture's focus band is judged on.
    let mut best_look: Option<f64> = None;
    let live = std::io::stdout().is_terminal();
    let mut n = 0u64;
    while frames == 0 || n < frames {
        n += 1;
        let shot = cam.capture(clock.elapsed())?;
        let line = match crate::analysis::analyze_face(&shot.frame, &analysis[camera.min(6)]) {
            Ok(m) => {
                let w = m.quality.blur_sigma_px;
                if best.is_none_or(|b| w < b) {
                    best_look = crate::hardware::camera::still::look(&shot.frame).outline.map(|o| o.edge_px);
                }
                let b = best.map_or(w, |b: f64| b.min(w));
                best = Some(b);
                format!("camera {camera}: edge width {w:.2} px (best {b:.2} px)")
            }
            Err(e) => format!("camera {camera}: no face measured ({e})"),
        };
        if live {
            print!("\r{line}    ");
            let _ = std::io::Write::flush(&mut std::io::stdout());
        } else {
            println!("{line}");
        }
    }
    if live {
        println!();
    }
    if let Some(path) = stamp {
        let Some(edge) = best_look else {
            eprintln!("cubeqc: {}: camera {camera}'s focus band not stamped: no face was measured", path.display());
            return Ok(ExitCode::from(1));
        };
        let band = stamp_focus(path, camera, edge)?;
        println!(
            "camera {camera}: focus band {:.1}‥{:.1} px (coarse edge width {edge:.2} px) stamped into {}",
            band[0],
            band[1],
            path.display()
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// The focus band of `camera` around the coarse edge width `edge_px` of its sharpest frame, the
/// same band `cameras check --stamp` sets, written into the calibration's `[camera_stamps.N]`;
/// every other stamp stays as it was.
fn stamp_focus(path: &Path, camera: usize, edge_px: f64) -> anyhow::Result<[f64; 2]> {
    let doc = calibration_doc(path)?;
    let mut stamps = crate::calibration::Calibration::load(path, None)?.camera_stamps;
    let band = crate::hardware::camera::still::focus_band(edge_px);
    stamps.entry(camera.to_string()).or_default().edge_px = Some(band);
    write_stamps(path, doc, &stamps)?;
    Ok(band)
}
