//! `cubeqc cameras latency`: each camera's delay from a change of light to the buffer stamp that
//! first shows it, measured with the board's indicator LED (D12) in the cameras' view.
//!
//! Per flash the LED goes on at a random phase of the frame period, at `t_on` (the station clock
//! halfway through the board's round trip). The first frame brighter than the dark frames before
//! it shows the light for a fraction `f` of its exposure `E`, so its exposure began at
//! `t_on − (1 − f)·E`: the latency is `stamp − t_on + (1 − f)·E`. Only flashes that fall inside an
//! exposure (`0 < f < 1`) say where; the others bound the latency from above and are not used. The
//! median of the flashes is written into the calibration with the settings hash.

use super::*;
use crate::hardware::Camera;
use crate::station::StationConfig;
use rand::{Rng, SeedableRng};
use std::path::Path;
use std::time::Duration;

/// One camera's measurement.
struct Measured {
    camera: usize,
    estimates_ms: Vec<f64>,
    exposure_ms: f64,
    hash: Option<String>,
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    let m = v.len() / 2;
    if v.len() % 2 == 1 {
        v[m]
    } else {
        (v[m - 1] + v[m]) / 2.0
    }
}

/// The latency one flash gives from `(stamp − t_on, mean grey)` of the frames after it, the dark
/// level before it and the exposure: None when the flash fell between two exposures.
pub fn flash_estimate(frames: &[(f64, f64)], dark: f64, exposure_ms: f64) -> Option<f64> {
    let lit = frames.last()?.1;
    if lit - dark < 2.0 {
        return None;
    }
    let (after_ms, mean) = frames.iter().copied().find(|(_, m)| (m - dark) > 0.03 * (lit - dark))?;
    let f = ((mean - dark) / (lit - dark)).clamp(0.0, 1.0);
    (f < 0.97).then_some(after_ms + (1.0 - f) * exposure_ms)
}

pub(super) fn latency(config: &Path, only: Option<usize>, flashes: usize) -> anyhow::Result<ExitCode> {
    let mut cfg: StationConfig = crate::config::load_or_default(config, StationConfig::load)?;
    if let Some(c) = only {
        if !(1..=cfg.cameras.sources.len()).contains(&c) {
            anyhow::bail!("camera {c}: the configuration has cameras 1‥{}", cfg.cameras.sources.len());
        }
    }
    // Only cameras with a device have a stamp to measure; `sim` renders have none.
    for (i, s) in cfg.cameras.sources.iter_mut().enumerate() {
        if only.is_some_and(|c| c != i + 1) {
            *s = crate::hardware::camera::CameraSource::sim();
        }
    }
    // The station's own opening: hardware as configured; only a simulated configuration goes to
    // the simulation.
    let sim = crate::sim::station::SimOptions::default();
    let mut dev = crate::station::devices::open_station(&cfg, Some(&sim))?;
    let clock = dev.clock.clone();
    let mut cams: Vec<(usize, &mut Box<dyn Camera>)> = dev
        .cameras
        .iter_mut()
        .enumerate()
        .filter(|(i, _)| !cfg.cameras.sources[*i].is_sim())
        .map(|(i, c)| (i + 1, c))
        .collect();
    if cams.is_empty() {
        anyhow::bail!("no camera with a device in {}: name their sources in [cameras]", config.display());
    }
    let mut measured: Vec<Measured> = cams
        .iter_mut()
        .map(|(n, c)| {
            let settings = c.settings();
            let exposure_ms = settings
                .as_ref()
                .and_then(|s| {
                    s.controls.iter().find(|c| c.name == "exposure_time_absolute").map(|c| c.value as f64 / 10.0)
                })
                .unwrap_or(0.0);
            Measured { camera: *n, estimates_ms: Vec::new(), exposure_ms, hash: settings.map(|s| s.hash) }
        })
        .collect();
    let fps = cfg.cameras.sources.iter().map(|s| s.fps).filter(|f| *f > 0).min().unwrap_or(15);
    let period = Duration::from_secs_f64(1.0 / fps as f64);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.sim.seed ^ 0x1A7E);
    let board = &mut dev.board;
    for _ in 0..flashes {
        board.set_indicator(false).context("the board's indicator LED (D12)")?;
        // Dark frames first, then the flash at a random phase of the frame period.
        let dark: Vec<f64> = std::thread::scope(|s| {
            let hs: Vec<_> = cams.iter_mut().map(|(_, c)| s.spawn(move || c.probe(3))).collect();
            hs.into_iter()
                .map(|h| {
                    h.join()
                        .ok()
                        .and_then(|r| r.ok())
                        .map_or(f64::NAN, |f| median(&mut f.iter().map(|p| p.1).collect::<Vec<_>>()))
                })
                .collect()
        });
        clock.sleep(period.mul_f64(rng.random_range(0.0..1.0)));
        let t0 = clock.elapsed();
        board.set_indicator(true).context("the board's indicator LED (D12)")?;
        let t_on = t0 + (clock.elapsed() - t0) / 2;
        let frames: Vec<Result<Vec<(Duration, f64)>, crate::hardware::CameraError>> = std::thread::scope(|s| {
            let hs: Vec<_> = cams.iter_mut().map(|(_, c)| s.spawn(move || c.probe(8))).collect();
            hs.into_iter().map(|h| h.join().unwrap_or_else(|_| Ok(Vec::new()))).collect()
        });
        for ((m, f), d) in measured.iter_mut().zip(frames).zip(dark) {
            let f = f?;
            let after: Vec<(f64, f64)> = f
                .iter()
                .filter(|(stamp, _)| *stamp >= t_on)
                .map(|(stamp, mean)| ((*stamp - t_on).as_secs_f64() * 1000.0, *mean))
                .collect();
            if let Some(e) = flash_estimate(&after, d, m.exposure_ms) {
                m.estimates_ms.push(e);
            }
        }
    }
    board.set_indicator(false).context("the board's indicator LED (D12)")?;
    let mut failed = false;
    let mut results: Vec<(usize, f64, Option<String>)> = Vec::new();
    for m in &mut measured {
        if m.estimates_ms.len() < 2 {
            println!(
                "camera {}: FAIL latency not measured: {} of {flashes} flashes fell inside an exposure (more flashes: --flashes; is the LED in view?)",
                m.camera,
                m.estimates_ms.len()
            );
            failed = true;
            continue;
        }
        let k = m.estimates_ms.len();
        let mean = m.estimates_ms.iter().sum::<f64>() / k as f64;
        let sd = (m.estimates_ms.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / (k - 1) as f64).sqrt();
        let l = median(&mut m.estimates_ms);
        println!(
            "camera {}: latency {l:.0} ms (± {sd:.0} ms over {k} flashes), exposure {:.1} ms",
            m.camera, m.exposure_ms
        );
        results.push((m.camera, l, m.hash.clone()));
    }
    if !results.is_empty() {
        write_latencies(&cfg.analysis.calibration, &results)?;
        eprintln!("wrote the latency of {} camera(s) into {}", results.len(), cfg.analysis.calibration.display());
    }
    Ok(ExitCode::from(if failed { 1 } else { 0 }))
}

/// Writes `latency_ms` and `latency_settings` into `[camera_stamps.N]` of a calibration file,
/// keeping the rest of it.
fn write_latencies(path: &Path, results: &[(usize, f64, Option<String>)]) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut doc: toml_edit::DocumentMut =
        text.parse().with_context(|| format!("{} is not a calibration file (TOML)", path.display()))?;
    let stamps = doc.entry("camera_stamps").or_insert(toml_edit::Item::Table(toml_edit::Table::new()));
    let Some(stamps) = stamps.as_table_mut() else {
        anyhow::bail!("{}: camera_stamps is not a table", path.display());
    };
    stamps.set_implicit(true);
    for (camera, l, hash) in results {
        let t = stamps.entry(&camera.to_string()).or_insert(toml_edit::Item::Table(toml_edit::Table::new()));
        if let Some(t) = t.as_table_mut() {
            t.insert("latency_ms", toml_edit::value((l * 10.0).round() / 10.0));
            if let Some(h) = hash {
                t.insert("latency_settings", toml_edit::value(h.as_str()));
            }
        }
    }
    crate::config::write_atomic(path, doc.to_string().as_bytes())
        .with_context(|| format!("cannot write {}", path.display()))?;
    crate::calibration::Calibration::load(path, None)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_flash_inside_an_exposure_places_its_start_and_one_between_exposures_says_nothing() {
        // Exposure 20 ms; the LED came on 5 ms before the exposure's end: a quarter lit. The
        // frame's stamp came 45 ms after the flash: it began 15 ms before the flash, so the
        // latency is 45 + 15 = 60 ms.
        let frames = [(-10.0, 50.0), (45.0, 55.0), (111.0, 70.0)];
        let e = flash_estimate(&frames[1..], 50.0, 20.0).unwrap();
        assert!((e - 60.0).abs() < 1e-9, "{e}");
        // The first bright frame fully lit: the flash fell between exposures.
        assert_eq!(flash_estimate(&[(45.0, 70.0), (111.0, 70.0)], 50.0, 20.0), None);
    }
}
