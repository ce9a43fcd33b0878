//! Comparison of measured faces with a reference table (calipers typed in by a user, or the
//! `truth.csv` of a simulated set): per quantity the bias, spread, RMS and worst case of the
//! differences, and a plot of difference against value. This is how the project's accuracy figures
//! are produced.

use crate::plot::ScatterPanel;
use serde::Serialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum CompareError {
    #[error(transparent)]
    File(#[from] crate::files::FileError),
    #[error("{path}: {source}")]
    Csv { path: PathBuf, source: csv::Error },
    #[error("{path}: no column cube_id (and face)")]
    NoKey { path: PathBuf },
    #[error("no quantity in common between {reference} and {faces} (columns like x_hole_mm, size_x_mm)")]
    Nothing { reference: PathBuf, faces: PathBuf },
    #[error("cannot write the plot: {0}")]
    Plot(String),
}

/// The quantities compared when both tables have them.
pub const QUANTITIES: [&str; 5] = ["x_hole_mm", "y_hole_mm", "size_x_mm", "size_y_mm", "hole_d_mm"];

/// Statistics of measured − reference for one quantity, in µm.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct QuantityStats {
    pub quantity: String,
    pub n: usize,
    pub bias_um: f64,
    pub sd_um: f64,
    pub rms_um: f64,
    pub worst_um: f64,
    pub worst_at: String,
    /// (reference value mm, difference µm) per matched row, for plots.
    #[serde(skip)]
    pub points: Vec<(f64, f64)>,
}

/// A table keyed by (cube_id, face) with numeric columns.
pub struct ReferenceTable {
    pub columns: Vec<String>,
    pub rows: HashMap<(String, String), HashMap<String, f64>>,
}

fn read_table(path: &Path) -> Result<ReferenceTable, CompareError> {
    let mut bytes = Vec::new();
    crate::files::read_limited(path, crate::files::TEXT_FILE_LIMIT_BYTES, "text files", &mut bytes)?;
    parse_table(&bytes, path)
}

/// A reference or faces table from its bytes; `path` names it in messages.
pub fn parse_table(bytes: &[u8], path: &Path) -> Result<ReferenceTable, CompareError> {
    let err = |source| CompareError::Csv { path: path.to_path_buf(), source };
    let mut r = csv::ReaderBuilder::new().flexible(true).trim(csv::Trim::All).from_reader(bytes);
    let header: Vec<String> = r.headers().map_err(err)?.iter().map(|h| h.to_string()).collect();
    let id =
        header.iter().position(|h| h == "cube_id").ok_or_else(|| CompareError::NoKey { path: path.to_path_buf() })?;
    let face = header.iter().position(|h| h == "face");
    let status = header.iter().position(|h| h == "status");
    let mut rows = HashMap::new();
    for rec in r.records() {
        let rec = rec.map_err(err)?;
        if status.and_then(|s| rec.get(s)).is_some_and(|s| s != "ok") {
            continue;
        }
        let key = (rec.get(id).unwrap_or("").to_string(), face.and_then(|f| rec.get(f)).unwrap_or("").to_string());
        let values = header
            .iter()
            .enumerate()
            .filter_map(|(i, h)| rec.get(i)?.parse::<f64>().ok().map(|v| (h.clone(), v)))
            .collect();
        rows.insert(key, values);
    }
    Ok(ReferenceTable { columns: header, rows })
}

/// Compares every common quantity of `faces` (a `faces.csv`) with `reference`.
pub fn compare(reference: &Path, faces: &Path) -> Result<Vec<QuantityStats>, CompareError> {
    let r = read_table(reference)?;
    let f = read_table(faces)?;
    let mut out = Vec::new();
    for q in QUANTITIES {
        if !r.columns.iter().any(|c| c == q) || !f.columns.iter().any(|c| c == q) {
            continue;
        }
        let mut keys: Vec<&(String, String)> = f.rows.keys().collect();
        keys.sort();
        let mut points = Vec::new();
        let mut worst = (0.0f64, String::new());
        for key in keys {
            let (Some(m), Some(t)) = (f.rows[key].get(q), r.rows.get(key).and_then(|row| row.get(q))) else { continue };
            let d_um = (m - t) * 1000.0;
            if d_um.abs() > worst.0.abs() || worst.1.is_empty() {
                worst = (d_um, format!("{} face {}", key.0, key.1));
            }
            points.push((*t, d_um));
        }
        if points.is_empty() {
            continue;
        }
        let n = points.len() as f64;
        let bias = points.iter().map(|p| p.1).sum::<f64>() / n;
        let rms = (points.iter().map(|p| p.1 * p.1).sum::<f64>() / n).sqrt();
        let sd = (points.iter().map(|p| (p.1 - bias).powi(2)).sum::<f64>() / (n - 1.0).max(1.0)).sqrt();
        out.push(QuantityStats {
            quantity: q.to_string(),
            n: points.len(),
            bias_um: bias,
            sd_um: sd,
            rms_um: rms,
            worst_um: worst.0,
            worst_at: worst.1,
            points,
        });
    }
    if out.is_empty() {
        return Err(CompareError::Nothing { reference: reference.to_path_buf(), faces: faces.to_path_buf() });
    }
    Ok(out)
}

/// The statistics as an aligned text table.
pub fn table(stats: &[QuantityStats]) -> String {
    let mut s = format!(
        "{:<10} {:>6} {:>9} {:>8} {:>8} {:>9}  {}\n",
        "quantity", "n", "bias_um", "sd_um", "rms_um", "worst_um", "worst at"
    );
    for q in stats {
        s += &format!(
            "{:<10} {:>6} {:>9.2} {:>8.2} {:>8.2} {:>9.2}  {}\n",
            q.quantity.trim_end_matches("_mm"),
            q.n,
            q.bias_um,
            q.sd_um,
            q.rms_um,
            q.worst_um,
            q.worst_at
        );
    }
    s
}

/// Plots difference (µm) against reference value (mm), one panel per quantity.
pub fn plot(stats: &[QuantityStats], path: &Path) -> Result<(), CompareError> {
    let panels: Vec<ScatterPanel> = stats
        .iter()
        .map(|q| ScatterPanel {
            title: format!(
                "{}: bias {:.2} µm, sd {:.2} µm, rms {:.2} µm",
                q.quantity.trim_end_matches("_mm"),
                q.bias_um,
                q.sd_um,
                q.rms_um
            ),
            x_label: format!("reference {} [mm]", q.quantity.trim_end_matches("_mm")),
            y_label: "measured − reference [µm]".into(),
            points: q.points.clone(),
        })
        .collect();
    crate::plot::scatter_panels(&panels, path).map_err(|e| CompareError::Plot(e.to_string()))
}
