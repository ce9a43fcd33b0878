//! The audit trail (leads and admins) and whether its hash chain holds.

use super::*;

/// The audit trail as last read, with the verdict of its hash chain.
#[derive(Default)]
pub struct AuditState {
    pub rows: Vec<crate::station::access::AuditRow>,
    pub verdict: Option<Result<String, String>>,
    loading: Option<mpsc::Receiver<Result<Vec<crate::station::access::AuditRow>, String>>>,
    loaded: Option<Instant>,
}

/// The audit trail (leads and admins): its rows and whether its hash chain holds, read on the
/// `gui-audit-view` thread when the screen opens and on Refresh.
pub fn audit_ui(ui: &mut egui::Ui, v: &View, s: &mut AuditState) {
    egui::CentralPanel::default_margins().show(ui, |ui| {
        ui.heading("Audit trail");
        if let Some(why) = v.session.refuse(crate::station::record::Role::Lead, "The audit trail") {
            ui.label(why);
            return;
        }
        if let Some(rx) = &s.loading {
            if let Ok(r) = rx.try_recv() {
                match r {
                    Ok(rows) => {
                        s.verdict = Some(match crate::station::access::verify_chain(&rows) {
                            Ok((n, head)) => Ok(format!("intact: {n} rows, head {}", &head[..16])),
                            Err(b) => Err(b.to_string()),
                        });
                        s.rows = rows;
                    }
                    Err(e) => s.verdict = Some(Err(e)),
                }
                s.loading = None;
            }
        }
        let stale = s.loaded.is_none_or(|t| t.elapsed() > Duration::from_secs(5));
        if (ui.button("Refresh").clicked() || stale) && s.loading.is_none() {
            let (tx, rx) = mpsc::channel();
            let path = v.db_path.to_path_buf();
            let spawned = std::thread::Builder::new().name("gui-audit-view".into()).spawn(move || {
                let r = Database::open_read_only(&path).and_then(|db| db.audit_rows()).map_err(|e| e.to_string());
                let _ = tx.send(r); // the window may have closed meanwhile
            });
            if spawned.is_ok() {
                s.loading = Some(rx);
            }
            s.loaded = Some(Instant::now());
        }
        match &s.verdict {
            Some(Ok(t)) => {
                ui.label(RichText::new(format!("hash chain {t}")).color(egui::Color32::from_rgb(90, 170, 100)))
            }
            Some(Err(e)) => ui.label(RichText::new(e).strong().color(egui::Color32::from_rgb(220, 80, 60))),
            None => ui.label("reading…"),
        };
        egui::ScrollArea::vertical().show(ui, |ui| {
            egui::Grid::new("audit_rows").striped(true).show(ui, |ui| {
                for h in ["#", "time (UTC)", "user", "role", "action", "object", "before", "after"] {
                    ui.label(RichText::new(h).strong());
                }
                ui.end_row();
                for r in s.rows.iter().rev().take(500) {
                    for v in [&r.id.to_string(), &r.utc, &r.user, &r.role, &r.action, &r.object, &r.before, &r.after] {
                        ui.label(v.as_str());
                    }
                    ui.end_row();
                }
            });
        });
    });
}
