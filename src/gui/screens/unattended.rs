//! The unattended station on the Live screen: Start / Stop automatic, the input box as a map of
//! its positions (picked, empty, failed, being picked, to go), the count left and the expected time
//! to finish, the loading arm's question after a stop, a new input box and blocked slots (leads).

use super::{verdict_colour, Outbox, View};
use crate::classify::Verdict;
use crate::station::input_box::{BoxShape, PositionState};
use crate::station::record::Role;
use crate::station::{Command, LoaderCube};
use egui::{Color32, RichText, Sense, Vec2};

/// What the panel keeps between frames: the new box's fields.
#[derive(Default)]
pub struct UnattendedState {
    pub new_box_id: String,
    pub new_box_shape: String,
    pub message: Option<String>,
}

/// The colour of a position's state.
pub fn position_colour(s: Option<PositionState>) -> Color32 {
    match s {
        None => Color32::from_rgb(70, 110, 170),
        Some(PositionState::Picking) => Color32::from_rgb(240, 220, 90),
        Some(PositionState::Picked) => Color32::from_gray(70),
        Some(PositionState::Empty) => Color32::from_gray(150),
        Some(PositionState::Failed) => verdict_colour(Verdict::Defective),
        Some(PositionState::Dropped) => Color32::from_rgb(200, 120, 40),
    }
}

/// Minutes to empty the box: the positions to go, at the share of them that gave a cube so far,
/// one cycle each.
pub fn minutes_to_finish(counts: &crate::station::input_box::BoxCounts, mean_cycle_ms: f64) -> f64 {
    let accounted = counts.picked + counts.empty + counts.failed + counts.dropped;
    let share = if accounted == 0 { 1.0 } else { counts.picked as f64 / accounted as f64 };
    counts.to_go as f64 * share * mean_cycle_ms / 60_000.0
}

pub fn unattended_ui(ui: &mut egui::Ui, v: &View, s: &mut UnattendedState, out: &mut Outbox) {
    if !v.cfg.loader.enabled {
        return;
    }
    ui.heading("Unattended");
    ui.horizontal(|ui| {
        if v.link.automatic {
            // Its state and its Stop stand above, where TRIGGER stands otherwise.
            ui.label(RichText::new("automatic").strong().color(verdict_colour(Verdict::Acceptable)));
        } else if ui
            .add_enabled(v.link.ready(), egui::Button::new(RichText::new("Start automatic").size(16.0)))
            .on_hover_text("The loading arm empties the input box; the station cycles by itself")
            .clicked()
        {
            out.station(Command::Automatic(true));
        }
    });
    if let Some(p) = v.link.loader_question {
        ui.label(RichText::new(format!("The loading arm was taking the cube at {p}. Where is it?")).strong());
        ui.horizontal(|ui| {
            let mut answer = None;
            if ui.button("Back in its position").clicked() {
                answer = Some(LoaderCube::BackInBox);
            }
            if ui.button("Taken out").clicked() {
                answer = Some(LoaderCube::Removed);
            }
            if let Some(a) = answer {
                match v.session.refuse(Role::Lead, "Answering the loading arm's question") {
                    Some(why) => s.message = Some(why),
                    None => out.station(Command::LoaderCubeWas(a, v.session.actor.clone())),
                }
            }
        });
    }
    if let Some(b) = &v.link.input {
        let c = b.counts;
        ui.label(format!(
            "input box {} ({}): {} picked, {} empty, {} failed, {} to go",
            b.id, b.shape, c.picked, c.empty, c.failed, c.to_go
        ));
        if let (Some(ms), true) = (v.link.mean_cycle_ms(), c.to_go > 0) {
            ui.label(format!("about {:.0} min to finish at {:.1} s a cycle", minutes_to_finish(&c, ms), ms / 1000.0));
        }
        box_map_ui(ui, b.shape, &b.states);
    }
    ui.collapsing("Replace input box", |ui| {
        ui.horizontal(|ui| {
            ui.label("name:");
            ui.add(egui::TextEdit::singleline(&mut s.new_box_id).desired_width(80.0));
            ui.label("COLSxROWSxLAYERS:");
            ui.add(egui::TextEdit::singleline(&mut s.new_box_shape).desired_width(80.0));
        });
        if ui.button("Replace input box").clicked() {
            let shape = s.new_box_shape.trim().parse::<BoxShape>();
            s.message = match (v.session.refuse(Role::Lead, "Replace input box"), shape) {
                (Some(why), _) => Some(why),
                (None, Err(e)) => Some(e),
                (None, Ok(_)) if s.new_box_id.trim().is_empty() => Some("give the new box a name".into()),
                (None, Ok(shape)) => {
                    let id = s.new_box_id.trim().to_string();
                    out.station(Command::ReplaceInputBox { id, shape, by: v.session.actor.clone() });
                    None
                }
            };
        }
    });
    if v.cfg.robot.box_capacity > 0 {
        ui.horizontal(|ui| {
            for verdict in [Verdict::Reinspect, Verdict::Defective] {
                if ui.button(format!("Emptied the {verdict} box")).clicked() {
                    match v.session.refuse(Role::Lead, "Emptying a box") {
                        Some(why) => s.message = Some(why),
                        None => out.station(Command::EmptyBox { verdict, by: v.session.actor.clone() }),
                    }
                }
            }
        });
    }
    for (slot, why) in &v.link.blocked_slots {
        ui.horizontal(|ui| {
            ui.label(RichText::new(format!("slot {slot} blocked: {why}")).color(verdict_colour(Verdict::Reinspect)));
            if ui.small_button("Clear slot").clicked() {
                match v.session.refuse(Role::Lead, "Clear slot") {
                    Some(why) => s.message = Some(why),
                    None => out.station(Command::ClearSlot { slot: *slot, by: v.session.actor.clone() }),
                }
            }
        });
    }
    if let Some(m) = &s.message {
        ui.label(m);
    }
}

/// The box seen from above, a grid per layer, each position coloured by its state.
fn box_map_ui(ui: &mut egui::Ui, shape: BoxShape, states: &[Option<PositionState>]) {
    let cell =
        (ui.available_width() / (shape.columns as f32 * shape.layers as f32 + shape.layers as f32)).clamp(4.0, 14.0);
    ui.horizontal(|ui| {
        for layer in 0..shape.layers {
            let size = Vec2::new(cell * shape.columns as f32, cell * shape.rows as f32);
            let (rect, _) = ui.allocate_exact_size(size, Sense::hover());
            let painter = ui.painter_at(rect);
            for p in shape.positions().filter(|p| p.layer == layer) {
                let i = shape.index(p).unwrap_or(0);
                let min = rect.min + Vec2::new(p.column as f32 * cell, p.row as f32 * cell);
                let r = egui::Rect::from_min_size(min, Vec2::splat(cell - 1.0));
                painter.rect_filled(r, 1.0, position_colour(states.get(i).copied().flatten()));
            }
            ui.add_space(cell);
        }
    });
    ui.horizontal(|ui| {
        for (s, name) in [
            (None, "to go"),
            (Some(PositionState::Picking), "picking"),
            (Some(PositionState::Picked), "picked"),
            (Some(PositionState::Empty), "empty"),
            (Some(PositionState::Failed), "failed"),
        ] {
            let (r, _) = ui.allocate_exact_size(Vec2::splat(10.0), Sense::hover());
            ui.painter().rect_filled(r, 1.0, position_colour(s));
            ui.label(name);
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::station::input_box::BoxCounts;

    #[test]
    fn the_time_to_finish_counts_only_the_positions_that_will_give_a_cube() {
        // 40 to go; 9 of the first 10 positions gave a cube: 36 cycles of 2 s = 1.2 min.
        let c = BoxCounts { picked: 9, empty: 1, failed: 0, dropped: 0, to_go: 40 };
        assert!((minutes_to_finish(&c, 2000.0) - 1.2).abs() < 1e-9);
        let fresh = BoxCounts { to_go: 96, ..Default::default() };
        assert!((minutes_to_finish(&fresh, 1000.0) - 1.6).abs() < 1e-9);
    }
}
