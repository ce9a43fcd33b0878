//! The calibration in use: its facts, the configurations' heat map, the reproducibility
//! histograms, a camera's control chart and the reference-cube drift checks.

use super::*;

pub fn calibration_ui(ui: &mut egui::Ui, v: &View, s: &mut CalibrationView) {
    egui::CentralPanel::default_margins().show(ui, |ui| {
        egui::ScrollArea::vertical().show(ui, |ui| {
            calibration_contents_ui(ui, v, s);
            ui.separator();
            focus_ui(ui, v);
        });
    });
}

/// Per camera: the edge width of its last face and the best since the window opened, for
/// focusing the varifocal lenses with the station running (or `cubeqc cameras focus N`).
fn focus_ui(ui: &mut egui::Ui, v: &View) {
    ui.heading("Focus");
    ui.label("Edge width of each camera's last face (Gaussian sigma of its edges, px: smaller is sharper) and the best since the window opened. Turn the ring to the best value, lock it, then run `cubeqc cameras check`.");
    egui::Grid::new("focus").striped(true).show(ui, |ui| {
        for h in ["camera", "edge width", "best", "frame"] {
            ui.strong(h);
        }
        ui.end_row();
        for c in 1..=6 {
            ui.label(c.to_string());
            match v.link.focus_px[c - 1] {
                Some((w, b)) => {
                    ui.label(format!("{w:.2} px"));
                    ui.label(format!("{b:.2} px"));
                }
                None => {
                    ui.label("–");
                    ui.label("–");
                }
            }
            let frame = v.link.faces[c - 1].as_ref().and_then(|(_, f, _)| f.frame);
            ui.label(match frame {
                Some(i) => match (i.sequence, i.exposed_after_ready_ms) {
                    (Some(seq), Some(ms)) => {
                        format!("#{seq}, exposed {ms:.0} ms after READY, {} older discarded", i.stale_discarded)
                    }
                    _ => "rendered".into(),
                },
                None => "–".into(),
            });
            ui.end_row();
        }
    });
}

fn calibration_contents_ui(ui: &mut egui::Ui, v: &View, s: &mut CalibrationView) {
    {
        ui.heading("Calibration");
        match v.calibration {
            None => {
                ui.label("No calibration in use: measurements are raw (analysis.calibration in config/station.toml).");
            }
            Some((path, c)) => {
                let i = &c.calibration;
                egui::Grid::new("cal").show(ui, |ui| {
                    let rows = [
                        ("file", path.display().to_string()),
                        ("station", i.station.clone()),
                        (
                            "created",
                            format!(
                                "{}{}",
                                i.created,
                                crate::gui::calibration_age_days(&i.created)
                                    .map(|d| format!(" ({d:.1} days ago)"))
                                    .unwrap_or_default()
                            ),
                        ),
                        ("software", i.software.clone()),
                        (
                            "reference configuration",
                            format!(
                                "camera {}, platform {}, orientation {}",
                                i.reference.camera, i.reference.platform, i.reference.orientation
                            ),
                        ),
                        (
                            "configurations",
                            format!(
                                "{} ({} cameras × {} platforms × 4 orientations), {} not kept",
                                c.configs.len(),
                                i.cameras,
                                i.platforms,
                                c.problems.len()
                            ),
                        ),
                        ("campaign", format!("{} cubes", i.cubes)),
                        (
                            "reproducibility (hole positions)",
                            format!(
                                "{:.1} µm before, {:.2} µm after correction",
                                i.spread_before_um, i.spread_after_um
                            ),
                        ),
                    ];
                    for (k, v) in rows {
                        ui.label(RichText::new(k).strong());
                        ui.label(v);
                        ui.end_row();
                    }
                });
            }
        }
        ui.separator();
        lenses_ui(ui, v, s);
        if let Some((_, c)) = v.calibration {
            ui.separator();
            heat_map_ui(ui, c, s);
            ui.separator();
            reproducibility_ui(ui, c);
        }
        ui.separator();
        control_chart_ui(ui, v, s);
        ui.separator();
        ui.heading("Reference-cube drift checks");
        let log = v.cfg.storage.drift_log.as_path();
        // Read on a `gui-drift` thread when the screen opens and every 5 s after.
        if let Some(rx) = &s.drift_loading {
            if let Ok(r) = rx.try_recv() {
                s.drift = Some(r);
                s.drift_loading = None;
            }
        }
        if s.drift_loaded.is_none_or(|t| t.elapsed() > Duration::from_secs(5)) && s.drift_loading.is_none() {
            let (tx, rx) = mpsc::channel();
            let path = log.to_path_buf();
            let spawned = std::thread::Builder::new().name("gui-drift".into()).spawn(move || {
                let _ = tx.send(read_drift(&path)); // the window may have closed meanwhile
            });
            if spawned.is_ok() {
                s.drift_loading = Some(rx);
            }
            s.drift_loaded = Some(Instant::now());
        }
        match s.drift.as_ref().unwrap_or(&Ok(Vec::new())) {
            Ok(rows) if !rows.is_empty() => {
                use egui_plot::{Line, Plot, PlotPoints};
                Plot::new("drift").height(260.0).legend(egui_plot::Legend::default()).show(ui, |p| {
                    for (k, name) in ["hole_u_um", "hole_v_um", "size_u_um", "size_v_um"].iter().enumerate() {
                        let pts: PlotPoints = rows.iter().enumerate().map(|(i, r)| [i as f64, r[k]]).collect();
                        p.line(Line::new(*name, pts));
                    }
                });
            }
            Ok(_) | Err(_) => {
                ui.label(format!(
                    "No checks logged yet in {} (cubeqc calibrate check … --log {}).",
                    log.display(),
                    log.display()
                ));
            }
        }
    }
}

/// What the calibration heat map colours.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum HeatMetric {
    /// Slope of the line fit, as parts per million off 1.
    #[default]
    Slope,
    /// Intercept, µm.
    Offset,
    /// Residual RMS of the fit, µm.
    Residual,
}

/// The heat map's and the control chart's choices, and the chart's and drift log's data as last read.
#[derive(Default)]
pub struct CalibrationView {
    pub quantity: usize,
    pub metric: HeatMetric,
    /// Camera 1‥6 of the control chart.
    pub spc_camera: usize,
    pub spc_quantity: usize,
    pub spc_values: Vec<[f64; 4]>,
    spc_loaded: Option<(Instant, usize)>,
    spc_loading: Option<mpsc::Receiver<Result<Vec<[f64; 4]>, String>>>,
    pub spc_message: Option<String>,
    /// Scroll the screen to the control chart on the next frame (the screenshot tour).
    pub scroll_to_chart: bool,
    /// The drift log's rows as last read.
    drift: Option<Result<Vec<[f64; 4]>, String>>,
    drift_loaded: Option<Instant>,
    drift_loading: Option<mpsc::Receiver<Result<Vec<[f64; 4]>, String>>>,
    /// Each lens's distortion map, drawn once per lens file: (camera, file) → texture.
    lens_maps: std::collections::HashMap<(usize, String), (egui::TextureHandle, f64)>,
}

impl CalibrationView {
    /// How many lens distortion maps have been drawn (one per camera and lens file).
    pub fn lens_maps_drawn(&self) -> usize {
        self.lens_maps.len()
    }
}

/// Cells of a lens's distortion map (across, down).
const LENS_MAP_CELLS: [usize; 2] = [64, 48];

/// How far the lens moves the image over the frame, as a picture: dark where it moves nothing,
/// bright yellow at the largest displacement of this lens.
fn lens_map_image(l: &crate::lens::LensInUse) -> (egui::ColorImage, f64) {
    let [cols, rows] = LENS_MAP_CELLS;
    let d = l.model.displacement_grid(l.frame.width_px, l.frame.height_px, cols, rows);
    let max = d.iter().copied().fold(0.0, f64::max).max(1e-9);
    let pixels = d
        .iter()
        .map(|v| {
            let t = (v / max).clamp(0.0, 1.0) as f32;
            // Dark blue → teal → yellow.
            let (r, g, b) = if t < 0.5 {
                let u = t * 2.0;
                (20.0 + 10.0 * u, 30.0 + 120.0 * u, 80.0 + 50.0 * u)
            } else {
                let u = (t - 0.5) * 2.0;
                (30.0 + 220.0 * u, 150.0 + 80.0 * u, 130.0 - 100.0 * u)
            };
            Color32::from_rgb(r as u8, g as u8, b as u8)
        })
        .collect();
    (egui::ColorImage::new([cols, rows], pixels), max)
}

/// Each camera's lens file: its fit, its age, and its distortion map.
fn lenses_ui(ui: &mut egui::Ui, v: &View, s: &mut CalibrationView) {
    ui.heading("Lenses");
    if v.lenses.is_empty() {
        ui.label(
            "No lens files: every camera is measured as an ideal lens at the analysis file's um_per_px \
             (analysis.lenses in config/station.toml, one file per camera from `cubeqc lens fit`).",
        );
        return;
    }
    egui::Grid::new("lenses").striped(true).show(ui, |ui| {
        for h in ["camera", "file", "fitted", "reprojection", "distortion at the corner", "scale", "map"] {
            ui.label(RichText::new(h).strong());
        }
        ui.end_row();
        for (camera, path, lens) in v.lenses {
            ui.label(camera.to_string());
            ui.label(path.display().to_string());
            match lens {
                Err(e) => {
                    ui.label(RichText::new(e).color(Color32::from_rgb(230, 80, 60)));
                    ui.end_row();
                    continue;
                }
                Ok(l) => {
                    let age = crate::gui::calibration_age_days(&l.fit.fitted_utc)
                        .map(|d| format!(" ({d:.1} days ago)"))
                        .unwrap_or_default();
                    ui.label(format!("{}{age}", l.fit.fitted_utc));
                    ui.label(format!(
                        "{:.3} px rms, worst {:.3} px ({} images)",
                        l.fit.rms_px,
                        l.fit.worst_px,
                        l.fit.images_used.len()
                    ));
                    ui.label(format!("{:.3} %", l.fit.corner_distortion_pct));
                    ui.label(format!("{:.4} µm/px", l.um_per_px));
                    let key = (*camera, l.name.clone());
                    let (tex, max) = s.lens_maps.entry(key).or_insert_with(|| {
                        let (img, max) = lens_map_image(l);
                        (ui.ctx().load_texture(format!("lens{camera}"), img, egui::TextureOptions::LINEAR), max)
                    });
                    ui.add(egui::Image::new(&*tex).fit_to_exact_size(egui::vec2(128.0, 96.0)))
                        .on_hover_text(format!("how far the lens moves the image: 0 (dark) to {max:.1} px (yellow)"));
                }
            }
            ui.end_row();
        }
    });
}

/// Faces per subgroup of the control chart, and subgroups that set its limits.
const SPC_SUBGROUP: usize = 5;

const SPC_BASELINE: usize = 20;

/// A camera's control chart: means of consecutive subgroups of its corrected measurements, centre
/// and limits from the calibration campaign (the first subgroups when the file has no baseline),
/// Western Electric rules flagged. The measurements are read on a `gui-spc` thread.
fn control_chart_ui(ui: &mut egui::Ui, v: &View, s: &mut CalibrationView) {
    s.spc_camera = s.spc_camera.clamp(1, 6);
    if std::mem::take(&mut s.scroll_to_chart) {
        ui.scroll_to_cursor(Some(egui::Align::TOP));
    }
    ui.heading("Control chart");
    ui.horizontal(|ui| {
        for cam in 1..=6 {
            ui.selectable_value(&mut s.spc_camera, cam, format!("camera {cam}"));
        }
        ui.separator();
        for (q, name) in QUANTITIES.iter().enumerate() {
            ui.selectable_value(&mut s.spc_quantity, q, *name);
        }
    });
    if let Some(rx) = &s.spc_loading {
        if let Ok(r) = rx.try_recv() {
            match r {
                Ok(values) => {
                    s.spc_values = values;
                    s.spc_message = None;
                }
                Err(e) => s.spc_message = Some(e),
            }
            s.spc_loading = None;
        }
    }
    let stale = s.spc_loaded.is_none_or(|(t, cam)| cam != s.spc_camera || t.elapsed() > Duration::from_secs(5));
    if stale && s.spc_loading.is_none() {
        let (tx, rx) = mpsc::channel();
        let (path, camera) = (v.db_path.to_path_buf(), s.spc_camera);
        let spawned = std::thread::Builder::new().name("gui-spc".into()).spawn(move || {
            let r = Database::open_read_only(&path)
                .and_then(|db| db.camera_values(camera, 2000))
                .map_err(|e| e.to_string());
            let _ = tx.send(r); // the window may have closed meanwhile
        });
        if spawned.is_ok() {
            s.spc_loading = Some(rx);
        }
        s.spc_loaded = Some((Instant::now(), s.spc_camera));
    }
    let q = s.spc_quantity.min(3);
    let values: Vec<f64> = s.spc_values.iter().map(|m| m[q] * 1000.0).collect();
    let means = crate::spc::subgroup_means(&values, SPC_SUBGROUP);
    // The centre and limits of the calibration campaign when the file in force has them; without,
    // the first subgroups of the data shown stand in.
    let campaign =
        v.calibration.and_then(|(_, c)| c.baseline.iter().find(|b| b.camera == s.spc_camera)).and_then(|b| {
            crate::spc::baseline_limits(b.mean_mm[q] * 1000.0, b.sd_mm[q] * 1000.0, SPC_SUBGROUP)
                .map(|l| (l, b.measurements))
        });
    let needed = if campaign.is_some() { 1 } else { 2 };
    let limits = match campaign {
        Some((l, _)) if !means.is_empty() => Some(l),
        Some(_) => None,
        None => crate::spc::xbar_limits(&values, SPC_SUBGROUP, SPC_BASELINE),
    };
    let Some(limits) = limits else {
        ui.label(format!(
            "camera {}: {} measurements; the chart needs at least {} ({needed} subgroup{} of {})",
            s.spc_camera,
            values.len(),
            needed * SPC_SUBGROUP,
            if needed == 1 { "" } else { "s" },
            SPC_SUBGROUP
        ));
        return;
    };
    let violations = crate::spc::western_electric(&means, limits);
    use egui_plot::{HLine, Line, Plot, PlotPoints, Points};
    Plot::new("spc").height(240.0).legend(egui_plot::Legend::default()).show(ui, |p| {
        p.line(
            Line::new(
                format!("{} mean of {SPC_SUBGROUP} (µm)", QUANTITIES[q]),
                PlotPoints::from_iter(means.iter().enumerate().map(|(i, m)| [i as f64, *m])),
            )
            .color(Color32::from_rgb(90, 170, 255)),
        );
        p.hline(HLine::new("centre", limits.centre).color(Color32::GRAY));
        for (k, name) in [(3.0, "±3σ"), (-3.0, "±3σ")] {
            p.hline(HLine::new(name, limits.centre + k * limits.sigma).color(Color32::from_rgb(220, 80, 60)));
        }
        for k in [-2.0, -1.0, 1.0, 2.0] {
            p.hline(HLine::new("zones (1σ, 2σ)", limits.centre + k * limits.sigma).color(Color32::from_gray(70)));
        }
        if !violations.is_empty() {
            p.points(
                Points::new(
                    "Western Electric rule",
                    PlotPoints::from_iter(violations.iter().map(|w| [w.index as f64, means[w.index]])),
                )
                .radius(4.0)
                .color(Color32::from_rgb(230, 60, 60)),
            );
        }
    });
    let source = match campaign {
        Some((_, n)) => format!("from the calibration campaign ({n} measurements)"),
        None => format!(
            "from the first {} subgroups (the calibration file has no campaign baseline: fit it again)",
            SPC_BASELINE.min(means.len())
        ),
    };
    ui.label(format!(
        "camera {}: {} measurements, {} subgroups; centre {:.1} µm, σ(mean) {:.1} µm {source}",
        s.spc_camera,
        values.len(),
        means.len(),
        limits.centre,
        limits.sigma,
    ));
    if violations.is_empty() {
        ui.label("no Western Electric rule met");
    } else {
        let list: Vec<String> =
            violations.iter().map(|w| format!("subgroup {}: {}", w.index + 1, w.rule.as_str())).collect();
        ui.label(RichText::new(list.join("; ")).color(Color32::from_rgb(230, 150, 40)));
    }
    if let Some(m) = &s.spc_message {
        ui.label(m);
    }
}

const QUANTITIES: [&str; 4] = ["x_hole", "y_hole", "size_x", "size_y"];

/// The value a cell shows: the selected quantity's fit in the selected metric.
fn heat_value(c: &crate::calibration::ConfigCorrection, quantity: usize, metric: HeatMetric) -> f64 {
    let fit = [&c.x_hole, &c.y_hole, &c.size_x, &c.size_y][quantity.min(3)];
    match metric {
        HeatMetric::Slope => (fit.slope - 1.0) * 1e6,
        HeatMetric::Offset => fit.intercept_mm * 1000.0,
        HeatMetric::Residual => fit.residual_um,
    }
}

/// Blue (negative) – white – red (positive), or white – red for a residual.
fn heat_colour(v: f64, scale: f64, diverging: bool) -> Color32 {
    let t = if scale > 0.0 { (v / scale).clamp(-1.0, 1.0) } else { 0.0 };
    let lerp = |a: u8, b: u8, t: f64| (a as f64 + (b as f64 - a as f64) * t).round() as u8;
    if diverging && t < 0.0 {
        let t = -t;
        Color32::from_rgb(lerp(245, 40, t), lerp(245, 90, t), lerp(245, 200, t))
    } else {
        let t = t.abs();
        Color32::from_rgb(lerp(245, 200, t), lerp(245, 40, t), lerp(245, 40, t))
    }
}

/// The 6 × 8 × 4 configurations as a grid: a row per camera, a column per platform and
/// orientation, coloured by the selected fit parameter; hover a cell for its numbers.
/// The campaign's reproducibility: per face, the hole-position sd over configurations before and
/// after correction, as two histograms on one axis.
fn reproducibility_ui(ui: &mut egui::Ui, cal: &crate::calibration::Calibration) {
    ui.heading("Reproducibility over configurations");
    let spreads = &cal.spread_per_face_um;
    if spreads.is_empty() {
        ui.label("This calibration file keeps no per-face spreads (written before they were kept): fit it again to see them.");
        return;
    }
    let hi = spreads.iter().map(|s| s[0].max(s[1])).fold(1.0, f64::max);
    let bins = 30usize;
    let width = hi / bins as f64;
    let bars = |k: usize, name: &str, colour: Color32| {
        let mut counts = vec![0usize; bins];
        for s in spreads {
            counts[((s[k] / width) as usize).min(bins - 1)] += 1;
        }
        let bars: Vec<egui_plot::Bar> = counts
            .iter()
            .enumerate()
            .filter(|(_, &n)| n > 0)
            .map(|(i, &n)| egui_plot::Bar::new((i as f64 + 0.5) * width, n as f64).width(width * 0.9))
            .collect();
        let mean = spreads.iter().map(|s| s[k]).sum::<f64>() / spreads.len() as f64;
        egui_plot::BarChart::new(format!("{name} (mean {mean:.2} µm)"), bars).color(colour)
    };
    ui.label(format!(
        "{} faces of the calibration campaign: hole-position sd over the configurations each was imaged in",
        spreads.len()
    ));
    egui_plot::Plot::new("reproducibility")
        .height(200.0)
        .x_axis_label("sd over configurations (µm)")
        .y_axis_label("faces")
        .legend(egui_plot::Legend::default())
        .allow_drag(false)
        .allow_zoom(false)
        .show(ui, |p| {
            p.bar_chart(bars(0, "before correction", Color32::from_rgb(214, 90, 60)));
            p.bar_chart(bars(1, "after correction", Color32::from_rgb(60, 150, 220)));
        });
}

fn heat_map_ui(ui: &mut egui::Ui, cal: &crate::calibration::Calibration, view: &mut CalibrationView) {
    ui.heading("Configurations");
    ui.horizontal(|ui| {
        for (q, name) in QUANTITIES.iter().enumerate() {
            ui.selectable_value(&mut view.quantity, q, *name);
        }
        ui.separator();
        for (m, name) in [
            (HeatMetric::Slope, "slope − 1 (ppm)"),
            (HeatMetric::Offset, "offset (µm)"),
            (HeatMetric::Residual, "residual (µm)"),
        ] {
            ui.selectable_value(&mut view.metric, m, name);
        }
    });
    let cameras = cal.calibration.cameras.max(1);
    let platforms = cal.calibration.platforms.max(1);
    let values: Vec<f64> = cal.configs.iter().map(|c| heat_value(c, view.quantity, view.metric)).collect();
    let scale = values.iter().map(|v| v.abs()).fold(0.0, f64::max);
    let diverging = view.metric != HeatMetric::Residual;
    let cell = egui::vec2(((ui.available_width() - 90.0) / (platforms * 4) as f32).clamp(8.0, 30.0), 22.0);
    let size = egui::vec2(80.0 + cell.x * (platforms * 4) as f32, 20.0 + cell.y * cameras as f32);
    let (rect, response) = ui.allocate_exact_size(size, egui::Sense::hover());
    let painter = ui.painter_at(rect);
    let origin = rect.min + egui::vec2(80.0, 20.0);
    let text = ui.visuals().text_color();
    for p in 0..platforms {
        painter.text(
            origin + egui::vec2(cell.x * (4 * p) as f32 + 2.0 * cell.x, -10.0),
            egui::Align2::CENTER_CENTER,
            format!("platform {}", p + 1),
            egui::FontId::proportional(11.0),
            text,
        );
    }
    for cam in 0..cameras {
        painter.text(
            rect.min + egui::vec2(4.0, 20.0 + cell.y * (cam as f32 + 0.5)),
            egui::Align2::LEFT_CENTER,
            format!("camera {}", cam + 1),
            egui::FontId::proportional(12.0),
            text,
        );
    }
    for cam in 0..cameras {
        for col in 0..platforms * 4 {
            let r = egui::Rect::from_min_size(
                origin + egui::vec2(cell.x * col as f32, cell.y * cam as f32),
                cell - egui::vec2(1.0, 1.0),
            );
            painter.rect_filled(r, 0.0, Color32::from_gray(90));
        }
    }
    let mut hovered = None;
    for (c, v) in cal.configs.iter().zip(&values) {
        let col = (c.platform.saturating_sub(1)) * 4 + c.orientation as usize;
        let r = egui::Rect::from_min_size(
            origin + egui::vec2(cell.x * col as f32, cell.y * c.camera.saturating_sub(1) as f32),
            cell - egui::vec2(1.0, 1.0),
        );
        painter.rect_filled(r, 0.0, heat_colour(*v, scale, diverging));
        if response.hover_pos().is_some_and(|p| r.contains(p)) {
            hovered = Some((c, *v));
        }
    }
    let unit = match view.metric {
        HeatMetric::Slope => "ppm",
        _ => "µm",
    };
    ui.label(format!(
        "{} configurations; colour scale ±{scale:.2} {unit}{}",
        cal.configs.len(),
        if cal.problems.is_empty() { String::new() } else { format!(", {} not kept (grey)", cal.problems.len()) }
    ));
    if let Some((c, v)) = hovered {
        let fit = [&c.x_hole, &c.y_hole, &c.size_x, &c.size_y][view.quantity.min(3)];
        response.on_hover_text(format!(
            "camera {}, platform {}, orientation {}: {} {v:.2} {unit}\nslope {:.6} ± {:.6}, offset {:.2} ± {:.2} µm, residual {:.2} µm, {} points",
            c.camera,
            c.platform,
            c.orientation,
            QUANTITIES[view.quantity.min(3)],
            fit.slope,
            fit.slope_err,
            fit.intercept_mm * 1000.0,
            fit.intercept_err_mm * 1000.0,
            fit.residual_um,
            fit.points
        ));
    }
}

fn read_drift(path: &std::path::Path) -> Result<Vec<[f64; 4]>, String> {
    let mut r = csv::Reader::from_path(path).map_err(|e| e.to_string())?;
    let mut out = Vec::new();
    for rec in r.records() {
        let rec = rec.map_err(|e| e.to_string())?;
        let v = |i: usize| rec.get(i).and_then(|s| s.parse::<f64>().ok()).unwrap_or(f64::NAN);
        out.push([v(3), v(4), v(5), v(6)]);
    }
    Ok(out)
}
