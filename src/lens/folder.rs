//! `cubeqc lens fit DIR`: a folder of plate images with its `targets.csv` to a lens file.
//!
//! Every image named in `targets.csv` is read (with the analysis's file limits), its chessboard
//! searched with both of OpenCV's detectors (`cv::search_chessboard`) and refused with a reason
//! when it cannot serve: unreadable, another frame size than the first image, blank, the board cut
//! off by the frame's border, a board of another size than targets.csv says, no board, blurred (edges wider than [`MAX_EDGE_WIDTH_PX`]). The others go to
//! [`super::fit::fit_plate`].

use super::fit::{fit_plate, FitError, PlateView};
use super::{FitReport, FrameSize, LensFile, RefusedImage};
use crate::cv;
use rayon::prelude::*;
use std::path::Path;

/// The widest edge rise (10 → 90 %) of a usable plate image, px: the camera's own blur gives about
/// 3 px; an image out of focus blurs the corners' positions with its noise.
pub const MAX_EDGE_WIDTH_PX: f64 = 6.0;

#[derive(Debug, thiserror::Error)]
pub enum FolderError {
    #[error("{path}: {message}")]
    Targets { path: String, message: String },
    #[error("{path} lists no images")]
    NoImages { path: String },
    #[error("{usable} usable plate images in {dir} (the fit needs at least 3); refused: {refused}")]
    TooFew { dir: String, usable: usize, refused: String },
    #[error("the lens fit on {dir}: {source}")]
    Fit { dir: String, source: FitError },
}

/// One image's outcome.
enum Found {
    Used(PlateView, [usize; 2], cv::Detector),
    Refused(RefusedImage),
}

fn find(dir: &Path, row: &super::TargetRow, limits: &crate::codec::Limits) -> Found {
    let refuse = |reason: String| Found::Refused(RefusedImage { file: row.file.clone(), reason });
    if row.cols < 3 || row.rows < 3 || row.square_mm.is_nan() || row.square_mm <= 0.0 {
        return refuse(format!(
            "targets.csv: a plate of {} × {} squares of {} mm cannot be fitted (at least 3 × 3 squares)",
            row.cols, row.rows, row.square_mm
        ));
    }
    let path = dir.join(&row.file);
    let frame = match crate::codec::read_gray(&path, limits) {
        Ok(f) => f,
        Err(e) => return refuse(e.to_string()),
    };
    let (cols, rows) = (row.cols - 1, row.rows - 1);
    match board_in(&frame, cols, rows) {
        Err(reason) => refuse(reason),
        Ok((b, detector)) => Found::Used(
            PlateView { name: row.file.clone(), cols, rows, square_mm: row.square_mm, corners_px: b.corners_px },
            [frame.width(), frame.height()],
            detector,
        ),
    }
}

/// The board of `cols` × `rows` inner corners in one plate image, sharp enough to fit on, and
/// the detector that found it; otherwise why the image cannot serve (the words `lens fit` and
/// `lens capture` print).
pub fn board_in(
    frame: &crate::frame::Frame,
    cols: usize,
    rows: usize,
) -> Result<(cv::Chessboard, cv::Detector), String> {
    let samples = cv::gray8_samples(frame).map_err(|e| e.to_string())?;
    let img = cv::GrayRef { width: frame.width(), height: frame.height(), data: &samples };
    use cv::BoardSearch;
    match cv::search_chessboard(img, cols, rows) {
        Err(e) => Err(e.to_string()),
        Ok(BoardSearch::Blank { spread }) => Err(format!(
            "blank: grey levels spread over {spread:.0} of 255 (a covered lens, no light, or no plate in the field)"
        )),
        Ok(BoardSearch::CutOff { seen, sides }) => Err(format!(
            "cut off: the board runs over the frame's {} border ({} × {} inner corners visible of {cols} × {rows}); \
             move the plate inward",
            sides.join(" and "),
            seen[0],
            seen[1]
        )),
        Ok(BoardSearch::OtherSize { seen }) => Err(format!(
            "a board of {} × {} inner corners, not {cols} × {rows}: targets.csv counts squares, {} × {} for this board",
            seen[0],
            seen[1],
            seen[0] + 1,
            seen[1] + 1
        )),
        Ok(BoardSearch::Partial { seen }) => Err(format!(
            "only part of the board found: {} × {} of its {cols} × {rows} inner corners, away from the frame's border \
             (the rest too dark, blurred, glaring or covered)",
            seen[0], seen[1]
        )),
        Ok(BoardSearch::NotFound) => Err(format!(
            "no chessboard found: neither findChessboardCorners nor findChessboardCornersSB sees one of \
             {cols} × {rows} inner corners (the plate needs a white margin of one square around it)"
        )),
        Ok(BoardSearch::Found(b, _)) if b.edge_width_px.is_nan() || b.edge_width_px > MAX_EDGE_WIDTH_PX => Err(
            format!("blurred: the board's edges rise over {:.1} px (at most {MAX_EDGE_WIDTH_PX} px)", b.edge_width_px),
        ),
        Ok(BoardSearch::Found(b, detector)) => Ok((b, detector)),
    }
}

/// Reads `dir/targets.csv`, finds the boards and fits the lens; `fitted_utc` goes into the report.
pub fn fit_folder(
    dir: &Path,
    limits: &crate::codec::Limits,
    fit_limits: &crate::lens::LensFitLimits,
    fitted_utc: &str,
) -> Result<LensFile, FolderError> {
    let path = dir.join("targets.csv");
    let shown = path.display().to_string();
    let text = crate::files::read_text(&path)
        .map_err(|e| FolderError::Targets { path: shown.clone(), message: e.to_string() })?;
    let rows: Vec<super::TargetRow> = csv::Reader::from_reader(text.as_bytes())
        .deserialize()
        .collect::<Result<_, _>>()
        .map_err(|e| FolderError::Targets {
            path: shown.clone(),
            message: format!(
                "{e} (the columns are file,cols,rows,square_mm: squares per row and column, and their size)"
            ),
        })?;
    if rows.is_empty() {
        return Err(FolderError::NoImages { path: shown });
    }
    let found: Vec<Found> = rows.par_iter().map(|r| find(dir, r, limits)).collect();
    let mut refused = Vec::new();
    let mut views = Vec::new();
    let mut size: Option<[usize; 2]> = None;
    let mut by_sector = Vec::new();
    for f in found {
        match f {
            Found::Refused(r) => refused.push(r),
            Found::Used(v, s, detector) => match size {
                Some(first) if first != s => refused.push(RefusedImage {
                    file: v.name.clone(),
                    reason: format!(
                        "a {}×{} frame, but the first usable image is {}×{}",
                        s[0], s[1], first[0], first[1]
                    ),
                }),
                // The fit keeps the plate in the measurement plane: a tilted view cannot fit.
                _ if super::fit::plate_tilt_deg(&v) > fit_limits.max_tilt_deg => refused.push(RefusedImage {
                    file: v.name.clone(),
                    reason: format!(
                        "the plate is tilted {:.1}° out of the measurement plane (limit {:.0}°): lay it flat at the imaging point",
                        super::fit::plate_tilt_deg(&v),
                        fit_limits.max_tilt_deg
                    ),
                }),
                _ => {
                    size = Some(s);
                    if detector == cv::Detector::Sector {
                        by_sector.push(v.name.clone());
                    }
                    views.push(v);
                }
            },
        }
    }
    let dir_shown = dir.display().to_string();
    let too_few = |usable: usize, refused: &[RefusedImage]| FolderError::TooFew {
        dir: dir_shown.clone(),
        usable,
        refused: if refused.is_empty() {
            "none".into()
        } else {
            refused.iter().map(|r| format!("{} ({})", r.file, r.reason)).collect::<Vec<_>>().join("; ")
        },
    };
    let [width_px, height_px] = match size {
        Some(s) if views.len() >= 3 => s,
        _ => return Err(too_few(views.len(), &refused)),
    };
    let fit = match fit_plate(views, width_px, height_px) {
        Ok(f) => f,
        Err(FitError::TooFew(n)) => return Err(too_few(n, &refused)),
        Err(source) => return Err(FolderError::Fit { dir: dir_shown, source }),
    };
    refused
        .extend(fit.refused.iter().map(|(file, reason)| RefusedImage { file: file.clone(), reason: reason.clone() }));
    Ok(LensFile {
        lens: fit.lens,
        um_per_px: fit.mm_per_px * 1000.0,
        frame: FrameSize { width_px, height_px },
        fit: FitReport {
            fitted_utc: fitted_utc.to_string(),
            rms_px: fit.rms_px,
            worst_px: fit.worst_px,
            worst_image: fit.worst_image,
            corners: fit.corners,
            corner_distortion_pct: fit.lens.corner_distortion_pct(width_px, height_px),
            found_by_sector: by_sector.into_iter().filter(|n| fit.used.contains(n)).collect(),
            images_used: fit.used,
            refused,
        },
    })
}
