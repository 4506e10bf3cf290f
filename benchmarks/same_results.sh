#!/usr/bin/env bash
# One study, one refit and one export, for comparing two versions of the code (issue 30:
# before and after the move to subpackages). Run it from the root of the checkout to measure:
#
#   bash benchmarks/same_results.sh OUT [PYTHON]
#
# OUT gets the runs root (git-ignored results are fine there) and `digest.txt`: the study's
# trial values and parameters, the refit's test NRMSE per variable and the exported model's
# weights, one digest each, plus the figures themselves. Two checkouts give equal results
# exactly when their digest.txt files are equal. PYTHON (default .venv/bin/python) runs the
# checkout's own package: `python -m hpo_nowcast.cli` from the checkout's root imports it
# from there even where another checkout is installed in editable mode.
#
# Every step runs on one thread (OMP_NUM_THREADS=1): with a thread pool, a loaded machine may
# split a reduction differently from one run to the next and move a test NRMSE in its 10th
# digit; on one thread the same code gives the same bits.
set -euo pipefail
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
out=$(realpath -m "$1")
python=${2:-.venv/bin/python}
runs="$out/runs"
mkdir -p "$out"
cli() { "$python" -m hpo_nowcast.cli "$@"; }
"$python" -c 'import hpo_nowcast, sys; print("package:", hpo_nowcast.__file__, file=sys.stderr)'
cli study --cell gru --space hybrid-space --n-trials 4 --runs "$runs" --no-progress  # no final rung: cheap, and the same study in older checkouts
cli refit --study gru-tpe-quick-hybrid --budget quick --seeds 2 --runs "$runs" --no-progress
cli export --study gru-tpe-quick-hybrid --format ckpt --out "$out/model.safetensors" --overwrite --runs "$runs"
"$python" "$(dirname "$0")/provenance.py" "$out/digest.txt" bash "$0" "$@"
"$python" - "$runs" "$out" <<'PY' | tee "$out/digest.txt"
import hashlib, json, sys
from pathlib import Path

import optuna
from safetensors.numpy import load_file

runs, out = Path(sys.argv[1]), Path(sys.argv[2])
storage = f"sqlite:///{runs / 'studies.db'}"
study = optuna.load_study(study_name="gru-tpe-quick-hybrid", storage=storage)
trials = [(t.number, t.state.name, t.value, sorted(t.params.items())) for t in study.trials]
for t in trials:
    print("trial", *t)
refit = json.loads((runs / "gru-tpe-quick-hybrid" / "refit" / "refit.json").read_text())


def nrmse(node):
    """Every test NRMSE figure in refit.json, wherever it sits."""
    if isinstance(node, dict):
        return {k: nrmse(v) for k, v in sorted(node.items()) if "seconds" not in k and "time" not in k and "path" not in k and "checkpoint" not in k}
    if isinstance(node, list):
        return [nrmse(v) for v in node]
    return node


weights = load_file(out / "model.safetensors")
digest = hashlib.sha256()
for name in sorted(weights):
    digest.update(name.encode() + weights[name].tobytes())
print("trials", hashlib.sha256(repr(trials).encode()).hexdigest())
print("refit", hashlib.sha256(json.dumps(nrmse(refit), sort_keys=True).encode()).hexdigest())
print("weights", digest.hexdigest())
PY
