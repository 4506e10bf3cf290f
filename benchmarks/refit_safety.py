"""A trained model's safety fitted again with this checkout's code (models/safety.py).

The safety is fitted after training from the model and its data alone, so this gives the
model that training it with this checkout would give, without training the network again.

    python benchmarks/refit_safety.py --model IN.safetensors --out OUT.safetensors
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hpo_nowcast.data.windows import prepare_data
from hpo_nowcast.models.checkpoint import load_checkpoint, save_checkpoint
from hpo_nowcast.models.safety import fit_safety


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    checkpoint = load_checkpoint(args.model)
    fit_safety(checkpoint.model, prepare_data(checkpoint.config.data))
    save_checkpoint(
        args.out,
        checkpoint.model,
        checkpoint.config,
        data=checkpoint.data,
        # the old safety is replaced by the new one (save_checkpoint takes it from the model)
        extra={
            **{k: v for k, v in checkpoint.extra.items() if k != "safety"},
            "safety_fitted_again": True,
        },
    )


if __name__ == "__main__":
    main()
