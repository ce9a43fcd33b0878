//! Calibration per configuration (camera × platform × orientation), after the station paper (§3.7,
//! §4.1): for each configuration and each quantity (hole x and y, size x and y), a straight line of the
//! value measured there against the value measured in one reference configuration (slope from
//! misalignment, intercept from lighting), fitted on a campaign of calibration cubes; then an absolute
//! stage from a reference cube of known dimensions (scale for sizes, offset for hole positions).
//!
//! Quantities are named as measured in the image (`x_hole` is the distance from the nearer vertical
//! edge). A face in orientation `o` shows its own `(u, v)` as image (x, y) when `o` is even and as (y, x)
//! when odd, so the reference value paired with a configuration's `x_hole` is the reference
//! configuration's `x_hole` when the two orientations have the same parity and its `y_hole` otherwise.

pub mod campaign;
mod check;
pub mod plan;
mod reference;

use check::sd;
pub use check::{append_drift_log, drift_check, reproducibility, DriftReport, Reproducibility};
pub use reference::{load_reference_values, ReferenceCube, ReferenceValues};

use crate::config::ConfigError;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;
use thiserror::Error;

/// The four corrected quantities, in this order everywhere.
pub const QUANTITIES: [&str; 4] = ["x_hole", "y_hole", "size_x", "size_y"];

#[derive(Debug, Error)]
pub enum CalibrationError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("{path}: calibration file version {found}, this software reads version {expected}")]
    Version { path: String, found: u32, expected: u32 },
    #[error("{path}: calibration is for a station of {cameras} cameras × {platforms} platforms, this one has {want_cameras} × {want_platforms}")]
    Layout { path: String, cameras: usize, platforms: usize, want_cameras: usize, want_platforms: usize },
    #[error("{path}: {message}")]
    Invalid { path: String, message: String },
    #[error("the reference configuration camera {0}, platform {1}, orientation {2} has no measurements")]
    NoReference(usize, usize, u8),
    #[error("cannot write {path}: {source}")]
    Write { path: String, source: std::io::Error },
}

/// A configuration of the station in which a face is imaged.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct ConfigKey {
    pub camera: usize,
    pub platform: usize,
    pub orientation: u8,
}

impl std::fmt::Display for ConfigKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "camera {}, platform {}, orientation {}", self.camera, self.platform, self.orientation)
    }
}

impl std::str::FromStr for ConfigKey {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let p: Vec<&str> = s.split(',').map(str::trim).collect();
        let bad = || format!("{s:?}: expected CAMERA,PLATFORM,ORIENTATION such as 1,1,0");
        if p.len() != 3 {
            return Err(bad());
        }
        Ok(ConfigKey {
            camera: p[0].parse().map_err(|_| bad())?,
            platform: p[1].parse().map_err(|_| bad())?,
            orientation: p[2].parse().map_err(|_| bad())?,
        })
    }
}

/// A straight line `measured = intercept + slope × reference`, with uncertainties and residuals.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LineFit {
    pub slope: f64,
    pub intercept_mm: f64,
    pub slope_err: f64,
    pub intercept_err_mm: f64,
    pub residual_um: f64,
    pub points: usize,
}

impl LineFit {
    pub const IDENTITY: LineFit =
        LineFit { slope: 1.0, intercept_mm: 0.0, slope_err: 0.0, intercept_err_mm: 0.0, residual_um: 0.0, points: 0 };

    /// The reference-configuration value of a measurement in this configuration.
    pub fn to_reference(&self, measured_mm: f64) -> f64 {
        (measured_mm - self.intercept_mm) / self.slope
    }
}

/// Ordinary least squares of `y` on `x`, centred for stability. None below three points or without
/// spread in `x`.
pub fn fit_line(points: &[(f64, f64)]) -> Option<LineFit> {
    let n = points.len();
    if n < 3 {
        return None;
    }
    let nf = n as f64;
    let mx = points.iter().map(|p| p.0).sum::<f64>() / nf;
    let my = points.iter().map(|p| p.1).sum::<f64>() / nf;
    let sxx: f64 = points.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = points.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    if sxx <= 1e-18 {
        return None;
    }
    let slope = sxy / sxx;
    let intercept = my - slope * mx;
    let ss: f64 = points.iter().map(|p| (p.1 - intercept - slope * p.0).powi(2)).sum();
    let s2 = ss / (nf - 2.0);
    let slope_err = (s2 / sxx).sqrt();
    let intercept_err = (s2 * (1.0 / nf + mx * mx / sxx)).sqrt();
    Some(LineFit {
        slope,
        intercept_mm: intercept,
        slope_err,
        intercept_err_mm: intercept_err,
        residual_um: (ss / nf).sqrt() * 1000.0,
        points: n,
    })
}

/// The correction of one configuration: a line per quantity.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ConfigCorrection {
    pub camera: usize,
    pub platform: usize,
    pub orientation: u8,
    pub x_hole: LineFit,
    pub y_hole: LineFit,
    pub size_x: LineFit,
    pub size_y: LineFit,
}

impl ConfigCorrection {
    pub fn key(&self) -> ConfigKey {
        ConfigKey { camera: self.camera, platform: self.platform, orientation: self.orientation }
    }
    pub fn fits(&self) -> [&LineFit; 4] {
        [&self.x_hole, &self.y_hole, &self.size_x, &self.size_y]
    }
}

/// Absolute stage of one reference quantity: `true = scale × reference + offset_mm`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Absolute {
    pub scale: f64,
    pub offset_mm: f64,
}

impl Absolute {
    pub const IDENTITY: Absolute = Absolute { scale: 1.0, offset_mm: 0.0 };
}

/// Header of a calibration file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CalibrationInfo {
    pub version: u32,
    pub station: String,
    pub created: String,
    pub software: String,
    pub reference: ConfigKey,
    pub cameras: usize,
    pub platforms: usize,
    pub cubes: usize,
    /// Mean per-face sd of hole positions over configurations before and after correction (µm), on
    /// the calibration campaign itself.
    pub spread_before_um: f64,
    pub spread_after_um: f64,
}

/// A configuration that was not kept, and why.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Problem {
    pub camera: usize,
    pub platform: usize,
    pub orientation: u8,
    pub reason: String,
}

/// A whole calibration (`calibration/NAME.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    pub calibration: CalibrationInfo,
    /// Per reference quantity (`x_hole`, `y_hole`, `size_x`, `size_y` of the reference configuration).
    pub absolute: BTreeMap<String, Absolute>,
    pub reference_cube: Option<ReferenceCube>,
    #[serde(default)]
    pub problems: Vec<Problem>,
    pub configs: Vec<ConfigCorrection>,
    /// Per face of the campaign: hole-position sd over configurations before and after correction
    /// (µm), for the reproducibility histogram. Empty in files written before it was kept.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub spread_per_face_um: Vec<[f64; 2]>,
    /// Per camera, the campaign's measurements after correction: the in-control baseline its
    /// control chart takes its centre line and limits from. Empty in files written before it was
    /// kept.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub baseline: Vec<CameraBaseline>,
    /// Per camera ("1"‥"6"), the settings hash its campaign was taken with (`cubeqc cameras check
    /// --stamp FILE`): a station whose cameras' settings differ is warned, or refused with
    /// `cameras.require_calibrated_settings`.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub camera_settings: BTreeMap<String, String>,
    /// Per camera ("1"‥"6"), the platform and face grey levels at calibration (`cameras check
    /// --stamp`): a face whose levels leave `cameras.level_band` around them is not measured.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub camera_levels: BTreeMap<String, [f64; 2]>,
    /// Per camera ("1"‥"6"), what commissioning proved of it (`cameras check --stamp`, `cameras
    /// latency`): its image levels, focus band, view and latency.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub camera_stamps: BTreeMap<String, crate::hardware::camera::still::CameraStamp>,
}

/// What one camera measured on the calibration campaign after correction (image frame, as the
/// station stores its faces): every face of every cube, in each of its platforms and orientations.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraBaseline {
    pub camera: usize,
    /// Measurements behind it.
    pub measurements: usize,
    /// Mean of `[x_hole, y_hole, size_x, size_y]`, mm.
    pub mean_mm: Quad,
    /// Standard deviation of one measurement about that mean (cube-to-cube spread and the
    /// measurement's own), mm.
    pub sd_mm: Quad,
}

/// Per camera, the mean and spread of the corrected campaign measurements.
pub fn camera_baselines(rows: &[CampaignRow], cal: &Calibration) -> Vec<CameraBaseline> {
    let mut by_camera: BTreeMap<usize, Vec<Quad>> = BTreeMap::new();
    for r in rows.iter().filter(|r| r.status == "ok") {
        let (Some(key), Some(raw)) = (r.key(), r.quad()) else { continue };
        if let Some(c) = cal.correct(key, raw) {
            by_camera.entry(key.camera).or_default().push(c);
        }
    }
    by_camera
        .into_iter()
        .filter(|(_, v)| v.len() >= 2)
        .map(|(camera, v)| {
            let column = |k: usize| v.iter().map(|q| q[k]).collect::<Vec<f64>>();
            let mean = |k: usize| column(k).iter().sum::<f64>() / v.len() as f64;
            let round = |x: f64| (x * 1e7).round() / 1e7;
            CameraBaseline {
                camera,
                measurements: v.len(),
                mean_mm: [0, 1, 2, 3].map(|k| round(mean(k))),
                sd_mm: [0, 1, 2, 3].map(|k| round(sd(&column(k)))),
            }
        })
        .collect()
}

/// The file format version written and read.
pub const FORMAT_VERSION: u32 = 1;

/// A measurement in image terms: `[x_hole, y_hole, size_x, size_y]` in mm.
pub type Quad = [f64; 4];

/// The index of the reference quantity paired with quantity `q` of a configuration in `orientation`.
pub fn paired_quantity(q: usize, orientation: u8, reference_orientation: u8) -> usize {
    if (orientation + reference_orientation).is_multiple_of(2) {
        q
    } else {
        // x ↔ y within holes and within sizes.
        q ^ 1
    }
}

impl Calibration {
    /// The identity calibration (every line y = x) for a station layout.
    pub fn identity(cameras: usize, platforms: usize, reference: ConfigKey) -> Self {
        let mut configs = Vec::new();
        for camera in 1..=cameras {
            for platform in 1..=platforms {
                for orientation in 0..4u8 {
                    let l = LineFit::IDENTITY;
                    configs.push(ConfigCorrection {
                        camera,
                        platform,
                        orientation,
                        x_hole: l,
                        y_hole: l,
                        size_x: l,
                        size_y: l,
                    });
                }
            }
        }
        Calibration {
            calibration: CalibrationInfo {
                version: FORMAT_VERSION,
                station: "identity".into(),
                created: String::new(),
                software: crate::VERSION.into(),
                reference,
                cameras,
                platforms,
                cubes: 0,
                spread_before_um: 0.0,
                spread_after_um: 0.0,
            },
            absolute: QUANTITIES.iter().map(|q| (q.to_string(), Absolute::IDENTITY)).collect(),
            reference_cube: None,
            problems: vec![],
            configs,
            spread_per_face_um: Vec::new(),
            baseline: Vec::new(),
            camera_settings: BTreeMap::new(),
            camera_levels: BTreeMap::new(),
            camera_stamps: BTreeMap::new(),
        }
    }

    /// Loads and checks a calibration file; `layout` (cameras, platforms) is the station's when known.
    pub fn load(path: &Path, layout: Option<(usize, usize)>) -> Result<Self, CalibrationError> {
        let text = crate::files::read_text(path).map_err(crate::config::ConfigError::from)?;
        Self::parse(&text, &path.display().to_string(), layout)
    }

    /// [`Calibration::load`] on text already read; `origin` names it in messages.
    pub fn parse(text: &str, origin: &str, layout: Option<(usize, usize)>) -> Result<Self, CalibrationError> {
        let c: Self = crate::config::parse_toml(text, origin)?;
        let p = origin.to_string();
        if c.calibration.version != FORMAT_VERSION {
            return Err(CalibrationError::Version { path: p, found: c.calibration.version, expected: FORMAT_VERSION });
        }
        if let Some((cams, plats)) = layout {
            if c.calibration.cameras != cams || c.calibration.platforms != plats {
                return Err(CalibrationError::Layout {
                    path: p,
                    cameras: c.calibration.cameras,
                    platforms: c.calibration.platforms,
                    want_cameras: cams,
                    want_platforms: plats,
                });
            }
        }
        for cfg in &c.configs {
            if cfg.camera == 0
                || cfg.camera > c.calibration.cameras
                || cfg.platform == 0
                || cfg.platform > c.calibration.platforms
                || cfg.orientation > 3
            {
                return Err(CalibrationError::Invalid {
                    path: p,
                    message: format!("configuration {} outside the station layout", cfg.key()),
                });
            }
            if cfg.fits().iter().any(|f| !(f.slope.is_finite() && f.slope.abs() > 0.5 && f.intercept_mm.is_finite())) {
                return Err(CalibrationError::Invalid {
                    path: p,
                    message: format!("configuration {}: slope must be finite and near 1", cfg.key()),
                });
            }
        }
        for q in QUANTITIES {
            if !c.absolute.contains_key(q) {
                return Err(CalibrationError::Invalid { path: p, message: format!("[absolute] lacks {q}") });
            }
        }
        Ok(c)
    }

    pub fn save(&self, path: &Path) -> Result<(), CalibrationError> {
        let text = toml::to_string(self)
            .map_err(|e| CalibrationError::Invalid { path: path.display().to_string(), message: e.to_string() })?;
        let header =
            "# cubeqc calibration: per configuration, measured = intercept + slope × reference-configuration value.\n";
        crate::config::write_atomic(path, format!("{header}{text}").as_bytes())
            .map_err(|source| CalibrationError::Write { path: path.display().to_string(), source })
    }

    pub fn config(&self, key: ConfigKey) -> Option<&ConfigCorrection> {
        self.configs.iter().find(|c| c.key() == key)
    }

    /// Corrects one measurement made in `key`: into the reference configuration, then absolute.
    /// None when the configuration is not calibrated.
    pub fn correct(&self, key: ConfigKey, raw: Quad) -> Option<Quad> {
        let cfg = self.config(key)?;
        let fits = cfg.fits();
        let ro = self.calibration.reference.orientation;
        let mut out = [0.0; 4];
        for q in 0..4 {
            let reference_value = fits[q].to_reference(raw[q]);
            let abs = self
                .absolute
                .get(QUANTITIES[paired_quantity(q, key.orientation, ro)])
                .copied()
                .unwrap_or(Absolute::IDENTITY);
            out[q] = abs.scale * reference_value + abs.offset_mm;
        }
        Some(out)
    }
}

/// One measured face of a calibration campaign.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CampaignRow {
    pub cube_id: String,
    pub face: u8,
    pub camera: usize,
    pub platform: usize,
    /// Orientation the face was placed in (from the campaign plan) and as measured (hole corner).
    pub placed_orientation: Option<u8>,
    pub orientation: Option<u8>,
    pub status: String,
    pub reason: String,
    pub x_hole_mm: Option<f64>,
    pub y_hole_mm: Option<f64>,
    pub size_x_mm: Option<f64>,
    pub size_y_mm: Option<f64>,
    /// Known values when the cube's truth is known (simulation, reference cube): same quantities.
    pub true_x_hole_mm: Option<f64>,
    pub true_y_hole_mm: Option<f64>,
    pub true_size_x_mm: Option<f64>,
    pub true_size_y_mm: Option<f64>,
    pub file: String,
}

impl CampaignRow {
    pub fn key(&self) -> Option<ConfigKey> {
        Some(ConfigKey { camera: self.camera, platform: self.platform, orientation: self.orientation? })
    }
    pub fn quad(&self) -> Option<Quad> {
        Some([self.x_hole_mm?, self.y_hole_mm?, self.size_x_mm?, self.size_y_mm?])
    }
    pub fn truth(&self) -> Option<Quad> {
        Some([self.true_x_hole_mm?, self.true_y_hole_mm?, self.true_size_x_mm?, self.true_size_y_mm?])
    }
    /// Measurement in the face frame `[u_hole, v_hole, size_u, size_v]`.
    pub fn face_frame(&self) -> Option<Quad> {
        let q = self.quad()?;
        Some(to_face_frame(q, self.orientation?))
    }
}

/// Image quantities to face-frame quantities for a face in `orientation`.
pub fn to_face_frame(q: Quad, orientation: u8) -> Quad {
    if orientation.is_multiple_of(2) {
        q
    } else {
        [q[1], q[0], q[3], q[2]]
    }
}

/// Options of a calibration fit.
#[derive(Clone, Debug)]
pub struct FitOptions {
    pub reference: ConfigKey,
    pub station: String,
    pub cameras: usize,
    pub platforms: usize,
    /// Fewer points than this, or a residual above `max_residual_um`, or a slope further than
    /// `max_slope_dev` from 1, and the configuration is reported and not kept.
    pub min_points: usize,
    pub max_residual_um: f64,
    pub max_slope_dev: f64,
    /// The reference cube (its rows must carry true values), if any.
    pub reference_cube: Option<String>,
    /// The reference cube's certified values (a real station): used instead of true values.
    pub reference_values: Option<ReferenceValues>,
}

/// Fits a calibration on campaign rows.
pub fn fit(rows: &[CampaignRow], opts: &FitOptions) -> Result<Calibration, CalibrationError> {
    let ok: Vec<&CampaignRow> =
        rows.iter().filter(|r| r.status == "ok" && r.quad().is_some() && r.orientation.is_some()).collect();
    // Reference value of each face: mean over its rows in the reference configuration.
    let mut reference: BTreeMap<(String, u8), Quad> = BTreeMap::new();
    for r in ok.iter().filter(|r| r.key() == Some(opts.reference)) {
        reference.insert((r.cube_id.clone(), r.face), r.quad().unwrap_or_default());
    }
    let r = opts.reference;
    if reference.is_empty() {
        return Err(CalibrationError::NoReference(r.camera, r.platform, r.orientation));
    }
    let mut configs = Vec::new();
    let mut problems = Vec::new();
    for camera in 1..=opts.cameras {
        for platform in 1..=opts.platforms {
            for orientation in 0..4u8 {
                let key = ConfigKey { camera, platform, orientation };
                let here: Vec<&&CampaignRow> = ok.iter().filter(|row| row.key() == Some(key)).collect();
                let mut fits = Vec::new();
                let mut reason = None;
                for (q, name) in QUANTITIES.iter().enumerate() {
                    let pq = paired_quantity(q, orientation, r.orientation);
                    let pts: Vec<(f64, f64)> = here
                        .iter()
                        .filter_map(|row| {
                            let refq = reference.get(&(row.cube_id.clone(), row.face))?;
                            Some((refq[pq], row.quad()?[q]))
                        })
                        .collect();
                    match fit_line(&pts) {
                        Some(f) if pts.len() >= opts.min_points => {
                            if f.residual_um > opts.max_residual_um {
                                reason = Some(format!(
                                    "{} fit residual {:.1} µm > {} µm",
                                    name, f.residual_um, opts.max_residual_um
                                ));
                            } else if (f.slope - 1.0).abs() > opts.max_slope_dev {
                                reason = Some(format!(
                                    "{} slope {:.4} further than {} from 1",
                                    name, f.slope, opts.max_slope_dev
                                ));
                            }
                            fits.push(f);
                        }
                        _ => {
                            reason = Some(format!("{} points (at least {} needed)", pts.len(), opts.min_points));
                            break;
                        }
                    }
                }
                match reason {
                    Some(reason) => problems.push(Problem { camera, platform, orientation, reason }),
                    None => configs.push(ConfigCorrection {
                        camera,
                        platform,
                        orientation,
                        x_hole: fits[0],
                        y_hole: fits[1],
                        size_x: fits[2],
                        size_y: fits[3],
                    }),
                }
            }
        }
    }
    // Absolute stage from the reference cube's known values.
    let mut absolute: BTreeMap<String, Absolute> =
        QUANTITIES.iter().map(|q| (q.to_string(), Absolute::IDENTITY)).collect();
    let mut reference_cube = None;
    let values = opts.reference_values.as_ref();
    if let (Some(v), Some(id)) = (values, &opts.reference_cube) {
        if *id != v.cube_id {
            return Err(CalibrationError::Invalid {
                path: v.file.clone(),
                message: format!("the values are for cube {}, but the reference cube is {id}", v.cube_id),
            });
        }
    }
    if let Some(v) = values {
        if !ok.iter().any(|row| row.cube_id == v.cube_id) {
            return Err(CalibrationError::Invalid {
                path: v.file.clone(),
                message: format!("the values are for cube {}, which the campaign has not measured", v.cube_id),
            });
        }
    }
    if let Some(id) = values.map(|v| &v.cube_id).or(opts.reference_cube.as_ref()) {
        let mut known = BTreeMap::new();
        let mut pairs: [Vec<(f64, f64)>; 4] = Default::default();
        for row in ok.iter().filter(|row| &row.cube_id == id) {
            let Some(o) = row.orientation else { continue };
            // The known values in the image's quantities for this orientation (the face-frame
            // swap is its own inverse).
            let t = match values {
                Some(v) => match v.known_mm.get(&row.face) {
                    Some(k) => to_face_frame(*k, o),
                    None => continue,
                },
                None => match row.truth() {
                    Some(t) => t,
                    None => continue,
                },
            };
            known.insert(row.face.to_string(), to_face_frame(t, o));
            if row.key() == Some(r) {
                if let Some(m) = row.quad() {
                    for q in 0..4 {
                        pairs[q].push((m[q], t[q]));
                    }
                }
            }
        }
        if pairs[0].is_empty() {
            return Err(CalibrationError::Invalid {
                path: "campaign".into(),
                message: format!("reference cube {id} has no rows with known values in the reference configuration"),
            });
        }
        for (q, p) in pairs.iter().enumerate() {
            let n = p.len() as f64;
            let a = if q < 2 {
                Absolute { scale: 1.0, offset_mm: p.iter().map(|(m, t)| t - m).sum::<f64>() / n }
            } else {
                Absolute { scale: p.iter().map(|(m, t)| t / m).sum::<f64>() / n, offset_mm: 0.0 }
            };
            absolute.insert(QUANTITIES[q].to_string(), a);
        }
        reference_cube = Some(ReferenceCube {
            cube_id: id.clone(),
            known_mm: known,
            values_file: values.map(|v| v.file.clone()),
            values_sha256: values.map(|v| v.sha256.clone()),
        });
    }
    let mut cal = Calibration {
        calibration: CalibrationInfo {
            version: FORMAT_VERSION,
            station: opts.station.clone(),
            created: now_utc(),
            software: crate::VERSION.into(),
            reference: r,
            cameras: opts.cameras,
            platforms: opts.platforms,
            cubes: reference.keys().map(|k| &k.0).collect::<std::collections::BTreeSet<_>>().len(),
            spread_before_um: 0.0,
            spread_after_um: 0.0,
        },
        absolute,
        reference_cube,
        problems,
        configs,
        spread_per_face_um: Vec::new(),
        baseline: Vec::new(),
        camera_settings: BTreeMap::new(),
        camera_levels: BTreeMap::new(),
        camera_stamps: BTreeMap::new(),
    };
    cal.baseline = camera_baselines(rows, &cal);
    let spread = reproducibility(rows, &cal);
    cal.calibration.spread_before_um = spread.mean_before_um;
    cal.calibration.spread_after_um = spread.mean_after_um;
    cal.spread_per_face_um =
        spread.per_face.iter().map(|(_, _, b, a)| [(b * 100.0).round() / 100.0, (a * 100.0).round() / 100.0]).collect();
    Ok(cal)
}

/// UTC date and time as `YYYY-MM-DDTHH:MM:SSZ`.
pub fn now_utc() -> String {
    utc_text(std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0))
}

/// Seconds since the Unix epoch as `YYYY-MM-DDTHH:MM:SSZ` (the record's time stamps, which sort
/// as text).
pub fn utc_text(secs: u64) -> String {
    let days = (secs / 86400) as i64;
    let rem = secs % 86400;
    // Civil from days (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + (m <= 2) as i64;
    format!("{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z", rem / 3600, rem % 3600 / 60, rem % 60)
}

#[cfg(test)]
mod tests;
