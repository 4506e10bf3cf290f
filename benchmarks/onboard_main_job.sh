#!/usr/bin/env bash
# Issue 41's figures for the main job's final model: its safety off the training sea, measured.
# The model is the one benchmarks/readme_main_job.sh made (README command 1 and the README's
# refit, on a fresh clone), exported from that clone; this script trains nothing.
#
#   bash benchmarks/onboard_main_job.sh CLONE_DIR [RESULTS_DIR]
#
# CLONE_DIR: the clone benchmarks/readme_main_job.sh ran in; RESULTS_DIR (default this
# checkout's benchmarks/results/onboard) gets final-main-refit.csv (the refit's test table),
# score-<condition>.csv and summary.csv (benchmarks/onboard_scores.py), switch-served.*
# (benchmarks/onboard_switch.py); benchmarks/results/nowcast-latency-checks.csv gets the
# Nowcaster step's latency with its checks against today's (benchmarks/nowcast_latency.py).
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
clone=$(cd "$1" && pwd)
results=${2:-$here/benchmarks/results/onboard}
cd "$here"
study=$(cd "$clone" && .venv/bin/python -c "
from hpo_nowcast.study.plan import default_study_name
print(default_study_name('gru', 'tpe'))")
mkdir -p "$results"
cp "$clone"/studies/runs/$study/refit/trial-*-test-nrmse.csv "$results/final-main-refit.csv"
.venv/bin/python benchmarks/provenance.py "$results/final-main-refit.csv" bash benchmarks/onboard_main_job.sh "$@"
model=$clone/final.safetensors
(cd "$clone" && .venv/bin/hpo-nowcast export --study "$study" --format ckpt --out "$model" --overwrite)
# two processes, one per core; then one pass that reads both and writes the summary
.venv/bin/python benchmarks/onboard_scores.py --model "$model" --out "$results" \
  --conditions paper noisy-sensors sea-state-5 short-crested &
.venv/bin/python benchmarks/onboard_scores.py --model "$model" --out "$results" \
  --conditions beam-seas bow-quartering head-seas
wait
.venv/bin/python benchmarks/onboard_scores.py --model "$model" --out "$results"
.venv/bin/python benchmarks/onboard_switch.py --model "$model" --out "$results"
.venv/bin/python benchmarks/nowcast_latency.py --model "$model" --checks --repeats 300 --rounds 5
