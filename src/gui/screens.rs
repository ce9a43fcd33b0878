//! The other screens: the shift lead's reinspection queue, run history with CSV export, the
//! calibration in use with its heat map and drift chart, settings (the criteria as a form) with a
//! batch runner, the audit trail; and the screenshot tour.

use super::db_worker::{Answer, DbWorker, Query};
use super::{colour_image, image_options, verdict_colour, CubeqcApp, Screen, UiCommand};
use crate::analysis::FaceMeasurement;
use crate::classify::Verdict;
use crate::station::db::{Database, QueueRow, RunRow, StoredFace};
use crate::station::Decision;
use egui::{Color32, RichText};
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// A stored face image loaded (and measured again for its overlay) off the UI thread.
pub struct LoadedImage {
    pub camera: usize,
    pub preview: Option<crate::frame::Preview>,
    pub measurement: Option<FaceMeasurement>,
    pub error: Option<String>,
}

#[derive(Default)]
pub struct ReviewState {
    pub filter: String,
    pub rows: Vec<QueueRow>,
    pub selected: Option<String>,
    pub faces: Vec<StoredFace>,
    /// The cube whose faces `faces` holds (the worker's answer for the selection has arrived).
    pub faces_of: Option<String>,
    pub images: Vec<(LoadedImage, Option<egui::TextureHandle>)>,
    pub note: String,
    pub message: Option<String>,
    loaded: Option<Instant>,
    loading: Option<mpsc::Receiver<LoadedImage>>,
    /// A decision being written on the `gui-decision` thread.
    recording: Option<mpsc::Receiver<Result<String, String>>>,
    /// The selected cube's decisions (utc, user, decision, note), read when it is selected and
    /// after a decision is written.
    pub decisions: Vec<(String, String, Decision, String)>,
    /// The selected cube's second looks.
    pub second_looks: Vec<crate::station::db::SecondLook>,
    /// Cubes waiting in the second-pass queue.
    pub second_pass_waiting: usize,
    second_pass: Option<mpsc::Receiver<Result<String, String>>>,
}

/// The audit trail as last read, with the verdict of its hash chain.
#[derive(Default)]
pub struct AuditState {
    pub rows: Vec<crate::station::access::AuditRow>,
    pub verdict: Option<Result<String, String>>,
    loading: Option<mpsc::Receiver<Result<Vec<crate::station::access::AuditRow>, String>>>,
    loaded: Option<Instant>,
}

#[derive(Default)]
pub struct HistoryState {
    pub runs: Vec<RunRow>,
    pub export_path: String,
    pub message: Option<String>,
    loaded: Option<Instant>,
}

/// The database for the screens' views: read-only, whoever writes it.
/// Applies an answer of the database worker to the screen that asked.
pub fn apply_answer(app: &mut CubeqcApp, answer: Answer) {
    match answer {
        Answer::ReviewQueue(Ok((rows, waiting, looks))) => {
            app.review.rows = rows;
            app.review.second_pass_waiting = waiting;
            app.review.second_looks = looks;
        }
        Answer::ReviewQueue(Err(e)) => app.review.message = Some(e),
        Answer::Cube { label, result } => {
            if app.review.selected.as_deref() != Some(label.as_str()) {
                return; // another cube was selected meanwhile
            }
            match result {
                Ok((faces, decisions)) => {
                    let first = app.review.faces_of.as_deref() != Some(label.as_str());
                    app.review.decisions = decisions;
                    if first {
                        app.review.faces = faces;
                        app.review.faces_of = Some(label);
                        let analysis_file = app.cfg.analysis.analysis.clone();
                        app.review.load_images(analysis_file);
                    }
                }
                Err(e) => app.review.message = Some(e),
            }
        }
        Answer::Runs(Ok(runs)) => app.history.runs = runs,
        Answer::Runs(Err(e)) => app.history.message = Some(e),
        Answer::Exported(m) => app.history.message = Some(m),
    }
}

/// The second-pass queue's size and the button that measures it from the stored images (leads),
/// on a `gui-second-pass` thread.
fn second_pass_ui(app: &mut CubeqcApp, ui: &mut egui::Ui) {
    if let Some(rx) = &app.review.second_pass {
        if let Ok(r) = rx.try_recv() {
            app.review.message = Some(r.unwrap_or_else(|e| e));
            app.review.second_pass = None;
            app.review.loaded = None; // read the queue again
        }
    }
    let waiting = app.review.second_pass_waiting;
    let busy = app.review.second_pass.is_some();
    let button = egui::Button::new(format!("Measure the second-pass queue ({waiting})"));
    if ui
        .add_enabled(waiting > 0 && !busy, button)
        .on_hover_text("Measures the stored images of the cubes sent to re-measure again")
        .clicked()
    {
        if let Some(why) = app.session.refuse(crate::station::record::Role::Lead, "The second pass") {
            app.review.message = Some(why);
            return;
        }
        let (tx, rx) = mpsc::channel();
        let (path, analysis_file, criteria) =
            (app.db_path.clone(), app.cfg.analysis.analysis.clone(), app.criteria.clone());
        let calibration = app.calibration.as_ref().map(|(_, c)| c.clone());
        let spawned = std::thread::Builder::new().name("gui-second-pass".into()).spawn(move || {
            let analysis = analysis_config(&analysis_file);
            let r = Database::open(&path)
                .and_then(|db| {
                    crate::station::second_pass::measure_queue(&db, &analysis, &criteria, calibration.as_ref())
                })
                .map(|report| report.line())
                .map_err(|e| e.to_string());
            let _ = tx.send(r); // the window may have closed meanwhile
        });
        if spawned.is_ok() {
            app.review.second_pass = Some(rx);
        }
    }
    if busy {
        ui.spinner();
    }
}

/// A waiting cube put back on the station: the next trigger loads and measures it as a second
/// pass (the station answers with its status; the Live screen shows what is armed).
fn second_pass_load_ui(app: &mut CubeqcApp, ui: &mut egui::Ui, label: &str) {
    let armed = app.link.second_pass_next.as_deref() == Some(label);
    ui.horizontal(|ui| {
        if armed {
            ui.label(RichText::new(format!("the next trigger loads {label} again")).strong());
            if ui.button("Cancel").clicked() {
                app.push(super::UiCommand::Station(crate::station::Command::SecondPassNext { label: None }));
            }
        } else if ui
            .button("Load on the station")
            .on_hover_text("Put the cube on the load platform: the next trigger measures it again, as a second pass")
            .clicked()
        {
            let label = Some(label.to_string());
            app.push(super::UiCommand::Station(crate::station::Command::SecondPassNext { label }));
        }
    });
}

/// Writes a decision (and its audit row) on the `gui-decision` thread; the answer comes by channel.
fn record_decision_in_background(
    app: &mut CubeqcApp,
    label: &str,
    decision: Decision,
) -> Option<mpsc::Receiver<Result<String, String>>> {
    if let Some(owner) = &app.read_only {
        app.review.message = Some(format!("read-only: the database is in use by {owner}; record decisions there"));
        return None;
    }
    let (tx, rx) = mpsc::channel();
    let (path, who, label, note) =
        (app.db_path.clone(), app.session.actor.clone(), label.to_string(), app.review.note.clone());
    let spawned = std::thread::Builder::new().name("gui-decision".into()).spawn(move || {
        let r = Database::open(&path)
            .and_then(|mut db| db.record_decision_by(&who, &label, decision, &note))
            .map(|()| format!("{label}: {decision} recorded by {}", who.name))
            .map_err(|e| e.to_string());
        let _ = tx.send(r); // the window may have closed meanwhile
    });
    match spawned {
        Ok(_) => Some(rx),
        Err(e) => {
            app.review.message = Some(format!("decision thread did not start: {e}"));
            None
        }
    }
}

/// The audit trail (leads and admins): its rows and whether its hash chain holds, read on the
/// `gui-audit-view` thread when the screen opens and on Refresh.
pub fn audit_ui(app: &mut CubeqcApp, ui: &mut egui::Ui) {
    egui::CentralPanel::default_margins().show(ui, |ui| {
        ui.heading("Audit trail");
        if let Some(why) = app.session.refuse(crate::station::record::Role::Lead, "The audit trail") {
            ui.label(why);
            return;
        }
        if let Some(rx) = &app.audit.loading {
            if let Ok(r) = rx.try_recv() {
                match r {
                    Ok(rows) => {
                        app.audit.verdict = Some(match crate::station::access::verify_chain(&rows) {
                            Ok((n, head)) => Ok(format!("intact: {n} rows, head {}", &head[..16])),
                            Err(b) => Err(b.to_string()),
                        });
                        app.audit.rows = rows;
                    }
                    Err(e) => app.audit.verdict = Some(Err(e)),
                }
                app.audit.loading = None;
            }
        }
        let stale = app.audit.loaded.is_none_or(|t| t.elapsed() > Duration::from_secs(5));
        if (ui.button("Refresh").clicked() || stale) && app.audit.loading.is_none() {
            let (tx, rx) = mpsc::channel();
            let path = app.db_path.clone();
            let spawned = std::thread::Builder::new().name("gui-audit-view".into()).spawn(move || {
                let r = Database::open_read_only(&path).and_then(|db| db.audit_rows()).map_err(|e| e.to_string());
                let _ = tx.send(r); // the window may have closed meanwhile
            });
            if spawned.is_ok() {
                app.audit.loading = Some(rx);
            }
            app.audit.loaded = Some(Instant::now());
        }
        match &app.audit.verdict {
            Some(Ok(t)) => {
                ui.label(RichText::new(format!("hash chain {t}")).color(egui::Color32::from_rgb(90, 170, 100)))
            }
            Some(Err(e)) => ui.label(RichText::new(e).strong().color(egui::Color32::from_rgb(220, 80, 60))),
            None => ui.label("reading…"),
        };
        egui::ScrollArea::vertical().show(ui, |ui| {
            egui::Grid::new("audit_rows").striped(true).show(ui, |ui| {
                for h in ["#", "time (UTC)", "user", "role", "action", "object", "before", "after"] {
                    ui.label(RichText::new(h).strong());
                }
                ui.end_row();
                for r in app.audit.rows.iter().rev().take(500) {
                    for v in [&r.id.to_string(), &r.utc, &r.user, &r.role, &r.action, &r.object, &r.before, &r.after] {
                        ui.label(v.as_str());
                    }
                    ui.end_row();
                }
            });
        });
    });
}

impl ReviewState {
    /// Asks for the queue again (the answer replaces the rows when it arrives).
    pub fn refresh(&mut self, db: &mut DbWorker) {
        self.loaded = Some(Instant::now());
        db.ask(Query::ReviewQueue { filter: self.filter.clone(), selected: self.selected.clone() });
    }

    /// Selects a cube: its stored faces and decisions come from the database worker, then its images
    /// (with overlays measured again) load in the background.
    pub fn select(&mut self, label: &str, db: &mut DbWorker) {
        self.selected = Some(label.to_string());
        self.faces_of = None;
        self.faces.clear();
        self.decisions.clear();
        self.images.clear();
        self.loading = None;
        db.ask(Query::Cube { label: label.to_string() });
        self.refresh(db);
    }

    /// Starts loading the images of the faces read for the selected cube.
    fn load_images(&mut self, analysis_file: PathBuf) {
        self.images.clear();
        let (tx, rx) = mpsc::channel();
        let jobs: Vec<(usize, Option<String>)> = self.faces.iter().map(|f| (f.camera, f.image.clone())).collect();
        let spawned = std::thread::Builder::new().name("review-loader".into()).spawn(move || {
            let analysis = analysis_config(&analysis_file);
            for (camera, image) in jobs {
                let loaded = match image {
                    None => LoadedImage {
                        camera,
                        preview: None,
                        measurement: None,
                        error: Some(
                            "no image stored (acceptable cubes are not archived unless storage.save_all_images)".into(),
                        ),
                    },
                    Some(p) => match crate::codec::read_gray(std::path::Path::new(&p)) {
                        Ok(frame) => LoadedImage {
                            camera,
                            preview: Some(frame.preview(640)),
                            measurement: crate::analysis::analyze_face(&frame, &analysis).ok(),
                            error: None,
                        },
                        Err(e) => LoadedImage { camera, preview: None, measurement: None, error: Some(e.to_string()) },
                    },
                };
                if tx.send(loaded).is_err() {
                    break;
                }
            }
        });
        if spawned.is_ok() {
            self.loading = Some(rx);
        }
    }

    fn poll(&mut self, ctx: &egui::Context) {
        let Some(rx) = &self.loading else { return };
        while let Ok(img) = rx.try_recv() {
            let tex = img
                .preview
                .as_ref()
                .map(|p| ctx.load_texture(format!("review{}", img.camera), colour_image(p), image_options()));
            self.images.push((img, tex));
        }
    }

    pub fn images_done(&self) -> bool {
        self.images.len() >= self.faces.len()
    }
}

/// The analysis parameters of the station's file (read on the worker thread that needs them).
pub(super) fn analysis_config(file: &std::path::Path) -> crate::analysis::AnalysisConfig {
    crate::config::load_or_default(file, crate::analysis::AnalysisConfig::load).unwrap_or_default()
}

pub fn reinspection_ui(app: &mut CubeqcApp, ui: &mut egui::Ui) {
    if app.review.loaded.is_none_or(|t| t.elapsed() > Duration::from_secs(3)) {
        app.review.refresh(&mut app.db);
    }
    app.review.poll(ui.ctx());
    egui::Panel::left("queue").default_size(460.0).show(ui, |ui| {
        ui.heading("Reinspection queue");
        ui.horizontal(|ui| {
            ui.label("filter by reason:");
            if ui.text_edit_singleline(&mut app.review.filter).changed() {
                app.review.refresh(&mut app.db);
            }
        });
        ui.label(format!("{} cubes", app.review.rows.len()));
        second_pass_ui(app, ui);
        egui::ScrollArea::vertical().show(ui, |ui| {
            let rows = app.review.rows.clone();
            for r in rows {
                let text = format!(
                    "{}  {}  {}{}",
                    r.label,
                    r.verdict.map(|v| v.as_str()).unwrap_or(r.state.as_str()),
                    if r.reasons.is_empty() { r.note.clone().unwrap_or_default() } else { r.reasons.clone() },
                    r.decision.as_ref().map(|d| format!("  [{d}]")).unwrap_or_default()
                );
                let selected = app.review.selected.as_deref() == Some(r.label.as_str());
                if ui.selectable_label(selected, RichText::new(text).monospace()).clicked() {
                    app.review.select(&r.label, &mut app.db);
                }
            }
        });
    });
    egui::CentralPanel::default_margins().show(ui, |ui| {
        let Some(label) = app.review.selected.clone() else {
            ui.label("Select a cube to see its six stored faces and record a decision.");
            return;
        };
        ui.heading(format!("Cube {label}"));
        egui::ScrollArea::vertical().show(ui, |ui| {
            let w = ((ui.available_width() - 32.0) / 3.0).max(120.0);
            // Two rows of three (point 1's cameras above point 2's), in a grid so that both rows
            // keep their place while the images arrive.
            egui::Grid::new("review_images").num_columns(3).spacing([8.0, 8.0]).show(ui, |ui| {
                for (k, (img, tex)) in app.review.images.iter().enumerate() {
                    if k > 0 && k % 3 == 0 {
                        ui.end_row();
                    }
                    ui.vertical(|ui| {
                        ui.label(format!("camera {}", img.camera));
                        match (tex, &img.preview) {
                            (Some(t), Some(p)) => {
                                let size = egui::vec2(w, w * 0.75);
                                let (rect, _) = ui.allocate_exact_size(size, egui::Sense::hover());
                                let painter = ui.painter_at(rect);
                                let frame_size = [(p.width * p.step) as f32, (p.height * p.step) as f32];
                                let region = super::view_region(frame_size[0], frame_size[1], size, app.prefs.zoom);
                                let f = super::paint_region(&painter, t, rect, frame_size, region);
                                let scale = rect.width() / region[2].max(1.0);
                                if let Some(m) = &img.measurement {
                                    for s in &m.overlay.edge_lines {
                                        painter.line_segment(
                                            [f(s.a), f(s.b)],
                                            egui::Stroke::new(1.5, Color32::from_rgb(60, 255, 60)),
                                        );
                                    }
                                    if let Some(c) = &m.overlay.hole_circle {
                                        painter.circle_stroke(
                                            f(c.centre),
                                            c.r as f32 * scale,
                                            egui::Stroke::new(1.5, Color32::YELLOW),
                                        );
                                    }
                                    for r in &m.overlay.protrusions {
                                        let pts: Vec<egui::Pos2> = r.iter().map(|q| f(*q)).collect();
                                        painter
                                            .add(egui::Shape::closed_line(pts, egui::Stroke::new(1.5, Color32::RED)));
                                    }
                                }
                            }
                            _ => {
                                ui.label(RichText::new(img.error.clone().unwrap_or_default()).weak());
                            }
                        }
                    });
                }
                if !app.review.images_done() {
                    ui.spinner();
                }
                ui.end_row();
            });
            ui.separator();
            egui::Grid::new("stored_faces").striped(true).show(ui, |ui| {
                for h in [
                    "camera",
                    "face",
                    "platform",
                    "status",
                    "x_hole",
                    "y_hole",
                    "size_x",
                    "size_y",
                    "raw x_hole",
                    "raw y_hole",
                    "P_bump",
                    "hole Ø",
                ] {
                    ui.label(RichText::new(h).strong());
                }
                ui.end_row();
                for f in &app.review.faces {
                    ui.label(f.camera.to_string());
                    ui.label(f.face.to_string());
                    ui.label(f.platform.to_string());
                    ui.label(if f.status == "ok" {
                        f.status.clone()
                    } else {
                        format!("{}: {}", f.status, f.reason.clone().unwrap_or_default())
                    });
                    for i in 0..4 {
                        ui.label(f.values_mm.map(|v| format!("{:.4}", v[i])).unwrap_or_default());
                    }
                    for i in 0..2 {
                        ui.label(f.raw_mm.map(|v| format!("{:.4}", v[i])).unwrap_or_default());
                    }
                    ui.label(f.p_bump.map(|v| format!("{v:.2}")).unwrap_or_default());
                    ui.label(f.hole_d_mm.map(|v| format!("{v:.3}")).unwrap_or_default());
                    ui.end_row();
                }
            });
            ui.separator();
            ui.horizontal(|ui| {
                ui.label(format!("decision by {} ({})", app.session.actor.name, app.session.actor.role));
                ui.label("note:");
                ui.text_edit_singleline(&mut app.review.note);
            });
            if let Some(rx) = &app.review.recording {
                if let Ok(r) = rx.try_recv() {
                    app.review.message = Some(r.unwrap_or_else(|e| e));
                    app.review.recording = None;
                    // The queue and the cube's decisions as they are now, read on the worker.
                    app.review.refresh(&mut app.db);
                    app.db.ask(Query::Cube { label: label.clone() });
                }
            }
            ui.horizontal(|ui| {
                for (decision, text) in
                    [(Decision::Remeasure, "Re-measure"), (Decision::Accept, "Accept"), (Decision::Reject, "Reject")]
                {
                    let busy = app.review.recording.is_some();
                    if ui.add_enabled(!busy, egui::Button::new(RichText::new(text).size(16.0))).clicked() {
                        if let Some(why) = app.session.refuse(crate::station::record::Role::Lead, text) {
                            app.review.message = Some(why);
                            continue;
                        }
                        app.review.recording = record_decision_in_background(app, &label, decision);
                        app.review.note.clear();
                    }
                }
            });
            if let Some(m) = &app.review.message {
                ui.label(m);
            }
            for (utc, user, decision, note) in &app.review.decisions {
                ui.label(RichText::new(format!("{utc}  {user}: {decision}  {note}")).monospace());
            }
            let mut waiting = false;
            for look in &app.review.second_looks {
                let (queued, by) = (&look.queued_utc, &look.queued_by);
                let text = match (&look.measured_utc, look.verdict) {
                    (Some(t), Some(v)) => format!(
                        "second look {t} (asked by {by} {queued}){}: {v}{}",
                        look.measured_as.as_deref().map(|l| format!(" on the station as {l}")).unwrap_or_default(),
                        look.reasons.as_deref().filter(|r| !r.is_empty()).map(|r| format!(": {r}")).unwrap_or_default()
                    ),
                    _ => {
                        waiting = true;
                        format!("in the second-pass queue since {queued} (asked by {by})")
                    }
                };
                ui.label(RichText::new(text).monospace());
            }
            if waiting {
                second_pass_load_ui(app, ui, &label);
            }
        });
    });
}

pub fn history_ui(app: &mut CubeqcApp, ui: &mut egui::Ui) {
    if app.history.loaded.is_none_or(|t| t.elapsed() > Duration::from_secs(3)) {
        app.history.loaded = Some(Instant::now());
        app.db.ask(Query::Runs);
    }
    egui::CentralPanel::default_margins().show(ui, |ui| {
        ui.heading("Runs");
        ui.horizontal(|ui| {
            ui.label("export folder:");
            if app.history.export_path.is_empty() {
                app.history.export_path = "out".into();
            }
            ui.text_edit_singleline(&mut app.history.export_path);
        });
        egui::Grid::new("runs").striped(true).show(ui, |ui| {
            for h in [
                "run",
                "started",
                "ended",
                "status",
                "mode",
                "cubes",
                "acceptable",
                "reinspect",
                "defective",
                "unaccounted",
                "",
            ] {
                ui.label(RichText::new(h).strong());
            }
            ui.end_row();
            for r in app.history.runs.clone() {
                ui.label(r.id.to_string());
                ui.label(&r.started_utc);
                ui.label(r.ended_utc.clone().unwrap_or_default());
                ui.label(r.status.as_str());
                ui.label(&r.mode);
                ui.label(r.counts.cubes.to_string());
                ui.label(RichText::new(r.counts.acceptable.to_string()).color(verdict_colour(Verdict::Acceptable)));
                ui.label(RichText::new(r.counts.reinspect.to_string()).color(verdict_colour(Verdict::Reinspect)));
                ui.label(RichText::new(r.counts.defective.to_string()).color(verdict_colour(Verdict::Defective)));
                ui.label(r.counts.unaccounted.to_string());
                ui.horizontal(|ui| {
                    if ui.button("Export CSV…").clicked() {
                        let picked = rfd::FileDialog::new().set_file_name(format!("run-{}.csv", r.id)).save_file();
                        if let Some(path) = picked {
                            app.db.ask(Query::ExportRun { run: r.id, path });
                            app.history.message = Some(format!("exporting run {}…", r.id));
                        } else {
                            app.history.message =
                                Some("no file chosen (without a file dialog use Export to folder)".into());
                        }
                    }
                    if ui.button("Export to folder").clicked() {
                        let path = PathBuf::from(&app.history.export_path).join(format!("run-{}.csv", r.id));
                        app.db.ask(Query::ExportRun { run: r.id, path });
                        app.history.message = Some(format!("exporting run {}…", r.id));
                    }
                });
                ui.end_row();
            }
        });
        if let Some(m) = &app.history.message {
            ui.label(m);
        }
    });
}

pub fn calibration_ui(app: &mut CubeqcApp, ui: &mut egui::Ui) {
    egui::CentralPanel::default_margins().show(ui, |ui| {
        egui::ScrollArea::vertical().show(ui, |ui| calibration_contents_ui(app, ui));
    });
}

fn calibration_contents_ui(app: &mut CubeqcApp, ui: &mut egui::Ui) {
    {
        ui.heading("Calibration");
        match &app.calibration {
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
                                super::calibration_age_days(&i.created)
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
        if let Some((_, c)) = &app.calibration {
            ui.separator();
            heat_map_ui(ui, c, &mut app.cal_view);
            ui.separator();
            reproducibility_ui(ui, c);
        }
        ui.separator();
        control_chart_ui(app, ui);
        ui.separator();
        ui.heading("Reference-cube drift checks");
        let log = std::path::Path::new("calibration/drift.csv");
        // Read on a `gui-drift` thread when the screen opens and every 5 s after.
        let v = &mut app.cal_view;
        if let Some(rx) = &v.drift_loading {
            if let Ok(r) = rx.try_recv() {
                v.drift = Some(r);
                v.drift_loading = None;
            }
        }
        if v.drift_loaded.is_none_or(|t| t.elapsed() > Duration::from_secs(5)) && v.drift_loading.is_none() {
            let (tx, rx) = mpsc::channel();
            let path = log.to_path_buf();
            let spawned = std::thread::Builder::new().name("gui-drift".into()).spawn(move || {
                let _ = tx.send(read_drift(&path)); // the window may have closed meanwhile
            });
            if spawned.is_ok() {
                v.drift_loading = Some(rx);
            }
            v.drift_loaded = Some(Instant::now());
        }
        match app.cal_view.drift.as_ref().unwrap_or(&Ok(Vec::new())) {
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
}

/// Faces per subgroup of the control chart, and subgroups that set its limits.
const SPC_SUBGROUP: usize = 5;
const SPC_BASELINE: usize = 20;

/// A camera's control chart: means of consecutive subgroups of its corrected measurements, centre
/// and limits from the calibration campaign (the first subgroups when the file has no baseline),
/// Western Electric rules flagged. The measurements are read on a `gui-spc` thread.
fn control_chart_ui(app: &mut CubeqcApp, ui: &mut egui::Ui) {
    let v = &mut app.cal_view;
    v.spc_camera = v.spc_camera.clamp(1, 6);
    if std::mem::take(&mut v.scroll_to_chart) {
        ui.scroll_to_cursor(Some(egui::Align::TOP));
    }
    ui.heading("Control chart");
    ui.horizontal(|ui| {
        for cam in 1..=6 {
            ui.selectable_value(&mut v.spc_camera, cam, format!("camera {cam}"));
        }
        ui.separator();
        for (q, name) in QUANTITIES.iter().enumerate() {
            ui.selectable_value(&mut v.spc_quantity, q, *name);
        }
    });
    if let Some(rx) = &v.spc_loading {
        if let Ok(r) = rx.try_recv() {
            match r {
                Ok(values) => {
                    v.spc_values = values;
                    v.spc_message = None;
                }
                Err(e) => v.spc_message = Some(e),
            }
            v.spc_loading = None;
        }
    }
    let stale = v.spc_loaded.is_none_or(|(t, cam)| cam != v.spc_camera || t.elapsed() > Duration::from_secs(5));
    if stale && v.spc_loading.is_none() {
        let (tx, rx) = mpsc::channel();
        let (path, camera) = (app.db_path.clone(), v.spc_camera);
        let spawned = std::thread::Builder::new().name("gui-spc".into()).spawn(move || {
            let r = Database::open_read_only(&path)
                .and_then(|db| db.camera_values(camera, 2000))
                .map_err(|e| e.to_string());
            let _ = tx.send(r); // the window may have closed meanwhile
        });
        if spawned.is_ok() {
            v.spc_loading = Some(rx);
        }
        v.spc_loaded = Some((Instant::now(), v.spc_camera));
    }
    let q = v.spc_quantity.min(3);
    let values: Vec<f64> = v.spc_values.iter().map(|m| m[q] * 1000.0).collect();
    let means = crate::spc::subgroup_means(&values, SPC_SUBGROUP);
    // The centre and limits of the calibration campaign when the file in force has them; without,
    // the first subgroups of the data shown stand in.
    let campaign =
        app.calibration.as_ref().and_then(|(_, c)| c.baseline.iter().find(|b| b.camera == v.spc_camera)).and_then(
            |b| {
                crate::spc::baseline_limits(b.mean_mm[q] * 1000.0, b.sd_mm[q] * 1000.0, SPC_SUBGROUP)
                    .map(|l| (l, b.measurements))
            },
        );
    let needed = if campaign.is_some() { 1 } else { 2 };
    let limits = match campaign {
        Some((l, _)) if !means.is_empty() => Some(l),
        Some(_) => None,
        None => crate::spc::xbar_limits(&values, SPC_SUBGROUP, SPC_BASELINE),
    };
    let Some(limits) = limits else {
        ui.label(format!(
            "camera {}: {} measurements; the chart needs at least {} ({needed} subgroup{} of {})",
            v.spc_camera,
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
        v.spc_camera,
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
    if let Some(m) = &v.spc_message {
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

/// Cubes the screenshot tour runs before it photographs the screens.
pub const TOUR_CUBES: usize = 40;

/// The screenshot tour: runs the simulated station, then saves each screen as PNG and closes.
pub struct Tour {
    dir: PathBuf,
    step: usize,
    wait_until: Option<Instant>,
    started: Instant,
    pending: Arc<AtomicUsize>,
    /// On the reinspection screen: a cube is to be selected once the queue has been read.
    select_pending: bool,
    /// The demonstration admin being signed in.
    admin: Option<mpsc::Receiver<Result<crate::station::access::Actor, String>>>,
}

const TOUR_SCREENS: [(Screen, &str); 7] = [
    (Screen::Live, "live"),
    (Screen::Reinspection, "reinspection"),
    (Screen::History, "history"),
    (Screen::Calibration, "calibration"),
    (Screen::Calibration, "spc"),
    (Screen::Settings, "settings"),
    (Screen::Audit, "audit"),
];

/// For the settings and audit screenshots: a demonstration admin is added and signs in (with a
/// real password check) and records a decision, on the `gui-tour` thread, so that the trail shows
/// what a shift leaves in it; the criteria and station forms are opened with one value changed
/// each (not saved). Runs once, in the screenshot tour only.
fn tour_admin(app: &mut CubeqcApp) -> mpsc::Receiver<Result<crate::station::access::Actor, String>> {
    use crate::config::{to_value, value_at_mut, Seg};
    use crate::station::access::{hash_password, Actor};
    let key = |a: &str, b: &str| [Seg::Key(a.into()), Seg::Key(b.into())];
    if let Ok(mut v) = to_value(&app.criteria) {
        if let Some(x) = value_at_mut(&mut v, &key("hole", "reinspect_mm")) {
            *x = toml::Value::Float(0.18);
        }
        app.settings.criteria.draft = Some(v);
    }
    if let Ok(mut v) = to_value(&app.cfg) {
        if let Some(x) = value_at_mut(&mut v, &key("valve", "acceptable_deg")) {
            *x = toml::Value::Integer(32);
        }
        if let Some(x) = value_at_mut(&mut v, &key("board", "port")) {
            *x = toml::Value::String("/dev/serial/by-id/usb-Arduino_Uno-if00".into());
        }
        app.settings.station.draft = Some(v);
    }
    let (path, first) = (app.db_path.clone(), app.review.rows.first().map(|r| r.label.clone()));
    let (tx, rx) = mpsc::channel();
    let spawned = std::thread::Builder::new().name("gui-tour".into()).spawn(move || {
        let r = (|| -> Result<Actor, String> {
            let mut db = Database::open(&path).map_err(|e| e.to_string())?;
            let password = "screenshot-admin-pw";
            let phc = hash_password(password).map_err(|e| e.to_string())?;
            db.add_user(&Actor::command_line(), "admin1", crate::station::record::Role::Admin, &phc)
                .map_err(|e| e.to_string())?;
            let admin = db.sign_in("admin1", password).map_err(|e| e.to_string())?.map_err(|e| e.to_string())?;
            if let Some(first) = first {
                db.record_decision_by(&admin, &first, Decision::Accept, "chip at an edge, within the cuts")
                    .map_err(|e| e.to_string())?;
            }
            Ok(admin)
        })();
        let _ = tx.send(r); // the tour may have ended meanwhile
    });
    if let Err(e) = spawned {
        eprintln!("settings and audit screenshots without a signed-in admin: {e}");
    }
    rx
}

impl Tour {
    pub fn new(dir: PathBuf) -> Self {
        Self {
            dir,
            step: 0,
            wait_until: None,
            started: Instant::now(),
            pending: Arc::new(AtomicUsize::new(0)),
            select_pending: false,
            admin: None,
        }
    }

    pub fn step(&mut self, app: &mut CubeqcApp, ctx: &egui::Context) {
        ctx.request_repaint();
        // Phase 1: let the station sort a few cubes (or give up waiting after two minutes).
        if self.step == 0 {
            // Enough cubes, and one in the reinspection box to show with its six faces.
            let enough = app.link.counts.cubes >= 30 && app.link.counts.reinspect >= 1;
            if !enough && self.started.elapsed() < Duration::from_secs(120) {
                return;
            }
            app.prefs.auto_trigger = false;
            app.prefs.magnifier = false;
            self.step = 1;
        }
        // Let the cycle in progress finish, so that every view shows its analysis.
        if self.step == 1
            && self.wait_until.is_none()
            && !app.link.ready()
            && self.started.elapsed() < Duration::from_secs(150)
        {
            return;
        }
        let k = self.step - 1;
        if k >= TOUR_SCREENS.len() {
            if self.pending.load(Ordering::SeqCst) == 0 {
                ctx.send_viewport_cmd(egui::ViewportCommand::Close);
            }
            return;
        }
        let (screen, name) = TOUR_SCREENS[k];
        if self.select_pending && !app.review.rows.is_empty() {
            // A cube with its six faces in the reinspection box, else the first of the queue.
            self.select_pending = false;
            let six_faces = app.review.rows.iter().find(|r| r.verdict == Some(crate::classify::Verdict::Reinspect));
            if let Some(first) = six_faces.or(app.review.rows.first()).map(|r| r.label.clone()) {
                app.review.select(&first, &mut app.db);
            }
        }
        if let Some(rx) = &self.admin {
            match rx.try_recv() {
                Ok(r) => {
                    match r {
                        Ok(admin) => app.session.actor = admin,
                        Err(e) => eprintln!("settings and audit screenshots without a signed-in admin: {e}"),
                    }
                    self.admin = None;
                }
                Err(mpsc::TryRecvError::Disconnected) => self.admin = None,
                Err(mpsc::TryRecvError::Empty) => {}
            }
        }
        match self.wait_until {
            None => {
                app.push(UiCommand::Show(screen));
                if screen == Screen::Settings {
                    self.admin = Some(tour_admin(app));
                }
                if name == "spc" {
                    app.cal_view.scroll_to_chart = true;
                }
                if screen == Screen::Reinspection {
                    self.select_pending = true;
                    app.review.refresh(&mut app.db);
                }
                self.wait_until = Some(
                    Instant::now() + Duration::from_millis(if screen == Screen::Reinspection { 40_000 } else { 800 }),
                );
            }
            Some(t)
                if (Instant::now() >= t && self.admin.is_none())
                    || (screen == Screen::Reinspection && app.review.images_done() && !app.review.faces.is_empty()) =>
            {
                let path = self.dir.join(format!("{name}.png"));
                let pending = self.pending.clone();
                pending.fetch_add(1, Ordering::SeqCst);
                ctx.request_screenshot(move |img| {
                    let rgba: Vec<u8> = img.pixels.iter().flat_map(|c| c.to_array()).collect();
                    match image::RgbaImage::from_raw(img.size[0] as u32, img.size[1] as u32, rgba) {
                        Some(buf) => match buf.save(&path) {
                            Ok(()) => eprintln!("wrote {}", path.display()),
                            Err(e) => eprintln!("cannot write {}: {e}", path.display()),
                        },
                        None => eprintln!("screenshot of unexpected size"),
                    }
                    pending.fetch_sub(1, Ordering::SeqCst);
                });
                self.wait_until = None;
                self.step += 1;
            }
            Some(_) => {}
        }
    }
}

/// The fleet: every station's counts, throughput and reject rate, and the inventory per category,
/// from the `fleet-view` thread's last look at the central database.
pub fn fleet_ui(app: &mut CubeqcApp, ui: &mut egui::Ui) {
    egui::CentralPanel::default_margins().show(ui, |ui| {
        ui.heading("Fleet");
        let Some(watch) = &app.fleet else {
            ui.label("No central database is configured ([central] url in config/station.toml).");
            return;
        };
        let snap = watch.snapshot();
        if let Some(e) = &snap.error {
            ui.label(RichText::new(e).color(verdict_colour(Verdict::Defective)));
        }
        if snap.refreshed.is_none() {
            ui.label("reading the central database …");
            return;
        }
        egui::Grid::new("fleet_stations").striped(true).show(ui, |ui| {
            for h in [
                "station",
                "cubes",
                "acceptable",
                "reinspect",
                "defective",
                "reject rate",
                "cubes/h",
                "pending",
                "last seen",
            ] {
                ui.label(RichText::new(h).strong());
            }
            ui.end_row();
            for s in &snap.stations {
                let rate = snap.throughput_per_h.iter().find(|(n, _)| *n == s.name).map(|(_, r)| format!("{r:.0}"));
                ui.label(&s.name);
                ui.label(s.cubes.to_string());
                ui.label(RichText::new(s.acceptable.to_string()).color(verdict_colour(Verdict::Acceptable)));
                ui.label(RichText::new(s.reinspect.to_string()).color(verdict_colour(Verdict::Reinspect)));
                ui.label(RichText::new(s.defective.to_string()).color(verdict_colour(Verdict::Defective)));
                ui.label(format!("{:.1} %", 100.0 * s.defective as f64 / s.cubes.max(1) as f64));
                ui.label(rate.unwrap_or_else(|| "–".into()));
                ui.label(s.pending.to_string());
                ui.label(&s.last_seen);
                ui.end_row();
            }
        });
        let total: i64 = snap.stations.iter().map(|s| s.cubes).sum();
        ui.label(format!("fleet: {} stations, {total} cubes", snap.stations.len()));
        ui.separator();
        ui.label(RichText::new("Inventory per category (sorted, not defective)").strong());
        let bars: Vec<egui_plot::Bar> = snap
            .inventory
            .iter()
            .enumerate()
            .map(|(i, n)| egui_plot::Bar::new((i + 1) as f64, *n as f64).width(0.8))
            .collect();
        egui_plot::Plot::new("fleet_inventory")
            .height(260.0)
            .x_axis_label("category")
            .y_axis_label("cubes")
            .allow_drag(false)
            .allow_zoom(false)
            .show(ui, |p| p.bar_chart(egui_plot::BarChart::new("cubes", bars)));
    });
}
