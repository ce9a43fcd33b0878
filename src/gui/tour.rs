//! The screenshot tour: runs the simulated station in the window and saves a PNG of every screen.

use super::{CubeqcApp, Screen, UiCommand};
use crate::station::db::Database;
use crate::station::Decision;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Cubes the screenshot tour runs before it photographs the screens.
pub const TOUR_CUBES: usize = 40;

/// The screenshot tour: runs the simulated station, then saves each screen as PNG and closes.
pub struct Tour {
    dir: PathBuf,
    /// The screens to photograph, in order.
    screens: Vec<(Screen, &'static str)>,
    /// The unattended station's tour: automatic mode runs, and goes on running in the picture.
    unattended: bool,
    /// The window viewing a service: photographed once it shows the service's latched stop.
    viewer: bool,
    automatic_sent: bool,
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
            screens: TOUR_SCREENS.to_vec(),
            unattended: false,
            viewer: false,
            automatic_sent: false,
            step: 0,
            wait_until: None,
            started: Instant::now(),
            pending: Arc::new(AtomicUsize::new(0)),
            select_pending: false,
            admin: None,
        }
    }

    /// The unattended station's Live screen (`unattended.png`), photographed while automatic mode
    /// empties the input box.
    pub fn unattended(dir: PathBuf) -> Self {
        Self { screens: vec![(Screen::Live, "unattended")], unattended: true, ..Self::new(dir) }
    }

    /// The window viewing `cubeqc service` (`viewer.png`), once the service's stop is latched.
    pub fn viewer(dir: PathBuf) -> Self {
        Self { screens: vec![(Screen::Live, "viewer")], viewer: true, ..Self::new(dir) }
    }

    /// Whether the tour drives the station by triggering (the attended tour); not in automatic
    /// mode, nor when the window views a service.
    pub fn triggers(&self) -> bool {
        !self.unattended && !self.viewer
    }

    pub fn step(&mut self, app: &mut CubeqcApp, ctx: &egui::Context) {
        ctx.request_repaint();
        if self.unattended && self.step == 0 {
            if !self.automatic_sent && app.link.ready() {
                app.push(UiCommand::Station(crate::station::Command::Automatic(true)));
                self.automatic_sent = true;
            }
            let enough = app.link.counts.cubes >= 8;
            if !enough && self.started.elapsed() < Duration::from_secs(150) {
                return;
            }
            app.prefs.magnifier = false;
            // Automatic mode goes on: the picture shows it running.
            self.step = 2;
        }
        if self.viewer && self.step == 0 {
            let latched = app.service.as_ref().and_then(|v| v.state.gate) == Some(crate::hardware::GateState::Latched);
            if !latched && self.started.elapsed() < Duration::from_secs(60) {
                return;
            }
            self.step = 2;
        }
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
        let k = self.step - 1 - usize::from(self.unattended || self.viewer);
        if k >= self.screens.len() {
            if self.pending.load(Ordering::SeqCst) == 0 {
                ctx.send_viewport_cmd(egui::ViewportCommand::Close);
            }
            return;
        }
        let (screen, name) = self.screens[k];
        if self.select_pending && !app.review.rows.is_empty() {
            // A cube with its six faces in the reinspection box, else the first of the queue.
            self.select_pending = false;
            let six_faces = app.review.rows.iter().find(|r| r.verdict == Some(crate::classify::Verdict::Reinspect));
            if let Some(first) = six_faces.or(app.review.rows.first()).map(|r| r.label.clone()) {
                app.review.select(&first, &mut app.commands);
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
                    app.review.refresh(&mut app.commands);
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
