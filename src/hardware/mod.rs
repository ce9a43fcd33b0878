//! Devices of the station behind narrow traits, each with a real and a simulated implementation.
//! So far: the station board's serial protocol (`board`).

pub mod board;
