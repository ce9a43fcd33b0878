//! The planner's files: `placement.csv`, `fibres.csv`, `unplaced.csv`, a picking list and a PNG map
//! per plane. Written to a temporary name and renamed, so a folder never holds half a plan.

use super::inventory::{InventoryCube, Unplaced};
use super::plan::{FibreLine, Plan};
use super::Axis;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}: {message}")]
    Image { path: String, message: String },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> OutputError + '_ {
    move |source| OutputError::Io { path: path.display().to_string(), source }
}

/// Writes a CSV file from its header and rows, a row at a time, through a temporary file and a
/// rename; quoted by the `csv` crate (a cube id or folder name with commas, quotes, line breaks or
/// non-ASCII letters comes back as it was).
fn write_csv(path: &Path, header: &[&str], rows: impl IntoIterator<Item = Vec<String>>) -> Result<(), OutputError> {
    crate::config::write_atomic_with(path, |f| {
        let mut w = csv::Writer::from_writer(f);
        w.write_record(header)?;
        for r in rows {
            w.write_record(&r)?;
        }
        w.flush()
    })
    .map_err(io(path))
}

fn opt(v: Option<usize>) -> String {
    v.map(|v| v.to_string()).unwrap_or_default()
}

/// Everything a plan writes; returns the files written.
pub fn write_plan(
    dir: &Path,
    plan: &Plan,
    inv: &[InventoryCube],
    lines: &[FibreLine],
    refused: &[Unplaced],
) -> Result<Vec<PathBuf>, OutputError> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let mut written = Vec::new();
    let (cols, rows) = (plan.shape.cols, plan.shape.rows);

    let cells = |k: usize| (0..rows).flat_map(move |r| (0..cols).map(move |c| (k, r, c)));
    let p = dir.join("placement.csv");
    write_csv(
        &p,
        &["cube_id", "plane", "row", "col", "z_face", "x_face", "y_face", "verdict", "category", "from"],
        (0..plan.planes).flat_map(cells).map(|(k, r, c)| {
            let cube = &inv[plan.at(k, r, c) as usize];
            vec![
                cube.id.clone(),
                k.to_string(),
                r.to_string(),
                c.to_string(),
                cube.entry_face(Axis::Z).to_string(),
                cube.entry_face(Axis::X).to_string(),
                cube.entry_face(Axis::Y).to_string(),
                cube.verdict.to_string(),
                cube.category.map(|v| v.to_string()).unwrap_or_default(),
                cube.origin.text(),
            ]
        }),
    )?;
    written.push(p);

    let p = dir.join("fibres.csv");
    write_csv(
        &p,
        &["line", "axis", "plane", "row", "col", "pass", "worst_um", "margin_um", "blocked_at", "too_long_um"],
        lines.iter().enumerate().map(|(i, l)| {
            vec![
                i.to_string(),
                l.axis.to_string(),
                opt(l.plane),
                opt(l.row),
                opt(l.col),
                l.check.pass.to_string(),
                format!("{:.1}", l.check.worst_um),
                format!("{:.1}", l.check.margin_um),
                opt(l.check.blocked_at),
                format!("{:.1}", l.check.too_long_um),
            ]
        }),
    )?;
    written.push(p);

    let p = dir.join("unplaced.csv");
    write_csv(
        &p,
        &["cube_id", "reason"],
        refused.iter().chain(&plan.left_out).map(|u| vec![u.id.clone(), u.reason.clone()]),
    )?;
    written.push(p);

    for k in 0..plan.planes {
        // Laying order: row by row from the base, each row from column 0.
        let p = dir.join(format!("picking_plane_{k:02}.csv"));
        write_csv(
            &p,
            &["order", "row", "col", "cube_id", "from", "z_face", "x_face", "y_face"],
            cells(k).map(|(k, r, c)| {
                let cube = &inv[plan.at(k, r, c) as usize];
                vec![
                    (r * cols + c + 1).to_string(),
                    r.to_string(),
                    c.to_string(),
                    cube.id.clone(),
                    cube.origin.text(),
                    cube.entry_face(Axis::Z).to_string(),
                    cube.entry_face(Axis::X).to_string(),
                    cube.entry_face(Axis::Y).to_string(),
                ]
            }),
        )?;
        written.push(p);
        let p = dir.join(format!("plane_{k:02}.png"));
        write_map(&p, plan, k, lines)?;
        written.push(p);
    }
    Ok(written)
}

/// A map of plane `k`: one square per cube, green where its three lines pass; failing X lines as red
/// rows, failing Y lines as red columns, cubes of a failing Z line red.
fn write_map(path: &Path, plan: &Plan, k: usize, lines: &[FibreLine]) -> Result<(), OutputError> {
    let (cols, rows) = (plan.shape.cols, plan.shape.rows);
    let cell = (1200 / cols.max(rows)).clamp(3, 24) as u32;
    let (w, h) = (cols as u32 * cell, rows as u32 * cell);
    let mut x_fail = vec![false; rows];
    let mut y_fail = vec![false; cols];
    let mut z_fail = vec![false; rows * cols];
    for l in lines.iter().filter(|l| !l.check.pass) {
        match (l.axis, l.plane, l.row, l.col) {
            (Axis::X, Some(p), Some(r), _) if p == k => x_fail[r] = true,
            (Axis::Y, Some(p), _, Some(c)) if p == k => y_fail[c] = true,
            (Axis::Z, _, Some(r), Some(c)) => z_fail[r * cols + c] = true,
            _ => {}
        }
    }
    let mut img = image::RgbImage::new(w, h);
    for (px, py, p) in img.enumerate_pixels_mut() {
        let (c, r) = ((px / cell) as usize, (py / cell) as usize);
        // Plane rows grow upwards from the base: row 0 at the bottom of the picture.
        let r = rows - 1 - r;
        let border = px % cell == 0 || py % cell == 0;
        let colour = if z_fail[r * cols + c] {
            [200, 40, 40]
        } else if x_fail[r] || y_fail[c] {
            [235, 140, 120]
        } else {
            [90, 170, 100]
        };
        *p = image::Rgb(if border && cell >= 4 { [40, 40, 40] } else { colour });
    }
    let mut png = std::io::Cursor::new(Vec::new());
    img.write_to(&mut png, image::ImageFormat::Png)
        .map_err(|e| OutputError::Image { path: path.display().to_string(), message: e.to_string() })?;
    crate::config::write_atomic(path, png.get_ref()).map_err(io(path))
}

/// The summary line of a checked plan, e.g. `plan: 4 planes, 139776 cubes placed, 1482 of 36512
/// fibre lines pass (X 728/728, Y 768/768, Z …), smallest margin 102 um`.
pub fn summary_line(label: &str, plan: &Plan, lines: &[FibreLine]) -> String {
    format!(
        "{label}: {} planes, {} cubes placed, {} of {} fibre lines pass ({}), smallest margin {:.0} um",
        plan.planes,
        plan.grid.len(),
        super::plan::passing(lines),
        lines.len(),
        super::plan::axes_text(super::plan::passing_by_axis(lines)),
        super::plan::smallest_margin_um(lines)
    )
}

/// The summary lines of a plan and of the random fill of the same cubes.
pub fn summary(plan: &Plan, lines: &[FibreLine], random: &Plan, random_lines: &[FibreLine]) -> String {
    format!("{}\n{}\n", summary_line("plan", plan, lines), summary_line("random fill", random, random_lines))
}
