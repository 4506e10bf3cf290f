#!/usr/bin/env bash
# Issue 43: the main job with a final rung (hpo_nowcast/studies/hybrid-rung-space.yaml), as a
# new user would run it on a fresh clone at a fixed commit, timed: a fresh virtual environment,
# the install and the study (its search, then its final rung at refit's budget), then refit's
# 3 seeds (seed 0 is the final rung's own trial), both with two worker processes.
#
#   bash benchmarks/final_rung_main_job.sh CLONE_DIR COMMIT [RESULTS_DIR] [SPACE]
#
# SPACE is a packaged space's name (default hybrid-rung-space) or a YAML path inside the clone
# (benchmarks/studies/hybrid-rung-pruned-space.yaml: the same with the median pruner); the study
# is named gru-tpe-quick-<SPACE less -space>. RESULTS_DIR (default this checkout's
# benchmarks/results/final-rung-main) gets times.csv (the
# two steps' seconds), trials.csv (the study's trials table) and refit.csv (the refit's
# seeds: validation loss, epochs, seconds) and refit-test-nrmse.csv (the refit's test table;
# test is looked at here once).
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
clone=$1
commit=$2
results=${3:-$here/benchmarks/results/final-rung-main}
space=${4:-hybrid-rung-space}
label=$(basename "$space" .yaml)
study=gru-tpe-quick-${label%-space}
rm -rf "$clone" && git clone -q "$here" "$clone" && cd "$clone" && git checkout -q "$commit"
mkdir -p "$results"
start=$(date +%s)
python3 -m venv .venv && .venv/bin/pip install -q -c constraints.txt -e . && .venv/bin/hpo-nowcast study --cell gru --space "$space" --jobs 2 --no-progress
study_seconds=$(( $(date +%s) - start ))
.venv/bin/hpo-nowcast refit --study $study --seeds 3 --jobs 2 --no-progress
total=$(( $(date +%s) - start ))
printf 'step,seconds\nvenv + install + study (search and final rung),%s\nand refit --seeds 3 --jobs 2,%s\n' \
  "$study_seconds" "$total" > "$results/times.csv"
.venv/bin/python - "$results" "$study" <<'PY'
import json
import sys
from pathlib import Path

from hpo_nowcast.paths import RunPaths
from hpo_nowcast.study.lookups import load_study
from hpo_nowcast.study.tables import trials_table

results, name = Path(sys.argv[1]), sys.argv[2]
study, _ = load_study(RunPaths.resolve(), name)
trials_table(study).to_csv(results / "trials.csv", index=False, float_format="%.6g")
record = json.loads(Path(f"studies/runs/{name}/refit/refit.json").read_text())
import pandas as pd

runs = pd.DataFrame(record["runs"])[["trial", "seed", "val_loss", "epochs", "seconds"]]
runs.to_csv(results / "refit.csv", index=False, float_format="%.6g")
PY
cp studies/runs/$study/refit/trial-*-test-nrmse.csv "$results/refit-test-nrmse.csv"
for f in times.csv trials.csv refit.csv refit-test-nrmse.csv; do
  .venv/bin/python "$here/benchmarks/provenance.py" "$results/$f" bash benchmarks/final_rung_main_job.sh "$@"
done
cat "$results/times.csv" "$results/refit.csv"
