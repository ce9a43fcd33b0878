//! Reading the fleet: each station's counts, the inventory per category, the faces for the
//! assembly, and the `fleet-view` thread that polls them for the window.

use super::*;
use crate::station::record::Decision;

/// One line of `cubeqc fleet status`.
#[derive(Clone, Debug, PartialEq)]
pub struct StationStatus {
    pub name: String,
    pub cubes: i64,
    pub acceptable: i64,
    pub reinspect: i64,
    pub defective: i64,
    pub last_seen: String,
    pub pending: i64,
    /// The station's last stop (an unattended station's `stop` event): when and why.
    pub last_stop: Option<String>,
    /// The criteria its classified cubes were given under (fingerprints, `unknown` for unproven).
    pub criteria: Vec<String>,
    /// The server refuses a database of this station (open until a lead adopts it).
    pub refused: Option<Refusal>,
}

/// An open refusal on the server: a database of the station that the record does not continue.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Refusal {
    pub instance: String,
    /// First refused (UTC).
    pub since: String,
    pub attempts: i64,
    pub why: String,
}

/// Per station: cubes counted as the station counts them (sorted by effective verdict, flagged as
/// reinspect, a cube superseded by its second look not at all),
/// from the counts the cubes' triggers keep (a few hundred rows, whatever the size of the record).
pub fn fleet_status(central: &Central) -> Result<Vec<StationStatus>, FleetError> {
    let mut c = central.connect()?;
    let rows = c
        .query(
            "SELECT s.name, coalesce(k.cubes, 0)::bigint, coalesce(k.acceptable, 0)::bigint,
               coalesce(k.reinspect, 0)::bigint, coalesce(k.defective, 0)::bigint,
               to_char(s.last_seen AT TIME ZONE 'UTC', 'YYYY-MM-DD\"T\"HH24:MI:SS\"Z\"'), s.pending,
               (SELECT to_char(e.utc AT TIME ZONE 'UTC', 'YYYY-MM-DD\"T\"HH24:MI:SS\"Z\"') || ' ' || e.text
                  FROM events e WHERE e.station = s.name AND e.kind = 'stop' ORDER BY e.utc DESC, e.local_id DESC LIMIT 1)
             FROM stations s LEFT JOIN (
               SELECT station, sum(count) FILTER (WHERE state <> 'superseded') AS cubes,
                 sum(count) FILTER (WHERE state = $1 AND verdict = $3) AS acceptable,
                 sum(count) FILTER (WHERE (state = $1 AND verdict = $4) OR state = $2) AS reinspect,
                 sum(count) FILTER (WHERE state = $1 AND verdict = $5) AS defective
               FROM cube_counts GROUP BY station
             ) k ON k.station = s.name
             ORDER BY s.name",
            &[
                &CubeState::Sorted.as_str(),
                &CubeState::Flagged.as_str(),
                &Verdict::Acceptable.as_str(),
                &Verdict::Reinspect.as_str(),
                &Verdict::Defective.as_str(),
            ],
        )
        .map_err(|e| central.err(&e))?;
    let mut criteria: std::collections::BTreeMap<String, Vec<String>> = Default::default();
    for r in c
        .query(
            "SELECT station, criteria FROM cube_counts WHERE criteria <> '' AND count > 0
             GROUP BY 1, 2 ORDER BY 1, 2",
            &[],
        )
        .map_err(|e| central.err(&e))?
    {
        criteria.entry(r.get(0)).or_default().push(r.get(1));
    }
    let mut refused: std::collections::BTreeMap<String, Refusal> = Default::default();
    for r in c
        .query(
            "SELECT station, instance, to_char(since AT TIME ZONE 'UTC', 'YYYY-MM-DD\"T\"HH24:MI:SS\"Z\"'), attempts, why
             FROM refusals WHERE resolved IS NULL ORDER BY since",
            &[],
        )
        .map_err(|e| central.err(&e))?
    {
        refused.entry(r.get(0)).or_insert(Refusal { instance: r.get(1), since: r.get(2), attempts: r.get(3), why: r.get(4) });
    }
    Ok(rows
        .iter()
        .map(|r| StationStatus {
            criteria: criteria.get(&r.get::<_, String>(0)).cloned().unwrap_or_default(),
            refused: refused.get(&r.get::<_, String>(0)).cloned(),
            name: r.get(0),
            cubes: r.get(1),
            acceptable: r.get(2),
            reinspect: r.get(3),
            defective: r.get(4),
            last_seen: r.get(5),
            pending: r.get(6),
            last_stop: r.get(7),
        })
        .collect())
}

/// The fleet's cubes under one set of criteria: a category number means something only here.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CriteriaBlock {
    /// 12 hex digits, or `unknown` for cubes whose criteria were never proven.
    pub fingerprint: String,
    /// The criteria themselves (none for `unknown`, or a text the server lacks).
    pub criteria: Option<crate::classify::Criteria>,
    pub stations: usize,
    /// Cubes available for assembly: sorted, effectively acceptable (by classification, a lead's
    /// accept or a second look), with a category.
    pub cubes: i64,
    /// Cubes still in doubt under these criteria (reinspect, or taken off): not available until
    /// a lead or a second look decides.
    pub awaiting_review: i64,
    /// Cubes per category (index category − 1), as many as the criteria have categories.
    pub per_category: Vec<i64>,
}

impl CriteriaBlock {
    pub fn categories(&self) -> usize {
        self.criteria.as_ref().map(|c| c.categories.count()).unwrap_or(self.per_category.len())
    }

    /// What category `n` stands for under these criteria.
    pub fn meaning(&self, n: usize) -> String {
        self.criteria.as_ref().and_then(|c| c.categories.describe(n)).unwrap_or_else(|| "criteria unknown".into())
    }
}

/// The cubes a lead accepted or rejected or a second look measured, as `(station, instance,
/// local id)` rows of the central record: the one definition of "decided" for the fleet's counts
/// and its inventory (decisions and second looks are few, so the set is small).
fn decided_cubes_sql() -> String {
    format!(
        "SELECT station, cube_instance, cube_local_id FROM decisions WHERE decision IN ('{}', '{}')
         UNION SELECT station, cube_instance, cube_local_id FROM remeasurements WHERE measured IS NOT NULL",
        Decision::Accept.as_str(),
        Decision::Reject.as_str()
    )
}

/// A criteria fingerprint as the counts hold it (empty for cubes whose criteria were never
/// proven) in the words of the inventory.
fn shown_fingerprint(fp: String) -> String {
    if fp.is_empty() {
        crate::classify::UNKNOWN_CRITERIA.to_string()
    } else {
        fp
    }
}

/// Screened cubes available for assembly, one block per criteria set (never summed across
/// them): sorted, effectively acceptable, with a category, not superseded; `only` selects one
/// fingerprint.
pub fn fleet_inventory(central: &Central, only: Option<&str>) -> Result<Vec<CriteriaBlock>, FleetError> {
    let mut c = central.connect()?;
    let rows = c
        .query(
            "SELECT k.criteria, k.category, sum(k.count)::bigint, min(t.text)
             FROM cube_counts k LEFT JOIN criteria t ON t.fingerprint = k.criteria
             WHERE k.state = $1 AND k.verdict = $2 AND k.category >= 1
               AND ($3::text IS NULL OR k.criteria = $3)
             GROUP BY k.criteria, k.category HAVING sum(k.count) > 0 ORDER BY k.criteria, k.category",
            &[&CubeState::Sorted.as_str(), &Verdict::Acceptable.as_str(), &only],
        )
        .map_err(|e| central.err(&e))?;
    let stations = c
        .query(
            "SELECT criteria, count(DISTINCT station) FILTER (WHERE verdict = $2 AND category >= 1)::bigint,
               coalesce(sum(count) FILTER (WHERE verdict = $3 OR state = $4), 0)::bigint
             FROM cube_counts WHERE (state = $1 OR state = $4) AND count > 0
             GROUP BY criteria",
            &[
                &CubeState::Sorted.as_str(),
                &Verdict::Acceptable.as_str(),
                &Verdict::Reinspect.as_str(),
                &CubeState::Flagged.as_str(),
            ],
        )
        .map_err(|e| central.err(&e))?;
    // Of the cubes taken off, those already decided: a lead's accept or reject, or a measured
    // second look (a cube in the reinspect band that was decided is counted under its new
    // verdict already). Looked up from the decisions and second looks, which are few.
    let decided = c
        .query(
            &format!(
                "SELECT coalesce(c.criteria, ''), count(*) FROM cubes c
                 WHERE c.state = $1 AND NOT c.superseded AND coalesce(c.effective_verdict, '') <> $2
                   AND (c.station, c.instance, c.local_id) IN ({})
                 GROUP BY 1",
                decided_cubes_sql()
            ),
            &[&CubeState::Flagged.as_str(), &Verdict::Reinspect.as_str()],
        )
        .map_err(|e| central.err(&e))?;
    let mut blocks: Vec<CriteriaBlock> = Vec::new();
    for r in rows {
        let fp = shown_fingerprint(r.get(0));
        if blocks.last().map(|b| &b.fingerprint) != Some(&fp) {
            let text: Option<String> = r.get(3);
            let criteria = text.and_then(|t| crate::classify::Criteria::from_canonical(&t).ok());
            let per_category = vec![0; criteria.as_ref().map(|c| c.categories.count()).unwrap_or(0)];
            blocks.push(CriteriaBlock { fingerprint: fp.clone(), criteria, per_category, ..Default::default() });
        }
        if let Some(b) = blocks.last_mut() {
            let i = r.get::<_, i16>(1) as usize - 1;
            if b.per_category.len() <= i {
                b.per_category.resize(i + 1, 0);
            }
            let n: i64 = r.get(2);
            b.per_category[i] = n;
            b.cubes += n;
        }
    }
    for r in stations {
        let fp = shown_fingerprint(r.get(0));
        if let Some(b) = blocks.iter_mut().find(|b| b.fingerprint == fp) {
            b.stations = r.get::<_, i64>(1) as usize;
            b.awaiting_review = r.get(2);
        }
    }
    for r in decided {
        let fp = shown_fingerprint(r.get(0));
        if let Some(b) = blocks.iter_mut().find(|b| b.fingerprint == fp) {
            b.awaiting_review -= r.get::<_, i64>(1);
        }
    }
    Ok(blocks)
}

/// The fleet's sorted cubes counted again under one set of criteria, from their stored faces:
/// per category the cubes that are acceptable under them; cubes without stored faces are
/// `unknown` (never guessed).
pub fn fleet_reclassify(central: &Central, criteria: &crate::classify::Criteria) -> Result<Reclassified, FleetError> {
    let mut out = Reclassified { per_category: vec![0; criteria.categories.count()], ..Default::default() };
    for_each_inventory_cube(central, None, |row| {
        out.cubes += 1;
        let r = crate::classify::classify(&row.cube.label, &row.cube.faces, criteria, false);
        match (r.verdict, r.category) {
            (Verdict::Defective, _) => out.defective += 1,
            (Verdict::Reinspect, _) => out.reinspect += 1,
            (_, Some(c)) if (1..=out.per_category.len()).contains(&(c as usize)) => {
                out.per_category[c as usize - 1] += 1
            }
            _ => out.no_category += 1,
        }
    })?;
    let mut c = central.connect()?;
    out.unknown = c
        .query_one(
            "SELECT count(*) FROM cubes c WHERE c.state = $1 AND NOT c.superseded AND NOT EXISTS
               (SELECT 1 FROM faces f WHERE f.station = c.station AND f.instance = c.instance AND f.cube_local_id = c.local_id)",
            &[&CubeState::Sorted.as_str()],
        )
        .map_err(|e| central.err(&e))?
        .get(0);
    Ok(out)
}

/// What [`fleet_reclassify`] counted.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Reclassified {
    /// Sorted cubes with stored faces, classified again.
    pub cubes: i64,
    /// Acceptable under the criteria, per category (index category − 1).
    pub per_category: Vec<i64>,
    pub reinspect: i64,
    pub defective: i64,
    /// Acceptable but without a category (a face missing for the category).
    pub no_category: i64,
    /// Sorted cubes without stored faces.
    pub unknown: i64,
}

/// One cube of the fleet waiting for assembly: its station, and the cube as the station's record
/// holds it (uid, label, criteria, effective verdict, category, where it went, faces).
#[derive(Clone, Debug)]
pub struct InventoryRow {
    pub station: String,
    pub cube: crate::station::db::InventoryEntry,
}

/// Every station's cubes waiting for assembly (sorted, by effective verdict, not superseded), with their faces, for the
/// assembly planner, handed to `each` a cube at a time as the rows stream in (the server's rows are
/// never all in memory: 2 M cubes are 12 M face rows).
///
/// `only` keeps the cubes of one criteria fingerprint on the server's side (all of them without).
pub fn for_each_inventory_cube(
    central: &Central,
    only: Option<&str>,
    mut each: impl FnMut(InventoryRow),
) -> Result<(), FleetError> {
    use postgres::fallible_iterator::FallibleIterator;
    let mut c = central.connect()?;
    let sorted = CubeState::Sorted.as_str();
    let mut rows = c
        .query_raw(
            &format!(
                "SELECT c.station, c.label, coalesce(c.effective_verdict, c.verdict), c.category, c.destination,
                   f.face, f.camera, f.status, f.reason, f.orientation, f.x_hole_mm, f.y_hole_mm, f.size_x_mm,
                   f.size_y_mm, f.p_bump, f.hole_d_mm, c.local_id, c.instance, coalesce(c.uid, ''),
                   coalesce(nullif(c.criteria, ''), $2), (c.station, c.instance, c.local_id) IN ({})
                 FROM cubes c JOIN faces f
                   ON f.station = c.station AND f.instance = c.instance AND f.cube_local_id = c.local_id
                 WHERE c.state = $1 AND c.verdict IS NOT NULL AND NOT c.superseded
                   AND ($3::text IS NULL OR coalesce(nullif(c.criteria, ''), $2) = $3)
                 ORDER BY c.station, c.instance, c.local_id, f.camera",
                decided_cubes_sql()
            ),
            [Some(sorted), Some(crate::classify::UNKNOWN_CRITERIA), only],
        )
        .map_err(|e| central.err(&e))?;
    let mut open: Option<InventoryRow> = None;
    let mut last: Option<(String, String, i64)> = None;
    while let Some(r) = rows.next().map_err(|e| central.err(&e))? {
        let key = (r.get::<_, String>(0), r.get::<_, String>(17), r.get::<_, i64>(16));
        if last.as_ref() != Some(&key) {
            if let Some(done) = open.take() {
                each(done);
            }
            let verdict_text: String = r.get(2);
            let verdict = verdict_text.parse::<Verdict>().map_err(|_| FleetError::Data {
                what: format!("cube {}/{}: verdict '{verdict_text}'", key.0, r.get::<_, String>(1)),
            })?;
            let destination = r.get::<_, Option<String>>(4).as_deref().and_then(parse_destination);
            open = Some(InventoryRow {
                station: key.0.clone(),
                cube: crate::station::db::InventoryEntry {
                    uid: r.get(18),
                    label: r.get(1),
                    criteria: r.get(19),
                    verdict,
                    decided: r.get(20),
                    category: r.get::<_, Option<i16>>(3).map(|v| v as u8),
                    destination,
                    faces: Vec::with_capacity(6),
                },
            });
            last = Some(key);
        }
        let quad = match [r.get(10), r.get(11), r.get(12), r.get(13)] {
            [Some(a), Some(b), Some(c), Some(d)] => Some([a, b, c, d]),
            _ => None,
        };
        let face = FaceRecord::from_stored(
            r.get::<_, i16>(5) as u8,
            Some(r.get::<_, i16>(6) as usize),
            &r.get::<_, String>(7),
            r.get::<_, Option<String>>(8).as_deref(),
            r.get::<_, Option<i16>>(9).map(|v| v as u8),
            quad,
            r.get(14),
            r.get(15),
        );
        if let Some(l) = open.as_mut() {
            l.cube.faces.push(face);
        }
    }
    if let Some(done) = open.take() {
        each(done);
    }
    Ok(())
}

/// What a fleet overview shows, refreshed in the background.
#[derive(Clone, Debug, Default)]
pub struct FleetSnapshot {
    pub stations: Vec<StationStatus>,
    pub inventory: Vec<CriteriaBlock>,
    /// Cubes per hour per station between the last two refreshes.
    pub throughput_per_h: Vec<(String, f64)>,
    pub error: Option<String>,
    pub refreshed: Option<Instant>,
}

/// Polls the central database on a `fleet-view` thread (every `every`), for screens that must
/// never wait on it.
pub struct FleetWatch {
    snapshot: Arc<Mutex<FleetSnapshot>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl FleetWatch {
    pub fn start(central: Central, every: Duration) -> std::io::Result<Self> {
        let snapshot = Arc::new(Mutex::new(FleetSnapshot::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let (snap, sp) = (snapshot.clone(), stop.clone());
        let thread = std::thread::Builder::new().name("fleet-view".into()).spawn(move || {
            let mut last: Option<(Instant, Vec<StationStatus>)> = None;
            while !sp.load(Ordering::SeqCst) {
                let now = Instant::now();
                let r = fleet_status(&central).and_then(|s| fleet_inventory(&central, None).map(|i| (s, i)));
                let mut g = snap.lock().unwrap_or_else(|p| p.into_inner());
                match r {
                    Ok((stations, inventory)) => {
                        g.throughput_per_h = match &last {
                            Some((t, prev)) => stations
                                .iter()
                                .map(|s| {
                                    let before = prev.iter().find(|p| p.name == s.name).map(|p| p.cubes).unwrap_or(0);
                                    let h = now.duration_since(*t).as_secs_f64() / 3600.0;
                                    (s.name.clone(), (s.cubes - before) as f64 / h.max(1e-9))
                                })
                                .collect(),
                            None => Vec::new(),
                        };
                        last = Some((now, stations.clone()));
                        g.stations = stations;
                        g.inventory = inventory;
                        g.error = None;
                    }
                    Err(e) => {
                        g.error = Some(e.to_string());
                        if e.is_schema() {
                            // Another schema stays another schema: nothing to retry until a restart.
                            g.refreshed = Some(now);
                            break;
                        }
                    }
                }
                g.refreshed = Some(now);
                drop(g);
                let until = now + every;
                while Instant::now() < until && !sp.load(Ordering::SeqCst) {
                    std::thread::sleep(Duration::from_millis(100));
                }
            }
        })?;
        Ok(Self { snapshot, stop, thread: Some(thread) })
    }

    pub fn snapshot(&self) -> FleetSnapshot {
        self.snapshot.lock().map(|s| s.clone()).unwrap_or_default()
    }
}

impl Drop for FleetWatch {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
