//! The Settings screen: the criteria and the station configuration as forms (admins edit, everyone
//! reads), checked on every change with the loader's own checks, a diff before saving, an atomic
//! write that keeps the file's comments, an audit row, and the running station told to reload (it
//! names what waits for a restart); the operator's preferences, the arm check and a batch runner.

use super::{lenses_of, verdict_colour, Lenses, Outbox, View};
use crate::calibration::Calibration;
use crate::classify::{Criteria, Verdict};
use crate::config::{Change, ConfigError, Leaf};
use crate::gui::{TakeOn, UiCommand};
use crate::station::db::Database;
use crate::station::record::{AuditAction, Role};
use crate::station::{Command, StationConfig};
use egui::{Color32, RichText};
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::Duration;

#[derive(Default)]
pub struct SettingsState {
    pub criteria: SettingsForm<Criteria>,
    pub station: SettingsForm<StationConfig>,
    /// What the configuration file holds since the last save (the station runs `v.cfg`, which
    /// differs from it in the keys that wait for a restart).
    pub station_saved: Option<StationConfig>,
    /// A save in progress on the `gui-settings` thread: its form, and then its outcome.
    saving: Option<mpsc::Receiver<(Form, Result<Saved, String>)>>,
    pub batch_dir: String,
    batch: Option<BatchJob>,
    pub batch_message: Option<String>,
}

/// One settings file as a form: every key a field, read-only until an admin edits a draft, which
/// is checked on every change as the loader reads the file.
pub struct SettingsForm<T> {
    /// The draft being edited, as a tree of values.
    pub draft: Option<toml::Value>,
    /// The draft as the loader reads it, or the loader's message.
    pub check: Option<Result<T, String>>,
    pub diff: Vec<Change>,
    checked_for: Option<toml::Value>,
    /// The values shown when nobody edits, rendered once per change.
    view: Option<(toml::Value, Vec<Leaf>)>,
    pub message: Option<String>,
}

impl<T> Default for SettingsForm<T> {
    fn default() -> Self {
        Self { draft: None, check: None, diff: Vec::new(), checked_for: None, view: None, message: None }
    }
}

impl SettingsState {
    /// Where a form's messages go.
    fn message(&mut self, form: Form) -> &mut Option<String> {
        match form {
            Form::Criteria => &mut self.criteria.message,
            Form::Station => &mut self.station.message,
        }
    }
}

impl<T> SettingsForm<T> {
    /// After a save: back to the read-only view of what was saved.
    fn close(&mut self) {
        (self.draft, self.checked_for, self.view) = (None, None, None);
    }
}

struct BatchJob {
    done: Arc<AtomicUsize>,
    total: Arc<AtomicUsize>,
    result: mpsc::Receiver<Result<String, String>>,
}

/// What a save brings back to the window.
struct Saved {
    /// The station configuration as saved (None when the criteria were saved).
    station: Option<StationConfig>,
    criteria: Criteria,
    calibration: Option<(PathBuf, Calibration)>,
    lenses: Lenses,
    message: String,
}

/// Which form a message belongs to.
#[derive(Clone, Copy, PartialEq)]
enum Form {
    Criteria,
    Station,
}

pub fn settings_ui(ui: &mut egui::Ui, v: &View, s: &mut SettingsState, out: &mut Outbox) {
    poll_save(v, s, out);
    egui::CentralPanel::default_margins().show(ui, |ui| {
        ui.columns(2, |cols| {
            egui::ScrollArea::vertical().id_salt("settings_left").show(&mut cols[0], |ui| {
                criteria_ui(ui, v, s);
                ui.separator();
                preferences_ui(ui, v, s, out);
            });
            egui::ScrollArea::vertical().id_salt("settings_right").show(&mut cols[1], |ui| {
                station_form_ui(ui, v, s);
            });
        });
    });
}

fn criteria_ui(ui: &mut egui::Ui, v: &View, s: &mut SettingsState) {
    ui.heading("Criteria in force");
    let c = v.criteria;
    egui::Grid::new("criteria").show(ui, |ui| {
        let rows = [
            (
                "hole position",
                format!(
                    "nominal {} mm; reinspect beyond ±{} mm, defective beyond ±{} mm",
                    c.hole.nominal_mm, c.hole.reinspect_mm, c.hole.defect_mm
                ),
            ),
            ("size", format!("nominal {} mm; reinspect beyond ±{} mm", c.size.nominal_mm, c.size.reinspect_mm)),
            ("protrusion P_bump", format!("reinspect above {}, defective above {}", c.bump.reinspect, c.bump.defect)),
            ("category cuts", {
                let k = &c.categories;
                let (gx, gy) = k.groups_per_face();
                format!(
                    "X face u {:?} v {:?} mm, Y face u {:?} v {:?} mm ({} categories: 3 × {gx} × {gy}), limit ±{} mm",
                    k.x_face_u_cuts_mm,
                    k.x_face_v_cuts_mm,
                    k.y_face_u_cuts_mm,
                    k.y_face_v_cuts_mm,
                    k.count(),
                    k.xy_limit_mm
                )
            }),
        ];
        for (k, v) in rows {
            ui.label(RichText::new(k).strong());
            ui.label(v);
            ui.end_row();
        }
    });
    ui.label(RichText::new(format!("from {}", v.cfg.analysis.criteria.display())).weak());
    let text = FormText {
        id: "criteria_form",
        noun: "criteria",
        origin: v.cfg.analysis.criteria.display().to_string(),
        view: false,
    };
    let saving = s.saving.is_some();
    let form = &mut s.criteria;
    if let Some(new) = form_ui(ui, text, form, v.criteria, v.session, saving, |_| None) {
        let path = v.cfg.analysis.criteria.clone();
        save_in_background(v, s, path, v.criteria.clone(), new, None);
    }
}

/// What a form is about, for its buttons and refusals.
struct FormText<'a> {
    id: &'a str,
    /// "criteria", "station configuration".
    noun: &'a str,
    /// The file the form saves to (the loader's messages name it).
    origin: String,
    /// Show the values read-only when nobody edits (the criteria have their summary instead).
    view: bool,
}

/// A settings form: the read-only values (or nothing) and Edit, refused below an admin; while
/// editing, the loader's message or the diff, Save and Cancel above the fields (so they stay in
/// view). Returns the checked, changed value when Save was clicked by an admin.
fn form_ui<T>(
    ui: &mut egui::Ui,
    text: FormText,
    form: &mut SettingsForm<T>,
    saved: &T,
    session: &crate::gui::session::Session,
    saving: bool,
    note: impl Fn(&[Change]) -> Option<String>,
) -> Option<T>
where
    T: Checked + serde::Serialize + Clone,
{
    let action = format!("Changing the {}", text.noun);
    // The saved values as a tree, and its leaves: built once per save; a draft has the same leaves.
    if form.view.is_none() {
        match crate::config::to_value(saved) {
            Ok(v) => {
                let leaves = crate::config::leaves(&v);
                form.view = Some((v, leaves));
            }
            Err(e) => {
                ui.label(e.to_string());
                return None;
            }
        }
    }
    let SettingsForm { draft, check, diff, checked_for, view: Some((view, leaves)), message } = form else {
        return None;
    };
    let Some(mut edited) = draft.take() else {
        if ui.button(format!("Edit {}", text.noun)).clicked() {
            match session.refuse(Role::Admin, &action) {
                Some(why) => *message = Some(why),
                None => {
                    *draft = Some(view.clone());
                    *message = None;
                }
            }
        }
        if let Some(m) = message {
            ui.label(m.as_str());
        }
        if text.view {
            value_form_ui(ui, &format!("{}_view", text.id), view, leaves, false);
        }
        return None;
    };
    if checked_for.as_ref() != Some(&edited) {
        // The loader's own path: the text it would read, parsed and checked.
        let c = toml::to_string(&edited)
            .map_err(|e| e.to_string())
            .and_then(|t| T::parse_and_check(&t, &text.origin).map_err(|e| e.to_string()));
        *diff = match &c {
            Ok(new) => crate::config::changes(saved, new).unwrap_or_default(),
            Err(_) => Vec::new(),
        };
        *check = Some(c);
        *checked_for = Some(edited.clone());
    }
    let error = check.as_ref().and_then(|c| c.as_ref().err());
    check_ui(ui, error.map(String::as_str), diff);
    if let Some(n) = note(diff) {
        ui.label(RichText::new(n).weak());
    }
    let valid = matches!(check, Some(Ok(_))) && !diff.is_empty();
    let (mut keep, mut save) = (true, None);
    ui.horizontal(|ui| {
        let button = egui::Button::new(format!("Save {}", text.noun));
        if ui.add_enabled(valid && !saving, button).clicked() {
            match session.refuse(Role::Admin, &action) {
                Some(why) => *message = Some(why),
                None => save = check.as_ref().and_then(|c| c.as_ref().ok()).cloned(),
            }
        }
        if ui.button("Cancel").clicked() {
            keep = false;
        }
    });
    if let Some(m) = message {
        ui.label(m.as_str());
    }
    value_form_ui(ui, text.id, &mut edited, leaves, true);
    if keep {
        *draft = Some(edited);
    } else {
        *checked_for = None;
    }
    save
}

/// The loader's message, or the diff (`key: before → after`).
fn check_ui(ui: &mut egui::Ui, error: Option<&str>, diff: &[Change]) {
    match error {
        Some(e) => {
            ui.label(RichText::new(e).color(Color32::from_rgb(220, 80, 60)));
        }
        None if diff.is_empty() => {
            ui.label(RichText::new("no change").weak());
        }
        None => {
            for c in diff {
                ui.label(RichText::new(c.text()).monospace());
            }
        }
    }
}

/// The station configuration: every key of `config/station.toml` as a field, grouped by section;
/// read-only until an admin edits it.
fn station_form_ui(ui: &mut egui::Ui, v: &View, s: &mut SettingsState) {
    ui.heading(format!("Station configuration ({})", v.config_path.display()));
    let saved = s.station_saved.clone().unwrap_or_else(|| v.cfg.clone());
    let waiting = crate::config::changes(v.cfg, &saved).unwrap_or_default();
    if !waiting.is_empty() {
        let keys: Vec<&str> = waiting.iter().map(|c| c.key.as_str()).collect();
        ui.label(
            RichText::new(format!("saved, taken on at the next start: {}", keys.join(", ")))
                .color(verdict_colour(Verdict::Reinspect)),
        );
    }
    if let Some((applied, restart)) = &v.link.reloaded {
        let list = |v: &[String]| if v.is_empty() { "nothing".to_string() } else { v.join(", ") };
        ui.label(format!(
            "the station's last reload: took on {}; waits for a restart: {}",
            list(applied),
            list(restart)
        ));
    }
    let text = FormText {
        id: "station_form",
        noun: "station configuration",
        origin: v.config_path.display().to_string(),
        view: true,
    };
    let restart = |diff: &[Change]| {
        let keys: Vec<&str> = diff.iter().map(|c| c.key.as_str()).filter(|k| !StationConfig::is_live_key(k)).collect();
        (!keys.is_empty()).then(|| format!("a restart takes on: {}", keys.join(", ")))
    };
    let saving = s.saving.is_some();
    let form = &mut s.station;
    if let Some(new) = form_ui(ui, text, form, &saved, v.session, saving, restart) {
        let path = v.config_path.to_path_buf();
        save_in_background(v, s, path, saved, new.clone(), Some(new));
    }
}

/// A tree of settings as fields: one collapsible section per table, a row per leaf (booleans as
/// check boxes, numbers as drag values, text as text). Returns whether a value changed.
fn value_form_ui(ui: &mut egui::Ui, id: &str, value: &mut toml::Value, leaves: &[Leaf], enabled: bool) -> bool {
    let mut changed = false;
    let mut sections: Vec<(&str, Vec<&Leaf>)> = Vec::new();
    for l in leaves {
        let section = match (l.path.len(), l.name.split_once('.')) {
            (1, _) | (_, None) => "",
            (_, Some((s, _))) => s,
        };
        match sections.iter_mut().find(|(s, _)| *s == section) {
            Some((_, v)) => v.push(l),
            None => sections.push((section, vec![l])),
        }
    }
    ui.add_enabled_ui(enabled, |ui| {
        for (section, fields) in sections {
            let title = if section.is_empty() { "general" } else { section };
            // Long sections (the six camera sources, the arm's poses) start folded.
            let open = fields.len() <= 12;
            egui::CollapsingHeader::new(RichText::new(title).strong()).id_salt((id, section)).default_open(open).show(
                ui,
                |ui| {
                    egui::Grid::new((id, section, "grid")).num_columns(2).striped(true).show(ui, |ui| {
                        for l in fields {
                            let name =
                                l.name.strip_prefix(section).and_then(|n| n.strip_prefix('.')).unwrap_or(&l.name);
                            ui.label(RichText::new(name).monospace());
                            if let Some(v) = crate::config::value_at_mut(value, &l.path) {
                                changed |= leaf_ui(ui, v);
                            }
                            ui.end_row();
                        }
                    });
                },
            );
        }
    });
    changed
}

fn leaf_ui(ui: &mut egui::Ui, v: &mut toml::Value) -> bool {
    match v {
        toml::Value::Boolean(b) => ui.checkbox(b, "").changed(),
        toml::Value::Integer(i) => ui.add(egui::DragValue::new(i)).changed(),
        toml::Value::Float(f) => {
            // A thousandth of the value per pixel dragged (criteria in mm move by µm); typed exactly.
            let speed = f.abs().max(0.01) * 1e-3;
            ui.add(egui::DragValue::new(f).speed(speed).max_decimals(6)).changed()
        }
        toml::Value::String(s) => ui.add(egui::TextEdit::singleline(s).desired_width(280.0)).changed(),
        other => {
            ui.label(other.to_string());
            false
        }
    }
}

/// Saves a settings file on the `gui-settings` thread: the file's text with the changed values
/// rewritten (comments kept), checked once more as the loader reads it, the analysis files it
/// names loaded (for the window, and so that nothing is saved that the station could not load),
/// written atomically, and the change audited. `station` is the configuration when it is the one
/// saved (None: the criteria).
fn save_in_background<T>(v: &View, s: &mut SettingsState, path: PathBuf, old: T, new: T, station: Option<StationConfig>)
where
    T: serde::Serialize + serde::de::DeserializeOwned + Send + 'static,
    T: Checked,
{
    let form = if station.is_some() { Form::Station } else { Form::Criteria };
    let (tx, rx) = mpsc::channel();
    let db_path = v.db_path.to_path_buf();
    let who = v.session.actor.clone();
    let files = station.as_ref().map(|s| s.analysis.clone()).unwrap_or_else(|| v.cfg.analysis.clone());
    let spawned = std::thread::Builder::new().name("gui-settings".into()).spawn(move || {
        let r = (|| -> Result<Saved, String> {
            let origin = path.display().to_string();
            let text = match std::fs::read_to_string(&path) {
                Ok(t) => t,
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
                Err(e) => return Err(format!("{origin}: {e}")),
            };
            let edited = crate::config::edit_document(&text, &old, &new, &origin).map_err(|e| e.to_string())?;
            // What is written must load: the same checks once more, on the text itself, and (a
            // station configuration) the analysis files it names.
            T::parse_and_check(&edited, &origin).map_err(|e| e.to_string())?;
            let load = || crate::station::controller::load_analysis_files(&files);
            let checked = match &station {
                Some(_) => Some(load().map_err(|e| format!("not saved: {e}"))?),
                None => None,
            };
            crate::config::write_atomic(&path, edited.as_bytes()).map_err(|e| format!("{origin}: {e}"))?;
            // The criteria file just written is one of the analysis files: read after the write.
            let (analyses, criteria, calibration) = match checked {
                Some(files) => files,
                None => load().map_err(|e| format!("saved, but the analysis files do not load: {e}"))?,
            };
            let changes = crate::config::changes(&old, &new).map_err(|e| e.to_string())?;
            let side = |f: fn(&Change) -> &String| {
                changes.iter().map(|c| format!("{} = {}", c.key, f(c))).collect::<Vec<_>>().join("; ")
            };
            Database::open(&db_path)
                .and_then(|mut db| {
                    db.audit(&who, AuditAction::SettingsChanged, &origin, &side(|c| &c.before), &side(|c| &c.after))
                })
                .map_err(|e| format!("saved, but the audit row was not written: {e}"))?;
            Ok(Saved {
                station,
                criteria,
                calibration: calibration.map(|c| (files.calibration.clone(), c)),
                lenses: lenses_of(&analyses),
                message: format!("saved to {origin}"),
            })
        })();
        let _ = tx.send((form, r)); // the window may have closed meanwhile
    });
    let message = match spawned {
        Ok(_) => {
            s.saving = Some(rx);
            None
        }
        Err(e) => Some(format!("settings thread did not start: {e}")),
    };
    *s.message(form) = message;
}

/// A settings type read as its loader reads it.
pub trait Checked: Sized {
    fn parse_and_check(text: &str, origin: &str) -> Result<Self, ConfigError>;
}

impl Checked for Criteria {
    fn parse_and_check(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let c: Criteria = crate::config::parse_toml(text, origin)?;
        c.validate(origin)?;
        Ok(c)
    }
}

impl Checked for StationConfig {
    fn parse_and_check(text: &str, origin: &str) -> Result<Self, ConfigError> {
        StationConfig::parse_and_check(text, origin)
    }
}

/// A finished save: the window takes on what it saved and tells the station to reload.
fn poll_save(v: &View, s: &mut SettingsState, out: &mut Outbox) {
    let Some(rx) = &s.saving else { return };
    let Ok((form, r)) = rx.try_recv() else { return };
    s.saving = None;
    let message = match r {
        Ok(saved) => {
            let running = match &saved.station {
                Some(new) => {
                    s.station_saved = Some(new.clone());
                    s.station.close();
                    new.clone()
                }
                None => {
                    s.criteria.close();
                    s.station_saved.clone().unwrap_or_else(|| v.cfg.clone())
                }
            };
            let message = if v.station_running {
                format!("{}; the running station was told to reload", saved.message)
            } else {
                format!("{}; no station runs in this window: the next start takes it on", saved.message)
            };
            out.push(UiCommand::TakeOn(Box::new(TakeOn {
                station: saved.station,
                criteria: saved.criteria,
                calibration: saved.calibration,
                lenses: saved.lenses,
                running,
            })));
            message
        }
        Err(e) => e,
    };
    *s.message(form) = Some(message);
}

fn preferences_ui(ui: &mut egui::Ui, v: &View, s: &mut SettingsState, out: &mut Outbox) {
    ui.heading("Operator preferences");
    ui.horizontal(|ui| {
        ui.label("cubes per sorting-box slot:");
        let mut p = v.prefs.clone();
        ui.add(egui::DragValue::new(&mut p.slot_capacity).range(1..=10_000));
        out.prefs(v.prefs, p);
    });
    if v.cfg.robot.enabled {
        ui.separator();
        ui.heading("Robot arm");
        if ui
            .add_enabled(v.link.ready(), egui::Button::new("Check arm"))
            .on_hover_text("version, state, errors, enable, home and back, vacuum on and off")
            .clicked()
        {
            out.push(UiCommand::Station(Command::CheckArm));
        }
        for (step, r) in &v.link.arm_check {
            match r {
                Ok(v) => ui.label(format!("ok    {step}: {v}")),
                Err(e) => {
                    ui.label(RichText::new(format!("FAIL  {step}: {e}")).color(verdict_colour(Verdict::Defective)))
                }
            };
        }
    }
    ui.separator();
    ui.heading("Batch analysis of a folder");
    ui.horizontal(|ui| {
        ui.text_edit_singleline(&mut s.batch_dir);
        if ui.button("Choose…").clicked() {
            if let Some(p) = rfd::FileDialog::new().pick_folder() {
                s.batch_dir = p.display().to_string();
            }
        }
        let running = s.batch.is_some();
        if ui.add_enabled(!running && !s.batch_dir.is_empty(), egui::Button::new("Run batch")).clicked() {
            start_batch(v, s);
        }
    });
    poll_batch(ui, s);
}

fn start_batch(v: &View, s: &mut SettingsState) {
    let dir = PathBuf::from(&s.batch_dir);
    let analysis_file = v.cfg.analysis.analysis.clone();
    let criteria = v.criteria.clone();
    let calibration = v.calibration.map(|(_, c)| c.clone());
    let (done, total) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
    let (d, t) = (done.clone(), total.clone());
    let (tx, rx) = mpsc::channel();
    let spawned = std::thread::Builder::new().name("gui-batch".into()).spawn(move || {
        let analysis = super::reinspection::analysis_config(&analysis_file);
        let opts = crate::batch::BatchOptions {
            out: dir.join("results"),
            dir,
            analysis,
            criteria,
            reinspection_pass: false,
            jobs: 0,
            calibration,
            lenses: Default::default(),
        };
        let r = crate::batch::run(&opts, &|n, of| {
            d.store(n, Ordering::Relaxed);
            t.store(of, Ordering::Relaxed);
        });
        let _ = tx.send(r.map(|s| s.paragraph()).map_err(|e| e.to_string()));
    });
    match spawned {
        Ok(_) => s.batch = Some(BatchJob { done, total, result: rx }),
        Err(e) => s.batch_message = Some(e.to_string()),
    }
}

fn poll_batch(ui: &mut egui::Ui, s: &mut SettingsState) {
    if let Some(job) = &s.batch {
        let (n, of) = (job.done.load(Ordering::Relaxed), job.total.load(Ordering::Relaxed).max(1));
        ui.add(egui::ProgressBar::new(n as f32 / of as f32).text(format!("{n}/{of} faces")));
        if let Ok(r) = job.result.try_recv() {
            s.batch_message = Some(r.unwrap_or_else(|e| e));
            s.batch = None;
        }
        ui.ctx().request_repaint_after(Duration::from_millis(200));
    }
    if let Some(m) = &s.batch_message {
        ui.label(m);
    }
}
