#!/usr/bin/env bash
# Runs every fuzz target of cubeqc for SECONDS each (default 600) under AFL++ (cargo-afl, stable
# toolchain), as many at a time as there are cores, then prints per target the executions, the
# paths found and the crashes and hangs saved (under fuzz/out/TARGET/default/{crashes,hangs}).
#
#   bash fuzz/run.sh [SECONDS]          TARGETS="codec board" bash fuzz/run.sh 60
#
# Each input runs with a 2 s timeout and a 3 GB address-space limit, so an allocation that an
# input's size does not justify shows as a crash. A crash found becomes a unit test next to the
# parser it broke; the seed corpus is fuzz/corpus/TARGET.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"
SECS=${1:-600}
read -r -a TARGETS <<<"${TARGETS:-codec board xarm tables configs}"
AFL_VERSION=0.18.2
export PATH="$HOME/.cargo/bin:/opt/cargo-afl/bin:$PATH"
if ! cargo afl --version 2>/dev/null | grep -q "$AFL_VERSION"; then
  echo "[fuzz] installing cargo-afl $AFL_VERSION" >&2
  cargo install --quiet --locked cargo-afl --version "$AFL_VERSION"
  cargo afl config --build --force
fi
echo "[fuzz] building the targets with instrumentation" >&2
cargo afl build --release --quiet
export AFL_SKIP_CPUFREQ=1 AFL_I_DONT_CARE_ABOUT_MISSING_CRASHES=1 AFL_NO_UI=1 AFL_NO_AFFINITY=1
mkdir -p out
jobs_max=$(nproc)
for t in "${TARGETS[@]}"; do
  while [ "$(jobs -rp | wc -l)" -ge "$jobs_max" ]; do sleep 1; done
  echo "[fuzz] $t for $SECS s" >&2
  rm -rf "out/$t"
  cargo afl fuzz -V "$SECS" -t 2000 -m 3000 -i "corpus/$t" -o "out/$t" "target/release/$t" >"out/$t.log" 2>&1 &
done
wait
printf '%-8s %14s %8s %8s %6s %7s\n' target executions exec/s paths crashes hangs
for t in "${TARGETS[@]}"; do
  s="out/$t/default/fuzzer_stats"
  if [ ! -f "$s" ]; then echo "$t: no statistics (see fuzz/out/$t.log)"; continue; fi
  v() { awk -F' *: *' -v k="$1" '$1 == k { print $2 }' "$s"; }
  printf '%-8s %14s %8s %8s %6s %7s\n' "$t" "$(v execs_done)" "$(v execs_per_sec)" "$(v corpus_count)" "$(v saved_crashes)" "$(v saved_hangs)"
done
