#!/usr/bin/env bash
# Issue 31's long runs: the equal-compute comparison of grid, random, TPE, TPE with 4 start-up
# trials and GP, five seeds each, in the paper's space and the default (hybrid) space, and the
# objective's noise, from a clone at a fixed commit so that other work does not change them
# midway. Resumable: the finished runs committed under
# benchmarks/results/compare-gru-quick-equal-cpu/studies/ are copied into the clone and taken
# from there; only the rest trains.
#
#   bash benchmarks/compare_equal_cpu.sh [CLONE] [COMMIT]      (then, once it ends or is stopped:)
#   bash benchmarks/compare_equal_cpu.sh --collect [CLONE]      (copy the finished runs back, report)
#
# CLONE defaults to ../bench, COMMIT to 9b3f98b (the commit the first runs were made at); the
# runs' storages go to CLONE-runs/. Uses this checkout's .venv.
set -euo pipefail
HERE="$(cd "$(dirname "$0")/.." && pwd)"
PY="$HERE/.venv/bin/python"
OUT=benchmarks/results/compare-gru-quick-equal-cpu
if [[ "${1:-}" == "--collect" ]]; then
  CLONE="$(realpath -m "${2:-$HERE/../bench}")"
  mkdir -p "$HERE/$OUT"
  cp -r "$CLONE/$OUT/studies" "$HERE/$OUT/"
  [[ -f "$CLONE/$OUT/adopted.csv" ]] && cp "$CLONE/$OUT/adopted.csv" "$HERE/$OUT/"
  [[ -f "$CLONE/benchmarks/results/objective-noise-runs.csv" ]] &&
    cp "$CLONE/benchmarks/results/objective-noise-runs.csv" "$HERE/benchmarks/results/"
  cd "$HERE"
  "$PY" benchmarks/objective_noise.py > /dev/null  # its tables, from the runs (trains nothing)
  "$PY" -m hpo_nowcast.cli compare --report-only --out "$OUT" --runs "$CLONE-runs/report" \
    --noise benchmarks/results/objective-noise.csv
  "$PY" benchmarks/provenance.py "$OUT/comparison.csv" bash benchmarks/compare_equal_cpu.sh "$@"
  "$PY" benchmarks/compare_analysis.py importance
  "$PY" benchmarks/compare_analysis.py stopping
  exit 0
fi
CLONE="$(realpath -m "${1:-$HERE/../bench}")"
COMMIT="${2:-9b3f98b}"
[[ -d "$CLONE" ]] || git clone -q "$HERE" "$CLONE"
git -C "$CLONE" checkout -q "$COMMIT"
mkdir -p "$CLONE/$OUT"
[[ -d "$HERE/$OUT/studies" ]] && cp -rn "$HERE/$OUT/studies" "$CLONE/$OUT/"
[[ -f "$HERE/$OUT/adopted.csv" ]] && cp -n "$HERE/$OUT/adopted.csv" "$CLONE/$OUT/"
[[ -f "$HERE/benchmarks/results/objective-noise-runs.csv" ]] &&
  cp -n "$HERE/benchmarks/results/objective-noise-runs.csv" "$CLONE/benchmarks/results/"
cd "$CLONE"
export PYTHONPATH="$CLONE"
run() {  # SPACE LOG METHOD...: that space's runs of those methods, with a storage of their own
  local space="$1" log="$2"
  shift 2
  "$PY" -m hpo_nowcast.cli compare --spaces "$space" --methods "$@" --runs "$CLONE-runs/$log" \
    --out "$OUT" --no-progress > "$CLONE-runs/$log.log" 2>&1
}
mkdir -p "$CLONE-runs"
# Runs made on a machine of another CPU: kept where their trials reproduce here to the bit.
"$PY" "$HERE/benchmarks/adopt_parts.py" "$OUT/studies" | tee "$CLONE-runs/adopt.log"
# Two processes of one thread each, the default space first (the headline's), split so that
# the two lanes' CPU seconds come out about even.
(
  "$PY" benchmarks/objective_noise.py > "$CLONE-runs/noise.log" 2>&1
  run default default-a random tpe
  run paper paper-a random tpe tpe-startup4
) &
(
  run default default-b tpe-startup4 gp
  run paper paper-b gp
) &
wait
echo "done: bash benchmarks/compare_equal_cpu.sh --collect $CLONE"
