//! The screens, one file each. A screen draws from a read-only [`View`] of the window (the
//! station's last events, the configuration and analysis files in force, the session, the
//! preferences) and from its own state struct, which only it changes between frames. Everything
//! else it wants changed it pushes into the [`Outbox`] as a [`UiCommand`] — a command to the
//! controller, a query to the database worker, new preferences, settings to take on — which the
//! window applies at the end of the frame (as rerun's panels do). Work that takes time (loading
//! stored images, writing a decision, a batch) runs on a thread the screen starts from values of
//! the view; its receiver is part of the screen's state.

pub mod audit;
pub mod calibration;
pub mod fleet;
pub mod history;
pub mod live;
pub mod reinspection;
pub mod settings;
pub mod unattended;

pub use audit::AuditState;
pub use calibration::{CalibrationView, HeatMetric};
pub use history::HistoryState;
pub use live::LiveState;
pub use reinspection::{LoadedImage, ReviewState};
pub use settings::SettingsState;

use super::db_worker::{Answer, Query};
use super::{colour_image, image_options, verdict_colour, Prefs, UiCommand};
use crate::analysis::FaceMeasurement;
use crate::calibration::Calibration;
use crate::classify::{Criteria, Verdict};
use crate::gui::link::StationLink;
use crate::gui::session::Session;
use crate::station::db::{Database, QueueRow, RunRow, StoredFace};
use crate::station::{Command, Decision, StationConfig};
use egui::{Color32, RichText};
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// What a screen may read of the window: nothing in it changes while the screen draws.
pub struct View<'a> {
    pub link: &'a StationLink,
    pub session: &'a Session,
    pub prefs: &'a Prefs,
    /// The configuration the station runs.
    pub cfg: &'a StationConfig,
    /// Where `cfg` came from (the settings form saves to it).
    pub config_path: &'a Path,
    pub criteria: &'a Criteria,
    pub calibration: Option<&'a (PathBuf, Calibration)>,
    pub lenses: &'a Lenses,
    pub db_path: &'a Path,
    /// Another process holds the database's lease (named here): the window is read-only.
    pub read_only: Option<&'a str>,
    pub fleet: Option<&'a crate::fleet::FleetWatch>,
    /// A station (controller thread) runs in this window.
    pub station_running: bool,
}

impl View<'_> {
    pub fn simulated(&self) -> bool {
        self.cfg.simulate
    }
}

/// Each configured camera's lens file: (camera, file, the lens or why it did not load).
pub type Lenses = Vec<(usize, PathBuf, Result<crate::lens::LensInUse, String>)>;

/// The lens files `files` name, loaded (at the window's start; a save reloads them on its worker).
pub fn load_lenses(files: &crate::station::config::AnalysisFiles) -> Lenses {
    files
        .lenses
        .iter()
        .enumerate()
        .filter(|(_, p)| !p.as_os_str().is_empty())
        .map(|(i, p)| (i + 1, p.clone(), crate::lens::LensInUse::load(p).map_err(|e| e.to_string())))
        .collect()
}

/// The lenses of loaded camera analyses.
pub fn lenses_of(analyses: &[crate::analysis::AnalysisConfig]) -> Lenses {
    analyses
        .iter()
        .enumerate()
        .skip(1)
        .filter_map(|(c, a)| a.lens.as_ref().map(|l| (c, PathBuf::from(&l.name), Ok(l.clone()))))
        .collect()
}

/// What the screens asked for during a frame, applied by the window at its end.
#[derive(Default)]
pub struct Outbox {
    commands: Vec<UiCommand>,
}

impl Outbox {
    pub fn push(&mut self, c: UiCommand) {
        self.commands.push(c);
    }

    /// A command to the station's controller.
    pub fn station(&mut self, c: Command) {
        self.push(UiCommand::Station(c));
    }

    /// A query to the database worker; its answer reaches the screen through [`apply_answer`].
    pub fn ask(&mut self, q: Query) {
        self.push(UiCommand::Ask(q));
    }

    /// Preferences changed by a screen's widgets (only when they differ).
    pub fn prefs(&mut self, before: &Prefs, after: Prefs) {
        if *before != after {
            self.push(UiCommand::Prefs(Box::new(after)));
        }
    }

    pub fn take(&mut self) -> Vec<UiCommand> {
        std::mem::take(&mut self.commands)
    }
}

/// Applies an answer of the database worker to the screen that asked. `analysis_files` name the
/// analysis parameters and lenses the reinspection screen measures stored images again with.
pub fn apply_answer(
    review: &mut ReviewState,
    history: &mut HistoryState,
    analysis_files: &crate::station::config::AnalysisFiles,
    answer: Answer,
) {
    match answer {
        Answer::ReviewQueue(Ok((rows, total, waiting, looks))) => {
            review.rows = rows;
            review.total = total;
            review.second_pass_waiting = waiting;
            review.second_looks = looks;
        }
        Answer::ReviewQueue(Err(e)) => review.message = Some(e),
        Answer::Cube { label, result } => {
            if review.selected.as_deref() != Some(label.as_str()) {
                return; // another cube was selected meanwhile
            }
            match result {
                Ok((faces, decisions)) => {
                    let first = review.faces_of.as_deref() != Some(label.as_str());
                    review.decisions = decisions;
                    if first {
                        review.faces = faces;
                        review.faces_of = Some(label);
                        review.load_images(analysis_files.clone());
                    }
                }
                Err(e) => review.message = Some(e),
            }
        }
        Answer::Runs(Ok(runs)) => history.runs = runs,
        Answer::Runs(Err(e)) => history.message = Some(e),
        Answer::Exported(m) => history.message = Some(m),
    }
}
