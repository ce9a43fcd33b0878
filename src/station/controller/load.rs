//! The load step: a cube onto the platform at the load position, from the configured loader or
//! put back for its second look, recorded at once.

use super::*;

/// The load step's state between cycles.
#[derive(Default)]
pub(super) struct LoadState {
    /// A cube loaded in a cycle whose database write failed: it is still on the platform (with
    /// the second-pass queue row it answers, if any).
    pub(super) pending: Option<(crate::hardware::Loaded, Option<i64>)>,
    /// The queued cube the next load puts back for its second look.
    pub(super) second_pass_next: Option<SecondPassLoad>,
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
                None => match self.dev.loader.load(platform) {
                    Some(l) => (l, None),
                    None => return Ok(()),
                },
            },
        };
        let seq = self.seq + 1;
        let label = cube_label(self.run, seq);
        match self.db.insert_cube(self.run, seq, &label, platform, l.tag.as_deref(), l.truth) {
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
                };
                let occupant = Occupant { cube, point1: Vec::new(), frames: Vec::new(), planned: None };
                if !self.carousel.put(LOAD_POSITION, occupant) {
                    return Err(self.stop(FaultKind::Carousel, "load platform already occupied", true));
                }
                Ok(())
            }
            Err(e) => {
                self.load.pending = Some((l, remeasures));
                Err(self.db_stop(e, true))
            }
        }
    }
}
