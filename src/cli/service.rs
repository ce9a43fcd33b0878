//! `service`: the unattended station headless, as systemd runs it (`assets/cubeqc.service`): the
//! station of the configuration (hardware, or the simulated station) in automatic mode until the
//! input box is done. Events go to standard output (the journal). SIGTERM stops it cleanly: no
//! more loading, the cubes on the carousel are finished (or, when the station is faulted, flagged
//! for reinspection), the run ended, exit 0. A fault waits for a person: it is recorded and the
//! notify command called; `systemctl restart cubeqc` after the cause is fixed carries on where the
//! record says.

use super::*;
use crate::station::access::Actor;
use crate::station::local_socket::Peer;
use crate::station::record::{FaultKind, Role};
use crate::station::stop_socket::{Act, ControlReply, ControlRequest, GATE_LINE};
use crate::station::trigger_socket::{TriggerReply, TriggerRequest, TriggerSocket};
use crate::station::{Command as StationCommand, Event, Mode};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Debug, Clone, clap::Args)]
pub struct ServiceArgs {
    /// The station configuration.
    #[arg(long, default_value = "config/station.toml")]
    pub config: PathBuf,
    /// Results database (default: storage.database of the configuration).
    #[arg(long)]
    pub db: Option<PathBuf>,
    /// Folder for archived images (default: storage.images).
    #[arg(long)]
    pub images: Option<PathBuf>,
    /// How long SIGTERM waits for the carousel to be finished before the rest is flagged.
    #[arg(long, default_value_t = 90)]
    pub finish_s: u64,
    /// Run the simulated station (`simulate = true`); without it such a configuration is refused,
    /// so that an installed service never screens simulated cubes into a production record.
    #[arg(long)]
    pub sim: bool,
}

/// Why a configuration cannot run as the service: the key to set, in the product's words.
fn cannot_run(cfg: &crate::station::StationConfig, path: &std::path::Path, sim: bool) -> Option<String> {
    let file = path.display();
    if cfg.simulate && !sim {
        return Some(format!(
            "{file}: simulate = true: the service runs the station's hardware; set simulate = false with \
             [board] port and the six [cameras] sources (docs/commissioning.md), or pass --sim for the simulated station"
        ));
    }
    None
}

pub(super) fn run_service(a: ServiceArgs) -> anyhow::Result<ExitCode> {
    let mut cfg = station_config(&a.config)?;
    if let Some(i) = a.images {
        cfg.storage.images = i;
    }
    if let Some(why) = cannot_run(&cfg, &a.config, a.sim) {
        eprintln!("cubeqc: error: {why} (not restarted until the file is fixed)");
        return Ok(ExitCode::from(EXIT_CANNOT_RUN));
    }
    let db = a.db.unwrap_or_else(|| cfg.storage.database.clone());
    let term = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register(signal, term.clone()).context("installing the SIGTERM handler")?;
    }
    let sim = crate::sim::station::SimOptions { cubes: None, db: Some(db.clone()) };
    let devices = crate::station::devices::open_station(&cfg, Some(&sim))?;
    let station = crate::station::controller::spawn(cfg.clone(), devices, &db)?;
    // `cubeqc estop --db DB` (and status, reset, recover, start) from another process; the
    // board's stop chain presses the same stop.
    let (control_tx, controls) = std::sync::mpsc::channel::<ControlRequest>();
    let stop_socket = crate::station::stop_socket::StopSocket::start(
        &db,
        station.emergency_stop_handle(),
        control_tx,
        Duration::from_secs(600),
    )?;
    let reset_role = cfg.stop.reset_role();
    println!(
        "cubeqc {} service: station {}, database {}, {}",
        crate::VERSION,
        cfg.station.name,
        db.display(),
        if cfg.simulate { "simulated devices" } else { "hardware" }
    );
    println!("emergency stop: `cubeqc estop --db {}` ({})", db.display(), stop_socket.path().display());
    // With the loading arm the station runs in automatic mode; without it (a valve-only or a
    // sorting-arm-only station, loaded by hand) each cycle waits for `cubeqc trigger`.
    let automatic = cfg.loader.enabled;
    let (trigger_tx, triggers) = std::sync::mpsc::channel::<TriggerRequest>();
    // The trigger socket opens once the station first reports ready: a trigger is never sent to
    // a station still starting.
    let mut trigger_socket: Option<TriggerSocket> = None;
    if automatic {
        station.send(StationCommand::Automatic(true));
    }
    // The trigger waiting for its cycle's end, and what that cycle sorted.
    let mut pending: Option<(std::sync::mpsc::Sender<TriggerReply>, Vec<String>)> = None;
    let mut finishing_since: Option<Instant> = None;
    let mut faulted = false;
    // What the station last said, for STATUS; a reset or recover waiting for its command's end
    // (the controller's count of them), with a refusal seen meanwhile; a start waiting.
    let mut state = Seen::default();
    let mut acting: Option<(u64, std::sync::mpsc::Sender<ControlReply>, Option<String>)> = None;
    let mut starting: Option<std::sync::mpsc::Sender<ControlReply>> = None;
    let mut answering: Option<(std::sync::mpsc::Sender<ControlReply>, Option<String>)> = None;
    let counts = loop {
        if term.load(Ordering::SeqCst) && finishing_since.is_none() {
            println!("SIGTERM: no more loading; finishing the cubes on the carousel");
            finishing_since = Some(Instant::now());
            if faulted || !automatic {
                station.send(StationCommand::Stop);
            } else {
                station.send(StationCommand::Automatic(false));
            }
        }
        if finishing_since.is_some_and(|t| t.elapsed() > Duration::from_secs(a.finish_s)) {
            println!("the carousel was not finished in {} s: the rest is flagged for reinspection", a.finish_s);
            station.send(StationCommand::Stop);
            finishing_since = Some(Instant::now() + Duration::from_secs(3600));
        }
        while let Ok(req) = controls.try_recv() {
            let who = match &req.session {
                Some(s) => format!("{} (signed in at a window of Unix user {})", s.name, req.peer.login()),
                None => format!("Unix user {}", req.peer.login()),
            };
            match req.act {
                Act::Status => {
                    let _ = req.reply.send(ControlReply::Done(state.lines()));
                }
                Act::Reset | Act::Recover if acting.is_some() => {
                    let _ = req.reply.send(ControlReply::Refused("a reset or recover is under way".into()));
                }
                Act::Reset | Act::Recover => match actor_for(&db, &req.peer, req.session.as_ref(), reset_role) {
                    Ok(by) => {
                        println!("{} requested by {who}, acting as {}", req.act.word_lower(), by.name);
                        let unix = Some(req.peer.login());
                        let cmd = if req.act == Act::Reset {
                            StationCommand::ResetStop { by, unix }
                        } else {
                            StationCommand::Recover { by, unix }
                        };
                        station.send(cmd);
                        state.acks_asked += 1;
                        acting = Some((state.acks_asked, req.reply, None));
                    }
                    Err(why) => {
                        println!("{} refused for {who}: {why}", req.act.word_lower());
                        let _ = req.reply.send(ControlReply::Refused(why));
                    }
                },
                Act::Answer(back) => match actor_for(&db, &req.peer, req.session.as_ref(), Role::Lead) {
                    Ok(by) => {
                        println!("the loading arm's cube answered by {who}, acting as {}", by.name);
                        let answer = if back {
                            crate::station::LoaderCube::BackInBox
                        } else {
                            crate::station::LoaderCube::Removed
                        };
                        station.send(StationCommand::LoaderCubeWas(answer, by));
                        answering = Some((req.reply, None));
                    }
                    Err(why) => {
                        let _ = req.reply.send(ControlReply::Refused(why));
                    }
                },
                Act::Start => match actor_for(&db, &req.peer, req.session.as_ref(), reset_role) {
                    Err(why) => {
                        let _ = req.reply.send(ControlReply::Refused(why));
                    }
                    Ok(by) if automatic => {
                        println!("start requested by {who}, acting as {}", by.name);
                        station.send(StationCommand::Automatic(true));
                        starting = Some(req.reply);
                    }
                    Ok(_) => {
                        let _ = req.reply.send(match &state.mode {
                            Some(Mode::Ready) => ControlReply::Done(vec![format!(
                                "ready: load a cube, then `cubeqc trigger --db {}`",
                                db.display()
                            )]),
                            m => ControlReply::Refused(format!("not ready: {}", mode_words(m.as_ref()))),
                        });
                    }
                },
            }
        }
        while let Ok(TriggerRequest { peer, reply }) = triggers.try_recv() {
            let acting = actor_for(&db, &peer, None, Role::Operator);
            if let Err(why) = &acting {
                let why = why.clone();
                println!("trigger refused for Unix user {}: {why}", peer.login());
                let _ = reply.send(TriggerReply::Refused(why));
            } else if pending.is_some() {
                let _ = reply.send(TriggerReply::Refused("a cycle is running".into()));
            } else if finishing_since.is_some() {
                let _ = reply.send(TriggerReply::Refused("the service is stopping".into()));
            } else {
                println!("trigger by Unix user {}", peer.login());
                let by = acting.map(|a| a.name).unwrap_or_default();
                station.send(StationCommand::TriggerBy { unix: peer.login(), by });
                pending = Some((reply, Vec::new()));
            }
        }
        let Ok(ev) = station.events.recv_timeout(Duration::from_millis(50)) else { continue };
        match ev {
            Event::CubeSorted { label, destination } => {
                println!("{label} → {destination}");
                if let Some((_, lines)) = pending.as_mut() {
                    lines.push(format!("{label} → {destination}"));
                }
            }
            Event::CycleDone { cycle, .. } => {
                if let Some((reply, lines)) = pending.take() {
                    let what = if lines.is_empty() {
                        "no cube reached a box yet (a cube is sorted two cycles after its load)".to_string()
                    } else {
                        lines.join("; ")
                    };
                    let _ = reply.send(TriggerReply::Done(format!("cycle {cycle}: {what}")));
                }
            }
            Event::Refused { why } => {
                println!("refused: {why}");
                if let Some((_, _, seen)) = acting.as_mut() {
                    seen.get_or_insert(why.clone());
                }
                if let Some((_, seen)) = answering.as_mut() {
                    seen.get_or_insert(why.clone());
                }
                if let Some(reply) = starting.take() {
                    let _ = reply.send(ControlReply::Refused(why.clone()));
                }
                if let Some((reply, _)) = pending.take() {
                    let _ = reply.send(TriggerReply::Refused(why));
                }
            }
            Event::Stop(view) => {
                if state.stop.as_ref().map(|v| &v.line) != Some(&view.line) {
                    println!("{}", view.line);
                }
                state.stop = Some(view);
            }
            Event::CubeFlagged { label, note } => println!("{label} flagged: {note}"),
            Event::Fault { cycle, kind, text, .. } => {
                faulted = true;
                if finishing_since.is_some() {
                    // Stopping already (SIGTERM came before the fault reached this loop): the
                    // carousel is not finished by a faulted station; the rest is flagged.
                    station.send(StationCommand::Stop);
                }
                if let Some((reply, _)) = pending.take() {
                    let _ = reply.send(TriggerReply::Refused(format!("fault at cycle {cycle}: {kind}: {text}")));
                }
                if let Some((_, _, seen)) = acting.as_mut() {
                    seen.get_or_insert(format!("{kind}: {text}"));
                }
                if kind == FaultKind::EmergencyStop {
                    println!(
                        "fault at cycle {cycle}: {kind}: {text} (waiting for a person: `cubeqc reset --db {0}`, then \
                         `cubeqc recover --db {0}`, then `cubeqc start --db {0}`)",
                        db.display()
                    );
                } else {
                    println!(
                        "fault at cycle {cycle}: {kind}: {text} (waiting for a person: fix it, then restart the service)"
                    );
                }
            }
            Event::Status { mode, acknowledged, .. } => {
                faulted = matches!(mode, Mode::Faulted { .. });
                state.mode = Some(mode.clone());
                if let Some((reply, seen)) = answering.take() {
                    let _ = reply.send(match seen {
                        Some(why) => ControlReply::Refused(why),
                        None => ControlReply::Done(vec!["answer recorded".into()]),
                    });
                }
                if acting.as_ref().is_some_and(|(n, _, _)| acknowledged >= *n) {
                    if let Some((_, reply, seen)) = acting.take() {
                        let _ = reply.send(match (seen, &mode) {
                            (Some(why), _) => ControlReply::Refused(why),
                            (None, _) => ControlReply::Done(state.lines()),
                        });
                    }
                }
                if matches!(mode, Mode::Ready) && !automatic && trigger_socket.is_none() {
                    let s = TriggerSocket::start(&db, trigger_tx.clone(), Duration::from_secs(120))?;
                    println!(
                        "trigger: load a cube, then `cubeqc trigger --db {}` ({})",
                        db.display(),
                        s.path().display()
                    );
                    trigger_socket = Some(s);
                }
            }
            Event::Automatic { on: true, .. } => {
                if let Some(reply) = starting.take() {
                    let _ = reply.send(ControlReply::Done(vec!["automatic mode on".into()]));
                }
            }
            // An emergency stop ended automatic mode: the service waits for `cubeqc start`.
            Event::Automatic { on: false, why } if why.as_deref() == Some(FaultKind::EmergencyStop.as_str()) => {}
            // The log line says why.
            Event::Automatic { on: false, .. } if automatic => station.send(StationCommand::Stop),
            Event::InputBox { id, counts, .. } if counts.to_go == 0 => println!("{}", counts.line(&id)),
            Event::Notified { kind, outcome, .. } => println!("notify ({kind}): {outcome}"),
            Event::LoaderCubeQuestion { position } => println!(
                "the loading arm was taking the cube at {position}: a lead answers where it is \
                 (`cubeqc input answer --db {} back|removed`, or in the window)",
                db.display()
            ),
            Event::EmergencyStopped(report) => println!("{}", report.line()),
            Event::Log { text } => println!("{text}"),
            Event::Stopped { run, counts } => break (run, counts),
            _ => {}
        }
    };
    station.join();
    drop(trigger_socket);
    drop(stop_socket);
    let (run, counts) = counts;
    match counts {
        Some(c) => println!(
            "run {run}: {} cubes, {} acceptable, {} reinspect, {} defective, {} unaccounted",
            c.cubes, c.acceptable, c.reinspect, c.defective, c.unaccounted
        ),
        None => println!("run {run} ended; its database could not count its cubes"),
    }
    Ok(ExitCode::SUCCESS)
}

/// What the service last heard from its station, for `cubeqc status`.
#[derive(Default)]
struct Seen {
    mode: Option<Mode>,
    stop: Option<crate::station::StopView>,
    /// Resets and recovers sent to the controller (its `acknowledged` count follows them).
    acks_asked: u64,
}

impl Seen {
    fn lines(&self) -> Vec<String> {
        let stop = self.stop.as_ref();
        vec![
            stop.map_or_else(|| "stop: not yet known".to_string(), |v| v.line.clone()),
            format!("mode: {}", mode_words(self.mode.as_ref())),
            format!("motion since start: {} commands", stop.map_or(0, |v| v.motion_commands)),
            format!("recovery moves: {}", stop.map_or_else(String::new, |v| v.recovery.clone())),
            format!("{GATE_LINE}{}", stop.map_or("unknown", |v| v.gate.as_str())),
        ]
    }
}

fn mode_words(mode: Option<&Mode>) -> String {
    match mode {
        None => "starting".into(),
        Some(Mode::Ready) => "ready".into(),
        Some(Mode::Busy) => "busy".into(),
        Some(Mode::Paused) => "paused".into(),
        Some(Mode::Stopped) => "stopped".into(),
        Some(Mode::Faulted { kind, text, .. }) => format!("{kind} fault: {text}"),
    }
}

/// The station user a request acts as, refused without the role `needed`: the user of its session
/// (checked by this service at sign-in), else the station user the Unix user is linked to. Root
/// and the service's own user act as admin.
fn actor_for(db: &std::path::Path, peer: &Peer, session: Option<&Actor>, needed: Role) -> Result<Actor, String> {
    let login = peer.login();
    if let Some(actor) = session {
        crate::station::access::require(actor, needed, "this").map_err(|e| format!("{}: {e}", actor.name))?;
        return Ok(actor.clone());
    }
    if peer.uid == 0 || peer.uid == crate::station::local_socket::own_uid() {
        return Ok(Actor { name: format!("{login} (service user)"), role: Role::Admin });
    }
    let record = crate::station::db::Database::open_read_only(db).map_err(|e| e.to_string())?;
    let actor = record.user_for_unix(&login).map_err(|e| e.to_string())?.ok_or_else(|| {
        format!("the Unix user {login} is linked to no station user (`cubeqc user link NAME --unix {login}`)")
    })?;
    crate::station::access::require(&actor, needed, "this").map_err(|e| format!("{} ({login}): {e}", actor.name))?;
    Ok(actor)
}

#[derive(Debug, Clone, clap::Args)]
pub struct EstopArgs {
    /// The results database of the running service to stop.
    #[arg(long)]
    pub db: PathBuf,
}

/// `cubeqc estop --db PATH`: the service owning PATH presses EMERGENCY STOP; prints its report.
/// Exit 0 when every mover confirmed it stopped, 1 when one did not, 2 when no service answered.
pub(super) fn run_estop(a: EstopArgs) -> anyhow::Result<ExitCode> {
    let (line, confirmed) = crate::station::stop_socket::request(&a.db)?;
    println!("{line}");
    Ok(if confirmed { ExitCode::SUCCESS } else { ExitCode::from(1) })
}

#[derive(Debug, Clone, clap::Args)]
pub struct TriggerArgs {
    /// The results database of the running service to trigger.
    #[arg(long)]
    pub db: PathBuf,
    /// How long to wait for the cycle to end.
    #[arg(long, default_value_t = 120)]
    pub wait_s: u64,
}

/// `cubeqc trigger --db PATH`: one cycle of the headless service owning PATH (the operator loaded
/// a cube); prints what the cycle did. Exit 0 when it ran, 1 when it was refused or faulted, 2 when
/// no service answered.
pub(super) fn run_trigger(a: TriggerArgs) -> anyhow::Result<ExitCode> {
    match crate::station::trigger_socket::request(&a.db, Duration::from_secs(a.wait_s))? {
        TriggerReply::Done(text) => {
            println!("{text}");
            Ok(ExitCode::SUCCESS)
        }
        TriggerReply::Refused(why) => {
            println!("refused: {why}");
            Ok(ExitCode::from(1))
        }
    }
}

#[derive(Debug, Clone, clap::Args)]
pub struct StopActArgs {
    /// The results database of the station service.
    #[arg(long)]
    pub db: PathBuf,
    /// How long to wait for the service's answer (a recovery moves at reduced speed).
    #[arg(long, default_value_t = 600)]
    pub wait_s: u64,
}

/// `cubeqc status --db PATH`: the stop state, the mode and the motion commands since start, from
/// the service (or from the record when none runs). Exit 0.
pub(super) fn run_status(a: StopActArgs) -> anyhow::Result<ExitCode> {
    use crate::station::stop_socket::{control, StopSocketError};
    match control(&a.db, Act::Status, Duration::from_secs(a.wait_s.min(30))) {
        Ok(ControlReply::Done(lines)) => {
            // The gate's word is for the window; the stop line says the same in words.
            for l in lines.iter().filter(|l| !l.starts_with(GATE_LINE)) {
                if l.starts_with("recovery moves: ") && l.ends_with(": ") {
                    continue;
                }
                println!("{l}");
            }
        }
        Ok(ControlReply::Refused(why)) => println!("refused: {why}"),
        Err(StopSocketError::NoService { .. }) => {
            let record = crate::station::db::Database::open_read_only(&a.db)?;
            println!("{}", record.stop_status()?.line());
            println!("mode: no service running");
            println!("motion since start: no service running");
        }
        Err(e) => return Err(e.into()),
    }
    Ok(ExitCode::SUCCESS)
}

/// `cubeqc reset`, `recover`, `start --db PATH`: one act of leaving an emergency stop, asked of
/// the service under the Unix user who runs it. Exit 0 when done, 1 when refused, 2 without a
/// service.
pub(super) fn run_stop_act(act: Act, a: StopActArgs) -> anyhow::Result<ExitCode> {
    use crate::station::stop_socket::control;
    let wait = Duration::from_secs(a.wait_s);
    if act == Act::Recover {
        // What will move, before it moves.
        if let ControlReply::Done(lines) = control(&a.db, Act::Status, wait)? {
            if let Some(plan) = lines.iter().find_map(|l| l.strip_prefix("recovery moves: ")) {
                println!("recover: {plan}");
            }
        }
    }
    match control(&a.db, act, wait)? {
        ControlReply::Done(lines) => {
            for l in lines.iter().filter(|l| !l.starts_with("recovery moves: ") && !l.starts_with(GATE_LINE)) {
                println!("{l}");
            }
            Ok(ExitCode::SUCCESS)
        }
        ControlReply::Refused(why) => {
            println!("{} refused: {why}", act.word_lower());
            Ok(ExitCode::from(1))
        }
    }
}
