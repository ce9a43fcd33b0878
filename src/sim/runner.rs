//! The headless simulated station: `cubeqc run --sim --cubes N`. It plays the operator: triggers a
//! cycle whenever the station is ready, presses EMERGENCY STOP when asked to, acknowledges faults
//! after reporting them (and triggers the cycle again), answers where the arm's cube is by looking
//! at the simulated world, drains the carousel at the end, and checks the database against where
//! the simulated cubes physically went.

use super::station::{open_devices, Place, SimOptions};
use crate::classify::Verdict;
use crate::station::db::{Database, RunCounts};
use crate::station::hooks::Injection;
use crate::station::{controller, Command, CubeState, CycleTiming, Destination, Event, StationConfig};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// What the simulated operator does before a cycle.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RunInjection {
    /// A device fault, armed before the cycle's trigger.
    Device(Injection),
    /// The operator presses EMERGENCY STOP during the cycle, at the moment named.
    EmergencyStop(EstopMoment),
    /// The process is killed (SIGKILL, as `kill -9` or a power cut would end it) during the
    /// cycle, at the moment named: `kill-fetch` (the loading arm holds a fetched cube outside its
    /// zone, as `estop-pick`) or `kill-place` (it is over the carousel placing it, as `estop-load`).
    Kill(EstopMoment),
}

/// The names of the kill moments.
pub const KILL_MOMENTS: [(EstopMoment, &str); 2] =
    [(EstopMoment::Pick, "kill-fetch"), (EstopMoment::Load, "kill-place")];

/// When the simulated operator presses EMERGENCY STOP.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EstopMoment {
    /// `estop`: while the sorting arm moves (robot mode), else while the stage turns.
    ArmOrTurn,
    /// `estop-turn`: while the stage turns.
    Turn,
    /// `estop-load`: while the loading arm is over the carousel.
    Load,
    /// `estop-pick`: while the loading arm holds a cube outside the carousel zone (over the box).
    Pick,
    /// `estop-fetch`: while the loading arm holds a fetched cube outside its zone and the sorting
    /// arm carries a cube to its slot as the stage turns: every mover moving, a cube in each cup.
    Fetch,
    /// `estop-idle`: between cycles.
    Idle,
}

impl EstopMoment {
    pub const ALL: [(EstopMoment, &'static str); 6] = [
        (EstopMoment::ArmOrTurn, "estop"),
        (EstopMoment::Turn, "estop-turn"),
        (EstopMoment::Load, "estop-load"),
        (EstopMoment::Pick, "estop-pick"),
        (EstopMoment::Fetch, "estop-fetch"),
        (EstopMoment::Idle, "estop-idle"),
    ];
}

/// `FAULT@CYCLE` of `cubeqc run --inject`: a device fault or an emergency stop.
pub fn parse_run_injection(s: &str) -> Result<(RunInjection, u64), String> {
    let (k, c) = s.split_once('@').ok_or_else(|| format!("{s:?}: expected FAULT@CYCLE, e.g. stall@12"))?;
    let cycle = c.parse().map_err(|_| format!("{s:?}: the cycle must be a number"))?;
    let kind = match (EstopMoment::ALL.iter().find(|(_, name)| *name == k), KILL_MOMENTS.iter().find(|(_, n)| *n == k))
    {
        (Some((m, _)), _) => RunInjection::EmergencyStop(*m),
        (None, Some((m, _))) => RunInjection::Kill(*m),
        (None, None) => RunInjection::Device(k.parse()?),
    };
    Ok((kind, cycle))
}

/// Every name `--inject` takes.
pub fn injection_names() -> Vec<String> {
    let mut names: Vec<String> = Injection::all().map(|k| k.to_string()).collect();
    names.extend(EstopMoment::ALL.iter().map(|(_, n)| n.to_string()));
    names.extend(KILL_MOMENTS.iter().map(|(_, n)| n.to_string()));
    names
}

/// What the watcher does when the moment comes.
#[derive(Clone)]
enum AtMoment {
    Press(crate::station::EmergencyStop, std::sync::mpsc::Sender<String>),
    /// SIGKILL to this process: nothing of it runs after.
    Kill,
}

/// Presses EMERGENCY STOP (the line comes back on the sender) or kills the process, from a
/// thread of its own, once the simulated world shows the arms in the moment asked for (polled
/// every millisecond of wall time).
fn press_when(world: super::station::SharedWorld, moment: EstopMoment, action: AtMoment) {
    let _ = std::thread::Builder::new().name("sim-operator-estop".into()).spawn(move || {
        let deadline = Instant::now() + Duration::from_secs(120);
        loop {
            let now = {
                let Ok(w) = world.lock() else { return };
                let in_zone = w.zone.as_ref().is_some_and(|z| z.arm_inside(1));
                let sorting_in_zone = w.zone.as_ref().is_some_and(|z| z.arm_inside(0));
                match moment {
                    EstopMoment::Load => in_zone,
                    EstopMoment::Fetch => {
                        let turning = w.zone.as_ref().is_some_and(|z| z.stage_turning());
                        w.loader.held.is_some() && !in_zone && w.held.is_some() && !sorting_in_zone && turning
                    }
                    _ => w.loader.held.is_some() && !in_zone,
                }
            };
            if now {
                match action {
                    AtMoment::Press(estop, tx) => {
                        let _ = tx.send(estop.press_from(crate::station::record::StopSource::Simulation, None).line());
                    }
                    AtMoment::Kill => {
                        // SAFETY: kill(2) on this process's own id; it takes no pointers.
                        unsafe {
                            libc::kill(libc::getpid(), libc::SIGKILL);
                        }
                    }
                }
                return;
            }
            if Instant::now() > deadline {
                return;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    });
}

#[derive(Clone, Debug)]
pub struct RunOptions {
    pub cubes: usize,
    pub db: PathBuf,
    /// What to inject at the given cycle (1-based).
    pub inject: Vec<(RunInjection, u64)>,
    /// Print a line per cube.
    pub verbose: bool,
    /// Forward the record to the fleet's central database while the run goes on.
    pub central: Option<crate::fleet::Central>,
    /// The unattended station: automatic mode until the input box is done (`cubes` is then not
    /// used).
    pub automatic: bool,
}

/// What a headless run did.
#[derive(Clone, Debug, Default)]
pub struct RunReport {
    pub run: i64,
    pub counts: RunCounts,
    /// Database entries that disagree with where the cube physically is (simulation).
    pub misplaced: Vec<String>,
    /// Verdicts that agree with the truth verdict, out of the cubes that rolled and were classified.
    pub truth_agree: usize,
    pub truth_total: usize,
    pub no_roll_flagged: usize,
    /// Cubes that really did not roll (simulation), by database label.
    pub no_roll_truth: Vec<String>,
    /// Labels the station found not rolled.
    pub no_roll_detected: Vec<String>,
    pub faults: Vec<String>,
    pub timings: Vec<CycleTiming>,
    pub wall_s: f64,
    pub recovered: Vec<String>,
    /// Robot mode: cubes placed per slot (index category − 1).
    pub slots: Vec<usize>,
    /// The `emergency stop: …` lines.
    pub estops: Vec<String>,
    /// Replication to the central database, when configured: its state at the end.
    pub central: Option<crate::fleet::ReplicationStatus>,
    /// The input box (unattended station): its name and counts at the end.
    pub input: Option<(String, crate::station::input_box::BoxCounts)>,
    /// Collisions in the zone over the carousel (arm against arm, stage against arm).
    pub collisions: u64,
    /// Frames measured (one per analysed face).
    pub frames_measured: u64,
    /// Buffers the cameras discarded as exposed before the stage's stop.
    pub stale_discarded: u64,
    /// Frames measured that the fake cameras' own truth says were exposed before the stop.
    pub exposed_before_stop: u64,
    /// Frames discarded as not agreeing with the frame before (the cube moving).
    pub moving_discarded: u64,
    /// Damaged frames skipped.
    pub damaged_skipped: u64,
    /// Whether any camera is a fake device (the simulation's truth of its frames is known).
    pub fake_cameras: bool,
}

impl RunReport {
    /// Cubes not accounted for: not sorted or flagged in the database, or not where it says.
    pub fn unaccounted(&self) -> usize {
        self.counts.unaccounted + self.misplaced.len()
    }

    /// `input box: P picked, E empty, F failed[, D dropped]` (unattended station).
    pub fn input_line(&self) -> Option<String> {
        self.input.as_ref().map(|(_, c)| {
            let dropped = if c.dropped > 0 { format!(", {} dropped", c.dropped) } else { String::new() };
            format!("input box: {} picked, {} empty, {} failed{dropped}", c.picked, c.empty, c.failed)
        })
    }

    /// `cameras: F frames measured, S stale frames discarded, M moving frames discarded, D damaged
    /// frames skipped`, and with fake cameras `, E exposed before the stop (simulation truth)`.
    pub fn cameras_line(&self) -> String {
        let truth = if self.fake_cameras {
            format!(", {} exposed before the stop (simulation truth)", self.exposed_before_stop)
        } else {
            String::new()
        };
        format!(
            "cameras: {} frames measured, {} stale frames discarded, {} moving frames discarded, {} damaged frames skipped{truth}",
            self.frames_measured, self.stale_discarded, self.moving_discarded, self.damaged_skipped
        )
    }

    /// The line for scripts.
    pub fn line(&self) -> String {
        format!(
            "run {}: {} cubes, {} acceptable, {} reinspect, {} defective, {} unaccounted",
            self.run,
            self.counts.cubes,
            self.counts.acceptable,
            self.counts.reinspect,
            self.counts.defective,
            self.unaccounted()
        )
    }
}

fn out(verbose: bool, s: &str) {
    if verbose {
        println!("{s}");
    }
}

/// Runs the simulated station headless.
pub fn run(cfg: &StationConfig, opts: &RunOptions) -> anyhow::Result<RunReport> {
    let started = Instant::now();
    let (devices, world) = open_devices(cfg, &SimOptions { cubes: Some(opts.cubes), db: Some(opts.db.clone()) })?;
    let clock = devices.clock.clone();
    let station = controller::spawn(cfg.clone(), devices, &opts.db)?;
    let replication = match &opts.central {
        Some(c) => Some(crate::fleet::Replication::start(crate::fleet::Forwarder::new(
            &cfg.station.name,
            &opts.db,
            c.clone(),
        )?)?),
        None => None,
    };
    let mut last_pending_shown = Instant::now();
    let mut report = RunReport {
        fake_cameras: cfg
            .cameras
            .sources
            .iter()
            .any(|s| matches!(s.kind(), crate::hardware::camera::SourceKind::Fake(_))),
        ..Default::default()
    };
    let mut inject: BTreeMap<u64, Vec<Injection>> = BTreeMap::new();
    let mut estop_at: Vec<u64> = Vec::new();
    let mut estop_later: Vec<(EstopMoment, u64, bool)> = Vec::new();
    for (k, c) in &opts.inject {
        match k {
            RunInjection::Device(d) => inject.entry(*c).or_default().push(*d),
            RunInjection::EmergencyStop(EstopMoment::ArmOrTurn) => estop_at.push(*c),
            RunInjection::EmergencyStop(m) => estop_later.push((*m, *c, false)),
            RunInjection::Kill(m) => estop_later.push((*m, *c, true)),
        }
    }
    let (estop_tx, estop_rx) = std::sync::mpsc::channel::<String>();
    // Presses watched in the world start with their cycle.
    let arm_watchers = |done: u64, later: &mut Vec<(EstopMoment, u64, bool)>| {
        let Some(w) = world.clone() else { return };
        later.retain(|(m, c, kill)| {
            let start = matches!(m, EstopMoment::Load | EstopMoment::Pick | EstopMoment::Fetch) && *c == done + 1;
            if start {
                let action = if *kill {
                    AtMoment::Kill
                } else {
                    AtMoment::Press(station.emergency_stop_handle(), estop_tx.clone())
                };
                press_when(w.clone(), *m, action);
            }
            !start
        });
    };
    arm_watchers(0, &mut estop_later);
    let robot = cfg.robot.enabled;
    // The last cube needs three more cycles to reach the drop.
    let cycles = if opts.cubes == 0 { 0 } else { opts.cubes as u64 + 3 };
    let wait = Duration::from_secs(120);
    let mut cycle = 0u64;
    let mut retries = 0;
    let mut ready_for_trigger = true;
    // Acknowledgements sent, and whether the station waits for one: a fault is acknowledged once
    // the station's status says every earlier acknowledgement was processed, so that two faults of
    // one cycle (an arm error and the EMERGENCY STOP that caused it) cost one retry, not two.
    let mut acks_sent = 0u64;
    let mut after_fault = false;
    // A camera is gone: the simulated operator acknowledges once the station says it is back, and
    // gives up after a minute of station time (a camera gone for good).
    let mut camera_gone: Option<Instant> = None;
    let gone_for_good = Duration::from_secs(60).div_f64(cfg.sim.speed.max(1.0));
    // Automatic mode was ended by an emergency stop: started again after the recovery.
    let mut restart_automatic = false;
    if opts.automatic {
        station.send(Command::Automatic(true));
        ready_for_trigger = false;
    }
    let stopped: (i64, RunCounts) = loop {
        if ready_for_trigger && !opts.automatic {
            if cycle >= cycles {
                station.send(Command::Stop);
                ready_for_trigger = false;
            } else {
                let next = cycle + 1;
                if retries == 0 {
                    for k in inject.remove(&next).unwrap_or_default() {
                        station.send(Command::Inject(k));
                    }
                }
                station.send(Command::Trigger { load: next <= opts.cubes as u64 });
                ready_for_trigger = false;
            }
        }
        if camera_gone.is_some_and(|t| t.elapsed() > gone_for_good) {
            station.send(Command::Stop);
            anyhow::bail!("a camera is gone for good: it did not come back within 60 s (see the fault above)");
        }
        let ev =
            match station.events.recv_timeout(if camera_gone.is_some() { Duration::from_millis(500) } else { wait }) {
                Ok(e) => e,
                Err(_) if camera_gone.is_some() => continue,
                Err(_) => anyhow::bail!("the station sent nothing for {} s (cycle {})", wait.as_secs(), cycle + 1),
            };
        if let Some(r) = replication.as_ref().filter(|_| last_pending_shown.elapsed() > Duration::from_secs(5)) {
            last_pending_shown = Instant::now();
            let s = r.status();
            if s.pending > 0 || !s.connected {
                let why = s.last_error.as_deref().map(|e| format!(" ({e})")).unwrap_or_default();
                out(opts.verbose, &format!("central: {} rows pending{why}", s.pending));
            }
        }
        while let Ok(line) = estop_rx.try_recv() {
            out(true, &line);
            report.estops.push(line);
        }
        match ev {
            Event::StageTurning { cycle: c }
                if estop_later.iter().any(|(m, at, _)| *m == EstopMoment::Turn && *at <= c) =>
            {
                estop_later.retain(|(m, at, _)| !(*m == EstopMoment::Turn && *at <= c));
                // Well into the turn (station time: the board's own clock).
                clock.sleep(Duration::from_millis(cfg.sim.move_ms[0] / 3));
                let line = station.emergency_stop().line();
                out(true, &line);
                report.estops.push(line);
            }
            // The operator presses EMERGENCY STOP while the arm moves (in that cycle, or the first
            // one after it in which the arm picks) …
            Event::ArmMoving { cycle: c, .. } if estop_at.iter().any(|at| *at <= c) => {
                estop_at.retain(|at| *at > c);
                // Pressed once the simulated arm is in motion, by its own state (not after a
                // guessed wall-clock delay, which a loaded machine turns into a press at rest).
                let moving = world.as_ref().and_then(|w| w.lock().ok().and_then(|w| w.zone.clone()));
                let until = Instant::now() + Duration::from_secs(5);
                while let Some(z) = &moving {
                    if z.arm_moving(0) || Instant::now() > until {
                        break;
                    }
                    std::thread::sleep(Duration::from_millis(1));
                }
                let line = station.emergency_stop().line();
                out(true, &line);
                report.estops.push(line);
            }
            // … or, without an arm, well into the stage's turn, in the board's own time.
            Event::StageTurning { cycle: c } if !robot && estop_at.iter().any(|at| *at <= c) => {
                estop_at.retain(|at| *at > c);
                clock.sleep(Duration::from_millis(cfg.sim.move_ms[0] / 3));
                let line = station.emergency_stop().line();
                out(true, &line);
                report.estops.push(line);
            }
            Event::FaceAnalysed { face, .. } => {
                if let Some(info) = face.frame {
                    report.frames_measured += 1;
                    report.stale_discarded += info.stale_discarded as u64;
                    report.moving_discarded += info.moving_discarded as u64;
                    report.damaged_skipped += info.damaged_skipped as u64;
                    let stale = |w: &super::station::SharedWorld, seq| {
                        w.lock().is_ok_and(|w| w.fake_truth.exposed_before_stop(face.camera, seq))
                    };
                    if let (Some(ts), Some(w)) = (info.timestamp_us, world.as_ref()) {
                        if stale(w, ts) {
                            report.exposed_before_stop += 1;
                        }
                    }
                }
            }
            Event::CycleDone { timing, .. } => {
                cycle += 1;
                retries = 0;
                report.timings.push(timing);
                ready_for_trigger = true;
                arm_watchers(cycle, &mut estop_later);
                if estop_later.iter().any(|(m, at, _)| *m == EstopMoment::Idle && *at == cycle) {
                    estop_later.retain(|(m, at, _)| !(*m == EstopMoment::Idle && *at == cycle));
                    let line = station.emergency_stop().line();
                    out(true, &line);
                    report.estops.push(line);
                }
                if opts.automatic {
                    // Faults armed for a cycle go in before it starts.
                    for k in inject.remove(&(cycle + 1)).unwrap_or_default() {
                        station.send(Command::Inject(k));
                    }
                }
            }
            Event::Automatic { on: false, why }
                if why.as_deref() == Some(crate::station::FaultKind::EmergencyStop.as_str()) =>
            {
                out(opts.verbose, "automatic mode off: emergency stop");
                restart_automatic = true;
            }
            Event::Automatic { on: false, why } => {
                out(true, &format!("automatic mode off: {}", why.unwrap_or_default()));
                station.send(Command::Stop);
            }
            Event::LoaderCubeQuestion { position } => {
                // The simulated operator looks into the input box.
                let back = world.as_ref().is_some_and(|w| {
                    w.lock().is_ok_and(|w| w.loader.input.as_ref().is_some_and(|b| b.has_cube(position)))
                });
                let answer =
                    if back { crate::station::LoaderCube::BackInBox } else { crate::station::LoaderCube::Removed };
                out(
                    opts.verbose,
                    &format!(
                        "input position {position}: the operator finds its cube {}",
                        if back { "back in the box" } else { "gone from the box and takes it out" }
                    ),
                );
                station.send(Command::LoaderCubeWas(answer, crate::station::access::Actor::simulated_lead()));
            }
            Event::Fault { cycle: c, kind, text, state_known } => {
                let line = format!(
                    "fault at cycle {c}: {kind}: {text}{}",
                    if state_known { "" } else { " (stage position unknown: the carousel is cleared)" }
                );
                out(opts.verbose, &line);
                if text.contains("): gone from ") {
                    camera_gone = Some(Instant::now());
                }
                report.faults.push(line);
                retries += 1;
                if retries > 4 {
                    station.send(Command::Stop);
                    anyhow::bail!("cycle {} failed {retries} times; giving up", cycle + 1);
                }
                if kind == crate::station::FaultKind::BoxFull {
                    // The simulated operator puts in an empty sorting box.
                    station.send(Command::ReplaceBox { by: crate::station::access::Actor::simulated_lead() });
                }
                if kind == crate::station::FaultKind::RejectBoxFull {
                    // … or empties the reject boxes.
                    for verdict in [Verdict::Reinspect, Verdict::Defective] {
                        station
                            .send(Command::EmptyBox { verdict, by: crate::station::access::Actor::simulated_lead() });
                    }
                }
                after_fault = true;
            }
            Event::Status { mode, acknowledged, .. } if acknowledged == acks_sent => match mode {
                crate::station::Mode::Faulted { kind: crate::station::FaultKind::EmergencyStop, .. } => {
                    // The simulated lead leaves the stop in its two acts: reset, then recover.
                    let by = crate::station::access::Actor::simulated_lead();
                    station.send(Command::ResetStop { by: by.clone(), unix: None });
                    station.send(Command::Recover { by, unix: None });
                    acks_sent += 2;
                }
                crate::station::Mode::Faulted { .. } if camera_gone.is_some() => {}
                crate::station::Mode::Faulted { .. } => {
                    station.send(Command::AcknowledgeFault);
                    acks_sent += 1;
                }
                crate::station::Mode::Ready if after_fault => {
                    after_fault = false;
                    ready_for_trigger = true;
                    if std::mem::take(&mut restart_automatic) {
                        // The third act: start.
                        station.send(Command::Automatic(true));
                    }
                }
                crate::station::Mode::Ready if opts.automatic && cycle == 0 && retries == 0 => {
                    // The first cycle's faults, once the station is up.
                    for k in inject.remove(&1).unwrap_or_default() {
                        station.send(Command::Inject(k));
                    }
                }
                _ => {}
            },
            Event::HeldCubeQuestion { label, slot } => {
                // The simulated operator looks: is that cube in its slot?
                let tag = Database::open_read_only(&opts.db)
                    .and_then(|db| db.cubes(None))
                    .ok()
                    .and_then(|rows| rows.into_iter().find(|c| c.label == label))
                    .and_then(|c| c.tag);
                let in_slot = match (&world, &tag) {
                    (Some(w), Some(tag)) => w.lock().is_ok_and(|w| w.places.get(tag) == Some(&Place::Slot(slot))),
                    _ => false,
                };
                if let (false, Some(w), Some(tag)) = (in_slot, &world, &tag) {
                    if let Ok(mut w) = w.lock() {
                        w.operator_takes_out(tag);
                    }
                }
                let answer = if in_slot { crate::station::HeldCube::InSlot } else { crate::station::HeldCube::Removed };
                out(
                    opts.verbose,
                    &format!(
                        "{label}: the operator finds it {}",
                        if in_slot { "in its slot" } else { "outside the slot and takes it out" }
                    ),
                );
                station.send(Command::HeldCubeWas(answer, crate::station::access::Actor::simulated_lead()));
            }
            Event::Refused { why } => {
                // An acknowledgement that did not clear the fault: the next event is that fault.
                out(opts.verbose, &format!("refused: {why}"));
            }
            Event::CubeClassified { label, result, no_roll, truth: t, destination, detour } => {
                if no_roll {
                    report.no_roll_flagged += 1;
                    report.no_roll_detected.push(label.clone());
                }
                if let Some(t) = t.filter(|_| !no_roll) {
                    report.truth_total += 1;
                    if t == result.verdict {
                        report.truth_agree += 1;
                    }
                }
                // The first reason that gave the verdict (a reinspect reason beside a defect is not it).
                let first = result
                    .reasons
                    .iter()
                    .find(|r| r.verdict == result.verdict)
                    .or(result.reasons.first())
                    .map(|r| format!(" ({})", r.text))
                    .unwrap_or_default();
                let to = match (destination, detour) {
                    (Destination::Box(v), None) if v == result.verdict => String::new(),
                    (d, None) => format!(", sent to {d}"),
                    (d, Some(why)) => format!(", sent to {d}: {why}"),
                };
                out(opts.verbose, &format!("{label} {}{first}{to}", result.verdict));
            }
            Event::CubeSorted { label, destination: Destination::Slot(n) } => {
                out(opts.verbose, &format!("{label} → slot {n}"))
            }
            Event::CubeSorted { label, destination } => out(opts.verbose, &format!("{label} → {destination} box")),
            Event::CubeFlagged { label, note } => out(opts.verbose, &format!("{label} flagged: {note}")),
            Event::Recovered { labels } => {
                out(
                    opts.verbose,
                    &format!(
                        "recovered: {} cube(s) left on the carousel by an interrupted run flagged for reinspection: {}",
                        labels.len(),
                        labels.join(" ")
                    ),
                );
                report.recovered = labels;
            }
            Event::Stopped { run, counts: Some(counts) } => break (run, counts),
            Event::Stopped { run, counts: None } => {
                anyhow::bail!("run {run} ended but its database could not count its cubes (see the messages above)")
            }
            Event::Log { text } if text.starts_with("cannot ") => out(true, &text),
            Event::Log { text } if text.starts_with("camera ") && text.contains(": back at ") => {
                out(true, &text);
                camera_gone = None;
            }
            _ => {}
        }
    };
    station.join();
    report.central = replication.map(|r| r.finish());
    let (run, counts) = stopped;
    report.run = run;
    report.counts = counts;
    // Where did the cubes physically go?
    if let Some(world) = world {
        let (places, not_rolled) = world.lock().map(|w| (w.places.clone(), w.not_rolled.clone())).unwrap_or_default();
        report.collisions = world.lock().ok().and_then(|w| w.zone.as_ref().map(|z| z.collisions())).unwrap_or(0);
        // A cube the station believes on another platform than the one it physically went onto.
        let mismatches = world.lock().map(|w| w.load_mismatches.clone()).unwrap_or_default();
        for (id, said, physically) in mismatches {
            report.misplaced.push(format!("{id}: loaded onto platform {physically}, the station says {said}"));
        }
        let doubles = world.lock().map(|w| w.double_loads.clone()).unwrap_or_default();
        for (id, platform) in doubles {
            report.misplaced.push(format!("{id}: lay on platform {platform} when another cube was put onto it"));
        }
        let db = Database::open_read_only(&opts.db)?;
        for c in db.cubes(Some(run))? {
            let Some(tag) = &c.tag else { continue };
            if not_rolled.contains(tag) {
                report.no_roll_truth.push(c.label.clone());
            }
            let place = places.get(tag);
            let physically = match place {
                Some(Place::Slot(n)) => Destination::slot(*n),
                Some(Place::Box(b)) => b.parse::<Verdict>().ok().map(Destination::Box),
                _ => None,
            };
            let ok = match (c.state, place) {
                (CubeState::Flagged, Some(Place::ClearedForReinspection)) => true,
                (CubeState::Sorted | CubeState::Flagged, Some(Place::Slot(_) | Place::Box(_))) => {
                    physically.is_some() && physically == c.destination
                }
                _ => false,
            };
            if !ok {
                report.misplaced.push(format!(
                    "{} ({tag}): database {} / {}, physically {place:?}",
                    c.label,
                    c.state,
                    c.destination.map(|d| d.to_string()).unwrap_or_else(|| "-".into())
                ));
            }
        }
    }
    report.slots = report.counts.in_slot.clone();
    if let Ok(db) = Database::open_read_only(&opts.db) {
        if let Ok(Some(b)) = db.input_box() {
            report.input = db.input_counts(&b.id, b.shape).ok().map(|c| (b.id, c));
        }
    }
    report.wall_s = started.elapsed().as_secs_f64();
    Ok(report)
}
