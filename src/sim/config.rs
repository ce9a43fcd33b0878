//! Parameters of the simulated world, read from `config/sim.toml`.
//!
//! Every field has the default given here (taken from the station's paper where it gives a figure), so
//! a TOML file only needs the values it changes. Unknown keys are errors: a typo must not silently
//! leave a default in force.

use serde::{Deserialize, Serialize};
use std::path::Path;

pub use crate::config::{load_toml, parse_toml, ConfigError};

/// The whole simulated world.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    pub population: PopulationConfig,
    pub defects: DefectConfig,
    pub camera: CameraConfig,
    pub systematics: SystematicsConfig,
    pub lens: LensSimConfig,
}

impl SimConfig {
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let cfg: Self = load_toml(path)?;
        cfg.validate(&path.display().to_string())?;
        Ok(cfg)
    }

    pub fn validate(&self, origin: &str) -> Result<(), ConfigError> {
        let bad = |key: &'static str, value: f64, why: &'static str| ConfigError::Invalid {
            path: origin.to_string(),
            key,
            value: value.to_string(),
            why,
        };
        let c = &self.camera;
        if !(0.5..=100.0).contains(&c.um_per_px) {
            return Err(bad("camera.um_per_px", c.um_per_px, "must lie in 0.5–100"));
        }
        if c.width_px < 16 || c.height_px < 16 {
            return Err(bad("camera.width_px", c.width_px as f64, "frame too small"));
        }
        if !(0.0..=20.0).contains(&c.max_tilt_deg) {
            return Err(bad("camera.max_tilt_deg", c.max_tilt_deg, "must lie in 0–20"));
        }
        let l = &self.lens;
        let [lo, hi] = l.corner_distortion_pct;
        if !(lo <= hi && lo >= -10.0 && hi <= 10.0) {
            return Err(bad("lens.corner_distortion_pct", lo, "must be [low, high] within ±10 %"));
        }
        if !(0.0..=1.0).contains(&l.k2_share) {
            return Err(bad("lens.k2_share", l.k2_share, "a fraction must lie in 0–1"));
        }
        if !(0.0..=0.01).contains(&l.tangential_max) || l.principal_offset_px < 0.0 {
            return Err(bad("lens.tangential_max", l.tangential_max, "must lie in 0–0.01"));
        }
        let p = &self.population;
        if p.size_mean_mm <= 0.0 || p.hole_d_mean_mm <= 0.0 || p.hole_d_mean_mm >= p.size_mean_mm / 2.0 {
            return Err(bad("population.size_mean_mm", p.size_mean_mm, "inconsistent cube or hole size"));
        }
        let d = &self.defects;
        for (key, v) in
            [("defects.bump_cube_fraction", d.bump_cube_fraction), ("defects.dust_face_fraction", d.dust_face_fraction)]
        {
            if !(0.0..=1.0).contains(&v) {
                return Err(bad(key, v, "a fraction must lie in 0–1"));
            }
        }
        Ok(())
    }
}

/// What the cubes are: sizes and holes (paper §1, §4.2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PopulationConfig {
    /// Mean edge length; each of the three lengths is drawn independently.
    pub size_mean_mm: f64,
    pub size_sd_mm: f64,
    pub hole_d_mean_mm: f64,
    pub hole_d_sd_mm: f64,
    /// Nominal distance of a hole centre from the two adjacent edges.
    pub hole_nominal_mm: f64,
    /// Offsets of the drilling machines from nominal, one peak each (the paper's double peak).
    pub hole_machine_offsets_mm: Vec<f64>,
    /// Spread around each machine's peak; with ±0.06 offsets, 0.053 gives an overall sd of 0.080.
    pub hole_machine_sd_mm: f64,
    /// Difference between the hole position on the entry and on the exit face.
    pub hole_wander_sd_mm: f64,
    /// Fraction of hole coordinates drawn instead from a wide component around nominal (a drill
    /// that slipped, a worn bit): the tail that the double peak alone does not have. 0 by default.
    pub hole_wide_fraction: f64,
    pub hole_wide_sd_mm: f64,
}

impl PopulationConfig {
    /// The population the fibre-insertion Monte Carlo draws from: the paper's spreads (size sd 23 µm,
    /// hole positions double-peaked with an overall sd of 80 µm, §1 and §4.2) with the tail set from
    /// the prototype's rejection of about 20 % of the cubes (§5.1). Where each figure comes from and
    /// what the result's sensitivity to the tail is: [`crate::assembly`]'s documentation and the
    /// docs/production.md.
    pub fn paper_with_tails() -> Self {
        Self {
            hole_machine_offsets_mm: vec![-0.04, 0.04],
            hole_machine_sd_mm: 0.0337,
            hole_wide_fraction: 0.14,
            hole_wide_sd_mm: 0.17,
            ..Self::default()
        }
    }
}

impl Default for PopulationConfig {
    fn default() -> Self {
        Self {
            size_mean_mm: 10.215,
            size_sd_mm: 0.023,
            hole_d_mean_mm: 1.5,
            hole_d_sd_mm: 0.02,
            hole_nominal_mm: 2.92,
            hole_machine_offsets_mm: vec![-0.06, 0.06],
            hole_machine_sd_mm: 0.053,
            hole_wander_sd_mm: 0.015,
            hole_wide_fraction: 0.0,
            hole_wide_sd_mm: 0.0,
        }
    }
}

/// Protrusions (defects) and dust (not defects).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DefectConfig {
    /// Fraction of cubes that carry one or two protrusions.
    pub bump_cube_fraction: f64,
    pub bump_height_mm: [f64; 2],
    pub bump_width_mm: [f64; 2],
    /// Fraction of rendered faces with dust specks or fibres at an edge.
    pub dust_face_fraction: f64,
    /// Grey level of dust relative to the face level.
    pub dust_level: [f64; 2],
}

impl Default for DefectConfig {
    fn default() -> Self {
        Self {
            bump_cube_fraction: 0.08,
            bump_height_mm: [0.03, 0.2],
            bump_width_mm: [0.2, 1.0],
            dust_face_fraction: 0.1,
            dust_level: [0.3, 0.6],
        }
    }
}

/// One simulated camera and its view of a platform.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    pub width_px: usize,
    pub height_px: usize,
    /// Pixel scale at the cube face.
    pub um_per_px: f64,
    /// Lens blur (Gaussian sigma) at the object, so that it scales with the pixel size.
    pub blur_sigma_um: f64,
    /// Grey levels (0‥255) of the black platform, the etched face and the hole.
    pub background_level: f64,
    pub face_level: f64,
    pub hole_level: f64,
    /// Read noise in grey levels, and shot noise at the face level (scales with √level).
    pub read_noise: f64,
    pub shot_noise_at_face: f64,
    /// Relative amplitude of the slow surface texture and of the fine grain of the etched layer.
    pub texture_amplitude: f64,
    pub grain_sd: f64,
    /// Tilt drawn uniformly in ±max_tilt_deg, face centre jittered uniformly in ±position_jitter_mm.
    pub max_tilt_deg: f64,
    pub position_jitter_mm: f64,
    /// Where the face centre lies from the frame centre (x right, y down), before the jitter.
    pub face_offset_mm: [f64; 2],
    /// JPEG quality of the camera's MJPEG stream; 0 stores raw frames.
    pub jpeg_quality: u8,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            width_px: 3264,
            height_px: 2448,
            um_per_px: 15.0,
            blur_sigma_um: 18.0,
            background_level: 12.0,
            face_level: 205.0,
            hole_level: 28.0,
            read_noise: 1.5,
            shot_noise_at_face: 3.0,
            texture_amplitude: 0.05,
            grain_sd: 0.04,
            max_tilt_deg: 1.5,
            position_jitter_mm: 0.3,
            face_offset_mm: [0.0, 0.0],
            jpeg_quality: 0,
        }
    }
}

/// The simulated cameras' lenses (module [`crate::lens`]): one per camera, drawn from the station
/// seed within these bounds. Off: ideal lenses (every pixel the same size, edges straight).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LensSimConfig {
    pub enabled: bool,
    /// Radial distortion at the frame corner, percent (negative: barrel), drawn uniformly in this range.
    pub corner_distortion_pct: [f64; 2],
    /// The part of the corner distortion carried by k2 (the rest by k1).
    pub k2_share: f64,
    /// The principal point lies uniformly within this distance of the frame centre in x and in y, px.
    pub principal_offset_px: f64,
    /// Tangential coefficients p1, p2 drawn uniformly within ± this.
    pub tangential_max: f64,
    /// The station whose lenses these are (its seed); by default the seed of the data set, so a
    /// plate set and a face set of one station give the same `station_seed`.
    pub station_seed: Option<u64>,
}

impl Default for LensSimConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            corner_distortion_pct: [-0.7, -0.3],
            k2_share: 0.15,
            principal_offset_px: 40.0,
            tangential_max: 2e-4,
            station_seed: None,
        }
    }
}

/// Station systematics: what the per-configuration calibration must remove.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SystematicsConfig {
    /// Off for accuracy studies, on for the simulated station.
    pub enabled: bool,
    /// Depth (fraction of the face level) and width of the darker rim along the unlit edges.
    pub rim_depth: f64,
    pub rim_width_um: f64,
    /// Apparent shift of the hole away from the lit sides (rim shadow cast into the hole).
    pub hole_shift_um: f64,
    /// Per-camera magnification error and x/y anisotropy (relative sd).
    pub camera_scale_sd: f64,
    pub camera_anisotropy_sd: f64,
    /// Per-platform magnification error (cube distance) and anisotropy (face tilt towards the camera).
    pub platform_scale_sd: f64,
    pub platform_anisotropy_sd: f64,
    /// Per-camera and per-platform in-plane rotation and offset.
    pub rotation_sd_deg: f64,
    pub offset_sd_mm: f64,
}

impl Default for SystematicsConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            rim_depth: 0.6,
            rim_width_um: 80.0,
            hole_shift_um: 15.0,
            camera_scale_sd: 0.0015,
            camera_anisotropy_sd: 0.0008,
            platform_scale_sd: 0.0010,
            platform_anisotropy_sd: 0.0006,
            rotation_sd_deg: 0.3,
            offset_sd_mm: 0.15,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_file_matches_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/sim.toml");
        let cfg = SimConfig::load(&path).unwrap();
        assert_eq!(cfg, SimConfig::default());
    }

    #[test]
    fn errors_name_line_and_key() {
        let err = parse_toml::<SimConfig>("[camera]\num_per_px = 15.0\nwidht_px = 3\n", "x.toml").unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("x.toml") && msg.contains("line 3") && msg.contains("widht_px"), "{msg}");
        let cfg: SimConfig = parse_toml("[camera]\num_per_px = 0.01\n", "y.toml").unwrap();
        let msg = cfg.validate("y.toml").unwrap_err().to_string();
        assert!(msg.contains("camera.um_per_px"), "{msg}");
    }
}
