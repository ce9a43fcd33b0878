//! The periodic reference check of the unattended station: the reference cube, brought from its
//! nest by the loading arm, is measured like any cube, the drift test of `calibrate check` runs on
//! its six faces against the calibration in force, the result goes into the drift log, and the
//! sorting arm puts it back into its nest. Beyond the limit the station finishes its carousel and
//! stops with `recalibration due`.

use super::measure::Point2;
use super::*;
use crate::calibration::CampaignRow;

impl Controller {
    /// The reference cube at point 2: its drift check instead of a verdict.
    pub(super) fn check_reference(&mut self, occ: &Occupant, p2_faces: &[FaceResult]) -> Step<Point2> {
        let label = occ.cube.label.clone();
        let Some(cal) = self.calibration.as_ref() else {
            return Ok(Point2 { archive: None, pick: Some((0, label, 0)) });
        };
        let cube_id = cal.reference_cube.as_ref().map(|r| r.cube_id.clone()).unwrap_or_default();
        let rows: Vec<CampaignRow> = occ.point1.iter().chain(p2_faces).map(|f| campaign_row(&cube_id, f)).collect();
        let tolerance = self.cfg.loader.reference_tolerance_um;
        match crate::calibration::drift_check(cal, &rows, tolerance) {
            Ok(report) => {
                let log = &self.cfg.storage.drift_log;
                if let Err(e) = crate::calibration::append_drift_log(log, &self.cfg.analysis.calibration, &report) {
                    self.log("reference", &format!("{label}: the drift log was not written: {e}"));
                }
                let text = format!("{label}: {}", report.text().lines().next().unwrap_or_default());
                self.log("reference", &text);
                if report.recalibrate {
                    let why = format!(
                        "the reference cube deviates {:.1} µm from its calibrated values (limit {tolerance} µm): \
                         recalibrate (cubeqc calibrate acquire/fit), then acknowledge",
                        report.mean_dev_um.iter().fold(0.0f64, |a, d| a.max(d.abs()))
                    );
                    self.load.recalibration_due = Some(why.clone());
                    if self.auto.on {
                        self.auto.finishing = true;
                        self.log("reference", "recalibration due: no more loading; finishing the carousel");
                    } else {
                        return Err(self.stop(FaultKind::RecalibrationDue, &why, true));
                    }
                }
            }
            Err(e) => self.log("reference", &format!("{label}: no drift check: {e}")),
        }
        if let Err(e) = self.dev.board.set_servo(self.cfg.valve_deg(Verdict::Defective)) {
            return Err(self.stop(FaultKind::Board, &e.to_string(), true));
        }
        Ok(Point2 { archive: None, pick: Some((0, label, 0)) })
    }
}

/// A measured face of the reference cube as a campaign row: the raw values (before correction)
/// in its configuration.
fn campaign_row(cube_id: &str, f: &FaceResult) -> CampaignRow {
    let m = f.result.as_ref().ok();
    let raw = f.raw_mm.or_else(|| m.map(|m| [m.x_hole_mm, m.y_hole_mm, m.size_x_mm, m.size_y_mm]));
    CampaignRow {
        cube_id: cube_id.to_string(),
        face: f.face,
        camera: f.camera,
        platform: f.platform,
        placed_orientation: None,
        orientation: m.map(|m| m.orientation),
        status: f.status.clone(),
        reason: f.result.as_ref().err().cloned().unwrap_or_default(),
        x_hole_mm: raw.map(|q| q[0]),
        y_hole_mm: raw.map(|q| q[1]),
        size_x_mm: raw.map(|q| q[2]),
        size_y_mm: raw.map(|q| q[3]),
        true_x_hole_mm: None,
        true_y_hole_mm: None,
        true_size_x_mm: None,
        true_size_y_mm: None,
        file: String::new(),
    }
}
