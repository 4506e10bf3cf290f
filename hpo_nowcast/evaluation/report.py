"""The evaluation report of a study's best trials: the paper's tables and figures, and more.

Per trial (``report/trial-<n>/``): the NRMSE table of the training and test sets next to
persistence and the linear map (the paper's Table 2), residual statistics (its Fig. 3) and
residual PDFs by kernel density estimate (Fig. 4), nowcast examples with the band (Fig. 5),
and what the paper does not show: band coverage and CRPS before and after calibration, and
NRMSE by predicted step. ``report.md`` ties the trials together.

Every axis carries its unit: a physical variable's (:func:`axis_label`, from
:func:`variable_units`; a variable of users' own records, whose units the package does not
know, shows its bare name), seconds for time, and ``2 sigma`` for the paper's normalized
quantities (:data:`STATISTIC_LABELS`, :data:`RESIDUAL_LABEL`).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from hpo_nowcast.evaluation.figures import (
    DENSITY_LABEL,
    RESIDUAL_LABEL,
    STATISTIC_LABELS,
    axis_label,
    panel_columns,
    panel_grid,
    pyplot,
    save_figure,
)
from hpo_nowcast.evaluation.forecasts import MonteCarloForecast, TrialEvaluation
from hpo_nowcast.metrics import normalized_residuals, nrmse, residual_moments
from hpo_nowcast.tables import markdown_table


def nrmse_columns(evaluation: TrialEvaluation, parts=("train", "test")) -> pd.DataFrame:
    """Columns (part, predictor) of NRMSE per variable, with the mean row (Table 2)."""
    columns = {}
    for part in parts:
        forecast = evaluation.forecasts[part]
        columns[(part, evaluation.label)] = nrmse(forecast.truth, forecast.mean)
        for name, guess in evaluation.baselines[part].items():
            columns[(part, name)] = (
                np.full(len(evaluation.targets), np.nan)
                if guess is None
                else nrmse(forecast.truth, guess)
            )
    frame = pd.DataFrame(columns, index=list(evaluation.targets))
    frame.columns = pd.MultiIndex.from_tuples(frame.columns)
    frame.loc["mean"] = frame.mean(axis=0, skipna=True)
    return frame


def residual_table(evaluation: TrialEvaluation) -> pd.DataFrame:
    """Mean, variance, skewness, kurtosis of r = (y - f) / (2 sigma) per part and variable."""
    rows = []
    for part in ("train", "test"):
        forecast = evaluation.forecasts[part]
        moments = residual_moments(normalized_residuals(forecast.truth, forecast.mean))
        for i, variable in enumerate(evaluation.targets):
            rows.append(
                {"part": part, "variable": variable, **{k: v[i] for k, v in moments.items()}}
            )
    return pd.DataFrame(rows)


def write_trial_report(
    evaluation: TrialEvaluation, folder: Path, units: Mapping[str, str] | None = None
) -> list[Path]:
    """Tables (CSV and Markdown) and figures (PNG) of one trial under ``folder``; ``units``
    (variable -> unit, :func:`variable_units`) label the physical axes: a variable without
    one shows its bare name."""
    folder.mkdir(parents=True, exist_ok=True)
    files = []
    table = nrmse_columns(evaluation)
    table.to_csv(folder / "nrmse.csv")
    (folder / "nrmse.md").write_text(markdown_table(table) + "\n")
    scores = evaluation.scores.copy()
    scores.insert(
        2, "validation_coverage_calibrated", evaluation.validation_scores["coverage_calibrated"]
    )
    scores.to_csv(folder / "scores.csv")
    (folder / "scores.md").write_text(markdown_table(scores, ".3f") + "\n")
    evaluation.steps.to_csv(folder / "nrmse_by_step.csv")
    np.savez_compressed(  # the raw forecasts, to compute any other score from
        folder / "forecasts.npz",
        **{
            f"{part}_{name}": getattr(forecast, name).astype(np.float32)
            for part, forecast in evaluation.forecasts.items()
            for name in ("truth", "mean", "std")
        },
        **{f"{part}_index": f.index for part, f in evaluation.forecasts.items()},
        test_std_adaptive=evaluation.adapted_test_std.astype(np.float32),
        **{f"{part}_start": f.start for part, f in evaluation.forecasts.items()},
        **{f"{part}_segment": f.segment for part, f in evaluation.forecasts.items()},
        variance_scale=evaluation.calibration.variance_scale,
        adaptive_gain=evaluation.calibration.adaptive_gain,
        targets=np.array(evaluation.targets),
    )
    residuals = residual_table(evaluation)
    residuals.to_csv(folder / "residual_stats.csv", index=False)
    files += [folder / n for n in ("nrmse.csv", "nrmse.md", "scores.csv", "scores.md")]
    files += [folder / "nrmse_by_step.csv", folder / "residual_stats.csv"]
    files.append(plot_residual_stats(residuals, evaluation, folder / "residual_stats.png"))
    files.append(plot_residual_pdfs(evaluation, folder / "residual_pdf.png"))
    files.append(plot_examples(evaluation, folder / "examples.png", units=units))
    files.append(plot_steps(evaluation, folder / "nrmse_by_step.png"))
    files.append(plot_coverage(evaluation, folder / "coverage.png"))
    evaluation.files = files
    return files


def plot_residual_stats(residuals: pd.DataFrame, evaluation: TrialEvaluation, path: Path) -> Path:
    plt = pyplot()
    figure, axes = plt.subplots(1, 4, figsize=(16, 3.6))
    variables = list(evaluation.targets)
    position = np.arange(len(variables))
    for axis, moment in zip(axes, ("mean", "variance", "skewness", "kurtosis"), strict=True):
        for offset, part in ((-0.2, "train"), (0.2, "test")):
            values = (
                residuals[residuals["part"] == part].set_index("variable").loc[variables, moment]
            )
            axis.bar(position + offset, values, width=0.4, label=part)
        if moment == "kurtosis":
            axis.axhline(3, color="black", linewidth=0.8, linestyle=":")
        axis.set_xticks(position, variables, rotation=60)
        axis.set_title(moment + (" (Gaussian: 3)" if moment == "kurtosis" else ""))
        axis.set_ylabel(STATISTIC_LABELS[moment])
        axis.grid(True, axis="y", alpha=0.3)
    axes[0].legend()
    figure.suptitle(f"{evaluation.label}: residual statistics, r = (y - f) / (2 sigma)")
    return save_figure(plt, figure, path)


def plot_kde(axis, residuals: np.ndarray, rng: np.random.Generator, points: int, label: str):
    """The residuals' PDF by kernel density (at most ``points`` of them), between their 0.1 %
    and 99.9 % quantiles; nothing where they are too few or all equal."""
    from scipy.stats import gaussian_kde

    r = residuals.ravel()
    r = r[np.isfinite(r)]
    if len(r) < 2 or np.std(r) == 0:
        return
    sample = r if len(r) <= points else rng.choice(r, points, replace=False)
    grid = np.linspace(np.quantile(r, 0.001), np.quantile(r, 0.999), 200)
    axis.plot(grid, gaussian_kde(sample)(grid), label=label)


def label_residual_pdf(axis, variable: str, panel: int, columns: int) -> None:
    """Title, axis labels and grid of one residual-PDF panel of a
    :func:`~hpo_nowcast.evaluation.figures.panel_grid`: r on every panel's x axis, the
    density on the first column's y axis."""
    axis.set_title(variable)
    axis.set_xlabel(RESIDUAL_LABEL, fontsize=8)
    if panel % columns == 0:
        axis.set_ylabel(DENSITY_LABEL, fontsize=8)
    axis.grid(True, alpha=0.3)


def plot_residual_pdfs(evaluation: TrialEvaluation, path: Path, points: int = 20000) -> Path:
    plt = pyplot()
    figure, axes = panel_grid(plt, len(evaluation.targets))
    rng = np.random.default_rng(0)
    for i, (axis, variable) in enumerate(zip(axes, evaluation.targets, strict=False)):
        for part in ("train", "test"):
            forecast = evaluation.forecasts[part]
            residuals = normalized_residuals(forecast.truth, forecast.mean)[..., i]
            plot_kde(axis, residuals, rng, points=points, label=part)
        label_residual_pdf(axis, variable, i, columns=panel_columns(len(evaluation.targets)))
    axes[0].legend(fontsize=8)
    figure.suptitle(f"{evaluation.label}: residual PDFs (kernel density), r = (y - f) / (2 sigma)")
    return save_figure(plt, figure, path)


def example_window(forecast: MonteCarloForecast) -> int:
    """The test window with the widest spread of truth: one worth looking at."""
    spread = forecast.truth.std(axis=1).sum(axis=1)
    return int(np.argmax(spread))


def plot_examples(
    evaluation: TrialEvaluation,
    path: Path,
    window: int | None = None,
    units: Mapping[str, str] | None = None,
) -> Path:
    """The paper's Fig. 5 of one trial: a test window's observed past, truth, MC mean and
    bands per target, against time from the forecast's issue (s); each panel's y axis is its
    variable with its unit (``units``, :func:`axis_label`)."""
    plt = pyplot()
    forecast = evaluation.forecasts["test"]
    w = example_window(forecast) if window is None else window
    observed = evaluation.observed_test[forecast.index[w]]
    steps_in, steps_out = observed.shape[0], forecast.truth.shape[1]
    past = (np.arange(steps_in) - steps_in + 1) / evaluation.rate_hz
    future = (np.arange(steps_out) + 1) / evaluation.rate_hz
    calibrated = forecast.calibrated_std(evaluation.calibration)[w]
    figure, axes = panel_grid(plt, len(evaluation.targets))
    for i, (axis, variable) in enumerate(zip(axes, evaluation.targets, strict=False)):
        if variable in evaluation.inputs:
            axis.plot(
                past, observed[:, evaluation.inputs.index(variable)], color="gray", label="observed"
            )
        mean, std = forecast.mean[w, :, i], forecast.std[w, :, i]
        axis.fill_between(
            future,
            mean - 2 * calibrated[:, i],
            mean + 2 * calibrated[:, i],
            color="tab:blue",
            alpha=0.18,
            label="calibrated +-2 sigma",
        )
        axis.fill_between(
            future,
            mean - 2 * std,
            mean + 2 * std,
            color="tab:blue",
            alpha=0.35,
            label="MC +-2 sigma",
        )
        axis.plot(future, forecast.truth[w, :, i], color="black", label="truth")
        axis.plot(future, mean, color="tab:blue", label="MC mean")
        axis.axvline(0, color="gray", linewidth=0.6, linestyle=":")
        axis.set_title(variable)
        axis.set_xlabel("time from now (s)")
        axis.set_ylabel(axis_label(variable, units))
        axis.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7)
    figure.suptitle(f"{evaluation.label}: nowcast of test window {w}, mean and band")
    return save_figure(plt, figure, path)


def plot_steps(evaluation: TrialEvaluation, path: Path) -> Path:
    plt = pyplot()
    figure, axis = plt.subplots(figsize=(7, 4.2))
    steps = evaluation.steps
    for variable in evaluation.targets:
        axis.plot(steps["lead_s"], steps[variable], label=variable)
    axis.set_xlabel("lead time (s)")
    axis.set_ylabel("test NRMSE at that step (2 sigma units)")
    axis.set_title(f"{evaluation.label}: error against prediction step")
    axis.grid(True, alpha=0.3)
    axis.legend(fontsize=7, ncol=2)
    return save_figure(plt, figure, path)


SCORE_COLUMNS = (
    "nrmse",
    "coverage",
    "coverage_calibrated",
    "coverage_adaptive",
    "crps",
    "crps_calibrated",
    "crps_adaptive",
)


def plot_coverage(evaluation: TrialEvaluation, path: Path) -> Path:
    plt = pyplot()
    scores = evaluation.scores.drop(index="mean")
    position = np.arange(len(scores))
    figure, axis = plt.subplots(figsize=(7, 5))
    bands = {
        "coverage": "MC dropout band",
        "coverage_calibrated": "calibrated on validation",
        "coverage_adaptive": "calibrated, adaptive (as the nowcaster)",
    }
    width = 0.8 / len(bands)
    for number, (column, label) in enumerate(bands.items()):
        offset = (number - (len(bands) - 1) / 2) * width
        axis.bar(position + offset, 100 * scores[column], width=width, label=label)
    target = 100 * evaluation.calibration.target
    axis.axhline(target, color="black", linestyle=":", label="target 95 +- 2 %")
    for edge in (target - 2, target + 2):
        axis.axhline(edge, color="grey", linestyle=":", linewidth=0.6)
    axis.set_xticks(position, list(scores.index), rotation=60)
    axis.set_ylabel("test truths inside +-2 sigma (%)")
    axis.set_ylim(0, 100)
    axis.set_title(f"{evaluation.label}: band coverage on the test windows")
    axis.legend(fontsize=7, ncol=2, loc="upper center", bbox_to_anchor=(0.5, -0.22))
    return save_figure(plt, figure, path)


def table2(evaluations: list[TrialEvaluation], siblings: dict[str, Path] | None = None):
    """The paper's Table 2: train and test NRMSE of the models side by side, then the
    baselines; ``siblings`` adds the best model of other cells' evaluated studies (their
    ``report/table2.csv``)."""
    frames = [nrmse_columns(e) for e in evaluations]
    models = [
        f[[c for c in f.columns if c[1] == e.label]]
        for f, e in zip(frames, evaluations, strict=True)
    ]
    for path in (siblings or {}).values():
        other = pd.read_csv(path, header=[0, 1], index_col=0)
        baselines = {"persistence", "linear"}
        models.append(other[[c for c in other.columns if c[1] not in baselines]])
    baselines = frames[0][[c for c in frames[0].columns if c[1] in ("persistence", "linear")]]
    table = pd.concat([*models, baselines], axis=1)
    order = [c for part in ("train", "test") for c in table.columns if c[0] == part]
    return table[order]


def _importance_section(importance: pd.DataFrame | None) -> list[str]:
    """The report's lines on which hyperparameters matter (none without importances)."""
    if importance is None or not len(importance):
        return []
    return [
        "## Which hyperparameters matter",
        "",
        "Optuna's fANOVA (a random forest's variance split) and PED-ANOVA (the best "
        "trials' parameters against all), each normalized to sum to 1, over the study's "
        f"{int(importance['trials'].iloc[0])} complete trials:",
        "",
        markdown_table(importance, ".3f", index=False),
        "",
        "![importances](importances.png)",
        "",
    ]


def write_study_report(
    study: str,
    evaluations: list[TrialEvaluation],
    folder: Path,
    siblings: dict[str, Path],
    command: str,
    seconds: float,
    peak_mib: float,
    reseed: pd.DataFrame | None = None,
    importance: pd.DataFrame | None = None,
) -> Path:
    """``report.md`` and ``table2.csv`` of a study's evaluated trials under ``folder``;
    ``importance``: the study's hyperparameter importances (``importances.png`` beside it)."""
    folder.mkdir(parents=True, exist_ok=True)
    own = table2(evaluations[:1])
    own.to_csv(folder / "table2.csv")  # this study's best model, for other cells' reports
    combined = table2(evaluations, siblings)
    combined.to_csv(folder / "table2_all.csv")
    lines = [
        f"# Evaluation of study `{study}`",
        "",
        f"`{command}`: {len(evaluations)} trial(s), {seconds:.0f} s, peak resident memory "
        f"{peak_mib:.0f} MiB.",
        "",
        "Monte Carlo dropout: "
        f"{evaluations[0].forecasts['test'].mean.shape[1]} predicted steps; the model column is "
        "the MC mean, the band mean +- 2 sqrt(Var). Calibration: a variance scale per step and "
        "variable fitted on the validation windows (95 % of their truths inside the band).",
        "",
        "## Trials",
        "",
        "| trial | parameters | seconds |",
        "|---|---|---|",
    ]
    for e in evaluations:
        lines.append(f"| {e.label} | {e.params} | {e.seconds:.0f} |")
    lines += ["", "## NRMSE, training and test windows (the paper's Table 2)", ""]
    if siblings:
        lines.append(
            "Other cells, from their evaluated studies: "
            + ", ".join(f"`{s}`" for s in siblings)
            + "."
        )
        lines.append("")
    lines += [markdown_table(combined), "", f"linear: the linear map, {evaluations[0].linear}", ""]
    for e in evaluations:
        base = f"trial-{e.trial}"
        scores = e.scores
        lines += [
            f"## {e.label}",
            "",
            "Band coverage (share of test truths inside +-2 sigma; target 95 %) and CRPS "
            "(divided by 2 sigma, like the NRMSE): the MC-dropout band, the band calibrated "
            "on validation, and that band adapted online from the forecasts already "
            f"verified (gain {e.calibration.adaptive_gain:g}), as the nowcaster gives it:",
            "",
            markdown_table(scores[[c for c in SCORE_COLUMNS if c in scores]], ".3f"),
            "",
            f"![examples]({base}/examples.png)",
            "",
            f"![coverage]({base}/coverage.png)",
            "",
            f"![residual statistics]({base}/residual_stats.png)",
            "",
            f"![residual PDFs]({base}/residual_pdf.png)",
            "",
            f"![NRMSE by step]({base}/nrmse_by_step.png)",
            "",
        ]
    lines += _importance_section(importance)
    if reseed is not None and len(reseed):
        lines += [
            "## Refit at the full budget (every seed)",
            "",
            markdown_table(reseed, ".5f", index=False),
            "",
        ]
    path = folder / "report.md"
    path.write_text("\n".join(lines))
    return path
