//! Firmware tests live in `tests/`; the crate itself is empty.
