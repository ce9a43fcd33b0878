//! `lens fit`: a lens calibration from chessboard plate images.

use super::*;

#[derive(Debug, Subcommand)]
pub enum LensCommand {
    /// Fit the lens model and the scale in the measurement plane to a folder of chessboard plate
    /// images and its targets.csv (file,cols,rows,square_mm); exit 1 when fewer than 3 are usable.
    Fit {
        /// The folder of plate images with targets.csv.
        dir: PathBuf,
        /// The lens file to write, e.g. calibration/lens-cam1.toml.
        #[arg(long)]
        out: PathBuf,
        /// Analysis parameters (their file limits apply to the images).
        #[arg(long, default_value = "config/analysis.toml")]
        analysis: PathBuf,
    },
}

pub(super) fn run_lens(c: LensCommand) -> anyhow::Result<ExitCode> {
    match c {
        LensCommand::Fit { dir, out, analysis } => {
            let cfg = load_or_default(
                (analysis != std::path::Path::new("config/analysis.toml")).then_some(analysis.as_path()),
                "config/analysis.toml",
                crate::analysis::AnalysisConfig::load,
            )?;
            let file = match crate::lens::folder::fit_folder(&dir, &cfg.limits, &crate::calibration::now_utc()) {
                Ok(f) => f,
                Err(e @ crate::lens::folder::FolderError::TooFew { .. }) => {
                    eprintln!("cubeqc: {e}");
                    return Ok(ExitCode::from(1));
                }
                Err(e) => return Err(e.into()),
            };
            for r in &file.fit.refused {
                eprintln!("refused {}: {}", r.file, r.reason);
            }
            if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
                std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
            }
            std::fs::write(&out, file.to_toml()).with_context(|| format!("writing {}", out.display()))?;
            println!(
                "lens: reprojection rms {:.3} px on {} images, scale {:.4} um/px, distortion at the corner {:.3} %",
                file.fit.rms_px,
                file.fit.images_used.len(),
                file.um_per_px,
                file.fit.corner_distortion_pct
            );
            let used = file.fit.images_used.len();
            let sector = file.fit.found_by_sector.len();
            println!(
                "boards: {} found by findChessboardCorners, {sector} only by findChessboardCornersSB, {} images refused",
                used - sector,
                file.fit.refused.len()
            );
            Ok(ExitCode::SUCCESS)
        }
    }
}
