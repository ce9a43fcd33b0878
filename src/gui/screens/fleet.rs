//! The fleet's central database: every station's counts and the fleet's inventory.

use super::*;

/// The fleet: every station's counts, throughput and reject rate, and the inventory per category,
/// from the `fleet-view` thread's last look at the central database.
pub fn fleet_ui(ui: &mut egui::Ui, v: &View) {
    egui::CentralPanel::default_margins().show(ui, |ui| {
        ui.heading("Fleet");
        let Some(watch) = v.fleet else {
            ui.label("No central database is configured ([central] url in config/station.toml).");
            return;
        };
        let snap = watch.snapshot();
        if let Some(e) = &snap.error {
            ui.label(RichText::new(e).color(verdict_colour(Verdict::Defective)));
        }
        if snap.refreshed.is_none() {
            ui.label("reading the central database …");
            return;
        }
        egui::Grid::new("fleet_stations").striped(true).show(ui, |ui| {
            for h in [
                "station",
                "cubes",
                "acceptable",
                "reinspect",
                "defective",
                "reject rate",
                "cubes/h",
                "pending",
                "last seen",
                "last stop",
            ] {
                ui.label(RichText::new(h).strong());
            }
            ui.end_row();
            for s in &snap.stations {
                let rate = snap.throughput_per_h.iter().find(|(n, _)| *n == s.name).map(|(_, r)| format!("{r:.0}"));
                ui.label(&s.name);
                ui.label(s.cubes.to_string());
                ui.label(RichText::new(s.acceptable.to_string()).color(verdict_colour(Verdict::Acceptable)));
                ui.label(RichText::new(s.reinspect.to_string()).color(verdict_colour(Verdict::Reinspect)));
                ui.label(RichText::new(s.defective.to_string()).color(verdict_colour(Verdict::Defective)));
                ui.label(format!("{:.1} %", 100.0 * s.defective as f64 / s.cubes.max(1) as f64));
                ui.label(rate.unwrap_or_else(|| "–".into()));
                ui.label(s.pending.to_string());
                ui.label(&s.last_seen);
                ui.label(s.last_stop.as_deref().unwrap_or("–"));
                ui.end_row();
            }
        });
        let total: i64 = snap.stations.iter().map(|s| s.cubes).sum();
        ui.label(format!("fleet: {} stations, {total} cubes", snap.stations.len()));
        ui.separator();
        // One chart per criteria set: a category number means something only under its criteria.
        for (k, block) in snap.inventory.iter().enumerate() {
            ui.label(
                RichText::new(format!(
                    "Inventory per category under criteria {} ({} categories; sorted, acceptable): {} stations, {} cubes, {} awaiting review",
                    block.fingerprint,
                    block.categories(),
                    block.stations,
                    block.cubes,
                    block.awaiting_review
                ))
                .strong(),
            );
            let bars: Vec<egui_plot::Bar> = block
                .per_category
                .iter()
                .enumerate()
                .map(|(i, n)| egui_plot::Bar::new((i + 1) as f64, *n as f64).width(0.8).name(block.meaning(i + 1)))
                .collect();
            egui_plot::Plot::new(("fleet_inventory", k))
                .height(if snap.inventory.len() > 1 { 180.0 } else { 260.0 })
                .x_axis_label("category")
                .y_axis_label("cubes")
                .allow_drag(false)
                .allow_zoom(false)
                .show(ui, |p| p.bar_chart(egui_plot::BarChart::new("cubes", bars)));
        }
        if snap.inventory.is_empty() {
            ui.label("Inventory: no sorted cubes in the fleet yet.");
        }
    });
}
