//! A run exported as CSV.

use super::*;

impl Database {
    /// Writes a run's cubes with their faces as CSV (one row per face), each cube with its
    /// effective verdict, its criteria's fingerprint and the label of the second look that
    /// supersedes it.
    pub fn export_run_csv(&self, run: i64, path: &Path) -> Result<usize, DbError> {
        let io = |e: std::io::Error| DbError::Folder { path: path.display().to_string(), source: e };
        let mut st = self
            .conn
            .prepare(
                "SELECT c.label, c.platform, c.state, c.verdict, c.destination, COALESCE(c.destination_reason, ''),
                   COALESCE(c.reasons, ''), c.no_roll, c.category,
                   f.face, f.camera, f.orientation, f.status, f.x_hole_mm, f.y_hole_mm, f.size_x_mm, f.size_y_mm,
                   f.raw_x_hole_mm, f.raw_y_hole_mm, f.raw_size_x_mm, f.raw_size_y_mm, f.p_bump, f.hole_d_mm,
                   COALESCE(f.image, ''), c.effective_verdict, COALESCE(c.criteria, ''),
                   (SELECT s.label FROM cubes s WHERE s.id = c.superseded_by)
                 FROM cubes c LEFT JOIN faces f ON f.cube_id = c.id WHERE c.run_id = ?1 ORDER BY c.id, f.camera",
            )
            .map_err(self.err())?;
        let mut w = csv::Writer::from_path(path).map_err(|e| io(std::io::Error::other(e.to_string())))?;
        let header = [
            "label",
            "platform",
            "state",
            "verdict",
            "destination",
            "destination_reason",
            "reasons",
            "no_roll",
            "category",
            "face",
            "camera",
            "orientation",
            "status",
            "x_hole_mm",
            "y_hole_mm",
            "size_x_mm",
            "size_y_mm",
            "raw_x_hole_mm",
            "raw_y_hole_mm",
            "raw_size_x_mm",
            "raw_size_y_mm",
            "p_bump",
            "hole_d_mm",
            "image",
            "effective_verdict",
            "criteria",
            "superseded_by",
        ];
        w.write_record(header).map_err(|e| io(std::io::Error::other(e.to_string())))?;
        let mut rows = st.query([run]).map_err(self.err())?;
        let mut n = 0;
        while let Some(r) = rows.next().map_err(self.err())? {
            let mut rec = Vec::with_capacity(header.len());
            for i in 0..header.len() {
                let v: rusqlite::types::Value = r.get(i).map_err(self.err())?;
                rec.push(match v {
                    rusqlite::types::Value::Null => String::new(),
                    rusqlite::types::Value::Integer(i) => i.to_string(),
                    rusqlite::types::Value::Real(f) => format!("{f:.6}"),
                    rusqlite::types::Value::Text(t) => t,
                    rusqlite::types::Value::Blob(_) => String::new(),
                });
            }
            w.write_record(&rec).map_err(|e| io(std::io::Error::other(e.to_string())))?;
            n += 1;
        }
        w.flush().map_err(io)?;
        Ok(n)
    }
}
