//! Where a cube goes after point 2: the sorting arm's half of the cycle (pick, place into its
//! slot) and the accounting for the cube that reached its destination.

use super::*;
use crate::station::interlock::Mover;
use crate::station::robot::Placed;

/// The sorting arm's part of the cycle, kept between cycles (robot mode).
#[derive(Default)]
pub(super) struct SortingState {
    /// The stage stands at the pick position, half way through its turn.
    pub(super) half_done: bool,
    /// The cube the arm is picking or holding, and its slot.
    pub(super) arm_cube: Option<(i64, String)>,
    pub(super) arm_slot: Option<u8>,
    /// The cube whose slot was full at the last try (a second try sends it to the defective box).
    pub(super) box_full_for: Option<i64>,
    /// The arm reached the hover pose over the pick in this cycle's first half-turn.
    pub(super) at_hover: bool,
    /// When its last place ended and it headed back for the hover pose.
    pub(super) place_ended: Option<Instant>,
}

impl Controller {
    /// Step 5 (robot mode), the stage at the pick position: pick the planned cube, then turn the
    /// second half while the arm places it. Returns the cube placed (id, label, slot).
    pub(super) fn robot_half(&mut self, plan: Option<(i64, String, u8)>) -> Step<Option<(i64, String, u8)>> {
        let r = self.cfg.robot.clone();
        let timeout_ms = self.cfg.board.move_timeout_ms;
        let mut held = None;
        // The reference cube goes back into its nest, never into a slot.
        let reference = self.carousel.at(POINT2_POSITION).is_some_and(|o| o.cube.reference);
        if let Some((id, label, cat)) = plan {
            let Some(arm) = self.dev.arm.as_mut() else { return Ok(None) };
            self.sorting.arm_cube = Some((id, label.clone()));
            self.sorting.arm_slot = Some(cat);
            self.events.send(Event::ArmMoving { cycle: self.cycle + 1, label: label.clone() });
            if let Err(e) = self.dev.interlock.enter(Mover::SortingArm) {
                self.sorting.arm_cube = None;
                self.sorting.arm_slot = None;
                return Err(self.stop(FaultKind::Interlock, &e.to_string(), true));
            }
            let t = Instant::now();
            let from_hover = std::mem::take(&mut self.sorting.at_hover);
            let picked = if from_hover {
                crate::station::robot::pick(arm, &r)
            } else {
                crate::station::robot::to_hover(arm, &r).and_then(|()| crate::station::robot::pick(arm, &r))
            };
            self.parts.pick_ms = ms(t.elapsed());
            if picked.is_ok() {
                // The pick ends at the approach height, out of the zone.
                self.dev.interlock.leave(Mover::SortingArm);
            }
            match picked {
                Ok(true) => held = Some((id, label, cat)),
                Ok(false) if reference => {
                    self.sorting.arm_cube = None;
                    let text = format!(
                        "{label}: the reference cube was not picked (suction not reached twice): take it off the \
                         carousel, put it into its nest, then acknowledge"
                    );
                    let _ = self.carousel.clear_where(|o| o.cube.reference);
                    return Err(self.stop(FaultKind::Arm, &text, true));
                }
                Ok(false) => {
                    self.sorting.arm_cube = None;
                    self.sorting.arm_slot = None;
                    let to = Destination::Box(Verdict::Defective);
                    let note = "not picked: suction not reached in two attempts; dropped into the defective box";
                    if let Err(e) = self.db.set_destination(id, to, Detour::SuctionNotReached, note) {
                        // The cube is still on the platform at the pick position.
                        return Err(self.db_stop(e, false));
                    }
                    if let Some(o) = self.carousel.at_mut(POINT2_POSITION) {
                        o.planned = Some(to);
                    }
                    self.log("pick", &format!("{label}: {note}"));
                }
                Err(e) => {
                    // The question first, so that a client answers it before acknowledging the fault.
                    self.send(Event::HeldCubeQuestion { label: label.clone(), slot: cat });
                    return Err(self.stop(FaultKind::Arm, &format!("picking {label}: {e}"), false));
                }
            }
        }
        let half_op = self.cfg.board.half_step_op;
        if let Err(e) = self.dev.interlock.begin_turn() {
            return Err(self.stop(FaultKind::Interlock, &e.to_string(), true));
        }
        let (board, arm, slots, clock) = (&mut self.dev.board, self.dev.arm.as_mut(), self.slots, &*self.dev.clock);
        let t0 = Instant::now();
        let (moved, turned, placed, place_took) = std::thread::scope(|s| {
            let mover = s.spawn(move || super::measure::timed_move(board.as_mut(), half_op, timeout_ms, t0));
            let placed = match (&held, arm) {
                (Some(_), Some(arm)) if reference => {
                    Some(crate::station::robot::place_at(arm, &r, clock, r.nest_pose).map(|()| Placed::InSlot))
                }
                (Some((_, _, cat)), Some(arm)) => Some(match r.slot_pose(&slots, *cat) {
                    Some(pose) => crate::station::robot::place(arm, &r, clock, pose, *cat),
                    None => Err(crate::hardware::xarm::ArmError::Protocol(format!(
                        "category {cat} has no slot in robot.box_layout"
                    ))),
                }),
                _ => None,
            };
            let place_took = t0.elapsed();
            let (moved, turned) = super::measure::joined_move(mover.join());
            (moved, turned, placed, place_took)
        });
        self.parts.turn2_ms = ms(turned);
        if placed.is_some() {
            self.parts.sort_place_ms = ms(place_took);
            self.sorting.place_ended = Some(t0 + place_took);
        }
        self.parts.stage_waits_for_place_ms = (ms(t0.elapsed()) - self.parts.turn2_ms).max(0.0);
        use crate::station::interlock::Phase;
        self.dev.interlock.end_turn(if moved.is_ok() { Phase::FullStep } else { Phase::Unknown });
        if moved.is_ok() {
            self.cameras.ready_at = self.dev.clock.elapsed();
        }
        if let Err(e) = moved {
            return Err(self.stop(move_fault(&e), &format!("during the second half of the turn: {e}"), false));
        }
        self.sorting.half_done = false;
        if let Some(Err(e)) = placed {
            // The stage turned; the cube is in the gripper, in its slot or fell: the operator decides.
            let _ = self.carousel.advance();
            let (label, cat) = held.as_ref().map(|h| (h.1.clone(), h.2)).unwrap_or_default();
            self.send(Event::HeldCubeQuestion { label: label.clone(), slot: cat });
            let text = format!("placing {label} into slot {cat}: {e}; where is the cube?");
            return Err(self.stop(FaultKind::Arm, &text, false));
        }
        self.sorting.arm_cube = None;
        self.sorting.arm_slot = None;
        if reference {
            if let Some((_, label, _)) = &held {
                self.log("reference", &format!("{label}: the reference cube is back in its nest"));
            }
            return Ok(None);
        }
        if let (Some(Ok(Placed::Jammed)), Some((id, label, cat))) = (&placed, &held) {
            // The slot did not take it: it went into the reinspection box, and the slot is blocked.
            let to = Destination::Box(Verdict::Reinspect);
            let note = format!("slot {cat} did not take it: put into the reinspection box; slot {cat} blocked");
            let r = self
                .db
                .set_destination(*id, to, Detour::SlotJammed, &note)
                .and_then(|()| self.db.block_slot(*cat, &format!("jammed: it did not take {label}")));
            if let Err(e) = r {
                return Err(self.db_stop(e, true));
            }
            if let Some(o) = self.carousel.at_mut(POINT2_POSITION) {
                o.planned = Some(to);
            }
            self.log("jam", &format!("{label}: {note}; a lead clears it (Clear slot)"));
            self.send_blocked_slots();
            return Ok(None);
        }
        Ok(held)
    }

    /// Step 6: the stage completed its turn; the cube that reached the drop is in its destination
    /// (robot mode: the one the arm placed is in its slot).
    pub(super) fn account_for_drop(&mut self, placed: Option<(i64, String, u8)>) -> Step<()> {
        let Some(dropped) = self.carousel.advance() else { return Ok(()) };
        if dropped.cube.reference {
            return Ok(()); // in its nest: no row in the record
        }
        let (id, label) = (dropped.cube.db_id, dropped.cube.label.clone());
        if let Some((_, _, cat)) = placed.filter(|(pid, _, _)| *pid == id) {
            return match self.db.sort_into_slot(id, cat) {
                Ok(()) => {
                    let destination = Destination::Slot(cat);
                    self.send(Event::CubeSorted { label, destination });
                    Ok(())
                }
                Err(e) => {
                    self.unsorted.push((id, label, Destination::Slot(cat)));
                    Err(self.db_stop(e, true))
                }
            };
        }
        // A cube dropping without a committed verdict (it never reached point 2 classified) would be
        // a controller error; it goes to reinspection, which is what the valve's rest position is.
        let destination = dropped.planned.unwrap_or(Destination::Box(Verdict::Reinspect));
        match self.db.mark_sorted(id) {
            Ok(()) => {
                self.send(Event::CubeSorted { label, destination });
                self.check_box_capacity(destination)
            }
            Err(e) => {
                self.unsorted.push((id, label, destination));
                Err(self.db_stop(e, true))
            }
        }
    }

    /// A reject box (reinspection or defective) holding `robot.box_capacity` cubes stops the
    /// station until someone empties it (Empty box).
    fn check_box_capacity(&mut self, destination: Destination) -> Step<()> {
        let capacity = self.cfg.robot.box_capacity;
        let Destination::Box(v @ (Verdict::Reinspect | Verdict::Defective)) = destination else { return Ok(()) };
        if capacity == 0 {
            return Ok(());
        }
        match self.db.box_count(v) {
            Ok(n) if n >= capacity => {
                let text = format!("the {v} box holds {n} cubes, its capacity: empty it (Empty box), then acknowledge");
                Err(self.stop(FaultKind::RejectBoxFull, &text, true))
            }
            Ok(_) => Ok(()),
            Err(e) => Err(self.db_stop(e, true)),
        }
    }

    /// The operator says where the cube the arm was handling ended up.
    pub(super) fn held_cube_was(&mut self, where_: crate::station::HeldCube, by: &crate::station::access::Actor) {
        let Some((id, label)) = self.sorting.arm_cube.clone() else { return };
        if self.take_off_reference() {
            self.sorting.arm_cube = None;
            self.sorting.arm_slot = None;
            return;
        }
        let slot = self.sorting.arm_slot;
        let r = match (where_, slot) {
            (crate::station::HeldCube::InSlot, Some(cat)) => self
                .db
                .sort_into_slot(id, cat)
                .map(|()| Event::CubeSorted { label: label.clone(), destination: Destination::Slot(cat) }),
            _ => {
                let n = "the arm faulted while handling it; the operator took it out for reinspection";
                self.db.flag(id, n).map(|()| Event::CubeFlagged { label: label.clone(), note: n.into() })
            }
        };
        let r = r.and_then(|ev| {
            let after = match &ev {
                Event::CubeSorted { destination, .. } => format!("in {destination}"),
                _ => "taken out for reinspection".to_string(),
            };
            self.db
                .audit(
                    by,
                    crate::station::record::AuditAction::FaultAcknowledged,
                    &label,
                    "held by the arm at a fault",
                    &after,
                )
                .map(|()| ev)
        });
        match r {
            Ok(ev) => {
                self.sorting.arm_cube = None;
                self.sorting.arm_slot = None;
                let _ = self.carousel.clear_where(|o| o.cube.db_id == id);
                self.send(ev);
            }
            // The question stays open: answered again after the database is back.
            Err(e) => self.fault(FaultKind::Database, &e.to_string(), false),
        }
    }
}
