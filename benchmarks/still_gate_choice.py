"""Which targets should the still gate hold? The model's own choice against other rules.

The still gate serves a target by persistence while it keeps still over the encoder's
window. Until the rule of today (``safety._still_gate``: the targets still over at least
``REST_SHARE`` of the training windows) it was chosen per target where it lowered the NRMSE
on the validation windows; on the main job's final model that left IP3 out (the gate costs it
a few percent on validation), and off its training sea IP3 then lost to persistence on board.
This scores the model's deterministic forecast with four gates: as fitted, that validation
choice, both immersion probes, and every target that is also an input; on the validation
windows and on every window of fresh seas (seed 2 of each ``--conditions``; seed 1 is the
scoring sea, never used here).

    python benchmarks/still_gate_choice.py --model FINAL.safetensors
        [--conditions paper sea-state-5 head-seas short-crested]
        [--out benchmarks/results/onboard/still-gate-choice.csv]

Writes per gate and set: the NRMSE of IP3, IP5 and the mean over the variables, and
persistence's IP3 and IP5 beside them.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
from provenance import write_versions  # noqa: E402

from hpo_nowcast.config import DataConfig  # noqa: E402
from hpo_nowcast.data.windows import prepare_data  # noqa: E402
from hpo_nowcast.evaluation.scoring import score_model  # noqa: E402
from hpo_nowcast.metrics import nrmse  # noqa: E402
from hpo_nowcast.models.baselines import persistence  # noqa: E402
from hpo_nowcast.models.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from hpo_nowcast.models.safety import STILL_SHARE, Safety  # noqa: E402
from hpo_nowcast.models.training import predict  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PROBES = ("ip3", "ip5")


def gates(model, spec: dict, data) -> dict[str, list]:
    scale = np.asarray(spec["target_scale"])
    handed = {k for k, _ in spec["persistence"]}

    def gate(names) -> list:
        return [
            [k, data.inputs.index(t), float(STILL_SHARE * scale[k])]
            for k, t in enumerate(data.targets)
            if t in names and t in data.inputs and k not in handed
        ]

    def validation_nrmse(gated: list) -> np.ndarray:  # scaled, as fit_safety scored it
        model.safety = Safety(dict(spec, still_persistence=gated), *sizes)
        windows = data.validation.with_stride(1)
        error = (windows.tensors()[1].numpy() - predict(model, windows)) / scale
        return np.mean(np.sqrt(np.mean(error**2, axis=1)), axis=0)

    sizes = len(data.inputs), len(data.targets)
    every = gate(data.inputs)
    before, after = validation_nrmse([]), validation_nrmse(every)
    return {
        "as fitted": spec["still_persistence"],
        "validation choice": [c for c in every if after[c[0]] < before[c[0]]],
        "both probes": gate(PROBES),
        "every input target": every,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument(
        "--conditions", nargs="+", default=["paper", "sea-state-5", "head-seas", "short-crested"]
    )
    parser.add_argument(
        "--out", type=Path, default=ROOT / "benchmarks/results/onboard/still-gate-choice.csv"
    )
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    checkpoint = load_checkpoint(args.model)
    data = prepare_data(checkpoint.config.data)
    model, spec = checkpoint.model, checkpoint.model.safety.spec
    windows = data.validation.with_stride(1)
    x, y = windows.tensors()
    truth = data.to_physical(y.numpy())
    held = nrmse(truth, data.to_physical(persistence(x, data.inputs, data.targets, y.shape[1])))
    extra = {k: v for k, v in checkpoint.extra.items() if k != "safety"}
    rows, folder = [], Path(tempfile.mkdtemp())
    for name, gated in gates(model, spec, data).items():
        model.safety = Safety(
            dict(spec, still_persistence=gated), len(data.inputs), len(data.targets)
        )
        scores = nrmse(truth, data.to_physical(predict(model, windows)))
        table = pd.DataFrame(
            {"model": [*scores, scores.mean()], "persistence": [*held, held.mean()]}
        )
        table.index = [*data.targets, "mean"]
        path = folder / f"{name.replace(' ', '-')}.safetensors"
        save_checkpoint(path, model, checkpoint.config, data=checkpoint.data, extra=extra)
        sets = {"validation": table}
        for condition in args.conditions:
            named = None if condition == "paper" else condition
            sets[f"{condition}:2"] = score_model(
                path, DataConfig(surrogate_seed=2, condition=named)
            ).table
        for label, scored in sets.items():
            rows.append(
                {
                    "gate": name,
                    "set": label,
                    "gated": ", ".join(data.targets[k] for k, _, _ in gated) or "-",
                    **{p: scored.loc[p, "model"] for p in PROBES},
                    "mean": scored.loc["mean", "model"],
                    **{f"persistence {p}": scored.loc[p, "persistence"] for p in PROBES},
                }
            )
            print(rows[-1], flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(rows).to_csv(args.out, index=False, float_format="%.5g")
    write_versions(args.out)


if __name__ == "__main__":
    main()
