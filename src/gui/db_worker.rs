//! The window's one database worker: the thread `gui-db` owns a read-only connection to the
//! station database, answers [`Query`]s sent over a channel, and wakes the window when an answer is
//! ready. The UI thread never opens the database: a screen asks, keeps the last answer as its cache,
//! and asks again when something changed (an event of the station, a decision written, a filter
//! edited) or when the answer is a few seconds old. One query of each kind is in flight at a time.

use crate::station::db::{Database, QueueRow, RunRow, SecondLook, StoredFace};
use crate::station::Decision;
use std::path::PathBuf;
use std::sync::mpsc;
use std::sync::{Arc, Mutex};

/// A decision: (utc, user, decision, note).
pub type DecisionRow = (String, String, Decision, String);

#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub enum Query {
    /// The reinspection queue under a reason filter, the second-pass queue's length and, for the
    /// selected cube, its second looks.
    ReviewQueue { filter: String, selected: Option<String> },
    /// A cube's stored faces and decisions.
    Cube { label: String },
    /// Every run with its counts.
    Runs,
    /// A run's cubes and faces written as CSV.
    ExportRun { run: i64, path: PathBuf },
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum QueryKind {
    ReviewQueue,
    Cube,
    Runs,
    ExportRun,
}

impl Query {
    pub fn kind(&self) -> QueryKind {
        match self {
            Query::ReviewQueue { .. } => QueryKind::ReviewQueue,
            Query::Cube { .. } => QueryKind::Cube,
            Query::Runs => QueryKind::Runs,
            Query::ExportRun { .. } => QueryKind::ExportRun,
        }
    }
}

#[derive(Debug)]
pub enum Answer {
    /// The queue's first page, the queue's size under the filter, the second-pass queue's length
    /// and the selected cube's second looks.
    ReviewQueue(Result<(Vec<QueueRow>, usize, usize, Vec<SecondLook>), String>),
    Cube {
        label: String,
        result: Result<(Vec<StoredFace>, Vec<DecisionRow>), String>,
    },
    Runs(Result<Vec<RunRow>, String>),
    /// The export's one-line report.
    Exported(String),
}

impl Answer {
    fn kind(&self) -> QueryKind {
        match self {
            Answer::ReviewQueue(_) => QueryKind::ReviewQueue,
            Answer::Cube { .. } => QueryKind::Cube,
            Answer::Runs(_) => QueryKind::Runs,
            Answer::Exported(_) => QueryKind::ExportRun,
        }
    }
}

/// The UI's handle on the worker.
pub struct DbWorker {
    queries: mpsc::Sender<Query>,
    answers: mpsc::Receiver<Answer>,
    in_flight: std::collections::HashSet<QueryKind>,
    /// Queries asked while one of their kind was in flight: the newest is sent when it returns.
    waiting: std::collections::HashMap<QueryKind, Query>,
    repaint: Arc<Mutex<Option<egui::Context>>>,
    /// The worker thread could not be started (the window then shows no database screens' data).
    pub error: Option<String>,
}

impl DbWorker {
    pub fn start(path: PathBuf) -> Self {
        let (qtx, qrx) = mpsc::channel::<Query>();
        let (atx, arx) = mpsc::channel::<Answer>();
        let repaint: Arc<Mutex<Option<egui::Context>>> = Arc::new(Mutex::new(None));
        let wake = repaint.clone();
        let spawned = std::thread::Builder::new().name("gui-db".into()).spawn(move || {
            let mut db: Option<Database> = None;
            for q in qrx {
                let answer = answer(&path, &mut db, q);
                if atx.send(answer).is_err() {
                    break;
                }
                if let Some(ctx) = wake.lock().ok().and_then(|c| c.clone()) {
                    ctx.request_repaint();
                }
            }
        });
        Self {
            queries: qtx,
            answers: arx,
            in_flight: Default::default(),
            waiting: Default::default(),
            repaint,
            error: spawned.err().map(|e| format!("cannot start the database worker: {e}")),
        }
    }

    /// Asks; a query of a kind already in flight waits for it (only the newest is kept).
    pub fn ask(&mut self, q: Query) {
        let kind = q.kind();
        if self.in_flight.contains(&kind) {
            self.waiting.insert(kind, q);
            return;
        }
        if self.queries.send(q).is_ok() {
            self.in_flight.insert(kind);
        }
    }

    pub fn busy(&self, kind: QueryKind) -> bool {
        self.in_flight.contains(&kind)
    }

    /// The answers that arrived since the last call (never blocks); `ctx` is woken for later ones.
    pub fn answers(&mut self, ctx: &egui::Context) -> Vec<Answer> {
        if let Ok(mut c) = self.repaint.lock() {
            if c.is_none() {
                *c = Some(ctx.clone());
            }
        }
        let got: Vec<Answer> = self.answers.try_iter().collect();
        for a in &got {
            let kind = a.kind();
            self.in_flight.remove(&kind);
            if let Some(next) = self.waiting.remove(&kind) {
                self.ask(next);
            }
        }
        got
    }
}

fn answer(path: &std::path::Path, db: &mut Option<Database>, q: Query) -> Answer {
    // Opened on the first query and again after a failure (the file may appear once the station
    // writes its first run).
    let conn: Result<&Database, String> = match db {
        Some(d) => Ok(d),
        None => match Database::open_read_only(path) {
            Ok(d) => Ok(db.insert(d)),
            Err(e) => Err(e.to_string()),
        },
    };
    match conn.and_then(|d| ask(d, &q)) {
        Ok(a) => a,
        Err(e) => {
            *db = None;
            failure(&q, e)
        }
    }
}

/// Rows of the reinspection queue the screen lists (newest first): a year's queue holds tens of
/// thousands, a lead works from the newest and narrows with the filter.
pub const REVIEW_PAGE: usize = 500;

/// A query answered from the database; Err is the database's message.
fn ask(d: &Database, q: &Query) -> Result<Answer, String> {
    let s = |e: crate::station::db::DbError| e.to_string();
    Ok(match q {
        Query::ReviewQueue { filter, selected } => {
            let (rows, total) = d.reinspection_queue_page(filter, 0, REVIEW_PAGE).map_err(s)?;
            let waiting = d.remeasure_queue().map_err(s)?.len();
            let looks = match selected {
                Some(label) => d.remeasurements(label).map_err(s)?,
                None => Vec::new(),
            };
            Answer::ReviewQueue(Ok((rows, total, waiting, looks)))
        }
        Query::Cube { label } => Answer::Cube {
            label: label.clone(),
            result: Ok((d.cube_faces(label).map_err(s)?, d.decisions(label).map_err(s)?)),
        },
        Query::Runs => Answer::Runs(Ok(d.runs().map_err(s)?)),
        Query::ExportRun { run, path } => {
            if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                let _ = std::fs::create_dir_all(dir);
            }
            let n = d.export_run_csv(*run, path).map_err(s)?;
            Answer::Exported(format!("run {run}: {n} rows written to {}", path.display()))
        }
    })
}

/// The answer of a query the database could not answer.
fn failure(q: &Query, e: String) -> Answer {
    match q {
        Query::ReviewQueue { .. } => Answer::ReviewQueue(Err(e)),
        Query::Cube { label } => Answer::Cube { label: label.clone(), result: Err(e) },
        Query::Runs => Answer::Runs(Err(e)),
        Query::ExportRun { .. } => Answer::Exported(e),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::station::lease::Lease;

    fn wait(w: &mut DbWorker, ctx: &egui::Context) -> Answer {
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
        loop {
            if let Some(a) = w.answers(ctx).pop() {
                return a;
            }
            assert!(std::time::Instant::now() < deadline, "no answer");
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
    }

    #[test]
    fn answers_arrive_by_channel_and_a_missing_database_is_a_message() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w.sqlite");
        let ctx = egui::Context::default();
        let mut w = DbWorker::start(path.clone());
        // No file yet: a message, not a panic, and the worker stays up.
        w.ask(Query::Runs);
        match wait(&mut w, &ctx) {
            Answer::Runs(Err(e)) => assert!(e.contains("w.sqlite"), "{e}"),
            other => panic!("{other:?}"),
        }
        // The station writes a run; the next query sees it.
        let lease = Lease::acquire(&path).unwrap();
        let db = Database::open(&path).unwrap();
        db.start_run("simulated", "{}", "test").unwrap();
        drop(lease);
        w.ask(Query::Runs);
        match wait(&mut w, &ctx) {
            Answer::Runs(Ok(runs)) => assert_eq!(runs.len(), 1),
            other => panic!("{other:?}"),
        }
        // A second query of a kind in flight waits for the first and is then sent.
        w.ask(Query::ReviewQueue { filter: String::new(), selected: None });
        w.ask(Query::ReviewQueue { filter: "p_bump".into(), selected: None });
        assert!(w.busy(QueryKind::ReviewQueue));
        let mut answered = 0;
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
        while answered < 2 {
            answered += w.answers(&ctx).len();
            assert!(std::time::Instant::now() < deadline, "{answered} answers");
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        assert!(!w.busy(QueryKind::ReviewQueue));
    }
}
