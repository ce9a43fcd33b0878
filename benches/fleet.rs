//! Central ingest: how many cubes per second one PostgreSQL server takes from N stations forwarding
//! at once (a throwaway cluster on 127.0.0.1, `fsync = off`: the server's CPU, not its disk). Each
//! station's local database is filled beforehand with cubes as the station writes them (six faces,
//! classified, sorted); then every station's forwarder pushes its backlog on its own thread.
//! Prints cubes/s per N and the projection for 20 stations × 2 M cubes. Not a criterion loop: one
//! ingest of a backlog is the measurement (`cargo bench --bench fleet`).

use cubeqc::classify::Verdict;
use cubeqc::fleet::throwaway::Cluster;
use cubeqc::fleet::{Central, Forwarder};
use cubeqc::station::db::{Classification, Database, FaceRow};
use cubeqc::station::Destination;
use std::path::Path;
use std::time::Instant;

fn fill(db: &Path, station: &str, cubes: u64) {
    let mut d = Database::open(db).expect("local database");
    d.claim_station(station).expect("station");
    let run = d.start_run("simulated", "{}", "bench").expect("run");
    let faces: Vec<FaceRow> = (1..=6)
        .map(|c| FaceRow {
            face: [0, 1, 2, 3, 6, 5, 4][c],
            camera: c,
            platform: 1,
            orientation: Some(0),
            status: "ok".into(),
            values_mm: Some([2.92, 2.93, 10.21, 10.22]),
            raw_mm: Some([2.921, 2.931, 10.211, 10.221]),
            p_bump: Some(0.01),
            hole_d_mm: Some(1.5),
            tilt_rad: Some(0.001),
            ..Default::default()
        })
        .collect();
    for i in 1..=cubes {
        let id = d.insert_cube(run, i, &format!("{run}-{i:05}"), 1, None, None).expect("cube");
        let cls = Classification {
            verdict: Verdict::Acceptable,
            reasons: String::new(),
            category: Some((i % 48 + 1) as u8),
            z_face: Some(4),
            no_roll: false,
            destination: Destination::Box(Verdict::Acceptable),
            detour: None,
            remeasures: None,
            criteria: "0123456789ab".into(),
        };
        d.commit_classification(id, &faces, &cls).expect("commit");
        d.mark_sorted(id).expect("sorted");
    }
    d.end_run(run).expect("end");
}

fn main() {
    // `cargo bench` passes --bench; a plain `cargo test --benches` run only checks that it builds.
    if !std::env::args().any(|a| a == "--bench") {
        return;
    }
    let pg = Cluster::start_new().expect("a throwaway PostgreSQL cluster");
    let admin = Central::parse(&pg.admin_url("cubeqc"), None).expect("url");
    let dir = tempfile::tempdir().expect("temp");
    let passfile = dir.path().join("pgpass");
    let names: Vec<String> = (1..=8).map(|k| format!("b{k}")).collect();
    std::fs::write(&passfile, names.iter().map(|n| format!("*:*:*:{n}:pw-{n}\n")).collect::<String>()).expect("pass");
    cubeqc::fleet::init(&admin, &names, &[], Some(&passfile), &mut |l| eprintln!("{l}")).expect("fleet init");
    let per_station = 2000u64;
    let mut rates = Vec::new();
    // The first round warms the server's caches and plans; it is not reported.
    for (round, n) in [1usize, 1, 2, 4, 8].into_iter().enumerate() {
        let stations: Vec<(String, std::path::PathBuf)> = names[..n]
            .iter()
            .map(|s| {
                let db = dir.path().join(format!("{s}-{round}.sqlite"));
                fill(&db, s, per_station);
                (s.clone(), db)
            })
            .collect();
        // Each round starts from an empty central record for these stations.
        let mut c = postgres::Client::connect(&pg.admin_url("cubeqc"), postgres::NoTls).expect("admin");
        for t in ["cubes", "faces", "runs", "events", "slots", "sync_state", "stations"] {
            let key = if t == "stations" { "name" } else { "station" };
            c.execute(&format!("DELETE FROM {t} WHERE {key} LIKE 'b%'"), &[]).expect("clean");
        }
        let t0 = Instant::now();
        std::thread::scope(|s| {
            for (name, db) in &stations {
                let url = pg.url(name, &format!("pw-{name}"), "cubeqc");
                s.spawn(move || {
                    let central = Central::parse(&url, None).expect("url");
                    let mut f = Forwarder::new(name, db, central).expect("forwarder");
                    f.sync(None).expect("sync");
                });
            }
        });
        let secs = t0.elapsed().as_secs_f64();
        let cubes = (n as u64 * per_station) as f64;
        let got: i64 = c.query_one("SELECT count(*) FROM cubes WHERE station LIKE 'b%'", &[]).expect("count").get(0);
        assert_eq!(got as f64, cubes, "every cube arrived");
        if round == 0 {
            continue;
        }
        println!(
            "central ingest, {n} station(s) at once: {cubes:.0} cubes (6 faces each) in {secs:.2} s = {:.0} cubes/s",
            cubes / secs
        );
        rates.push(cubes / secs);
    }
    // The projection takes the rate with the most stations at once (the fleet's case), not the best.
    let best = rates.last().copied().unwrap_or(1.0);
    let total = 20.0 * 2.0e6;
    println!(
        "projection: 20 stations x 2 M cubes = {total:.0} cubes; at {best:.0} cubes/s the server needs {:.1} h of ingest in all \
         (the stations need a year of screening: about {:.4} % of the server's time)",
        total / best / 3600.0,
        100.0 * (total / best) / (365.0 * 86400.0)
    );
}
