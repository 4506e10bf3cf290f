"""How the on-board checks' constants were chosen: Health replayed on fresh seas never scored.

The model's deterministic outputs for every window of each fresh sea are computed once; then
:class:`hpo_nowcast.onboard.health.Health` is replayed on them, one stream per sea (runs end
to end, a gap between runs), as the ``Nowcaster`` drives it, with the module's constants
replaced by each variant's. Per sea: the served (on board) and the model's mean NRMSE, the
share of forecasts with a fallback on some target (and with a novel window; per target the share
with a realized-error trip or hold), and IP3's and IP5's on board / persistence.
The choices of issue 41 were made on the paper's sea at seeds 2 and 3, sea state 5 and the
short-crested sea at seed 2; seed 1 is the scoring sea and is not replayed here.

    python benchmarks/health_choices.py --model FINAL.safetensors \\
        --variants '[{}, {"CHOICE_MARGIN": 1.0}]' [--seas paper:2 paper:3 sea-state-5:2 ...]
        [--out benchmarks/results/health-choices.csv]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from provenance import write_versions  # noqa: E402

from hpo_nowcast.data.records import load_records  # noqa: E402
from hpo_nowcast.metrics import nrmse  # noqa: E402
from hpo_nowcast.models.checkpoint import load_checkpoint  # noqa: E402
from hpo_nowcast.onboard import health  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SEAS = ("paper:2", "paper:3", "sea-state-5:2", "short-crested:2")


def streams(checkpoint, condition: str, seed: int) -> list[tuple[np.ndarray, ...]]:
    """Per run of the fresh sea: scaled inputs, scaled targets, the model's outputs."""
    described = checkpoint.data
    inputs, targets = tuple(described["inputs"]), tuple(described["targets"])
    records = dataclasses.replace(
        checkpoint.config.data,
        surrogate_seed=seed,
        condition=None if condition == "paper" else condition,
        variables=tuple(described["variables"]),
        inputs=inputs,
        targets=targets,
    )
    scaler, steps = checkpoint.scaler, int(described["encoder_steps"])
    model = checkpoint.model.eval()
    model.mc_dropout = False
    out = []
    for run in load_records(records):
        run = run.select(scaler.variables)
        xs = scaler.subset(inputs).transform(
            run.values[:, [run.variables.index(v) for v in inputs]]
        )
        ys = scaler.subset(targets).transform(
            run.values[:, [run.variables.index(v) for v in targets]]
        )
        windows = np.lib.stride_tricks.sliding_window_view(xs, steps, axis=0).transpose(0, 2, 1)
        with torch.no_grad():
            outputs = model(torch.from_numpy(np.ascontiguousarray(windows)).float()).numpy()
        out.append((xs, ys, outputs))
    return out


def replay(checkpoint, runs, constants: dict) -> dict:
    """Health over one sea's runs with ``constants`` in place of the module's."""
    described = checkpoint.data
    saved = {name: getattr(health, name) for name in constants}
    for name, value in constants.items():
        setattr(health, name, value)
    try:
        steps, ahead = int(described["encoder_steps"]), int(described["decoder_steps"])
        targets = tuple(described["targets"])
        checks = health.Health(
            checkpoint.model.safety.spec,
            tuple(described["inputs"]),
            targets,
            encoder_steps=steps,
            decoder_steps=ahead,
            rate_hz=float(described["rate_hz"]),
        )
        served, models, truths, held, alarms = [], [], [], [], 0
        novel, tripped = 0, np.zeros(len(targets))
        columns = [tuple(described["inputs"]).index(t) for t in targets]
        zeros = np.zeros((ahead, len(targets)))
        for xs, ys, outputs in runs:
            checks.reset_stream()
            count = len(xs) - steps - ahead + 1
            for j in range(len(xs)):
                checks.verify(ys[j])
                if j < steps - 1:
                    continue
                i = j - steps + 1
                mean, _, verdict = checks.serve(xs[i : j + 1], outputs[i], zeros)
                if i < count:
                    served.append(mean)
                    models.append(outputs[i])
                    truths.append(ys[j + 1 : j + 1 + ahead])
                    held.append(np.repeat(xs[j, columns][None], ahead, 0))
                    alarms += any(r and r != "hand-off" for r in verdict.reasons)
                    novel += "novel window" in verdict.reasons
                    tripped += [r in ("realized error", "holding") for r in verdict.reasons]
        truth = np.stack(truths)
        board, persistence = nrmse(truth, np.stack(served)), nrmse(truth, np.stack(held))
        ratio = board / persistence
        return {
            "on board": board.mean(),
            "model": nrmse(truth, np.stack(models)).mean(),
            "persistence": persistence.mean(),
            "fallback share (%)": 100 * alarms / len(served),
            "novel share (%)": 100 * novel / len(served),
            "error trips (% per target)": " ".join(
                f"{t}:{100 * n / len(served):.2g}"
                for t, n in zip(targets, tripped, strict=True)
                if n
            ),
            "ip3 on board / persistence": ratio[targets.index("ip3")],
            "ip5 on board / persistence": ratio[targets.index("ip5")],
        }
    finally:
        for name, value in saved.items():
            setattr(health, name, value)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--variants", default="[{}]", help="JSON list of constant overrides")
    parser.add_argument("--seas", nargs="+", default=list(SEAS), help="condition:seed")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/health-choices.csv")
    args = parser.parse_args()
    torch.set_num_threads(1)
    checkpoint = load_checkpoint(args.model)
    seas = {
        sea: streams(checkpoint, *sea.split(":")[:1], int(sea.split(":")[1])) for sea in args.seas
    }
    rows = []
    for variant in json.loads(args.variants):
        for sea, runs in seas.items():
            rows.append(
                {"variant": json.dumps(variant), "sea": sea, **replay(checkpoint, runs, variant)}
            )
            print(rows[-1], flush=True)
    pd.DataFrame(rows).to_csv(args.out, index=False, float_format="%.5g")
    write_versions(args.out)


if __name__ == "__main__":
    main()
