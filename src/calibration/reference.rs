//! The reference cube of the absolute stage: its certified values read and checked.

use super::*;

/// The reference cube: its known dimensions per face (in the face frame: hole `u`, `v` and the sizes
/// along `u` and `v`), and what the reference configuration measured on it at calibration time.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReferenceCube {
    pub cube_id: String,
    /// Known values per die label: `[u_hole, v_hole, size_u, size_v]` in mm.
    pub known_mm: BTreeMap<String, [f64; 4]>,
    /// The certified values' file (a coordinate-measuring machine's report), when the values came
    /// from one rather than from the simulated truth, and its SHA-256.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub values_file: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub values_sha256: Option<String>,
}

/// A reference cube's certified values (`cube_id,face,x_hole_mm,y_hole_mm,size_x_mm,size_y_mm`,
/// each face as seen in orientation 0: hole top-left, x to the right, y down — the face frame).
#[derive(Clone, Debug, PartialEq)]
pub struct ReferenceValues {
    pub cube_id: String,
    /// Per die label 1‥6: `[x_hole, y_hole, size_x, size_y]` mm in the face frame.
    pub known_mm: BTreeMap<u8, Quad>,
    pub file: String,
    pub sha256: String,
}

/// Reads and checks a reference cube's certified values: one cube, every face 1‥6 exactly once,
/// numbers that a SuperFGD cube can have (holes within 1 mm of 2.92 mm, sizes within 0.5 mm of
/// 10.215 mm).
pub fn load_reference_values(path: &Path) -> Result<ReferenceValues, CalibrationError> {
    use sha2::Digest;
    let p = path.display().to_string();
    let invalid = |message: String| CalibrationError::Invalid { path: p.clone(), message };
    let bytes = std::fs::read(path).map_err(|e| invalid(format!("cannot read it: {e}")))?;
    let sha256: String = sha2::Sha256::digest(&bytes).iter().map(|b| format!("{b:02x}")).collect();
    let mut r = csv::ReaderBuilder::new().trim(csv::Trim::All).from_reader(bytes.as_slice());
    let header: Vec<String> = r.headers().map_err(|e| invalid(e.to_string()))?.iter().map(str::to_string).collect();
    let want = ["cube_id", "face", "x_hole_mm", "y_hole_mm", "size_x_mm", "size_y_mm"];
    if header != want {
        return Err(invalid(format!("the header must be {}, not {}", want.join(","), header.join(","))));
    }
    let mut cube_id: Option<String> = None;
    let mut known = BTreeMap::new();
    for (i, rec) in r.records().enumerate() {
        let line = i + 2;
        let rec = rec.map_err(|e| invalid(format!("line {line}: {e}")))?;
        let id = rec.get(0).unwrap_or("").to_string();
        match &cube_id {
            None => cube_id = Some(id.clone()),
            Some(c) if *c != id => {
                return Err(invalid(format!(
                    "line {line}: cube {id}, but the file is for cube {c} (one cube per file)"
                )))
            }
            Some(_) => {}
        }
        let face: u8 = rec.get(1).and_then(|f| f.parse().ok()).filter(|f| (1..=6).contains(f)).ok_or_else(|| {
            invalid(format!("line {line}: face {:?} is not a die label 1–6", rec.get(1).unwrap_or("")))
        })?;
        let mut q = [0.0; 4];
        for (k, v) in q.iter_mut().enumerate() {
            let text = rec.get(k + 2).unwrap_or("");
            *v = text
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| invalid(format!("line {line}: {} = {text:?} is not a number", want[k + 2])))?;
            let (nominal, tol) = if k < 2 { (2.92, 1.0) } else { (10.215, 0.5) };
            if (*v - nominal).abs() > tol {
                return Err(invalid(format!(
                    "line {line}: {} = {v} mm is not plausible (expected {nominal} ± {tol} mm)",
                    want[k + 2]
                )));
            }
        }
        if known.insert(face, q).is_some() {
            return Err(invalid(format!("line {line}: face {face} is given twice")));
        }
    }
    let cube_id = cube_id.ok_or_else(|| invalid("no values".into()))?;
    if let Some(missing) = (1..=6u8).find(|f| !known.contains_key(f)) {
        return Err(invalid(format!("face {missing} of cube {cube_id} is missing (every face 1–6 is needed)")));
    }
    Ok(ReferenceValues { cube_id, known_mm: known, file: p, sha256 })
}
