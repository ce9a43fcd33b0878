//! A chessboard calibration plate lying in the measurement plane on a platform, as a camera sees
//! it through its lens: the input of `cubeqc lens fit`.
//!
//! The plate has `cols` × `rows` squares of `square_mm` (black and white, the top-left square
//! black) inside a white margin one square wide, on the black platform. Each pixel's coverage is
//! computed in the distorted geometry, as for a face (see [`super::render`]): the pixel centre is
//! carried into the ideal image by the lens's inverse, and pixels near a square's edge are
//! supersampled through the lens's local affine map. Then the same blur and sensor noise as a face.

use super::config::CameraConfig;
use super::render::{gaussian_blur, inverse_jacobian, normal_table};
use crate::frame::Frame;
use crate::lens::LensModel;
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

/// Where one plate lies and how it is seen.
#[derive(Clone, Debug, PartialEq)]
pub struct PlateScene {
    /// Squares per row and per column.
    pub cols: usize,
    pub rows: usize,
    pub square_mm: f64,
    /// The plate's centre from the frame centre (x right, y down), mm in the plane.
    pub centre_mm: [f64; 2],
    /// Its rotation in the plane, clockwise as seen (y down).
    pub angle_rad: f64,
    pub lens: Option<LensModel>,
    /// Extra blur (sigma at the object, µm) on top of the camera's: an image out of focus.
    pub extra_blur_um: f64,
    pub noise_seed: u64,
}

/// The plate's layout (mm, origin at the first inner corner's square's top-left) of an ideal px.
struct PlateMap {
    mm_per_px: f64,
    centre_px: [f64; 2],
    cos: f64,
    sin: f64,
    centre_mm: [f64; 2],
    half_mm: [f64; 2],
}

impl PlateMap {
    /// Plate coordinates (mm from the top-left corner of the squares) of an ideal image point.
    fn plate_of(&self, q: [f64; 2]) -> [f64; 2] {
        let dx = (q[0] - self.centre_px[0]) * self.mm_per_px - self.centre_mm[0];
        let dy = (q[1] - self.centre_px[1]) * self.mm_per_px - self.centre_mm[1];
        [self.cos * dx + self.sin * dy + self.half_mm[0], -self.sin * dx + self.cos * dy + self.half_mm[1]]
    }
}

/// 0 black, 1 white, 2 outside the plate (the platform).
fn shade(scene: &PlateScene, p: [f64; 2]) -> u8 {
    let s = scene.square_mm;
    let (w, h) = (scene.cols as f64 * s, scene.rows as f64 * s);
    if p[0] < -s || p[1] < -s || p[0] > w + s || p[1] > h + s {
        return 2;
    }
    if p[0] < 0.0 || p[1] < 0.0 || p[0] >= w || p[1] >= h {
        return 1;
    }
    let (i, j) = ((p[0] / s).floor() as i64, (p[1] / s).floor() as i64);
    ((i + j) % 2) as u8
}

/// Distance (mm) from `p` to the nearest line where the shade can change.
fn to_nearest_line(scene: &PlateScene, p: [f64; 2]) -> f64 {
    let s = scene.square_mm;
    let line = |v: f64, n: usize| {
        let k = (v / s).round().clamp(-1.0, n as f64 + 1.0);
        (v - k * s).abs()
    };
    line(p[0], scene.cols).min(line(p[1], scene.rows))
}

/// Renders the plate into a full camera frame (8-bit grey).
pub fn render_plate(scene: &PlateScene, cam: &CameraConfig) -> Frame {
    let (w, h) = (cam.width_px, cam.height_px);
    let map = PlateMap {
        mm_per_px: cam.um_per_px / 1000.0,
        centre_px: [(w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0],
        cos: scene.angle_rad.cos(),
        sin: scene.angle_rad.sin(),
        centre_mm: scene.centre_mm,
        half_mm: [scene.cols as f64 * scene.square_mm / 2.0, scene.rows as f64 * scene.square_mm / 2.0],
    };
    let levels = [cam.hole_level as f32, cam.face_level as f32, cam.background_level as f32];
    let lens = scene.lens.filter(|l| !l.is_ideal());
    const SUB: usize = 6;
    let mut ideal = vec![0.0f32; w * h];
    ideal.par_chunks_mut(w).enumerate().for_each(|(row, out)| {
        let y = row as f64;
        let mut guess = [0.0, y];
        for (col, v) in out.iter_mut().enumerate() {
            let c = [col as f64, y];
            let q = match &lens {
                Some(l) => {
                    let q = l.undistort_from(c, if col == 0 { c } else { guess });
                    guess = [q[0] + 1.0, q[1]];
                    q
                }
                None => c,
            };
            let p = map.plate_of(q);
            if to_nearest_line(scene, p) > 1.5 * map.mm_per_px {
                *v = levels[shade(scene, p) as usize];
                continue;
            }
            let a = match &lens {
                Some(l) => inverse_jacobian(l, q),
                None => [[1.0, 0.0], [0.0, 1.0]],
            };
            let mut sum = 0.0f32;
            for sy in 0..SUB {
                for sx in 0..SUB {
                    let (dx, dy) = ((sx as f64 + 0.5) / SUB as f64 - 0.5, (sy as f64 + 0.5) / SUB as f64 - 0.5);
                    let qs = [q[0] + a[0][0] * dx + a[0][1] * dy, q[1] + a[1][0] * dx + a[1][1] * dy];
                    sum += levels[shade(scene, map.plate_of(qs)) as usize];
                }
            }
            *v = sum / (SUB * SUB) as f32;
        }
    });
    let sigma_um = (cam.blur_sigma_um.powi(2) + scene.extra_blur_um.powi(2)).sqrt();
    let blurred = gaussian_blur(&ideal, w, h, sigma_um / cam.um_per_px);
    let table = normal_table();
    let (read, shot, face) = (cam.read_noise as f32, cam.shot_noise_at_face as f32, cam.face_level as f32);
    let mut pixels = vec![0u8; w * h];
    pixels.par_chunks_mut(w).enumerate().for_each(|(row, out)| {
        let mut rng = ChaCha8Rng::seed_from_u64(scene.noise_seed);
        rng.set_stream(row as u64);
        for (col, px) in out.iter_mut().enumerate() {
            let v = blurred[row * w + col];
            let sd = (read * read + shot * shot * v.max(0.0) / face).sqrt();
            let z = table[(rng.next_u32() & 0xffff) as usize];
            *px = (v + sd * z).round().clamp(0.0, 255.0) as u8;
        }
    });
    Frame::gray8(w, h, pixels).unwrap_or_else(|_| unreachable!("frame buffer sized from its dimensions"))
}

/// The plate that suits a camera: 13 × 9 squares spanning about two thirds of the frame's width.
pub fn plate_for(cam: &CameraConfig) -> (usize, usize, f64) {
    let fov_mm = cam.width_px as f64 * cam.um_per_px / 1000.0;
    let square_mm = ((fov_mm * 0.66 / 13.0) * 4.0).round().max(1.0) / 4.0;
    (13, 9, square_mm)
}

pub use crate::lens::TargetRow;

/// How far from the frame centre a plate of [`plate_for`] may lie and stay whole in the frame
/// (x, y mm): within ±4 mm × ±2.5 mm, less for a small field.
fn plate_reach(cam: &CameraConfig) -> [f64; 2] {
    let fov = [cam.width_px as f64 * cam.um_per_px / 1000.0, cam.height_px as f64 * cam.um_per_px / 1000.0];
    [(fov[0] * 0.08).min(4.0), (fov[1] * 0.07).min(2.5)]
}

/// A plate's centre (mm from the frame centre) and angle drawn within [`plate_reach`] and ±5°.
fn draw_pose(cam: &CameraConfig, rng: &mut ChaCha8Rng) -> ([f64; 2], f64) {
    use rand::Rng;
    let reach = plate_reach(cam);
    let centre = [rng.random_range(-reach[0]..=reach[0]), rng.random_range(-reach[1]..=reach[1])];
    (centre, rng.random_range(-5.0f64..=5.0).to_radians())
}

/// What [`simulate_plates`] wrote.
#[derive(Clone, Debug)]
pub struct PlateSet {
    pub images: usize,
    pub lens: LensModel,
    pub square_mm: f64,
}

/// Renders `count` images of the plate on camera `camera` (1‥6) in positions and angles drawn from
/// `seed` (within ±4 mm × ±2.5 mm of the frame centre and ±5°, so that the whole plate stays in
/// the frame), into `out`: `plate-NN.png`, `targets.csv`, and `lens-truth.toml` (the camera's true
/// lens and scale, for checks).
pub fn simulate_plates(
    cfg: &super::SimConfig,
    camera: usize,
    count: usize,
    seed: u64,
    out: &std::path::Path,
) -> Result<PlateSet, super::dataset::DatasetError> {
    use super::dataset::DatasetError;
    let io = |path: &std::path::Path| {
        let path = path.to_path_buf();
        move |source| DatasetError::Io { path: path.clone(), source }
    };
    std::fs::create_dir_all(out).map_err(io(out))?;
    let cam = &cfg.camera;
    let lens = if cfg.lens.enabled {
        super::draw_lenses(cfg, seed)[(camera.max(1) - 1) % super::CAMERAS]
    } else {
        LensModel::ideal(cam.width_px, cam.height_px)
    };
    let (cols, rows, square_mm) = plate_for(cam);
    let mut rng = ChaCha8Rng::seed_from_u64(super::mix_seed(&[seed, camera as u64, 0x91a7e]));
    let mut targets = Vec::new();
    for k in 0..count {
        let (centre_mm, angle_rad) = draw_pose(cam, &mut rng);
        let scene = PlateScene {
            cols,
            rows,
            square_mm,
            centre_mm,
            angle_rad,
            lens: Some(lens),
            extra_blur_um: 0.0,
            noise_seed: super::mix_seed(&[seed, camera as u64, k as u64, 0x9a7e]),
        };
        let frame = render_plate(&scene, cam);
        let file = format!("plate-{:02}.png", k + 1);
        super::dataset::write_image(&frame, &out.join(&file), None)?;
        targets.push(TargetRow { file, cols, rows, square_mm });
    }
    let path = out.join("targets.csv");
    let csv_err = |source| DatasetError::Csv { path: path.clone(), source };
    let mut w = csv::Writer::from_path(&path).map_err(csv_err)?;
    for t in &targets {
        w.serialize(t).map_err(csv_err)?;
    }
    w.flush().map_err(io(&path))?;
    let truth = format!(
        "# The simulated camera {camera}'s true lens (module `lens`), for checks of `cubeqc lens fit`.\n\
         um_per_px = {}\n\n[lens]\n{}",
        cam.um_per_px,
        toml::to_string(&lens).unwrap_or_default()
    );
    let truth_path = out.join("lens-truth.toml");
    std::fs::write(&truth_path, truth).map_err(io(&truth_path))?;
    Ok(PlateSet { images: count, lens, square_mm })
}

/// A plate held in front of one fake camera by the simulation's hand (what `cubeqc lens capture`
/// sees through a `fake:` camera): each [`HeldPlate::move_plate`] puts it in a new place drawn
/// from the seed as [`simulate_plates`] draws them, or partly out of the field when asked; frames
/// exposed before the move show the plate where it was.
pub struct HeldPlate {
    cam: CameraConfig,
    lens: LensModel,
    clock: std::sync::Arc<dyn crate::hardware::clock::Clock>,
    rng: std::sync::Mutex<ChaCha8Rng>,
    /// The plate's pose now and the station time it was put there.
    pose: std::sync::Mutex<(PlateScene, std::time::Duration)>,
    seed: u64,
}

impl HeldPlate {
    /// The plate of [`plate_for`] in front of station camera `camera` (1‥6), its lens drawn from
    /// `seed` as the simulated station's are (when `cfg.lens` is on).
    pub fn new(
        cfg: &super::SimConfig,
        camera: usize,
        seed: u64,
        clock: std::sync::Arc<dyn crate::hardware::clock::Clock>,
    ) -> Self {
        let cam = cfg.camera.clone();
        let lens = if cfg.lens.enabled {
            super::draw_lenses(cfg, seed)[(camera.max(1) - 1) % super::CAMERAS]
        } else {
            LensModel::ideal(cam.width_px, cam.height_px)
        };
        let (cols, rows, square_mm) = plate_for(&cam);
        let scene = PlateScene {
            cols,
            rows,
            square_mm,
            centre_mm: [0.0, 0.0],
            angle_rad: 0.0,
            lens: Some(lens),
            extra_blur_um: 0.0,
            noise_seed: seed,
        };
        let rng = ChaCha8Rng::seed_from_u64(super::mix_seed(&[seed, camera as u64, 0x4e1d]));
        let at = clock.elapsed();
        Self { cam, lens, clock, rng: std::sync::Mutex::new(rng), pose: std::sync::Mutex::new((scene, at)), seed }
    }

    /// The plate's squares across and down and their side (mm).
    pub fn plate(&self) -> (usize, usize, f64) {
        plate_for(&self.cam)
    }

    /// Moves the plate to its next place; `off_field`: so far that its right part leaves the
    /// frame (a careless hand).
    pub fn move_plate(&self, off_field: bool) {
        use rand::Rng;
        let mut rng = self.rng.lock().unwrap_or_else(|p| p.into_inner());
        let mut g = self.pose.lock().unwrap_or_else(|p| p.into_inner());
        let k: u64 = rng.random();
        let (centre, angle) = draw_pose(&self.cam, &mut rng);
        let fov_x_mm = self.cam.width_px as f64 * self.cam.um_per_px / 1000.0;
        g.0.centre_mm = if off_field { [fov_x_mm * 0.3, 0.0] } else { centre };
        g.0.angle_rad = angle;
        g.0.noise_seed = super::mix_seed(&[self.seed, k]);
        g.1 = self.clock.elapsed();
    }

    /// The camera's true lens (for checks).
    pub fn lens(&self) -> LensModel {
        self.lens
    }
}

impl super::fake_camera::FakeScene for HeldPlate {
    fn render(&self, _camera: usize) -> Result<Frame, String> {
        let scene = self.pose.lock().unwrap_or_else(|p| p.into_inner()).0.clone();
        Ok(render_plate(&scene, &self.cam))
    }
    fn motion(&self) -> super::fake_camera::Motion {
        let at = self.pose.lock().unwrap_or_else(|p| p.into_inner()).1;
        super::fake_camera::Motion { start: at, end: at, travel_px: 0.0 }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small_cam() -> CameraConfig {
        CameraConfig { width_px: 800, height_px: 600, ..Default::default() }
    }

    #[test]
    fn squares_alternate_and_the_margin_is_white() {
        let cam = CameraConfig { read_noise: 0.0, shot_noise_at_face: 0.0, blur_sigma_um: 0.0, ..small_cam() };
        // 13 × 9 squares of 0.6 mm at 15 µm/px: 40 px squares, centred in the frame.
        let scene = PlateScene {
            cols: 13,
            rows: 9,
            square_mm: 0.6,
            centre_mm: [0.0, 0.0],
            angle_rad: 0.0,
            lens: None,
            extra_blur_um: 0.0,
            noise_seed: 1,
        };
        let f = render_plate(&scene, &cam);
        let g = f.as_gray8().unwrap();
        let at = |x: usize, y: usize| g[y * 800 + x];
        // The squares' top-left corner is at the centre minus 6.5 × 40 px, 4.5 × 40 px.
        let (x0, y0) = (399.5 - 260.0, 299.5 - 180.0);
        let centre_of = |i: f64, j: f64| ((x0 + 40.0 * i + 20.0) as usize, (y0 + 40.0 * j + 20.0) as usize);
        let (x, y) = centre_of(0.0, 0.0);
        assert_eq!(at(x, y), 28, "the first square is black");
        let (x, y) = centre_of(1.0, 0.0);
        assert_eq!(at(x, y), 205);
        let (x, y) = centre_of(1.0, 1.0);
        assert_eq!(at(x, y), 28);
        let (x, y) = centre_of(-1.0, 0.0);
        assert_eq!(at(x, y), 205, "white margin");
        assert_eq!(at(5, 5), 12, "platform");
    }
}
