#!/usr/bin/env bash
# Issue 33's long runs, after benchmarks/predictability.py (which trains nothing):
#   1. the main job on the paper's condition (study, refit, evaluate, export), its final model
#      scored on every other condition, next to the tuned map fitted on the paper's condition
#      and a linear map of each condition's own records (score's "linear (these records)");
#   2. the main job on one mixed training set (the paper's condition, head seas, beam seas),
#      scored on bow-quartering seas, which it never saw;
#   3. the replay through a switch of condition (benchmarks/condition_switch.py);
#   4. the main job on the short-crested and on the noisy condition, each final model scored
#      on a fresh sea of its own condition (seed 1), per variable against the tuned map.
# Jobs 2 and 4 also score each refit seed alone (NAME-seed<S>.csv), for the seeds' range.
# It runs them in the order 1, 3, 4, 2 (the mixed set is the longest, about 50 min on 2 cores).
# Every step resumes (studies, refits and evaluations do; a finished score is skipped), so run
# it again after a stop. Scores go to benchmarks/results/sea-conditions/.
#
#   bash benchmarks/sea_conditions.sh [RUNS]      (RUNS default ../sea-runs)
set -euo pipefail
HERE="$(cd "$(dirname "$0")/.." && pwd)"
PY="$HERE/.venv/bin/python"
RUNS="$(realpath -m "${1:-$HERE/../sea-runs}")"
OUT="$HERE/benchmarks/results/sea-conditions"
mkdir -p "$RUNS/configs" "$OUT"
cli() { "$PY" -m hpo_nowcast.cli "$@" --runs "$RUNS"; }
versions() { "$PY" "$HERE/benchmarks/provenance.py" "$1" hpo-nowcast "${@:2}"; }  # RESULT ARGS...
config() {  # NAME SEED CONDITION...: a run config of those conditions' embedded runs
  local name="$1" seed="$2"
  shift 2
  local list
  list="$(printf '%s, ' "$@")"
  printf 'data: {surrogate_seed: %s, condition: [%s]}\n' "$seed" "${list%, }" \
    > "$RUNS/configs/$name.yaml"
  echo "$RUNS/configs/$name.yaml"
}
main_job() {  # [CONFIG]: the main job's study and its final model (refit, 3 seeds)
  local study=gru-tpe-quick-hybrid-rung${1:+-$(basename "$1" .yaml)}
  cli study --cell gru ${1:+--config "$1"} --no-progress > /dev/null
  cli refit --study "$study" --seeds 3 --jobs 2 --no-progress > /dev/null
  echo "$study"
}
score() {  # STUDY CONFIG NAME
  [[ -f "$OUT/$3.csv" ]] && return
  cli score --study "$1" --config "$2" --out "$OUT/$3.csv"
  versions "$OUT/$3.csv" score --study "$1" --config "$2" --out "$OUT/$3.csv" > /dev/null
}
score_seeds() {  # STUDY CONFIG NAME: each of the refit's 3 seeds exported and scored alone
  mkdir -p "$RUNS/models"
  local seed model
  for seed in 0 1 2; do
    [[ -f "$OUT/$3-seed$seed.csv" ]] && continue
    model="$RUNS/models/$1-seed$seed.safetensors"
    [[ -f "$model" ]] || cli export --study "$1" --seed "$seed" --format ckpt --out "$model" > /dev/null
    cli score --model "$model" --config "$2" --out "$OUT/$3-seed$seed.csv"
    versions "$OUT/$3-seed$seed.csv" score --model "$model" --config "$2" > /dev/null
  done
}

# 1. the paper's condition, then every other one, and 3. the switch, through the calibrated
# model; skipped once all of their results are committed (a fresh machine has no storages)
conditions=(paper short-crested head-seas beam-seas bow-quartering sea-state-5 noisy-sensors)
for condition in "${conditions[@]}"; do config "fresh-$condition" 1 "$condition" > /dev/null; done
step1_done=true
for condition in "${conditions[@]}"; do
  [[ -f "$OUT/domain-shift-$condition.csv" ]] || step1_done=false
done
[[ -f "$OUT/switch.json" ]] || step1_done=false
if ! $step1_done; then
  paper=$(main_job)
  for condition in "${conditions[@]}"; do
    score "$paper" "$RUNS/configs/fresh-$condition.yaml" "domain-shift-$condition"
  done
  cli evaluate --study "$paper" --no-progress > /dev/null
  [[ -f "$RUNS/paper.safetensors" ]] || cli export --study "$paper" --format ckpt --out "$RUNS/paper.safetensors"
  [[ -f "$OUT/switch.json" ]] || "$PY" "$HERE/benchmarks/condition_switch.py" --model "$RUNS/paper.safetensors" --out "$OUT"
fi
# 4. where a linear map should no longer be nearly exact
for condition in short-crested noisy-sensors; do
  if [[ ! -f "$OUT/own-$condition.csv" ]]; then
    own=$(main_job "$(config "$condition" 5415 "$condition")")
    score "$own" "$RUNS/configs/fresh-$condition.yaml" "own-$condition"
  fi
  score_seeds "gru-tpe-quick-hybrid-rung-$condition" "$RUNS/configs/fresh-$condition.yaml" "own-$condition"
done
# 2. one mixed training set
if [[ ! -f "$OUT/mixed-on-bow-quartering.csv" || ! -f "$OUT/mixed-on-paper.csv" ]]; then
  mixed=$(main_job "$(config mixed-seas 5415 paper head-seas beam-seas)")
  score "$mixed" "$RUNS/configs/fresh-bow-quartering.yaml" "mixed-on-bow-quartering"
  score "$mixed" "$RUNS/configs/fresh-paper.yaml" "mixed-on-paper"
fi
score_seeds gru-tpe-quick-hybrid-rung-mixed-seas "$RUNS/configs/fresh-bow-quartering.yaml" \
  mixed-on-bow-quartering
"$PY" "$HERE/benchmarks/sea_conditions_report.py" "$OUT"
