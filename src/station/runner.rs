//! The headless station: `cubeqc run --sim --cubes N`. It plays the operator: triggers a cycle
//! whenever the station is ready, acknowledges faults after reporting them (and triggers the cycle
//! again), drains the carousel at the end, and checks the database against where the simulated
//! cubes physically went.

use super::config::StationConfig;
use super::db::{Database, RunCounts};
use super::devices::{self, SimOptions};
use super::{controller, Command, CycleTiming, Event};
use crate::sim::station::{FaultKind, Place};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

#[derive(Clone, Debug)]
pub struct RunOptions {
    pub cubes: usize,
    pub db: PathBuf,
    /// Faults to inject before the given cycle (1-based).
    pub inject: Vec<(FaultKind, u64)>,
    /// Simulated arm faults to inject before the given cycle.
    pub inject_arm: Vec<(crate::sim::arm::ArmFault, u64)>,
    /// Print a line per cube.
    pub verbose: bool,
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
    pub slots: Vec<u32>,
}

impl RunReport {
    /// Cubes not accounted for: not sorted or flagged in the database, or not where it says.
    pub fn unaccounted(&self) -> usize {
        self.counts.unaccounted + self.misplaced.len()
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
    let devices = devices::open(cfg, &SimOptions { cubes: Some(opts.cubes) })?;
    let world = devices.world.clone();
    let station = controller::spawn(cfg.clone(), devices, &opts.db)?;
    let mut report = RunReport::default();
    let mut inject: BTreeMap<u64, Vec<FaultKind>> = BTreeMap::new();
    for (k, c) in &opts.inject {
        inject.entry(*c).or_default().push(*k);
    }
    // The last cube needs three more cycles to reach the drop.
    let cycles = if opts.cubes == 0 { 0 } else { opts.cubes as u64 + 3 };
    let wait = Duration::from_secs(120);
    let mut cycle = 0u64;
    let mut retries = 0;
    let mut ready_for_trigger = true;
    let stopped: (i64, RunCounts) = loop {
        if ready_for_trigger {
            if cycle >= cycles {
                station.send(Command::Stop);
                ready_for_trigger = false;
            } else {
                let next = cycle + 1;
                if retries == 0 {
                    for k in inject.remove(&next).unwrap_or_default() {
                        station.send(Command::Inject(k));
                    }
                    for (f, _) in opts.inject_arm.iter().filter(|(_, c)| *c == next) {
                        station.send(Command::InjectArm(*f));
                    }
                }
                station.send(Command::Trigger { load: next <= opts.cubes as u64 });
                ready_for_trigger = false;
            }
        }
        let ev = match station.events.recv_timeout(wait) {
            Ok(e) => e,
            Err(_) => anyhow::bail!("the station sent nothing for {} s (cycle {})", wait.as_secs(), cycle + 1),
        };
        match ev {
            Event::CycleDone { timing, .. } => {
                cycle += 1;
                retries = 0;
                report.timings.push(timing);
                ready_for_trigger = true;
            }
            Event::Fault { cycle: c, kind, text, state_known } => {
                let line = format!(
                    "fault at cycle {c}: {kind}: {text}{}",
                    if state_known { "" } else { " (stage position unknown: the carousel is cleared)" }
                );
                out(opts.verbose, &line);
                report.faults.push(line);
                retries += 1;
                if retries > 3 {
                    station.send(Command::Stop);
                    anyhow::bail!("cycle {} failed {retries} times; giving up", cycle + 1);
                }
                if kind == "box full" {
                    // The simulated operator puts in an empty sorting box.
                    station.send(Command::ReplaceBox);
                }
                station.send(Command::AcknowledgeFault);
                ready_for_trigger = true;
            }
            Event::HeldCubeQuestion { label, slot } => {
                // The simulated operator looks: is the cube in its slot?
                let in_slot = world
                    .as_ref()
                    .is_some_and(|w| w.lock().is_ok_and(|w| w.held.is_none() && w.last_released_slot == Some(slot)));
                let answer = if in_slot { super::HeldCube::InSlot } else { super::HeldCube::Removed };
                out(
                    opts.verbose,
                    &format!(
                        "{label}: the operator finds it {}",
                        if in_slot { "in its slot" } else { "outside the slot and takes it out" }
                    ),
                );
                station.send(Command::HeldCubeWas(answer));
            }
            Event::Refused { why } => {
                // An acknowledgement that did not clear the fault: the next event is that fault.
                out(opts.verbose, &format!("refused: {why}"));
            }
            Event::CubeClassified { label, result, no_roll, truth: t, .. } => {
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
                let first = result.reasons.first().map(|r| format!(" ({})", r.text)).unwrap_or_default();
                out(opts.verbose, &format!("{label} {}{first}", result.verdict));
            }
            Event::CubeSorted { label, box_name } => out(opts.verbose, &format!("{label} → {box_name} box")),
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
            Event::Stopped { run, counts } => break (run, counts),
            _ => {}
        }
    };
    station.join();
    let (run, counts) = stopped;
    report.run = run;
    report.counts = counts;
    // Where did the cubes physically go?
    if let Some(world) = world {
        let (places, not_rolled) = world.lock().map(|w| (w.places.clone(), w.not_rolled.clone())).unwrap_or_default();
        let db = Database::open(&opts.db)?;
        for c in db.cubes(Some(run))? {
            let Some(tag) = &c.tag else { continue };
            if not_rolled.contains(tag) {
                report.no_roll_truth.push(c.label.clone());
            }
            let place = places.get(tag);
            let ok = match (c.state.as_str(), place) {
                ("sorted", Some(Place::Slot(n))) => c.box_name.as_deref() == Some(format!("slot {n}").as_str()),
                ("flagged", Some(Place::Slot(n))) => c.box_name.as_deref() == Some(format!("slot {n}").as_str()),
                ("sorted", Some(Place::Box(b))) => Some(b) == c.box_name.as_ref(),
                ("flagged", Some(Place::ClearedForReinspection)) => true,
                ("flagged", Some(Place::Box(b))) => Some(b) == c.box_name.as_ref(),
                _ => false,
            };
            if !ok {
                report.misplaced.push(format!(
                    "{} ({tag}): database {} / {}, physically {place:?}",
                    c.label,
                    c.state,
                    c.box_name.as_deref().unwrap_or("-")
                ));
            }
        }
    }
    report.slots = vec![0; 48];
    if let Ok(db) = Database::open(&opts.db) {
        for c in db.cubes(Some(run)).unwrap_or_default() {
            if let Some(n) =
                c.box_name.as_deref().and_then(|b| b.strip_prefix("slot ")).and_then(|n| n.parse::<usize>().ok())
            {
                if c.state == "sorted" && (1..=48).contains(&n) {
                    report.slots[n - 1] += 1;
                }
            }
        }
    }
    report.wall_s = started.elapsed().as_secs_f64();
    Ok(report)
}
