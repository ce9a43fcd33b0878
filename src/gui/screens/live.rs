//! The live station view: six face views with overlays and a magnifier, per-face readouts, the
//! cube's verdict, the controls, the carousel, box counters, the slot box's fill map and the run
//! histograms.

use super::{colour_image, image_options, verdict_colour, Outbox, UiCommand, View};
use crate::analysis::FaceMeasurement;
use crate::classify::{Criteria, Verdict};
use crate::frame::Preview;
use crate::station::{Command, Mode};
use egui::{Color32, Pos2, Rect, RichText, Sense, Stroke, Vec2};
use std::sync::Arc;

/// Textures of the face views, re-uploaded when a new preview arrives.
#[derive(Default)]
pub struct LiveState {
    textures: [Option<(Arc<Preview>, egui::TextureHandle)>; 6],
    magnifier: Option<egui::TextureHandle>,
    /// The unattended station's panel.
    pub unattended: super::unattended::UnattendedState,
}

pub fn live_ui(ui: &mut egui::Ui, v: &View, s: &mut LiveState, out: &mut Outbox) {
    upload_textures(ui.ctx(), v, s);
    // At most a third of the window: the six cameras, the readouts and the histograms keep the rest.
    let max_panel = (ui.available_width() / 3.0).max(300.0);
    egui::Panel::right("station_panel").default_size(380.0).max_size(max_panel).show(ui, |ui| {
        egui::ScrollArea::vertical().show(ui, |ui| {
            if !v.station_running {
                // Another process (a service, another window) runs the station: nothing here
                // would reach it but the stop and its acts, which have their panel above.
                elsewhere_ui(ui, v);
                return;
            }
            verdict_ui(ui, v);
            ui.separator();
            controls_ui(ui, v, out);
            ui.separator();
            super::unattended::unattended_ui(ui, v, &mut s.unattended, out);
            ui.separator();
            // The fill map and the boxes before the carousel's diagram: at 1600 × 1000 they stay
            // above the fold with both arms' panels open.
            fill_map_ui(ui, v);
            ui.separator();
            boxes_ui(ui, v);
            ui.separator();
            carousel_ui(ui, v);
        });
    });
    egui::CentralPanel::default_margins().show(ui, |ui| {
        egui::ScrollArea::vertical().show(ui, |ui| {
            overlay_toggles_ui(ui, v, out);
            let w = ((ui.available_width() - 16.0) / 3.0).max(120.0);
            let size = Vec2::new(w, w * 0.53);
            for row in 0..2 {
                ui.horizontal(|ui| {
                    for k in 0..3 {
                        face_view_ui(ui, v, s, row * 3 + k + 1, size);
                    }
                });
            }
            ui.add_space(6.0);
            readouts_ui(ui, v);
            ui.add_space(6.0);
            histograms_ui(ui, v);
        });
    });
}

fn upload_textures(ctx: &egui::Context, v: &View, s: &mut LiveState) {
    for c in 0..6 {
        let Some(p) = v.link.previews[c].clone() else { continue };
        let fresh = s.textures[c].as_ref().is_none_or(|(old, _)| !Arc::ptr_eq(old, &p));
        if fresh {
            let tex = ctx.load_texture(format!("camera{}", c + 1), colour_image(&p), image_options());
            s.textures[c] = Some((p, tex));
        }
    }
}

fn overlay_toggles_ui(ui: &mut egui::Ui, v: &View, out: &mut Outbox) {
    ui.horizontal_wrapped(|ui| {
        ui.label("Overlays:");
        let mut p = v.prefs.clone();
        let o = &mut p.overlays;
        ui.checkbox(&mut o.contour, "contour");
        ui.checkbox(&mut o.hough, "Hough lines");
        ui.checkbox(&mut o.edges, "fitted edges");
        ui.checkbox(&mut o.circle, "hole circle");
        ui.checkbox(&mut o.protrusions, "protrusions");
        ui.separator();
        ui.checkbox(&mut p.magnifier, "magnifier");
        ui.add(egui::Slider::new(&mut p.zoom, 1.0..=4.0).text("zoom"));
        if v.cfg.simulate {
            ui.checkbox(&mut p.show_truth, "show true values");
        }
        out.prefs(v.prefs, p);
    });
}

/// The band a value falls in against its cuts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Band {
    Within,
    Reinspect,
    Defect,
}

impl Band {
    pub fn colour(self, ui: &egui::Ui) -> Color32 {
        match self {
            Band::Within => ui.visuals().text_color(),
            Band::Reinspect => verdict_colour(Verdict::Reinspect),
            Band::Defect => verdict_colour(Verdict::Defective),
        }
    }
}

/// The band of a deviation against a reinspection and a defect cut.
fn band(deviation: f64, reinspect: f64, defect: f64) -> Band {
    if deviation > defect {
        Band::Defect
    } else if deviation > reinspect {
        Band::Reinspect
    } else {
        Band::Within
    }
}

pub fn hole_band(v_mm: f64, c: &Criteria) -> Band {
    band((v_mm - c.hole.nominal_mm).abs(), c.hole.reinspect_mm, c.hole.defect_mm)
}

/// Sizes have a reinspection cut only.
pub fn size_band(v_mm: f64, c: &Criteria) -> Band {
    band((v_mm - c.size.nominal_mm).abs(), c.size.reinspect_mm, f64::INFINITY)
}

pub fn bump_band(p: f64, c: &Criteria) -> Band {
    band(p, c.bump.reinspect, c.bump.defect)
}

fn face_view_ui(ui: &mut egui::Ui, v: &View, s: &mut LiveState, camera: usize, size: Vec2) {
    let (rect, resp) = ui.allocate_exact_size(size, Sense::hover());
    resp.widget_info(|| egui::WidgetInfo::labeled(egui::Role::Image, true, format!("camera {camera} view")));
    let painter = ui.painter_at(rect);
    painter.rect_filled(rect, 2.0, Color32::from_gray(16));
    // Only the analysis of the frame on screen is drawn (point 1 is analysed while the stage turns).
    let face = v.link.faces[camera - 1].clone().filter(|(_, _, cycle)| *cycle == v.link.frame_cycle[camera - 1]);
    let face = face.map(|(l, f, _)| (l, f));
    let measurement = face.as_ref().and_then(|(_, f)| f.result.as_ref().ok().cloned());
    let verdict = measurement.as_ref().map(|m| crate::gui::link::face_verdict(m, v.criteria));
    let Some((preview, tex)) = s.textures[camera - 1].as_ref().map(|(p, t)| (p.clone(), t.clone())) else {
        painter.text(
            rect.center(),
            egui::Align2::CENTER_CENTER,
            format!("camera {camera}: no frame yet"),
            egui::FontId::proportional(14.0),
            Color32::GRAY,
        );
        return;
    };
    let frame_size = [(preview.width * preview.step) as f32, (preview.height * preview.step) as f32];
    let region = crate::gui::view_region(frame_size[0], frame_size[1], rect.size(), v.prefs.zoom);
    let to_screen = crate::gui::paint_region(&painter, &tex, rect, frame_size, region);
    let scale = rect.width() / region[2].max(1.0);
    if let Some(m) = &measurement {
        draw_overlays(&painter, m, &v.prefs.overlays, &to_screen, scale);
    }
    let border = match (&face, verdict) {
        (_, Some(v)) => verdict_colour(v),
        (Some(_), None) => Color32::from_rgb(150, 80, 200),
        _ => Color32::DARK_GRAY,
    };
    painter.rect_stroke(rect, 2.0, Stroke::new(3.0, border), egui::StrokeKind::Inside);
    let caption = match &face {
        Some((label, f)) => format!("camera {camera} · face {} · platform {} · {label}", f.face, f.platform),
        None => format!("camera {camera} · analysing"),
    };
    painter.text(
        rect.min + Vec2::new(6.0, 4.0),
        egui::Align2::LEFT_TOP,
        caption,
        egui::FontId::proportional(13.0),
        Color32::WHITE,
    );
    if let Some((_, f)) = &face {
        if let Err(e) = &f.result {
            painter.text(
                rect.left_bottom() + Vec2::new(6.0, -6.0),
                egui::Align2::LEFT_BOTTOM,
                e,
                egui::FontId::proportional(12.0),
                Color32::from_rgb(230, 120, 240),
            );
        }
    }
    // Magnifier: the full-resolution region under the pointer.
    if v.prefs.magnifier {
        if let (Some(pos), Some(frame)) = (resp.hover_pos(), v.link.frames[camera - 1].clone()) {
            let half = 120usize;
            let fx = (region[0] + (pos.x - rect.min.x) / scale).max(0.0) as usize;
            let fy = (region[1] + (pos.y - rect.min.y) / scale).max(0.0) as usize;
            let crop = frame.crop_gray8(fx.saturating_sub(half), fy.saturating_sub(half), 2 * half, 2 * half);
            if crop.width > 0 && crop.height > 0 {
                // One texture, refilled while the pointer moves.
                let image = colour_image(&crop);
                let tex = match s.magnifier.as_mut() {
                    Some(t) => {
                        t.set(image, egui::TextureOptions::NEAREST);
                        t.clone()
                    }
                    None => ui.ctx().load_texture("magnifier", image, egui::TextureOptions::NEAREST),
                };
                let side = rect.height() * 0.6;
                let r = Rect::from_min_size(rect.right_top() + Vec2::new(-side - 4.0, 4.0), Vec2::splat(side));
                painter.image(tex.id(), r, Rect::from_min_max(Pos2::ZERO, Pos2::new(1.0, 1.0)), Color32::WHITE);
                painter.rect_stroke(r, 0.0, Stroke::new(1.5, Color32::YELLOW), egui::StrokeKind::Outside);
                s.magnifier = Some(tex);
            }
        }
    }
}

fn draw_overlays(
    painter: &egui::Painter,
    m: &FaceMeasurement,
    o: &crate::gui::Overlays,
    to_screen: &dyn Fn([f64; 2]) -> Pos2,
    scale: f32,
) {
    let ov = &m.overlay;
    let poly = |pts: Vec<Pos2>, c: Color32, closed: bool| {
        if pts.len() >= 2 {
            if closed {
                painter.add(egui::Shape::closed_line(pts, Stroke::new(1.2, c)));
            } else {
                painter.add(egui::Shape::line(pts, Stroke::new(1.2, c)));
            }
        }
    };
    if o.contour {
        let step = (ov.contour.len() / 2000).max(1);
        poly(
            ov.contour.iter().step_by(step).map(|p| to_screen([p[0] as f64, p[1] as f64])).collect(),
            Color32::from_rgb(0, 200, 255),
            true,
        );
        poly(
            ov.hole_contour.iter().map(|p| to_screen([p[0] as f64, p[1] as f64])).collect(),
            Color32::from_rgb(0, 200, 255),
            true,
        );
    }
    if o.hough {
        for s in &ov.hough_lines {
            painter.line_segment([to_screen(s.a), to_screen(s.b)], Stroke::new(1.0, Color32::from_rgb(255, 0, 200)));
        }
        if let Some(c) = &ov.hough_circle {
            painter.circle_stroke(
                to_screen(c.centre),
                c.r as f32 * scale,
                Stroke::new(1.0, Color32::from_rgb(255, 0, 200)),
            );
        }
    }
    if o.edges {
        for s in &ov.edge_lines {
            painter.line_segment([to_screen(s.a), to_screen(s.b)], Stroke::new(1.5, Color32::from_rgb(60, 255, 60)));
        }
    }
    if o.circle {
        if let Some(c) = &ov.hole_circle {
            painter.circle_stroke(
                to_screen(c.centre),
                c.r as f32 * scale,
                Stroke::new(1.5, Color32::from_rgb(255, 230, 0)),
            );
            let p = to_screen(c.centre);
            painter.line_segment([p - Vec2::new(5.0, 0.0), p + Vec2::new(5.0, 0.0)], Stroke::new(1.0, Color32::YELLOW));
            painter.line_segment([p - Vec2::new(0.0, 5.0), p + Vec2::new(0.0, 5.0)], Stroke::new(1.0, Color32::YELLOW));
        }
    }
    if o.protrusions {
        for r in &ov.protrusions {
            poly(r.iter().map(|p| to_screen(*p)).collect(), Color32::from_rgb(255, 60, 60), true);
        }
    }
}

fn value_cell(ui: &mut egui::Ui, v: Option<f64>, band: Band, raw: Option<f64>, truth: Option<f64>, digits: usize) {
    ui.vertical(|ui| {
        match v {
            Some(v) => ui.label(RichText::new(format!("{v:.digits$}")).monospace().color(band.colour(ui))),
            None => ui.label("—"),
        };
        if let Some(r) = raw {
            ui.label(RichText::new(format!("raw {r:.digits$}")).small().weak());
        }
        if let Some(t) = truth {
            ui.label(RichText::new(format!("true {t:.digits$}")).small().color(Color32::from_rgb(120, 170, 255)));
        }
    });
}

fn readouts_ui(ui: &mut egui::Ui, v: &View) {
    let c = v.criteria.clone();
    let truth_on = v.prefs.show_truth && v.cfg.simulate;
    egui::Grid::new("readouts").striped(true).min_col_width(70.0).show(ui, |ui| {
        for h in [
            "camera",
            "face",
            "cube",
            "x_hole mm",
            "y_hole mm",
            "size_x mm",
            "size_y mm",
            "P_bump",
            "hole Ø mm",
            "status",
        ] {
            ui.label(RichText::new(h).strong());
        }
        ui.end_row();
        for cam in 1..=6 {
            let Some((label, f, _)) = v.link.faces[cam - 1].clone() else { continue };
            ui.label(cam.to_string());
            ui.label(f.face.to_string());
            ui.label(label);
            let m = f.result.as_ref().ok();
            let raw = |i: usize| f.raw_mm.map(|r| r[i]);
            let tr = |i: usize| f.truth_mm.filter(|_| truth_on).map(|t| t[i]);
            // x_hole, y_hole against the hole cuts; size_x, size_y against the size cut.
            let quad = m.map(|m| [m.x_hole_mm, m.y_hole_mm, m.size_x_mm, m.size_y_mm]);
            for i in 0..4 {
                let v = quad.map(|q| q[i]);
                let band = v.map_or(Band::Within, |v| if i < 2 { hole_band(v, &c) } else { size_band(v, &c) });
                value_cell(ui, v, band, raw(i), tr(i), 4);
            }
            value_cell(ui, m.map(|m| m.p_bump), m.map_or(Band::Within, |m| bump_band(m.p_bump, &c)), None, None, 2);
            value_cell(ui, m.map(|m| m.hole_d_mm), Band::Within, None, tr(4), 3);
            match &f.result {
                Ok(_) => ui.label(f.status.clone()),
                Err(e) => ui.label(RichText::new(e).color(Color32::from_rgb(230, 120, 240))),
            };
            ui.end_row();
        }
    });
}

/// The station panel of a window that runs no station: who does, and the commands that reach it.
fn elsewhere_ui(ui: &mut egui::Ui, v: &View) {
    ui.label(RichText::new("No station runs in this window").size(20.0).weak());
    if let Some(owner) = v.read_only {
        ui.label(format!("The record is {owner}."));
    }
    let db = v.db_path.display();
    ui.label(format!("Trigger a cycle of the service: cubeqc trigger --db {db}"));
    ui.label(format!("Its state: cubeqc status --db {db}"));
    ui.label("The history, the reinspection queue and the audit trail of the record are in the screens above.");
}

fn verdict_ui(ui: &mut egui::Ui, v: &View) {
    match &v.link.last_cube {
        None => {
            ui.label(RichText::new("no cube classified yet").size(20.0).weak());
        }
        Some(cube) => {
            ui.label(RichText::new(&cube.label).size(18.0));
            ui.label(
                RichText::new(cube.result.verdict.as_str().to_uppercase())
                    .size(44.0)
                    .strong()
                    .color(verdict_colour(cube.result.verdict)),
            );
            let to = match cube.destination {
                crate::station::Destination::Slot(n) => format!("into slot {n}"),
                d => format!("into the {d} box"),
            };
            let why = cube.detour.map(|d| format!(" ({d})")).unwrap_or_default();
            ui.label(RichText::new(format!("{to}{why}")).size(16.0));
            match cube.result.category {
                Some(cat) => ui.label(RichText::new(format!("category {cat}, slot {cat}")).size(18.0)),
                None => ui.label("no category"),
            };
            if let (Some(t), true) = (cube.truth, v.prefs.show_truth) {
                ui.label(RichText::new(format!("truth: {t}")).color(Color32::from_rgb(120, 170, 255)));
            }
            for r in &cube.result.reasons {
                ui.label(RichText::new(&r.text).color(verdict_colour(r.verdict)));
            }
        }
    }
}

fn controls_ui(ui: &mut egui::Ui, v: &View, out: &mut Outbox) {
    if let Some(f) = v.link.fault.clone() {
        egui::Frame::new().fill(Color32::from_rgb(90, 20, 20)).inner_margin(8.0).show(ui, |ui| {
            ui.label(RichText::new(format!("{} fault", f.kind)).strong().color(Color32::WHITE));
            ui.label(RichText::new(&f.text).color(Color32::WHITE));
            if !f.state_known {
                ui.label(RichText::new("The stage position is unknown: acknowledging clears the carousel (every cube on it goes to reinspection).").color(Color32::from_rgb(255, 200, 120)));
            }
            if let Some((label, slot)) = v.link.held_question.clone() {
                ui.label(RichText::new(format!("The arm was handling {label}. Where is it?")).strong().color(Color32::WHITE));
                ui.horizontal(|ui| {
                    let mut answer = None;
                    if ui.button(format!("In slot {slot}")).clicked() {
                        answer = Some(crate::station::HeldCube::InSlot);
                    }
                    if ui.button("Elsewhere: taken out for reinspection").clicked() {
                        answer = Some(crate::station::HeldCube::Removed);
                    }
                    if let Some(a) = answer {
                        match v.session.refuse(crate::station::record::Role::Lead, "Answering the arm's question") {
                            Some(why) => out.push(UiCommand::Refused(why)),
                            None => out.station(Command::HeldCubeWas(a, v.session.actor.clone())),
                        }
                    }
                });
            } else if let Some(stop) = v.link.stop.clone().filter(|s| s.gate != crate::hardware::GateState::Clear) {
                // An emergency stop is left in acts of its own: reset (moves nothing), then recover.
                if let Some(head) = stop.headline() {
                    ui.label(RichText::new(head).strong().color(Color32::WHITE));
                }
                ui.horizontal(|ui| {
                    let latched = stop.gate == crate::hardware::GateState::Latched;
                    let role = crate::station::record::Role::Lead;
                    if ui.add_enabled(latched, egui::Button::new(RichText::new("Reset stop").size(16.0))).clicked() {
                        match v.session.refuse(role, "Resetting an emergency stop") {
                            Some(why) => out.push(UiCommand::Refused(why)),
                            None => out.station(Command::ResetStop { by: v.session.actor.clone(), unix: own_login() }),
                        }
                    }
                    let recover = egui::Button::new(RichText::new("Recover").size(16.0));
                    if ui.add_enabled(!latched, recover).on_hover_text(&stop.recovery).clicked() {
                        match v.session.refuse(role, "Recovering after an emergency stop") {
                            Some(why) => out.push(UiCommand::Refused(why)),
                            None => out.station(Command::Recover { by: v.session.actor.clone(), unix: own_login() }),
                        }
                    }
                });
            } else if ui.button(RichText::new("Acknowledge fault").size(16.0)).clicked() {
                out.station(Command::AcknowledgeFault);
            }
        });
    }
    let ready = v.link.ready();
    if v.link.automatic {
        // Automatic mode: the station cycles by itself; its state stands where TRIGGER stood.
        automatic_banner_ui(ui, v, out);
    } else {
        let trigger = egui::Button::new(RichText::new("TRIGGER").size(30.0).strong())
            .min_size(Vec2::new(ui.available_width(), 64.0));
        let resp = ui.add_enabled(ready, trigger);
        let space = ui.input(|i| i.key_pressed(egui::Key::Space)) && ui.ctx().memory(|m| m.focused().is_none());
        if (resp.clicked() || space) && ready {
            out.station(Command::Trigger { load: true });
        }
        match (v.link.not_ready_reason(), v.link.second_pass_next.clone()) {
            (Some(why), _) => {
                ui.label(RichText::new(format!("Trigger unavailable: {why}")).weak());
            }
            (None, Some(label)) => {
                ui.horizontal(|ui| {
                    let text = format!("Put cube {label} back on the load platform, then Trigger: its second look");
                    ui.label(RichText::new(text).strong().color(verdict_colour(Verdict::Reinspect)));
                    if ui.small_button("Cancel").clicked() {
                        out.station(Command::SecondPassNext { label: None });
                    }
                });
            }
            (None, None) => {
                ui.label(RichText::new("Load a cube, then Trigger (or press space)").weak());
            }
        }
    }
    if let Some(r) = &v.link.refused {
        ui.label(RichText::new(format!("refused: {r}")).color(verdict_colour(Verdict::Reinspect)));
    }
    ui.horizontal(|ui| {
        if v.link.mode == Mode::Paused {
            if ui.button("Resume").clicked() {
                out.station(Command::Resume);
            }
        } else if ui.add_enabled(ready, egui::Button::new("Pause")).clicked() {
            out.station(Command::Pause);
        }
        if ui
            .add_enabled(ready || v.link.mode == Mode::Paused, egui::Button::new("Home"))
            .on_hover_text("Take every cube off the carousel for reinspection")
            .clicked()
        {
            out.station(Command::Home);
        }
        if ui.add_enabled(!v.link.stopped, egui::Button::new("Stop run")).clicked() {
            out.station(Command::Stop);
        }
        if v.cfg.robot.enabled
            && ui
                .button("Replace box")
                .on_hover_text("An empty sorting box was put in: reset the slot counts")
                .clicked()
        {
            match v.session.refuse(crate::station::record::Role::Lead, "Replace box") {
                Some(why) => out.push(UiCommand::Refused(why)),
                None => out.station(Command::ReplaceBox { by: v.session.actor.clone() }),
            }
        }
    });
    if v.cfg.simulate {
        let mut p = v.prefs.clone();
        ui.checkbox(&mut p.auto_trigger, "simulation: trigger continuously");
        out.prefs(v.prefs, p);
        // A menu, not a row of buttons: the row set the panel's width and pushed the cameras out.
        ui.menu_button("Inject a simulated fault…", |ui| {
            let arm = v.cfg.robot.enabled.then_some(crate::station::hooks::ArmFault::ALL).into_iter().flatten();
            let all = crate::station::hooks::Injection::STATION
                .into_iter()
                .chain(arm.map(crate::station::hooks::Injection::Arm));
            for k in all {
                if ui.button(k.to_string()).on_hover_text("armed for the next cycle").clicked() {
                    out.station(Command::Inject(k));
                    ui.close();
                }
            }
        });
    }
}

/// Automatic mode's state where TRIGGER stands: what the station does and when the box is done.
fn automatic_banner_ui(ui: &mut egui::Ui, v: &View, out: &mut Outbox) {
    let green = verdict_colour(Verdict::Acceptable);
    egui::Frame::new().stroke(egui::Stroke::new(2.0, green)).inner_margin(8.0).corner_radius(4.0).show(ui, |ui| {
        ui.set_width(ui.available_width());
        ui.label(RichText::new("AUTOMATIC").size(30.0).strong().color(green));
        let state = match &v.link.input {
            Some(b) if b.counts.to_go == 0 => format!("input box {}: every position accounted for", b.id),
            Some(b) => format!("input box {}: {} picked, {} to go", b.id, b.counts.picked, b.counts.to_go),
            None => "the loading arm loads each cube".into(),
        };
        ui.label(RichText::new(state).size(16.0));
        let finish = match (&v.link.input, v.link.mean_cycle_ms()) {
            (Some(b), Some(ms)) if b.counts.to_go > 0 => format!(
                "about {:.0} min to finish at {:.1} s a cycle",
                super::unattended::minutes_to_finish(&b.counts, ms),
                ms / 1000.0
            ),
            _ => "time to finish: after the first cycles".into(),
        };
        ui.label(finish);
        if ui
            .button(RichText::new("Stop automatic").size(16.0))
            .on_hover_text("No more loading: the cubes on the carousel are finished first")
            .clicked()
        {
            out.station(Command::Automatic(false));
        }
    });
}

fn carousel_ui(ui: &mut egui::Ui, v: &View) {
    ui.label(RichText::new("Carousel").strong());
    let side = ui.available_width().min(300.0);
    let (rect, _) = ui.allocate_exact_size(Vec2::new(side, side * 0.8), Sense::hover());
    let p = ui.painter_at(rect);
    let c = rect.center();
    let r = rect.height() * 0.36;
    p.circle_stroke(c, r * 0.35, Stroke::new(1.0, Color32::GRAY));
    let names = ["load", "point 1", "point 2", "drop", "", "", "", ""];
    for (pos, name) in names.iter().enumerate() {
        // Position 0 at the left, the stage turns clockwise.
        let a = std::f32::consts::PI + pos as f32 * std::f32::consts::FRAC_PI_4;
        let q = c + Vec2::new(a.cos(), a.sin()) * r;
        p.line_segment([c + Vec2::new(a.cos(), a.sin()) * r * 0.35, q], Stroke::new(1.0, Color32::GRAY));
        let label = v.link.carousel.get(pos).cloned().flatten();
        let fill = if label.is_some() { Color32::from_rgb(220, 220, 210) } else { Color32::from_gray(40) };
        let b = Rect::from_center_size(q, Vec2::new(54.0, 24.0));
        p.rect_filled(b, 3.0, fill);
        if let Some(l) = label {
            let short = l.rsplit('-').next().unwrap_or(&l).to_string();
            p.text(q, egui::Align2::CENTER_CENTER, short, egui::FontId::monospace(11.0), Color32::BLACK);
        }
        if !name.is_empty() {
            p.text(
                q + Vec2::new(0.0, 20.0),
                egui::Align2::CENTER_CENTER,
                *name,
                egui::FontId::proportional(11.0),
                Color32::LIGHT_GRAY,
            );
        }
    }
    if v.cfg.robot.enabled {
        // The arm picks at 22.5° past point 2.
        let a = std::f32::consts::PI + 2.5 * std::f32::consts::FRAC_PI_4;
        let q = c + Vec2::new(a.cos(), a.sin()) * r * 1.32;
        let arm = if v.link.arm.is_some() { "xArm" } else { "xArm (not ready)" };
        p.text(q, egui::Align2::CENTER_CENTER, arm, egui::FontId::proportional(12.0), Color32::from_rgb(120, 170, 255));
    }
    let state = match &v.link.mode {
        Mode::Ready => "stage: ready".to_string(),
        Mode::Busy => "stage: cycle running".into(),
        Mode::Paused => "stage: paused".into(),
        Mode::Faulted { state_known, .. } => {
            format!("stage: stopped by a fault{}", if *state_known { "" } else { " (position unknown)" })
        }
        Mode::Stopped => "stage: run stopped".into(),
    };
    p.text(
        c,
        egui::Align2::CENTER_CENTER,
        format!("cycle {}", v.link.cycle),
        egui::FontId::proportional(12.0),
        Color32::WHITE,
    );
    ui.label(state);
}

fn boxes_ui(ui: &mut egui::Ui, v: &View) {
    ui.label(RichText::new("Boxes").strong());
    ui.horizontal(|ui| {
        // What the cubes are (their verdicts) and, in robot mode, how many the arm placed: both
        // from the run's counts in the database.
        let c = &v.link.counts;
        let mut tiles = vec![
            ("acceptable", c.acceptable, Verdict::Acceptable),
            ("reinspection", c.reinspect, Verdict::Reinspect),
            ("defective", c.defective, Verdict::Defective),
        ];
        if v.cfg.robot.enabled {
            tiles.push(("in slots", c.placed(), Verdict::Acceptable));
        }
        for (name, n, v) in tiles {
            ui.vertical(|ui| {
                ui.label(RichText::new(n.to_string()).size(30.0).strong().color(verdict_colour(v)));
                ui.label(name);
            });
            ui.add_space(12.0);
        }
    });
}

fn fill_map_ui(ui: &mut egui::Ui, v: &View) {
    let robot = v.cfg.robot.enabled;
    let counts = if robot { &v.link.slots_placed } else { &v.link.categories };
    let k = &v.criteria.categories;
    let (gx, gy) = k.groups_per_face();
    // The station refuses a box that cannot hold the categories; a draft that does not fit is drawn
    // as the box it would need.
    let layout = v.cfg.robot.slot_layout(k).unwrap_or(crate::station::geometry::SlotLayout::fitted(gx, gy));
    let what = if robot { "cubes placed by the arm" } else { "categories of acceptable cubes" };
    ui.label(
        RichText::new(format!(
            "{}-slot sorting box: {what} (3 axes × {gx} × {gy} categories in blocks of {} × {})",
            layout.categories(),
            layout.rows,
            layout.columns
        ))
        .strong(),
    );
    let cap = if robot { v.cfg.robot.slot_capacity } else { v.prefs.slot_capacity }.max(1);
    // 18 px cells for the paper's 4 × 4 blocks, smaller for larger blocks (numbers from 14 px).
    let cell = (72.0 / layout.rows.max(layout.columns).max(4) as f32).max(8.0);
    ui.horizontal(|ui| {
        for block in 0..3 {
            let size = Vec2::new(cell * layout.columns as f32 + 2.0, cell * layout.rows as f32 + 2.0);
            let (rect, _) = ui.allocate_exact_size(size, Sense::hover());
            let p = ui.painter_at(rect);
            for (row, col) in (0..layout.rows).flat_map(|r| (0..layout.columns).map(move |c| (r, c))) {
                let r = Rect::from_min_size(
                    rect.min + Vec2::new(col as f32 * cell, row as f32 * cell),
                    Vec2::splat(cell - 1.0),
                );
                let Some(cat) = layout.category_at(block, row, col) else {
                    p.rect_stroke(r, 1.0, egui::Stroke::new(1.0, Color32::from_gray(70)), egui::StrokeKind::Inside);
                    continue;
                };
                let n = counts.get(cat as usize - 1).copied().unwrap_or(0);
                let frac = (n as f32 / cap as f32).min(1.0);
                let fill = if frac >= 0.9 {
                    Color32::from_rgb(215, 60, 50)
                } else {
                    Color32::from_rgb((40.0 + 180.0 * frac) as u8, (60.0 + 140.0 * frac) as u8, 60)
                };
                p.rect_filled(r, 1.0, fill);
                if n > 0 && cell >= 14.0 {
                    p.text(
                        r.center(),
                        egui::Align2::CENTER_CENTER,
                        n.to_string(),
                        egui::FontId::monospace(9.0),
                        Color32::WHITE,
                    );
                }
            }
            ui.add_space(4.0);
        }
    });
    let warn = ((cap as f32) * 0.9).ceil() as u32;
    let nearly: Vec<String> = counts
        .iter()
        .enumerate()
        .filter(|(_, n)| **n >= warn)
        .map(|(i, n)| format!("slot {} ({n}/{cap})", i + 1))
        .collect();
    if !nearly.is_empty() {
        ui.label(
            RichText::new(format!("nearly full: {}", nearly.join(", "))).color(verdict_colour(Verdict::Defective)),
        );
    }
}

fn histograms_ui(ui: &mut egui::Ui, v: &View) {
    use egui_plot::{Bar, BarChart, Plot, VLine};
    let c = v.criteria.clone();
    let quantities = [
        ("x_hole mm", 0usize, c.hole.nominal_mm, [c.hole.reinspect_mm, c.hole.defect_mm]),
        ("y_hole mm", 1, c.hole.nominal_mm, [c.hole.reinspect_mm, c.hole.defect_mm]),
        ("size_x mm", 2, c.size.nominal_mm, [c.size.reinspect_mm, f64::NAN]),
        ("size_y mm", 3, c.size.nominal_mm, [c.size.reinspect_mm, f64::NAN]),
    ];
    ui.label(RichText::new(format!("This run: {} faces", v.link.hist.faces)).strong());
    let w = ((ui.available_width() - 24.0) / 4.0).max(120.0);
    ui.horizontal(|ui| {
        for (name, q, nominal, cuts) in quantities {
            let bin = crate::gui::link::HIST_BIN_MM[q];
            ui.vertical(|ui| {
                ui.label(name);
                let mut charts: Vec<BarChart> = Vec::new();
                for verdict in [Verdict::Acceptable, Verdict::Reinspect, Verdict::Defective] {
                    let bars: Vec<Bar> =
                        v.link.hist.bins(q, verdict).map(|(centre, n)| Bar::new(centre, n as f64).width(bin)).collect();
                    let mut chart = BarChart::new(verdict.as_str(), bars).color(verdict_colour(verdict));
                    let below: Vec<&BarChart> = charts.iter().collect();
                    if !below.is_empty() {
                        chart = chart.stack_on(&below);
                    }
                    charts.push(chart);
                }
                Plot::new(format!("hist_{q}")).width(w).height(110.0).allow_scroll(false).show(ui, |p| {
                    for ch in charts {
                        p.bar_chart(ch);
                    }
                    p.vline(VLine::new("nominal", nominal).color(Color32::GRAY));
                    for (k, cut) in cuts.iter().enumerate() {
                        if cut.is_finite() {
                            let col = if k == 0 {
                                verdict_colour(Verdict::Reinspect)
                            } else {
                                verdict_colour(Verdict::Defective)
                            };
                            p.vline(VLine::new("cut", nominal - cut).color(col));
                            p.vline(VLine::new("cut", nominal + cut).color(col));
                        }
                    }
                });
            });
        }
    });
}

/// The Unix login this window runs as (recorded beside the station user of a reset or recovery).
fn own_login() -> Option<String> {
    crate::station::local_socket::user_name(crate::station::local_socket::own_uid())
}
