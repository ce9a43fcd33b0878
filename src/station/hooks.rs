//! The narrow door through which a simulation reaches the controller: fault injection and the
//! simulated truth of the last frames. The controller knows only this trait; the simulated station
//! (`sim::station::SimHooks`) implements it. A station on hardware has no hooks.

use std::fmt;
use std::str::FromStr;

/// The true `[x_hole, y_hole, size_x, size_y, hole_d]` (mm) of the face each camera (index 1‥6)
/// saw in its last frame; None for an empty platform or a station without a simulation.
pub type Truths = [Option<[f64; 5]>; 7];

/// Faults of the simulated robot arm, each acted out once.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ArmFault {
    /// The next move stops with error 31 (collision caused abnormal current).
    Collision,
    /// The controller's emergency-stop button (error 1) at the next move.
    EmergencyStop,
    /// The next joint move is refused with error 23 (joint limit).
    JointLimit,
    /// The suction sensor never comes on at the next grip.
    SuctionFail,
    /// Every connection is dropped at the next command.
    Drop,
    /// The next release does not let go: the cube stays on the cup, the suction sensor on.
    Jam,
    /// The cup loses the cube it holds at the next move (the suction sensor goes off on the way).
    LoseGrip,
    /// The safety relay keeps the arm's own emergency-stop input cut: the controller refuses to
    /// enable (error 1) until it is restored.
    EstopCut,
    /// The arm's emergency-stop input is closed again.
    EstopRestored,
}

impl ArmFault {
    pub const ALL: [ArmFault; 9] = [
        ArmFault::Collision,
        ArmFault::EmergencyStop,
        ArmFault::JointLimit,
        ArmFault::SuctionFail,
        ArmFault::Drop,
        ArmFault::Jam,
        ArmFault::LoseGrip,
        ArmFault::EstopCut,
        ArmFault::EstopRestored,
    ];
    pub fn name(self) -> &'static str {
        match self {
            ArmFault::Collision => "collision",
            ArmFault::EmergencyStop => "estop",
            ArmFault::JointLimit => "joint-limit",
            ArmFault::SuctionFail => "suction",
            ArmFault::Drop => "drop",
            ArmFault::Jam => "jam",
            ArmFault::LoseGrip => "lose-grip",
            ArmFault::EstopCut => "estop-cut",
            ArmFault::EstopRestored => "estop-restored",
        }
    }
}

impl FromStr for ArmFault {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        ArmFault::ALL.into_iter().find(|k| k.name() == s).ok_or_else(|| {
            let names: Vec<&str> = ArmFault::ALL.iter().map(|k| k.name()).collect();
            format!("unknown arm fault {s:?} (one of {})", names.join(", "))
        })
    }
}

/// A fault the simulated station acts out once, with a real cause where the software is concerned:
/// a closed pseudo-terminal, a firmware that stops answering, a driver that never signals READY, a
/// camera that delivers nothing or black, another connection holding the database's write lock
/// beyond the busy timeout, an arm that errors or drops its connection.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Injection {
    /// The serial cable is pulled just before a move command.
    Serial,
    /// The board stops answering (a hung firmware) at the next servo command.
    Silent,
    /// The next move never ends (READY stays low): the firmware reports a timeout.
    Stall,
    /// Camera 2 delivers no frame.
    CameraTimeout,
    /// Camera 5 delivers a black frame.
    BlackFrame,
    /// Another connection takes the database's write lock and holds it past the busy timeout.
    DatabaseLocked,
    Arm(ArmFault),
    /// The slot the sorting arm places the next cube in does not take it (a jam in the box).
    Jam,
    /// The loading arm's next grip is not held twice (a cube the cup cannot hold): the position
    /// is recorded `failed`.
    LoaderMiss,
    /// The board's replies are lost on the cable during the next move: the station gives up on a
    /// move that the driver completes.
    MoveLost,
    /// The loading arm's next release over the platform does not let go: the cube stays on the cup.
    LoaderJam,
    /// The loading arm's cup loses its next cube on the way to the platform.
    LoaderDrop,
}

impl Injection {
    /// The station's injections (the arm's come from [`ArmFault::ALL`]).
    pub const STATION: [Injection; 7] = [
        Injection::Serial,
        Injection::Silent,
        Injection::Stall,
        Injection::MoveLost,
        Injection::CameraTimeout,
        Injection::BlackFrame,
        Injection::DatabaseLocked,
    ];

    /// The unattended station's injections.
    pub const UNATTENDED: [Injection; 4] =
        [Injection::Jam, Injection::LoaderMiss, Injection::LoaderJam, Injection::LoaderDrop];

    /// Every injection.
    pub fn all() -> impl Iterator<Item = Injection> {
        Self::STATION.into_iter().chain(Self::UNATTENDED).chain(ArmFault::ALL.into_iter().map(Injection::Arm))
    }
}

impl fmt::Display for Injection {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Injection::Serial => f.write_str("serial"),
            Injection::Silent => f.write_str("silent"),
            Injection::Stall => f.write_str("stall"),
            Injection::CameraTimeout => f.write_str("camera"),
            Injection::BlackFrame => f.write_str("black"),
            Injection::DatabaseLocked => f.write_str("db"),
            Injection::Arm(a) => write!(f, "arm-{}", a.name()),
            Injection::Jam => f.write_str("jam"),
            Injection::LoaderMiss => f.write_str("loader-miss"),
            Injection::MoveLost => f.write_str("move-lost"),
            Injection::LoaderJam => f.write_str("loader-jam"),
            Injection::LoaderDrop => f.write_str("loader-drop"),
        }
    }
}

impl FromStr for Injection {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if let Some(a) = s.strip_prefix("arm-") {
            return a.parse().map(Injection::Arm);
        }
        Injection::STATION.into_iter().chain(Injection::UNATTENDED).find(|k| k.to_string() == s).ok_or_else(|| {
            let names: Vec<String> = Injection::all().map(|k| k.to_string()).collect();
            format!("unknown fault {s:?} (one of {})", names.join(", "))
        })
    }
}

/// What the controller may ask of a simulation.
pub trait SimulationHooks: Send {
    /// Arms a fault; Err says why it cannot be (e.g. an arm fault without a simulated arm).
    fn inject(&self, fault: Injection) -> Result<(), String>;
    /// The truth of the frames just taken.
    fn last_truths(&self) -> Truths;
    /// The operator took every cube off the carousel (and out of the arms' cups): the simulated
    /// person does it in the world, whatever the loader.
    fn carousel_cleared(&self) {}
    /// The operator took a cube the station did not load off `platform` (one the loading arm
    /// dropped there), acknowledging the fault that showed it.
    fn stray_taken_off(&self, _platform: usize) {}
    /// The simulated cube a loading arm just put on `platform`: its id and true verdict.
    fn cube_loaded(&self, _platform: usize) -> Option<(String, Option<crate::classify::Verdict>)> {
        None
    }
    /// The station raised a fault of `kind` (after trying to record it): the simulated world
    /// may react, e.g. the connection that held the database's write lock lets go.
    fn fault_raised(&self, _kind: crate::station::FaultKind) {}
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn injections_parse_from_their_names() {
        for i in Injection::all() {
            assert_eq!(i.to_string().parse::<Injection>().unwrap(), i);
        }
        assert_eq!("db".parse::<Injection>().unwrap(), Injection::DatabaseLocked);
        assert_eq!("arm-collision".parse::<Injection>().unwrap(), Injection::Arm(ArmFault::Collision));
        let e = "smoke".parse::<Injection>().unwrap_err();
        assert!(e.contains("stall") && e.contains("arm-drop"), "{e}");
        assert!("arm-smoke".parse::<Injection>().is_err());
    }
}
