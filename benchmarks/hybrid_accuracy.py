"""Accuracy of the hybrid (linear-skip) seq2seq against the linear map and the plain model.

For each seed, trains the plain model and the hybrid (for each ``--modes``: its linear part
frozen or trained jointly) with the same epochs and early stopping, on the same windows; the
hybrid's time includes its ridge fit. Reports test NRMSE per variable (mean over seeds),
the mean NRMSE per seed, the ratio of the hybrid's mean to the smaller of the linear map's
and the plain model's (target <= 0.75), and where a variable is not within 10 % of the
better of the two.

    python benchmarks/hybrid_accuracy.py [--config FILE] [--cell gru] [--seeds 0 1 2]
        [--max-epochs 60] [--patience 10] [--modes frozen joint] [--out DIR]
"""

from __future__ import annotations

import argparse
import logging
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
from provenance import write_versions  # benchmarks/, the script's own folder

from hpo_nowcast.config import RunConfig, load_config
from hpo_nowcast.data.windows import prepare_data
from hpo_nowcast.metrics import nrmse
from hpo_nowcast.models.baselines import LinearBaseline, linear_baseline
from hpo_nowcast.models.training import predict, train


def test_nrmse(model_or_baseline, data) -> np.ndarray:
    x, y = data.test.tensors()
    guess = (
        model_or_baseline.predict(x)
        if isinstance(model_or_baseline, LinearBaseline)
        else predict(model_or_baseline, data.test)
    )
    return nrmse(data.to_physical(y.numpy()), data.to_physical(guess))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", help="run config (default: embedded data)")
    parser.add_argument("--cell", default="gru")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--max-epochs", type=int, default=60)
    parser.add_argument("--patience", type=int, default=10)
    parser.add_argument("--modes", nargs="+", default=["frozen", "joint"])
    parser.add_argument("--out", default="runs/hybrid_accuracy")
    parser.add_argument(
        "--results",
        default=str(Path(__file__).resolve().parent / "results"),
        help="where the tables the README takes are written: hybrid-<config stem>.csv",
    )
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    logging.getLogger("lightning.pytorch").setLevel(logging.ERROR)

    base = load_config(args.config) if args.config else RunConfig()
    base = base.replace("model", cell=args.cell, skip="none")
    base = base.replace("training", max_epochs=args.max_epochs, patience=args.patience)
    data = prepare_data(base.data)
    label = args.cell.upper()
    started = time.perf_counter()
    linear = linear_baseline(data, base.baselines.linear_ridge)
    linear_seconds = time.perf_counter() - started
    print(
        f"{len(data.test)} test windows, {len(data.train)} training windows; at most "
        f"{args.max_epochs} epochs, patience {args.patience}; linear map fitted in "
        f"{linear_seconds:.1f} s ({linear.describe()})",
        flush=True,
    )
    scores = {"linear": [test_nrmse(linear, data)] * len(args.seeds)}
    runs = []
    for seed in args.seeds:
        variants = {label: base.replace("training", seed=seed)}
        for mode in args.modes:
            variants[f"{label}+linear ({mode})"] = variants[label].replace(
                "model", skip="linear", skip_training=mode
            )
        for name, config in variants.items():
            result = train(config, data, progress=False)
            score = test_nrmse(result.model, data)
            scores.setdefault(name, []).append(score)
            runs.append(
                {
                    "seed": seed,
                    "model": name,
                    "test mean NRMSE": score.mean(),
                    "epochs": result.epochs,
                    "best epoch": result.best_epoch + 1,
                    "seconds": round(result.seconds, 1),
                }
            )
            print(
                f"seed {seed} {name}: test mean NRMSE {score.mean():.4f}, {result.epochs} "
                f"epochs, {result.seconds:.0f} s",
                flush=True,
            )

    per_variable = pd.DataFrame(
        {name: np.mean(values, axis=0) for name, values in scores.items()},
        index=list(data.targets),
    )
    per_variable.loc["mean"] = per_variable.mean()
    per_seed = pd.DataFrame(
        {name: [v.mean() for v in values] for name, values in scores.items()},
        index=[f"seed {s}" for s in args.seeds],
    )
    per_seed.loc["mean"] = per_seed.mean()
    reference = np.minimum(per_seed["linear"], per_seed[label])
    lines = [
        "Test NRMSE per variable, mean over seeds " + ", ".join(map(str, args.seeds)),
        "",
        per_variable.to_markdown(floatfmt=".4f"),
        "",
        "Mean test NRMSE per seed; ratio = hybrid / min(linear, plain) (target <= 0.75)",
        "",
    ]
    for name in scores:
        if "+linear" in name:
            per_seed[f"ratio {name}"] = per_seed[name] / reference
    lines.append(per_seed.to_markdown(floatfmt=".4f"))
    better = per_variable[["linear", label]].min(axis=1)
    for name in scores:
        if "+linear" in name:
            behind = per_variable.index[(per_variable[name] > 1.10 * better)]
            lines.append(
                f"\n{name}: not within 10 % of the better of linear and {label} on: "
                + (", ".join(v for v in behind if v != "mean") or "none")
            )
    lines += ["", pd.DataFrame(runs).to_string(index=False)]
    report = "\n".join(lines)
    print(report)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.md").write_text(report + "\n")
    per_variable.to_csv(out / "per_variable.csv")
    per_seed.to_csv(out / "per_seed.csv")
    results = Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    tag = Path(args.config).stem if args.config else "embedded"
    per_variable.to_csv(results / f"hybrid-{tag}.csv", float_format="%.4f", index_label="variable")
    write_versions(results / f"hybrid-{tag}.csv")
    per_seed.to_csv(results / f"hybrid-{tag}-seeds.csv", float_format="%.4f", index_label="run")
    print(f"linear: {linear.describe()}; tables in {results}")


if __name__ == "__main__":
    main()
