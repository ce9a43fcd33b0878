//! cubeqc: dimensional screening of plastic scintillator cubes.
//!
//! The library holds everything: the image type ([`frame`]), the simulated world ([`sim`]) and the
//! command-line front end ([`cli`]). The `cubeqc` binary only calls [`cli::main`].
#![warn(clippy::unwrap_used, clippy::expect_used)]

pub mod analysis;
pub mod assembly;
pub mod batch;
pub mod calibration;
pub mod classify;
pub mod cli;
pub mod codec;
pub mod compare;
pub mod config;
pub mod cube_frame;
pub mod cv;
pub mod files;
pub mod fleet;
pub mod frame;
pub mod gui;
pub mod hardware;
pub mod lens;
pub mod plot;
pub mod sim;
pub mod spc;
pub mod station;

pub use frame::Frame;

/// The software version recorded in outputs.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");

/// An error and its causes as one line, each cause once: a cause whose text the message before it
/// already contains (an error that prints its source, as most of the product's do) is not repeated.
pub fn error_text<'a>(chain: impl IntoIterator<Item = &'a (dyn std::error::Error + 'static)>) -> String {
    let mut out = String::new();
    for e in chain {
        let text = e.to_string();
        if out.contains(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}

#[cfg(test)]
mod error_text_tests {
    #[derive(Debug, thiserror::Error)]
    #[error("serial port: {0}")]
    struct Port(#[source] std::io::Error);
    #[derive(Debug, thiserror::Error)]
    #[error("station board: {0}")]
    struct Board(#[source] Port);

    #[test]
    fn each_cause_is_said_once() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "the simulated board is not built");
        let e = anyhow::Error::from(Board(Port(io)));
        // anyhow's own chain says it three times.
        assert_eq!(format!("{e:#}").matches("not built").count(), 3);
        assert_eq!(super::error_text(e.chain()), "station board: serial port: the simulated board is not built");
        // A cause the message does not contain is kept.
        let e = anyhow::Error::from(std::io::Error::other("disk full")).context("writing faces.csv");
        assert_eq!(super::error_text(e.chain()), "writing faces.csv: disk full");
    }
}
