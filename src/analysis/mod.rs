//! Image metrology of one cube face.
//!
//! [`analyze_face`] runs the station paper's pipeline (§3) — grey, Gaussian, threshold, contours, Hough
//! lines and circle, tilt from two-segment line fits, protrusion index, 16-point circle fit — and, with
//! [`Method::Subpixel`] (the default), refines it to metrology: sub-pixel edge points on every row or
//! column across each edge and around the hole, robust line fits that drop protrusion and dust spans, a
//! geometric circle fit on the whole rim, sizes as perpendicular distances between opposite fitted edges
//! and hole positions from the two adjacent fitted edges.
//!
//! The face is found on an image reduced `coarse_factor` times first; full-resolution work happens only
//! on the region of interest around it. All coordinates are frame pixels in the pixel-centre convention
//! of [`crate::frame`].

pub mod fit;
pub mod hough;
mod locate;
mod protrusion;
pub mod subpixel;

use locate::{class_levels, locate, mean};
use protrusion::{protrusion, protrusion_candidates};

use crate::cv::{self, Contour, CvError, Gray8, GrayRef};
use crate::frame::Frame;
use fit::{Circle, Fit, Line};
use serde::{Deserialize, Serialize};
use subpixel::{crossing, Axis, GrayRoi, ProfileParams};
use thiserror::Error;

/// How hole and edges are measured.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Sub-pixel edge points and robust fits (the product's method).
    #[default]
    Subpixel,
    /// The paper's steps only: Hough lines for the edges, 16-point circle fit for the hole.
    Paper,
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "subpixel" => Ok(Method::Subpixel),
            "paper" => Ok(Method::Paper),
            _ => Err(format!("unknown method {s:?} (subpixel or paper)")),
        }
    }
}

/// Parameters of the face analysis.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AnalysisConfig {
    pub method: Method,
    /// Nominal pixel scale at the face.
    pub um_per_px: f64,
    /// Expected face edge length and hole diameter, for plausibility checks and search windows.
    pub nominal_size_mm: f64,
    pub nominal_hole_d_mm: f64,
    /// Allowed relative deviation of the found object's size from nominal before it is implausible.
    pub size_tolerance: f64,
    /// Reduction of the coarse pass.
    pub coarse_factor: usize,
    /// Kernel of the paper's Gaussian preprocessing (odd, px).
    pub gaussian_ksize: i32,
    /// Binarisation level as a fraction from the platform level to the face level.
    pub binarize_level: f64,
    /// Expected optical blur (sigma at the object), to size the profile windows.
    pub blur_um: f64,
    /// Edge span near each corner left out of the edge fits.
    pub corner_exclusion_mm: f64,
    /// A contour point this far beyond the edge line starts a protrusion candidate (px, or µm if larger).
    pub protrusion_min_px: f64,
    pub protrusion_min_um: f64,
    /// A pixel is bright when above this fraction from the platform level to the face level.
    pub bright_level: f64,
    /// Robust fits drop points beyond this many robust sigmas (and beyond the floor, px).
    pub reject_sigmas: f64,
    pub reject_floor_px: f64,
    /// What an image file may claim before it is decoded (`[limits]`).
    pub limits: crate::codec::Limits,
    /// What a lens fit must reach (`[lens]`: `max_rms_px`, `max_tilt_deg`).
    #[serde(rename = "lens")]
    pub lens_fit: crate::lens::LensFitLimits,
    /// The camera's lens, when a lens file is given (`--lens`, or per camera in the station's
    /// configuration): edge and rim points are undistorted before the fits, and the scale is the
    /// lens file's. Not a key of the file.
    #[serde(skip)]
    pub lens: Option<crate::lens::LensInUse>,
}

impl Default for AnalysisConfig {
    fn default() -> Self {
        Self {
            method: Method::Subpixel,
            um_per_px: 15.0,
            nominal_size_mm: 10.215,
            nominal_hole_d_mm: 1.5,
            size_tolerance: 0.2,
            coarse_factor: 4,
            gaussian_ksize: 5,
            binarize_level: 0.35,
            blur_um: 20.0,
            corner_exclusion_mm: 0.5,
            protrusion_min_px: 2.0,
            protrusion_min_um: 20.0,
            bright_level: 0.6,
            reject_sigmas: 3.5,
            reject_floor_px: 0.15,
            limits: Default::default(),
            lens_fit: Default::default(),
            lens: None,
        }
    }
}

impl AnalysisConfig {
    pub fn load(path: &std::path::Path) -> Result<Self, crate::config::ConfigError> {
        let c: Self = crate::config::load_toml(path)?;
        let bad = |key: &'static str, v: f64, why: &'static str| crate::config::ConfigError::Invalid {
            path: path.display().to_string(),
            key,
            value: v.to_string(),
            why,
        };
        if !(0.5..=100.0).contains(&c.um_per_px) {
            return Err(bad("um_per_px", c.um_per_px, "must lie in 0.5–100"));
        }
        if c.coarse_factor == 0 || c.coarse_factor > 16 {
            return Err(bad("coarse_factor", c.coarse_factor as f64, "must lie in 1–16"));
        }
        if !(0.05..=0.95).contains(&c.binarize_level) || !(0.05..=0.95).contains(&c.bright_level) {
            return Err(bad("binarize_level", c.binarize_level, "levels must lie in 0.05–0.95"));
        }
        Ok(c)
    }

    /// The same analysis through `lens`: its scale replaces `um_per_px`.
    pub fn with_lens(mut self, lens: Option<crate::lens::LensInUse>) -> Self {
        if let Some(l) = &lens {
            self.um_per_px = l.um_per_px;
        }
        self.lens = lens;
        self
    }

    /// This analysis through each camera's lens: index 1‥6 by camera, index 0 for a face whose
    /// camera is unknown (the lens for every camera, if any).
    pub fn through_lenses(&self, lenses: &crate::lens::Lenses) -> Vec<Self> {
        (0..=6).map(|c| self.clone().with_lens(lenses.for_camera((c > 0).then_some(c)).cloned())).collect()
    }

    /// The lens file's name, or "" (for `faces.csv` and the record).
    pub fn lens_name(&self) -> &str {
        self.lens.as_ref().map(|l| l.name.as_str()).unwrap_or("")
    }

    pub fn mm_per_px(&self) -> f64 {
        self.um_per_px / 1000.0
    }
    fn blur_px(&self) -> f64 {
        (self.blur_um / self.um_per_px).max(0.7)
    }
}

/// Why a face could not be measured.
#[derive(Debug, Error)]
pub enum FaceError {
    #[error("image too small: {width}×{height} px (the face needs at least {min_px} px)")]
    ImageTooSmall { width: usize, height: usize, min_px: usize },
    #[error("no object: {0}")]
    NoObject(String),
    #[error("cube cut off by the {0} border of the frame")]
    CutOff(&'static str),
    #[error("{0} objects in the frame, one cube face expected")]
    MultipleObjects(usize),
    #[error("no hole found in the face")]
    NoHole,
    #[error("{0} holes found in the face, one expected")]
    MultipleHoles(usize),
    #[error("implausible size {w_mm:.2}×{h_mm:.2} mm at {um_per_px} µm/px (expected about {expected_mm:.2} mm)")]
    ImplausibleSize { w_mm: f64, h_mm: f64, expected_mm: f64, um_per_px: f64 },
    #[error("{0} edge not found")]
    EdgeNotFound(&'static str),
    #[error("{0} fit failed: too few usable points")]
    FitFailed(&'static str),
    #[error(transparent)]
    Lens(#[from] crate::lens::LensError),
    #[error(transparent)]
    Image(#[from] CvError),
}

impl FaceError {
    /// A short machine-readable name of the failure.
    pub fn kind(&self) -> &'static str {
        match self {
            FaceError::ImageTooSmall { .. } => "too_small",
            FaceError::NoObject(_) => "no_object",
            FaceError::CutOff(_) => "cut_off",
            FaceError::MultipleObjects(_) => "multiple_objects",
            FaceError::NoHole => "no_hole",
            FaceError::MultipleHoles(_) => "multiple_holes",
            FaceError::ImplausibleSize { .. } => "implausible_size",
            FaceError::EdgeNotFound(_) => "no_edge",
            FaceError::FitFailed(_) => "fit_failed",
            FaceError::Lens(_) => "lens",
            FaceError::Image(_) => "unreadable",
        }
    }
}

/// Edge names in image order: top, right, bottom, left.
pub const SIDES: [&str; 4] = ["top", "right", "bottom", "left"];

/// A line segment in frame px, for overlays.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Segment {
    pub a: [f64; 2],
    pub b: [f64; 2],
}

/// One protrusion beyond an edge.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Protrusion {
    pub side: usize,
    /// How far the contour reaches beyond the fitted edge.
    pub height_mm: f64,
    pub width_mm: f64,
    /// Fraction of bright pixels in the region beyond the edge.
    pub p_bump: f64,
    /// Region outline in frame px.
    pub region: Vec<[f64; 2]>,
}

/// What the GUI draws over the frame (frame px).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Overlay {
    pub contour: Vec<[f32; 2]>,
    pub hole_contour: Vec<[f32; 2]>,
    pub hough_lines: Vec<Segment>,
    pub hough_circle: Option<Circle>,
    pub edge_lines: Vec<Segment>,
    pub hole_circle: Option<Circle>,
    pub protrusions: Vec<Vec<[f64; 2]>>,
}

/// Fit residuals and other quality figures.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FitQuality {
    /// Per edge (top, right, bottom, left): RMS residual, points used and rejected.
    pub edge_rms_px: [f64; 4],
    pub edge_points: [usize; 4],
    pub edge_rejected: [usize; 4],
    pub circle_rms_px: f64,
    pub circle_points: usize,
    pub circle_rejected: usize,
    /// Edge blur measured from the profiles (Gaussian sigma, px).
    pub blur_sigma_px: f64,
    /// Grey levels of platform, face and hole.
    pub levels: [f64; 3],
}

/// Everything measured on one face.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FaceMeasurement {
    pub method: Method,
    /// Hole centre from the nearer vertical and the nearer horizontal edge.
    pub x_hole_mm: f64,
    pub y_hole_mm: f64,
    /// Face size along the image horizontal and vertical, protrusions excluded.
    pub size_x_mm: f64,
    pub size_y_mm: f64,
    /// Extent of the outline including protrusions.
    pub extent_x_mm: f64,
    pub extent_y_mm: f64,
    /// Largest protrusion index of the face (0 without candidates).
    pub p_bump: f64,
    pub hole_d_mm: f64,
    /// Rotation of the face in the image, positive clockwise as seen.
    pub tilt_rad: f64,
    /// Image corner of the hole: 0 top-left, 1 top-right, 2 bottom-right, 3 bottom-left.
    pub orientation: u8,
    /// Hole centre and face centre in frame px.
    pub hole_centre_px: [f64; 2],
    pub face_centre_px: [f64; 2],
    pub protrusions: Vec<Protrusion>,
    pub quality: FitQuality,
    pub overlay: Overlay,
}

/// Float grey samples of the region, at full bit depth.
fn float_roi(frame: &Frame, gray: GrayRef<'_>, roi: [usize; 4]) -> GrayRoi {
    let [x0, y0, w, h] = roi;
    let mut data = Vec::with_capacity(w * h);
    let direct = frame.as_gray8().is_some();
    for y in y0..y0 + h {
        for x in x0..x0 + w {
            data.push(if direct { gray.at(x, y) as f32 } else { frame.gray_at(x, y) });
        }
    }
    GrayRoi { x0, y0, width: w, height: h, data }
}

/// The four Hough edge lines (top, right, bottom, left) of the outline, in frame px.
fn hough_edges(outer: &Contour, roi: [usize; 4], cfg: &AnalysisConfig) -> Result<[Line; 4], FaceError> {
    let [x0, y0, w, h] = roi;
    let local: Vec<[i32; 2]> = outer.points.iter().map(|p| [p[0] - x0 as i32, p[1] - y0 as i32]).collect();
    let edge_px = cfg.nominal_size_mm / cfg.mm_per_px();
    let r = |deg: f64| deg.to_radians();
    let ranges = [(0.0, r(20.0)), (r(160.0), std::f64::consts::PI), (r(70.0), r(110.0))];
    // Angle bins fine enough that an edge's points stay within about one rho bin.
    let theta_step = (2.0 / edge_px).clamp(r(0.05), r(0.25));
    let mut lines: Vec<hough::HoughLine> = ranges
        .iter()
        .flat_map(|&(lo, hi)| hough::lines(&local, w, h, theta_step, (0.2 * edge_px) as i32, lo, hi))
        .collect();
    lines.sort_by_key(|l| std::cmp::Reverse(l.votes)); // stable: ties keep the order of the ranges
    let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
    let mut found: [Option<Line>; 4] = [None; 4];
    for hl in lines {
        let (rho, theta) = (hl.rho_px as f64, hl.theta_rad as f64);
        let l = Line::from_hough(rho, theta);
        let deg = theta.to_degrees();
        let side = if !(20.0..=160.0).contains(&deg) {
            match l.x_at_y(cy) {
                Some(x) if x < cx => 3,
                Some(_) => 1,
                None => continue,
            }
        } else if (deg - 90.0).abs() < 20.0 {
            match l.y_at_x(cx) {
                Some(y) if y < cy => 0,
                Some(_) => 2,
                None => continue,
            }
        } else {
            continue;
        };
        if found[side].is_none() {
            found[side] = Some(Line { point: [l.point[0] + x0 as f64, l.point[1] + y0 as f64], dir: l.dir });
        }
    }
    let mut out = [Line { point: [0.0; 2], dir: [1.0, 0.0] }; 4];
    for (i, f) in found.iter().enumerate() {
        let mut l = f.ok_or(FaceError::EdgeNotFound(SIDES[i]))?;
        // Orient every edge clockwise around the face: top → right, right ↓, bottom ←, left ↑.
        let want = [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]][i];
        if l.dir[0] * want[0] + l.dir[1] * want[1] < 0.0 {
            l.dir = [-l.dir[0], -l.dir[1]];
        }
        out[i] = l;
    }
    Ok(out)
}

/// Corners of the face from its four edges: top-left, top-right, bottom-right, bottom-left.
fn corners(edges: &[Line; 4]) -> Result<[[f64; 2]; 4], FaceError> {
    let c = |a: usize, b: usize| edges[a].intersect(&edges[b]).ok_or(FaceError::EdgeNotFound(SIDES[a]));
    Ok([c(3, 0)?, c(0, 1)?, c(1, 2)?, c(2, 3)?])
}

/// Outward distance of `p` beyond edge `side` (edges run clockwise, so outward is the left of `dir`,
/// i.e. minus the signed distance).
fn beyond(edge: &Line, p: [f64; 2]) -> f64 {
    -edge.signed_distance(p)
}

/// The paper's tilt: line fits on two separated segments of each edge's contour points, the slope
/// between the segment centres, averaged over the four edges.
fn two_segment_tilt(outer: &Contour, edges: &[Line; 4], corners: &[[f64; 2]; 4]) -> f64 {
    let mut tilts = Vec::new();
    for (i, e) in edges.iter().enumerate() {
        let (a, b) = (corners[i], corners[(i + 1) % 4]);
        let (ta, tb) = (e.along(a), e.along(b));
        let len = tb - ta;
        let seg = |f0: f64, f1: f64| -> Option<[f64; 2]> {
            let pts: Vec<[f64; 2]> = outer
                .points
                .iter()
                .map(|p| [p[0] as f64, p[1] as f64])
                .filter(|p| {
                    let t = (e.along(*p) - ta) / len;
                    t >= f0 && t <= f1 && e.signed_distance(*p).abs() < 2.5
                })
                .collect();
            let l = fit::fit_line(&pts)?;
            // Centre of the segment on its fitted line.
            let tm = pts.iter().map(|p| l.along(*p)).sum::<f64>() / pts.len() as f64;
            Some(l.at(tm))
        };
        if let (Some(p), Some(q)) = (seg(0.1, 0.4), seg(0.6, 0.9)) {
            let d = [q[0] - p[0], q[1] - p[1]];
            // Rotate the direction back by the edge's nominal angle (0°, 90°, 180°, 270°).
            let nominal = i as f64 * std::f64::consts::FRAC_PI_2;
            let (s, c) = nominal.sin_cos();
            let x = c * d[0] + s * d[1];
            let y = -s * d[0] + c * d[1];
            tilts.push(y.atan2(x));
        }
    }
    mean(&tilts)
}

fn to_f32(points: &[[i32; 2]]) -> Vec<[f32; 2]> {
    points.iter().map(|p| [p[0] as f32, p[1] as f32]).collect()
}

fn segment_of(edge: &Line, a: [f64; 2], b: [f64; 2]) -> Segment {
    Segment { a: edge.at(edge.along(a)), b: edge.at(edge.along(b)) }
}

/// Hole from the paper's 16 contour points at 22.5° steps around the Hough centre, fitted by least
/// squares from the Hough circle.
fn sixteen_point_circle(hole: &Contour, hough: Circle) -> Option<Fit<Circle>> {
    let mut best: [Option<([f64; 2], f64)>; 16] = [None; 16];
    for p in &hole.points {
        let (dx, dy) = (p[0] as f64 - hough.centre[0], p[1] as f64 - hough.centre[1]);
        let a = dy.atan2(dx).rem_euclid(std::f64::consts::TAU);
        let step = std::f64::consts::TAU / 16.0;
        let k = ((a / step).round() as usize) % 16;
        let off = (a - k as f64 * step).abs().min((a - k as f64 * step - std::f64::consts::TAU).abs());
        if best[k].is_none_or(|(_, o)| off < o) {
            best[k] = Some(([p[0] as f64, p[1] as f64], off));
        }
    }
    let pts: Vec<[f64; 2]> = best.iter().flatten().map(|(p, _)| *p).collect();
    let c = fit::fit_circle_geometric(&pts, hough)?;
    let rms = (pts.iter().map(|p| ((p[0] - c.centre[0]).hypot(p[1] - c.centre[1]) - c.r).powi(2)).sum::<f64>()
        / pts.len() as f64)
        .sqrt();
    Some(Fit { model: c, rms_px: rms, used: pts.len(), rejected: 0 })
}

/// Sub-pixel points along edge `side` between its corners, skipping the corner zones and the spans of
/// protrusion candidates.
fn edge_points(
    img: &GrayRoi,
    side: usize,
    edge: &Line,
    corners: &[[f64; 2]; 4],
    skip: &[[f64; 2]],
    corner_px: f64,
    params: ProfileParams,
) -> (Vec<[f64; 2]>, Vec<f64>) {
    let (a, b) = (corners[side], corners[(side + 1) % 4]);
    let vertical = side % 2 == 1;
    // Dark (platform) side first along the profile: the left edge has the dark side at smaller x,
    // the right edge at larger x; the top edge at smaller y, the bottom at larger y.
    let dark_first = side == 3 || side == 0;
    let (lo, hi) = if vertical { (a[1].min(b[1]), a[1].max(b[1])) } else { (a[0].min(b[0]), a[0].max(b[0])) };
    let (mut pts, mut widths) = (Vec::new(), Vec::new());
    let mut s = (lo + corner_px).ceil() as i64;
    while (s as f64) <= hi - corner_px {
        let predicted = if vertical { edge.x_at_y(s as f64) } else { edge.y_at_x(s as f64) };
        if let Some(pred) = predicted {
            let p_line = if vertical { [pred, s as f64] } else { [s as f64, pred] };
            let t = edge.along(p_line);
            if !skip.iter().any(|r| t >= r[0] && t <= r[1]) {
                let axis = if vertical { Axis::Row } else { Axis::Column };
                if let Some(c) = crossing(img, axis, s, pred, dark_first, params) {
                    pts.push(c.point);
                    if c.width_px.is_finite() {
                        widths.push(c.width_px);
                    }
                }
            }
        }
        s += 1;
    }
    (pts, widths)
}

/// Sub-pixel points around the hole rim: row cuts where the rim is closer to vertical, column cuts
/// where it is closer to horizontal.
fn hole_points(img: &GrayRoi, c: Circle, params: ProfileParams) -> Vec<[f64; 2]> {
    let mut pts = Vec::new();
    let reach = (c.r * std::f64::consts::FRAC_1_SQRT_2).floor() as i64;
    let (cx, cy) = (c.centre[0], c.centre[1]);
    for k in -reach..=reach {
        // Rows: left and right arcs. The hole is the dark side.
        let y = cy.round() as i64 + k;
        let dy = y as f64 - cy;
        if dy.abs() < c.r {
            let dx = (c.r * c.r - dy * dy).sqrt();
            if let Some(p) = crossing(img, Axis::Row, y, cx + dx, true, params) {
                pts.push(p.point);
            }
            if let Some(p) = crossing(img, Axis::Row, y, cx - dx, false, params) {
                pts.push(p.point);
            }
        }
        let x = cx.round() as i64 + k;
        let dx = x as f64 - cx;
        if dx.abs() < c.r {
            let dy = (c.r * c.r - dx * dx).sqrt();
            if let Some(p) = crossing(img, Axis::Column, x, cy + dy, true, params) {
                pts.push(p.point);
            }
            if let Some(p) = crossing(img, Axis::Column, x, cy - dy, false, params) {
                pts.push(p.point);
            }
        }
    }
    pts
}

/// Perpendicular distance between two roughly parallel lines, measured at the middle of `a`'s span.
fn line_distance(a: &Line, b: &Line, mid_a: [f64; 2], mid_b: [f64; 2]) -> f64 {
    (a.signed_distance(mid_b).abs() + b.signed_distance(mid_a).abs()) / 2.0
}

/// Measures one face. See the module documentation for the steps.
pub fn analyze_face(frame: &Frame, cfg: &AnalysisConfig) -> Result<FaceMeasurement, FaceError> {
    let mm = cfg.mm_per_px();
    let face_px = cfg.nominal_size_mm / mm;
    // A face may fill the frame: a few pixels of platform around it are enough (edge profiles cut
    // short by the border are fitted, see `subpixel::crossing`); whether it lies wholly inside is
    // decided on the image itself.
    let min_px = (face_px + 4.0) as usize;
    if frame.width() < min_px || frame.height() < min_px {
        return Err(FaceError::ImageTooSmall { width: frame.width(), height: frame.height(), min_px });
    }
    let lens = cfg.lens.as_ref().map(|l| l.model).filter(|m| !m.is_ideal());
    if let Some(l) = &cfg.lens {
        l.check_frame(frame.width(), frame.height())?;
    }
    // Image px → ideal px (the lens undone), and a line of the image into the ideal image.
    let undistort = |p: [f64; 2]| lens.as_ref().map(|l| l.undistort(p)).unwrap_or(p);
    let undistort_line = |l: &Line| -> Line {
        match &lens {
            None => *l,
            Some(_) => {
                let a = undistort(l.point);
                let b = undistort([l.point[0] + 100.0 * l.dir[0], l.point[1] + 100.0 * l.dir[1]]);
                let n = (b[0] - a[0]).hypot(b[1] - a[1]);
                Line { point: a, dir: [(b[0] - a[0]) / n, (b[1] - a[1]) / n] }
            }
        }
    };
    // 1. Preprocessing and coarse location.
    let samples = cv::gray8_samples(frame)?;
    let gray = GrayRef { width: frame.width(), height: frame.height(), data: &samples };
    let located = locate(gray, cfg)?;
    let [x0, y0, rw, rh] = located.roi;
    let roi8 = cv::crop(gray, x0, y0, rw, rh);
    let smooth = cv::gaussian_blur(&roi8, cfg.gaussian_ksize.max(1) | 1)?;
    let otsu = cv::otsu_threshold(&smooth)?;
    let (bg, face) = class_levels(&smooth, otsu);
    let bin_level = bg + cfg.binarize_level * (face - bg);
    let binary = cv::binarize(&smooth, bin_level)?;

    // 2. Contours: the outline and the hole inside it.
    let mut contours = cv::find_contours(&binary, true)?;
    for c in &mut contours {
        for p in &mut c.points {
            p[0] += x0 as i32;
            p[1] += y0 as i32;
        }
        c.bbox[0] += x0 as i32;
        c.bbox[1] += y0 as i32;
    }
    let (outer_idx, outer) = contours
        .iter()
        .enumerate()
        .filter(|(_, c)| c.parent.is_none())
        .max_by(|a, b| a.1.area_px.total_cmp(&b.1.area_px))
        .ok_or_else(|| FaceError::NoObject("no outline at full resolution".into()))?;
    let hole_area = std::f64::consts::PI * (cfg.nominal_hole_d_mm / 2.0 / mm).powi(2);
    let holes: Vec<&Contour> = contours
        .iter()
        .filter(|c| c.parent == Some(outer_idx) && c.area_px > 0.3 * hole_area && c.area_px < 3.0 * hole_area)
        .collect();
    let hole = match holes.len() {
        0 => return Err(FaceError::NoHole),
        1 => holes[0],
        n => return Err(FaceError::MultipleHoles(n)),
    };

    // 3. Hough lines for the four edges, corners, the paper's tilt, extents.
    let hough = hough_edges(outer, located.roi, cfg)?;
    let hough_corners = corners(&hough)?;
    let paper_tilt = two_segment_tilt(outer, &hough, &hough_corners);
    let (s, c) = paper_tilt.sin_cos();
    let rotated: Vec<[f64; 2]> =
        outer.points.iter().map(|p| [c * p[0] as f64 + s * p[1] as f64, -s * p[0] as f64 + c * p[1] as f64]).collect();
    let span = |k: usize| {
        let lo = rotated.iter().map(|p| p[k]).fold(f64::INFINITY, f64::min);
        let hi = rotated.iter().map(|p| p[k]).fold(f64::NEG_INFINITY, f64::max);
        hi - lo + 1.0 // contour points are pixel centres: add one pixel for the outer pixel halves
    };
    let (extent_x_mm, extent_y_mm) = (span(0) * mm, span(1) * mm);

    // 4. Hough circle for the hole: first estimate.
    let [hx, hy, hw, hh] = hole.bbox;
    let pad = (0.3 * hw.max(hh) as f64) as i32 + 4;
    let (cx0, cy0) = ((hx - pad).max(x0 as i32) as usize, (hy - pad).max(y0 as i32) as usize);
    let (cx1, cy1) = (((hx + hw + pad) as usize).min(x0 + rw), ((hy + hh + pad) as usize).min(y0 + rh));
    let crop = cv::crop(smooth.view(), cx0 - x0, cy0 - y0, cx1 - cx0, cy1 - cy0);
    let r_nom = cfg.nominal_hole_d_mm / 2.0 / mm;
    let circles = cv::hough_circles(&crop, (0.75 * r_nom) as i32, (1.25 * r_nom).ceil() as i32, 100.0, 15.0)?;
    let hough_circle = match circles.first() {
        Some(c) => Circle { centre: [c[0] + cx0 as f64, c[1] + cy0 as f64], r: c[2] },
        None => {
            // Fall back to the hole contour's algebraic circle.
            let pts: Vec<[f64; 2]> = hole.points.iter().map(|p| [p[0] as f64, p[1] as f64]).collect();
            fit::fit_circle_algebraic(&pts).ok_or(FaceError::NoHole)?
        }
    };

    let img = float_roi(frame, gray, located.roi);
    let sigma0 = cfg.blur_px();
    let half_window = (3.0 * sigma0 + 6.0).ceil() as usize;
    let n_level = 3usize.max((sigma0 * 0.8) as usize);
    let min_contrast = (0.4 * (face - bg)) as f32;
    let params = ProfileParams { half_window, n_level, min_contrast };
    let fg_level = bin_level as f32;
    let bright_level = (bg + cfg.bright_level * (face - bg)) as f32;

    // 5. Protrusion candidates against the Hough edges, then edges.
    let min_beyond = cfg.protrusion_min_px.max(cfg.protrusion_min_um / cfg.um_per_px);
    let mut quality = FitQuality::default();
    let (edges, hole_fit, edge_sigma) = match cfg.method {
        Method::Paper => {
            let mut fit = sixteen_point_circle(hole, hough_circle).ok_or(FaceError::FitFailed("hole circle"))?;
            fit.model.centre = undistort(fit.model.centre);
            (hough.map(|l| undistort_line(&l)), fit, f64::NAN)
        }
        Method::Subpixel => {
            let cands = protrusion_candidates(outer, &hough, &hough_corners, min_beyond);
            let corner_px = cfg.corner_exclusion_mm / mm;
            let mut fitted = hough;
            let mut widths_all = Vec::new();
            for side in 0..4 {
                let skip: Vec<[f64; 2]> =
                    cands.iter().filter(|c| c.side == side).map(|c| [c.along[0] - 6.0, c.along[1] + 6.0]).collect();
                let (pts, widths) = edge_points(&img, side, &hough[side], &hough_corners, &skip, corner_px, params);
                let pts: Vec<[f64; 2]> = pts.into_iter().map(undistort).collect();
                widths_all.extend(widths);
                let prior = undistort_line(&hough[side]);
                let f = fit::fit_line_robust(&pts, Some(prior), cfg.reject_sigmas, cfg.reject_floor_px)
                    .filter(|f| f.used >= 20)
                    .ok_or(FaceError::FitFailed(SIDES[side]))?;
                let mut l = f.model;
                if l.dir[0] * hough[side].dir[0] + l.dir[1] * hough[side].dir[1] < 0.0 {
                    l.dir = [-l.dir[0], -l.dir[1]];
                }
                fitted[side] = l;
                quality.edge_rms_px[side] = f.rms_px;
                quality.edge_points[side] = f.used;
                quality.edge_rejected[side] = f.rejected;
            }
            widths_all.sort_by(|a, b| a.total_cmp(b));
            let sigma = widths_all.get(widths_all.len() / 2).map(|w| w / 1.349).unwrap_or(sigma0);
            let pts: Vec<[f64; 2]> = hole_points(&img, hough_circle, params).into_iter().map(undistort).collect();
            let prior = Circle { centre: undistort(hough_circle.centre), r: hough_circle.r };
            let mut fit = fit::fit_circle_robust(&pts, Some(prior), cfg.reject_sigmas, cfg.reject_floor_px)
                .filter(|f| f.used >= 24)
                .ok_or(FaceError::FitFailed("hole circle"))?;
            // The blurred rim's midpoint contour lies σ²/2r inside the true rim.
            fit.model.r += sigma * sigma / (2.0 * fit.model.r);
            (fitted, fit, sigma)
        }
    };
    quality.circle_rms_px = hole_fit.rms_px;
    quality.circle_points = hole_fit.used;
    quality.circle_rejected = hole_fit.rejected;
    quality.blur_sigma_px = edge_sigma;

    // 6. Geometry in the face frame given by the edges.
    let cs = corners(&edges)?;
    let mid = |i: usize| [(cs[i][0] + cs[(i + 1) % 4][0]) / 2.0, (cs[i][1] + cs[(i + 1) % 4][1]) / 2.0];
    let size_x_px = line_distance(&edges[3], &edges[1], mid(3), mid(1));
    let size_y_px = line_distance(&edges[0], &edges[2], mid(0), mid(2));
    let hc = hole_fit.model.centre;
    let d = |i: usize| edges[i].signed_distance(hc).abs();
    let (d_top, d_right, d_bottom, d_left) = (d(0), d(1), d(2), d(3));
    let right = d_right < d_left;
    let bottom = d_bottom < d_top;
    let orientation = match (right, bottom) {
        (false, false) => 0,
        (true, false) => 1,
        (true, true) => 2,
        (false, true) => 3,
    };
    let centre = [cs.iter().map(|p| p[0]).sum::<f64>() / 4.0, cs.iter().map(|p| p[1]).sum::<f64>() / 4.0];
    let tilt_rad = match cfg.method {
        Method::Paper => paper_tilt,
        Method::Subpixel => {
            let angles: Vec<f64> = edges
                .iter()
                .enumerate()
                .map(|(i, e)| {
                    let nominal = i as f64 * std::f64::consts::FRAC_PI_2;
                    let (s, c) = nominal.sin_cos();
                    (-s * e.dir[0] + c * e.dir[1]).atan2(c * e.dir[0] + s * e.dir[1])
                })
                .collect();
            mean(&angles)
        }
    };

    // 7. Protrusions against the final edges, in the image (the contour's space): through a lens,
    // each edge is the straight line closest to its image between the corners.
    let distort = |p: [f64; 2]| lens.as_ref().map(|l| l.distort(p)).unwrap_or(p);
    let (image_edges, image_cs) = match &lens {
        None => (edges, cs),
        Some(_) => {
            let mut out = edges;
            for (i, e) in out.iter_mut().enumerate() {
                let (a, b) = (cs[i], cs[(i + 1) % 4]);
                let pts: Vec<[f64; 2]> = (0..=32)
                    .map(|k| {
                        let f = k as f64 / 32.0;
                        distort([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])])
                    })
                    .collect();
                if let Some(mut l) = fit::fit_line(&pts) {
                    if l.dir[0] * e.dir[0] + l.dir[1] * e.dir[1] < 0.0 {
                        l.dir = [-l.dir[0], -l.dir[1]];
                    }
                    *e = l;
                }
            }
            (out, corners(&out)?)
        }
    };
    let cands = protrusion_candidates(outer, &image_edges, &image_cs, min_beyond);
    let protrusions: Vec<Protrusion> =
        cands.iter().map(|c| protrusion(c, &image_edges[c.side], &img, fg_level, bright_level, mm)).collect();
    let p_bump = protrusions.iter().map(|p| p.p_bump).fold(0.0, f64::max);
    let hole_image_px = distort(hc);
    let hole_level = {
        let r = (hole_fit.model.r * 0.5) as i64;
        let (hcx, hcy) = (hole_image_px[0].round() as i64, hole_image_px[1].round() as i64);
        let v: Vec<f64> = (-r..=r)
            .step_by(2)
            .flat_map(|dy| (-r..=r).step_by(2).map(move |dx| (dx, dy)))
            .filter_map(|(dx, dy)| img.get(hcx + dx, hcy + dy))
            .map(|v| v as f64)
            .collect();
        mean(&v)
    };
    quality.levels = [bg, face, hole_level];

    let overlay = Overlay {
        contour: to_f32(&outer.points),
        hole_contour: to_f32(&hole.points),
        hough_lines: (0..4).map(|i| segment_of(&hough[i], hough_corners[i], hough_corners[(i + 1) % 4])).collect(),
        hough_circle: Some(hough_circle),
        edge_lines: (0..4).map(|i| segment_of(&image_edges[i], image_cs[i], image_cs[(i + 1) % 4])).collect(),
        hole_circle: Some(Circle { centre: hole_image_px, r: hole_fit.model.r }),
        protrusions: protrusions.iter().map(|p| p.region.clone()).collect(),
    };
    Ok(FaceMeasurement {
        method: cfg.method,
        x_hole_mm: d_left.min(d_right) * mm,
        y_hole_mm: d_top.min(d_bottom) * mm,
        size_x_mm: size_x_px * mm,
        size_y_mm: size_y_px * mm,
        extent_x_mm,
        extent_y_mm,
        p_bump,
        hole_d_mm: 2.0 * hole_fit.model.r * mm,
        tilt_rad,
        orientation,
        hole_centre_px: hole_image_px,
        face_centre_px: distort(centre),
        protrusions,
        quality,
        overlay,
    })
}
