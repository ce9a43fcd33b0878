//! The typed lifecycle of the station's record: what a cube *is* (its [`Verdict`], as the
//! classifier said), where it *went* ([`Destination`], and a [`Detour`] when the two differ), where
//! it is in its life ([`CubeState`]), the [`RunStatus`], the [`FaultKind`] of a stop and a shift
//! lead's [`Decision`]. Each enum is written to and read from the database in one place: its
//! `as_str` / `FromStr` pair, used by the `rusqlite` `ToSql`/`FromSql` impls below. Strings appear
//! only at the edges (database columns, CSV files, the screen).
//!
//! ```text
//!            load                 verdict committed              fell into its box /
//!   ───────► on_carousel ───────► classified ──────────────────► sorted  (destination: box or slot)
//!                 │                    │        arm placed it
//!                 │ fault with the     │ fault with the stage
//!                 │ stage unknown,     │ unknown, emergency stop,
//!                 │ crash, Home        │ crash, Home
//!                 └────────────────────┴────────────────────────► flagged (taken off for reinspection)
//! ```

use crate::classify::Verdict;
use rusqlite::types::{FromSql, FromSqlError, FromSqlResult, ToSql, ToSqlOutput, ValueRef};
use std::fmt;
use std::str::FromStr;

/// A value that a stored text did not name.
#[derive(Debug, thiserror::Error)]
#[error("{what}: {value:?} is not one of {expected}")]
pub struct ParseError {
    pub what: &'static str,
    pub value: String,
    pub expected: String,
}

/// Text enums: one table of (value, text) per enum drives `as_str`, `FromStr`, `Display` and SQL.
macro_rules! text_enum {
    ($ty:ident, $what:literal, { $($v:ident => $s:literal),+ $(,)? }) => {
        impl $ty {
            pub const ALL: &'static [$ty] = &[$($ty::$v),+];
            pub fn as_str(self) -> &'static str {
                match self { $($ty::$v => $s),+ }
            }
        }
        impl FromStr for $ty {
            type Err = ParseError;
            fn from_str(s: &str) -> Result<Self, ParseError> {
                match s {
                    $($s => Ok($ty::$v),)+
                    _ => Err(ParseError {
                        what: $what,
                        value: s.to_string(),
                        expected: [$($s),+].join(", "),
                    }),
                }
            }
        }
        impl fmt::Display for $ty {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.as_str())
            }
        }
        impl ToSql for $ty {
            fn to_sql(&self) -> rusqlite::Result<ToSqlOutput<'_>> {
                Ok(ToSqlOutput::from(self.as_str()))
            }
        }
        impl FromSql for $ty {
            fn column_result(v: ValueRef<'_>) -> FromSqlResult<Self> {
                v.as_str()?.parse().map_err(|e: ParseError| FromSqlError::Other(Box::new(e)))
            }
        }
    };
}

impl FromStr for Verdict {
    type Err = ParseError;
    fn from_str(s: &str) -> Result<Self, ParseError> {
        match s {
            "acceptable" => Ok(Verdict::Acceptable),
            "reinspect" => Ok(Verdict::Reinspect),
            "defective" => Ok(Verdict::Defective),
            _ => Err(ParseError {
                what: "verdict",
                value: s.to_string(),
                expected: "acceptable, reinspect, defective".into(),
            }),
        }
    }
}

impl ToSql for Verdict {
    fn to_sql(&self) -> rusqlite::Result<ToSqlOutput<'_>> {
        Ok(ToSqlOutput::from(self.as_str()))
    }
}

impl FromSql for Verdict {
    fn column_result(v: ValueRef<'_>) -> FromSqlResult<Self> {
        v.as_str()?.parse().map_err(|e: ParseError| FromSqlError::Other(Box::new(e)))
    }
}

/// Where a cube in the station's record is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
pub enum CubeState {
    /// Loaded; no verdict yet.
    OnCarousel,
    /// Verdict committed (before the valve or the arm acts on it).
    Classified,
    /// It reached its destination.
    Sorted,
    /// Taken off for reinspection (after a fault, a crash, Home or the end of a run).
    Flagged,
}
text_enum!(CubeState, "cube state", {
    OnCarousel => "on_carousel",
    Classified => "classified",
    Sorted => "sorted",
    Flagged => "flagged",
});

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
pub enum RunStatus {
    Running,
    Ended,
    /// Its process ended without ending the run (crash, kill, power cut); found by `recover`.
    Interrupted,
}
text_enum!(RunStatus, "run status", {
    Running => "running",
    Ended => "ended",
    Interrupted => "interrupted",
});

/// Why the station stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
pub enum FaultKind {
    /// The board does not answer, or its serial connection failed.
    Board,
    /// A move did not end (stall, driver alarm) or was interrupted.
    Move,
    /// A camera delivered no frame.
    Camera,
    /// A camera delivered a black frame.
    BlackFrame,
    /// The results database refused a write.
    Database,
    /// The robot arm reported an error or lost its connection.
    Arm,
    /// The slot of a cube's category is full.
    BoxFull,
    /// The operator pressed EMERGENCY STOP.
    EmergencyStop,
    /// The controller's model of the carousel disagrees with a command.
    Carousel,
    /// The loading arm reported an error or lost its connection.
    Loader,
    /// The interlock refused a move: an arm over the carousel while the stage was to turn, or two
    /// arms in the zone at once.
    Interlock,
    /// The periodic reference check found the calibration out of its limit.
    RecalibrationDue,
    /// The reinspection or defective box under the stage is full.
    RejectBoxFull,
    /// The board's count of completed moves disagrees with the station's: the stage is homed to
    /// its index before it turns again.
    PositionLost,
    /// The loading arm's cup still holds the cube after the release over the platform.
    LoaderHeldCube,
    /// A camera's control read back with another value than the one set (or changed since).
    CameraSettings,
}
text_enum!(FaultKind, "fault kind", {
    Board => "board",
    Move => "move",
    Camera => "camera",
    BlackFrame => "black",
    Database => "database",
    Arm => "arm",
    BoxFull => "box full",
    EmergencyStop => "emergency stop",
    Carousel => "carousel",
    Loader => "loader",
    Interlock => "interlock",
    RecalibrationDue => "recalibration due",
    RejectBoxFull => "reject box full",
    PositionLost => "stage position lost",
    LoaderHeldCube => "loader held cube",
    CameraSettings => "camera settings",
});

/// What became of a position of the input box.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum PositionState {
    /// The loading arm is taking the cube there (written before the grip; a station that stopped
    /// with a position in this state asks the operator where that cube is).
    Picking,
    /// Its cube was put on the load platform (the cube's row names the position).
    Picked,
    /// The cup found nothing there.
    Empty,
    /// A cube is there but suction was not reached twice, or the operator took it out: it stays
    /// for a person.
    Failed,
    /// The cup lost its cube between the box and the platform (the suction sensor went off in
    /// transit): the cube lies somewhere on the way, for a person to find.
    Dropped,
}
text_enum!(PositionState, "input position state", {
    Picking => "picking",
    Picked => "picked",
    Empty => "empty",
    Failed => "failed",
    Dropped => "dropped",
});

impl PositionState {
    /// Accounted for: the loader does not come back to it.
    pub fn is_final(self) -> bool {
        !matches!(self, PositionState::Picking)
    }
}

/// A shift lead's decision on a cube in the reinspection queue.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
pub enum Decision {
    Remeasure,
    Accept,
    Reject,
}
text_enum!(Decision, "decision", {
    Remeasure => "remeasure",
    Accept => "accept",
    Reject => "reject",
});

impl Decision {
    /// The effective verdict a decision gives its cube: accepted is acceptable, rejected is
    /// defective; a re-measure leaves it to the second look.
    pub fn verdict(self) -> Option<crate::classify::Verdict> {
        match self {
            Decision::Accept => Some(crate::classify::Verdict::Acceptable),
            Decision::Reject => Some(crate::classify::Verdict::Defective),
            Decision::Remeasure => None,
        }
    }
}

/// What a signed-in person may do. Ordered: a lead may do what an operator may, an admin what a lead may.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize)]
pub enum Role {
    /// Trigger, pause, emergency stop: the window without signing in.
    Operator,
    /// Reinspection decisions, box replacement, arm faults with a cube question, calibration.
    Lead,
    /// Settings and users.
    Admin,
}
text_enum!(Role, "role", {
    Operator => "operator",
    Lead => "lead",
    Admin => "admin",
});

/// What an audit-trail row records.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
pub enum AuditAction {
    UserAdded,
    UserDisabled,
    UserEnabled,
    RoleChanged,
    SignIn,
    SignInRefused,
    SignOut,
    Decision,
    SettingsChanged,
    CalibrationChanged,
    BoxReplaced,
    FaultAcknowledged,
    InputBoxReplaced,
    SlotCleared,
    LoaderCubeAnswered,
    BoxEmptied,
    InstanceAdopted,
    StopReset,
    StopRecovered,
    UnixLinked,
}
text_enum!(AuditAction, "audit action", {
    UserAdded => "user added",
    UserDisabled => "user disabled",
    UserEnabled => "user enabled",
    RoleChanged => "role changed",
    SignIn => "sign in",
    SignInRefused => "sign in refused",
    SignOut => "sign out",
    Decision => "decision",
    SettingsChanged => "settings changed",
    CalibrationChanged => "calibration changed",
    BoxReplaced => "box replaced",
    FaultAcknowledged => "fault acknowledged",
    InputBoxReplaced => "input box replaced",
    SlotCleared => "slot cleared",
    LoaderCubeAnswered => "loader cube answered",
    BoxEmptied => "box emptied",
    InstanceAdopted => "database adopted",
    StopReset => "emergency stop reset",
    StopRecovered => "emergency stop recovered",
    UnixLinked => "unix login linked",
});

/// Why a cube's destination differs from what its verdict alone would give.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
pub enum Detour {
    /// It did not roll between the imaging points: no category, not picked.
    NoRoll,
    /// Robot mode: a face could not be measured, so it has no category and is not picked.
    NoCategory,
    /// Robot mode: the arm did not reach suction in two attempts; it fell into the box below.
    SuctionNotReached,
    /// Robot mode: the slot of its category was full and the box was not replaced.
    SlotFull,
    /// Taken off the carousel for reinspection (fault with the stage unknown, crash, Home, end of
    /// run); the note says which.
    TakenOff,
    /// Robot mode: its slot did not take it (the cube stayed on the cup after release); the slot
    /// is blocked until a lead clears it.
    SlotJammed,
    /// Robot mode: the slot of its category is blocked after a jam.
    SlotBlocked,
}
text_enum!(Detour, "destination reason", {
    NoRoll => "did not roll",
    NoCategory => "no category",
    SuctionNotReached => "arm did not reach suction",
    SlotFull => "slot full",
    TakenOff => "taken off for reinspection",
    SlotJammed => "slot jammed",
    SlotBlocked => "slot blocked",
});

/// Where a cube went (or goes): a box under the sorting valve, or a slot of the robot's sorting box
/// (1‥48 with the paper's categories, at most 255; slot `n` holds category `n`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize)]
pub enum Destination {
    Box(Verdict),
    Slot(u8),
}

impl Destination {
    /// A slot, checked to be numbered from 1.
    pub fn slot(n: u8) -> Option<Self> {
        (n >= 1).then_some(Destination::Slot(n))
    }

    pub fn slot_number(self) -> Option<u8> {
        match self {
            Destination::Slot(n) => Some(n),
            Destination::Box(_) => None,
        }
    }
}

impl fmt::Display for Destination {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Destination::Box(v) => f.write_str(v.as_str()),
            Destination::Slot(n) => write!(f, "slot {n}"),
        }
    }
}

impl FromStr for Destination {
    type Err = ParseError;
    fn from_str(s: &str) -> Result<Self, ParseError> {
        let bad = || ParseError {
            what: "destination",
            value: s.to_string(),
            expected: "acceptable, reinspect, defective, slot 1 … slot 255".into(),
        };
        match s.strip_prefix("slot ") {
            Some(n) => n.parse::<u8>().ok().and_then(Destination::slot).ok_or_else(bad),
            None => s.parse::<Verdict>().map(Destination::Box).map_err(|_| bad()),
        }
    }
}

impl ToSql for Destination {
    fn to_sql(&self) -> rusqlite::Result<ToSqlOutput<'_>> {
        Ok(ToSqlOutput::from(self.to_string()))
    }
}

impl FromSql for Destination {
    fn column_result(v: ValueRef<'_>) -> FromSqlResult<Self> {
        v.as_str()?.parse().map_err(|e: ParseError| FromSqlError::Other(Box::new(e)))
    }
}

/// Where a classified cube is sent, and why when that differs from its verdict (pure: the rules
/// of the prototype and of the paper's robot system, §5).
///
/// - Valve station: into the box of its verdict.
/// - Robot station: the arm picks every cube that is not defective and has a category (cubes in
///   the reinspect band included: their holes are placed by category, the paper's "does not pick
///   it up" is for defects), into the slot of its category; the others fall into the defective box
///   below the pick position — a cube that did not roll, or one with an unmeasured face, with the
///   reason.
pub fn plan_destination(
    verdict: Verdict,
    category: Option<u8>,
    no_roll: bool,
    robot: bool,
) -> (Destination, Option<Detour>) {
    if !robot {
        return (Destination::Box(verdict), None);
    }
    let defective = Destination::Box(Verdict::Defective);
    match (verdict, no_roll, category.and_then(Destination::slot)) {
        (Verdict::Defective, _, _) => (defective, None),
        (_, true, _) => (defective, Some(Detour::NoRoll)),
        (_, false, Some(slot)) => (slot, None),
        (_, false, None) => (defective, Some(Detour::NoCategory)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_value_round_trips_through_its_text() {
        for s in CubeState::ALL {
            assert_eq!(s.as_str().parse::<CubeState>().unwrap(), *s);
        }
        for s in RunStatus::ALL {
            assert_eq!(s.as_str().parse::<RunStatus>().unwrap(), *s);
        }
        for s in FaultKind::ALL {
            assert_eq!(s.as_str().parse::<FaultKind>().unwrap(), *s);
        }
        for s in Decision::ALL {
            assert_eq!(s.as_str().parse::<Decision>().unwrap(), *s);
        }
        for s in Detour::ALL {
            assert_eq!(s.as_str().parse::<Detour>().unwrap(), *s);
        }
        assert_eq!("slot 48".parse::<Destination>().unwrap(), Destination::Slot(48));
        assert_eq!("slot 1".parse::<Destination>().unwrap(), Destination::Slot(1));
        // Two cuts per face axis: 243 categories and slots.
        assert_eq!("slot 243".parse::<Destination>().unwrap(), Destination::Slot(243));
        assert_eq!("defective".parse::<Destination>().unwrap(), Destination::Box(Verdict::Defective));
        for bad in ["slot 0", "slot 256", "slot -1", "slot", "box", "Acceptable", ""] {
            let e = bad.parse::<Destination>().unwrap_err().to_string();
            assert!(e.contains("destination") && e.contains("slot 255"), "{bad}: {e}");
        }
        assert!("slot 5".parse::<Verdict>().is_err(), "a slot is not a verdict");
        assert!("sorted ".parse::<CubeState>().is_err());
    }

    #[test]
    fn sqlite_stores_the_texts_and_refuses_unknown_ones() {
        let c = rusqlite::Connection::open_in_memory().unwrap();
        c.execute_batch("CREATE TABLE t (v TEXT, d TEXT)").unwrap();
        c.execute("INSERT INTO t VALUES (?1, ?2)", rusqlite::params![Verdict::Reinspect, Destination::Slot(7)])
            .unwrap();
        let (v, d): (String, String) = c.query_row("SELECT v, d FROM t", [], |r| Ok((r.get(0)?, r.get(1)?))).unwrap();
        assert_eq!((v.as_str(), d.as_str()), ("reinspect", "slot 7"));
        let (v, d): (Verdict, Destination) =
            c.query_row("SELECT v, d FROM t", [], |r| Ok((r.get(0)?, r.get(1)?))).unwrap();
        assert_eq!((v, d), (Verdict::Reinspect, Destination::Slot(7)));
        c.execute("UPDATE t SET v = 'slot 7'", []).unwrap();
        assert!(c.query_row("SELECT v FROM t", [], |r| r.get::<_, Verdict>(0)).is_err());
    }
}

/// Where an emergency stop came from (the `stops` table's `how`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
pub enum StopSource {
    /// The window's EMERGENCY STOP button.
    Button,
    /// The stop chain opened (a mushroom button, the safety relay).
    Chain,
    /// The stop button wired to the board's STOP input.
    StopInput,
    /// `cubeqc estop` through the service's stop socket.
    Socket,
    /// The board's own latch, found set while the record held no stop (the board restarted).
    Board,
    /// The simulated runner's operator.
    Simulation,
}
text_enum!(StopSource, "stop source", {
    Button => "button",
    Chain => "chain",
    StopInput => "stop input",
    Socket => "socket",
    Board => "board",
    Simulation => "simulation",
});

impl StopSource {
    /// `emergency stop from the button`, `… through the socket by alice`.
    pub fn describe(self, unix_user: Option<&str>) -> String {
        let base = match self {
            StopSource::Button => "emergency stop from the button".to_string(),
            StopSource::Chain => "the stop chain opened".to_string(),
            StopSource::StopInput => "the board's stop input".to_string(),
            StopSource::Socket => "emergency stop through the stop socket".to_string(),
            StopSource::Board => "the board's own stop latch (it restarted)".to_string(),
            StopSource::Simulation => "emergency stop by the simulated operator".to_string(),
        };
        match unix_user {
            Some(u) => format!("{base} by {u}"),
            None => base,
        }
    }
}
