//! The fleet against a real PostgreSQL server that the tests start themselves (a throwaway cluster
//! in a temporary folder on 127.0.0.1, see `cubeqc::fleet::throwaway`): three simulated stations
//! forwarding to one server through an outage of it, and least privilege (a wrong password, a role
//! that is not the station's own, rows of another station).

use cubeqc::fleet::throwaway::Cluster;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn cubeqc() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cubeqc"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

/// Runs with `stdin` on standard input.
fn input(c: &mut Command, stdin: &str) -> (Option<i32>, String, String) {
    use std::io::Write;
    let mut child = c.stdin(Stdio::piped()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    child.stdin.take().unwrap().write_all(stdin.as_bytes()).unwrap();
    let o = child.wait_with_output().unwrap();
    (o.status.code(), String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned())
}

fn output(c: &mut Command) -> (Option<i32>, String, String) {
    let o = c.output().unwrap();
    (o.status.code(), String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned())
}

/// A cluster with the fleet's database made by `cubeqc fleet init` for stations st1‥st3 and the
/// dashboard login `dash` in `cubeqc_reader` (passwords from a pass file).
fn fleet(dir: &Path) -> Cluster {
    let pg = Cluster::start_new().expect("a throwaway PostgreSQL cluster");
    let passfile = dir.join("pgpass");
    std::fs::write(&passfile, "*:*:*:st1:pw-one\n*:*:*:st2:pw-two\n*:*:*:st3:p@ss:w/rd\n*:*:*:dash:dash-pw\n").unwrap();
    let (code, out, err) = output(
        cubeqc().args(["fleet", "init", "--central", &pg.admin_url("cubeqc"), "--passfile"]).arg(&passfile).args([
            "--station",
            "st1",
            "--station",
            "st2",
            "--station",
            "st3",
            "--reader",
            "dash",
        ]),
    );
    assert_eq!(code, Some(0), "{out}{err}");
    assert!(out.contains("GRANT cubeqc_station TO \"st2\";"), "{out}");
    assert!(out.contains("CREATE POLICY own_rows ON cubes TO cubeqc_station"), "{out}");
    assert!(out.contains("GRANT cubeqc_reader TO \"dash\";"), "{out}");
    assert!(!out.contains("pw-one") && !err.contains("pw-one"), "no password is printed");
    pg
}

/// The counts the cubes' triggers kept agree with a count of the cubes themselves (by station,
/// criteria, state — `superseded` for a cube a second look stands for — effective verdict and
/// category).
fn assert_counts_agree(c: &mut postgres::Client) {
    type Key = (String, String, String, String, i16, i64);
    let rows = |c: &mut postgres::Client, sql: &str| -> Vec<Key> {
        c.query(sql, &[])
            .unwrap()
            .iter()
            .map(|r| (r.get(0), r.get(1), r.get(2), r.get(3), r.get(4), r.get(5)))
            .collect()
    };
    let kept = rows(
        c,
        "SELECT station, criteria, state, verdict, category, count FROM cube_counts WHERE count <> 0 ORDER BY 1, 2, 3, 4, 5",
    );
    let counted = rows(
        c,
        "SELECT station, coalesce(criteria, ''), CASE WHEN superseded THEN 'superseded' ELSE state END,
           coalesce(effective_verdict, ''), coalesce(category, 0::smallint), count(*) FROM cubes
         GROUP BY 1, 2, 3, 4, 5 ORDER BY 1, 2, 3, 4, 5",
    );
    assert_eq!(kept, counted);
}

#[test]
fn three_stations_forward_through_an_outage_and_the_fleet_adds_up() {
    let dir = tempfile::tempdir().unwrap();
    let pg = fleet(dir.path());
    let pw = ["pw-one", "pw-two", "p%40ss%3Aw%2Frd"];
    let started = Instant::now();
    let children: Vec<_> = (1..=3)
        .map(|k| {
            let name = format!("st{k}");
            cubeqc()
                .args(["run", "--sim", "--cubes", "20", "--speed", "2", "-q", "--seed", &k.to_string()])
                .args(["--station", &name, "--central", &pg.url(&name, pw[k - 1], "cubeqc"), "--db"])
                .arg(dir.path().join(format!("{name}.sqlite")))
                .arg("--images")
                .arg(dir.path().join(format!("img{k}")))
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    // The central server crashes 15 s into the runs and comes back 8 s later.
    std::thread::sleep(Duration::from_secs(15).saturating_sub(started.elapsed()));
    pg.kill().unwrap();
    let down = Instant::now();
    std::thread::sleep(Duration::from_secs(8));
    pg.start().unwrap();
    let up = Instant::now();
    let mut lines = Vec::new();
    for (k, c) in children.into_iter().enumerate() {
        let o = c.wait_with_output().unwrap();
        let out = String::from_utf8_lossy(&o.stdout).into_owned();
        assert_eq!(o.status.code(), Some(0), "st{}: {out}{}", k + 1, String::from_utf8_lossy(&o.stderr));
        let last = out.lines().last().unwrap_or("").to_string();
        assert!(last.starts_with("run 1: 20 cubes, ") && last.ends_with(", 0 unaccounted"), "st{}: {out}", k + 1);
        lines.push(out);
    }
    let outage_s = up.duration_since(down).as_secs_f64();
    eprintln!("outage {outage_s:.1} s; runs ended {:.1} s after it", up.elapsed().as_secs_f64());
    for out in &lines {
        eprintln!("{}", out.lines().find(|l| l.starts_with("central: ")).unwrap_or("(no central line)"));
    }
    // Whatever a run could not send before it ended, `fleet sync` sends.
    for k in 1..=3 {
        let name = format!("st{k}");
        let (code, out, err) = output(
            cubeqc()
                .args(["fleet", "sync", "--central", &pg.url(&name, pw[k - 1], "cubeqc"), "--db"])
                .arg(dir.path().join(format!("{name}.sqlite"))),
        );
        assert_eq!(code, Some(0), "{out}{err}");
        assert!(out.trim_end().ends_with("0 pending"), "{out}");
    }
    // The central record, read by the dashboard role.
    let mut dash = postgres::Client::connect(&pg.url("dash", "dash-pw", "cubeqc"), postgres::NoTls).unwrap();
    let row = dash.query_one("SELECT count(*), count(DISTINCT (station, label)) FROM cubes", &[]).unwrap();
    assert_eq!((row.get::<_, i64>(0), row.get::<_, i64>(1)), (60, 60));
    let faces: i64 = dash.query_one("SELECT count(*) FROM faces", &[]).unwrap().get(0);
    assert_eq!(faces, 6 * 60, "every face of every cube");
    let open: i64 =
        dash.query_one("SELECT count(*) FROM cubes WHERE state NOT IN ('sorted', 'flagged')", &[]).unwrap().get(0);
    assert_eq!(open, 0, "the central record has every cube's final state");
    // The counts the cubes' triggers kept through the outage and the retries agree with a count
    // of the cubes themselves.
    assert_counts_agree(&mut dash);
    let (code, out, err) =
        output(cubeqc().args(["fleet", "status", "--central", &pg.url("dash", "dash-pw", "cubeqc")]));
    assert_eq!(code, Some(0), "{out}{err}");
    assert_eq!(out.lines().filter(|l| l.starts_with("station st") && l.contains(": 20 cubes, ")).count(), 3, "{out}");
    assert!(out.trim_end().ends_with("fleet: 3 stations, 60 cubes"), "{out}");
    let csv = dir.path().join("inventory.csv");
    let (code, out, _) = output(
        cubeqc().args(["fleet", "inventory", "--central", &pg.url("dash", "dash-pw", "cubeqc"), "--out"]).arg(&csv),
    );
    assert_eq!(code, Some(0), "{out}");
    let text = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(text.lines().count(), 49, "one criteria set, 48 categories: {text}");
    let total: i64 = text.lines().skip(1).map(|l| l.split(',').nth(2).unwrap().parse::<i64>().unwrap()).sum();
    assert!(total > 30 && total <= 60, "{text}");
    // The assembly planner reads the same record: the fleet's sorted cubes (every verdict, with
    // `--use all`), named by station and box.
    let sorted: i64 = dash.query_one("SELECT count(*) FROM cubes WHERE state = 'sorted'", &[]).unwrap().get(0);
    assert!(sorted >= 36, "{sorted} sorted cubes in the fleet");
    let plan = dir.path().join("plan");
    let (code, out, err) = output(
        cubeqc()
            .args(["assembly", "plan", "--plane", "6x6", "--use", "all", "--inventory"])
            .arg(pg.url("dash", "dash-pw", "cubeqc"))
            .arg("--out")
            .arg(&plan),
    );
    assert_eq!(code, Some(0), "{out}{err}");
    assert!(out.starts_with("plan: 1 planes, 36 cubes placed, "), "{out}");
    let placement = std::fs::read_to_string(plan.join("placement.csv")).unwrap();
    // Each cube by its uid (a UUID), found by station, box and label.
    let rows: Vec<Vec<&str>> = placement.lines().skip(1).map(|l| l.split(',').collect()).collect();
    let stations: std::collections::BTreeSet<&str> = rows.iter().filter_map(|f| f.last()?.split(' ').next()).collect();
    assert_eq!(stations.len(), 3, "cubes from every station: {stations:?}");
    let uids: std::collections::BTreeSet<&str> = rows.iter().map(|f| f[0]).collect();
    assert_eq!(uids.len(), 36, "{placement}");
    assert!(uids.iter().all(|u| u.len() == 36 && u.as_bytes()[14] == b'7'), "UUIDv7 ids: {uids:?}");
    assert!(placement
        .lines()
        .skip(1)
        .all(|l| l.contains(",st1 box ") || l.contains(",st2 box ") || l.contains(",st3 box ")));
}

#[test]
fn a_station_may_write_only_its_own_rows() {
    let dir = tempfile::tempdir().unwrap();
    let pg = fleet(dir.path());
    let db1 = dir.path().join("st1.sqlite");
    let (code, out, err) = output(
        cubeqc()
            .args(["run", "--sim", "--cubes", "3", "--speed", "4", "-q", "--station", "st1", "--db"])
            .arg(&db1)
            .arg("--images")
            .arg(dir.path().join("img"))
            .args(["--central", &pg.url("st1", "pw-one", "cubeqc")]),
    );
    assert_eq!(code, Some(0), "{out}{err}");
    // A wrong password: refused by the server, with its reason; the password is not shown.
    let (code, out, err) =
        output(cubeqc().args(["fleet", "sync", "--central", &pg.url("st1", "not-it", "cubeqc"), "--db"]).arg(&db1));
    assert_eq!(code, Some(1), "{out}{err}");
    assert!(err.contains("password authentication failed for user \"st1\""), "{err}");
    assert!(!err.contains("not-it"), "{err}");
    // Another station's role for this station's database: refused before anything is written.
    let (code, out, err) =
        output(cubeqc().args(["fleet", "sync", "--central", &pg.url("st2", "pw-two", "cubeqc"), "--db"]).arg(&db1));
    assert_eq!(code, Some(1), "{out}{err}");
    assert!(err.contains("role st2 writes only rows of station st2, but this station is st1"), "{err}");
    // And on the server itself, st2 can neither see nor change nor forge st1's rows.
    let mut st2 = postgres::Client::connect(&pg.url("st2", "pw-two", "cubeqc"), postgres::NoTls).unwrap();
    let seen: i64 = st2.query_one("SELECT count(*) FROM cubes", &[]).unwrap().get(0);
    assert_eq!(seen, 0, "row-level security hides st1's cubes");
    let changed = st2.execute("UPDATE cubes SET verdict = 'acceptable' WHERE station = 'st1'", &[]).unwrap();
    assert_eq!(changed, 0);
    let e = st2
        .execute(
            "INSERT INTO runs (station, local_id, started, status, mode, software, config)
             VALUES ('st1', 99, now(), 'ended', 'simulated', 'x', '{}')",
            &[],
        )
        .unwrap_err();
    assert!(e.as_db_error().unwrap().message().contains("row-level security"), "{e}");
    let mut dash = postgres::Client::connect(&pg.url("dash", "dash-pw", "cubeqc"), postgres::NoTls).unwrap();
    let n: i64 = dash.query_one("SELECT count(*) FROM cubes WHERE station = 'st1'", &[]).unwrap().get(0);
    assert_eq!(n, 3, "the run's three cubes arrived");
    assert!(dash.execute("DELETE FROM cubes", &[]).is_err(), "the reader role only reads");
}

/// The window forwards its station's record and shows the fleet (egui_kittest on the simulated
/// station, the central database a throwaway cluster).
#[test]
fn the_window_forwards_and_shows_the_fleet_screen() {
    use cubeqc::gui::{AppOptions, CubeqcApp, Prefs};
    use egui_kittest::kittest::Queryable;
    let dir = tempfile::tempdir().unwrap();
    let pg = fleet(dir.path());
    std::env::set_current_dir(env!("CARGO_MANIFEST_DIR")).unwrap();
    let mut config = cubeqc::station::StationConfig::load(Path::new("config/station.toml")).unwrap();
    config.sim.speed = 4.0;
    config.storage.images = dir.path().join("images");
    config.station.name = "st1".into();
    config.central.url = pg.url("st1", "pw-one", "cubeqc");
    let opts = AppOptions {
        config,
        config_path: "config/station.toml".into(),
        db: dir.path().join("gui.sqlite"),
        sim_cubes: Some(2),
    };
    let prefs = Prefs { auto_trigger: true, ..Prefs::default() };
    let app = CubeqcApp::new(opts, prefs, None);
    assert!(app.start_error.is_none() && app.fleet.is_some(), "{:?}", app.start_error);
    let mut h = egui_kittest::Harness::builder()
        .with_size([1600.0, 1000.0])
        .build_ui_state(|ui, app: &mut CubeqcApp| app.show(ui), app);
    let deadline = Instant::now() + Duration::from_secs(120);
    // Both cubes sorted, forwarded, and seen by the fleet view.
    while !h.state().fleet.as_ref().unwrap().snapshot().stations.iter().any(|s| s.cubes == 2 && s.pending == 0) {
        assert!(Instant::now() < deadline, "the fleet view never showed st1's two cubes: {:?}", h.state().link.log);
        h.step();
        std::thread::sleep(Duration::from_millis(50));
    }
    h.get_by_label("Fleet").click();
    h.step();
    h.step();
    h.get_by_label("fleet: 1 stations, 2 cubes");
    h.get_by_label_contains("central: ");
}

/// A station that misbehaves: a station login tries every way round its row-level security, and
/// `fleet init` is asked to make a station of a reader, a group or the server's administrator.
#[test]
fn a_station_login_can_neither_create_a_station_nor_write_as_another_nor_make_a_reader_write() {
    let dir = tempfile::tempdir().unwrap();
    let pg = fleet(dir.path());
    let db1 = dir.path().join("st1.sqlite");
    let (code, out, err) = output(
        cubeqc()
            .args(["run", "--sim", "--cubes", "2", "--speed", "4", "-q", "--station", "st1", "--db"])
            .arg(&db1)
            .arg("--images")
            .arg(dir.path().join("img"))
            .args(["--central", &pg.url("st1", "pw-one", "cubeqc")]),
    );
    assert_eq!(code, Some(0), "{out}{err}");

    let mut st1 = postgres::Client::connect(&pg.url("st1", "pw-one", "cubeqc"), postgres::NoTls).unwrap();
    // SET ROLE into the group: the rows are still bound to the login.
    st1.batch_execute("SET ROLE cubeqc_station").unwrap();
    let phantom = st1.execute("INSERT INTO stations (name) VALUES ('cubeqc_station')", &[]);
    assert!(phantom.is_err(), "a phantom station named after the group");
    let forged = st1.execute("INSERT INTO slots (station, category, count) VALUES ('cubeqc_station', 1, 500)", &[]);
    assert!(forged.is_err(), "500 phantom cubes");
    st1.batch_execute("RESET ROLE").unwrap();
    for station in ["st2", "cubeqc_reader", "postgres"] {
        let e = st1.execute("INSERT INTO slots (station, category, count) VALUES ($1, 1, 5)", &[&station]);
        assert!(e.is_err(), "writing as {station}");
    }
    // The counts `fleet status` reads are kept by the cubes' triggers only: not even a station's
    // own counts can be written by it.
    for sql in [
        "INSERT INTO cube_counts VALUES ('st1', 'sorted', 'acceptable', 1, 500)",
        "UPDATE cube_counts SET count = count + 500",
        "DELETE FROM cube_counts",
        "SELECT cubeqc_count_cubes()",
    ] {
        assert!(st1.batch_execute(sql).is_err(), "{sql}");
    }
    assert!(st1.batch_execute("CREATE ROLE st9 LOGIN").is_err(), "a station cannot make roles");
    assert!(st1.batch_execute("GRANT cubeqc_station TO dash").is_err(), "nor hand its group to a reader");
    let (code, out, err) =
        output(cubeqc().args(["fleet", "status", "--central", &pg.url("dash", "dash-pw", "cubeqc")]));
    assert_eq!(code, Some(0), "{out}{err}");
    assert!(out.contains("fleet: 1 stations, 2 cubes"), "nothing phantom is counted: {out}");

    // fleet init refuses names that are not stations' to take.
    let admin = pg.admin_url("cubeqc");
    for (name, why) in [
        ("cubeqc_reader", "the name of a group role"),
        ("cubeqc_station", "the name of a group role"),
        ("postgres", "an existing role of this server that is not one of the fleet's"),
        ("dash", "already a dashboard reader's role"),
    ] {
        let (code, out, err) = output(cubeqc().args(["fleet", "init", "--central", &admin, "--station", name]));
        assert_eq!(code, Some(2), "{name}: {out}{err}");
        assert!(err.contains(&format!("role name \"{name}\" refused: {why}")), "{name}: {err}");
    }
    let (code, _, err) = output(cubeqc().args(["fleet", "init", "--central", &admin, "--reader", "st2"]));
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("already a station's role"), "{err}");
    let mut su = postgres::Client::connect(&admin, postgres::NoTls).unwrap();
    let dash_groups: i64 = su
        .query_one(
            "SELECT count(*) FROM pg_auth_members m JOIN pg_roles r ON r.oid = m.member
             JOIN pg_roles g ON g.oid = m.roleid WHERE r.rolname = 'dash' AND g.rolname = 'cubeqc_station'",
            &[],
        )
        .unwrap()
        .get(0);
    assert_eq!(dash_groups, 0, "the reader did not become a station");

    // No password anywhere: not in the local record, not in the central tables, not in the
    // server's statement log (passwords went as SCRAM verifiers), not in an error message.
    let local = rusqlite::Connection::open_with_flags(&db1, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY).unwrap();
    let config: String = local.query_row("SELECT config FROM runs", [], |r| r.get(0)).unwrap();
    assert!(config.contains("postgres://st1@127.0.0.1") && !config.contains("pw-one"), "{config}");
    let central_configs: Vec<String> =
        su.query("SELECT config FROM runs", &[]).unwrap().iter().map(|r| r.get(0)).collect();
    assert!(!central_configs.is_empty() && central_configs.iter().all(|c| !c.contains("pw-one")));
    let log = pg.log();
    assert!(log.contains("ALTER ROLE \"st1\" LOGIN"), "the statement log holds the DDL");
    for secret in ["pw-one", "pw-two", "p@ss:w/rd", "dash-pw"] {
        assert!(!log.contains(secret), "{secret} in the server's log");
    }
    let stored: String = su.query_one("SELECT rolpassword FROM pg_authid WHERE rolname = 'st1'", &[]).unwrap().get(0);
    assert!(stored.starts_with("SCRAM-SHA-256$"), "{stored}");
    let keyvalue = format!("host=127.0.0.1 port={} user=st1 password=pw-one dbname=cubeqc", pg.port);
    let (code, out, err) = output(cubeqc().args(["fleet", "status", "--central", &keyvalue]));
    assert_eq!(code, Some(2));
    assert!(!err.contains("pw-one") && !out.contains("pw-one"), "{err}");
    // A password with '@', ':' and '/' reaches the server percent-encoded.
    let url = format!("postgres://st3:p%40ss%3Aw%2Frd@127.0.0.1:{}/cubeqc", pg.port);
    let (code, out, err) = output(cubeqc().args(["fleet", "status", "--central", &url]));
    assert_eq!(code, Some(0), "{out}{err}");
}

/// A station configuration like the shipped one with another criteria file.
fn station_config(dir: &Path, name: &str, criteria: &Path) -> std::path::PathBuf {
    let shipped = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/station.toml")).unwrap();
    let text = shipped.replace(
        "criteria = \"config/criteria.toml\"",
        &format!("criteria = \"{}\"", criteria.display().to_string().replace('\\', "/")),
    );
    assert!(shipped.contains("criteria = \"config/criteria.toml\""), "the shipped configuration names its criteria");
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

/// `fleet inventory`'s block headers: (fingerprint, categories, stations, cubes).
fn blocks(out: &str) -> Vec<(String, usize, usize, i64)> {
    out.lines()
        .filter_map(|l| {
            let rest = l.strip_prefix("criteria ")?;
            let (fp, rest) = rest.split_once(" (")?;
            let (cats, rest) = rest.split_once(" categories): ")?;
            let (st, rest) = rest.split_once(" stations, ")?;
            let cubes = rest.strip_suffix(" cubes")?;
            Some((fp.to_string(), cats.parse().ok()?, st.parse().ok()?, cubes.parse().ok()?))
        })
        .collect()
}

fn inventory(url: &str) -> String {
    let (code, out, err) = output(cubeqc().args(["fleet", "inventory", "--central", url]));
    assert_eq!(code, Some(0), "{out}{err}");
    out
}

#[test]
fn two_criteria_sets_stay_apart_and_a_leads_decisions_move_the_inventory() {
    let dir = tempfile::tempdir().unwrap();
    let pg = fleet(dir.path());
    // st2 sorts into 243 categories: two cuts on every face axis (what `cuts --groups 3` writes).
    let nine = dir.path().join("criteria-243.toml");
    std::fs::write(
        &nine,
        "[categories]\nx_face_u_cuts_mm = [2.6, 3.2]\nx_face_v_cuts_mm = [2.6, 3.2]\n\
         y_face_u_cuts_mm = [2.6, 3.2]\ny_face_v_cuts_mm = [2.6, 3.2]\n",
    )
    .unwrap();
    let configs = [
        station_config(dir.path(), "st1.toml", Path::new("config/criteria.toml")),
        station_config(dir.path(), "st2.toml", &nine),
    ];
    let pw = ["pw-one", "pw-two"];
    // Seed 5 gives st1 five sorted reinspect cubes with a category (a lead decides one below).
    for (k, config) in configs.iter().enumerate() {
        let name = format!("st{}", k + 1);
        let (code, out, err) = output(
            cubeqc()
                .args(["run", "--sim", "--cubes", "20", "--speed", "4", "-q", "--seed", ["5", "4"][k]])
                .arg("--config")
                .arg(config)
                .args(["--station", &name, "--central", &pg.url(&name, pw[k], "cubeqc"), "--db"])
                .arg(dir.path().join(format!("{name}.sqlite")))
                .arg("--images")
                .arg(dir.path().join(format!("img{k}"))),
        );
        assert_eq!(code, Some(0), "{out}{err}");
        let (code, out, err) = output(
            cubeqc()
                .args(["fleet", "sync", "--central", &pg.url(&name, pw[k], "cubeqc"), "--db"])
                .arg(dir.path().join(format!("{name}.sqlite"))),
        );
        assert_eq!(code, Some(0), "{out}{err}");
    }
    let dash = pg.url("dash", "dash-pw", "cubeqc");
    let out = inventory(&dash);
    let b = blocks(&out);
    assert_eq!(b.len(), 2, "two criteria sets, two blocks: {out}");
    let paper = b.iter().find(|b| b.1 == 48).expect("the paper's 48 categories");
    let fine = b.iter().find(|b| b.1 == 243).expect("243 categories");
    assert_ne!(paper.0, fine.0);
    assert_eq!((paper.2, fine.2), (1, 1), "one station each: {out}");
    assert!(paper.3 > 0 && fine.3 > 0, "{out}");
    // What a category means is printed with it: 44 under each.
    assert!(
        out.contains("category  44:") && out.contains("Z hole along axis 2; X face u > 2.92 mm, v ≤ 2.92 mm"),
        "{out}"
    );
    assert!(out.contains("Z hole along axis 0; X face u 2.6–3.2 mm, v 2.6–3.2 mm; Y face u > 3.2 mm, v 2.6–3.2 mm"));
    // fleet status names the criteria each station's cubes were classified under.
    let (code, status, _) = output(cubeqc().args(["fleet", "status", "--central", &dash]));
    assert_eq!(code, Some(0));
    assert!(
        status.lines().any(|l| l.starts_with("station st1: ") && l.contains(&format!(", criteria {}", paper.0))),
        "{status}"
    );
    assert!(
        status.lines().any(|l| l.starts_with("station st2: ") && l.contains(&format!(", criteria {}", fine.0))),
        "{status}"
    );
    // --criteria selects one block.
    let (code, only, _) = output(cubeqc().args(["fleet", "inventory", "--central", &dash, "--criteria", &fine.0]));
    assert_eq!(code, Some(0));
    assert_eq!(blocks(&only).iter().map(|b| b.0.clone()).collect::<Vec<_>>(), vec![fine.0.clone()], "{only}");
    // The station kept the criteria text once and gave every classified cube its fingerprint.
    let local1 = rusqlite::Connection::open(dir.path().join("st1.sqlite")).unwrap();
    let (texts, fps): (i64, Vec<String>) = (
        local1.query_row("SELECT count(*) FROM criteria", [], |r| r.get(0)).unwrap(),
        local1
            .prepare("SELECT DISTINCT criteria FROM cubes WHERE verdict IS NOT NULL")
            .unwrap()
            .query_map([], |r| r.get(0))
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap(),
    );
    assert_eq!((texts, fps), (1, vec![paper.0.clone()]));
    // A lead accepts a reinspect cube with a category and rejects an acceptable one.
    let pick = |verdict: &str| -> String {
        local1
            .query_row(
                "SELECT label FROM cubes WHERE state = 'sorted' AND verdict = ?1 AND category IS NOT NULL ORDER BY id LIMIT 1",
                [verdict],
                |r| r.get(0),
            )
            .unwrap_or_else(|e| panic!("a sorted {verdict} cube with a category: {e}"))
    };
    let (reinspect, acceptable) = (pick("reinspect"), pick("acceptable"));
    let category_of = |label: &str| -> i64 {
        local1.query_row("SELECT category FROM cubes WHERE label = ?1", [label], |r| r.get(0)).unwrap()
    };
    let (cat_in, cat_out) = (category_of(&reinspect), category_of(&acceptable));
    drop(local1);
    let count_in = |out: &str, fp: &str, cat: i64| -> i64 {
        let block = out.split("criteria ").find(|b| b.starts_with(fp)).unwrap();
        let line = block.lines().find(|l| l.trim_start().starts_with(&format!("category {cat:3}:"))).unwrap();
        line.split(':').nth(1).unwrap().split_whitespace().next().unwrap().parse().unwrap()
    };
    let before = (count_in(&out, &paper.0, cat_in), count_in(&out, &paper.0, cat_out));
    {
        use cubeqc::station::access::Actor;
        use cubeqc::station::record::{Decision, Role};
        let mut db = cubeqc::station::db::Database::open(&dir.path().join("st1.sqlite")).unwrap();
        let lead = Actor { name: "lead1".into(), role: Role::Lead };
        db.record_decision_by(&lead, &reinspect, Decision::Accept, "fine on the bench").unwrap();
        db.record_decision_by(&lead, &acceptable, Decision::Reject, "chipped corner").unwrap();
    }
    let (code, synced, err) = output(
        cubeqc()
            .args(["fleet", "sync", "--central", &pg.url("st1", "pw-one", "cubeqc"), "--db"])
            .arg(dir.path().join("st1.sqlite")),
    );
    assert_eq!(code, Some(0), "{synced}{err}");
    let after_out = inventory(&dash);
    let after = (count_in(&after_out, &paper.0, cat_in), count_in(&after_out, &paper.0, cat_out));
    if cat_in == cat_out {
        assert_eq!(after, before, "one in and one out of the same category");
    } else {
        assert_eq!(after, (before.0 + 1, before.1 - 1), "{out}\n{after_out}");
    }
    let total = |o: &str| blocks(o).iter().find(|b| b.0 == paper.0).unwrap().3;
    assert_eq!(total(&after_out), total(&out), "one cube in, one out");
    // The decisions reached the server as rows of their own.
    let mut reader = postgres::Client::connect(&dash, postgres::NoTls).unwrap();
    let n: i64 = reader.query_one("SELECT count(*) FROM decisions WHERE station = 'st1'", &[]).unwrap().get(0);
    assert_eq!(n, 2);
    assert_counts_agree(&mut reader);
    // Counting every cube again under the 243 categories from their faces: one block, every
    // cube of both stations with faces.
    let (code, re, err) = output(cubeqc().args(["fleet", "inventory", "--central", &dash, "--reclassify"]).arg(&nine));
    assert_eq!(code, Some(0), "{re}{err}");
    assert!(re.contains(&format!("reclassified under criteria {} (243 categories", fine.0)), "{re}");
    assert!(re.contains(", 0 unknown (no stored faces)"), "{re}");
    // The planner plans one criteria set: refused without --criteria, listing both.
    let plan = |criteria: Option<&str>, out: &Path| {
        let mut c = cubeqc();
        c.args(["assembly", "plan", "--plane", "2x2", "--planes", "1", "--inventory", &dash, "--out"]).arg(out);
        if let Some(fp) = criteria {
            c.args(["--criteria", fp]);
        }
        output(&mut c)
    };
    let (code, out, err) = plan(None, &dir.path().join("plan-any"));
    assert_eq!(code, Some(2), "{out}{err}");
    assert!(
        err.contains("cubes of 2 criteria sets (")
            && err.contains(&paper.0)
            && err.contains(&fine.0)
            && err.contains("plan one with --criteria FP"),
        "{err}"
    );
    // With it: only that set's cubes, those whose effective verdict is acceptable, by uid.
    let (code, out, err) = plan(Some(&paper.0), &dir.path().join("plan-paper"));
    assert_eq!(code, Some(0), "{out}{err}");
    let placement = std::fs::read_to_string(dir.path().join("plan-paper/placement.csv")).unwrap();
    let mut reader = postgres::Client::connect(&dash, postgres::NoTls).unwrap();
    let acceptable_uids: std::collections::BTreeSet<String> = reader
        .query(
            "SELECT uid FROM cubes WHERE station = 'st1' AND criteria = $1 AND effective_verdict = 'acceptable'
               AND state = 'sorted'",
            &[&paper.0],
        )
        .unwrap()
        .iter()
        .map(|r| r.get(0))
        .collect();
    let placed: Vec<&str> = placement.lines().skip(1).map(|l| l.split(',').next().unwrap()).collect();
    assert_eq!(placed.len(), 4, "{placement}");
    for uid in &placed {
        assert!(acceptable_uids.contains(*uid), "{uid} is not an effective-acceptable cube of {}", paper.0);
    }
    let rejected_uid: String =
        reader.query_one("SELECT uid FROM cubes WHERE station = 'st1' AND label = $1", &[&acceptable]).unwrap().get(0);
    let unplaced = std::fs::read_to_string(dir.path().join("plan-paper/unplaced.csv")).unwrap();
    assert!(!placed.contains(&rejected_uid.as_str()), "the cube a lead rejected is not placed");
    assert!(
        unplaced.lines().any(|l| l.starts_with(&format!("{rejected_uid},"))),
        "the rejected cube is listed as left out, by its uid: {unplaced}"
    );
    // What the arm kept (`--use eligible`) takes the reinspect-band cubes in slots, not the one a
    // lead rejected after the arm had put it into its slot.
    let out_dir = dir.path().join("plan-eligible");
    let (code, out, err) = output(
        cubeqc()
            .args(["assembly", "plan", "--plane", "2x2", "--planes", "1", "--use", "eligible", "--criteria", &paper.0])
            .args(["--inventory", &dash, "--out"])
            .arg(&out_dir),
    );
    assert_eq!(code, Some(0), "{out}{err}");
    let unplaced = std::fs::read_to_string(out_dir.join("unplaced.csv")).unwrap();
    assert!(
        unplaced
            .lines()
            .any(|l| l.starts_with(&format!("{rejected_uid},")) && l.contains("rejected after its classification")),
        "{unplaced}"
    );
    let placement = std::fs::read_to_string(out_dir.join("placement.csv")).unwrap();
    assert!(!placement.contains(&rejected_uid), "{placement}");
}

/// The case of the issue, as a new user would meet it: two runs synced, a backup taken after
/// the first, a lead's note on two old cubes synced (re-sending them), the backup restored and
/// run for 25 cubes (more than the 20 it lost). The server refuses the restored database at its
/// first connect and again later, and records it; not one central row changes; `fleet status`
/// shows the refusal; after a lead's `fleet adopt` every cube from before and after the restore
/// is held centrally once, with distinct uids.
#[test]
fn a_station_database_restored_from_a_backup_is_refused_for_good_then_adopted_and_nothing_sent_before_changes() {
    use cubeqc::station::access::Actor;
    use cubeqc::station::record::{Decision, Role};
    let dir = tempfile::tempdir().unwrap();
    let pg = fleet(dir.path());
    let url = pg.url("st1", "pw-one", "cubeqc");
    let db = dir.path().join("st1.sqlite");
    let mut add = cubeqc();
    add.args(["user", "add", "lead1", "--role", "lead", "--password-stdin", "--db"]).arg(&db);
    assert_eq!(input(&mut add, "tulip-Anvil-42\n").0, Some(0));
    let run = |seed: &str, cubes: &str, central: bool| {
        let mut c = cubeqc();
        c.args(["run", "--sim", "--cubes", cubes, "--speed", "4", "-q", "--seed", seed, "--station", "st1", "--db"])
            .arg(&db)
            .arg("--images")
            .arg(dir.path().join("img"));
        if central {
            c.args(["--central", &url]);
        }
        let (code, out, err) = output(&mut c);
        assert_eq!(code, Some(0), "{out}{err}");
    };
    let sync = || output(cubeqc().args(["fleet", "sync", "--central", &url, "--db"]).arg(&db));
    run("1", "20", true);
    // The backup: the database's files copied while no station writes it.
    let backup = dir.path().join("backup");
    std::fs::create_dir(&backup).unwrap();
    let files = ["st1.sqlite", "st1.sqlite-wal"];
    for f in files {
        if dir.path().join(f).exists() {
            std::fs::copy(dir.path().join(f), backup.join(f)).unwrap();
        }
    }
    run("2", "20", true);
    // A lead's note on two cubes of the first run: they travel again, after the second run's.
    {
        let mut d = cubeqc::station::db::Database::open(&db).unwrap();
        let lead = Actor { name: "lead1".into(), role: Role::Lead };
        for label in ["1-00003", "1-00004"] {
            d.record_decision_by(&lead, label, Decision::Reject, "chipped corner, seen on the bench").unwrap();
        }
    }
    let (code, out, err) = sync();
    assert_eq!(code, Some(0), "{out}{err}");
    let mut admin = postgres::Client::connect(&pg.admin_url("cubeqc"), postgres::NoTls).unwrap();
    let snapshot = |c: &mut postgres::Client| -> Vec<String> {
        let mut rows = Vec::new();
        for t in ["runs", "cubes", "faces", "decisions", "events", "sync_state", "instances"] {
            for r in c
                .query(&format!("SELECT row_to_json(x)::text FROM {t} x WHERE station = 'st1' ORDER BY 1"), &[])
                .unwrap()
            {
                rows.push(format!("{t} {}", r.get::<_, String>(0)));
            }
        }
        rows
    };
    let before = snapshot(&mut admin);
    let cubes = |c: &mut postgres::Client| -> i64 {
        c.query_one("SELECT count(*) FROM cubes WHERE station = 'st1'", &[]).unwrap().get(0)
    };
    assert_eq!(cubes(&mut admin), 40);
    let instance: String = admin.query_one("SELECT instance FROM stations WHERE name = 'st1'", &[]).unwrap().get(0);
    // Restored from the backup, and run again without the server: 25 cubes, more than it lost.
    for f in ["st1.sqlite", "st1.sqlite-wal", "st1.sqlite-shm"] {
        let _ = std::fs::remove_file(dir.path().join(f));
    }
    for f in files {
        if backup.join(f).exists() {
            std::fs::copy(backup.join(f), dir.path().join(f)).unwrap();
        }
    }
    run("3", "25", false);
    let refused = |err: &str| {
        assert!(
            err.contains(&format!("the central record continues database instance {instance} (mark "))
                && err.contains("its push token is not the one of the last push the server committed")
                && err.contains("cubeqc fleet adopt"),
            "{err}"
        );
    };
    let (code, out, err) = sync();
    assert_eq!(code, Some(1), "the restored database is refused: {out}{err}");
    refused(&err);
    assert_eq!(snapshot(&mut admin), before, "nothing was written");
    // Later, after more work: refused again, the attempts counted on the server.
    run("4", "5", false);
    let (code, out, err) = sync();
    assert_eq!(code, Some(1), "{out}{err}");
    refused(&err);
    assert_eq!(snapshot(&mut admin), before, "still nothing written");
    let (attempts, why): (i64, String) = {
        let r = admin
            .query_one("SELECT attempts, why FROM refusals WHERE station = 'st1' AND resolved IS NULL", &[])
            .unwrap();
        (r.get(0), r.get(1))
    };
    assert_eq!(attempts, 2);
    assert!(why.contains("push token"), "{why}");
    let (code, out, err) = output(cubeqc().args(["fleet", "status", "--central", &url]));
    assert_eq!(code, Some(0), "{out}{err}");
    assert!(
        out.lines().any(|l| l.starts_with("st1: REFUSED since 20")
            && l.contains(&format!("restored or copied database, instance {instance}"))
            && l.ends_with("adopt needed")),
        "{out}"
    );
    // Adoption is a lead's act, proven by the lead's password in the station's record.
    let adopt = |who: &str, password: &str| {
        let mut c = cubeqc();
        c.args([
            "fleet",
            "adopt",
            "--central",
            &url,
            "--reason",
            "restored from the backup after 20 cubes",
            "--as",
            who,
        ])
        .args(["--password-stdin", "--db"])
        .arg(&db);
        input(&mut c, password)
    };
    let (code, _, err) = adopt("lead1", "not-the-password\n");
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("st1.sqlite: unknown user or wrong password"), "{err}");
    assert_eq!(snapshot(&mut admin), before, "a wrong password changes nothing");
    let (code, out, err) = adopt("lead1", "tulip-Anvil-42\n");
    assert_eq!(code, Some(0), "{out}{err}");
    assert!(out.starts_with("station st1: database adopted as instance "), "{out}");
    let (code, out, err) = sync();
    assert_eq!(code, Some(0), "{out}{err}");
    assert!(out.trim_end().ends_with("0 pending"), "{out}");
    assert_eq!(cubes(&mut admin), 70, "20 + 20 + the 30 new cubes, each once");
    let distinct: i64 =
        admin.query_one("SELECT count(DISTINCT uid) FROM cubes WHERE station = 'st1'", &[]).unwrap().get(0);
    assert_eq!(distinct, 70, "every cube its own uid");
    let now = snapshot(&mut admin);
    for row in before.iter().filter(|r| !r.starts_with("sync_state ") && !r.starts_with("instances ")) {
        assert!(now.contains(row), "a row of the first 40 cubes changed or went: {row}");
    }
    let new_instance: String = admin.query_one("SELECT instance FROM stations WHERE name = 'st1'", &[]).unwrap().get(0);
    assert_ne!(new_instance, instance);
    let per_instance: Vec<(String, i64)> = admin
        .query("SELECT instance, count(*) FROM cubes WHERE station = 'st1' GROUP BY 1 ORDER BY 2 DESC", &[])
        .unwrap()
        .iter()
        .map(|r| (r.get(0), r.get(1)))
        .collect();
    assert_eq!(per_instance, vec![(instance.clone(), 40), (new_instance.clone(), 30)]);
    let (parent, by, resolved): (Option<String>, Option<String>, i64) = {
        let r =
            admin.query_one("SELECT parent, adopted_by FROM instances WHERE instance = $1", &[&new_instance]).unwrap();
        let n: i64 = admin
            .query_one("SELECT count(*) FROM refusals WHERE station = 'st1' AND resolved_by = 'lead1'", &[])
            .unwrap()
            .get(0);
        (r.get(0), r.get(1), n)
    };
    assert_eq!(parent.as_deref(), Some(instance.as_str()));
    assert_eq!(by.as_deref(), Some("lead1"));
    assert_eq!(resolved, 1, "the refusal is resolved by the adoption");
    // The adoption is in the station's audit trail.
    let (code, out, err) = output(cubeqc().args(["audit", "export", "--db"]).arg(&db));
    assert_eq!(code, Some(0), "{out}{err}");
    assert!(out.contains("database adopted") && out.contains("lead1"), "{out}");
    assert_counts_agree(&mut admin);

    // After the adoption a lead rejects an acceptable cube of the first run (held under the earlier
    // instance) and has one it doubted measured again from its stored images (the station keeps
    // the images of every cube that is not acceptable): their own central rows change, under the
    // earlier instance; no copy appears under the new one.
    let mut first_run = |verdict: &str| -> String {
        admin
            .query_one(
                &format!(
                    "SELECT label FROM cubes WHERE station = 'st1' AND instance = $1 AND label LIKE '1-%'
                       AND label NOT IN ('1-00003', '1-00004') AND effective_verdict {verdict} ORDER BY label LIMIT 1"
                ),
                &[&instance],
            )
            .unwrap()
            .get(0)
    };
    let rejected = &first_run("= 'acceptable'");
    let looked_at = &first_run("<> 'acceptable'");
    {
        let mut d = cubeqc::station::db::Database::open(&db).unwrap();
        let lead = Actor { name: "lead1".into(), role: Role::Lead };
        d.record_decision_by(&lead, rejected, Decision::Reject, "crack seen under the lamp").unwrap();
        d.record_decision_by(&lead, looked_at, Decision::Remeasure, "hole looks off").unwrap();
    }
    let (code, out, err) = output(cubeqc().args(["remeasure", "--db"]).arg(&db));
    assert_eq!(code, Some(0), "{out}{err}");
    let second =
        out.lines().find_map(|l| l.strip_prefix(&format!("{looked_at}: "))).expect("the second look").to_string();
    let (code, out, err) = sync();
    assert_eq!(code, Some(0), "{out}{err}");
    let central_cube = |c: &mut postgres::Client, label: &str| -> (String, String) {
        let r = c
            .query_one("SELECT instance, effective_verdict FROM cubes WHERE station = 'st1' AND label = $1", &[&label])
            .unwrap();
        (r.get(0), r.get(1))
    };
    assert_eq!(central_cube(&mut admin, rejected), (instance.clone(), "defective".to_string()));
    assert_eq!(central_cube(&mut admin, looked_at), (instance.clone(), second.clone()));
    assert_eq!(cubes(&mut admin), 70, "still each cube once");
    let named: Vec<(String, String, String)> = admin
        .query(
            "SELECT 'decision', instance, cube_instance FROM decisions WHERE station = 'st1' AND instance = $1
             UNION ALL SELECT 'second look', instance, cube_instance FROM remeasurements WHERE station = 'st1'",
            &[&new_instance],
        )
        .unwrap()
        .iter()
        .map(|r| (r.get(0), r.get(1), r.get(2)))
        .collect();
    assert_eq!(named.len(), 3, "{named:?}");
    assert!(named.iter().all(|(_, by, of)| by == &new_instance && of == &instance), "{named:?}");
    assert_counts_agree(&mut admin);
}

/// The station's login cannot make itself an adoption: the tables of its place in the record
/// are read-only to it, and the adoption function refuses a database the server never refused.
#[test]
fn an_adoption_forged_with_the_station_login_is_refused_by_the_server() {
    let dir = tempfile::tempdir().unwrap();
    let pg = fleet(dir.path());
    let url = pg.url("st1", "pw-one", "cubeqc");
    let db = dir.path().join("st1.sqlite");
    let (code, out, err) = output(
        cubeqc()
            .args(["run", "--sim", "--cubes", "4", "--speed", "4", "-q", "--seed", "1", "--station", "st1"])
            .args(["--central", &url, "--db"])
            .arg(&db)
            .arg("--images")
            .arg(dir.path().join("img")),
    );
    assert_eq!(code, Some(0), "{out}{err}");
    let mut admin = postgres::Client::connect(&pg.admin_url("cubeqc"), postgres::NoTls).unwrap();
    let place = |c: &mut postgres::Client| -> Vec<String> {
        let mut rows = Vec::new();
        for t in ["stations", "sync_state", "instances", "refusals"] {
            for r in c.query(&format!("SELECT row_to_json(x)::text FROM {t} x ORDER BY 1"), &[]).unwrap() {
                rows.push(format!("{t} {}", r.get::<_, String>(0)));
            }
        }
        rows
    };
    let before = place(&mut admin);
    let instance: String = admin.query_one("SELECT instance FROM stations WHERE name = 'st1'", &[]).unwrap().get(0);
    let mut st1 = postgres::Client::connect(&url, postgres::NoTls).unwrap();
    for forged in [
        "INSERT INTO instances (station, instance, parent, adopted_by, reason) VALUES ('st1', 'f0f0f0f0f0f0f0f0', NULL, 'lead1', 'forged')",
        "UPDATE stations SET instance = 'f0f0f0f0f0f0f0f0' WHERE name = 'st1'",
        "UPDATE sync_state SET token = NULL WHERE station = 'st1'",
        "INSERT INTO sync_state (station, instance, last_seq) VALUES ('st1', 'f0f0f0f0f0f0f0f0', 0)",
        "DELETE FROM refusals WHERE station = 'st1'",
        "DELETE FROM cubes WHERE station = 'st1'",
    ] {
        let e = st1.batch_execute(forged).unwrap_err();
        let code = e.code().cloned();
        assert_eq!(code, Some(postgres::error::SqlState::INSUFFICIENT_PRIVILEGE), "{forged}: {e}");
    }
    let e = st1
        .query_one("SELECT cubeqc_adopt($1, 'f0f0f0f0f0f0f0f0', repeat('a', 32), 'lead1', 'forged')", &[&instance])
        .unwrap_err();
    let message = e.as_db_error().map(|d| d.message().to_string()).unwrap_or_default();
    assert_eq!(
        message,
        format!("station st1: the server has not refused database instance {instance}: nothing to adopt")
    );
    assert_eq!(place(&mut admin), before, "nothing of the station's place in the record changed");
}

/// A central schema of another version than this software's: the version's message, exit 2, and
/// no retry loop (the forwarding thread stops on it).
#[test]
fn a_central_schema_of_another_version_is_named_and_not_retried() {
    let dir = tempfile::tempdir().unwrap();
    let pg = Cluster::start_new().expect("a throwaway PostgreSQL cluster");
    pg.central_at_schema("cubeqc", 2).unwrap();
    let pass = dir.path().join("pgpass");
    std::fs::write(&pass, "*:*:*:st1:pw-one\n").unwrap();
    {
        // The station's login, as an administrator of a schema-2 server would have made it.
        let mut admin = postgres::Client::connect(&pg.admin_url("cubeqc"), postgres::NoTls).unwrap();
        admin
            .batch_execute(
                "CREATE ROLE cubeqc_station NOLOGIN; CREATE ROLE st1 LOGIN PASSWORD 'pw-one' IN ROLE cubeqc_station;
                 GRANT SELECT ON cubeqc_schema TO cubeqc_station",
            )
            .unwrap();
    }
    let url = pg.url("st1", "pw-one", "cubeqc");
    let db = dir.path().join("st1.sqlite");
    let (code, out, err) = output(
        cubeqc()
            .args(["run", "--sim", "--cubes", "2", "--speed", "4", "-q", "--seed", "1", "--station", "st1", "--db"])
            .arg(&db)
            .arg("--images")
            .arg(dir.path().join("img")),
    );
    assert_eq!(code, Some(0), "{out}{err}");
    let (code, out, err) = output(cubeqc().args(["fleet", "sync", "--central", &url, "--db"]).arg(&db));
    assert_eq!(code, Some(2), "{out}{err}");
    assert!(err.contains("central schema 2, this cubeqc needs 6: run cubeqc fleet init --central ADMIN-URL"), "{err}");
    let (code, out, err) = output(cubeqc().args(["fleet", "status", "--central", &url]));
    assert_eq!(code, Some(2), "{out}{err}");
    // The forwarding thread of a station stops on it instead of trying every 2 s.
    let fw = cubeqc::fleet::Forwarder::new("st1", &db, cubeqc::fleet::Central::parse(&url, None).unwrap()).unwrap();
    let r = cubeqc::fleet::Replication::start(fw).unwrap();
    let t0 = Instant::now();
    while r.status().halted.is_none() {
        assert!(t0.elapsed() < Duration::from_secs(60), "the forwarder never stopped: {:?}", r.status());
        std::thread::sleep(Duration::from_millis(50));
    }
    let st = r.finish();
    assert!(st.halted.unwrap().contains("central schema 2, this cubeqc needs 6"));
    // The server migrated past this software (a newer cubeqc ran `fleet init`): named as such.
    let mut admin = postgres::Client::connect(&pg.admin_url("cubeqc"), postgres::NoTls).unwrap();
    let (code, out, err) = output(
        cubeqc()
            .args(["fleet", "init", "--central", &pg.admin_url("cubeqc"), "--station", "st1", "--passfile"])
            .arg(&pass),
    );
    assert_eq!(code, Some(0), "{out}{err}");
    assert!(out.contains("central schema 2 → 3: migrating") && out.contains("central schema 6: done in"), "{out}");
    admin.batch_execute("UPDATE cubeqc_schema SET version = 7").unwrap();
    let (code, out, err) = output(cubeqc().args(["fleet", "sync", "--central", &url, "--db"]).arg(&db));
    assert_eq!(code, Some(2), "{out}{err}");
    assert!(err.contains("central schema 7 is newer than this cubeqc (6): upgrade cubeqc on this station"), "{err}");
    let (code, out, err) = output(
        cubeqc()
            .args(["fleet", "init", "--central", &pg.admin_url("cubeqc"), "--station", "st1", "--passfile"])
            .arg(&pass),
    );
    assert_eq!(code, Some(2), "init does not touch a newer schema: {out}{err}");
    assert!(err.contains("central schema 7 is newer than this cubeqc (6)"), "{err}");
}
