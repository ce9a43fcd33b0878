//! Hostile and unusual inputs to the batch, through the real binary: headers that claim gigapixels,
//! paths that are not files, two files for one face, face numbers and manifest rows out of range,
//! and every image layout a camera or an archive writes, written by ImageMagick (not by the
//! product's decoders). Needs ImageMagick's `convert` (`bash setup.sh test` installs it).

use cubeqc::sim::dataset::{simulate, SimulateOptions};
use cubeqc::sim::SimConfig;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

fn cubeqc() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cubeqc"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

fn rows(path: &Path) -> Vec<HashMap<String, String>> {
    let mut r = csv::Reader::from_path(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    r.deserialize().map(|x| x.unwrap()).collect()
}

fn num(r: &HashMap<String, String>, k: &str) -> f64 {
    r[k].parse().unwrap_or_else(|_| panic!("{k} = {:?} in {r:?}", r[k]))
}

/// Two simulated cubes of valid faces (8-bit grey PNG) in `dir/set`; returns the set.
fn valid_set(dir: &Path) -> PathBuf {
    let set = dir.join("set");
    let mut cfg = SimConfig::default();
    cfg.defects.bump_cube_fraction = 0.0;
    simulate(&SimulateOptions { cubes: 2, seed: 21, out: set.clone(), jpeg_quality: None }, &cfg, &|| {}).unwrap();
    set
}

/// A copy of cube `from`'s six faces as a new cube folder.
fn cube_from(set: &Path, from: &str, name: &str) -> PathBuf {
    let d = set.join(name);
    std::fs::create_dir_all(&d).unwrap();
    for f in 1..=6 {
        std::fs::copy(set.join(from).join(format!("face{f}.png")), d.join(format!("face{f}.png"))).unwrap();
    }
    d
}

fn png_chunk(kind: &[u8; 4], data: &[u8]) -> Vec<u8> {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in kind.iter().chain(data) {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 == 1 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
        }
    }
    let mut out = (data.len() as u32).to_be_bytes().to_vec();
    out.extend_from_slice(kind);
    out.extend_from_slice(data);
    out.extend_from_slice(&(!crc).to_be_bytes());
    out
}

/// A PNG whose header claims 60 000 × 60 000 grey pixels, followed by 4 MB of compressed zeros.
fn huge_png() -> Vec<u8> {
    let mut ihdr = 60_000u32.to_be_bytes().to_vec();
    ihdr.extend_from_slice(&60_000u32.to_be_bytes());
    ihdr.extend_from_slice(&[8, 0, 0, 0, 0]);
    let mut bytes = b"\x89PNG\r\n\x1a\n".to_vec();
    bytes.extend(png_chunk(b"IHDR", &ihdr));
    // Stored (uncompressed) deflate blocks of zeros: valid data the decoder would inflate.
    let mut z = vec![0x78, 0x01];
    for _ in 0..64 {
        z.extend_from_slice(&[0x00, 0xFF, 0xFF, 0x00, 0x00]);
        z.extend(std::iter::repeat_n(0u8, 0xFFFF));
    }
    bytes.extend(png_chunk(b"IDAT", &z));
    bytes.extend(png_chunk(b"IEND", &[]));
    bytes
}

/// A JPEG of under 1 kB whose frame header claims 65 000 × 65 000 pixels.
fn huge_jpeg(from: &Path) -> Vec<u8> {
    let out = Command::new("convert").arg(from).args(["-resize", "16x16!", "jpg:-"]).output().unwrap();
    assert!(out.status.success(), "convert: {}", String::from_utf8_lossy(&out.stderr));
    let mut bytes = out.stdout;
    let sof = bytes.windows(2).position(|w| w[0] == 0xFF && (w[1] == 0xC0 || w[1] == 0xC2)).unwrap();
    bytes[sof + 5..sof + 7].copy_from_slice(&65_000u16.to_be_bytes());
    bytes[sof + 7..sof + 9].copy_from_slice(&65_000u16.to_be_bytes());
    bytes
}

#[test]
fn hostile_files_are_flagged_by_name_and_cause_within_bounded_memory() {
    let dir = tempfile::tempdir().unwrap();
    let set = valid_set(dir.path());
    let src = "cube00001";
    // Gigapixel claims.
    let c = cube_from(&set, src, "h1-huge-png");
    std::fs::write(c.join("face1.png"), huge_png()).unwrap();
    let c = cube_from(&set, src, "h2-huge-jpeg");
    std::fs::remove_file(c.join("face2.png")).unwrap();
    std::fs::write(c.join("face2.jpg"), huge_jpeg(&set.join(src).join("face1.png"))).unwrap();
    // Two different files for one face.
    let c = cube_from(&set, src, "h3-two-files");
    std::fs::copy(set.join("cube00002/face1.png"), c.join("face1.jpg")).unwrap();
    // An empty file, a folder, a FIFO and a dangling link in faces' places.
    let c = cube_from(&set, src, "h4-not-files");
    std::fs::write(c.join("face2.png"), b"").unwrap();
    std::fs::remove_file(c.join("face3.png")).unwrap();
    std::fs::create_dir(c.join("face3.png")).unwrap();
    std::fs::remove_file(c.join("face4.png")).unwrap();
    assert!(Command::new("mkfifo").arg(c.join("face4.png")).status().unwrap().success());
    std::fs::remove_file(c.join("face5.png")).unwrap();
    std::os::unix::fs::symlink(c.join("gone.png"), c.join("face5.png")).unwrap();
    // A face number outside 1–6.
    let c = cube_from(&set, src, "h5-face7");
    std::fs::copy(c.join("face1.png"), c.join("face7.png")).unwrap();
    // Manifest rows: a camera outside 1–6, a face without a file, a cube without a folder.
    std::fs::write(
        set.join("manifest.csv"),
        "cube_id,face,camera,platform,orientation\n\
         h6-manifest,1,9,1,0\n\
         h6-manifest,2,2,1,0\n\
         no-such-cube,1,1,1,0\n",
    )
    .unwrap();
    let c = cube_from(&set, src, "h6-manifest");
    std::fs::remove_file(c.join("face2.png")).unwrap();

    let out = cubeqc().arg("--batch").arg(&set).args(["--jobs", "2"]).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    let faces = rows(&set.join("results/faces.csv"));
    let reason = |cube: &str, f: &str| {
        let r = faces.iter().find(|r| r["cube_id"] == cube && r["face"] == f).unwrap_or_else(|| panic!("{cube} {f}"));
        assert_ne!(r["status"], "ok", "{cube} face {f}");
        r["reason"].clone()
    };
    let r = reason("h1-huge-png", "1");
    assert!(
        r.contains("h1-huge-png/face1.png") && r.contains("60000 × 60000") && r.contains("limits.max_pixels"),
        "{r}"
    );
    let r = reason("h2-huge-jpeg", "2");
    assert!(r.contains("face2.jpg") && r.contains("65000 × 65000"), "{r}");
    let r = reason("h3-two-files", "1");
    assert_eq!(r, "2 files for face 1: h3-two-files/face1.jpg, h3-two-files/face1.png; keep one");
    assert!(reason("h4-not-files", "2").ends_with("h4-not-files/face2.png is empty (0 bytes)"));
    assert!(reason("h4-not-files", "3").ends_with("h4-not-files/face3.png is a folder, not a file"));
    assert!(reason("h4-not-files", "4").ends_with("h4-not-files/face4.png is a named pipe (FIFO), not a file"));
    assert!(reason("h4-not-files", "5").ends_with("face5.png is a link to nothing (its target does not exist)"));
    assert!(!faces.iter().any(|r| r["reason"].contains("Assertion failed")), "no library assertion text");

    let cubes = rows(&set.join("results/cubes.csv"));
    let cube = |id: &str| cubes.iter().find(|c| c["cube_id"] == id).unwrap_or_else(|| panic!("{id} lost")).clone();
    assert_eq!(cube("cube00001")["verdict"], "acceptable", "the valid cube is measured");
    for id in ["h1-huge-png", "h2-huge-jpeg", "h3-two-files", "h4-not-files", "h5-face7", "h6-manifest", "no-such-cube"]
    {
        let c = cube(id);
        assert_eq!(c["verdict"], "reinspect", "{c:?}");
        assert!(c["category"].is_empty(), "{c:?}");
    }
    assert!(cube("h5-face7")["reasons"].contains("h5-face7/face7.png: face number 7 outside 1–6"));
    let m = cube("h6-manifest")["reasons"].clone();
    assert!(m.contains("manifest.csv line 2: face 1: camera 9 outside 1–6"), "{m}");
    assert!(m.contains("manifest.csv line 3 names face 2, which has no face2.* file"), "{m}");
    let m = cube("no-such-cube")["reasons"].clone();
    assert!(m.contains("manifest.csv line 4 names face 1 of no-such-cube, which has no folder"), "{m}");

    // Memory: the batch read the size claims, not the pixels.
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(set.join("results/summary.json")).unwrap()).unwrap();
    let peak_mb = summary["peak_memory_mb"].as_f64().expect("the summary gives the peak memory");
    assert!(peak_mb > 10.0 && peak_mb < 2048.0, "peak {peak_mb} MB");
}

#[test]
fn every_layout_a_camera_or_an_archive_writes_is_measured_alike() {
    let dir = tempfile::tempdir().unwrap();
    let set = valid_set(dir.path());
    std::fs::remove_dir_all(set.join("cube00002")).unwrap();
    std::fs::remove_file(set.join("manifest.csv")).unwrap();
    // (folder, extension, ImageMagick options, tolerance in mm against the 8-bit grey PNG).
    let lossless = 0.0002;
    let lossy = 0.004;
    let layouts: &[(&str, &str, &[&str], f64)] = &[
        ("png-grey16", "png", &["-depth", "16"], lossless),
        ("png-grey-alpha", "png", &["-alpha", "on", "-define", "png:color-type=4"], lossless),
        ("png-palette", "png", &["-type", "Palette", "PNG8:"], lossless),
        ("png-rgb", "png", &["-type", "TrueColor", "-define", "png:color-type=2"], lossless),
        ("png-rgba", "png", &["-type", "TrueColorAlpha", "-define", "png:color-type=6"], lossless),
        ("png-interlaced", "png", &["-interlace", "PNG"], lossless),
        ("jpeg-baseline", "jpg", &["-quality", "95"], lossy),
        ("jpeg-progressive", "jpg", &["-quality", "95", "-interlace", "JPEG"], lossy),
        ("jpeg-rgb", "jpg", &["-quality", "95", "-type", "TrueColor"], lossy),
        ("jpeg-cmyk", "jpg", &["-quality", "95", "-colorspace", "CMYK"], lossy),
        ("tiff-8", "tif", &["-depth", "8", "-compress", "lzw"], lossless),
        ("tiff-16", "tif", &["-depth", "16"], lossless),
        ("bmp", "bmp", &["-type", "Grayscale"], lossless),
    ];
    // Each layout's cube has face 1 in that layout (faces 2–6 stay 8-bit grey PNG).
    for (name, ext, opts, _) in layouts {
        let d = cube_from(&set, "cube00001", name);
        std::fs::remove_file(d.join("face1.png")).unwrap();
        for f in 1..=1 {
            let src = set.join("cube00001").join(format!("face{f}.png"));
            // PNG8: and friends are output prefixes: they go on the file name.
            let (prefix, opts): (Vec<&str>, Vec<&str>) = opts.iter().partition(|o| o.ends_with(':'));
            let target = format!("{}{}", prefix.concat(), d.join(format!("face{f}.{ext}")).display());
            let out = Command::new("convert").arg(&src).args(&opts).arg(&target).output().unwrap();
            assert!(out.status.success(), "convert {name}: {}", String::from_utf8_lossy(&out.stderr));
        }
    }
    let out = cubeqc().arg("--batch").arg(&set).output().unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
    let faces = rows(&set.join("results/faces.csv"));
    let face =
        |cube: &str, f: u8| faces.iter().find(|r| r["cube_id"] == cube && r["face"] == f.to_string()).unwrap().clone();
    for (name, _, _, tol) in layouts {
        for f in 1..=1u8 {
            let (r, reference) = (face(name, f), face("cube00001", f));
            assert_eq!(r["status"], "ok", "{name} face {f}: {}", r["reason"]);
            for k in ["x_hole_mm", "y_hole_mm", "size_x_mm", "size_y_mm"] {
                let d = (num(&r, k) - num(&reference, k)).abs();
                assert!(d <= *tol, "{name} face {f} {k}: {d} mm from the 8-bit grey PNG");
            }
        }
    }
}
