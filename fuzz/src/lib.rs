//! What every fuzz target shares: each feeds the fuzzer's bytes to one parser of the product,
//! which must answer with a value or an error — never a panic, a hang or an allocation the input's
//! own size does not justify. A crash found here becomes a unit test next to the parser.

/// The image decoding path of a batch face (PNG, JPEG, anything else through OpenCV), with the
/// default limits.
pub fn codec(data: &[u8]) {
    let _ = cubeqc::codec::decode_unguarded(data, "fuzz", &cubeqc::codec::Limits::default());
}

/// The board protocol: one line as it arrives, with its checksum.
pub fn board(data: &[u8]) {
    if let Ok(line) = std::str::from_utf8(data) {
        for l in line.split('\n') {
            let _ = cubeqc::hardware::board::parse(l);
        }
    }
}

/// The xArm's framing (requests, replies) and its report frames.
pub fn xarm(data: &[u8]) {
    use cubeqc::hardware::xarm::protocol as p;
    let mut buf = data;
    while let Ok(Some(n)) = p::frame_len(buf) {
        let _ = p::decode_request(&buf[..n]);
        let _ = p::decode_response(&buf[..n]);
        buf = &buf[n..];
    }
    let _ = p::decode_report(data);
}

/// `manifest.csv` and a reference-values table (`cubeqc compare`).
pub fn tables(data: &[u8]) {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = cubeqc::batch::parse_manifest(text, std::path::Path::new("manifest.csv"));
    }
    let _ = cubeqc::compare::parse_table(data, std::path::Path::new("reference.csv"));
}

/// The TOML configuration loaders with their checks: station, analysis, criteria, simulation and
/// calibration files.
pub fn configs(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    use cubeqc::config::parse_toml;
    if let Ok(c) = parse_toml::<cubeqc::station::StationConfig>(text, "station.toml") {
        let _ = c.validate("station.toml");
    }
    let _ = parse_toml::<cubeqc::analysis::AnalysisConfig>(text, "analysis.toml");
    if let Ok(c) = parse_toml::<cubeqc::classify::Criteria>(text, "criteria.toml") {
        let _ = c.validate("criteria.toml");
    }
    let _ = parse_toml::<cubeqc::sim::SimConfig>(text, "sim.toml");
    let _ = cubeqc::calibration::Calibration::parse(text, "calibration.toml", Some((6, 8)));
}
