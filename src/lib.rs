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
pub mod fleet;
pub mod frame;
pub mod gui;
pub mod hardware;
pub mod plot;
pub mod sim;
pub mod spc;
pub mod station;

pub use frame::Frame;

/// The software version recorded in outputs.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
