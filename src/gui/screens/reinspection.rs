//! The shift lead's reinspection queue: the cubes waiting, a cube's six stored faces with their
//! overlays measured again, decisions, and the second pass (stored images measured again, or the
//! cube put back on the station).

use super::*;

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
    /// The newest rows of the queue under the filter (at most `db_worker::REVIEW_PAGE`).
    pub rows: Vec<QueueRow>,
    /// How many cubes the queue holds under the filter.
    pub total: usize,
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

/// The second-pass queue's size and the button that measures it from the stored images (leads),
/// on a `gui-second-pass` thread.
fn second_pass_ui(ui: &mut egui::Ui, v: &View, s: &mut ReviewState) {
    if let Some(rx) = &s.second_pass {
        if let Ok(r) = rx.try_recv() {
            s.message = Some(r.unwrap_or_else(|e| e));
            s.second_pass = None;
            s.loaded = None; // read the queue again
        }
    }
    let waiting = s.second_pass_waiting;
    let busy = s.second_pass.is_some();
    let button = egui::Button::new(format!("Measure the second-pass queue ({waiting})"));
    if ui
        .add_enabled(waiting > 0 && !busy, button)
        .on_hover_text("Measures the stored images of the cubes sent to re-measure again")
        .clicked()
    {
        if let Some(why) = v.session.refuse(crate::station::record::Role::Lead, "The second pass") {
            s.message = Some(why);
            return;
        }
        let (tx, rx) = mpsc::channel();
        let (path, files, criteria) = (v.db_path.to_path_buf(), v.cfg.analysis.clone(), v.criteria.clone());
        let calibration = v.calibration.map(|(_, c)| c.clone());
        let spawned = std::thread::Builder::new().name("gui-second-pass".into()).spawn(move || {
            let r = crate::station::controller::camera_analyses(&files)
                .map_err(|e| e.to_string())
                .and_then(|analysis| {
                    Database::open(&path)
                        .and_then(|db| {
                            crate::station::second_pass::measure_queue(&db, &analysis, &criteria, calibration.as_ref())
                        })
                        .map_err(|e| e.to_string())
                })
                .map(|report| report.line());
            let _ = tx.send(r); // the window may have closed meanwhile
        });
        if spawned.is_ok() {
            s.second_pass = Some(rx);
        }
    }
    if busy {
        ui.spinner();
    }
}

/// A waiting cube put back on the station: the next trigger loads and measures it as a second
/// pass (the station answers with its status; the Live screen shows what is armed).
fn second_pass_load_ui(ui: &mut egui::Ui, v: &View, out: &mut Outbox, label: &str) {
    let armed = v.link.second_pass_next.as_deref() == Some(label);
    ui.horizontal(|ui| {
        if armed {
            ui.label(RichText::new(format!("the next trigger loads {label} again")).strong());
            if ui.button("Cancel").clicked() {
                out.push(UiCommand::Station(crate::station::Command::SecondPassNext { label: None }));
            }
        } else if ui
            .button("Load on the station")
            .on_hover_text("Put the cube on the load platform: the next trigger measures it again, as a second pass")
            .clicked()
        {
            let label = Some(label.to_string());
            out.push(UiCommand::Station(crate::station::Command::SecondPassNext { label }));
        }
    });
}

/// Writes a decision (and its audit row) on the `gui-decision` thread; the answer comes by channel.
fn record_decision_in_background(
    v: &View,
    s: &mut ReviewState,
    label: &str,
    decision: Decision,
) -> Option<mpsc::Receiver<Result<String, String>>> {
    if let Some(owner) = v.read_only {
        s.message = Some(format!("read-only: the database is in use by {owner}; record decisions there"));
        return None;
    }
    let (tx, rx) = mpsc::channel();
    let (path, who, label, note) =
        (v.db_path.to_path_buf(), v.session.actor.clone(), label.to_string(), s.note.clone());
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
            s.message = Some(format!("decision thread did not start: {e}"));
            None
        }
    }
}

impl ReviewState {
    /// Asks for the queue again (the answer replaces the rows when it arrives).
    pub fn refresh(&mut self, out: &mut Outbox) {
        self.loaded = Some(Instant::now());
        out.ask(Query::ReviewQueue { filter: self.filter.clone(), selected: self.selected.clone() });
    }

    /// Selects a cube: its stored faces and decisions come from the database worker, then its images
    /// (with overlays measured again) load in the background.
    pub fn select(&mut self, label: &str, out: &mut Outbox) {
        self.selected = Some(label.to_string());
        self.faces_of = None;
        self.faces.clear();
        self.decisions.clear();
        self.images.clear();
        self.loading = None;
        out.ask(Query::Cube { label: label.to_string() });
        self.refresh(out);
    }

    /// Starts loading the images of the faces read for the selected cube.
    pub(super) fn load_images(&mut self, files: crate::station::config::AnalysisFiles) {
        self.images.clear();
        let (tx, rx) = mpsc::channel();
        let jobs: Vec<(usize, Option<String>)> = self.faces.iter().map(|f| (f.camera, f.image.clone())).collect();
        let spawned = std::thread::Builder::new().name("review-loader".into()).spawn(move || {
            // Each camera's analysis through its lens; the analysis file alone if a lens file fails.
            let analyses = crate::station::controller::camera_analyses(&files)
                .unwrap_or_else(|_| vec![analysis_config(&files.analysis); 7]);
            for (camera, image) in jobs {
                let analysis = &analyses[camera.min(6)];
                let loaded = match image {
                    None => LoadedImage {
                        camera,
                        preview: None,
                        measurement: None,
                        error: Some(
                            "no image stored (acceptable cubes are not archived unless storage.save_all_images)".into(),
                        ),
                    },
                    Some(p) => match crate::codec::read_gray(std::path::Path::new(&p), &analysis.limits) {
                        Ok(frame) => LoadedImage {
                            camera,
                            preview: Some(frame.preview(640)),
                            measurement: crate::analysis::analyze_face(&frame, analysis).ok(),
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
pub(crate) fn analysis_config(file: &std::path::Path) -> crate::analysis::AnalysisConfig {
    crate::config::load_or_default(file, crate::analysis::AnalysisConfig::load).unwrap_or_default()
}

pub fn reinspection_ui(ui: &mut egui::Ui, v: &View, s: &mut ReviewState, out: &mut Outbox) {
    if s.loaded.is_none_or(|t| t.elapsed() > Duration::from_secs(3)) {
        s.refresh(out);
    }
    s.poll(ui.ctx());
    egui::Panel::left("queue").default_size(460.0).show(ui, |ui| {
        ui.heading("Reinspection queue");
        ui.horizontal(|ui| {
            ui.label("filter by reason:");
            if ui.text_edit_singleline(&mut s.filter).changed() {
                s.refresh(out);
            }
        });
        if s.total > crate::station::db::REVIEW_COUNT_CAP {
            let cap = crate::station::db::REVIEW_COUNT_CAP;
            ui.label(format!("more than {cap} cubes (the newest {} listed: narrow with the filter)", s.rows.len()));
        } else if s.total > s.rows.len() {
            ui.label(format!("{} cubes (the newest {} listed: narrow with the filter)", s.total, s.rows.len()));
        } else {
            ui.label(format!("{} cubes", s.rows.len()));
        }
        second_pass_ui(ui, v, s);
        egui::ScrollArea::vertical().show(ui, |ui| {
            let rows = s.rows.clone();
            for r in rows {
                let text = format!(
                    "{}  {}  {}{}",
                    r.label,
                    r.verdict.map(|v| v.as_str()).unwrap_or(r.state.as_str()),
                    if r.reasons.is_empty() { r.note.clone().unwrap_or_default() } else { r.reasons.clone() },
                    r.decision.as_ref().map(|d| format!("  [{d}]")).unwrap_or_default()
                );
                let selected = s.selected.as_deref() == Some(r.label.as_str());
                if ui.selectable_label(selected, RichText::new(text).monospace()).clicked() {
                    s.select(&r.label, out);
                }
            }
        });
    });
    egui::CentralPanel::default_margins().show(ui, |ui| {
        let Some(label) = s.selected.clone() else {
            ui.label("Select a cube to see its six stored faces and record a decision.");
            return;
        };
        ui.heading(format!("Cube {label}"));
        egui::ScrollArea::vertical().show(ui, |ui| {
            let w = ((ui.available_width() - 32.0) / 3.0).max(120.0);
            // Two rows of three (point 1's cameras above point 2's), in a grid so that both rows
            // keep their place while the images arrive.
            egui::Grid::new("review_images").num_columns(3).spacing([8.0, 8.0]).show(ui, |ui| {
                for (k, (img, tex)) in s.images.iter().enumerate() {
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
                                let region = crate::gui::view_region(frame_size[0], frame_size[1], size, v.prefs.zoom);
                                let f = crate::gui::paint_region(&painter, t, rect, frame_size, region);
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
                if !s.images_done() {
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
                for f in &s.faces {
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
                ui.label(format!("decision by {} ({})", v.session.actor.name, v.session.actor.role));
                ui.label("note:");
                ui.text_edit_singleline(&mut s.note);
            });
            if let Some(rx) = &s.recording {
                if let Ok(r) = rx.try_recv() {
                    s.message = Some(r.unwrap_or_else(|e| e));
                    s.recording = None;
                    // The queue and the cube's decisions as they are now, read on the worker.
                    s.refresh(out);
                    out.ask(Query::Cube { label: label.clone() });
                }
            }
            ui.horizontal(|ui| {
                for (decision, text) in
                    [(Decision::Remeasure, "Re-measure"), (Decision::Accept, "Accept"), (Decision::Reject, "Reject")]
                {
                    let busy = s.recording.is_some();
                    if ui.add_enabled(!busy, egui::Button::new(RichText::new(text).size(16.0))).clicked() {
                        if let Some(why) = v.session.refuse(crate::station::record::Role::Lead, text) {
                            s.message = Some(why);
                            continue;
                        }
                        s.recording = record_decision_in_background(v, s, &label, decision);
                        s.note.clear();
                    }
                }
            });
            if let Some(m) = &s.message {
                ui.label(m);
            }
            for (utc, user, decision, note) in &s.decisions {
                ui.label(RichText::new(format!("{utc}  {user}: {decision}  {note}")).monospace());
            }
            let mut waiting = false;
            for look in &s.second_looks {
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
                second_pass_load_ui(ui, v, out, &label);
            }
        });
    });
}
