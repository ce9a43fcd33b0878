//! `plate print`: the chessboard plate for `lens fit`, at true scale.

use super::*;

#[derive(Debug, Subcommand)]
pub enum PlateCommand {
    /// Write the plate as SVG or PDF (by the extension of --out) at true scale, with its
    /// targets.csv values and a 50 mm ruler to check the printer's scale. Print at 100 %.
    Print {
        /// plate.svg or plate.pdf.
        #[arg(long)]
        out: PathBuf,
        /// Squares across.
        #[arg(long, default_value_t = 13)]
        cols: usize,
        /// Squares down.
        #[arg(long, default_value_t = 9)]
        rows: usize,
        /// The side of one square, mm (default: about two thirds of the simulated camera's field
        /// across 13 squares, what `calibrate acquire` renders).
        #[arg(long)]
        square_mm: Option<f64>,
    },
}

pub(super) fn run_plate(c: PlateCommand) -> anyhow::Result<ExitCode> {
    let PlateCommand::Print { out, cols, rows, square_mm } = c;
    let square_mm =
        square_mm.unwrap_or_else(|| crate::sim::plate::plate_for(&crate::sim::SimConfig::default().camera).2);
    if !(3..=40).contains(&cols) || !(3..=40).contains(&rows) {
        anyhow::bail!("--cols {cols} --rows {rows}: a plate has 3 to 40 squares each way");
    }
    if !(square_mm.is_finite() && (0.2..=50.0).contains(&square_mm)) {
        anyhow::bail!("--square-mm {square_mm}: a square is 0.2 to 50 mm");
    }
    let spec = crate::lens::plate::PlateSpec { cols, rows, square_mm };
    let page = spec.page();
    let bytes = match out.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).as_deref() {
        Some("svg") => page.svg().into_bytes(),
        Some("pdf") => page.pdf(),
        _ => anyhow::bail!("{}: the plate is written as .svg or .pdf", out.display()),
    };
    crate::config::write_atomic(&out, &bytes).map_err(|e| anyhow::anyhow!("{}: {e}", out.display()))?;
    let (ic, ir) = spec.inner_corners();
    println!(
        "plate: {} ({cols} x {rows} squares of {square_mm} mm, {ic} x {ir} inner corners, page {:.0} x {:.0} mm); \
         targets.csv lines: {}",
        out.display(),
        page.width_mm,
        page.height_mm,
        spec.targets_line("FILE")
    );
    Ok(ExitCode::SUCCESS)
}
