//! Builds the station board firmware (assets/firmware, plain C on avr-libc) with avr-gcc when it is
//! installed (setup.sh installs gcc-avr); the firmware tests run the ELF in simavr.

use std::path::PathBuf;
use std::process::Command;

fn main() {
    let src = "../cubeqc_fw.c";
    println!("cargo:rerun-if-changed={src}");
    println!("cargo:rerun-if-changed=build.rs");
    // The firmware as flashed, and a test build with the hooks a test needs to make a fault real
    // (`HANG`: the main loop stops, for the watchdog test).
    for (var, defines, name) in [
        ("CUBEQC_FIRMWARE_ELF", &[][..], "cubeqc_fw.elf"),
        ("CUBEQC_FIRMWARE_TEST_ELF", &["-DFW_TEST_HOOKS"][..], "cubeqc_fw_test.elf"),
    ] {
        let out = PathBuf::from(std::env::var("OUT_DIR").unwrap_or_else(|_| ".".into())).join(name);
        let status = Command::new("avr-gcc")
            .args(["-mmcu=atmega328p", "-DF_CPU=16000000UL", "-Os", "-std=gnu99", "-Wall", "-Wextra", "-Werror"])
            .args(defines)
            .args(["-ffunction-sections", "-fdata-sections", "-Wl,--gc-sections", "-o"])
            .arg(&out)
            .arg(src)
            .status();
        match status {
            Ok(s) if s.success() => println!("cargo:rustc-env={var}={}", out.display()),
            Ok(s) => panic!("avr-gcc failed on {src} ({s})"),
            Err(e) => {
                println!("cargo:warning=avr-gcc not found ({e}): the firmware is not built; run setup.sh");
                println!("cargo:rustc-env={var}=");
            }
        }
    }
}
