#!/usr/bin/env bash
# cubeqc setup: installs what building, running and testing the product needs, then optionally
# starts the application or runs the whole test suite.
#
#   bash setup.sh          install only (idempotent: installs just what is missing)
#   bash setup.sh start    install, build, start the operator application (simulated station)
#   bash setup.sh test     install, then formatting check, clippy and every test
#   bash setup.sh install  install, then build cubeqc and put it on the PATH (/usr/local/bin)
#   bash setup.sh package  install, then build the Debian package (cargo deb) in target/debian
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"

# System packages (Debian 12). Each line: package — what needs it.
SYSTEM_PACKAGES=(
  libopencv-dev   # the opencv crate links OpenCV 4.6
  clang           # the opencv crate generates its bindings with libclang
  libclang-dev
  linux-libc-dev  # linux/videodev2.h: the v4l crate generates its V4L2 bindings from it
  pkg-config
  xvfb            # headless window for screenshots
  xauth
  imagemagick     # screenshots of the Xvfb window
  mesa-vulkan-drivers # software Vulkan for egui_kittest GUI tests
  gcc-avr         # Arduino (ATmega328P) firmware
  avr-libc
  avrdude         # make -C assets/firmware flash: writes the firmware to the Arduino
  libelf-dev      # simavr, which runs the firmware in tests
  python3-venv    # venv for the official xArm SDK used as a protocol test client
  postgresql      # the fleet's central database; the tests start throwaway clusters of it
  cmake           # turbojpeg-sys builds libjpeg-turbo 3 from its bundled source
  nasm            # … with its SIMD decoders
  dpkg-dev        # cargo deb: dpkg-shlibdeps finds the package's library dependencies
  binutils        # readelf: the package test checks that the installed binary is stripped
)

log() { printf '\033[1;34m[setup]\033[0m %s\n' "$*" >&2; }

install_system_packages() {
  local missing=()
  for p in "${SYSTEM_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
  if ((${#missing[@]})); then
    local sudo=""
    [ "$(id -u)" -eq 0 ] || sudo="sudo"
    log "installing system packages: ${missing[*]}"
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  else
    log "system packages present"
  fi
}

check_rust() {
  if ! command -v cargo >/dev/null 2>&1; then
    log "cargo not found: install a Rust toolchain (1.89 or newer, e.g. with rustup) and run again"
    exit 1
  fi
  if command -v rustup >/dev/null 2>&1; then
    for c in rustfmt clippy; do
      rustup component list --installed 2>/dev/null | grep -q "^$c" || rustup component add "$c" >/dev/null 2>&1 || true
    done
  fi
}

# The simulated station board: the firmware in simavr behind a pseudo-terminal (a program of the
# firmware test crate, see assets/firmware/README.md).
# It is always built into that crate's own target/ (whatever CARGO_TARGET_DIR says), where the
# package takes it from and where no build of the product can put another one.
FW=assets/firmware/simtest/Cargo.toml
FW_TARGET="$PWD/assets/firmware/simtest/target"
build_simboard() {
  log "building the simulated station board (firmware in simavr)"
  cargo build --release --quiet --manifest-path "$FW" --target-dir "$FW_TARGET" --bin cubeqc-simboard
  export CUBEQC_SIMBOARD="$FW_TARGET/release/cubeqc-simboard"
}

# cargo-deb, which builds the Debian package (pinned: the package test relies on its options).
CARGO_DEB_VERSION=3.8.0
install_cargo_deb() {
  if ! cargo deb --version 2>/dev/null | grep -q " $CARGO_DEB_VERSION"; then
    log "installing cargo-deb $CARGO_DEB_VERSION"
    cargo install --quiet --locked cargo-deb --version "$CARGO_DEB_VERSION"
  fi
}

# The official xArm Python SDK, used by the tests as a protocol client of the simulated arm.
setup_xarm_sdk() {
  if [ ! -x .venv-xarm/bin/python ] || ! .venv-xarm/bin/python -c "import xarm" 2>/dev/null; then
    log "creating .venv-xarm with xarm-python-sdk 1.18.4"
    python3 -m venv .venv-xarm
    .venv-xarm/bin/pip install --quiet --disable-pip-version-check xarm-python-sdk==1.18.4
  fi
  export CUBEQC_XARM_PYTHON="$PWD/.venv-xarm/bin/python"
}

install_system_packages
check_rust

case "${1:-}" in
  "")
    build_simboard
    log "setup done"
    ;;
  start)
    shift
    build_simboard
    if [ -z "${DISPLAY:-}" ] && [ -z "${WAYLAND_DISPLAY:-}" ] && [ $# -eq 0 ]; then
      log "no display: running the simulated station headless instead of the window (cubeqc run --sim)"
      exec cargo run --release --quiet -- run --sim --cubes 20 --speed 4
    fi
    log "building and starting cubeqc on the simulated station"
    exec cargo run --release --quiet -- "$@"
    ;;
  test)
    fw=$FW
    log "cargo fmt --check"
    cargo fmt --all -- --check
    cargo fmt --manifest-path "$fw" -- --check
    log "cargo clippy --all-targets -- -D warnings"
    cargo clippy --all-targets --quiet -- -D warnings
    cargo clippy --manifest-path "$fw" --target-dir "$FW_TARGET" --all-targets --quiet -- -D warnings
    log "firmware tests in simavr"
    cargo test --manifest-path "$fw" --target-dir "$FW_TARGET" --quiet
    build_simboard
    setup_xarm_sdk
    install_cargo_deb
    log "cargo test"
    cargo test --all-targets --quiet
    ;;
  package)
    build_simboard
    install_cargo_deb
    log "building the Debian package (release build, stripped)"
    cargo deb --strip
    ;;
  install)
    build_simboard
    log "building cubeqc (release) and installing it as /usr/local/bin/cubeqc"
    cargo build --release --quiet
    sudo=""
    [ "$(id -u)" -eq 0 ] || sudo="sudo"
    $sudo install -m 0755 target/release/cubeqc /usr/local/bin/cubeqc
    $sudo install -m 0755 assets/firmware/simtest/target/release/cubeqc-simboard /usr/local/bin/cubeqc-simboard
    log "installed: $(/usr/local/bin/cubeqc --version)"
    ;;
  *) echo "usage: bash setup.sh [start|test|install|package]" >&2; exit 2 ;;
esac
