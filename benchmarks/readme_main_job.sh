#!/usr/bin/env bash
# The README's main job and walk-through as a new user meets them, timed on a fresh clone:
# README command 1 (a fresh virtual environment, the install, the study), then
# benchmarks/final_models.py --case main (refit, score on the fresh sea, evaluate, the band).
#
#   bash benchmarks/readme_main_job.sh CLONE_DIR [RESULTS_DIR]
#
# CLONE_DIR: a fresh clone of this repository (beside ../shared for HAKUSAN); RESULTS_DIR
# (default CLONE_DIR/benchmarks/results) gets readme-command-1.csv and final_models.py's files.
set -euo pipefail
clone=$(cd "$1" && pwd)
results=${2:-$clone/benchmarks/results}
mkdir -p "$results"
cd "$clone"
start=$(date +%s)
python3 -m venv .venv && .venv/bin/pip install -q -c constraints.txt -e . && .venv/bin/hpo-nowcast study --cell gru
seconds=$(( $(date +%s) - start ))
printf 'step,seconds\nREADME command 1 (venv + install + study),%s\n' "$seconds" > "$results/readme-command-1.csv"
.venv/bin/python benchmarks/provenance.py "$results/readme-command-1.csv" bash benchmarks/readme_main_job.sh "$@"
echo "README command 1: $seconds s (install included)"
.venv/bin/pip install -q -c constraints.txt -e ".[all]"
.venv/bin/python benchmarks/final_models.py --case main --out "$results"
