//! The operator application (eframe/egui): a client of the station controller. The UI thread only
//! draws and sends commands; frames and results arrive as events ([`link::StationLink`]). The
//! whole UI is [`CubeqcApp::show`], which eframe and the GUI tests both call.
//!
//! Panels emit [`UiCommand`]s into a queue that the app applies at the end of the frame. Only
//! operator preferences ([`Prefs`]) persist; the station configuration stays in the TOML files.

pub mod db_worker;
pub mod link;
pub mod screens;
pub mod service_view;
pub mod session;
pub mod tour;

use crate::calibration::Calibration;
use crate::classify::{Criteria, Verdict};
use crate::sim::station::SimOptions;
use crate::station::devices::open_station;
use crate::station::{controller, Command, StationConfig};
use link::StationLink;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

/// The screens of the application.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Screen {
    #[default]
    Live,
    Reinspection,
    History,
    Calibration,
    Settings,
    /// The fleet's central database (only when one is configured).
    Fleet,
    /// The audit trail (leads and admins).
    Audit,
}

impl Screen {
    pub const ALL: [Screen; 7] = [
        Screen::Live,
        Screen::Reinspection,
        Screen::History,
        Screen::Calibration,
        Screen::Settings,
        Screen::Fleet,
        Screen::Audit,
    ];
    pub fn title(self) -> &'static str {
        match self {
            Screen::Live => "Live",
            Screen::Reinspection => "Reinspection queue",
            Screen::History => "History",
            Screen::Calibration => "Calibration",
            Screen::Settings => "Settings",
            Screen::Fleet => "Fleet",
            Screen::Audit => "Audit trail",
        }
    }
}

/// Which overlays are drawn on the face views.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
pub struct Overlays {
    pub contour: bool,
    pub hough: bool,
    pub edges: bool,
    pub circle: bool,
    pub protrusions: bool,
}

impl Default for Overlays {
    fn default() -> Self {
        Self { contour: false, hough: false, edges: true, circle: true, protrusions: true }
    }
}

/// Operator preferences, persisted between runs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Prefs {
    pub screen: Screen,
    pub overlays: Overlays,
    /// Simulation: show the true values beside the measured ones.
    pub show_truth: bool,
    pub magnifier: bool,
    /// Simulation: trigger the next cycle as soon as the station is ready.
    pub auto_trigger: bool,
    /// Cubes one slot of the sorting box holds (valve mode's fill map).
    pub slot_capacity: u32,
    /// Magnification of the face views around the frame centre (the cube fills about a quarter
    /// of the frame width).
    pub zoom: f32,
}

impl Default for Prefs {
    fn default() -> Self {
        Self {
            screen: Screen::Live,
            overlays: Overlays::default(),
            show_truth: false,
            magnifier: true,
            auto_trigger: false,
            slot_capacity: 50,
            zoom: 2.5,
        }
    }
}

/// What panels ask for; applied at the end of the frame.
#[derive(Clone, Debug, PartialEq)]
pub enum UiCommand {
    Station(Command),
    EmergencyStop,
    Show(Screen),
    /// A query for the database worker.
    Ask(db_worker::Query),
    /// The preferences as a screen's widgets left them.
    Prefs(Box<Prefs>),
    /// A refusal to show in the Live screen's message line.
    Refused(String),
    /// Settings saved from the Settings screen: the window takes them on and, when a station runs,
    /// tells it to reload `running`.
    TakeOn(Box<TakeOn>),
}

/// What the window takes on after a settings save.
#[derive(Clone, Debug, PartialEq)]
pub struct TakeOn {
    /// The station configuration saved (None: only the criteria were).
    pub station: Option<StationConfig>,
    pub criteria: Criteria,
    pub calibration: Option<(PathBuf, Calibration)>,
    pub lenses: screens::Lenses,
    /// The configuration the running station is told to reload.
    pub running: StationConfig,
}

/// Startup options of the application.
#[derive(Clone, Debug)]
pub struct AppOptions {
    pub config: StationConfig,
    /// The file the configuration came from (the settings form saves to it).
    pub config_path: PathBuf,
    pub db: PathBuf,
    /// Stop loading after this many simulated cubes (tests, screenshots).
    pub sim_cubes: Option<usize>,
}

impl AppOptions {
    /// From a station configuration file (a missing default file means built-in defaults).
    pub fn from_config_file(path: &std::path::Path) -> anyhow::Result<Self> {
        let config = crate::config::load_or_default(path, StationConfig::load)?;
        let db = config.storage.database.clone();
        Ok(Self { config, config_path: path.to_path_buf(), db, sim_cubes: None })
    }
}

/// Frames-per-second meter of the UI thread.
#[derive(Default)]
pub struct FpsMeter {
    last: Option<Instant>,
    dts: std::collections::VecDeque<f32>,
    /// Time spent building each frame's UI (s).
    costs: std::collections::VecDeque<f32>,
    logged: Option<Instant>,
}

impl FpsMeter {
    pub fn cost(&mut self, s: f32) {
        self.costs.push_back(s);
        while self.costs.len() > 120 {
            self.costs.pop_front();
        }
        if self.logged.is_none_or(|t| t.elapsed().as_secs() >= 10) {
            self.logged = Some(Instant::now());
            if let (Some((fps, worst)), Some((mean_ms, max_ms))) = (self.stats(), self.cost_stats()) {
                tracing::info!("UI: {fps:.1} frames/s, worst interval {worst:.0} ms; building a frame {mean_ms:.1} ms mean, {max_ms:.1} ms max");
            }
        }
    }

    /// Mean and worst time to build a frame (ms).
    pub fn cost_stats(&self) -> Option<(f32, f32)> {
        if self.costs.len() < 5 {
            return None;
        }
        let mean = self.costs.iter().sum::<f32>() / self.costs.len() as f32;
        Some((mean * 1000.0, self.costs.iter().cloned().fold(0.0, f32::max) * 1000.0))
    }

    pub fn tick(&mut self) {
        let now = Instant::now();
        if let Some(l) = self.last {
            self.dts.push_back(now.duration_since(l).as_secs_f32());
            while self.dts.len() > 120 {
                self.dts.pop_front();
            }
        }
        self.last = Some(now);
    }
    /// Mean rate and worst frame time (ms) over the last frames.
    pub fn stats(&self) -> Option<(f32, f32)> {
        if self.dts.len() < 5 {
            return None;
        }
        let mean = self.dts.iter().sum::<f32>() / self.dts.len() as f32;
        let worst = self.dts.iter().cloned().fold(0.0, f32::max);
        Some((1.0 / mean.max(1e-6), worst * 1000.0))
    }
}

pub struct CubeqcApp {
    pub prefs: Prefs,
    pub link: StationLink,
    pub cfg: StationConfig,
    /// Where `cfg` came from.
    pub config_path: PathBuf,
    pub criteria: Criteria,
    pub calibration: Option<(PathBuf, Calibration)>,
    /// Each camera's lens file as loaded (the Calibration screen shows them).
    pub lenses: screens::Lenses,
    pub db_path: PathBuf,
    pub start_error: Option<String>,
    /// Another process holds the database's lease (named here): the window shows it read-only and
    /// runs no station.
    pub read_only: Option<String>,
    /// Forwarding this station's record to the fleet's central database, when configured.
    pub replication: Option<crate::fleet::Replication>,
    /// The fleet overview, polled in the background.
    pub fleet: Option<crate::fleet::FleetWatch>,
    pub station: Option<controller::Station>,
    /// The station service owning the record, when this window views one.
    pub service: Option<service_view::ServiceView>,
    /// A viewer's EMERGENCY STOP sent to the service owning the record: its answer.
    remote_estop: Option<std::sync::mpsc::Receiver<String>>,
    commands: screens::Outbox,
    pub live: screens::LiveState,
    pub review: screens::ReviewState,
    pub history: screens::HistoryState,
    pub settings: screens::SettingsState,
    pub audit: screens::AuditState,
    pub cal_view: screens::CalibrationView,
    /// Who is at the keyboard (operator until a lead or admin signs in).
    pub session: session::Session,
    pub fps: FpsMeter,
    /// Events applied since start (tests wait on it).
    pub events_seen: u64,
    /// Every database read of the screens, on the `gui-db` thread.
    pub db: db_worker::DbWorker,
}

impl CubeqcApp {
    /// Starts the station (simulated unless configured otherwise) and the application around it.
    pub fn new(opts: AppOptions, prefs: Prefs, waker: Option<controller::Waker>) -> Self {
        let cfg = opts.config.clone();
        let criteria = crate::config::load_or_default(&cfg.analysis.criteria, Criteria::load).unwrap_or_default();
        let calibration = (!cfg.analysis.calibration.as_os_str().is_empty())
            .then(|| {
                Calibration::load(&cfg.analysis.calibration, Some((6, 8)))
                    .ok()
                    .map(|c| (cfg.analysis.calibration.clone(), c))
            })
            .flatten();
        let lenses = screens::load_lenses(&cfg.analysis);
        let mut app = Self {
            lenses,
            prefs,
            link: StationLink::default(),
            cfg,
            config_path: opts.config_path.clone(),
            criteria,
            calibration,
            db_path: opts.db.clone(),
            start_error: None,
            read_only: None,
            replication: None,
            fleet: None,
            station: None,
            service: None,
            remote_estop: None,
            commands: screens::Outbox::default(),
            live: screens::LiveState::default(),
            review: screens::ReviewState::default(),
            history: screens::HistoryState::default(),
            settings: screens::SettingsState::default(),
            audit: screens::AuditState::default(),
            cal_view: screens::CalibrationView::default(),
            session: session::Session::default(),
            fps: FpsMeter::default(),
            events_seen: 0,
            db: db_worker::DbWorker::start(opts.db.clone()),
        };
        if let Some(owner) = crate::station::lease::Lease::holder(&opts.db) {
            app.read_only = Some(owner.to_string());
            match service_view::ServiceView::start(&opts.db) {
                Ok(v) => app.service = Some(v),
                Err(e) => app.link.log.push_back(format!("the service's state cannot be polled: {e}")),
            }
            return app;
        }
        let sim = SimOptions { cubes: opts.sim_cubes, db: Some(opts.db.clone()) };
        match open_station(&opts.config, Some(&sim))
            .map_err(anyhow::Error::from)
            .and_then(|d| controller::spawn_with_waker(opts.config.clone(), d, &opts.db, waker).map_err(Into::into))
        {
            Ok(s) => app.station = Some(s),
            Err(e) => app.start_error = Some(crate::error_text(e.chain())),
        }
        if !opts.config.central.url.is_empty() {
            let passfile = (!opts.config.central.passfile.as_os_str().is_empty())
                .then_some(opts.config.central.passfile.as_path());
            let started = crate::fleet::Central::parse(&opts.config.central.url, passfile)
                .map_err(anyhow::Error::from)
                .and_then(|c| {
                    let watch = crate::fleet::FleetWatch::start(c.clone(), std::time::Duration::from_secs(5))?;
                    let repl = match &app.station {
                        Some(_) => Some(crate::fleet::Replication::start(crate::fleet::Forwarder::new(
                            &opts.config.station.name,
                            &opts.db,
                            c,
                        )?)?),
                        None => None,
                    };
                    Ok((watch, repl))
                });
            match started {
                Ok((watch, repl)) => {
                    app.fleet = Some(watch);
                    app.replication = repl;
                }
                Err(e) => app.link.log.push_back(format!("central database: {}", crate::error_text(e.chain()))),
            }
        }
        app
    }

    pub fn simulated(&self) -> bool {
        self.cfg.simulate
    }

    pub fn push(&mut self, c: UiCommand) {
        self.commands.push(c);
    }

    fn poll_events(&mut self) {
        if let Some(line) = self.remote_estop.as_ref().and_then(|rx| rx.try_recv().ok()) {
            self.link.refused = Some(line);
            self.remote_estop = None;
        }
        let Some(s) = &self.station else { return };
        for _ in 0..500 {
            match s.events.try_recv() {
                Ok(e) => {
                    self.link.apply(e);
                    self.events_seen += 1;
                }
                Err(_) => break,
            }
        }
    }

    fn apply_commands(&mut self) {
        for c in self.commands.take() {
            match c {
                UiCommand::Show(s) => self.prefs.screen = s,
                UiCommand::Ask(q) => self.db.ask(q),
                UiCommand::Prefs(p) => self.prefs = *p,
                UiCommand::Refused(why) => self.link.refused = Some(why),
                UiCommand::TakeOn(t) => {
                    if let Some(new) = &t.station {
                        self.cfg.apply_live(new);
                    }
                    self.criteria = t.criteria;
                    self.calibration = t.calibration;
                    self.lenses = t.lenses;
                    self.link.reloaded = None;
                    if let Some(s) = &self.station {
                        s.send(Command::Reload(Box::new(t.running)));
                    }
                }
                UiCommand::EmergencyStop if self.station.is_none() && self.read_only.is_some() => {
                    // A viewer on a service's record: the service owning it stops, through the
                    // socket beside its database, on a thread of its own.
                    let db = self.db_path.clone();
                    let (tx, rx) = std::sync::mpsc::channel();
                    self.remote_estop = Some(rx);
                    let pressed = std::thread::Builder::new().name("emergency-stop".into()).spawn(move || {
                        let line = match crate::station::stop_socket::request(&db) {
                            Ok((line, _)) => line,
                            Err(e) => format!("EMERGENCY STOP not sent: {e}"),
                        };
                        let _ = tx.send(line);
                    });
                    if let Err(e) = pressed {
                        self.link.refused = Some(format!("EMERGENCY STOP could not start its thread: {e}"));
                    }
                }
                UiCommand::EmergencyStop => {
                    if let Some(s) = &self.station {
                        // Pressed on a thread of its own: the UI thread never waits on a device.
                        let handle = s.emergency_stop_handle();
                        let pressed = std::thread::Builder::new().name("emergency-stop".into()).spawn(move || {
                            handle.press();
                        });
                        if let Err(e) = pressed {
                            self.link.refused = Some(format!("EMERGENCY STOP could not start its thread: {e}"));
                        }
                    }
                }
                UiCommand::Station(cmd) => {
                    if let Some(s) = &self.station {
                        // What the command changes shows at once, before the controller answers.
                        match &cmd {
                            Command::Trigger { .. } => self.link.mode = crate::station::Mode::Busy,
                            Command::HeldCubeWas(..) => self.link.held_question = None,
                            Command::ReplaceBox { .. } => self.link.slots_placed.clear(),
                            _ => {}
                        }
                        s.send(cmd);
                    }
                }
            }
        }
    }

    /// The whole UI, called by eframe and by the GUI tests.
    pub fn show(&mut self, ui: &mut egui::Ui) {
        let started = Instant::now();
        self.show_inner(ui);
        self.fps.cost(started.elapsed().as_secs_f32());
    }

    fn show_inner(&mut self, ui: &mut egui::Ui) {
        self.fps.tick();
        self.poll_events();
        for answer in self.db.answers(ui.ctx()) {
            screens::apply_answer(&mut self.review, &mut self.history, &self.cfg.analysis, answer);
        }
        session::update(self, ui.ctx());
        if self.prefs.auto_trigger && self.simulated() && self.link.ready() && !self.link.stopped {
            self.push(UiCommand::Station(Command::Trigger { load: true }));
        }
        self.top_bar_ui(ui);
        service_view::panel_ui(self, ui);
        self.central_banner_ui(ui);
        self.status_bar_ui(ui);
        if let Some(e) = self.start_error.clone() {
            egui::CentralPanel::default_margins().show(ui, |ui| {
                ui.heading("The station could not be started");
                ui.label(egui::RichText::new(e).color(egui::Color32::from_rgb(220, 80, 60)));
                ui.label("Check config/station.toml (on the simulated station: run `bash setup.sh` to build the simulated board).");
            });
            return;
        }
        self.screen_ui(ui);
        session::sign_in_window_ui(self, ui.ctx());
        self.apply_commands();
        // Frames keep arriving while the station runs: keep drawing at a steady rate.
        if !self.link.stopped {
            ui.ctx().request_repaint_after(std::time::Duration::from_millis(50));
        }
    }

    /// The current screen, drawn from a read-only view of the window and its own state.
    fn screen_ui(&mut self, ui: &mut egui::Ui) {
        use screens::*;
        let v = View {
            link: &self.link,
            session: &self.session,
            prefs: &self.prefs,
            cfg: &self.cfg,
            config_path: &self.config_path,
            criteria: &self.criteria,
            calibration: self.calibration.as_ref(),
            lenses: &self.lenses,
            db_path: &self.db_path,
            read_only: self.read_only.as_deref(),
            fleet: self.fleet.as_ref(),
            station_running: self.station.is_some(),
        };
        let out = &mut self.commands;
        match self.prefs.screen {
            Screen::Live => live::live_ui(ui, &v, &mut self.live, out),
            Screen::Reinspection => reinspection::reinspection_ui(ui, &v, &mut self.review, out),
            Screen::History => history::history_ui(ui, &mut self.history, out),
            Screen::Calibration => calibration::calibration_ui(ui, &v, &mut self.cal_view),
            Screen::Settings => settings::settings_ui(ui, &v, &mut self.settings, out),
            Screen::Fleet => fleet::fleet_ui(ui, &v),
            Screen::Audit => audit::audit_ui(ui, &v, &mut self.audit),
        }
    }

    fn top_bar_ui(&mut self, ui: &mut egui::Ui) {
        egui::Panel::top("top_bar").show(ui, |ui| {
            ui.horizontal(|ui| {
                ui.heading("cubeqc");
                ui.separator();
                let with_fleet = self.fleet.is_some();
                for s in Screen::ALL.into_iter().filter(|s| *s != Screen::Fleet || with_fleet) {
                    if ui.selectable_label(self.prefs.screen == s, s.title()).clicked() {
                        self.push(UiCommand::Show(s));
                    }
                }
                ui.with_layout(egui::Layout::right_to_left(egui::Align::Center), |ui| {
                    let estop = egui::Button::new(
                        egui::RichText::new("EMERGENCY STOP").strong().size(18.0).color(egui::Color32::WHITE),
                    )
                    .fill(egui::Color32::from_rgb(200, 20, 20))
                    .min_size(egui::vec2(180.0, 34.0));
                    if ui.add(estop).on_hover_text("Stops the stage at once; the carousel is then cleared").clicked() {
                        self.push(UiCommand::EmergencyStop);
                    }
                    ui.separator();
                    session::session_ui(self, ui);
                });
            });
        });
    }

    /// A fault-coloured banner under the top bar while the central record refuses this station's
    /// database or the forwarding stopped on a schema of another version: what it means and what
    /// to do, not a tooltip.
    fn central_banner_ui(&mut self, ui: &mut egui::Ui) {
        let Some(st) = self.replication.as_ref().map(|r| r.status()) else { return };
        let (head, text) = match (&st.halted, &st.refused) {
            (Some(h), _) => ("CENTRAL RECORD: FORWARDING STOPPED", h.clone()),
            (None, Some(r)) => {
                ("CENTRAL RECORD REFUSES THIS DATABASE — a lead adopts it with `cubeqc fleet adopt`", r.clone())
            }
            (None, None) => return,
        };
        egui::Panel::top("central_banner").show(ui, |ui| {
            egui::Frame::new().fill(egui::Color32::from_rgb(170, 30, 30)).inner_margin(6.0).show(ui, |ui| {
                ui.set_width(ui.available_width());
                ui.label(egui::RichText::new(head).strong().color(egui::Color32::WHITE));
                ui.label(egui::RichText::new(text).color(egui::Color32::WHITE));
                ui.label(
                    egui::RichText::new(format!("{} rows wait here; the station goes on recording", st.pending))
                        .color(egui::Color32::WHITE),
                );
            });
        });
    }

    fn status_bar_ui(&mut self, ui: &mut egui::Ui) {
        egui::Panel::bottom("status_bar").show(ui, |ui| {
            ui.horizontal_wrapped(|ui| {
                let mode = if self.simulated() { "simulation" } else { "hardware" };
                ui.label(egui::RichText::new(mode).strong());
                ui.separator();
                let board = if self.link.board.is_empty() {
                    "board: not connected".into()
                } else {
                    format!("board: {}", self.link.board)
                };
                ui.label(board);
                ui.separator();
                if self.cfg.robot.enabled {
                    match &self.link.arm {
                        Some(v) => ui.label(format!("arm: {v}")),
                        None => {
                            ui.label(egui::RichText::new("arm: not ready").color(egui::Color32::from_rgb(230, 150, 40)))
                        }
                    };
                    ui.separator();
                }
                let delivering = self.link.frames.iter().filter(|f| f.is_some()).count();
                let simulated = self.cfg.cameras.sources.iter().filter(|s| s.is_sim()).count();
                ui.label(format!("cameras: {delivering}/6 delivering ({simulated} simulated)"));
                ui.separator();
                match &self.calibration {
                    Some((p, c)) => {
                        let age = calibration_age_days(&c.calibration.created)
                            .map(|d| format!(", {d:.0} days old"))
                            .unwrap_or_default();
                        ui.label(format!("calibration {}{age}", p.display()))
                    }
                    None => {
                        ui.label(egui::RichText::new("no calibration").color(egui::Color32::from_rgb(230, 150, 40)))
                    }
                };
                ui.separator();
                if let Some(ms) = self.link.mean_cycle_ms() {
                    ui.label(format!("cycle {:.2} s", ms / 1000.0));
                }
                if let Some(h) = self.link.cubes_per_hour() {
                    ui.label(format!("{h:.0} cubes/h"));
                }
                ui.separator();
                match &self.read_only {
                    None => ui.label(format!("db {}", self.db_path.display())),
                    Some(owner) => ui.label(
                        egui::RichText::new(format!(
                            "db {} READ-ONLY: in use by {owner}; no station runs in this window",
                            self.db_path.display()
                        ))
                        .color(egui::Color32::from_rgb(230, 170, 40)),
                    ),
                };
                if let Some(r) = &self.replication {
                    let st = r.status();
                    ui.separator();
                    let text = match (st.connected, st.pending) {
                        (true, 0) => "central: up to date".to_string(),
                        (true, n) => format!("central: {n} pending"),
                        (false, n) => format!("central: unreachable, {n} pending"),
                    };
                    let colour = if st.connected { egui::Color32::GRAY } else { egui::Color32::from_rgb(230, 170, 40) };
                    ui.label(egui::RichText::new(text).color(colour))
                        .on_hover_text(st.last_error.unwrap_or_else(|| format!("{} rows sent", st.rows_sent)));
                }
                if let (Some((fps, _)), Some((mean, max))) = (self.fps.stats(), self.fps.cost_stats()) {
                    ui.separator();
                    ui.label(format!("UI {fps:.0} fps, frame {mean:.1} ms (max {max:.0})"));
                }
            });
        });
    }
}

/// Days since an ISO-8601 UTC time like `2026-12-14T03:20:52Z`.
pub fn calibration_age_days(created: &str) -> Option<f64> {
    let date = created.get(..10)?;
    let mut p = date.split('-').map(|x| x.parse::<i64>().ok());
    let (y, m, d) = (p.next()??, p.next()??, p.next()??);
    // Days from civil (Howard Hinnant's algorithm).
    let days = |y: i64, m: i64, d: i64| {
        let y = if m <= 2 { y - 1 } else { y };
        let era = y.div_euclid(400);
        let yoe = y - era * 400;
        let doy = (153 * (m + if m > 2 { -3 } else { 9 }) + 2) / 5 + d - 1;
        let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
        era * 146_097 + doe - 719_468
    };
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).ok()?.as_secs_f64() / 86_400.0;
    Some(now - days(y, m, d) as f64)
}

/// Colour of a verdict.
pub fn verdict_colour(v: Verdict) -> egui::Color32 {
    match v {
        Verdict::Acceptable => egui::Color32::from_rgb(60, 180, 90),
        Verdict::Reinspect => egui::Color32::from_rgb(235, 160, 40),
        Verdict::Defective => egui::Color32::from_rgb(215, 60, 50),
    }
}

const PREFS_KEY: &str = "cubeqc_prefs";

/// eframe's wrapper: persistence and the frame loop.
pub struct EframeApp {
    pub app: CubeqcApp,
    tour: Option<tour::Tour>,
}

impl eframe::App for EframeApp {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        if let Some(t) = self.tour.as_mut() {
            t.step(&mut self.app, ui.ctx());
        }
        self.app.show(ui);
    }

    /// The screenshot tour neither keeps nor leaves the window's remembered state (folded
    /// sections, scroll positions): its pictures are the same on every machine.
    fn persist_egui_memory(&self) -> bool {
        self.tour.is_none()
    }

    fn save(&mut self, storage: &mut dyn eframe::Storage) {
        if self.tour.is_none() {
            eframe::set_value(storage, PREFS_KEY, &self.app.prefs);
        }
    }
}

/// Opens the window. With `tour`, runs the simulated station, saves a screenshot of every screen
/// into the folder and closes.
pub fn run_native(opts: AppOptions, tour: Option<PathBuf>) -> anyhow::Result<()> {
    run_native_with(opts, tour.map(tour::Tour::new), false)
}

/// As [`run_native`]; `auto_trigger` starts the simulated station triggering continuously.
pub fn run_native_with(opts: AppOptions, tour: Option<tour::Tour>, auto_trigger: bool) -> anyhow::Result<()> {
    let native = eframe::NativeOptions {
        renderer: eframe::Renderer::Glow,
        viewport: egui::ViewportBuilder::default().with_inner_size([1600.0, 1000.0]).with_title("cubeqc"),
        persist_window: tour.is_none(),
        ..Default::default()
    };
    let result = eframe::run_native(
        "cubeqc",
        native,
        Box::new(move |cc| {
            let mut prefs: Prefs = if tour.is_some() {
                Prefs::default()
            } else {
                cc.storage.and_then(|s| eframe::get_value(s, PREFS_KEY)).unwrap_or_default()
            };
            let mut opts = opts;
            if auto_trigger {
                prefs.auto_trigger = true;
            }
            if let Some(t) = &tour {
                cc.egui_ctx.memory_mut(|m| *m = egui::Memory::default());
                prefs.auto_trigger = t.triggers();
                prefs.show_truth = true;
                prefs.magnifier = false;
                if t.triggers() {
                    opts.sim_cubes = Some(tour::TOUR_CUBES);
                }
            }
            let ctx = cc.egui_ctx.clone();
            let waker: controller::Waker = Box::new(move || ctx.request_repaint());
            Ok(Box::new(EframeApp { app: CubeqcApp::new(opts, prefs, Some(waker)), tour }))
        }),
    );
    result.map_err(|e| anyhow::anyhow!("the window could not be opened: {e}"))
}

/// The part of a frame a view shows: `zoom` × around the frame centre, with the view's aspect.
/// Returns the region in frame px `[x0, y0, w, h]`.
pub fn view_region(frame_w: f32, frame_h: f32, view: egui::Vec2, zoom: f32) -> [f32; 4] {
    let zoom = zoom.max(1.0);
    let mut w = frame_w / zoom;
    let mut h = w * view.y / view.x.max(1.0);
    if h > frame_h {
        h = frame_h;
        w = h * view.x / view.y.max(1.0);
    }
    [(frame_w - w) / 2.0, (frame_h - h) / 2.0, w, h]
}

/// Paints a frame texture showing `region` (frame px) in `rect`; returns the frame px → screen map.
pub fn paint_region(
    painter: &egui::Painter,
    tex: &egui::TextureHandle,
    rect: egui::Rect,
    frame_size: [f32; 2],
    region: [f32; 4],
) -> impl Fn([f64; 2]) -> egui::Pos2 + use<> {
    let uv = egui::Rect::from_min_size(
        egui::pos2(region[0] / frame_size[0], region[1] / frame_size[1]),
        egui::vec2(region[2] / frame_size[0], region[3] / frame_size[1]),
    );
    painter.image(tex.id(), rect, uv, egui::Color32::WHITE);
    let scale = rect.width() / region[2].max(1.0);
    let (min, r0) = (rect.min, [region[0], region[1]]);
    move |p: [f64; 2]| egui::pos2(min.x + (p[0] as f32 - r0[0]) * scale, min.y + (p[1] as f32 - r0[1]) * scale)
}

/// Texture options of face images.
pub fn image_options() -> egui::TextureOptions {
    egui::TextureOptions::LINEAR
}

/// An egui image of a grey preview.
pub fn colour_image(p: &crate::frame::Preview) -> egui::ColorImage {
    egui::ColorImage::from_gray([p.width, p.height], &p.pixels)
}

pub type SharedFrame = Arc<crate::frame::Frame>;
