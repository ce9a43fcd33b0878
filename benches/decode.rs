//! Decoding against analysing: faces per second, on all cores, of
//!
//! - OpenCV's `imread` alone, as `cv2.imread(path)` calls it (`IMREAD_COLOR`) and as stored
//!   (`IMREAD_UNCHANGED`): the reference;
//! - the product's codec alone (`codec::read_gray`);
//! - `batch::run`, which decodes, measures, classifies and writes the results,
//!
//! on the same files: standard 8-megapixel faces (3264 × 2448, 15 µm/px) rendered as PNG and as
//! JPEG of quality 95. Prints a table and the ratio `batch ÷ imread` per format. When Python's `cv2`
//! is installed (`pip install opencv-python-headless`), `cv2.imread` itself is timed too, on a pool
//! of as many threads as cores.
//!
//! `cargo bench --bench decode [-- CUBES]` (default 12 cubes, 72 faces per format).

use cubeqc::analysis::AnalysisConfig;
use cubeqc::batch::{self, BatchOptions};
use cubeqc::classify::Criteria;
use cubeqc::cv::{imread_only, ImreadMode};
use cubeqc::sim::dataset::{simulate, SimulateOptions};
use cubeqc::sim::SimConfig;
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::time::Instant;

fn faces(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for d in std::fs::read_dir(dir).expect("set folder").flatten() {
        if d.path().is_dir() {
            for f in std::fs::read_dir(d.path()).expect("cube folder").flatten() {
                if f.file_name().to_string_lossy().starts_with("face") {
                    out.push(f.path());
                }
            }
        }
    }
    out.sort();
    out
}

/// Best of three passes over the files, in faces per second (the first pass also warms the page
/// cache).
fn rate(files: &[PathBuf], f: impl Fn(&Path) + Sync) -> f64 {
    (0..3)
        .map(|_| {
            let t = Instant::now();
            files.par_iter().for_each(|p| f(p));
            files.len() as f64 / t.elapsed().as_secs_f64()
        })
        .fold(0.0, f64::max)
}

fn python_cv2(dir: &Path, threads: usize) -> Option<f64> {
    let script = r#"
import cv2, glob, sys, time
from concurrent.futures import ThreadPoolExecutor
files = sorted(glob.glob(sys.argv[1] + "/*/face*.*"))
cv2.setNumThreads(1)
best = 0.0
for _ in range(3):
    t = time.perf_counter()
    with ThreadPoolExecutor(int(sys.argv[2])) as ex:
        list(ex.map(lambda f: cv2.imread(f).shape, files))
    best = max(best, len(files) / (time.perf_counter() - t))
print(best)
"#;
    let out = std::process::Command::new("python3")
        .args(["-c", script])
        .arg(dir)
        .arg(threads.to_string())
        .stderr(std::process::Stdio::null())
        .output()
        .ok()?;
    String::from_utf8_lossy(&out.stdout).trim().parse().ok()
}

fn main() {
    // `cargo bench` passes `--bench`; `cargo test --all-targets` runs this once without it, as a
    // smoke test on one cube.
    let benching = std::env::args().any(|a| a == "--bench");
    let cubes: usize = std::env::args().skip(1).find_map(|a| a.parse().ok()).unwrap_or(if benching { 12 } else { 1 });
    let threads = rayon::current_num_threads();
    let tmp = tempfile::tempdir().expect("temporary folder");
    println!("decode vs analysis: {cubes} cubes per format, 3264×2448 at 15 µm/px, {threads} threads");
    println!(
        "{:<6} {:>14} {:>14} {:>12} {:>12} {:>10} {:>10}",
        "format", "imread colour", "imread as-is", "codec", "batch", "ratio col", "ratio as-is"
    );
    for (name, quality) in [("png", None), ("jpeg95", Some(95u8))] {
        let dir = tmp.path().join(name);
        simulate(
            &SimulateOptions { cubes, seed: 11, out: dir.clone(), jpeg_quality: quality },
            &SimConfig::default(),
            &|| {},
        )
        .expect("render the set");
        let files = faces(&dir);
        let colour = rate(&files, |p| {
            imread_only(p, ImreadMode::Color).expect("OpenCV decodes the face");
        });
        let as_is = rate(&files, |p| {
            imread_only(p, ImreadMode::Unchanged).expect("OpenCV decodes the face");
        });
        let codec = rate(&files, |p| {
            let f = cubeqc::codec::read_gray(p, &Default::default()).expect("the codec decodes the face");
            cubeqc::codec::recycle(f);
        });
        let opts = BatchOptions {
            dir: dir.clone(),
            out: tmp.path().join(format!("{name}-out")),
            analysis: AnalysisConfig::default(),
            criteria: Criteria::default(),
            reinspection_pass: false,
            jobs: threads,
            calibration: None,
            lenses: Default::default(),
        };
        let batch = (0..3)
            .map(|_| {
                let s = batch::run(&opts, &|_, _| {}).expect("batch run");
                assert_eq!(s.faces_failed, 0, "every face of the set is measured");
                s.faces as f64 / s.elapsed_s
            })
            .fold(0.0, f64::max);
        println!(
            "{:<6} {:>12.1}/s {:>12.1}/s {:>10.1}/s {:>10.1}/s {:>10.2} {:>10.2}",
            name,
            colour,
            as_is,
            codec,
            batch,
            batch / colour,
            batch / as_is
        );
        if let Some(cv2) = python_cv2(&dir, threads) {
            println!(
                "{:<6} cv2.imread (Python, {threads} threads): {cv2:.1}/s, ratio batch ÷ cv2.imread {:.2}",
                name,
                batch / cv2
            );
        }
    }
}
