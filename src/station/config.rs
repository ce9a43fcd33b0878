//! `config/station.toml`: the station's devices, motion, sorting and storage. Every key is
//! optional; the defaults describe the simulated station, which runs when no hardware is configured.

use crate::config::{load_toml, ConfigError};
use crate::hardware::CameraSource;
use crate::station::geometry::{BoxTooSmall, SlotLayout};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StationConfig {
    /// Run every device simulated (true unless a board port and cameras are configured).
    pub simulate: bool,
    pub platforms: usize,
    pub board: BoardConfig,
    pub valve: ValveConfig,
    pub cameras: CamerasConfig,
    pub storage: StorageConfig,
    pub analysis: AnalysisFiles,
    pub sim: SimStationConfig,
    pub robot: RobotConfig,
    pub station: StationIdentity,
    pub central: CentralConfig,
    pub loader: LoaderConfig,
    pub notify: NotifyConfig,
    pub zones: ZonesConfig,
    pub stop: StopConfig,
}

/// Leaving an emergency stop: reset (releases the latch, moves nothing), recover (the recovery
/// motions), start.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StopConfig {
    /// The recovery moves the arms at this fraction of their configured speed (0 < f ≤ 1).
    pub recovery_speed_fraction: f64,
    /// An operator may reset and recover (otherwise a lead or an admin).
    pub operator_may_reset: bool,
}

impl Default for StopConfig {
    fn default() -> Self {
        Self { recovery_speed_fraction: 0.25, operator_may_reset: false }
    }
}

impl StopConfig {
    /// Who may reset and recover.
    pub fn reset_role(&self) -> super::record::Role {
        if self.operator_may_reset {
            super::record::Role::Operator
        } else {
            super::record::Role::Lead
        }
    }
}

/// The spaces over the carousel where the arms work, as the interlock knows them: the load zone
/// over the platform at the load position (the loading arm's) and the pick zone over the platform
/// at the pick position, 22.5° after imaging point 2 (the sorting arm's). Each is a cylinder of
/// `radius_mm` around the platform's centre, reaching `height_mm` above the arm's pose over the
/// platform; a pose higher up (the approach height) is out of it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ZonesConfig {
    /// The two zones lie apart: each arm may work in its own while the other is in its own. False:
    /// they are one zone, and one arm at a time is over the carousel.
    pub separate: bool,
    /// The platforms' centres from the stage's axis (the paper: an octagon of 120 mm sides with
    /// spokes of 160 mm, about 305 mm).
    pub platform_radius_mm: f32,
    pub radius_mm: f32,
    pub height_mm: f32,
}

impl Default for ZonesConfig {
    fn default() -> Self {
        Self { separate: true, platform_radius_mm: 305.0, radius_mm: 60.0, height_mm: 30.0 }
    }
}

impl ZonesConfig {
    /// Distance between the load zone's and the pick zone's centres: the chord between the load
    /// position and the pick position on the platforms' circle.
    pub fn centres_apart_mm(&self) -> f32 {
        let angle = super::geometry::PICK_POSITION_DEG.to_radians();
        2.0 * self.platform_radius_mm * (angle / 2.0).sin()
    }

    /// Whether the two zones overlap (then they are one zone, whatever `separate` says).
    pub fn overlap(&self) -> bool {
        self.centres_apart_mm() < 2.0 * self.radius_mm
    }

    /// Whether an arm's tool `pose` lies in the zone around `over_platform`, its pose over the
    /// zone's platform (both in the arm's base frame).
    pub fn contains(&self, pose: [f32; 6], over_platform: [f32; 6]) -> bool {
        (pose[0] - over_platform[0]).hypot(pose[1] - over_platform[1]) < self.radius_mm
            && pose[2] < over_platform[2] + self.height_mm
    }
}

/// The unattended station's second xArm 6: it takes cubes from the input box and puts them on the
/// load platform while the stage is at rest, and fetches the reference cube from its nest for the
/// periodic check. Poses are tool poses in the arm's base frame (x, y, z mm; roll, pitch, yaw rad).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoaderConfig {
    /// Load with the arm from the input box instead of by hand (needs the sorting arm, `robot`).
    pub enabled: bool,
    pub host: String,
    pub control_port: u16,
    pub report_port: u16,
    pub speed_mm_s: f32,
    pub acc_mm_s2: f32,
    pub approach_mm: f32,
    pub grip_timeout_ms: u64,
    pub motion_timeout_ms: u64,
    /// The input box's name in the record.
    pub box_id: String,
    pub columns: u32,
    pub rows: u32,
    pub layers: u32,
    /// Distance between neighbouring cubes along x (columns) and y (rows).
    pub pitch_mm: [f32; 2],
    /// Centre of the cube at column 1, row 1 (x, y).
    pub origin_mm: [f32; 2],
    /// Pick height of each layer, the top layer first (one entry per layer).
    pub layer_pick_z_mm: Vec<f32>,
    /// Over the load platform, where the cube is released.
    pub place_pose: [f32; 6],
    /// Where the arm waits, clear of the stage.
    pub standby_pose: [f32; 6],
    /// Where a fetched cube waits in the cup for the stage, outside the load zone (by default the
    /// approach height over `place_pose`).
    pub hover_pose: [f32; 6],
    /// The reference cube's nest (the sorting arm puts it back there: `robot.nest_pose`).
    pub nest_pose: [f32; 6],
    /// Measure the reference cube every this many production cubes (0: never).
    pub reference_every_cubes: u32,
    /// … and at least every this many hours (0: never).
    pub reference_every_hours: f64,
    /// The drift check's limit: the largest deviation of the reference cube from its calibrated
    /// values before the station stops with `recalibration due`.
    pub reference_tolerance_um: f64,
}

impl Default for LoaderConfig {
    fn default() -> Self {
        let pi = std::f32::consts::PI;
        Self {
            enabled: false,
            host: "127.0.0.1".into(),
            control_port: 503,
            report_port: 30003,
            speed_mm_s: 400.0,
            acc_mm_s2: 4000.0,
            approach_mm: 40.0,
            grip_timeout_ms: 1500,
            motion_timeout_ms: 10_000,
            box_id: "B1".into(),
            columns: 8,
            rows: 6,
            layers: 2,
            pitch_mm: [10.5, 10.5],
            origin_mm: [-200.0, 150.0],
            layer_pick_z_mm: vec![60.0, 49.5],
            place_pose: [300.0, 0.0, 60.0, pi, 0.0, 0.0],
            standby_pose: [0.0, 250.0, 200.0, pi, 0.0, 0.0],
            hover_pose: [300.0, 0.0, 100.0, pi, 0.0, 0.0],
            nest_pose: [-250.0, 0.0, 60.0, pi, 0.0, 0.0],
            reference_every_cubes: 0,
            reference_every_hours: 0.0,
            reference_tolerance_um: 3.0,
        }
    }
}

impl LoaderConfig {
    pub fn shape(&self) -> crate::station::input_box::BoxShape {
        crate::station::input_box::BoxShape { columns: self.columns, rows: self.rows, layers: self.layers }
    }

    /// Takes on another box shape; the pick heights of added layers continue the step between the
    /// first two given (one cube pitch when only one is given).
    pub fn set_shape(&mut self, shape: crate::station::input_box::BoxShape) {
        let top = self.layer_pick_z_mm.first().copied().unwrap_or(60.0);
        let step = match self.layer_pick_z_mm[..] {
            [a, b, ..] => a - b,
            _ => self.pitch_mm[1],
        };
        self.layer_pick_z_mm = (0..shape.layers).map(|l| top - l as f32 * step).collect();
        (self.columns, self.rows, self.layers) = (shape.columns, shape.rows, shape.layers);
    }

    /// The pick pose over an input position.
    pub fn pick_pose(&self, p: crate::station::input_box::InputPosition) -> [f32; 6] {
        let z = self.layer_pick_z_mm.get(p.layer as usize).copied().unwrap_or(f32::NAN);
        let [_, _, _, r, pi, w] = self.place_pose;
        [
            self.origin_mm[0] + p.column as f32 * self.pitch_mm[0],
            self.origin_mm[1] + p.row as f32 * self.pitch_mm[1],
            z,
            r,
            pi,
            w,
        ]
    }

    /// The input position under a pose (within 3 mm in x and y and 2 mm of its layer's height).
    pub fn position_at(&self, pose: [f32; 6]) -> Option<crate::station::input_box::InputPosition> {
        self.shape().positions().find(|&p| {
            let q = self.pick_pose(p);
            (q[0] - pose[0]).abs() < 3.0 && (q[1] - pose[1]).abs() < 3.0 && (q[2] - pose[2]).abs() < 2.0
        })
    }
}

/// Calling someone when an unattended station stops.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NotifyConfig {
    /// Run through `sh -c` with the stop as one JSON object on its standard input (station, time,
    /// kind, message, counts); empty: nobody is called.
    pub command: String,
    /// A command still running after this long is killed (and that is recorded).
    pub timeout_ms: u64,
}

impl Default for NotifyConfig {
    fn default() -> Self {
        Self { command: String::new(), timeout_ms: 10_000 }
    }
}

/// Who this station is in a fleet.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StationIdentity {
    /// The station's name: part of every cube's key in the central database, and its role there.
    pub name: String,
}

impl Default for StationIdentity {
    fn default() -> Self {
        Self { name: "station1".into() }
    }
}

/// The fleet's central PostgreSQL database (none: the station keeps its record locally only).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CentralConfig {
    /// `postgres://ROLE[:PASSWORD]@HOST[:PORT]/DATABASE`; empty: no central database.
    pub url: String,
    /// A `PGPASSFILE`-style file for the password when the URL has none.
    pub passfile: std::path::PathBuf,
}

/// The xArm 6 that picks good cubes at the stage and places them into the slot box (48 slots with
/// the paper's categories).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RobotConfig {
    /// Sort with the arm instead of the valve (cubes not picked fall into the defective box).
    pub enabled: bool,
    pub host: String,
    pub control_port: u16,
    pub report_port: u16,
    pub speed_mm_s: f32,
    pub acc_mm_s2: f32,
    /// Tool pose over a cube at the pick position (x, y, z mm; roll, pitch, yaw rad).
    pub pick_pose: [f32; 6],
    /// Height of the approach above the pick and place poses.
    pub approach_mm: f32,
    /// Where the arm waits, clear of the stage.
    pub standby_pose: [f32; 6],
    pub grip_timeout_ms: u64,
    pub motion_timeout_ms: u64,
    /// Sorting box: pose of slot 1 (category 1).
    pub box_origin_mm: [f32; 3],
    /// The box's slots: blocks (one per axis of the Z hole, at least 3), rows and columns in a
    /// block. It must hold the criteria's categories (3 × 4 × 4 = 48 with the paper's cuts).
    pub box_layout: [u32; 3],
    /// Distance between slots along x and y within a block, and between blocks along x.
    pub slot_pitch_mm: [f32; 2],
    pub block_gap_mm: f32,
    /// Cubes one slot holds.
    pub slot_capacity: u32,
    /// Over the reinspection box: where a cube that a slot did not take is put instead.
    pub reinspect_pose: [f32; 6],
    /// The reference cube's nest, where the arm puts it back after its check (unattended station).
    pub nest_pose: [f32; 6],
    /// Cubes the reinspection and defective boxes hold (0: not counted).
    pub box_capacity: u32,
}

impl Default for RobotConfig {
    fn default() -> Self {
        let pi = std::f32::consts::PI;
        Self {
            enabled: false,
            host: "127.0.0.1".into(),
            control_port: 502,
            report_port: 30002,
            speed_mm_s: 400.0,
            acc_mm_s2: 4000.0,
            pick_pose: [330.0, -120.0, 60.0, pi, 0.0, 0.0],
            approach_mm: 40.0,
            standby_pose: [250.0, 100.0, 200.0, pi, 0.0, 0.0],
            grip_timeout_ms: 1500,
            motion_timeout_ms: 10_000,
            box_origin_mm: [150.0, 200.0, 40.0],
            box_layout: [3, 4, 4],
            slot_pitch_mm: [14.0, 14.0],
            block_gap_mm: 20.0,
            slot_capacity: 50,
            reinspect_pose: [150.0, -250.0, 80.0, pi, 0.0, 0.0],
            nest_pose: [400.0, 100.0, 60.0, pi, 0.0, 0.0],
            box_capacity: 0,
        }
    }
}

impl RobotConfig {
    /// How the criteria's categories lie in this box, or why they do not fit. Valve sorting uses
    /// no box: its categories are laid out as the box they would need.
    pub fn slot_layout(&self, cuts: &crate::classify::CategoryCuts) -> Result<SlotLayout, BoxTooSmall> {
        let (gx, gy) = cuts.groups_per_face();
        if self.enabled {
            SlotLayout::new(self.box_layout, gx, gy)
        } else {
            Ok(SlotLayout::fitted(gx, gy))
        }
    }

    /// Tool pose over the slot of `category`; none for a category the layout does not have.
    /// Columns run along x, rows along y; blocks follow along x with `block_gap_mm` between them.
    pub fn slot_pose(&self, layout: &SlotLayout, category: u8) -> Option<[f32; 6]> {
        let (block, row, col) = layout.cell(category)?;
        let [px, py] = self.slot_pitch_mm;
        let block_width = layout.columns as f32 * px + self.block_gap_mm;
        let x = self.box_origin_mm[0] + block as f32 * block_width + col as f32 * px;
        let y = self.box_origin_mm[1] + row as f32 * py;
        let [_, _, _, r, p, w] = self.pick_pose;
        Some([x, y, self.box_origin_mm[2], r, p, w])
    }

    /// The slot under a pose (within 3 mm in x and y), if any.
    pub fn slot_at(&self, layout: &SlotLayout, pose: [f32; 6]) -> Option<u8> {
        (1..=layout.categories()).filter_map(|c| u8::try_from(c).ok()).find(|&c| {
            self.slot_pose(layout, c).is_some_and(|s| (s[0] - pose[0]).abs() < 3.0 && (s[1] - pose[1]).abs() < 3.0)
        })
    }

    /// True when a pose is at the pick position (within 3 mm).
    pub fn at_pick(&self, pose: [f32; 6]) -> bool {
        (0..3).all(|i| (self.pick_pose[i] - pose[i]).abs() < 3.0)
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BoardConfig {
    /// Serial port of the Arduino (`/dev/ttyACM0`, `/dev/serial/by-id/…`).
    pub port: String,
    pub baud: u32,
    /// Stored driver operation that turns the stage by 45° (and by 22.5°, for the robot).
    pub step_op: u8,
    pub half_step_op: u8,
    /// The board reports a timeout when READY is not back within this (board time).
    pub move_timeout_ms: u64,
    /// The driver's steps (ASG pulses) per stored operation: a stopped move reports how many of
    /// them it made. 2000 pulses per carousel revolution: 250 per 45°, 125 per 22.5°.
    pub op_steps: [u64; 4],
    /// The longest the driver's return to the platform index may take (board time).
    pub home_timeout_ms: u64,
    /// EMERGENCY STOP waits this long (station time) for each mover's confirmation.
    pub stop_confirm_ms: u64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ValveConfig {
    pub acceptable_deg: u32,
    pub reinspect_deg: u32,
    pub defective_deg: u32,
    /// The valve rests here between cubes (the safe box).
    pub rest: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CamerasConfig {
    /// Cameras 1‥6 in order: 1‥3 at imaging point 1, 4‥6 at point 2.
    pub sources: Vec<CameraSource>,
    pub timeout_ms: u64,
    /// A capture takes the first frame whose exposure began at least this long after the
    /// stage's READY (the carousel's ring-out); older buffers are discarded.
    pub settle_ms: u64,
    /// `continuous` (every camera streams from open) or `per_capture` (a camera streams only
    /// while it captures, at most `streams_per_bus` of one bus at once).
    pub streaming: crate::hardware::camera::streamed::Streaming,
    /// Streams one USB bus carries at once in `per_capture` streaming.
    pub streams_per_bus: usize,
    /// The controls are read back every this many cycles (and at each run's start); a change is
    /// a `camera settings` fault. 0: only at the start.
    pub check_every_cycles: u64,
    /// A face with more of its frame at full scale than this is not measured: the cube is sent
    /// to reinspection with the reason.
    pub max_clipped_fraction: f64,
    /// A face whose platform or face grey level differs from the calibration's (`cameras check
    /// --stamp`) by more than this is not measured: reinspection with the reason.
    pub level_band: f64,
    /// Refuse to start when the cameras' settings differ from the calibration's (else a warning).
    pub require_calibrated_settings: bool,
    /// Two consecutive frames of a cube at rest agree within this (px at full scale); a frame is
    /// measured only when it and the frame before do.
    pub still_px: f64,
    /// Damaged frames (ERROR flag, empty, a JPEG that does not decode cleanly) in a row that make
    /// a camera fault; fewer are skipped and counted.
    pub max_damaged_in_row: u32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StorageConfig {
    pub database: PathBuf,
    /// Images of every non-acceptable cube are saved here as PNG.
    pub images: PathBuf,
    /// Save the images of every cube, not only the non-acceptable ones.
    pub save_all_images: bool,
    /// How long a database write waits for another connection's lock before the station faults.
    pub busy_timeout_ms: u64,
    /// The reference cube's drift checks (CSV; the Calibration screen charts it).
    pub drift_log: PathBuf,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AnalysisFiles {
    pub analysis: PathBuf,
    pub criteria: PathBuf,
    /// Calibration per camera × platform × orientation (empty: none).
    pub calibration: PathBuf,
    /// The lens file of each camera 1‥6 (`cubeqc lens fit`; "" for none): that camera's edge
    /// and rim points are undistorted through it and its scale replaces `um_per_px`. Empty: none.
    pub lenses: Vec<PathBuf>,
    /// Two faces of a pair within this (µm, every quantity) are the same face seen twice: the cube
    /// did not roll between the imaging points.
    pub same_face_um: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimStationConfig {
    /// The simulated world (population, cameras, systematics).
    pub world: PathBuf,
    /// Seed of the simulated cubes.
    pub seed: u64,
    /// Seed of the station's systematics (the calibration was fitted to station 1).
    pub station_seed: u64,
    /// Fraction of cubes that fail to roll between the imaging points (the paper: < 0.5 %).
    pub no_roll_fraction: f64,
    /// Move time of each stored operation (45°, 22.5°, spare, spare) in ms.
    pub move_ms: [u64; 4],
    /// Simulated seconds per wall second.
    pub speed: f64,
    /// The simulated input box: fraction of its positions that hold no cube …
    pub input_empty_fraction: f64,
    /// … and of cubes the cup cannot hold (a chipped face).
    pub input_uncatchable_fraction: f64,
    /// A slow drift of every camera's scale, in parts per million per 1000 cubes loaded (the
    /// periodic reference check finds it).
    pub drift_ppm_per_1000_cubes: f64,
}

impl Default for StationConfig {
    fn default() -> Self {
        Self {
            simulate: true,
            platforms: 8,
            board: BoardConfig::default(),
            valve: ValveConfig::default(),
            cameras: CamerasConfig::default(),
            storage: StorageConfig::default(),
            analysis: AnalysisFiles::default(),
            sim: SimStationConfig::default(),
            robot: RobotConfig::default(),
            station: StationIdentity::default(),
            central: CentralConfig::default(),
            loader: LoaderConfig::default(),
            notify: NotifyConfig::default(),
            zones: ZonesConfig::default(),
            stop: StopConfig::default(),
        }
    }
}

impl Default for BoardConfig {
    fn default() -> Self {
        Self {
            port: "/dev/ttyACM0".into(),
            baud: 115_200,
            step_op: 0,
            half_step_op: 1,
            move_timeout_ms: 3000,
            op_steps: [250, 125, 250, 250],
            home_timeout_ms: 10_000,
            stop_confirm_ms: 1000,
        }
    }
}

impl Default for ValveConfig {
    fn default() -> Self {
        Self { acceptable_deg: 30, reinspect_deg: 90, defective_deg: 150, rest: "reinspect".into() }
    }
}

impl Default for CamerasConfig {
    fn default() -> Self {
        Self {
            sources: vec![CameraSource::sim(); 6],
            timeout_ms: 2000,
            settle_ms: 30,
            streaming: Default::default(),
            streams_per_bus: 2,
            check_every_cycles: 200,
            max_clipped_fraction: 0.01,
            level_band: 25.0,
            require_calibrated_settings: false,
            still_px: 0.3,
            max_damaged_in_row: 5,
        }
    }
}

impl Default for StorageConfig {
    fn default() -> Self {
        Self {
            database: "out/station.sqlite".into(),
            images: "out/images".into(),
            save_all_images: false,
            busy_timeout_ms: 5000,
            drift_log: "calibration/drift.csv".into(),
        }
    }
}

impl Default for AnalysisFiles {
    fn default() -> Self {
        Self {
            analysis: "config/analysis.toml".into(),
            criteria: "config/criteria.toml".into(),
            calibration: "calibration/sim-station-1.toml".into(),
            lenses: Vec::new(),
            same_face_um: 12.0,
        }
    }
}

impl Default for SimStationConfig {
    fn default() -> Self {
        Self {
            world: "config/sim.toml".into(),
            seed: 1,
            station_seed: 1,
            no_roll_fraction: 0.004,
            move_ms: [1000, 600, 1000, 1000],
            speed: 1.0,
            input_empty_fraction: 0.0,
            input_uncatchable_fraction: 0.0,
            drift_ppm_per_1000_cubes: 0.0,
        }
    }
}

impl StationConfig {
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let cfg: Self = load_toml(path)?;
        cfg.validate(&path.display().to_string())?;
        Ok(cfg)
    }

    /// Reads a configuration's text as [`Self::load`] reads the file: parsed, then checked.
    pub fn parse_and_check(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let cfg: Self = crate::config::parse_toml(text, origin)?;
        cfg.validate(origin)?;
        Ok(cfg)
    }

    pub fn validate(&self, origin: &str) -> Result<(), ConfigError> {
        let bad = |key: &'static str, value: String, why: &'static str| {
            Err(ConfigError::Invalid { path: origin.to_string(), key, value, why })
        };
        if self.platforms != 8 {
            return bad("platforms", self.platforms.to_string(), "the carousel has 8 platforms");
        }
        if !(self.analysis.lenses.is_empty() || self.analysis.lenses.len() == 6) {
            return bad(
                "analysis.lenses",
                self.analysis.lenses.len().to_string(),
                "six lens files, one per camera (\"\" for none), or none",
            );
        }
        if self.cameras.sources.len() != 6 {
            return bad("cameras.sources", self.cameras.sources.len().to_string(), "six cameras, 1–3 then 4–6");
        }
        for (k, v) in
            [("valve.acceptable_deg", self.valve.acceptable_deg), ("valve.reinspect_deg", self.valve.reinspect_deg)]
                .into_iter()
                .chain([("valve.defective_deg", self.valve.defective_deg)])
        {
            if v > 180 {
                return bad(k, v.to_string(), "servo angles are 0–180°");
            }
        }
        if !["acceptable", "reinspect", "defective"].contains(&self.valve.rest.as_str()) {
            return bad("valve.rest", self.valve.rest.clone(), "one of acceptable, reinspect, defective");
        }
        if !(0.0..=1.0).contains(&self.sim.no_roll_fraction) {
            return bad("sim.no_roll_fraction", self.sim.no_roll_fraction.to_string(), "a fraction 0–1");
        }
        let f = self.stop.recovery_speed_fraction;
        if !(f > 0.0 && f <= 1.0) {
            return bad("stop.recovery_speed_fraction", f.to_string(), "a fraction above 0, at most 1");
        }
        if self.sim.speed <= 0.0 || !self.sim.speed.is_finite() {
            return bad("sim.speed", self.sim.speed.to_string(), "a positive factor");
        }
        for (k, v) in [
            ("sim.input_empty_fraction", self.sim.input_empty_fraction),
            ("sim.input_uncatchable_fraction", self.sim.input_uncatchable_fraction),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return bad(k, v.to_string(), "a fraction 0–1");
            }
        }
        let l = &self.loader;
        if l.enabled && !self.robot.enabled {
            return bad(
                "loader.enabled",
                "true".into(),
                "the loading arm needs the sorting arm (robot.enabled = true)",
            );
        }
        if l.columns == 0 || l.rows == 0 || l.layers == 0 {
            let shape = format!("{}x{}x{}", l.columns, l.rows, l.layers);
            return bad("loader.columns", shape, "an input box has at least one column, row and layer");
        }
        if l.layer_pick_z_mm.len() != l.layers as usize {
            let v = format!("{} heights for {} layers", l.layer_pick_z_mm.len(), l.layers);
            return bad("loader.layer_pick_z_mm", v, "one pick height per layer, the top layer first");
        }
        if l.box_id.is_empty()
            || l.box_id.len() > 32
            || !l.box_id.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
        {
            return bad("loader.box_id", l.box_id.clone(), "letters, digits, '-', '_' and '.' (at most 32)");
        }
        if !(l.reference_every_hours >= 0.0 && l.reference_every_hours.is_finite()) {
            return bad("loader.reference_every_hours", l.reference_every_hours.to_string(), "0 (never) or more hours");
        }
        let z = &self.zones;
        if !(z.radius_mm > 0.0 && z.height_mm > 0.0 && z.platform_radius_mm > 0.0) {
            let v = format!(
                "radius {} mm, height {} mm, platforms at {} mm",
                z.radius_mm, z.height_mm, z.platform_radius_mm
            );
            return bad("zones", v, "positive lengths");
        }
        if self.robot.enabled && l.enabled && z.separate && z.overlap() {
            let v = format!(
                "true, but the zones' centres are {:.0} mm apart, less than 2 × zones.radius_mm = {:.0} mm",
                z.centres_apart_mm(),
                2.0 * z.radius_mm
            );
            return bad("zones.separate", v, "overlapping zones are one zone: set zones.separate = false");
        }
        if l.enabled && z.contains(l.hover_pose, l.place_pose) {
            let v = format!("{:?}", l.hover_pose);
            return bad("loader.hover_pose", v, "the pose a fetched cube waits at lies outside the load zone");
        }
        if self.robot.enabled && self.robot.approach_mm <= z.height_mm {
            let v = format!("{} (zones.height_mm = {})", self.robot.approach_mm, z.height_mm);
            return bad("robot.approach_mm", v, "the approach height over the pick lies above the pick zone");
        }
        if self.board.move_timeout_ms < 100 {
            return bad("board.move_timeout_ms", self.board.move_timeout_ms.to_string(), "at least 100 ms");
        }
        let steps = self.board.op_steps;
        if steps[0] == 0 || steps[0] != 2 * steps[1] {
            return bad(
                "board.op_steps",
                format!("{steps:?}"),
                "operation 0 (45°) makes twice the steps of operation 1 (22.5°), e.g. [250, 125, 250, 250]",
            );
        }
        Ok(())
    }

    /// Keys a running station takes on without a restart (a prefix ending in `.` covers its
    /// section): what it reads at every cycle, and the analysis files, which it reads again. The
    /// rest builds the devices, the database connection or the simulation at start.
    pub const LIVE_KEYS: [&'static str; 6] = [
        "analysis.",
        "valve.",
        "storage.images",
        "storage.save_all_images",
        "board.move_timeout_ms",
        "robot.slot_capacity",
    ];

    pub fn is_live_key(key: &str) -> bool {
        Self::LIVE_KEYS.iter().any(|k| if k.ends_with('.') { key.starts_with(k) } else { key == *k })
    }

    /// Takes on the live keys of `new` (see [`Self::LIVE_KEYS`]), leaving the others as they are.
    pub fn apply_live(&mut self, new: &StationConfig) {
        self.analysis = new.analysis.clone();
        self.valve = new.valve.clone();
        self.storage.images = new.storage.images.clone();
        self.storage.save_all_images = new.storage.save_all_images;
        self.board.move_timeout_ms = new.board.move_timeout_ms;
        self.robot.slot_capacity = new.robot.slot_capacity;
    }

    /// Servo angle of a box.
    pub fn valve_deg(&self, verdict: crate::classify::Verdict) -> u32 {
        match verdict {
            crate::classify::Verdict::Acceptable => self.valve.acceptable_deg,
            crate::classify::Verdict::Reinspect => self.valve.reinspect_deg,
            crate::classify::Verdict::Defective => self.valve.defective_deg,
        }
    }

    /// Servo angle of the box the valve rests at between cubes (`valve.rest`).
    pub fn rest_deg(&self) -> u32 {
        match self.valve.rest.as_str() {
            "acceptable" => self.valve.acceptable_deg,
            "defective" => self.valve.defective_deg,
            _ => self.valve.reinspect_deg,
        }
    }

    pub fn valve_geometry(&self) -> super::geometry::ValveGeometry {
        super::geometry::ValveGeometry {
            boxes: vec![
                ("acceptable".into(), self.valve.acceptable_deg),
                ("reinspect".into(), self.valve.reinspect_deg),
                ("defective".into(), self.valve.defective_deg),
            ],
            capture_deg: 20.0,
        }
    }
}

impl StationConfig {
    /// The configuration as the record keeps it: the central database's password removed from its
    /// URL (the record travels to the central database, where every reader sees it).
    pub fn for_record(&self) -> StationConfig {
        let mut c = self.clone();
        c.central.url = crate::config::redact_url(&self.central.url);
        c
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::parse_toml;

    #[test]
    fn shipped_file_parses_and_mistakes_are_named() {
        let shipped = StationConfig::load(Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/config/station.toml")));
        let shipped = shipped.unwrap();
        assert!(shipped.simulate);
        assert_eq!(shipped.cameras.sources.len(), 6);
        let e = parse_toml::<StationConfig>("[valve]\nacceptable = 3\n", "s.toml").unwrap_err().to_string();
        assert!(e.contains("s.toml") && e.contains("line 2") && e.contains("acceptable"), "{e}");
        let mut c = StationConfig::default();
        c.valve.defective_deg = 200;
        let e = c.validate("s.toml").unwrap_err().to_string();
        assert!(e.contains("valve.defective_deg = 200"), "{e}");
    }

    #[test]
    fn zones_declared_apart_must_lie_apart() {
        let mut c = StationConfig::default();
        (c.robot.enabled, c.loader.enabled) = (true, true);
        // The paper's carousel: platforms about 305 mm from the axis, the pick 112.5° after the
        // load position: 2 × 305 × sin(56.25°) = 507.2 mm between the zones' centres.
        assert!((c.zones.centres_apart_mm() - 507.2).abs() < 0.1, "{}", c.zones.centres_apart_mm());
        c.validate("s.toml").unwrap();
        // A small carousel: 2 × 50 × sin(56.25°) = 83.1 mm, less than two 60 mm radii.
        c.zones.platform_radius_mm = 50.0;
        let e = c.validate("s.toml").unwrap_err().to_string();
        assert_eq!(
            e,
            "s.toml: zones.separate = true, but the zones' centres are 83 mm apart, less than 2 × zones.radius_mm = \
             120 mm: overlapping zones are one zone: set zones.separate = false"
        );
        c.zones.separate = false;
        c.validate("s.toml").unwrap();
        // The approach height over the pick must clear the pick zone.
        c.robot.approach_mm = 20.0;
        let e = c.validate("s.toml").unwrap_err().to_string();
        assert!(e.contains("robot.approach_mm = 20 (zones.height_mm = 30)"), "{e}");
    }

    #[test]
    fn live_keys_are_applied_and_the_others_wait_for_a_restart() {
        let path = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/config/station.toml"));
        let text = std::fs::read_to_string(path).unwrap();
        let old = StationConfig::load(path).unwrap();
        let mut new = old.clone();
        new.valve.acceptable_deg = 35;
        new.storage.save_all_images = true;
        new.sim.speed = 2.0;
        new.cameras.sources[1].source = "/dev/video2".into();
        let changes = crate::config::changes(&old, &new).unwrap();
        let (live, restart): (Vec<_>, Vec<_>) =
            changes.iter().map(|c| c.key.as_str()).partition(|k| StationConfig::is_live_key(k));
        assert_eq!(live, ["valve.acceptable_deg", "storage.save_all_images"]);
        assert_eq!(restart, ["cameras.sources[1].source", "sim.speed"]);
        let mut running = old.clone();
        running.apply_live(&new);
        assert!(running.storage.save_all_images && running.valve.acceptable_deg == 35);
        assert_eq!((running.sim.speed, running.cameras.sources[1].source.as_str()), (1.0, "sim"));
        // Saved into the shipped file: four lines change, every comment stays.
        let edited = crate::config::edit_document(&text, &old, &new, "station.toml").unwrap();
        assert_eq!(parse_toml::<StationConfig>(&edited, "station.toml").unwrap(), new);
        let differ = text.lines().zip(edited.lines()).filter(|(a, b)| a != b).count();
        assert_eq!((differ, edited.lines().count()), (4, text.lines().count()), "{edited}");
        assert_eq!(edited.matches('#').count(), text.matches('#').count());
    }

    #[test]
    fn slots_have_distinct_poses_and_are_found_again() {
        let r = RobotConfig::default();
        let l = SlotLayout::default();
        for c in 1..=48u8 {
            assert_eq!(r.slot_at(&l, r.slot_pose(&l, c).unwrap()), Some(c));
        }
        assert_eq!(r.slot_pose(&l, 49), None);
        assert_eq!(r.slot_at(&l, r.pick_pose), None);
        // Hand-worked: slot 17 opens block 2, one block (4 × 14 mm + 20 mm gap) along x from slot 1;
        // slot 8 is row 2, column 4 of block 1.
        assert_eq!(r.slot_pose(&l, 17).unwrap()[..3], [226.0, 200.0, 40.0]);
        assert_eq!(r.slot_pose(&l, 8).unwrap()[..3], [192.0, 214.0, 40.0]);
        // 243 categories need a box of 3 × 9 × 9: the default box refuses them, a larger one holds them.
        let cuts = vec![2.85, 2.99];
        let two_cuts = crate::classify::CategoryCuts {
            x_face_u_cuts_mm: cuts.clone(),
            x_face_v_cuts_mm: cuts.clone(),
            y_face_u_cuts_mm: cuts.clone(),
            y_face_v_cuts_mm: cuts,
            ..Default::default()
        };
        let mut r = RobotConfig { enabled: true, ..RobotConfig::default() };
        assert!(r.slot_layout(&two_cuts).is_err());
        r.box_layout = [3, 9, 9];
        let l = r.slot_layout(&two_cuts).unwrap();
        assert_eq!(l.categories(), 243);
        let poses: std::collections::BTreeSet<(i64, i64)> = (1..=243u8)
            .map(|c| r.slot_pose(&l, c).unwrap())
            .map(|p| ((p[0] * 10.0) as i64, (p[1] * 10.0) as i64))
            .collect();
        assert_eq!(poses.len(), 243, "every slot its own place");
        assert!(r.at_pick(r.pick_pose));
    }
}
