//! The operator application driven through egui_kittest on the simulated station: Trigger by its
//! label and by the space bar, the verdict and readouts of the new cube, the emergency stop reaching
//! the controller, and a decision recorded in the reinspection queue.

use cubeqc::gui::{AppOptions, CubeqcApp, Prefs};
use cubeqc::hardware::GateState;
use cubeqc::station::access::Actor;
use cubeqc::station::db::Database;
use cubeqc::station::record::Role;
use cubeqc::station::{CubeState, Decision, FaultKind, Mode, StationConfig};
use egui_kittest::kittest::Queryable;
use egui_kittest::Harness;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

fn app(dir: &Path, cubes: usize) -> (CubeqcApp, PathBuf) {
    std::env::set_current_dir(env!("CARGO_MANIFEST_DIR")).unwrap();
    let mut config = StationConfig::load(Path::new("config/station.toml")).unwrap();
    config.sim.speed = 4.0;
    config.storage.images = dir.join("images");
    let db = dir.join("gui.sqlite");
    let opts = AppOptions { config, config_path: "config/station.toml".into(), db: db.clone(), sim_cubes: Some(cubes) };
    (CubeqcApp::new(opts, Prefs::default(), None), db)
}

/// Steps the UI in real time until `done` holds.
fn wait(h: &mut Harness<'_, CubeqcApp>, what: &str, done: impl Fn(&CubeqcApp) -> bool) {
    let deadline = Instant::now() + Duration::from_secs(90);
    while !done(h.state()) {
        assert!(
            Instant::now() < deadline,
            "timed out waiting for {what}; session: {:?}, review: {:?}, log: {:?}",
            h.state().session.message,
            h.state().review.message,
            h.state().link.log
        );
        h.step();
        std::thread::sleep(Duration::from_millis(20));
    }
    h.step();
}

/// Adds a user from the command line's side and signs them in through the window's dialog.
fn sign_in(h: &mut Harness<'_, CubeqcApp>, db: &Path, name: &str, role: Role, password: &str) {
    let phc = cubeqc::station::access::hash_password(password).unwrap();
    Database::open(db).unwrap().add_user(&Actor::command_line(), name, role, &phc).unwrap();
    h.get_by_label("Sign in").click();
    wait(h, "the sign-in dialog", |a| a.session.dialog_open);
    for _ in 0..3 {
        h.step(); // a new window is sized on its first frames before it takes clicks
    }
    h.state_mut().session.name = name.into();
    h.state_mut().session.password = password.into();
    h.get_all_by_label("Sign in").last().unwrap().click();
    wait(h, "the session", |a| a.session.actor.role == role);
}

/// Sets a `[hole]` value of the criteria form's draft, as typing it would.
fn set_criteria(h: &mut Harness<'_, CubeqcApp>, key: &str, value: f64) {
    use cubeqc::config::{value_at_mut, Seg};
    let draft = h.state_mut().settings.criteria.draft.as_mut().expect("the form is open");
    *value_at_mut(draft, &[Seg::Key("hole".into()), Seg::Key(key.into())]).unwrap() = toml::Value::Float(value);
}

fn harness(app: CubeqcApp) -> Harness<'static, CubeqcApp> {
    Harness::builder().with_size([1600.0, 1000.0]).build_ui_state(|ui, app: &mut CubeqcApp| app.show(ui), app)
}

#[test]
fn trigger_shows_the_new_cube_and_space_triggers_too() {
    let dir = tempfile::tempdir().unwrap();
    let (app, _) = app(dir.path(), 6);
    assert!(app.start_error.is_none(), "{:?}", app.start_error);
    let mut h = harness(app);
    wait(&mut h, "the station to be ready", |a| a.link.ready());
    // Three cycles bring the first cube to point 2, where it is classified.
    for k in 1..=3u64 {
        if k == 2 {
            h.key_press(egui::Key::Space);
        } else {
            h.get_by_label("TRIGGER").click();
        }
        wait(&mut h, "the cycle", |a| a.link.cycle == k && a.link.ready());
    }
    let cube = h.state().link.last_cube.clone().expect("a classified cube");
    assert_eq!(cube.label, "1-00001");
    // Its verdict, large, and its readouts on screen.
    h.get_by_label(&cube.result.verdict.as_str().to_uppercase());
    h.get_all_by_label("1-00001").next().expect("the cube's label on screen");
    let (_, f, _) = h.state().link.faces[3].clone().expect("camera 4 analysed");
    let m = f.result.expect("camera 4 measured");
    h.get_by_label(&format!("{:.4}", m.x_hole_mm));
    h.get_by_label(&format!("{:.4}", m.size_y_mm));
    assert!(h.state().link.frames.iter().all(|f| f.is_some()), "all six cameras delivered");
    // The fill map follows the criteria's categories: the paper's 48, then 243 with two cuts per axis.
    h.get_by_label(
        "48-slot sorting box: categories of acceptable cubes (3 axes × 4 × 4 categories in blocks of 4 × 4)",
    );
    let c = &mut h.state_mut().criteria.categories;
    for k in [&mut c.x_face_u_cuts_mm, &mut c.x_face_v_cuts_mm, &mut c.y_face_u_cuts_mm, &mut c.y_face_v_cuts_mm] {
        *k = vec![2.90, 2.94];
    }
    h.step();
    h.get_by_label(
        "243-slot sorting box: categories of acceptable cubes (3 axes × 9 × 9 categories in blocks of 9 × 9)",
    );
    // The calibration in use as a heat map of its 6 × 8 × 4 configurations, by quantity and parameter.
    h.get_by_label("Calibration").click();
    h.step();
    h.step(); // the click asks for the screen; the next frame draws it
    h.get_by_label_contains("192 configurations; colour scale ±");
    h.get_by_label("Reproducibility over configurations");
    h.get_by_label("residual (µm)").click();
    h.step();
    assert_eq!(h.state().cal_view.metric, cubeqc::gui::screens::HeatMetric::Residual);
    h.get_by_label_contains("192 configurations; colour scale ±");
    // The control chart reads camera 1's measurements off the UI thread: three cycles are too few.
    wait(&mut h, "the control chart's data", |a| !a.cal_view.spc_values.is_empty());
    h.get_by_label_contains("measurements; the chart needs at least 5 (1 subgroup of 5)");
    // The focus readout: each camera's last edge width (the simulated lens: about 1–3 px) and
    // the best held.
    h.get_by_label("Focus");
    let widths: Vec<f64> = h
        .get_all_by_label_contains(" px")
        .filter_map(|n| {
            use egui_kittest::kittest::NodeT as _;
            let text = n.accesskit_node().label().or_else(|| n.value()).unwrap_or_default();
            text.strip_suffix(" px").and_then(|v| v.parse().ok())
        })
        .collect();
    assert!(!widths.is_empty() && widths.iter().all(|w| (0.5..4.0).contains(w)), "edge widths shown: {widths:?}");
    // The audit trail is for leads and admins.
    h.get_by_label("Audit trail").click();
    h.step();
    h.step();
    h.get_by_label("The audit trail needs a lead (or higher): sign in as one");
}

#[test]
fn emergency_stop_reaches_the_controller_and_review_records_a_decision() {
    let dir = tempfile::tempdir().unwrap();
    let (first_app, db) = app(dir.path(), 6);
    let mut h = harness(first_app);
    wait(&mut h, "the station to be ready", |a| a.link.ready());
    for k in 1..=2u64 {
        h.get_by_label("TRIGGER").click();
        wait(&mut h, "the cycle", |a| a.link.cycle == k && a.link.ready());
    }
    // The third cycle: as soon as its frames are in, the stage is about to turn (or turning).
    h.get_by_label("TRIGGER").click();
    wait(&mut h, "the third cycle's frames", |a| a.link.frame_cycle[0] == 3);
    h.get_by_label("EMERGENCY STOP").click();
    wait(&mut h, "the controller's emergency-stop fault", |a| {
        matches!(&a.link.mode, Mode::Faulted { kind: FaultKind::EmergencyStop, state_known: false, .. })
    });
    assert_eq!(h.state().link.cycle, 2, "the stopped cycle did not complete");
    h.get_by_label("Trigger unavailable: emergency stop: reset, then recover");
    h.get_by_label_contains("(emergency stop from the button): reset needed");
    // The operator at the keyboard may not reset it.
    h.get_by_label("Reset stop").click();
    wait(&mut h, "the refusal of the operator's reset", |a| {
        a.link.refused.as_deref() == Some("Resetting an emergency stop needs a lead (or higher): sign in as one")
    });
    // A lead, added from the command line's side, signs in through the dialog.
    let phc = cubeqc::station::access::hash_password("lead-one-pw").unwrap();
    Database::open(&db).unwrap().add_user(&Actor::command_line(), "lead1", Role::Lead, &phc).unwrap();
    let sign_in = |h: &mut Harness<'_, CubeqcApp>, password: &str| {
        h.get_by_label("Sign in").click();
        wait(h, "the sign-in dialog", |a| a.session.dialog_open);
        for _ in 0..3 {
            h.step(); // a new window is sized on its first frames before it takes clicks
        }
        assert_eq!(h.get_all_by_label("Sign in").count(), 2, "the top bar's button and the dialog's");
        h.state_mut().session.name = "lead1".into();
        h.state_mut().session.password = password.into();
        h.get_all_by_label("Sign in").last().unwrap().click();
    };
    sign_in(&mut h, "wrong");
    wait(&mut h, "the refusal of a wrong password", |a| {
        a.session.message.as_deref() == Some("unknown user or wrong password")
    });
    h.state_mut().session.password = "lead-one-pw".into();
    h.get_all_by_label("Sign in").last().unwrap().click();
    wait(&mut h, "the lead's session", |a| a.session.actor.role == Role::Lead);
    // Reset releases the stop and moves nothing: the carousel keeps its cubes until Recover.
    h.get_by_label("Reset stop").click();
    wait(&mut h, "the reset", |a| a.link.stop.as_ref().is_some_and(|s| s.gate == GateState::ResetPending));
    h.get_by_label_contains("stopped — reset; press Recover to move: the stage homes to its index");
    assert_eq!(h.state().link.counts.flagged, 0, "the reset cleared nothing");
    // Recover homes the stage: the three cubes on the carousel go to reinspection.
    h.get_by_label("Recover").click();
    wait(&mut h, "the station to be ready again", |a| a.link.ready() && a.link.counts.flagged == 3);
    h.get_by_label("Sign out").click();
    wait(&mut h, "the operator again", |a| a.session.actor.role == Role::Operator);

    h.get_by_label("Reinspection queue").click();
    wait(&mut h, "the queue", |a| a.review.rows.len() == 3);
    let first = h.state().review.rows[0].label.clone();
    h.get_by_label_contains(&first).click();
    wait(&mut h, "the stored faces", |a| a.review.selected.as_deref() == Some(first.as_str()));
    // The operator at the keyboard may not accept a reinspection cube.
    h.get_by_label("Accept").click();
    wait(&mut h, "the refusal", |a| a.review.message.is_some());
    assert_eq!(h.state().review.message.as_deref(), Some("Accept needs a lead (or higher): sign in as one"));
    assert!(Database::open_read_only(&db).unwrap().decisions(&first).unwrap().is_empty());
    sign_in(&mut h, "lead-one-pw");
    wait(&mut h, "the lead's session", |a| a.session.actor.role == Role::Lead);
    h.get_by_label("lead1 (lead)");
    h.get_by_label("Accept").click();
    wait(&mut h, "the decision", |a| a.review.message.as_deref().is_some_and(|m| m.contains("recorded by lead1")));
    let d = Database::open_read_only(&db).unwrap();
    let decisions = d.decisions(&first).unwrap();
    assert_eq!(decisions.len(), 1, "{decisions:?}");
    assert_eq!((decisions[0].1.as_str(), decisions[0].2), ("lead1", Decision::Accept));
    // The trail: the user added, a refused and a good sign-in, the decision, chained.
    let trail = d.audit_rows().unwrap();
    let actions: Vec<(&str, &str)> = trail.iter().map(|r| (r.action.as_str(), r.user.as_str())).collect();
    assert_eq!(
        actions[1..],
        [
            ("sign in refused", "lead1"),
            ("sign in", "lead1"),
            ("emergency stop reset", "lead1"),
            ("emergency stop recovered", "lead1"),
            ("sign out", "lead1"),
            ("sign in", "lead1"),
            ("decision", "lead1")
        ],
        "{actions:?}"
    );
    assert_eq!(actions[0].0, "user added");
    assert_eq!(trail[7].object, first);
    assert!(cubeqc::station::access::verify_chain(&trail).is_ok());
    // The audit screen shows it to the lead.
    h.get_by_label("Audit trail").click();
    wait(&mut h, "the audit view", |a| a.audit.rows.len() == 8);
    h.get_by_label_contains("hash chain intact: 8 rows");
    let c = d.cubes(None).unwrap().into_iter().find(|c| c.label == first).unwrap();
    assert_eq!(c.state, CubeState::Flagged, "the original result is kept");
    let faults = d.faults(1).unwrap();
    assert!(faults.iter().any(|(cycle, kind, _)| (*cycle, *kind) == (3, FaultKind::EmergencyStop)), "{faults:?}");

    // Re-measure: the lead sends the second cube to a second look, and it is put back on the
    // station; the next trigger loads it, and two more bring it to point 2, where it is measured as
    // a second pass under a new label that the queue row links to.
    h.get_by_label("Reinspection queue").click();
    h.step();
    h.step();
    let second = h.state().review.rows.iter().map(|r| r.label.clone()).find(|l| *l != first).unwrap();
    h.get_by_label_contains(&second).click();
    wait(&mut h, "the second cube", |a| a.review.faces_of.as_deref() == Some(second.as_str()));
    h.get_by_label("Re-measure").click();
    wait(&mut h, "the second-pass queue", |a| a.review.second_looks.iter().any(|l| l.measured_utc.is_none()));
    h.get_by_label("Load on the station").click();
    wait(&mut h, "the station armed", |a| a.link.second_pass_next.as_deref() == Some(second.as_str()));
    h.get_by_label("Live").click();
    h.step();
    h.step();
    h.get_by_label(&format!("Put cube {second} back on the load platform, then Trigger: its second look"));
    let cycle = h.state().link.cycle;
    for k in 1..=3u64 {
        h.get_by_label("TRIGGER").click();
        wait(&mut h, "the cycle", |a| a.link.cycle == cycle + k && a.link.ready());
    }
    assert!(h.state().link.second_pass_next.is_none(), "armed for one load only");
    let looks = d.remeasurements(&second).unwrap();
    assert_eq!(looks.len(), 1, "{looks:?}");
    let new_label = looks[0].measured_as.clone().expect("measured on the station");
    assert_eq!(looks[0].queued_by, "lead1");
    assert!(
        matches!(looks[0].verdict, Some(cubeqc::classify::Verdict::Acceptable | cubeqc::classify::Verdict::Defective)),
        "{looks:?}"
    );
    let cubes = d.cubes(None).unwrap();
    let old = cubes.iter().find(|c| c.label == second).unwrap();
    let new = cubes.iter().find(|c| c.label == new_label).unwrap();
    assert_eq!(old.state, CubeState::Flagged, "the first result is kept");
    assert!(new.tag.is_some() && new.tag == old.tag, "the same physical cube: {:?} {:?}", new.tag, old.tag);
    assert_eq!(new.verdict, looks[0].verdict);

    // A second window on the database in use opens it read-only, says so and runs no station.
    let (second, _) = app(dir.path(), 1);
    let owner = second.read_only.clone().expect("read-only");
    assert!(owner.contains(&format!("pid {}", std::process::id())), "{owner}");
    assert!(second.station.is_none());
    let mut h2 = harness(second);
    h2.step();
    h2.get_by_label_contains("READ-ONLY: in use by pid");
    h2.get_by_label("No station runs in this window");
    assert!(h2.query_by_label("TRIGGER").is_none());
}

#[test]
fn the_criteria_form_checks_on_the_spot_and_an_admin_saves_it_audited() {
    let dir = tempfile::tempdir().unwrap();
    let (mut app, db) = app(dir.path(), 1);
    let criteria = dir.path().join("criteria.toml");
    std::fs::copy("config/criteria.toml", &criteria).unwrap();
    app.cfg.analysis.criteria = criteria.clone();
    let mut h = harness(app);
    wait(&mut h, "the station to be ready", |a| a.link.ready());
    h.get_by_label("Settings").click();
    h.step();
    h.step();
    h.get_by_label("Edit criteria").click();
    h.step();
    h.get_by_label("Changing the criteria needs an admin (or higher): sign in as one");
    assert!(h.state().settings.criteria.draft.is_none());

    sign_in(&mut h, &db, "admin1", Role::Admin, "admin-one-pw");
    h.get_by_label("Edit criteria").click();
    h.step();
    assert!(h.state().settings.criteria.draft.is_some());
    h.step();
    // Every key of the file is a field, the category cuts' elements too.
    h.get_by_label("x_face_v_cuts_mm[0]");
    // A value the loader would refuse: refused on the spot with the loader's message.
    set_criteria(&mut h, "reinspect_mm", 0.3);
    h.step();
    h.step();
    let expected = format!("{}: hole.reinspect_mm = 0.3: must not exceed hole.defect_mm", criteria.display());
    h.get_by_label(&expected);
    let before = std::fs::read_to_string(&criteria).unwrap();
    h.get_by_label("Save criteria").click();
    h.step();
    assert_eq!(std::fs::read_to_string(&criteria).unwrap(), before, "nothing saved");
    // A valid change: its diff, saved atomically, the window's criteria updated, the change audited.
    set_criteria(&mut h, "reinspect_mm", 0.18);
    h.step();
    h.step();
    h.get_by_label("hole.reinspect_mm: 0.19 → 0.18");
    h.get_by_label("Save criteria").click();
    wait(&mut h, "the save", |a| a.settings.criteria.message.as_deref().is_some_and(|m| m.starts_with("saved to ")));
    let saved = cubeqc::classify::Criteria::load(&criteria).unwrap();
    assert_eq!(saved.hole.reinspect_mm, 0.18);
    assert_eq!(h.state().criteria.hole.reinspect_mm, 0.18);
    let trail = Database::open_read_only(&db).unwrap().audit_rows().unwrap();
    let last = trail.last().unwrap();
    assert_eq!((last.action.as_str(), last.user.as_str(), last.role.as_str()), ("settings changed", "admin1", "admin"));
    assert!(last.before.contains("reinspect_mm = 0.19") && last.after.contains("reinspect_mm = 0.18"), "{last:?}");
    let text = std::fs::read_to_string(&criteria).unwrap();
    let shipped = std::fs::read_to_string("config/criteria.toml").unwrap();
    assert_eq!(text.matches('#').count(), shipped.matches('#').count(), "the file's comments are kept: {text}");
    // The running station reads the criteria again: from the next cube on it classifies with them.
    wait(&mut h, "the station's reload", |a| a.link.reloaded.is_some());
    let (applied, restart) = h.state().link.reloaded.clone().unwrap();
    assert_eq!(
        (applied, restart),
        (vec!["analysis.criteria".to_string()], vec![]),
        "the window's criteria file, read again"
    );
}

#[test]
fn the_station_form_refuses_what_the_loader_refuses_and_a_save_reloads_the_running_station() {
    use cubeqc::config::{value_at_mut, Seg};
    let dir = tempfile::tempdir().unwrap();
    let (mut app, db) = app(dir.path(), 1);
    let station = dir.path().join("station.toml");
    std::fs::copy("config/station.toml", &station).unwrap();
    app.config_path = station.clone();
    let mut h = harness(app);
    wait(&mut h, "the station to be ready", |a| a.link.ready());
    h.get_by_label("Settings").click();
    h.step();
    h.step();
    // Everyone reads the configuration; only an admin edits it.
    h.get_by_label("valve");
    h.get_by_label("Edit station configuration").click();
    h.step();
    h.get_by_label("Changing the station configuration needs an admin (or higher): sign in as one");
    assert!(h.state().settings.station.draft.is_none());
    sign_in(&mut h, &db, "admin1", Role::Admin, "admin-one-pw");
    h.get_by_label("Edit station configuration").click();
    h.step();
    let key = |section: &str, name: &str| [Seg::Key(section.into()), Seg::Key(name.into())];
    let set = |h: &mut Harness<'_, CubeqcApp>, k: [Seg; 2], v: toml::Value| {
        let draft = h.state_mut().settings.station.draft.as_mut().expect("the form is open");
        *value_at_mut(draft, &k).unwrap() = v;
        h.step();
        h.step();
    };
    // A value the loader refuses: refused on the spot with the loader's message, nothing saved.
    set(&mut h, key("valve", "acceptable_deg"), toml::Value::Integer(200));
    h.get_by_label(&format!("{}: valve.acceptable_deg = 200: servo angles are 0–180°", station.display()));
    let before = std::fs::read_to_string(&station).unwrap();
    h.get_by_label("Save station configuration").click();
    h.step();
    assert_eq!(std::fs::read_to_string(&station).unwrap(), before, "nothing saved");
    // One key the station takes on while it runs, one that waits for a restart.
    set(&mut h, key("valve", "acceptable_deg"), toml::Value::Integer(35));
    set(&mut h, key("sim", "speed"), toml::Value::Float(2.0));
    // A calibration file that does not exist: the form's checks pass, the save loads the analysis
    // files first and refuses.
    let missing = dir.path().join("missing-calibration.toml");
    set(&mut h, key("analysis", "calibration"), toml::Value::String(missing.display().to_string()));
    h.get_by_label("Save station configuration").click();
    wait(&mut h, "the refusal", |a| a.settings.station.message.is_some());
    let m = h.state().settings.station.message.clone().unwrap();
    assert!(m.starts_with("not saved: ") && m.contains("missing-calibration.toml"), "{m}");
    assert_eq!(std::fs::read_to_string(&station).unwrap(), before, "nothing saved");
    let calibration = h.state().cfg.analysis.calibration.display().to_string();
    set(&mut h, key("analysis", "calibration"), toml::Value::String(calibration));
    h.get_by_label("valve.acceptable_deg: 30 → 35");
    h.get_by_label("sim.speed: 4.0 → 2.0");
    h.get_by_label("a restart takes on: sim.speed");
    h.state_mut().settings.station.message = None; // the refusal above, read
    h.get_by_label("Save station configuration").click();
    wait(&mut h, "the save", |a| a.settings.station.message.is_some());
    let m = h.state().settings.station.message.clone().unwrap();
    assert!(m.starts_with("saved to "), "{m}");
    let saved = StationConfig::load(&station).unwrap();
    assert_eq!((saved.valve.acceptable_deg, saved.sim.speed), (35, 2.0));
    let text = std::fs::read_to_string(&station).unwrap();
    assert_eq!(text.lines().zip(before.lines()).filter(|(a, b)| a != b).count(), 2, "two lines rewritten: {text}");
    assert_eq!(text.matches('#').count(), before.matches('#').count(), "the comments are kept");
    wait(&mut h, "the station's reload", |a| a.link.reloaded.is_some());
    let (applied, restart) = h.state().link.reloaded.clone().unwrap();
    assert_eq!((applied, restart), (vec!["valve.acceptable_deg".to_string()], vec!["sim.speed".to_string()]));
    assert_eq!(
        (h.state().cfg.valve.acceptable_deg, h.state().cfg.sim.speed),
        (35, 4.0),
        "the window runs what the station runs"
    );
    h.get_by_label("saved, taken on at the next start: sim.speed");
    assert!(h.state().link.log.iter().any(|l| l.starts_with("configuration reloaded")), "{:?}", h.state().link.log);
    let trail = Database::open_read_only(&db).unwrap().audit_rows().unwrap();
    let last = trail.last().unwrap();
    assert_eq!(
        (last.action.as_str(), last.user.as_str(), last.object.as_str()),
        ("settings changed", "admin1", station.to_str().unwrap())
    );
    assert_eq!(
        (last.before.as_str(), last.after.as_str()),
        ("valve.acceptable_deg = 30; sim.speed = 4.0", "valve.acceptable_deg = 35; sim.speed = 2.0")
    );
}

/// The unattended station in the window: Start automatic runs the loading arm without any trigger,
/// the input box's map and counts follow the record, Stop automatic finishes the carousel and
/// leaves the rest of the box to go; an operator may not put in a new box.
#[test]
fn start_automatic_empties_the_box_without_a_trigger_and_stop_automatic_finishes_the_carousel() {
    let dir = tempfile::tempdir().unwrap();
    std::env::set_current_dir(env!("CARGO_MANIFEST_DIR")).unwrap();
    let mut config = StationConfig::load(Path::new("config/station.toml")).unwrap();
    config.sim.speed = 8.0;
    config.storage.images = dir.path().join("images");
    config.robot.enabled = true;
    config.loader.enabled = true;
    config.loader.set_shape("8x5x1".parse().unwrap());
    let db = dir.path().join("auto.sqlite");
    let opts = AppOptions { config, config_path: "config/station.toml".into(), db: db.clone(), sim_cubes: None };
    let mut h = harness(CubeqcApp::new(opts, Prefs::default(), None));
    wait(&mut h, "the station", |a| a.link.ready() && a.link.input.is_some());
    assert_eq!(h.state().link.input.as_ref().unwrap().counts.to_go, 40);
    h.get_by_label("Start automatic").click();
    wait(&mut h, "automatic mode", |a| a.link.automatic);
    wait(&mut h, "the first cube from the box", |a| a.link.input.as_ref().is_some_and(|b| b.counts.picked >= 1));
    let b = h.state().link.input.clone().unwrap();
    let picked = b.states.iter().filter(|s| **s == Some(cubeqc::station::input_box::PositionState::Picked)).count();
    assert_eq!(picked, b.counts.picked, "the map shows what the counts say");
    // While automatic mode runs, its state stands where TRIGGER stood, and at 1600 × 1000 with
    // both arms on the six cameras share the window beside the panel: each view at least 300 px
    // wide (a third of the 1600 px less a panel of at most a third) and wholly in the window.
    h.step();
    assert!(h.query_by_label("TRIGGER").is_none(), "no TRIGGER in automatic mode");
    h.get_by_label("AUTOMATIC");
    h.get_by_label_contains(&format!("input box {}: ", b.id));
    for camera in 1..=6 {
        let r = h.get_by_label(&format!("camera {camera} view")).rect();
        assert!(r.width() >= 300.0 && r.right() <= 1600.0, "camera {camera}: {r:?}");
    }
    h.get_by_label("Stop automatic").click();
    wait(&mut h, "automatic mode off", |a| !a.link.automatic);
    wait(&mut h, "the carousel finished", |a| a.link.carousel.iter().all(|c| c.is_none()));
    let left = h.state().link.input.as_ref().unwrap().counts.to_go;
    assert!(left > 0 && left < 40, "{left} to go; log: {:#?}", h.state().link.log);
    // Replace input box is a lead's: the operator is told so.
    h.get_by_label("Replace input box").click();
    h.step();
    h.state_mut().live.unattended.new_box_id = "B2".into();
    h.state_mut().live.unattended.new_box_shape = "8x6x2".into();
    h.get_all_by_label("Replace input box").last().unwrap().click();
    h.step();
    let m = h.state().live.unattended.message.clone().unwrap_or_default();
    assert!(m.contains("lead"), "{m}");
    drop(h);
    let d = Database::open_read_only(&db).unwrap();
    assert!(d.cubes(None).unwrap().iter().all(|c| c.state == CubeState::Sorted));
}

#[test]
fn the_calibration_screen_shows_each_cameras_lens_with_its_fit_and_distortion_map() {
    let dir = tempfile::tempdir().unwrap();
    // A lens file as `cubeqc lens fit` writes it, with the figures written by hand.
    let lens = cubeqc::lens::LensFile {
        lens: cubeqc::lens::LensModel {
            centre_px: [1640.0, 1210.0],
            radius_px: 2040.0,
            k1: -0.0040,
            k2: -0.0005,
            p1: 0.0,
            p2: 0.0,
        },
        um_per_px: 15.0021,
        frame: cubeqc::lens::FrameSize { width_px: 3264, height_px: 2448 },
        fit: cubeqc::lens::FitReport {
            fitted_utc: "2026-12-01T08:00:00Z".into(),
            rms_px: 0.031,
            worst_px: 0.09,
            worst_image: "plate-03.png".into(),
            corners: 768,
            corner_distortion_pct: -0.45,
            images_used: (1..=8).map(|k| format!("plate-{k:02}.png")).collect(),
            found_by_sector: vec![],
            refused: vec![],
        },
    };
    let path = dir.path().join("lens-cam2.toml");
    std::fs::write(&path, lens.to_toml()).unwrap();
    let (mut app, _) = app(dir.path(), 2);
    let mut files = vec![PathBuf::new(); 6];
    files[1] = path.clone();
    app.cfg.analysis.lenses = files.clone();
    app.lenses = cubeqc::gui::screens::load_lenses(&app.cfg.analysis);
    let mut h = harness(app);
    h.get_by_label("Calibration").click();
    h.step();
    h.step();
    h.get_by_label("Lenses");
    h.get_by_label(&path.display().to_string());
    h.get_by_label_contains("2026-12-01T08:00:00Z (");
    h.get_by_label("0.031 px rms, worst 0.090 px (8 images)");
    h.get_by_label("-0.450 %");
    h.get_by_label("15.0021 µm/px");
    assert_eq!(h.state().cal_view.lens_maps_drawn(), 1, "camera 2's distortion map");
    // A lens file that does not load is named with its reason.
    std::fs::write(&path, "um_per_px = 400\n").unwrap();
    let analysis = h.state().cfg.analysis.clone();
    h.state_mut().lenses = cubeqc::gui::screens::load_lenses(&analysis);
    h.step();
    // The file's name, and the error that names it again.
    assert_eq!(h.get_all_by_label_contains("lens-cam2.toml").count(), 2);
    assert!(matches!(&h.state().lenses[0].2, Err(e) if e.contains("lens-cam2.toml")));
}

/// A `cubeqc service` on the simulated valve station, stopped with SIGTERM when the test ends
/// (however it ends).
struct Service(std::process::Child, PathBuf);

impl Drop for Service {
    fn drop(&mut self) {
        let _ = std::process::Command::new("kill").args(["-TERM", &self.0.id().to_string()]).status();
        let _ = self.0.wait();
    }
}

impl Service {
    fn said(&self) -> String {
        std::fs::read_to_string(&self.1).unwrap_or_default()
    }
}

#[test]
fn a_window_viewing_a_service_shows_its_stop_and_resets_and_recovers_it_as_the_signed_in_lead() {
    use cubeqc::station::stop_socket::Act;
    let dir = tempfile::tempdir().unwrap();
    std::env::set_current_dir(env!("CARGO_MANIFEST_DIR")).unwrap();
    let mut doc: toml_edit::DocumentMut = std::fs::read_to_string("config/station.toml").unwrap().parse().unwrap();
    doc["sim"]["speed"] = toml_edit::value(4.0);
    let cfg = dir.path().join("service.toml");
    std::fs::write(&cfg, doc.to_string()).unwrap();
    let db = dir.path().join("svc.sqlite");
    let log = dir.path().join("service.log");
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_cubeqc"))
        .args(["service", "--sim", "--config"])
        .arg(&cfg)
        .arg("--db")
        .arg(&db)
        .arg("--images")
        .arg(dir.path().join("images"))
        .stdout(std::fs::File::create(&log).unwrap())
        .stderr(std::process::Stdio::inherit())
        .spawn()
        .unwrap();
    let service = Service(child, log);
    let deadline = Instant::now() + Duration::from_secs(120);
    while cubeqc::station::lease::Lease::holder(&db).is_none() {
        assert!(Instant::now() < deadline, "the service never took the record: {}", service.said());
        std::thread::sleep(Duration::from_millis(50));
    }

    // The window on the service's record views the service: no station of its own.
    let mut config = StationConfig::load(Path::new(&cfg)).unwrap();
    config.storage.images = dir.path().join("window-images");
    let opts = AppOptions { config, config_path: cfg.clone(), db: db.clone(), sim_cubes: Some(1) };
    let app = CubeqcApp::new(opts, Prefs::default(), None);
    assert!(app.station.is_none() && app.read_only.is_some());
    let mut h = harness(app);
    let gate = |a: &CubeqcApp| a.service.as_ref().and_then(|v| v.state.gate);
    wait(&mut h, "the service's state", |a| gate(a) == Some(GateState::Clear));
    h.get_by_label("station service");
    h.get_by_label("stop: none");
    // Nothing of a station of its own: no TRIGGER, but the commands that reach the service.
    h.get_by_label("No station runs in this window");
    assert!(h.query_by_label("TRIGGER").is_none() && h.query_by_label("Stop run").is_none());
    h.get_by_label(&format!("Trigger a cycle of the service: cubeqc trigger --db {}", db.display()));

    // EMERGENCY STOP goes to the service; the window shows the latch in `cubeqc status`'s words.
    h.get_by_label("EMERGENCY STOP").click();
    wait(&mut h, "the latch", |a| gate(a) == Some(GateState::Latched));
    h.get_by_label_contains("stop: latched since ");
    let motion = |h: &Harness<'_, CubeqcApp>| {
        let lines = h.state().service.as_ref().unwrap().state.lines.clone();
        lines.into_iter().find(|l| l.starts_with("motion since start: ")).unwrap()
    };
    let at_stop = motion(&h);
    h.get_by_label(&at_stop);

    // An operator's Reset is refused in the window and never reaches the service.
    h.get_by_label("Reset stop").click();
    h.step();
    let refused = h.state().link.refused.clone().unwrap_or_default();
    assert!(refused.contains("needs a lead"), "{refused}");
    assert!(h.state().service.as_ref().unwrap().acting().is_none());

    // The lead signs in at the service (it checks the password and holds the session) and resets:
    // released under the lead's name, and still nothing moved.
    sign_in(&mut h, &db, "lena", Role::Lead, "correct horse");
    assert!(h.state().session.service_token.is_some(), "{:?}", h.state().session.message);
    h.get_by_label("Reset stop").click();
    wait(&mut h, "the reset", |a| gate(a) == Some(GateState::ResetPending));
    let stop_line = h.state().service.as_ref().unwrap().state.lines[0].clone();
    assert!(
        stop_line.starts_with("stop: reset by lena at ") && stop_line.ends_with(", recovery needed"),
        "{stop_line}"
    );
    h.get_by_label(&stop_line);
    assert_eq!(motion(&h), at_stop, "a reset moves nothing");
    let headline = "stopped — reset; press Recover to move: the stage homes to its index";
    assert!(h.get_all_by_label(headline).count() >= 1, "the window says what Recover moves");
    let answer = h.state().service.as_ref().unwrap().answer.clone().unwrap_or_default();
    assert!(answer.starts_with("reset: done"), "{answer}");

    // Recover moves, and the stop is over.
    h.get_by_label("Recover").click();
    wait(&mut h, "the recovery", |a| gate(a) == Some(GateState::Clear));
    h.get_by_label("stop: none");
    assert_ne!(motion(&h), at_stop, "the recovery moved");
    assert_eq!(h.state().service.as_ref().unwrap().acting(), None::<Act>);

    // The service acted as the session's user, and the record says so.
    let said = service.said();
    assert!(said.contains("reset requested by lena (signed in at a window of Unix user "), "{said}");
    let record = rusqlite::Connection::open(&db).unwrap();
    let by: (String, String, String, String) = record
        .query_row(
            "SELECT reset_by, recovered_by, reset_unix, recovered_unix FROM stops ORDER BY id DESC LIMIT 1",
            [],
            |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?)),
        )
        .unwrap();
    // Beside the station user, the Unix user of the window's process, as the service's socket saw it.
    let me = cubeqc::station::local_socket::user_name(cubeqc::station::local_socket::own_uid()).unwrap();
    assert_eq!(by, ("lena".to_string(), "lena".to_string(), me.clone(), me));
}
