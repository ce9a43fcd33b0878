//! `gui` (the default without arguments) and `screenshots`.

use super::*;

/// Options of `cubeqc gui`.
#[derive(Debug, Clone, clap::Args)]
pub struct GuiArgs {
    /// The station configuration.
    #[arg(long, default_value = "config/station.toml")]
    pub config: PathBuf,
    /// Results database (default: storage.database of the configuration).
    #[arg(long)]
    pub db: Option<PathBuf>,
    /// Folder for archived images (default: storage.images of the configuration).
    #[arg(long)]
    pub images: Option<PathBuf>,
    /// Simulation: trigger continuously from the start.
    #[arg(long)]
    pub auto_trigger: bool,
}

pub(super) fn run_gui(a: GuiArgs) -> anyhow::Result<ExitCode> {
    let GuiArgs { config, db, images, auto_trigger } = a;
    let config = config.as_path();
    let mut opts = crate::gui::AppOptions::from_config_file(config)?;
    if let Some(db) = db {
        opts.db = db;
    }
    if let Some(images) = images {
        opts.config.storage.images = images;
    }
    if opts.config.simulate {
        eprintln!("cubeqc {}: no hardware configured, running the simulated station.", crate::VERSION);
    }
    crate::gui::run_native_with(opts, None, auto_trigger)?;
    Ok(ExitCode::SUCCESS)
}

/// Options of `cubeqc screenshots`.
#[derive(Debug, Clone, clap::Args)]
pub struct ScreenshotArgs {
    #[arg(long, default_value = "screenshots")]
    pub out: PathBuf,
    #[arg(long, default_value = "config/station.toml")]
    pub config: PathBuf,
    /// Only the unattended station's Live screen (`unattended.png`), with both arms on in
    /// automatic mode (the tour runs it as a second window of its own).
    #[arg(long, hide = true)]
    pub unattended: bool,
    /// Only the window viewing a simulated `cubeqc service` with its stop latched (`viewer.png`;
    /// the tour runs it as a window of its own).
    #[arg(long, hide = true, conflicts_with = "unattended")]
    pub viewer: bool,
}

pub(super) fn run_screenshots(a: ScreenshotArgs) -> anyhow::Result<ExitCode> {
    let ScreenshotArgs { out, config, unattended, viewer } = a;
    let config = config.as_path();
    if std::env::var_os("DISPLAY").is_none() {
        // No display: run again inside a virtual one.
        let exe = std::env::current_exe()?;
        let status = std::process::Command::new("xvfb-run")
            .args(["-a", "-s", "-screen 0 1600x1000x24"])
            .arg(exe)
            .arg("screenshots")
            .arg("--out")
            .arg(&out)
            .arg("--config")
            .arg(config)
            .args(unattended.then_some("--unattended"))
            .args(viewer.then_some("--viewer"))
            .status()
            .context("xvfb-run (package xvfb, installed by setup.sh)")?;
        return Ok(ExitCode::from(status.code().unwrap_or(2).clamp(0, 255) as u8));
    }
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut opts = crate::gui::AppOptions::from_config_file(config)?;
    anyhow::ensure!(opts.config.simulate, "screenshots are taken on the simulated station");
    let db = std::env::temp_dir().join(format!("cubeqc-screenshots-{}.sqlite", std::process::id()));
    opts.db = db.clone();
    opts.config.sim.speed = opts.config.sim.speed.max(4.0);
    opts.config.storage.images = std::env::temp_dir().join(format!("cubeqc-screenshots-{}", std::process::id()));
    opts.config.storage.save_all_images = true;
    let shot = if viewer {
        viewer_screenshot(opts, config, &out)
    } else if unattended {
        opts.config.robot.enabled = true;
        opts.config.loader.enabled = true;
        crate::gui::run_native_with(opts, Some(crate::gui::tour::Tour::unattended(out.clone())), false)
    } else {
        crate::gui::run_native(opts, Some(out.clone()))
    };
    for ext in ["", "-wal", "-shm"] {
        let _ = std::fs::remove_file(format!("{}{ext}", db.display()));
    }
    shot?;
    // A window of its own photographs one screen.
    let single = if viewer {
        Some("viewer")
    } else if unattended {
        Some("unattended")
    } else {
        None
    };
    if let Some(name) = single {
        anyhow::ensure!(out.join(format!("{name}.png")).is_file(), "screenshot not written: {name}");
        return Ok(ExitCode::SUCCESS);
    }
    // The unattended station and the window viewing a service, each in a window of its own (one
    // window per process).
    for (flag, what) in [("--unattended", "the unattended station's"), ("--viewer", "the viewer's")] {
        let status = std::process::Command::new(std::env::current_exe()?)
            .arg("screenshots")
            .arg("--out")
            .arg(&out)
            .arg("--config")
            .arg(config)
            .arg(flag)
            .status()
            .with_context(|| format!("{what} screenshot"))?;
        anyhow::ensure!(status.success(), "{what} screenshot failed");
    }
    let shots = ["live", "reinspection", "history", "calibration", "settings", "audit", "unattended", "viewer"];
    let missing: Vec<&str> = shots.iter().copied().filter(|s| !out.join(format!("{s}.png")).is_file()).collect();
    anyhow::ensure!(missing.is_empty(), "screenshots not written: {}", missing.join(", "));
    Ok(ExitCode::SUCCESS)
}

/// Starts a simulated `cubeqc service` on the tour's record, latches its stop through its socket
/// (as `cubeqc estop` does), and photographs the window that views it; the service is stopped
/// (SIGTERM) at the end whatever happened.
fn viewer_screenshot(
    opts: crate::gui::AppOptions,
    config: &std::path::Path,
    out: &std::path::Path,
) -> anyhow::Result<()> {
    let db = opts.db.clone();
    let mut service = std::process::Command::new(std::env::current_exe()?)
        .args(["service", "--sim", "--config"])
        .arg(config)
        .arg("--db")
        .arg(&db)
        .arg("--images")
        .arg(&opts.config.storage.images)
        .stdout(std::process::Stdio::null())
        .spawn()
        .context("cubeqc service for the viewer's screenshot")?;
    let shot = (|| -> anyhow::Result<()> {
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
        // The service answers on its stop socket once it holds the record and its station runs.
        loop {
            let answer = crate::station::stop_socket::control(
                &db,
                crate::station::stop_socket::Act::Status,
                std::time::Duration::from_secs(5),
            );
            if answer.is_ok() {
                break;
            }
            if let Some(status) = service.try_wait()? {
                anyhow::bail!("cubeqc service ended ({status}) before it answered on its stop socket");
            }
            anyhow::ensure!(std::time::Instant::now() < deadline, "cubeqc service did not answer within 120 s");
            std::thread::sleep(std::time::Duration::from_millis(200));
        }
        let (report, _) = crate::station::stop_socket::request(&db)?;
        eprintln!("service stopped for the picture: {report}");
        crate::gui::run_native_with(opts, Some(crate::gui::tour::Tour::viewer(out.to_path_buf())), false)
    })();
    // SIGTERM: the service ends its run and removes its sockets.
    if let Ok(pid) = i32::try_from(service.id()) {
        // SAFETY: a signal to the child this function started and has not yet waited for.
        unsafe { libc::kill(pid, libc::SIGTERM) };
    }
    let _ = service.wait();
    shot
}
