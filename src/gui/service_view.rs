//! The window as a viewer of a station service: when another process owns the database (the
//! headless `cubeqc service`), the window runs no station of its own. It shows the service's stop
//! state in `cubeqc status`'s words, polled on a `service-status` thread, and sends EMERGENCY STOP,
//! Reset, Recover and Start to the service's socket on a thread per act, under the session the
//! signed-in user holds at the service (the service checked the password itself, see
//! [`crate::station::stop_socket`]). The UI thread never waits on the socket.

use crate::hardware::GateState;
use crate::station::stop_socket::{self, Act, ControlReply, StopSocketError};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::time::Duration;

/// How often the service's state is asked for.
const POLL: Duration = Duration::from_millis(500);

/// What the window last learnt of the service.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ServiceState {
    /// `cubeqc status`'s lines (`stop: …`, `mode: …`, `motion since start: N commands`).
    pub lines: Vec<String>,
    /// What Recover moves, in order.
    pub recovery: String,
    /// The stop's state, as the service reports it; None while unknown or without a service.
    pub gate: Option<GateState>,
    /// Whether a service answered (else `lines` come from the record).
    pub answering: bool,
}

/// The viewer's link to the service owning the database.
pub struct ServiceView {
    db: PathBuf,
    pub state: ServiceState,
    polled: mpsc::Receiver<ServiceState>,
    quit: Arc<AtomicBool>,
    /// The act under way and its answer's channel.
    acting: Option<(Act, mpsc::Receiver<String>)>,
    /// The last act's answer (`reset: done`, `recover refused: …`).
    pub answer: Option<String>,
}

impl ServiceView {
    /// Starts polling the service that owns `db`.
    pub fn start(db: &Path) -> std::io::Result<Self> {
        let (tx, polled) = mpsc::channel();
        let quit = Arc::new(AtomicBool::new(false));
        let (q, path) = (quit.clone(), db.to_path_buf());
        std::thread::Builder::new().name("service-status".into()).spawn(move || {
            while !q.load(Ordering::SeqCst) {
                if tx.send(poll(&path)).is_err() {
                    return;
                }
                std::thread::sleep(POLL);
            }
        })?;
        Ok(Self { db: db.to_path_buf(), state: ServiceState::default(), polled, quit, acting: None, answer: None })
    }

    /// Takes what the threads learnt; called once per frame.
    pub fn update(&mut self) {
        while let Ok(s) = self.polled.try_recv() {
            self.state = s;
        }
        if let Some((_, rx)) = &self.acting {
            match rx.try_recv() {
                Ok(line) => {
                    self.answer = Some(line);
                    self.acting = None;
                }
                Err(mpsc::TryRecvError::Empty) => {}
                Err(mpsc::TryRecvError::Disconnected) => {
                    self.answer = Some("the request stopped without an answer".into());
                    self.acting = None;
                }
            }
        }
    }

    /// The act under way, if any.
    pub fn acting(&self) -> Option<Act> {
        self.acting.as_ref().map(|(a, _)| *a)
    }

    /// Sends `act` to the service under the session `token` (None: under the Unix user alone).
    pub fn send(&mut self, act: Act, token: Option<String>) {
        let (tx, rx) = mpsc::channel();
        let db = self.db.clone();
        let spawned = std::thread::Builder::new().name("service-act".into()).spawn(move || {
            let word = act.word_lower();
            let line = match stop_socket::control_as(&db, act, token.as_deref(), Duration::from_secs(600)) {
                Ok(ControlReply::Done(lines)) => {
                    let said: Vec<_> = lines.into_iter().filter(|l| !l.starts_with(stop_socket::GATE_LINE)).collect();
                    if said.is_empty() {
                        format!("{word}: done")
                    } else {
                        format!("{word}: done: {}", said.join("; "))
                    }
                }
                Ok(ControlReply::Refused(why)) => format!("{word} refused: {why}"),
                Err(e) => format!("{word} not sent: {e}"),
            };
            let _ = tx.send(line);
        });
        match spawned {
            Ok(_) => self.acting = Some((act, rx)),
            Err(e) => self.answer = Some(format!("{} could not start its thread: {e}", act.word_lower())),
        }
    }
}

impl Drop for ServiceView {
    fn drop(&mut self) {
        // The thread ends at its next poll; the UI thread does not wait for it.
        self.quit.store(true, Ordering::SeqCst);
    }
}

/// One `STATUS` of the service owning `db`, or the record's word when no service answers.
fn poll(db: &Path) -> ServiceState {
    match stop_socket::control(db, Act::Status, Duration::from_secs(5)) {
        Ok(ControlReply::Done(lines)) => {
            let mut s = ServiceState { answering: true, ..Default::default() };
            for l in lines {
                if let Some(g) = l.strip_prefix(stop_socket::GATE_LINE) {
                    s.gate = GateState::parse(g);
                } else if let Some(r) = l.strip_prefix("recovery moves: ") {
                    s.recovery = r.to_string();
                } else {
                    s.lines.push(l);
                }
            }
            s
        }
        Ok(ControlReply::Refused(why)) => {
            ServiceState { lines: vec![format!("status refused: {why}")], ..Default::default() }
        }
        Err(StopSocketError::NoService { .. }) => {
            let record = crate::station::db::Database::open_read_only(db).and_then(|d| d.stop_status());
            let stop = match record {
                Ok(s) => s.line(),
                Err(e) => format!("stop: unknown ({e})"),
            };
            ServiceState { lines: vec![stop, "mode: no service running".into()], ..Default::default() }
        }
        Err(e) => ServiceState { lines: vec![e.to_string()], ..Default::default() },
    }
}

/// The service's stop state and its buttons, under the top bar of a window viewing a service.
pub fn panel_ui(app: &mut super::CubeqcApp, ui: &mut egui::Ui) {
    use egui::{Color32, RichText};
    let Some(view) = app.service.as_mut() else { return };
    view.update();
    let state = view.state.clone();
    let fill = match state.gate {
        Some(GateState::Latched) => Color32::from_rgb(150, 25, 25),
        Some(GateState::ResetPending) => Color32::from_rgb(150, 95, 10),
        _ => Color32::from_rgb(45, 45, 50),
    };
    let mut asked = None;
    egui::Panel::top("service_view").show(ui, |ui| {
        egui::Frame::new().fill(fill).inner_margin(6.0).show(ui, |ui| {
            ui.set_width(ui.available_width());
            let who = if state.answering { "station service" } else { "station record (no service answers)" };
            ui.label(RichText::new(who).strong().color(Color32::WHITE));
            for l in &state.lines {
                ui.label(RichText::new(l).color(Color32::WHITE));
            }
            if state.gate == Some(GateState::ResetPending) && !state.recovery.is_empty() {
                let text = format!("stopped — reset; press Recover to move: {}", state.recovery);
                ui.label(RichText::new(text).strong().color(Color32::WHITE));
            }
            let idle = view.acting().is_none() && state.answering;
            ui.horizontal(|ui| {
                let stopped = state.lines.iter().any(|l| l == "mode: stopped" || l == "mode: paused");
                let buttons = [
                    (Act::Reset, "Reset stop", state.gate == Some(GateState::Latched)),
                    (Act::Recover, "Recover", state.gate == Some(GateState::ResetPending)),
                    (Act::Start, "Start", state.gate == Some(GateState::Clear) && stopped),
                ];
                for (act, label, shown) in buttons {
                    let b = egui::Button::new(RichText::new(label).size(16.0));
                    if shown && ui.add_enabled(idle, b).on_hover_text(&state.recovery).clicked() {
                        asked = Some(act);
                    }
                }
                if let Some(act) = view.acting() {
                    ui.label(
                        RichText::new(format!("{}: waiting for the service…", act.word_lower())).color(Color32::WHITE),
                    );
                }
            });
            if let Some(a) = &view.answer {
                ui.label(RichText::new(a).color(Color32::WHITE));
            }
        });
    });
    let Some(act) = asked else { return };
    // The service decides; the window refuses at once what it would refuse anyway.
    let role = app.cfg.stop.reset_role();
    let why = app.session.refuse(role, &format!("{} at the station service", act.word_lower()));
    match (why, app.session.service_token.clone()) {
        (Some(why), _) => app.link.refused = Some(why),
        (None, None) => {
            app.link.refused = Some(format!(
                "{}: sign in again: the station service holds no session of this window",
                act.word_lower()
            ))
        }
        (None, Some(token)) => {
            if let Some(v) = app.service.as_mut() {
                v.send(act, Some(token));
            }
        }
    }
}
