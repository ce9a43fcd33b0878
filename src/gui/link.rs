//! What the GUI knows of the station: everything folded from the controller's events. Pure state
//! with an `apply(event)`; the UI reads it and never blocks.

use crate::analysis::FaceMeasurement;
use crate::classify::{classify, Criteria, CubeResult, FaceRecord, Verdict};
use crate::frame::{Frame, Preview};
use crate::station::db::RunCounts;
use crate::station::{CycleTiming, Destination, Detour, Event, FaceResult, FaultKind, Mode};
use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;
use std::time::Instant;

/// The last cube classified, with its faces.
#[derive(Clone, Debug)]
pub struct CubeView {
    pub label: String,
    pub result: CubeResult,
    pub no_roll: bool,
    pub destination: Destination,
    pub detour: Option<Detour>,
    pub truth: Option<Verdict>,
    pub faces: Vec<FaceResult>,
}

/// Bin widths of the run histograms: x_hole, y_hole, size_x, size_y (mm).
pub const HIST_BIN_MM: [f64; 4] = [0.01, 0.01, 0.005, 0.005];

/// The run's histograms, binned as faces arrive: per quantity and verdict, a count per bin. The
/// memory is bounded by the measured range (a few dozen bins), not by the run's length, and drawing
/// a frame never re-bins the run.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RunHistograms {
    pub faces: usize,
    counts: [[std::collections::BTreeMap<i64, u32>; 3]; 4],
}

impl RunHistograms {
    /// One face's `[x_hole, y_hole, size_x, size_y]` (mm), with its cube's verdict.
    pub fn add(&mut self, verdict: Verdict, values_mm: [f64; 4]) {
        self.faces += 1;
        for (q, v) in values_mm.iter().enumerate() {
            if v.is_finite() {
                *self.counts[q][verdict as usize].entry((v / HIST_BIN_MM[q]).floor() as i64).or_default() += 1;
            }
        }
    }

    /// (bin centre mm, count) of quantity `q` for cubes of `verdict`, in order.
    pub fn bins(&self, q: usize, verdict: Verdict) -> impl Iterator<Item = (f64, u32)> + '_ {
        let bin = HIST_BIN_MM[q.min(3)];
        self.counts[q.min(3)][verdict as usize].iter().map(move |(&k, &n)| ((k as f64 + 0.5) * bin, n))
    }
}

#[derive(Clone, Debug)]
pub struct Fault {
    pub kind: FaultKind,
    pub text: String,
    pub state_known: bool,
}

pub struct StationLink {
    pub mode: Mode,
    pub run: i64,
    pub cycle: u64,
    pub board: String,
    /// Cube labels by carousel position 0‥7.
    pub carousel: Vec<Option<String>>,
    /// Latest frame, preview and analysis per camera (index camera − 1), and the cycle of the frame.
    pub frames: [Option<Arc<Frame>>; 6],
    pub previews: [Option<Arc<Preview>>; 6],
    pub frame_cycle: [u64; 6],
    /// Latest analysis per camera: cube label, result and the cycle of the frame it measured.
    pub faces: [Option<(String, FaceResult, u64)>; 6],
    /// Per camera, the last face's edge width and the best since the window opened (px): the
    /// focus readout of the Calibration screen.
    pub focus_px: [Option<(f64, f64)>; 6],
    pub last_cube: Option<CubeView>,
    /// The run's counts as the controller read them from the database after the last cycle.
    pub counts: RunCounts,
    /// Acceptable cubes per robot category (index category − 1; as long as the highest seen).
    pub categories: Vec<u32>,
    pub hist: RunHistograms,
    /// Robot mode: cubes the arm placed per slot (index slot − 1), from the run's counts.
    pub slots_placed: Vec<u32>,
    /// Robot mode: the arm as last reported.
    pub arm: Option<String>,
    /// Steps of the last arm check.
    pub arm_check: Vec<(String, Result<String, String>)>,
    /// After an arm fault: the cube whose whereabouts the operator must confirm, and its slot.
    pub held_question: Option<(String, u8)>,
    /// Robot mode: the cube the arm last started to pick.
    pub arm_moving: Option<String>,
    /// The queued cube the next trigger loads for its second look.
    pub second_pass_next: Option<String>,
    /// The last reload's keys taken on and keys waiting for a restart.
    pub reloaded: Option<(Vec<String>, Vec<String>)>,
    pub fault: Option<Fault>,
    pub log: VecDeque<String>,
    pub timings: VecDeque<CycleTiming>,
    pub refused: Option<String>,
    pub stopped: bool,
    /// The unattended station: the input box in use and its counts.
    pub input: Option<InputBoxView>,
    /// Slots blocked after a jam, and why.
    pub blocked_slots: Vec<(u8, String)>,
    /// The loading arm's cube whose place a lead is asked for.
    pub loader_question: Option<crate::station::input_box::InputPosition>,
    /// Automatic mode is on.
    pub automatic: bool,
    /// Where the station stands with respect to an emergency stop.
    pub stop: Option<crate::station::StopView>,
    sorted_at: VecDeque<Instant>,
    pending: BTreeMap<String, Vec<FaceResult>>,
}

impl Default for StationLink {
    fn default() -> Self {
        Self {
            mode: Mode::Busy,
            run: 0,
            cycle: 0,
            board: String::new(),
            carousel: vec![None; 8],
            frames: Default::default(),
            previews: Default::default(),
            frame_cycle: [0; 6],
            faces: Default::default(),
            focus_px: Default::default(),
            last_cube: None,
            counts: RunCounts::default(),
            categories: Vec::new(),
            hist: RunHistograms::default(),
            slots_placed: Vec::new(),
            arm: None,
            arm_check: Vec::new(),
            held_question: None,
            arm_moving: None,
            second_pass_next: None,
            reloaded: None,
            fault: None,
            log: VecDeque::new(),
            timings: VecDeque::new(),
            refused: None,
            stopped: false,
            input: None,
            blocked_slots: Vec::new(),
            loader_question: None,
            automatic: false,
            stop: None,
            sorted_at: VecDeque::new(),
            pending: BTreeMap::new(),
        }
    }
}

/// The input box as the Live screen draws it.
#[derive(Clone, Debug, PartialEq)]
pub struct InputBoxView {
    pub id: String,
    pub shape: crate::station::input_box::BoxShape,
    pub counts: crate::station::input_box::BoxCounts,
    /// Every position's state in picking order (None: to go).
    pub states: Vec<Option<crate::station::input_box::PositionState>>,
}

/// The verdict one face alone gives under the criteria.
pub fn face_verdict(m: &FaceMeasurement, c: &Criteria) -> Verdict {
    let rec = FaceRecord { face: 1, camera: None, result: Ok(m.clone()) };
    let r = classify("face", &[rec], c, false);
    r.reasons.iter().filter(|r| r.key != "missing_face").map(|r| r.verdict).max().unwrap_or(Verdict::Acceptable)
}

impl StationLink {
    fn note(&mut self, s: String) {
        self.log.push_front(s);
        self.log.truncate(200);
    }

    pub fn apply(&mut self, e: Event) {
        match e {
            Event::Status { mode, run, cycle, board, carousel, second_pass_next, .. } => {
                self.second_pass_next = second_pass_next;
                self.mode = mode;
                self.run = run;
                self.cycle = cycle;
                self.board = board;
                self.carousel = carousel;
                if !matches!(self.mode, Mode::Faulted { .. }) {
                    self.fault = None;
                }
            }
            Event::FramesCaptured { cycle, frames, previews } => {
                for (c, f) in frames {
                    if (1..=6).contains(&c) {
                        self.frames[c - 1] = Some(f);
                        self.frame_cycle[c - 1] = cycle;
                    }
                }
                for (c, p) in previews {
                    if (1..=6).contains(&c) {
                        self.previews[c - 1] = Some(p);
                    }
                }
            }
            Event::FaceAnalysed { label, face, cycle } => {
                let c = face.camera;
                self.pending.entry(label.clone()).or_default().push((*face).clone());
                if (1..=6).contains(&c) {
                    if let Ok(m) = &face.result {
                        let w = m.quality.blur_sigma_px;
                        let best = self.focus_px[c - 1].map_or(w, |(_, b)| b.min(w));
                        self.focus_px[c - 1] = Some((w, best));
                    }
                    self.faces[c - 1] = Some((label, *face, cycle));
                }
            }
            Event::CubeClassified { label, result, no_roll, destination, detour, truth } => {
                let faces = self.pending.remove(&label).unwrap_or_default();
                for f in &faces {
                    if let Ok(m) = &f.result {
                        self.hist.add(result.verdict, [m.x_hole_mm, m.y_hole_mm, m.size_x_mm, m.size_y_mm]);
                    }
                }
                if result.verdict == Verdict::Acceptable {
                    if let Some(i) = result.category.filter(|c| *c >= 1).map(|c| c as usize - 1) {
                        if self.categories.len() <= i {
                            self.categories.resize(i + 1, 0);
                        }
                        self.categories[i] += 1;
                    }
                }
                let why = detour.map(|d| format!(" ({d})")).unwrap_or_default();
                self.note(format!("{label}: {} → {destination}{why}", result.verdict));
                self.last_cube = Some(CubeView { label, result: *result, no_roll, destination, detour, truth, faces });
            }
            Event::CubeSorted { label, destination } => {
                self.sorted_at.push_back(Instant::now());
                while self.sorted_at.len() > 50 {
                    self.sorted_at.pop_front();
                }
                match destination {
                    Destination::Slot(n) => self.note(format!("{label} placed into slot {n}")),
                    Destination::Box(_) => self.note(format!("{label} fell into the {destination} box")),
                }
            }
            Event::CubeFlagged { label, note } => {
                self.pending.remove(&label);
                self.note(format!("{label} flagged: {note}"));
            }
            Event::Counts(c) => self.set_counts(c),
            Event::StageTurning { .. } => {}
            Event::ArmMoving { label, .. } => self.arm_moving = Some(label),
            Event::EmergencyStopped(r) => self.note(r.line()),
            Event::Stop(view) => self.stop = Some(view),
            Event::CycleDone { timing, .. } => {
                self.timings.push_back(timing);
                while self.timings.len() > 50 {
                    self.timings.pop_front();
                }
                self.refused = None;
            }
            Event::Fault { cycle, kind, text, state_known } => {
                self.note(format!("cycle {cycle}: {kind} fault: {text}"));
                self.fault = Some(Fault { kind, text, state_known });
            }
            Event::Recovered { labels } => self.note(format!(
                "{} cube(s) left on the carousel by an interrupted run are flagged for reinspection: {}",
                labels.len(),
                labels.join(" ")
            )),
            Event::Refused { why } => self.refused = Some(why),
            Event::Reloaded { applied, restart } => self.reloaded = Some((applied, restart)),
            Event::ArmCheck { step, result } => {
                if step == "version" {
                    self.arm_check.clear();
                }
                self.arm_check.push((step, result));
            }
            Event::HeldCubeQuestion { label, slot } => self.held_question = Some((label, slot)),
            Event::InputBox { id, shape, counts, states } => {
                self.input = Some(InputBoxView { id, shape, counts, states })
            }
            Event::BlockedSlots(b) => self.blocked_slots = b,
            Event::LoaderCubeQuestion { position } => self.loader_question = Some(position),
            Event::Automatic { on, why } => {
                self.automatic = on;
                if let Some(w) = why {
                    self.note(format!("automatic mode off: {w}"));
                }
            }
            Event::Notified { kind, outcome, .. } => self.note(format!("notify ({kind}): {outcome}")),
            Event::Log { text } => {
                if let Some(v) = text.strip_prefix("arm ready: ") {
                    self.arm = Some(v.to_string());
                }
                self.note(text)
            }
            Event::Stopped { counts, .. } => {
                if let Some(c) = counts {
                    self.set_counts(c);
                }
                self.stopped = true;
                self.mode = Mode::Stopped;
            }
        }
    }

    fn set_counts(&mut self, c: RunCounts) {
        self.slots_placed = c.in_slot.iter().map(|n| *n as u32).collect();
        self.counts = c;
    }

    /// Mean cycle time over the last cycles, ms.
    pub fn mean_cycle_ms(&self) -> Option<f64> {
        (!self.timings.is_empty())
            .then(|| self.timings.iter().map(|t| t.cycle_ms).sum::<f64>() / self.timings.len() as f64)
    }

    /// Cubes per hour over the last sorted cubes (wall time).
    pub fn cubes_per_hour(&self) -> Option<f64> {
        let (first, last) = (self.sorted_at.front()?, self.sorted_at.back()?);
        let s = last.duration_since(*first).as_secs_f64();
        (self.sorted_at.len() >= 2 && s > 0.0).then(|| (self.sorted_at.len() - 1) as f64 * 3600.0 / s)
    }

    pub fn ready(&self) -> bool {
        self.mode == Mode::Ready
    }

    /// Why Trigger is not possible now, for the button.
    pub fn not_ready_reason(&self) -> Option<String> {
        match &self.mode {
            Mode::Ready => None,
            Mode::Busy => Some("cycle in progress".into()),
            Mode::Paused => Some("paused".into()),
            Mode::Faulted { kind: FaultKind::EmergencyStop, .. } => Some("emergency stop: reset, then recover".into()),
            Mode::Faulted { kind, .. } => Some(format!("{kind} fault: acknowledge it")),
            Mode::Stopped => Some("run stopped".into()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::classify::Reason;

    fn face(camera: usize, x: f64) -> FaceResult {
        let m =
            FaceMeasurement { x_hole_mm: x, y_hole_mm: 2.92, size_x_mm: 10.2, size_y_mm: 10.2, ..Default::default() };
        FaceResult {
            face: camera as u8,
            camera,
            platform: 1,
            result: Ok(m),
            raw_mm: None,
            status: "ok".into(),
            truth_mm: None,
            frame: None,
        }
    }

    #[test]
    fn events_fold_into_views_counts_and_histograms() {
        let mut l = StationLink::default();
        l.apply(Event::FaceAnalysed { cycle: 2, label: "1-00001".into(), face: Box::new(face(1, 2.9)) });
        l.apply(Event::FaceAnalysed { cycle: 3, label: "1-00001".into(), face: Box::new(face(4, 2.95)) });
        let result = CubeResult {
            cube_id: "1-00001".into(),
            verdict: Verdict::Acceptable,
            reasons: vec![],
            z_face: Some(1),
            category: Some(7),
        };
        l.apply(Event::CubeClassified {
            label: "1-00001".into(),
            result: Box::new(result),
            no_roll: false,
            destination: Destination::Box(Verdict::Acceptable),
            detour: None,
            truth: Some(Verdict::Acceptable),
        });
        l.apply(Event::CubeSorted { label: "1-00001".into(), destination: Destination::Box(Verdict::Acceptable) });
        assert_eq!(l.hist.faces, 2);
        // Both faces land in the bins of their values, under their cube's verdict.
        let x: Vec<(f64, u32)> = l.hist.bins(0, Verdict::Acceptable).collect();
        assert_eq!(x.iter().map(|b| b.1).sum::<u32>(), 2, "{x:?}");
        assert_eq!(l.hist.bins(0, Verdict::Defective).count(), 0);
        assert_eq!(l.categories[6], 1);
        let mut in_slot = vec![0; 48];
        in_slot[4] = 2;
        let counts = RunCounts { cubes: 3, acceptable: 1, reinspect: 2, in_slot, ..Default::default() };
        l.apply(Event::Counts(counts));
        assert_eq!((l.counts.cubes, l.counts.acceptable), (3, 1), "the counts are the database's");
        assert_eq!(l.slots_placed[4], 2);
        assert_eq!(l.last_cube.as_ref().unwrap().faces.len(), 2);
        assert!(l.faces[3].is_some() && l.faces[0].is_some());
        l.apply(Event::Fault { cycle: 4, kind: FaultKind::Board, text: "silent".into(), state_known: true });
        assert!(l.fault.is_some());
        l.apply(Event::Status {
            mode: Mode::Ready,
            run: 1,
            cycle: 4,
            board: "fw".into(),
            carousel: vec![None; 8],
            acknowledged: 0,
            second_pass_next: None,
        });
        assert!(l.fault.is_none() && l.ready());
        let _ = Reason { verdict: Verdict::Reinspect, key: String::new(), text: String::new() };
    }

    #[test]
    fn a_face_alone_is_judged_by_its_cuts() {
        let c = Criteria::default();
        let ok = face(1, 2.92).result.unwrap();
        assert_eq!(face_verdict(&ok, &c), Verdict::Acceptable);
        let far = face(1, 2.92 + 0.2).result.unwrap();
        assert_eq!(face_verdict(&far, &c), Verdict::Reinspect);
        let worse = face(1, 2.92 + 0.25).result.unwrap();
        assert_eq!(face_verdict(&worse, &c), Verdict::Defective);
    }
}
