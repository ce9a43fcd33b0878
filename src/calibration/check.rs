//! What a calibration is worth on other cubes and over time: reproducibility over configurations
//! before and after correction, and the reference-cube drift check with its log.

use super::*;

/// Spread of repeated measurements of the same faces over configurations.
#[derive(Clone, Debug, Serialize)]
pub struct Reproducibility {
    /// Per (cube, face): sd of the face-frame hole coordinates (mean of u and v) before and after, µm.
    pub per_face: Vec<(String, u8, f64, f64)>,
    pub mean_before_um: f64,
    pub mean_after_um: f64,
    pub configurations: usize,
    pub cubes: usize,
    /// RMS of corrected − true (µm) for rows with known values: hole positions and sizes.
    pub corrected_rms_um: Option<[f64; 2]>,
    pub raw_rms_um: Option<[f64; 2]>,
}

pub(super) fn sd(v: &[f64]) -> f64 {
    let n = v.len() as f64;
    if v.len() < 2 {
        return 0.0;
    }
    let m = v.iter().sum::<f64>() / n;
    (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
}

/// Per face, the sd of its hole position over the configurations it was measured in, raw and corrected.
pub fn reproducibility(rows: &[CampaignRow], cal: &Calibration) -> Reproducibility {
    // Per face: (raw, corrected, true) in the face frame.
    type Sample = (Quad, Option<Quad>, Option<Quad>);
    let mut by_face: BTreeMap<(String, u8), Vec<Sample>> = BTreeMap::new();
    let mut configs = std::collections::BTreeSet::new();
    for r in rows.iter().filter(|r| r.status == "ok") {
        let (Some(key), Some(raw)) = (r.key(), r.quad()) else { continue };
        configs.insert(key);
        let o = key.orientation;
        let corrected = cal.correct(key, raw).map(|c| to_face_frame(c, o));
        let truth = r.truth().map(|t| to_face_frame(t, o));
        by_face.entry((r.cube_id.clone(), r.face)).or_default().push((to_face_frame(raw, o), corrected, truth));
    }
    let mut per_face = Vec::new();
    let (mut hole_err, mut size_err, mut raw_hole, mut raw_size) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for ((cube, face), ms) in &by_face {
        if ms.len() < 2 {
            continue;
        }
        let coord_sd = |k: usize, corrected: bool| -> f64 {
            let v: Vec<f64> =
                ms.iter().filter_map(|(raw, c, _)| if corrected { c.map(|c| c[k]) } else { Some(raw[k]) }).collect();
            sd(&v)
        };
        let before = (coord_sd(0, false) + coord_sd(1, false)) / 2.0 * 1000.0;
        let after = (coord_sd(0, true) + coord_sd(1, true)) / 2.0 * 1000.0;
        per_face.push((cube.clone(), *face, before, after));
        for (raw, c, t) in ms {
            if let Some(t) = t {
                for k in 0..4 {
                    let target = if k < 2 { &mut raw_hole } else { &mut raw_size };
                    target.push((raw[k] - t[k]) * 1000.0);
                    if let Some(c) = c {
                        let target = if k < 2 { &mut hole_err } else { &mut size_err };
                        target.push((c[k] - t[k]) * 1000.0);
                    }
                }
            }
        }
    }
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt();
    let n = per_face.len().max(1) as f64;
    Reproducibility {
        mean_before_um: per_face.iter().map(|p| p.2).sum::<f64>() / n,
        mean_after_um: per_face.iter().map(|p| p.3).sum::<f64>() / n,
        configurations: configs.len(),
        cubes: per_face.iter().map(|p| &p.0).collect::<std::collections::BTreeSet<_>>().len(),
        corrected_rms_um: (!hole_err.is_empty()).then(|| [rms(&hole_err), rms(&size_err)]),
        raw_rms_um: (!raw_hole.is_empty()).then(|| [rms(&raw_hole), rms(&raw_size)]),
        per_face,
    }
}

/// Result of a drift check with the reference cube.
#[derive(Clone, Debug, Serialize)]
pub struct DriftReport {
    pub rows: usize,
    /// Mean corrected − known (µm) for hole u, hole v, size u, size v.
    pub mean_dev_um: [f64; 4],
    pub max_abs_dev_um: f64,
    pub tolerance_um: f64,
    pub recalibrate: bool,
}

impl DriftReport {
    pub fn text(&self) -> String {
        format!(
            "reference cube, {} measurements: mean deviation hole u {:+.2} µm, hole v {:+.2} µm, size u {:+.2} µm, size v {:+.2} µm (largest single {:.2} µm): {}",
            self.rows,
            self.mean_dev_um[0],
            self.mean_dev_um[1],
            self.mean_dev_um[2],
            self.mean_dev_um[3],
            self.max_abs_dev_um,
            if self.recalibrate {
                format!("RECALIBRATION DUE (a mean deviation exceeds {} µm)", self.tolerance_um)
            } else {
                format!("within {} µm, calibration holds", self.tolerance_um)
            }
        )
    }
}

/// Compares corrected measurements of the reference cube with its known dimensions.
pub fn drift_check(
    cal: &Calibration,
    rows: &[CampaignRow],
    tolerance_um: f64,
) -> Result<DriftReport, CalibrationError> {
    let invalid = |message: String| CalibrationError::Invalid { path: "drift check".into(), message };
    let cube =
        cal.reference_cube.as_ref().ok_or_else(|| invalid("the calibration records no reference cube".into()))?;
    let mut devs: [Vec<f64>; 4] = Default::default();
    for r in rows.iter().filter(|r| r.cube_id == cube.cube_id && r.status == "ok") {
        let (Some(key), Some(raw)) = (r.key(), r.quad()) else { continue };
        let (Some(c), Some(known)) = (cal.correct(key, raw), cube.known_mm.get(&r.face.to_string())) else { continue };
        let c = to_face_frame(c, key.orientation);
        for k in 0..4 {
            devs[k].push((c[k] - known[k]) * 1000.0);
        }
    }
    if devs[0].is_empty() {
        return Err(invalid(format!("no calibrated measurement of the reference cube {}", cube.cube_id)));
    }
    let mean = |v: &Vec<f64>| v.iter().sum::<f64>() / v.len() as f64;
    let mean_dev_um = [mean(&devs[0]), mean(&devs[1]), mean(&devs[2]), mean(&devs[3])];
    let max_abs_dev_um = devs.iter().flatten().fold(0.0f64, |a, d| a.max(d.abs()));
    Ok(DriftReport {
        rows: devs[0].len(),
        mean_dev_um,
        max_abs_dev_um,
        tolerance_um,
        recalibrate: mean_dev_um.iter().any(|d| d.abs() > tolerance_um),
    })
}

/// Appends a drift check to a CSV log (date, calibration file, deviations, verdict).
pub fn append_drift_log(log: &Path, calibration: &Path, r: &DriftReport) -> Result<(), CalibrationError> {
    use std::io::Write;
    let werr = |source| CalibrationError::Write { path: log.display().to_string(), source };
    let new = !log.exists();
    let mut f = std::fs::OpenOptions::new().create(true).append(true).open(log).map_err(werr)?;
    if new {
        writeln!(f, "date,calibration,rows,hole_u_um,hole_v_um,size_u_um,size_v_um,max_abs_um,recalibrate")
            .map_err(werr)?;
    }
    let d = r.mean_dev_um;
    writeln!(
        f,
        "{},{},{},{:.3},{:.3},{:.3},{:.3},{:.3},{}",
        now_utc(),
        calibration.display(),
        r.rows,
        d[0],
        d[1],
        d[2],
        d[3],
        r.max_abs_dev_um,
        r.recalibrate
    )
    .map_err(werr)
}
