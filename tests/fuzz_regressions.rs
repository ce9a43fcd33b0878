//! Every input the fuzzers found a crash with (`fuzz/regressions/TARGET/`) and every seed of their
//! corpus (`fuzz/corpus/TARGET/`), run through the same parsers as the fuzz targets, without the
//! product's panic guards: each must come back as a value or an error.

use std::path::{Path, PathBuf};

fn inputs(target: &str) -> Vec<(PathBuf, Vec<u8>)> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz");
    let mut out = Vec::new();
    for dir in ["regressions", "corpus"] {
        let Ok(entries) = std::fs::read_dir(root.join(dir).join(target)) else { continue };
        for e in entries {
            let p = e.unwrap().path();
            out.push((p.clone(), std::fs::read(&p).unwrap()));
        }
    }
    out.sort();
    out
}

#[test]
fn codec_inputs_decode_or_are_refused() {
    let all = inputs("codec");
    assert!(all.len() >= 10, "the corpus and the regressions are there");
    for (path, bytes) in all {
        let name = path.display().to_string();
        let r = cubeqc::codec::decode_unguarded(&bytes, &name, &cubeqc::codec::Limits::default());
        if path.to_string_lossy().contains("regressions") {
            let e = r.expect_err("a crafted file is refused").to_string();
            assert!(e.contains("corrupt PNG"), "{name}: {e}");
        } else {
            let f = r.unwrap_or_else(|e| panic!("{name}: a seed decodes: {e}"));
            assert_eq!((f.width(), f.height()), (48, 36), "{name}");
        }
    }
}

#[test]
fn board_lines_parse_or_are_refused() {
    for (path, bytes) in inputs("board") {
        let text = String::from_utf8(bytes).unwrap();
        for line in text.lines() {
            cubeqc::hardware::board::parse(line).unwrap_or_else(|e| panic!("{}: {line}: {e}", path.display()));
        }
    }
}

#[test]
fn xarm_frames_and_reports_decode() {
    use cubeqc::hardware::xarm::protocol as p;
    for (path, bytes) in inputs("xarm") {
        let name = path.display().to_string();
        if name.ends_with("report.bin") {
            assert!(p::decode_report(&bytes).is_some(), "{name}");
            continue;
        }
        let mut buf = bytes.as_slice();
        let mut frames = 0;
        while let Some(n) = p::frame_len(buf).unwrap() {
            assert!(p::decode_request(&buf[..n]).is_ok() || p::decode_response(&buf[..n]).is_ok(), "{name}");
            buf = &buf[n..];
            frames += 1;
        }
        assert_eq!((frames, buf.len()), (2, 0), "{name}: two whole frames");
    }
}

#[test]
fn tables_and_configurations_load() {
    for (path, bytes) in inputs("tables") {
        cubeqc::compare::parse_table(&bytes, &path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    }
    let configs = inputs("configs");
    assert_eq!(configs.len(), 4);
    for (path, bytes) in configs {
        let text = String::from_utf8(bytes).unwrap();
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        let ok = match name.as_str() {
            "station.toml" => cubeqc::config::parse_toml::<cubeqc::station::StationConfig>(&text, &name).is_ok(),
            "analysis.toml" => cubeqc::config::parse_toml::<cubeqc::analysis::AnalysisConfig>(&text, &name).is_ok(),
            "criteria.toml" => cubeqc::config::parse_toml::<cubeqc::classify::Criteria>(&text, &name).is_ok(),
            "sim.toml" => cubeqc::config::parse_toml::<cubeqc::sim::SimConfig>(&text, &name).is_ok(),
            _ => false,
        };
        assert!(ok, "{name}");
    }
}
