//! Run history with CSV export.

use super::*;

#[derive(Default)]
pub struct HistoryState {
    pub runs: Vec<RunRow>,
    pub export_path: String,
    pub message: Option<String>,
    loaded: Option<Instant>,
}

pub fn history_ui(ui: &mut egui::Ui, s: &mut HistoryState, out: &mut Outbox) {
    if s.loaded.is_none_or(|t| t.elapsed() > Duration::from_secs(3)) {
        s.loaded = Some(Instant::now());
        out.ask(Query::Runs);
    }
    egui::CentralPanel::default_margins().show(ui, |ui| {
        ui.heading("Runs");
        ui.horizontal(|ui| {
            ui.label("export folder:");
            if s.export_path.is_empty() {
                s.export_path = "out".into();
            }
            ui.text_edit_singleline(&mut s.export_path);
        });
        if let Some(m) = &s.message {
            ui.label(m);
        }
        // A year brings a thousand runs: only the rows in view are laid out (and copied).
        let row_height = ui.spacing().interact_size.y;
        let total = s.runs.len();
        egui::ScrollArea::vertical().auto_shrink(false).show_rows(ui, row_height, total + 1, |ui, range| {
            let first = range.start.saturating_sub(1);
            let last = range.end.saturating_sub(1).min(total);
            let rows = s.runs[first..last].to_vec();
            runs_grid(ui, &rows, s, out);
        });
    });
}

/// The header and `rows` of the runs table.
fn runs_grid(ui: &mut egui::Ui, rows: &[RunRow], s: &mut HistoryState, out: &mut Outbox) {
    egui::Grid::new("runs").striped(true).min_row_height(ui.spacing().interact_size.y).show(ui, |ui| {
        for h in [
            "run",
            "started",
            "ended",
            "status",
            "mode",
            "cubes",
            "acceptable",
            "reinspect",
            "defective",
            "unaccounted",
            "",
        ] {
            ui.label(RichText::new(h).strong());
        }
        ui.end_row();
        for r in rows {
            ui.label(r.id.to_string());
            ui.label(&r.started_utc);
            ui.label(r.ended_utc.clone().unwrap_or_default());
            ui.label(r.status.as_str());
            ui.label(&r.mode);
            ui.label(r.counts.cubes.to_string());
            ui.label(RichText::new(r.counts.acceptable.to_string()).color(verdict_colour(Verdict::Acceptable)));
            ui.label(RichText::new(r.counts.reinspect.to_string()).color(verdict_colour(Verdict::Reinspect)));
            ui.label(RichText::new(r.counts.defective.to_string()).color(verdict_colour(Verdict::Defective)));
            ui.label(r.counts.unaccounted.to_string());
            ui.horizontal(|ui| {
                if ui.button("Export CSV…").clicked() {
                    let picked = rfd::FileDialog::new().set_file_name(format!("run-{}.csv", r.id)).save_file();
                    if let Some(path) = picked {
                        out.ask(Query::ExportRun { run: r.id, path });
                        s.message = Some(format!("exporting run {}…", r.id));
                    } else {
                        s.message = Some("no file chosen (without a file dialog use Export to folder)".into());
                    }
                }
                if ui.button("Export to folder").clicked() {
                    let path = PathBuf::from(&s.export_path).join(format!("run-{}.csv", r.id));
                    out.ask(Query::ExportRun { run: r.id, path });
                    s.message = Some(format!("exporting run {}…", r.id));
                }
            });
            ui.end_row();
        }
    });
}
