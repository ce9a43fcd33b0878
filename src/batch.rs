//! Headless batch analysis of a folder in the batch input layout (see docs/reference.md): every face
//! analysed on all cores, every cube classified, results streamed to `faces.csv`, `cubes.csv` and
//! `summary.json`. A bad input never stops the batch: it becomes a flagged row.

use crate::analysis::{analyze_face, AnalysisConfig, FaceMeasurement};
use crate::classify::{classify, Criteria, CubeResult, FaceRecord, Verdict};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Instant;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum BatchError {
    #[error("{path}: not a folder")]
    NotAFolder { path: PathBuf },
    #[error("cannot read {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {source}")]
    Csv { path: PathBuf, source: csv::Error },
    #[error("{path}: line {line}: {message}")]
    Manifest { path: PathBuf, line: u64, message: String },
    #[error("cannot start worker threads: {0}")]
    Threads(String),
    #[error(transparent)]
    File(#[from] crate::files::FileError),
}

/// Where a face was imaged, from `manifest.csv`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Placement {
    pub camera: Option<usize>,
    pub platform: Option<usize>,
    pub orientation: Option<u8>,
}

/// One face file found in the folder.
#[derive(Clone, Debug)]
pub struct FaceInput {
    pub face: u8,
    pub path: PathBuf,
    /// Path relative to the batch folder, as written to the outputs.
    pub file: String,
    pub placement: Placement,
    /// Why this face cannot be measured as found (two files for it, a path that is not a regular
    /// file), named in its row instead of a measurement; nothing is chosen silently.
    pub problem: Option<String>,
}

/// One cube folder.
#[derive(Clone, Debug)]
pub struct CubeInput {
    pub id: String,
    pub faces: Vec<FaceInput>,
    /// What is wrong with the cube's input as a whole (a face number outside 1–6, a manifest row
    /// for a face without a file, a camera outside 1–6): each flags the cube with its text.
    pub problems: Vec<String>,
}

/// Parses `faceN` (any case) from a file stem: the number, whatever it is (a face outside 1‥6 is
/// reported, not skipped).
fn face_number(stem: &str) -> Option<u64> {
    let s = stem.to_ascii_lowercase();
    let n = s.strip_prefix("face")?;
    (!n.is_empty() && n.bytes().all(|b| b.is_ascii_digit())).then(|| n.parse().unwrap_or(u64::MAX))
}

#[derive(Debug, Deserialize)]
struct ManifestRow {
    cube_id: String,
    face: u8,
    #[serde(default)]
    camera: Option<usize>,
    #[serde(default)]
    platform: Option<usize>,
    #[serde(default)]
    orientation: Option<u8>,
}

/// `manifest.csv` as read: placement per (cube, face), the line of each row, and the rows' problems
/// per cube (values outside their range: the cube is flagged, the value not used).
#[derive(Debug, Default)]
pub struct Manifest {
    pub placements: HashMap<(String, u8), Placement>,
    pub lines: HashMap<(String, u8), u64>,
    pub problems: BTreeMap<String, Vec<String>>,
}

/// Reads `manifest.csv` when present. A row that does not parse refuses the batch (with its line);
/// a row whose face, camera, platform or orientation is out of range flags its cube.
pub fn read_manifest(dir: &Path) -> Result<Manifest, BatchError> {
    let path = dir.join("manifest.csv");
    if std::fs::symlink_metadata(&path).is_err() {
        return Ok(Manifest::default());
    }
    let text = crate::files::read_text(&path)?;
    parse_manifest(&text, &path)
}

/// `manifest.csv` from its text; `path` names it in messages.
pub fn parse_manifest(text: &str, path: &Path) -> Result<Manifest, BatchError> {
    let path = path.to_path_buf();
    let mut out = Manifest::default();
    let mut r = csv::Reader::from_reader(text.as_bytes());
    let refused = |e: csv::Error| BatchError::Manifest {
        path: path.clone(),
        line: e.position().map(|p| p.line()).unwrap_or(0),
        message: e.to_string(),
    };
    let headers = r.headers().map_err(refused)?.clone();
    let mut rec = csv::StringRecord::new();
    while r.read_record(&mut rec).map_err(refused)? {
        let line = rec.position().map(|p| p.line()).unwrap_or(0);
        let row: ManifestRow = rec.deserialize(Some(&headers)).map_err(|e| BatchError::Manifest {
            path: path.clone(),
            line,
            message: e.to_string(),
        })?;
        let mut bad = |what: String| {
            out.problems.entry(row.cube_id.clone()).or_default().push(format!("manifest.csv line {line}: {what}"))
        };
        let checks = [
            (!(1..=6).contains(&row.face)).then(|| format!("face {} outside 1–6", row.face)),
            row.camera.filter(|c| !(1..=6).contains(c)).map(|c| format!("face {}: camera {c} outside 1–6", row.face)),
            row.platform
                .filter(|p| !(1..=8).contains(p))
                .map(|p| format!("face {}: platform {p} outside 1–8", row.face)),
            row.orientation.filter(|o| *o > 3).map(|o| format!("face {}: orientation {o} outside 0–3", row.face)),
        ];
        let mut ok = true;
        for what in checks.into_iter().flatten() {
            bad(what);
            ok = false;
        }
        let key = (row.cube_id.clone(), row.face);
        if out.lines.contains_key(&key) {
            bad(format!("a second row for face {}", row.face));
            continue;
        }
        out.lines.insert(key.clone(), line);
        if ok {
            out.placements
                .insert(key, Placement { camera: row.camera, platform: row.platform, orientation: row.orientation });
        }
    }
    Ok(out)
}

/// Lists the cube folders of `dir` (sorted), each with its face files. `skip` is left out (the
/// output folder when it lies inside). Every entry named `faceN.*` counts, whatever it is: a
/// folder, a FIFO or a dangling link in a face's place is refused by its kind when it is read,
/// two files for one face are both named, and a face number outside 1–6 flags the cube.
pub fn discover(dir: &Path, skip: Option<&Path>) -> Result<Vec<CubeInput>, BatchError> {
    if !dir.is_dir() {
        return Err(BatchError::NotAFolder { path: dir.to_path_buf() });
    }
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| BatchError::Io { path: path.clone(), source }
    };
    let mut manifest = read_manifest(dir)?;
    let skip = skip.and_then(|s| s.canonicalize().ok());
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io(dir))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .filter(|p| skip.as_ref().is_none_or(|s| p.canonicalize().ok().as_ref() != Some(s)))
        .collect();
    dirs.sort();
    let mut cubes = Vec::with_capacity(dirs.len());
    for d in dirs {
        let id = d.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let mut files: Vec<PathBuf> =
            std::fs::read_dir(&d).map_err(io(&d))?.filter_map(|e| e.ok().map(|e| e.path())).collect();
        files.sort();
        let name_of = |p: &Path| format!("{id}/{}", p.file_name().map(|n| n.to_string_lossy()).unwrap_or_default());
        let mut by_face: BTreeMap<u8, Vec<PathBuf>> = BTreeMap::new();
        let mut problems = manifest.problems.remove(&id).unwrap_or_default();
        for path in files {
            let Some(n) = path.file_stem().and_then(|s| s.to_str()).and_then(face_number) else { continue };
            match u8::try_from(n).ok().filter(|k| (1..=6).contains(k)) {
                Some(face) => by_face.entry(face).or_default().push(path),
                None => problems.push(format!("{}: face number {n} outside 1–6", name_of(&path))),
            }
        }
        let mut faces: Vec<FaceInput> = Vec::new();
        for (face, paths) in by_face {
            let problem = (paths.len() > 1).then(|| {
                let names: Vec<String> = paths.iter().map(|p| name_of(p)).collect();
                format!("{} files for face {face}: {}; keep one", paths.len(), names.join(", "))
            });
            let path = paths[0].clone();
            let placement = manifest.placements.get(&(id.clone(), face)).copied().unwrap_or_default();
            faces.push(FaceInput { face, file: name_of(&path), path, placement, problem });
        }
        if faces.is_empty()
            && problems.is_empty()
            && (d.join("cubes.csv").is_file() || d.join("summary.json").is_file())
        {
            continue; // an earlier run's output folder
        }
        for face in 1..=6u8 {
            if let Some(line) = manifest.lines.get(&(id.clone(), face)) {
                if !faces.iter().any(|f| f.face == face) {
                    problems
                        .push(format!("manifest.csv line {line} names face {face}, which has no face{face}.* file"));
                }
            }
        }
        problems.sort();
        cubes.push(CubeInput { id, faces, problems });
    }
    // Manifest rows for cubes that have no folder: each such cube is reported, none is dropped.
    let found: std::collections::HashSet<&str> = cubes.iter().map(|c| c.id.as_str()).collect();
    let mut orphans: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for ((cube, face), line) in &manifest.lines {
        if !found.contains(cube.as_str()) {
            orphans
                .entry(cube.clone())
                .or_default()
                .push(format!("manifest.csv line {line} names face {face} of {cube}, which has no folder"));
        }
    }
    for (cube, problems) in manifest.problems {
        orphans.entry(cube).or_default().extend(problems);
    }
    for (id, mut problems) in orphans {
        problems.sort();
        cubes.push(CubeInput { id, faces: Vec::new(), problems });
    }
    Ok(cubes)
}

/// Settings of a batch run.
#[derive(Clone, Debug, Serialize)]
pub struct BatchOptions {
    pub dir: PathBuf,
    pub out: PathBuf,
    pub analysis: AnalysisConfig,
    pub criteria: Criteria,
    pub reinspection_pass: bool,
    pub jobs: usize,
    /// Correction applied to every face whose camera and platform the manifest gives.
    #[serde(skip)]
    pub calibration: Option<crate::calibration::Calibration>,
    /// The cameras' lenses (`--lens`): each face is measured through its camera's.
    #[serde(serialize_with = "lens_names")]
    pub lenses: crate::lens::Lenses,
}

/// The lens files of a batch, as `summary.json` names them: camera (or "all") → file.
fn lens_names<S: serde::Serializer>(l: &crate::lens::Lenses, s: S) -> Result<S::Ok, S::Error> {
    let mut map = BTreeMap::new();
    if let Some(a) = &l.all {
        map.insert("all".to_string(), a.name.clone());
    }
    for (c, lens) in &l.cameras {
        map.insert(format!("camera {c}"), lens.name.clone());
    }
    serde::Serialize::serialize(&map, s)
}

/// The analysis of one face file.
#[derive(Clone, Debug)]
pub struct FaceOutcome {
    pub input: FaceInput,
    /// The lens file it was measured through ("" for none).
    pub lens: String,
    /// The measurement, corrected when a calibration is in force.
    pub result: Result<FaceMeasurement, String>,
    /// Raw `[x_hole, y_hole, size_x, size_y]` when a calibration corrected them.
    pub raw: Option<[f64; 4]>,
}

/// Applies a calibration to a measurement in place; returns the raw values it replaced.
pub fn apply_calibration(
    m: &mut FaceMeasurement,
    placement: Placement,
    cal: &crate::calibration::Calibration,
) -> Result<[f64; 4], String> {
    let raw = [m.x_hole_mm, m.y_hole_mm, m.size_x_mm, m.size_y_mm];
    let (Some(camera), Some(platform)) = (placement.camera, placement.platform) else {
        return Err("camera and platform unknown (no manifest.csv row): the calibration cannot be applied".into());
    };
    let key = crate::calibration::ConfigKey { camera, platform, orientation: m.orientation };
    let c = cal.correct(key, raw).ok_or_else(|| format!("{key} is not calibrated"))?;
    m.x_hole_mm = c[0];
    m.y_hole_mm = c[1];
    m.size_x_mm = c[2];
    m.size_y_mm = c[3];
    Ok(raw)
}

/// Loads and analyses one face; every failure becomes a message naming the problem.
pub fn analyze_file(input: &FaceInput, cfg: &AnalysisConfig) -> Result<FaceMeasurement, String> {
    if let Some(p) = &input.problem {
        return Err(p.clone());
    }
    let frame = crate::codec::read_gray(&input.path, &cfg.limits).map_err(|e| e.to_string())?;
    let result = analyze_face(&frame, cfg).map_err(|e| e.to_string());
    crate::codec::recycle(frame);
    result
}

/// One row of `faces.csv`.
#[derive(Debug, Serialize, Deserialize, Default, Clone)]
pub struct FaceRow {
    pub cube_id: String,
    pub face: u8,
    pub file: String,
    pub status: String,
    pub reason: String,
    pub x_hole_mm: Option<f64>,
    pub y_hole_mm: Option<f64>,
    pub size_x_mm: Option<f64>,
    pub size_y_mm: Option<f64>,
    pub extent_x_mm: Option<f64>,
    pub extent_y_mm: Option<f64>,
    pub p_bump: Option<f64>,
    pub hole_d_mm: Option<f64>,
    pub tilt_deg: Option<f64>,
    pub orientation: Option<u8>,
    pub camera: Option<usize>,
    pub platform: Option<usize>,
    pub edge_rms_px: Option<f64>,
    pub circle_rms_px: Option<f64>,
    /// Raw values beside the corrected ones when a calibration was applied.
    pub x_hole_raw_mm: Option<f64>,
    pub y_hole_raw_mm: Option<f64>,
    pub size_x_raw_mm: Option<f64>,
    pub size_y_raw_mm: Option<f64>,
    /// The lens file the face was measured through (empty: none).
    #[serde(default)]
    pub lens: String,
}

impl FaceRow {
    fn of(cube_id: &str, o: &FaceOutcome) -> Self {
        let base = FaceRow {
            lens: o.lens.clone(),
            cube_id: cube_id.to_string(),
            face: o.input.face,
            file: o.input.file.clone(),
            camera: o.input.placement.camera,
            platform: o.input.placement.platform,
            ..Default::default()
        };
        let r = |v: f64| (v * 1e5).round() / 1e5;
        match &o.result {
            Ok(m) => FaceRow {
                status: "ok".into(),
                x_hole_mm: Some(r(m.x_hole_mm)),
                y_hole_mm: Some(r(m.y_hole_mm)),
                size_x_mm: Some(r(m.size_x_mm)),
                size_y_mm: Some(r(m.size_y_mm)),
                extent_x_mm: Some(r(m.extent_x_mm)),
                extent_y_mm: Some(r(m.extent_y_mm)),
                p_bump: Some((m.p_bump * 1e4).round() / 1e4),
                hole_d_mm: Some(r(m.hole_d_mm)),
                tilt_deg: Some((m.tilt_rad.to_degrees() * 1e4).round() / 1e4),
                orientation: Some(m.orientation),
                edge_rms_px: Some((m.quality.edge_rms_px.iter().sum::<f64>() / 4.0 * 1e4).round() / 1e4),
                circle_rms_px: Some((m.quality.circle_rms_px * 1e4).round() / 1e4),
                x_hole_raw_mm: o.raw.map(|q| r(q[0])),
                y_hole_raw_mm: o.raw.map(|q| r(q[1])),
                size_x_raw_mm: o.raw.map(|q| r(q[2])),
                size_y_raw_mm: o.raw.map(|q| r(q[3])),
                ..base
            },
            Err(e) => FaceRow { status: "error".into(), reason: e.clone(), ..base },
        }
    }
}

/// One row of `cubes.csv`.
#[derive(Debug, Serialize, Deserialize, Clone)]
pub struct CubeRow {
    pub cube_id: String,
    pub verdict: String,
    pub reasons: String,
    pub z_face: Option<u8>,
    pub category: Option<u8>,
}

impl From<&CubeResult> for CubeRow {
    fn from(c: &CubeResult) -> Self {
        CubeRow {
            cube_id: c.cube_id.clone(),
            verdict: c.verdict.to_string(),
            reasons: c.reasons.iter().map(|r| r.text.as_str()).collect::<Vec<_>>().join("; "),
            z_face: c.z_face,
            category: c.category,
        }
    }
}

/// Counts and settings of a finished batch (`summary.json`).
#[derive(Debug, Serialize, Clone)]
pub struct BatchSummary {
    pub version: String,
    pub cubes: usize,
    pub faces: usize,
    pub faces_ok: usize,
    pub faces_failed: usize,
    pub missing_faces: usize,
    pub verdicts: BTreeMap<String, usize>,
    pub reasons: BTreeMap<String, usize>,
    pub categories: BTreeMap<u8, usize>,
    pub elapsed_s: f64,
    pub faces_per_s: f64,
    /// The process's peak resident memory at the end of the batch (Linux), MB.
    pub peak_memory_mb: Option<f64>,
    pub settings: BatchOptions,
    /// Header of the calibration applied, if any.
    pub calibration: Option<crate::calibration::CalibrationInfo>,
}

impl BatchSummary {
    /// One paragraph for the end of a run.
    pub fn paragraph(&self) -> String {
        let v = |k: &str| self.verdicts.get(k).copied().unwrap_or(0);
        let mut reasons: Vec<(&String, &usize)> = self.reasons.iter().collect();
        reasons.sort_by(|a, b| b.1.cmp(a.1));
        let top: Vec<String> = reasons.iter().take(4).map(|(k, n)| format!("{k} {n}")).collect();
        format!(
            "{} cubes ({} faces, {} unusable, {} missing) in {:.1} s, {:.1} faces/s: {} acceptable, {} reinspect, {} defective{}{}. Results in {}.",
            self.cubes,
            self.faces,
            self.faces_failed,
            self.missing_faces,
            self.elapsed_s,
            self.faces_per_s,
            v("acceptable"),
            v("reinspect"),
            v("defective"),
            if top.is_empty() { String::new() } else { format!("; most frequent reasons: {}", top.join(", ")) },
            if self.settings.reinspection_pass { " (reinspection pass: reinspect counted as defective)" } else { "" },
            self.settings.out.display()
        )
    }

    /// Exit code: 0 when every face was usable, 1 otherwise.
    pub fn exit_code(&self) -> u8 {
        if self.faces_failed > 0 || self.missing_faces > 0 {
            1
        } else {
            0
        }
    }
}

/// The process's peak resident set (`VmHWM` of `/proc/self/status`), MB.
pub fn peak_memory_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let kb: f64 =
        status.lines().find_map(|l| l.strip_prefix("VmHWM:"))?.trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kb / 1024.0)
}

/// A cube whose input has problems is not judged on what was found: each problem becomes a reason
/// (`input`) and the cube goes to reinspection (defective in the second look), without a category.
fn flag_input_problems(result: &mut CubeResult, problems: &[String], second_look: bool) {
    if problems.is_empty() {
        return;
    }
    let verdict = if second_look { Verdict::Defective } else { Verdict::Reinspect };
    for p in problems {
        result.reasons.push(crate::classify::Reason { verdict, key: "input".into(), text: p.clone() });
    }
    result.verdict = result.verdict.max(verdict);
    result.category = None;
}

/// Cubes analysed together before their rows are written. Frames live only inside a worker (one
/// per worker at a time); a chunk holds just the measurements, so it can be large enough that the
/// wait for a chunk's last face (one worker idle) costs under 1 % of the run.
const CHUNK_CUBES: usize = 32;

/// Runs a batch; `progress(done, total)` is called after each face.
pub fn run(opts: &BatchOptions, progress: &(dyn Fn(usize, usize) + Sync)) -> Result<BatchSummary, BatchError> {
    let started = Instant::now();
    std::fs::create_dir_all(&opts.out).map_err(|source| BatchError::Io { path: opts.out.clone(), source })?;
    let cubes = discover(&opts.dir, Some(&opts.out))?;
    let total: usize = cubes.iter().map(|c| c.faces.len()).sum();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(opts.jobs)
        .thread_name(|i| format!("batch-worker-{i}"))
        .build()
        .map_err(|e| BatchError::Threads(e.to_string()))?;
    if pool.current_num_threads() > 1 {
        // One face per worker keeps the cores busy (`jobs` 0 means one worker per core); OpenCV's
        // own threads would compete with them.
        crate::cv::set_threads(1).map_err(|e| BatchError::Threads(e.to_string()))?;
    }
    let csv_err = |path: PathBuf| move |source| BatchError::Csv { path: path.clone(), source };
    let faces_path = opts.out.join("faces.csv");
    let cubes_path = opts.out.join("cubes.csv");
    let mut faces_w = csv::Writer::from_path(&faces_path).map_err(csv_err(faces_path.clone()))?;
    let mut cubes_w = csv::Writer::from_path(&cubes_path).map_err(csv_err(cubes_path.clone()))?;
    let done = std::sync::atomic::AtomicUsize::new(0);
    let mut summary = BatchSummary {
        version: crate::VERSION.to_string(),
        cubes: cubes.len(),
        faces: total,
        faces_ok: 0,
        faces_failed: 0,
        missing_faces: 0,
        verdicts: BTreeMap::new(),
        reasons: BTreeMap::new(),
        categories: BTreeMap::new(),
        elapsed_s: 0.0,
        faces_per_s: 0.0,
        peak_memory_mb: None,
        settings: opts.clone(),
        calibration: opts.calibration.as_ref().map(|c| c.calibration.clone()),
    };
    for verdict in [Verdict::Acceptable, Verdict::Reinspect, Verdict::Defective] {
        summary.verdicts.insert(verdict.to_string(), 0);
    }
    // The analysis of each camera's faces (index 0: camera unknown), through its lens.
    let analysis = opts.analysis.through_lenses(&opts.lenses);
    for chunk in cubes.chunks(CHUNK_CUBES) {
        let jobs: Vec<(usize, &FaceInput)> =
            chunk.iter().enumerate().flat_map(|(i, c)| c.faces.iter().map(move |f| (i, f))).collect();
        let outcomes: Vec<(usize, FaceOutcome)> = pool.install(|| {
            jobs.par_iter()
                .map(|(i, f)| {
                    let cfg = &analysis[f.placement.camera.filter(|c| (1..=6).contains(c)).unwrap_or(0)];
                    let mut result = analyze_file(f, cfg);
                    let mut raw = None;
                    if let (Ok(m), Some(cal)) = (&mut result, &opts.calibration) {
                        match apply_calibration(m, f.placement, cal) {
                            Ok(r) => raw = Some(r),
                            Err(e) => result = Err(e),
                        }
                    }
                    let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                    progress(n, total);
                    (*i, FaceOutcome { input: (*f).clone(), lens: cfg.lens_name().to_string(), result, raw })
                })
                .collect()
        });
        for (i, cube) in chunk.iter().enumerate() {
            let mine: Vec<&FaceOutcome> = outcomes.iter().filter(|(k, _)| *k == i).map(|(_, o)| o).collect();
            for o in &mine {
                faces_w.serialize(FaceRow::of(&cube.id, o)).map_err(csv_err(faces_path.clone()))?;
                if o.result.is_ok() {
                    summary.faces_ok += 1;
                } else {
                    summary.faces_failed += 1;
                }
            }
            for label in 1..=6u8 {
                if !cube.faces.iter().any(|f| f.face == label) {
                    summary.missing_faces += 1;
                    let row = FaceRow {
                        cube_id: cube.id.clone(),
                        face: label,
                        status: "missing".into(),
                        reason: format!("no face{label}.* file"),
                        ..Default::default()
                    };
                    faces_w.serialize(row).map_err(csv_err(faces_path.clone()))?;
                }
            }
            let records: Vec<FaceRecord> = mine
                .iter()
                .map(|o| FaceRecord { face: o.input.face, camera: o.input.placement.camera, result: o.result.clone() })
                .collect();
            let mut result = classify(&cube.id, &records, &opts.criteria, opts.reinspection_pass);
            flag_input_problems(&mut result, &cube.problems, opts.reinspection_pass);
            *summary.verdicts.entry(result.verdict.to_string()).or_insert(0) += 1;
            for r in &result.reasons {
                *summary.reasons.entry(r.key.clone()).or_insert(0) += 1;
            }
            if let Some(c) = result.category {
                *summary.categories.entry(c).or_insert(0) += 1;
            }
            cubes_w.serialize(CubeRow::from(&result)).map_err(csv_err(cubes_path.clone()))?;
        }
        faces_w.flush().map_err(|source| BatchError::Io { path: faces_path.clone(), source })?;
        cubes_w.flush().map_err(|source| BatchError::Io { path: cubes_path.clone(), source })?;
    }
    summary.elapsed_s = started.elapsed().as_secs_f64();
    summary.faces_per_s = total as f64 / summary.elapsed_s.max(1e-9);
    summary.peak_memory_mb = peak_memory_mb();
    let json_path = opts.out.join("summary.json");
    let json = serde_json::to_string_pretty(&summary).unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"));
    crate::config::write_atomic(&json_path, json.as_bytes())
        .map_err(|source| BatchError::Io { path: json_path, source })?;
    Ok(summary)
}

impl FaceRow {
    /// The face as the classifier sees it, rebuilt from a `faces.csv` row.
    pub fn to_record(&self) -> FaceRecord {
        let result = match (self.status.as_str(), self.x_hole_mm, self.y_hole_mm, self.size_x_mm, self.size_y_mm) {
            ("ok", Some(x), Some(y), Some(sx), Some(sy)) => Ok(FaceMeasurement {
                x_hole_mm: x,
                y_hole_mm: y,
                size_x_mm: sx,
                size_y_mm: sy,
                extent_x_mm: self.extent_x_mm.unwrap_or(sx),
                extent_y_mm: self.extent_y_mm.unwrap_or(sy),
                p_bump: self.p_bump.unwrap_or(0.0),
                hole_d_mm: self.hole_d_mm.unwrap_or(0.0),
                tilt_rad: self.tilt_deg.unwrap_or(0.0).to_radians(),
                orientation: self.orientation.unwrap_or(0),
                ..Default::default()
            }),
            ("ok", ..) => Err("incomplete measurement row".to_string()),
            _ => Err(if self.reason.is_empty() { self.status.clone() } else { self.reason.clone() }),
        };
        FaceRecord { face: self.face, camera: self.camera, result }
    }
}

/// Groups `faces.csv` rows into per-cube face records, in file order.
pub fn records_by_cube(rows: &[FaceRow]) -> Vec<Vec<FaceRecord>> {
    let mut order: Vec<&str> = Vec::new();
    let mut map: HashMap<&str, Vec<FaceRecord>> = HashMap::new();
    for r in rows {
        if !map.contains_key(r.cube_id.as_str()) {
            order.push(&r.cube_id);
        }
        if r.status != "missing" {
            map.entry(&r.cube_id).or_default().push(r.to_record());
        } else {
            map.entry(&r.cube_id).or_default();
        }
    }
    order.iter().map(|id| map.remove(id).unwrap_or_default()).collect()
}
