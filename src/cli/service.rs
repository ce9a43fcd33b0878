//! `service`: the unattended station headless, as systemd runs it (`assets/cubeqc.service`): the
//! station of the configuration (hardware, or the simulated station) in automatic mode until the
//! input box is done. Events go to standard output (the journal). SIGTERM stops it cleanly: no
//! more loading, the cubes on the carousel are finished (or, when the station is faulted, flagged
//! for reinspection), the run ended, exit 0. A fault waits for a person: it is recorded and the
//! notify command called; `systemctl restart cubeqc` after the cause is fixed carries on where the
//! record says.

use super::*;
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
    let (devices, _world) = crate::sim::station::open_devices(&cfg, &sim)?;
    let station = crate::station::controller::spawn(cfg.clone(), devices, &db)?;
    // `cubeqc estop --db DB` from another process; the board's stop chain presses the same stop.
    let stop_socket = crate::station::stop_socket::StopSocket::start(&db, station.emergency_stop_handle())?;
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
    let mut pending: Option<(TriggerRequest, Vec<String>)> = None;
    let mut finishing_since: Option<Instant> = None;
    let mut faulted = false;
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
        while let Ok(reply) = triggers.try_recv() {
            if pending.is_some() {
                let _ = reply.send(TriggerReply::Refused("a cycle is running".into()));
            } else if finishing_since.is_some() {
                let _ = reply.send(TriggerReply::Refused("the service is stopping".into()));
            } else {
                station.send(StationCommand::Trigger { load: true });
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
                if let Some((reply, _)) = pending.take() {
                    let _ = reply.send(TriggerReply::Refused(why));
                }
            }
            Event::CubeFlagged { label, note } => println!("{label} flagged: {note}"),
            Event::Fault { cycle, kind, text, .. } => {
                faulted = true;
                if let Some((reply, _)) = pending.take() {
                    let _ = reply.send(TriggerReply::Refused(format!("fault at cycle {cycle}: {kind}: {text}")));
                }
                println!(
                    "fault at cycle {cycle}: {kind}: {text} (waiting for a person: fix it, then restart the service)"
                );
            }
            Event::Status { mode: Mode::Faulted { .. }, .. } => faulted = true,
            Event::Status { mode: Mode::Ready, .. } if !automatic && trigger_socket.is_none() => {
                let s = TriggerSocket::start(&db, trigger_tx.clone(), Duration::from_secs(120))?;
                println!("trigger: load a cube, then `cubeqc trigger --db {}` ({})", db.display(), s.path().display());
                trigger_socket = Some(s);
            }
            // The log line says why.
            Event::Automatic { on: false, .. } if automatic => station.send(StationCommand::Stop),
            Event::InputBox { id, counts, .. } if counts.to_go == 0 => println!("{}", counts.line(&id)),
            Event::Notified { kind, outcome, .. } => println!("notify ({kind}): {outcome}"),
            Event::LoaderCubeQuestion { position } => println!(
                "the loading arm was taking the cube at {position}: answer where it is in the window, then restart"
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
