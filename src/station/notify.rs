//! Calling someone when an unattended station stops: the configured command (`[notify] command`,
//! run through `sh -c`) gets the stop as one JSON object on its standard input. It runs on a
//! `notify` thread of its own, so a command that fails or hangs never holds up the station; one
//! still running after `timeout_ms` is killed. What became of each call comes back over a channel
//! and goes into the record.

use serde::Serialize;
use std::io::Write;
use std::process::{Command, Stdio};
use std::sync::mpsc::{self, Receiver, Sender};
use std::time::{Duration, Instant};

/// One stop, as the notify command receives it.
#[derive(Clone, Debug, Serialize)]
pub struct StopNotice {
    pub station: String,
    /// UTC, ISO 8601.
    pub time: String,
    /// A fault kind (`recalibration due`, `box full`, …), `input box done` or `stopped`.
    pub kind: String,
    pub message: String,
    pub counts: NoticeCounts,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct NoticeCounts {
    pub cubes: usize,
    pub acceptable: usize,
    pub reinspect: usize,
    pub defective: usize,
    pub unaccounted: usize,
    /// The input box's positions still to go, when the station loads from one.
    pub input_to_go: Option<usize>,
}

/// What became of one call.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Outcome {
    pub kind: String,
    pub message: String,
    /// `exit 0`, `exit 3: …`, `killed after 10000 ms`, `not started: …`.
    pub result: String,
    /// True when the command ran and exited 0.
    pub ok: bool,
}

/// Runs the notify command per stop on threads of their own; outcomes come back on `outcomes`.
pub struct Notifier {
    command: String,
    timeout: Duration,
    tx: Sender<Outcome>,
    pub outcomes: Receiver<Outcome>,
    /// Calls whose outcome has not come back yet.
    pub pending: usize,
}

impl Notifier {
    pub fn new(command: &str, timeout: Duration) -> Self {
        let (tx, outcomes) = mpsc::channel();
        Self { command: command.to_string(), timeout, tx, outcomes, pending: 0 }
    }

    pub fn configured(&self) -> bool {
        !self.command.trim().is_empty()
    }

    /// Calls the command for `notice` on a `notify` thread; false when nothing is configured.
    pub fn notify(&mut self, notice: StopNotice) -> bool {
        if !self.configured() {
            return false;
        }
        let (command, timeout, tx) = (self.command.clone(), self.timeout, self.tx.clone());
        let (kind, message) = (notice.kind.clone(), notice.message.clone());
        let spawned = std::thread::Builder::new().name("notify".into()).spawn(move || {
            let (result, ok) = run(&command, &notice, timeout);
            let _ = tx.send(Outcome { kind, message, result, ok });
        });
        match spawned {
            Ok(_) => self.pending += 1,
            Err(e) => {
                let _ = self.tx.send(Outcome {
                    kind: "notify".into(),
                    message: String::new(),
                    result: format!("not started: {e}"),
                    ok: false,
                });
                self.pending += 1;
            }
        }
        true
    }

    /// Outcomes that came back.
    pub fn finished(&mut self) -> Vec<Outcome> {
        let done: Vec<Outcome> = self.outcomes.try_iter().collect();
        self.pending = self.pending.saturating_sub(done.len());
        done
    }
}

/// Runs `command` with `notice` as one JSON line on stdin, killing it after `timeout`.
fn run(command: &str, notice: &StopNotice, timeout: Duration) -> (String, bool) {
    let line = match serde_json::to_string(notice) {
        Ok(l) => l + "\n",
        Err(e) => return (format!("not started: {e}"), false),
    };
    let child = Command::new("sh")
        .arg("-c")
        .arg(command)
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn();
    let mut child = match child {
        Ok(c) => c,
        Err(e) => return (format!("not started: sh -c {command:?}: {e}"), false),
    };
    if let Some(mut stdin) = child.stdin.take() {
        // A command that does not read its input still runs; a closed pipe is not its failure.
        let _ = stdin.write_all(line.as_bytes());
    }
    let started = Instant::now();
    loop {
        match child.try_wait() {
            Ok(Some(status)) => {
                let mut err = String::new();
                if let Some(mut e) = child.stderr.take() {
                    let _ = std::io::Read::read_to_string(&mut e, &mut err);
                }
                let err = err.trim();
                return match status.code() {
                    Some(0) => ("exit 0".into(), true),
                    Some(c) if err.is_empty() => (format!("exit {c}"), false),
                    Some(c) => (format!("exit {c}: {}", err.lines().last().unwrap_or_default()), false),
                    None => ("ended by a signal".into(), false),
                };
            }
            Ok(None) if started.elapsed() >= timeout => {
                let _ = child.kill();
                let _ = child.wait();
                return (format!("killed after {} ms", timeout.as_millis()), false);
            }
            Ok(None) => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => return (format!("cannot wait for it: {e}"), false),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn notice(kind: &str) -> StopNotice {
        StopNotice {
            station: "st1".into(),
            time: "2026-12-15T09:00:00Z".into(),
            kind: kind.into(),
            message: "input box B1 done".into(),
            counts: NoticeCounts { cubes: 3, acceptable: 2, defective: 1, ..Default::default() },
        }
    }

    fn wait(n: &mut Notifier) -> Outcome {
        let o = n.outcomes.recv_timeout(Duration::from_secs(20)).expect("an outcome");
        n.pending -= 1;
        o
    }

    #[test]
    fn the_command_gets_one_json_line_per_stop() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("calls.jsonl");
        let mut n = Notifier::new(&format!("cat >> '{}'", out.display()), Duration::from_secs(10));
        assert!(n.notify(notice("input box done")));
        assert_eq!(wait(&mut n).result, "exit 0");
        assert!(n.notify(notice("recalibration due")));
        assert!(wait(&mut n).ok);
        let text = std::fs::read_to_string(&out).unwrap();
        let lines: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
        assert_eq!(lines.len(), 2);
        assert_eq!(lines[0]["kind"], "input box done");
        assert_eq!(lines[1]["kind"], "recalibration due");
        assert_eq!(lines[0]["station"], "st1");
        assert_eq!(lines[0]["counts"]["defective"], 1);
    }

    #[test]
    fn a_hanging_command_is_killed_and_a_failing_one_reported() {
        let mut n = Notifier::new("sleep 30", Duration::from_millis(300));
        let t = Instant::now();
        n.notify(notice("box full"));
        let o = wait(&mut n);
        assert_eq!(o.result, "killed after 300 ms");
        assert!(t.elapsed() < Duration::from_secs(10));
        let mut n = Notifier::new("echo 'no route to the pager' >&2; exit 3", Duration::from_secs(10));
        n.notify(notice("box full"));
        assert_eq!(wait(&mut n).result, "exit 3: no route to the pager");
        let mut n = Notifier::new("  ", Duration::from_secs(1));
        assert!(!n.notify(notice("box full")));
    }
}
