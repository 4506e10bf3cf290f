"""The figures' shared pieces: pyplot without a screen, a panel per variable, saving, and
every axis's label with its unit.

Every axis carries its unit: a physical variable's (:func:`axis_label`, from
:func:`variable_units`; a variable of users' own records, whose units the package does not
know, shows its bare name), seconds for time, and ``2 sigma`` for the paper's normalized
quantities (:data:`STATISTIC_LABELS`, :data:`RESIDUAL_LABEL`). The report, replay, reproduce
and compare draw with these.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

#: Axis labels of the paper's normalized quantities. r = (y - f) / (2 sigma_i), sigma_i the
#: spread of variable i's truths over the evaluated windows, is in units of 2 sigma_i, and so
#: are its mean and the NRMSE (the mean over windows of r's RMS); its variance is in
#: (2 sigma_i)^2; its skewness and kurtosis have no unit.
STATISTIC_LABELS = {
    "NRMSE": "NRMSE (2 sigma units)",
    "mean": "mean of r (2 sigma units)",
    "variance": "variance of r ((2 sigma)^2 units)",
    "skewness": "skewness of r (dimensionless)",
    "kurtosis": "kurtosis of r (dimensionless)",
}

RESIDUAL_LABEL = "r (2 sigma units)"

DENSITY_LABEL = "PDF of r (per 2 sigma unit)"


def variable_units(data_config) -> dict[str, str]:
    """The unit of each variable of the data ``data_config`` (a
    :class:`~hpo_nowcast.config.DataConfig`) describes: the embedded surrogate's
    (:data:`hpo_nowcast.data.seakeeping.UNITS`: m, deg); none for users' own records, whose units
    the package is not told (their axes show the bare variable name)."""
    from hpo_nowcast.data.seakeeping import UNITS

    return dict(UNITS) if getattr(data_config, "source", None) == "embedded" else {}


def axis_label(variable: str, units: Mapping[str, str] | None = None) -> str:
    """The axis label of a physical ``variable``: ``"roll (deg)"`` where ``units`` (variable
    -> unit, as :func:`variable_units` gives them) knows its unit, else the bare name."""
    unit = (units or {}).get(variable)
    return f"{variable} ({unit})" if unit else variable


def pyplot():
    """matplotlib's pyplot on the Agg backend (no screen needed), imported on first use."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(plt, figure, path: Path) -> Path:
    """Lay out, write at 100 dpi and close ``figure``; returns ``path``."""
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path


def panel_columns(count: int) -> int:
    return min(5, count)


def panel_grid(plt, count: int, width: float = 3.2, height: float = 2.5):
    """A figure of ``count`` panels, at most 5 a row (one per variable); returns the figure
    and its visible axes in order."""
    columns = panel_columns(count)
    rows = -(-count // columns)
    figure, axes = plt.subplots(
        rows, columns, figsize=(width * columns, height * rows), squeeze=False
    )
    for axis in axes.flat[count:]:
        axis.set_visible(False)
    return figure, axes.flat
