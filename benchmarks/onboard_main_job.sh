#!/usr/bin/env bash
# Issue 41's figures: the main job's final model (README command 1 and the README's refit, on
# a fresh clone at a fixed commit), then its safety off the training sea, measured.
#
#   bash benchmarks/onboard_main_job.sh CLONE_DIR COMMIT [RESULTS_DIR]
#
# CLONE_DIR is made a fresh clone of this repository at COMMIT; RESULTS_DIR (default this
# checkout's benchmarks/results/onboard) gets final-main-refit.csv (the refit's test table),
# score-<condition>.csv and summary.csv (benchmarks/onboard_scores.py), switch-served.*
# (benchmarks/onboard_switch.py); benchmarks/results/nowcast-latency-checks.csv gets the
# Nowcaster step's latency with its checks against today's (benchmarks/nowcast_latency.py).
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
clone=$1
commit=$2
results=${3:-$here/benchmarks/results/onboard}
rm -rf "$clone" && git clone -q "$here" "$clone" && cd "$clone" && git checkout -q "$commit"
start=$(date +%s)
python3 -m venv .venv && .venv/bin/pip install -q -c constraints.txt -e . && .venv/bin/hpo-nowcast study --cell gru --no-progress
echo "README command 1: $(( $(date +%s) - start )) s"
.venv/bin/hpo-nowcast refit --study gru-tpe-quick-hybrid --seeds 3 --jobs 2 --no-progress
echo "README command 1 and the refit: $(( $(date +%s) - start )) s"
mkdir -p "$results"
cp studies/runs/gru-tpe-quick-hybrid/refit/trial-4-test-nrmse.csv "$results/final-main-refit.csv"
.venv/bin/python "$here/benchmarks/provenance.py" "$results/final-main-refit.csv" bash benchmarks/onboard_main_job.sh "$@"
model=$clone/final.safetensors
.venv/bin/hpo-nowcast export --study gru-tpe-quick-hybrid --format ckpt --out "$model" --overwrite
cd "$here"
# two processes, one per core; then one pass that reads both and writes the summary
.venv/bin/python benchmarks/onboard_scores.py --model "$model" --out "$results" \
  --conditions paper noisy-sensors sea-state-5 short-crested &
.venv/bin/python benchmarks/onboard_scores.py --model "$model" --out "$results" \
  --conditions beam-seas bow-quartering head-seas
wait
.venv/bin/python benchmarks/onboard_scores.py --model "$model" --out "$results"
.venv/bin/python benchmarks/onboard_switch.py --model "$model" --out "$results"
.venv/bin/python benchmarks/nowcast_latency.py --model "$model" --checks --repeats 300 --rounds 5
