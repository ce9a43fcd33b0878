//! `run` (the headless station), `sim-arm`, `arm check` and `remeasure`.

use super::*;

#[derive(Debug, Subcommand)]
pub enum ArmCommand {
    /// Connect, read version, state and errors, enable, move to home and back, switch the vacuum on and
    /// off reading the suction sensor; exit 0 only when every step succeeds.
    Check {
        #[arg(long, default_value = "127.0.0.1")]
        host: String,
        #[arg(long, default_value_t = 502)]
        control_port: u16,
        #[arg(long, default_value_t = crate::hardware::xarm::REPORT_PORT)]
        report_port: u16,
    },
    /// Record the pose an arm stands in under a configuration key (robot.pick_pose,
    /// robot.box_origin_mm, loader.place_pose, loader.origin_mm, loader.layer_pick_z_mm.N, …),
    /// keeping the file's comments. The arm is put in manual mode: move it by hand with its
    /// end's button pressed, then press Enter.
    Teach {
        /// The key, e.g. robot.pick_pose.
        name: String,
        #[arg(long, default_value = "config/station.toml")]
        config: PathBuf,
        /// Read the pose the arm stands in now, without manual mode (it was moved there already).
        #[arg(long)]
        no_manual: bool,
    },
}

/// Options of `cubeqc run`.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// Run the simulated station (the default when config/station.toml configures no hardware).
    #[arg(long)]
    pub sim: bool,
    /// Cubes to load.
    #[arg(long, default_value_t = 20)]
    pub cubes: usize,
    /// Simulated seconds per wall second (motion and timeouts run this much faster).
    #[arg(long)]
    pub speed: Option<f64>,
    /// Results database (default: storage.database of the station configuration).
    #[arg(long)]
    pub db: Option<PathBuf>,
    /// Folder for archived images (default: storage.images).
    #[arg(long)]
    pub images: Option<PathBuf>,
    /// Inject a simulated fault before a cycle: FAULT@CYCLE with FAULT one of serial, silent, stall,
    /// move-lost (the board's replies are lost during a move the driver completes), camera, black,
    /// db (another connection holds the database's write lock past the busy timeout); with --robot
    /// arm-collision, arm-estop, arm-joint-limit, arm-suction, arm-drop, arm-jam, jam; with
    /// --loader loader-miss; or an EMERGENCY STOP: estop (while the arm or the stage moves),
    /// estop-turn (while the stage turns), estop-load (while the loading arm is over the carousel),
    /// estop-pick (while it holds a cube over the box), estop-fetch (while it holds a fetched cube
    /// and the sorting arm carries one to its slot), estop-idle (between cycles); or SIGKILL of the
    /// run itself, as kill -9 or a power cut: kill-fetch (while the loading arm holds a fetched
    /// cube), kill-place (while it places it). Repeatable.
    #[arg(long, value_name = "FAULT@CYCLE")]
    pub inject: Vec<String>,
    /// Seed of the simulated cubes.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Fraction of simulated cubes that do not roll between the imaging points.
    #[arg(long)]
    pub no_roll: Option<f64>,
    /// The station configuration.
    #[arg(long, default_value = "config/station.toml")]
    pub config: PathBuf,
    /// Sort with the xArm into the slot box (48 slots with the paper's categories) instead of the
    /// valve (simulated arm on 127.0.0.1).
    #[arg(long)]
    pub robot: bool,
    /// This station's name in the fleet (default: [station] name).
    #[arg(long)]
    pub station: Option<String>,
    /// Forward the record to this central PostgreSQL database (default: [central] url).
    #[arg(long, value_name = "URL")]
    pub central: Option<String>,
    /// Only the summary line.
    #[arg(long, short)]
    pub quiet: bool,
    /// The unattended station: a loading arm empties the input box ([loader]) in automatic mode
    /// until every position is accounted for; no --cubes needed. Implies --robot.
    #[arg(long)]
    pub loader: bool,
    /// The input box's shape, COLSxROWSxLAYERS (default: [loader] columns, rows, layers).
    #[arg(long, value_name = "COLSxROWSxLAYERS")]
    pub input_box: Option<crate::station::input_box::BoxShape>,
    /// Simulation: fraction of the input box's positions that hold no cube.
    #[arg(long, value_name = "FRAC")]
    pub empty: Option<f64>,
    /// Simulation: fraction of the input box's cubes the cup cannot hold.
    #[arg(long, value_name = "FRAC")]
    pub uncatchable: Option<f64>,
}

/// Options of `cubeqc sim-arm`.
#[derive(Debug, Clone, clap::Args)]
pub struct SimArmArgs {
    #[arg(long, default_value_t = crate::hardware::xarm::SIM_CONTROL_PORT)]
    pub control_port: u16,
    #[arg(long, default_value_t = crate::hardware::xarm::REPORT_PORT)]
    pub report_port: u16,
    /// Simulated seconds per wall second for motion.
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Fault to act out once: collision, estop, joint-limit, suction, drop. Repeatable.
    #[arg(long)]
    pub inject: Vec<String>,
}

pub(super) fn run_sim_arm(a: SimArmArgs) -> anyhow::Result<ExitCode> {
    let SimArmArgs { control_port, report_port, speed, inject } = a;
    use crate::sim::arm::{ArmFault, SimArm};
    let faults =
        inject.iter().map(|s| s.parse::<ArmFault>()).collect::<Result<Vec<_>, _>>().map_err(|e| anyhow::anyhow!(e))?;
    let arm = SimArm::start(control_port, report_port, speed, std::sync::Arc::new(|_| true))
        .with_context(|| format!("cannot listen on 127.0.0.1:{control_port} and :{report_port}"))?;
    for f in faults {
        arm.inject(f);
    }
    println!(
        "simulated xArm 6 on 127.0.0.1:{} (reports on {}); a cube is always under the cup",
        arm.control_port, arm.report_port
    );
    loop {
        std::thread::sleep(std::time::Duration::from_secs(3600));
    }
}

pub(super) fn run_arm_check(host: &str, control_port: u16, report_port: u16) -> anyhow::Result<ExitCode> {
    use crate::hardware::xarm::XArm;
    let mut arm = match XArm::connect(host, control_port, Some(report_port), std::time::Duration::from_secs(2)) {
        Ok(a) => a,
        Err(e) => {
            println!("FAIL  connect {host}:{control_port}: {e}");
            return Ok(ExitCode::from(1));
        }
    };
    println!("ok    connect: {host}:{control_port}, version {}", arm.version);
    let mut ok = true;
    for (step, r) in crate::station::robot::check(&mut arm) {
        match r {
            Ok(s) => println!("ok    {step}: {s}"),
            Err(e) => {
                ok = false;
                println!("FAIL  {step}: {e}");
            }
        }
    }
    Ok(ExitCode::from(if ok { 0 } else { 1 }))
}

pub(super) fn run_arm_teach(name: &str, config: &std::path::Path, no_manual: bool) -> anyhow::Result<ExitCode> {
    use crate::hardware::xarm::XArm;
    use crate::station::teach::{apply, Arm, Target};
    let target = Target::parse(name)?;
    let text = crate::files::read_text(config)?;
    let cfg = crate::station::StationConfig::load(config)?;
    let (host, control, report) = match target.arm {
        Arm::Sorting => (cfg.robot.host.clone(), cfg.robot.control_port, cfg.robot.report_port),
        Arm::Loading => (cfg.loader.host.clone(), cfg.loader.control_port, cfg.loader.report_port),
    };
    let mut arm =
        XArm::connect(&host, control, Some(report), std::time::Duration::from_secs(2)).with_context(|| {
            format!("the {} arm at {host}:{control} ([{}] host)", target.arm.section(), target.arm.section())
        })?;
    // A stop that holds in the station's record holds here too: the gate refuses the enable.
    arm.set_gate(crate::station::devices::gate_from_record(&cfg.storage.database)?);
    if !no_manual {
        arm.clean_error()?;
        arm.enable()?;
        arm.manual_mode(true)?;
        eprint!("{}: move the arm by hand (its end's button pressed) to the pose, then press Enter ", target.name());
        let mut line = String::new();
        let answered = std::io::stdin().read_line(&mut line).map(|n| n > 0).unwrap_or(false);
        arm.manual_mode(false)?;
        if !answered {
            anyhow::bail!("{}: the input ended before Enter; nothing written", target.name());
        }
    }
    let pose = arm.pose()?;
    let shown = config.display().to_string();
    let (new_text, before) = apply(&text, &shown, &target, pose)?;
    // The file must still load as a station configuration before it replaces the old one.
    let tmp = config.with_extension("toml.teach");
    std::fs::write(&tmp, &new_text).with_context(|| format!("writing {}", tmp.display()))?;
    if let Err(e) = crate::station::StationConfig::load(&tmp) {
        let _ = std::fs::remove_file(&tmp);
        return Err(anyhow::anyhow!("{}: the taught pose makes the configuration invalid: {e}", target.name()));
    }
    std::fs::rename(&tmp, config).with_context(|| format!("replacing {shown}"))?;
    let values: Vec<String> = target.values(pose).iter().map(|v| format!("{v:.2}")).collect();
    println!(
        "{} = [{}] written to {shown} (was {})",
        target.name(),
        values.join(", "),
        before.as_deref().unwrap_or("not set")
    );
    Ok(ExitCode::SUCCESS)
}

pub(super) fn run_station(a: RunArgs) -> anyhow::Result<ExitCode> {
    use crate::sim::runner;
    let mut cfg = station_config(&a.config)?;
    if a.sim {
        cfg.simulate = true;
    }
    if !cfg.simulate {
        anyhow::bail!("headless runs drive the simulated station (--sim); hardware runs are operated from the window");
    }
    if let Some(s) = a.speed {
        anyhow::ensure!(s > 0.0 && s.is_finite(), "--speed must be a positive factor, not {s}");
        cfg.sim.speed = s;
    }
    if let Some(s) = a.seed {
        cfg.sim.seed = s;
    }
    if let Some(f) = a.no_roll {
        anyhow::ensure!((0.0..=1.0).contains(&f), "--no-roll is a fraction 0..1, not {f}");
        cfg.sim.no_roll_fraction = f;
    }
    if let Some(i) = a.images {
        cfg.storage.images = i;
    }
    if a.robot || a.loader {
        cfg.robot.enabled = true;
    }
    if a.loader {
        cfg.loader.enabled = true;
    }
    if let Some(shape) = a.input_box {
        anyhow::ensure!(cfg.loader.enabled, "--input-box needs the loading arm (--loader)");
        cfg.loader.set_shape(shape);
    }
    for (flag, v, key) in [
        ("--empty", a.empty, &mut cfg.sim.input_empty_fraction),
        ("--uncatchable", a.uncatchable, &mut cfg.sim.input_uncatchable_fraction),
    ] {
        if let Some(f) = v {
            anyhow::ensure!((0.0..=1.0).contains(&f), "{flag} is a fraction 0..1, not {f}");
            *key = f;
        }
    }
    cfg.validate("the command line")?;
    let inject = a
        .inject
        .iter()
        .map(|s| runner::parse_run_injection(s))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| anyhow::anyhow!("--inject {e}"))?;
    if let Some(s) = a.station {
        cfg.station.name = s;
    }
    crate::fleet::check_station_name(&cfg.station.name)?;
    if let Some(u) = a.central {
        cfg.central.url = u;
    }
    let central = if cfg.central.url.is_empty() {
        None
    } else {
        let passfile = (!cfg.central.passfile.as_os_str().is_empty()).then_some(cfg.central.passfile.as_path());
        Some(crate::fleet::Central::parse(&cfg.central.url, passfile)?)
    };
    let db = a.db.unwrap_or_else(|| cfg.storage.database.clone());
    let automatic = cfg.loader.enabled;
    let opts = runner::RunOptions { cubes: a.cubes, db, inject, verbose: !a.quiet, central, automatic };
    let report = runner::run(&cfg, &opts)?;
    for m in &report.misplaced {
        eprintln!("misplaced: {m}");
    }
    if report.truth_total > 0 {
        eprintln!(
            "verdicts agree with the simulated truth for {}/{} cubes; {} did not roll (station found {}: {})",
            report.truth_agree,
            report.truth_total,
            report.no_roll_truth.len(),
            report.no_roll_flagged,
            report.no_roll_detected.join(" ")
        );
    }
    if !report.timings.is_empty() {
        let mean = |f: fn(&crate::station::CycleTiming) -> f64| {
            report.timings.iter().map(f).sum::<f64>() / report.timings.len() as f64
        };
        eprintln!(
            "{} cycles in {:.1} s wall at ×{} speed: mean cycle {:.0} ms, trigger to motion {:.0} ms, capture {:.0} ms, capture to verdict {:.0} ms, move {:.0} ms",
            report.timings.len(),
            report.wall_s,
            cfg.sim.speed,
            mean(|t| t.cycle_ms),
            mean(|t| t.trigger_to_motion_ms),
            mean(|t| t.capture_ms),
            mean(|t| t.capture_to_verdict_ms),
            mean(|t| t.move_ms)
        );
        if cfg.robot.enabled {
            eprintln!(
                "  of which load {:.0} ms, pick and half-turn with place {:.0} ms (wall)",
                mean(|t| t.load_ms),
                mean(|t| t.robot_ms)
            );
        }
    }
    if cfg.robot.enabled {
        let picked: usize = report.slots.iter().sum();
        let used = report.slots.iter().filter(|n| **n > 0).count();
        let criteria = crate::config::load_or_default(&cfg.analysis.criteria, Criteria::load)?;
        let slots = cfg.robot.slot_layout(&criteria.categories)?.categories();
        eprintln!(
            "robot: {picked} cubes placed into {used} of {slots} slots; {} rejected into the defective box ({:.1} %)",
            report.counts.in_box[2],
            100.0 * report.counts.in_box[2] as f64 / report.counts.cubes.max(1) as f64
        );
    }
    if let Some(c) = &report.central {
        let why = c.last_error.as_deref().map(|e| format!(" (last error: {e})")).unwrap_or_default();
        println!(
            "central: {} rows sent, {} pending (at most {} during the run){why}",
            c.rows_sent, c.pending, c.max_pending
        );
    }
    if cfg.robot.enabled {
        println!("zone over the carousel: {} collisions", report.collisions);
    }
    if let Some(line) = report.input_line() {
        println!("{line}");
    }
    println!("{}", report.cameras_line());
    println!("{}", report.line());
    Ok(ExitCode::from(if report.unaccounted() == 0 { 0 } else { 1 }))
}

/// Options of `cubeqc remeasure`.
#[derive(Debug, Clone, clap::Args)]
pub struct RemeasureArgs {
    #[arg(long, default_value = "config/station.toml")]
    pub config: PathBuf,
    /// Results database (default: storage.database of the configuration).
    #[arg(long)]
    pub db: Option<PathBuf>,
}

pub(super) fn run_remeasure(a: RemeasureArgs) -> anyhow::Result<ExitCode> {
    let RemeasureArgs { config, db } = a;
    let config = config.as_path();
    use crate::station::StationConfig;
    let cfg = crate::config::load_or_default(config, StationConfig::load)?;
    let analysis = crate::station::controller::camera_analyses(&cfg.analysis)?;
    let criteria = crate::config::load_or_default(&cfg.analysis.criteria, Criteria::load)?;
    let calibration = if cfg.analysis.calibration.as_os_str().is_empty() {
        None
    } else {
        Some(crate::calibration::Calibration::load(&cfg.analysis.calibration, Some((6, cfg.platforms)))?)
    };
    let db = crate::station::db::Database::open(&db.unwrap_or(cfg.storage.database.clone()))?;
    let report = crate::station::second_pass::measure_queue(&db, &analysis, &criteria, calibration.as_ref())?;
    for (label, verdict) in &report.measured {
        println!("{label}: {verdict}");
    }
    for (label, why) in &report.left {
        println!("{label}: left in the queue: {why}");
    }
    println!("{}", report.line());
    Ok(ExitCode::from(u8::from(!report.left.is_empty())))
}
