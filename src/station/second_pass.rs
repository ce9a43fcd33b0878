//! The second look at cubes a lead sent to re-measure: their stored images measured again (with
//! the calibration in force), classified as a second pass (what still needs reinspection counts as
//! defective), and the result linked to the cube in `remeasurements`; the first result stays as it
//! was. A cube whose images were not all stored stays in the queue, with the reason.

use super::db::{Database, DbError};
use crate::analysis::{analyze_face, AnalysisConfig};
use crate::calibration::{Calibration, ConfigKey};
use crate::classify::{classify, Criteria, FaceRecord, Verdict};

/// What a pass over the queue did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SecondPassReport {
    /// (label, verdict) of every cube measured again.
    pub measured: Vec<(String, Verdict)>,
    /// (label, why) of every cube left in the queue.
    pub left: Vec<(String, String)>,
}

impl SecondPassReport {
    pub fn line(&self) -> String {
        let n = |v: Verdict| self.measured.iter().filter(|m| m.1 == v).count();
        format!(
            "second pass: {} cubes measured again ({} acceptable, {} defective), {} left in the queue",
            self.measured.len(),
            n(Verdict::Acceptable),
            n(Verdict::Defective),
            self.left.len()
        )
    }
}

/// Measures every queued cube's stored images again.
pub fn measure_queue(
    db: &Database,
    analyses: &[AnalysisConfig],
    criteria: &Criteria,
    calibration: Option<&Calibration>,
) -> Result<SecondPassReport, DbError> {
    let mut report = SecondPassReport::default();
    let fallback = AnalysisConfig::default();
    for (queue_id, label) in db.remeasure_queue()? {
        let faces = db.cube_faces(&label)?;
        let missing: Vec<String> = faces
            .iter()
            .filter(|f| f.image.as_deref().is_none_or(|p| !std::path::Path::new(p).is_file()))
            .map(|f| format!("camera {}", f.camera))
            .collect();
        if faces.len() < 6 || !missing.is_empty() {
            let why = if faces.len() < 6 {
                format!("{} of 6 faces stored: measure it on the station again", faces.len())
            } else {
                format!("no stored image for {}", missing.join(", "))
            };
            report.left.push((label, why));
            continue;
        }
        let records: Vec<FaceRecord> = faces
            .iter()
            .map(|f| {
                // The camera's analysis, through its lens (index 0: the file alone).
                let analysis = analyses.get(f.camera).or(analyses.first()).unwrap_or(&fallback);
                let path = f.image.clone().unwrap_or_default();
                let result = crate::codec::read_gray(std::path::Path::new(&path), &analysis.limits)
                    .map_err(|e| e.to_string())
                    .and_then(|frame| analyze_face(&frame, analysis).map_err(|e| e.to_string()))
                    .and_then(|mut m| {
                        if let Some(cal) = calibration {
                            let key = ConfigKey { camera: f.camera, platform: f.platform, orientation: m.orientation };
                            let q = cal
                                .correct(key, [m.x_hole_mm, m.y_hole_mm, m.size_x_mm, m.size_y_mm])
                                .ok_or_else(|| format!("no calibration for {key}"))?;
                            (m.x_hole_mm, m.y_hole_mm, m.size_x_mm, m.size_y_mm) = (q[0], q[1], q[2], q[3]);
                        }
                        Ok(m)
                    });
                FaceRecord { face: f.face, camera: Some(f.camera), result }
            })
            .collect();
        let r = classify(&label, &records, criteria, true);
        let reasons: Vec<&str> = r.reasons.iter().map(|x| x.text.as_str()).collect();
        db.record_remeasurement(queue_id, r.verdict, &reasons.join("; "), records.len())?;
        report.measured.push((label, r.verdict));
    }
    Ok(report)
}
