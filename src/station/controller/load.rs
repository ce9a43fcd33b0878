//! The load step: a cube onto the platform at the load position, from the configured loader or
//! put back for its second look, recorded at once.

use super::*;
use crate::station::db::NewCube;
use crate::station::input_box::{BoxCounts, BoxShape, InputPosition, PositionState};
use crate::station::record::AuditAction;
use crate::station::LoaderCube;

/// The load step's state between cycles.
#[derive(Default)]
pub(super) struct LoadState {
    /// A cube loaded in a cycle whose database write failed: it is still on the platform (with
    /// the second-pass queue row it answers, if any).
    pub(super) pending: Option<(crate::hardware::Loaded, Option<i64>)>,
    /// The queued cube the next load puts back for its second look.
    pub(super) second_pass_next: Option<SecondPassLoad>,
    /// The input box gave its last cube.
    pub(super) box_done: bool,
    /// A position being picked when the loading arm stopped (or the station crashed): loading
    /// waits for a lead's answer on where that cube is.
    pub(super) question: Option<(String, InputPosition)>,
    /// Production cubes loaded since the reference cube's last check, and when (station time).
    pub(super) since_reference: u32,
    pub(super) last_reference: Option<Duration>,
    /// Reference checks so far (labels them).
    pub(super) references: u32,
    /// A drift check found the calibration out of its limit: the station finishes its carousel,
    /// then stops with `recalibration due`.
    pub(super) recalibration_due: Option<String>,
    /// The position whose cube the loading arm fetches ahead or holds in its cup, across cycles
    /// (recorded `picking`): the next load places it, and a stop, a Home or an acknowledged fault
    /// accounts for it first.
    pub(super) in_cup: Option<(String, InputPosition)>,
    /// Platforms the loading arm dropped a cube over (the cube may lie on it): not loaded again
    /// until imaging point 1 shows them empty; with what was dropped, for the messages.
    pub(super) suspect: std::collections::BTreeMap<usize, String>,
    /// Suspect platforms imaging point 1 showed a cube on: the fault's acknowledgement says a
    /// person took it off (and the next look proves it).
    pub(super) stray_seen: std::collections::BTreeSet<usize>,
}

/// A queued cube the operator puts back on the load platform for its second look.
pub(super) struct SecondPassLoad {
    pub(super) queue_id: i64,
    pub(super) label: String,
    /// What the loader said of it the first time.
    pub(super) tag: Option<String>,
}

impl Controller {
    /// Arms (or, with None, disarms) the second look of a queued cube at the next load.
    pub(super) fn second_pass_next(&mut self, label: Option<String>) {
        let Some(label) = label else {
            if let Some(s) = self.load.second_pass_next.take() {
                self.log("second_pass", &format!("{}: no longer loaded at the next trigger", s.label));
            }
            return;
        };
        match self.db.waiting_second_look(&label) {
            Ok(Some((queue_id, tag))) => {
                self.log(
                    "second_pass",
                    &format!("{label}: put it on the load platform; the next trigger measures it again"),
                );
                self.load.second_pass_next = Some(SecondPassLoad { queue_id, label, tag });
            }
            Ok(None) => self.send(Event::Refused { why: format!("{label} is not waiting in the second-pass queue") }),
            Err(e) => self.send(Event::Refused { why: format!("cannot read the second-pass queue: {e}") }),
        }
    }

    /// Step 1: a cube onto the platform at the load position (when it is empty), recorded at once.
    pub(super) fn load_cube(&mut self) -> Step<()> {
        if self.carousel.at(LOAD_POSITION).is_some() {
            return Ok(());
        }
        let platform = self.carousel.platform_at(LOAD_POSITION);
        if let Some(what) = self.load.suspect.get(&platform) {
            let text = format!(
                "platform {platform} is not loaded: it has not been seen empty since {what} was dropped over it"
            );
            self.log("input", &text);
            return Ok(());
        }
        // A cube loaded in a cycle whose database write failed is still on the platform.
        let (l, remeasures) = match self.load.pending.take() {
            Some(pending) => pending,
            None => match self.load.second_pass_next.take() {
                Some(s) => match self.dev.loader.load_again(platform, s.tag.as_deref()) {
                    Some(l) => {
                        self.log("second_pass", &format!("{} loaded again for its second look", s.label));
                        (l, Some(s.queue_id))
                    }
                    None => {
                        let text =
                            format!("{}: the loader cannot put it back; it stays in the second-pass queue", s.label);
                        self.send(Event::Refused { why: text });
                        return Ok(());
                    }
                },
                None => match self.take_from_loader(platform)? {
                    Some(l) => (l, None),
                    None => return Ok(()),
                },
            },
        };
        if l.reference {
            // Measured for the drift check only: no row in the record.
            self.load.references += 1;
            let label = format!("REF-{}", self.load.references);
            let cube = CubeRef {
                db_id: 0,
                run: self.run,
                seq: 0,
                label: label.clone(),
                platform,
                tag: l.tag.clone(),
                truth: None,
                remeasures: None,
                reference: true,
            };
            self.onto_load_platform(cube)?;
            self.log("reference", &format!("{label}: the reference cube is on the carousel for its check"));
            return Ok(());
        }
        let seq = self.seq + 1;
        let label = cube_label(self.run, seq);
        let inserted = match (l.position, self.dev.loader.input_box()) {
            (Some(p), Some((box_id, _))) => {
                let cube =
                    NewCube { run: self.run, seq, label: &label, platform, tag: l.tag.as_deref(), truth: l.truth };
                self.db.insert_cube_from(&cube, (&box_id, p))
            }
            _ => self.db.insert_cube(self.run, seq, &label, platform, l.tag.as_deref(), l.truth),
        };
        match inserted {
            Ok(db_id) => {
                self.seq = seq;
                let cube = CubeRef {
                    db_id,
                    run: self.run,
                    seq,
                    label,
                    platform,
                    tag: l.tag.clone(),
                    truth: l.truth,
                    remeasures,
                    reference: false,
                };
                self.load.since_reference += 1;
                if l.position.is_some() {
                    self.send_input_counts();
                }
                self.onto_load_platform(cube)
            }
            Err(e) => {
                self.load.pending = Some((l, remeasures));
                Err(self.db_stop(e, true))
            }
        }
    }

    /// The carousel model takes the cube just put on the load platform.
    fn onto_load_platform(&mut self, cube: CubeRef) -> Step<()> {
        let occupant = Occupant { cube, point1: Vec::new(), frames: Vec::new(), planned: None };
        if !self.carousel.put(LOAD_POSITION, occupant) {
            return Err(self.stop(FaultKind::Carousel, "load platform already occupied", true));
        }
        Ok(())
    }

    /// The loader's next cube, recording every position of the input box it passes: `picking`
    /// before the arm grips, `empty` or `failed` when that position gives no cube. None when
    /// there is nothing to load (the input box is done, or a held cube waits for an answer).
    fn take_from_loader(&mut self, platform: usize) -> Step<Option<crate::hardware::Loaded>> {
        use crate::hardware::LoadAttempt;
        if let Some((_, p)) = &self.load.question {
            let why = format!("the loading arm's cube from {p} is not accounted for: answer where it is first");
            self.send(Event::Refused { why });
            return Ok(None);
        }
        let input = self.dev.loader.input_box();
        if self.reference_due() && self.load.in_cup.is_none() {
            if let Some(attempt) = self.dev.loader.load_reference(platform) {
                self.load.since_reference = 0;
                self.load.last_reference = Some(self.dev.clock.elapsed());
                match attempt {
                    LoadAttempt::Cube(l) => return Ok(Some(l)),
                    LoadAttempt::Failed(why) => return Err(self.stop(FaultKind::Loader, &why, true)),
                    LoadAttempt::HeldAfterRelease(why) => {
                        return Err(self.stop(FaultKind::LoaderHeldCube, &why, false))
                    }
                    LoadAttempt::Skipped(_) | LoadAttempt::Done => {}
                }
            }
        }
        loop {
            let next = self.dev.loader.next_position();
            if let (Some((b, _)), Some(p)) = (&input, next) {
                if let Err(e) = self.db.set_position(b, p, PositionState::Picking, "") {
                    return Err(self.db_stop(e, true));
                }
            }
            let attempt = self.dev.loader.load(platform);
            self.load.in_cup = None;
            match attempt {
                LoadAttempt::Cube(mut l) => {
                    if let Some(t) = l.timing {
                        (self.parts.fetch_ms, self.parts.fetch_held_ms) = (t.fetch_ms, t.held_ms);
                        self.parts.place_ms = t.place_ms;
                    }
                    if l.tag.is_none() {
                        if let Some((tag, truth)) = self.dev.sim.as_ref().and_then(|s| s.cube_loaded(platform)) {
                            (l.tag, l.truth) = (Some(tag), truth);
                        }
                    }
                    return Ok(Some(l));
                }
                LoadAttempt::Skipped(o) => {
                    if let Some((b, _)) = &input {
                        if let Err(e) = self.db.set_position(b, o.position, o.state, &o.note) {
                            return Err(self.db_stop(e, true));
                        }
                    }
                    self.log("input", &format!("input position {}: {}: {}", o.position, o.state, o.note));
                    self.send_input_counts();
                    if o.state == PositionState::Dropped {
                        // It may lie on this platform: nothing more goes onto it until imaging
                        // point 1 shows it empty.
                        self.load.suspect.insert(platform, format!("the cube from {}", o.position));
                        return Ok(None);
                    }
                }
                LoadAttempt::Done => {
                    if !self.load.box_done {
                        self.load.box_done = true;
                        let text = match &input {
                            Some((b, _)) => format!("input box {b} done: every position accounted for"),
                            None => "nothing left to load".into(),
                        };
                        self.log("input_done", &text);
                        self.send_input_counts();
                    }
                    return Ok(None);
                }
                LoadAttempt::Failed(why) => {
                    if let (Some((b, _)), Some(p)) = (input, next) {
                        self.load.question = Some((b, p));
                        self.send(Event::LoaderCubeQuestion { position: p });
                    }
                    return Err(self.stop(FaultKind::Loader, &why, true));
                }
                LoadAttempt::HeldAfterRelease(why) => {
                    // Where that cube is now is the operator's answer; the platform and the arm's
                    // place over it are not known: the carousel is cleared and the stage homed.
                    if let (Some((b, _)), Some(p)) = (input, next) {
                        self.load.question = Some((b, p));
                        self.send(Event::LoaderCubeQuestion { position: p });
                    }
                    return Err(self.stop(FaultKind::LoaderHeldCube, &why, false));
                }
            }
        }
    }

    /// Automatic mode: the loading arm fetches the next position's cube while the stage works,
    /// that position recorded `picking` first. Not while a cube is in question, the box is done,
    /// the operator stopped automatic mode, or the reference cube is due next.
    pub(super) fn fetch_ahead(&mut self) {
        let Some((b, _)) = self.dev.loader.input_box() else { return };
        let can = self.auto.on && !self.auto.finishing && self.mode == Mode::Busy;
        if !can || self.load.question.is_some() || self.load.box_done || self.load.in_cup.is_some() {
            return;
        }
        if self.reference_due() {
            return;
        }
        let Some(p) = self.dev.loader.next_position() else { return };
        if let Err(e) = self.db.set_position(&b, p, PositionState::Picking, "") {
            // Not fetched ahead: the load step records it again, and faults if it cannot.
            tracing::warn!("input position {p}: cannot record it being picked: {e}");
            return;
        }
        if self.dev.loader.fetch_next() {
            self.load.in_cup = Some((b, p));
        }
    }

    /// Between the cycle's steps: a fetch that found its position empty (or could not hold its
    /// cube) is recorded, and the next position is fetched.
    pub(super) fn poll_fetch(&mut self) -> Step<()> {
        while let Some(crate::hardware::LoadAttempt::Skipped(o)) = self.dev.loader.fetch_skipped() {
            self.load.in_cup = None;
            if let Some((b, _)) = self.dev.loader.input_box() {
                if let Err(e) = self.db.set_position(&b, o.position, o.state, &o.note) {
                    return Err(self.db_stop(e, true));
                }
            }
            self.log("input", &format!("input position {}: {}: {}", o.position, o.state, o.note));
            self.send_input_counts();
            self.fetch_ahead();
        }
        Ok(())
    }

    /// The cube the loading arm fetched ahead (or was fetching) is accounted for before the
    /// station stops, homes or goes on after a fault: back into its position (to go again) when
    /// the arm proves it, its position's outcome, or the operator's question. False when the
    /// record could not take it (a database fault was raised).
    pub(super) fn account_for_cup(&mut self) -> bool {
        use crate::hardware::CupAccount;
        let account = self.dev.loader.account_for_cup();
        let Some((b, _)) = self.dev.loader.input_box() else { return true };
        let r = match &account {
            CupAccount::Nothing => Ok(()),
            CupAccount::PutBack(p) => self.db.forget_position(&b, *p).map(|()| {
                self.log("input", &format!("input position {p}: the fetched cube is back in its position"));
            }),
            CupAccount::Skipped(o) => self.db.set_position(&b, o.position, o.state, &o.note).map(|()| {
                self.log("input", &format!("input position {}: {}: {}", o.position, o.state, o.note));
            }),
            CupAccount::Question(p, why) => {
                self.load.question = Some((b.clone(), *p));
                self.log("input", &format!("input position {p}: {why}; where is its cube?"));
                self.send(Event::LoaderCubeQuestion { position: *p });
                Ok(())
            }
        };
        self.load.in_cup = None;
        if account != CupAccount::Nothing {
            self.send_input_counts();
        }
        match r {
            Ok(()) => true,
            Err(e) => {
                self.fault(FaultKind::Database, &e.to_string(), true);
                false
            }
        }
    }

    /// The input box's counts to the clients.
    pub(super) fn send_input_counts(&self) {
        let Some((b, shape)) = self.dev.loader.input_box() else { return };
        match self.db.input_positions(&b) {
            Ok(rows) => {
                let counts = BoxCounts::of(shape, rows.iter().map(|r| r.state));
                let mut states = vec![None; shape.len()];
                for r in rows {
                    if let Some(i) = shape.index(r.position) {
                        states[i] = Some(r.state);
                    }
                }
                self.send(Event::InputBox { id: b, shape, counts, states })
            }
            Err(e) => tracing::warn!("cannot count the input box: {e}"),
        }
    }

    /// Where a lead found the cube the loading arm was taking when the station stopped (audited):
    /// back in its position (to go again) or taken out (the position is `failed`).
    pub(super) fn loader_cube_was(&mut self, answer: LoaderCube, by: &crate::station::access::Actor) {
        let Some((b, p)) = self.load.question.clone() else {
            return self.send(Event::Refused { why: "the loading arm holds no cube in question".into() });
        };
        let r = match answer {
            LoaderCube::BackInBox => self.db.forget_position(&b, p),
            LoaderCube::Removed => self.db.set_position(&b, p, PositionState::Failed, "taken out by the operator"),
        };
        let what = match answer {
            LoaderCube::BackInBox => "back in its position",
            LoaderCube::Removed => "taken out",
        };
        let audited = r.and_then(|()| {
            self.db.audit(by, AuditAction::LoaderCubeAnswered, &format!("input {b} {p}"), "picking", what)
        });
        match audited {
            Ok(()) => {
                self.load.question = None;
                if answer == LoaderCube::Removed {
                    self.dev.loader.skip(&[p]);
                }
                self.log("input", &format!("input position {p}: the cube is {what} ({})", by.name));
                self.send_input_counts();
            }
            Err(e) => self.fault(FaultKind::Database, &e.to_string(), true),
        }
    }

    /// A lead put in a new input box (audited): every position is to go.
    pub(super) fn replace_input_box(&mut self, id: &str, shape: BoxShape, by: &crate::station::access::Actor) {
        if !self.account_for_cup() {
            return;
        }
        match self.db.replace_input_box(by, id, shape) {
            Ok(_) => {
                self.dev.loader.new_box(id, shape);
                self.load.box_done = false;
                self.load.question = None;
                self.log("input", &format!("input box {id} ({shape}) put in by {}", by.name));
                self.send_input_counts();
            }
            Err(e) => self.send(Event::Refused { why: format!("replace input box: {e}") }),
        }
    }

    /// The reference cube is due: every `reference_every_cubes` production cubes, or when
    /// `reference_every_hours` of station time passed since the last check (or the start). Never
    /// while the reference cube is on the carousel or the station is to stop for recalibration.
    fn reference_due(&self) -> bool {
        let l = &self.cfg.loader;
        let on_carousel = self.carousel.occupants().any(|o| o.cube.reference);
        if on_carousel || self.load.recalibration_due.is_some() || self.calibration.is_none() {
            return false;
        }
        let by_count = l.reference_every_cubes > 0 && self.load.since_reference >= l.reference_every_cubes;
        let since = self.dev.clock.elapsed().saturating_sub(self.load.last_reference.unwrap_or_default());
        let by_time = l.reference_every_hours > 0.0 && since.as_secs_f64() >= l.reference_every_hours * 3600.0;
        by_count || by_time
    }
}
