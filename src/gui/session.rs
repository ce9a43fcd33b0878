//! Who is at the keyboard: the window starts as an operator (trigger, pause, emergency stop); a lead
//! or an admin signs in for what their role allows and is signed out after a spell without input.
//! Checking a password (Argon2, deliberately slow) and writing the audit row happen on a `sign-in`
//! thread; the UI thread only polls the answer. A window viewing a station service signs in at
//! the service: the service checks the password against its record and holds the session, and
//! the window's Reset, Recover and Start go to it under that session.

use super::CubeqcApp;
use crate::station::access::{AccessError, Actor};
use crate::station::db::Database;
use crate::station::record::{AuditAction, Role};
use egui::RichText;
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// The sign-in dialog and the current session.
pub struct Session {
    pub actor: Actor,
    pub last_input: Instant,
    /// Signed in users are signed out after this long without input.
    pub sign_out_after: Duration,
    pub dialog_open: bool,
    pub name: String,
    pub password: String,
    pub message: Option<String>,
    /// The session token the station service holds for this user (a window viewing a service).
    pub service_token: Option<String>,
    pending: Option<mpsc::Receiver<SignedIn>>,
}

/// A sign-in's answer: the user and the service's session token (when a service checked it).
type SignedIn = Result<(Actor, Option<String>), String>;

impl Default for Session {
    fn default() -> Self {
        Self {
            actor: Actor::operator(),
            last_input: Instant::now(),
            sign_out_after: Duration::from_secs(600),
            dialog_open: false,
            name: String::new(),
            password: String::new(),
            message: None,
            service_token: None,
            pending: None,
        }
    }
}

impl Session {
    pub fn signed_in(&self) -> bool {
        self.actor.role > Role::Operator
    }

    /// A refusal naming who may, or None when the current user may.
    pub fn refuse(&self, needed: Role, action: &str) -> Option<String> {
        crate::station::access::require(&self.actor, needed, action).err().map(|e: AccessError| e.to_string())
    }
}

/// Appends an audit row on a thread of its own (the UI thread never waits on the database).
fn audit_in_background(app: &CubeqcApp, who: Actor, action: AuditAction, object: String, after: String) {
    if app.read_only.is_some() {
        return;
    }
    let path = app.db_path.clone();
    let spawned = std::thread::Builder::new().name("gui-audit".into()).spawn(move || {
        let r = Database::open(&path).and_then(|mut db| db.audit(&who, action, &object, "", &after));
        if let Err(e) = r {
            tracing::warn!("audit row for {action} of {object} not written: {e}");
        }
    });
    if let Err(e) = spawned {
        tracing::warn!("audit thread did not start: {e}");
    }
}

/// Polls the sign-in answer and signs out after inactivity; called once per frame.
pub fn update(app: &mut CubeqcApp, ctx: &egui::Context) {
    if ctx.input(|i| !i.events.is_empty() || i.pointer.is_moving()) {
        app.session.last_input = Instant::now();
    }
    if let Some(rx) = &app.session.pending {
        match rx.try_recv() {
            Ok(Ok((actor, token))) => {
                let at = if token.is_some() { " at the station service" } else { "" };
                app.session.message = Some(format!("signed in as {} ({}){at}", actor.name, actor.role));
                app.session.actor = actor;
                app.session.service_token = token;
                app.session.dialog_open = false;
                app.session.pending = None;
                app.session.last_input = Instant::now();
            }
            Ok(Err(e)) => {
                app.session.message = Some(e);
                app.session.pending = None;
            }
            Err(mpsc::TryRecvError::Empty) => {}
            Err(mpsc::TryRecvError::Disconnected) => {
                app.session.message = Some("sign-in stopped without an answer".into());
                app.session.pending = None;
            }
        }
    }
    if app.session.signed_in() && app.session.last_input.elapsed() >= app.session.sign_out_after {
        sign_out(app, "no input for a while");
    }
}

pub fn sign_out(app: &mut CubeqcApp, why: &str) {
    let who = std::mem::replace(&mut app.session.actor, Actor::operator());
    if let Some(token) = app.session.service_token.take() {
        let db = app.db_path.clone();
        let spawned = std::thread::Builder::new().name("sign-out".into()).spawn(move || {
            if let Err(e) = crate::station::stop_socket::sign_out(&db, &token) {
                tracing::warn!("the service's session was not ended: {e}");
            }
        });
        if let Err(e) = spawned {
            tracing::warn!("sign-out thread did not start: {e}");
        }
    }
    app.session.message = Some(format!("{} signed out ({why})", who.name));
    audit_in_background(app, who.clone(), AuditAction::SignOut, who.name.clone(), why.to_string());
}

/// Starts checking the typed name and password on the `sign-in` thread.
fn start_sign_in(app: &mut CubeqcApp) {
    let (tx, rx) = mpsc::channel();
    let name = app.session.name.trim().to_string();
    let password = std::mem::take(&mut app.session.password);
    let path = app.db_path.clone();
    let read_only = app.read_only.is_some();
    let spawned = std::thread::Builder::new().name("sign-in".into()).spawn(move || {
        use crate::station::stop_socket::{sign_in, StopSocketError};
        // Viewing a service: the service checks the password and holds the session. Without one
        // (another window owns the record) the record read here checks it.
        let at_service = if read_only { Some(sign_in(&path, &name, &password)) } else { None };
        let answer = match at_service {
            Some(Ok(Ok((token, actor)))) => Ok((actor, Some(token))),
            Some(Ok(Err(why))) => Err(why),
            Some(Err(e)) if !matches!(e, StopSocketError::NoService { .. }) => Err(e.to_string()),
            _ => {
                let db = if read_only { Database::open_read_only(&path) } else { Database::open(&path) };
                db.and_then(|mut db| db.sign_in(&name, &password))
                    .map_err(|e| e.to_string())
                    .and_then(|r| r.map_err(|e| e.to_string()))
                    .map(|actor| (actor, None))
            }
        };
        let _ = tx.send(answer); // the window may have closed meanwhile
    });
    match spawned {
        Ok(_) => {
            app.session.pending = Some(rx);
            app.session.message = Some("checking…".into());
        }
        Err(e) => app.session.message = Some(format!("sign-in thread did not start: {e}")),
    }
}

/// The session's corner of the top bar: who is signed in, and the button to change it.
pub fn session_ui(app: &mut CubeqcApp, ui: &mut egui::Ui) {
    if app.session.signed_in() {
        if ui.button("Sign out").clicked() {
            sign_out(app, "signed out");
        }
        ui.label(RichText::new(format!("{} ({})", app.session.actor.name, app.session.actor.role)).strong());
    } else {
        if ui.button("Sign in").on_hover_text("Leads: reinspection, box, arm faults; admins: settings, users").clicked()
        {
            app.session.dialog_open = true;
        }
        ui.label("operator");
    }
}

/// The sign-in dialog, when open.
pub fn sign_in_window_ui(app: &mut CubeqcApp, ctx: &egui::Context) {
    if !app.session.dialog_open {
        return;
    }
    let mut open = true;
    egui::Window::new("Sign in as a lead or admin").collapsible(false).resizable(false).open(&mut open).show(
        ctx,
        |ui| {
            egui::Grid::new("sign_in_grid").num_columns(2).show(ui, |ui| {
                ui.label("name");
                ui.add(egui::TextEdit::singleline(&mut app.session.name).id_salt("sign_in_name"));
                ui.end_row();
                ui.label("password");
                let pw = ui.add(
                    egui::TextEdit::singleline(&mut app.session.password).password(true).id_salt("sign_in_password"),
                );
                ui.end_row();
                let enter = pw.lost_focus() && ui.input(|i| i.key_pressed(egui::Key::Enter));
                let busy = app.session.pending.is_some();
                if (ui.add_enabled(!busy, egui::Button::new("Sign in")).clicked() || enter) && !busy {
                    start_sign_in(app);
                }
                ui.end_row();
            });
            if let Some(m) = &app.session.message {
                ui.label(m);
            }
        },
    );
    if !open {
        app.session.dialog_open = false;
        app.session.password.clear();
    }
}
