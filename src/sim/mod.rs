//! The simulated world: a population of cubes with known truth, a station with systematics, and a
//! renderer of what each camera sees. Everything is deterministic for a seed.

pub mod arm;
pub mod config;
pub mod cube;
pub mod dataset;
pub mod fake_camera;
pub mod plate;
pub mod render;
pub mod runner;
pub mod station;

pub use config::SimConfig;
pub use cube::{CubeSpec, FaceLayout, Side};
pub use render::{render_face, Dust, FaceScene, RenderOptions, Systematics};

use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Number of cameras and platforms of the station.
pub const CAMERAS: usize = 6;
pub const PLATFORMS: usize = 8;

/// Locks a mutex, carrying on with the data when another thread panicked while holding it (the
/// simulated world stays usable for reporting).
pub(crate) fn lock<T>(m: &std::sync::Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Mixes seed parts into one well-spread 64-bit seed (SplitMix64 finaliser over the parts).
pub fn mix_seed(parts: &[u64]) -> u64 {
    let mut h: u64 = 0x9E37_79B9_7F4A_7C15;
    for &p in parts {
        h ^= p.wrapping_add(0x9E37_79B9_7F4A_7C15).wrapping_add(h << 6).wrapping_add(h >> 2);
        let mut z = h;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        h = z ^ (z >> 31);
    }
    h
}

/// Ground truth of one rendered face, in the terms the analysis reports.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FaceTruth {
    pub face: u8,
    pub orientation: u8,
    /// True edge lengths along the image horizontal and vertical, protrusions excluded.
    pub size_x_mm: f64,
    pub size_y_mm: f64,
    /// Distance of the hole centre from the nearer vertical / horizontal edge.
    pub x_hole_mm: f64,
    pub y_hole_mm: f64,
    pub hole_d_mm: f64,
    pub tilt_deg: f64,
    /// Height of the tallest protrusion on this face, 0 when none.
    pub bump_mm: f64,
    /// Number of dust specks and fibres.
    pub dust: usize,
}

impl FaceTruth {
    pub fn of(scene: &FaceScene) -> Self {
        let l = &scene.layout;
        Self {
            face: l.face,
            orientation: l.orientation,
            size_x_mm: l.size_x_mm,
            size_y_mm: l.size_y_mm,
            x_hole_mm: l.x_hole_mm(),
            y_hole_mm: l.y_hole_mm(),
            hole_d_mm: l.hole_d_mm,
            tilt_deg: scene.tilt_rad.to_degrees(),
            bump_mm: l.bumps.iter().map(|b| b.height_mm).fold(0.0, f64::max),
            dust: scene.dust.len(),
        }
    }
}

/// Draws dust specks and fibres straddling the edges of a face, or none.
pub fn sample_dust<R: Rng>(layout: &FaceLayout, cfg: &SimConfig, rng: &mut R) -> Vec<Dust> {
    let d = &cfg.defects;
    if !rng.random_bool(d.dust_face_fraction) {
        return Vec::new();
    }
    let n = rng.random_range(1..=3);
    (0..n)
        .map(|_| {
            let side = Side::from_index(rng.random_range(0..4));
            let along = rng.random_range(0.1..0.9);
            let across: f64 = rng.random_range(-0.06..0.06);
            // A point on the edge, `across` outward.
            let p = match side {
                Side::Top => [along * layout.size_x_mm, -across],
                Side::Bottom => [along * layout.size_x_mm, layout.size_y_mm + across],
                Side::Left => [-across, along * layout.size_y_mm],
                Side::Right => [layout.size_x_mm + across, along * layout.size_y_mm],
            };
            let level = rng.random_range(d.dust_level[0]..=d.dust_level[1]);
            if rng.random_bool(0.5) {
                Dust::Speck { centre_mm: p, radius_mm: rng.random_range(0.02..0.08), level }
            } else {
                let len = rng.random_range(0.3..1.2);
                let angle: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                let (dx, dy) = (len / 2.0 * angle.cos(), len / 2.0 * angle.sin());
                Dust::Fibre {
                    a_mm: [p[0] - dx, p[1] - dy],
                    b_mm: [p[0] + dx, p[1] + dy],
                    width_mm: rng.random_range(0.015..0.04),
                    level,
                }
            }
        })
        .collect()
}

/// The systematics of one simulated station, drawn once from its seed: per camera and per platform
/// magnification, anisotropy, rotation and offset, and which image sides each camera lights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StationSystematics {
    pub enabled: bool,
    /// (scale, anisotropy, rotation_rad, offset_x_mm, offset_y_mm) per camera and per platform.
    pub cameras: Vec<[f64; 5]>,
    pub platforms: Vec<[f64; 5]>,
    pub rim_depth: f64,
    pub rim_width_mm: f64,
    #[serde(default)]
    pub hole_shift_mm: f64,
    /// Each camera's lens (empty: ideal lenses). Drawn whether or not the other systematics are on.
    #[serde(default)]
    pub lenses: Vec<crate::lens::LensModel>,
}

impl StationSystematics {
    pub fn draw(cfg: &SimConfig, seed: u64) -> Self {
        let s = &cfg.systematics;
        let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(&[seed, 0x5157]));
        let mut draw = |scale_sd: f64, aniso_sd: f64| {
            [
                cube::gauss(&mut rng, 0.0, scale_sd),
                cube::gauss(&mut rng, 0.0, aniso_sd),
                cube::gauss(&mut rng, 0.0, s.rotation_sd_deg).to_radians(),
                cube::gauss(&mut rng, 0.0, s.offset_sd_mm),
                cube::gauss(&mut rng, 0.0, s.offset_sd_mm),
            ]
        };
        let cameras = (0..CAMERAS).map(|_| draw(s.camera_scale_sd, s.camera_anisotropy_sd)).collect();
        let platforms = (0..PLATFORMS).map(|_| draw(s.platform_scale_sd, s.platform_anisotropy_sd)).collect();
        let lenses = if cfg.lens.enabled { draw_lenses(cfg, seed) } else { Vec::new() };
        Self {
            lenses,
            enabled: s.enabled,
            cameras,
            platforms,
            rim_depth: s.rim_depth,
            rim_width_mm: s.rim_width_um / 1000.0,
            hole_shift_mm: s.hole_shift_um / 1000.0,
        }
    }

    /// Image sides (top, right, bottom, left) that camera `camera` (1‥6) does not light: each camera's
    /// ring light reaches two adjacent sides of the face.
    pub fn unlit_sides(camera: usize) -> [bool; 4] {
        let lit = [(camera + 3) % 4, camera % 4];
        [0, 1, 2, 3].map(|i| !lit.contains(&i))
    }

    /// Camera `camera`'s (1‥6) lens; none for an ideal one.
    pub fn lens(&self, camera: usize) -> Option<crate::lens::LensModel> {
        self.lenses.get(camera.max(1) - 1).copied()
    }

    /// The systematics of a view by camera `camera` (1‥6) of platform `platform` (1‥8).
    pub fn view(&self, camera: usize, platform: usize) -> Systematics {
        if !self.enabled {
            return Systematics::none();
        }
        let c = self.cameras[(camera.max(1) - 1) % CAMERAS];
        let p = self.platforms[(platform.max(1) - 1) % PLATFORMS];
        // Oblique light casts the shadow of the hole's lit-side rim into the hole: its apparent centre
        // moves away from the lit sides.
        let unlit = Self::unlit_sides(camera);
        let outward = [[0.0, -1.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]];
        let mut dir = [0.0f64, 0.0];
        for (i, o) in outward.iter().enumerate() {
            if unlit[i] {
                dir[0] += o[0];
                dir[1] += o[1];
            }
        }
        let norm = dir[0].hypot(dir[1]).max(1e-12);
        let hole_shift_mm = [self.hole_shift_mm * dir[0] / norm, self.hole_shift_mm * dir[1] / norm];
        Systematics {
            hole_shift_mm,
            scale_x: (1.0 + c[0] + c[1]) * (1.0 + p[0] + p[1]),
            scale_y: (1.0 + c[0] - c[1]) * (1.0 + p[0] - p[1]),
            rotation_rad: c[2] + p[2],
            offset_mm: [c[3] + p[3], c[4] + p[4]],
            unlit_sides: Self::unlit_sides(camera),
            rim_depth: self.rim_depth,
            rim_width_mm: self.rim_width_mm,
        }
    }
}

/// One lens per camera within `cfg.lens`'s bounds, from a stream of the station seed of its own
/// (so that turning lenses on changes no other draw).
pub fn draw_lenses(cfg: &SimConfig, seed: u64) -> Vec<crate::lens::LensModel> {
    let l = &cfg.lens;
    let cam = &cfg.camera;
    let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(&[l.station_seed.unwrap_or(seed), 0x1e45]));
    (0..CAMERAS)
        .map(|_| {
            let mut m = crate::lens::LensModel::ideal(cam.width_px, cam.height_px);
            let [lo, hi] = l.corner_distortion_pct;
            let corner = if hi > lo { rng.random_range(lo..=hi) } else { lo } / 100.0;
            let uniform = |r: &mut ChaCha8Rng, a: f64| if a > 0.0 { r.random_range(-a..=a) } else { 0.0 };
            m.centre_px[0] += uniform(&mut rng, l.principal_offset_px);
            m.centre_px[1] += uniform(&mut rng, l.principal_offset_px);
            m.k2 = corner * l.k2_share;
            m.k1 = corner - m.k2;
            m.p1 = uniform(&mut rng, l.tangential_max);
            m.p2 = uniform(&mut rng, l.tangential_max);
            m
        })
        .collect()
}

/// Where a face is imaged: camera (1‥6), platform (1‥8), orientation (0‥3).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct View {
    pub camera: usize,
    pub platform: usize,
    pub orientation: u8,
}

/// Seeds of one exposure: the face's surface texture (a property of the cube face) and the sensor
/// noise (new for every exposure).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ExposureSeeds {
    pub texture: u64,
    pub noise: u64,
}

/// Builds the scene of `face` of `cube` seen in `view`, with tilt, jitter and dust drawn from `rng`.
pub fn scene_for<R: Rng>(
    cube: &CubeSpec,
    face: u8,
    view: View,
    cfg: &SimConfig,
    systematics: &StationSystematics,
    seeds: ExposureSeeds,
    rng: &mut R,
) -> FaceScene {
    let cam = &cfg.camera;
    let layout = cube.face_in_orientation(face, view.orientation);
    let max_tilt = cam.max_tilt_deg.to_radians();
    let tilt_rad = if max_tilt > 0.0 { rng.random_range(-max_tilt..=max_tilt) } else { 0.0 };
    let jitter_px = cam.position_jitter_mm * 1000.0 / cam.um_per_px;
    let mut jitter = || if jitter_px > 0.0 { rng.random_range(-jitter_px..=jitter_px) } else { 0.0 };
    let offset_px = cam.face_offset_mm.map(|o| o * 1000.0 / cam.um_per_px);
    let centre_px = [
        (cam.width_px as f64 - 1.0) / 2.0 + offset_px[0] + jitter(),
        (cam.height_px as f64 - 1.0) / 2.0 + offset_px[1] + jitter(),
    ];
    let dust = sample_dust(&layout, cfg, rng);
    FaceScene {
        layout,
        tilt_rad,
        centre_px,
        dust,
        systematics: systematics.view(view.camera, view.platform),
        lens: systematics.lens(view.camera),
        texture_seed: seeds.texture,
        noise_seed: seeds.noise,
    }
}
