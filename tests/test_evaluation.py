"""Monte Carlo dropout evaluation, calibration, the scores against hand computations, the report."""

import math

import numpy as np
import optuna
import pytest

from hpo_nowcast.config import ModelConfig
from hpo_nowcast.evaluation.forecasts import (
    MonteCarloForecast,
    adaptive_std,
    evaluate_model,
    fit_calibration,
    monte_carlo_forecast,
    windows_per_pass,
)
from hpo_nowcast.evaluation.report import table2, write_trial_report
from hpo_nowcast.metrics import coverage, crps_gaussian, nrmse, nrmse_by_step, residual_moments
from hpo_nowcast.models.training import build_model

PNG = b"\x89PNG\r\n\x1a\n"


def tiny_model(data, dropout):
    return build_model(ModelConfig(cell="gru", hidden_units=8, dropout=dropout), data)


def test_band_has_width_with_dropout_and_none_without(data):
    with_dropout = monte_carlo_forecast(tiny_model(data, 0.3), data.test, data, samples=200)
    assert np.isfinite(with_dropout.mean).all() and np.isfinite(with_dropout.std).all()
    assert (with_dropout.std > 0).all()
    without = monte_carlo_forecast(tiny_model(data, 0.0), data.test, data, samples=200)
    assert (without.std == 0).all()
    assert with_dropout.truth.shape == (len(data.test), 5, 3)


def test_chunked_passes_give_the_same_mean_as_one_pass(data, monkeypatch):
    from hpo_nowcast.evaluation import forecasts as evaluation

    model = tiny_model(data, 0.3)
    one = monte_carlo_forecast(model, data.test, data, samples=50, seed=3)
    monkeypatch.setattr(evaluation, "PASS_MEMORY_BYTES", 1)  # one window per pass
    assert windows_per_pass(model, 50) == 1
    many = monte_carlo_forecast(model, data.test, data, samples=50, seed=3)
    # Other mask draws, same distribution: means agree to MC error, not bit for bit.
    assert np.abs(one.mean - many.mean).mean() < 0.2 * one.std.mean()
    # Same seed, same chunking: reproducible bit for bit.
    again = monte_carlo_forecast(model, data.test, data, samples=50, seed=3)
    np.testing.assert_array_equal(many.mean, again.mean)


def test_scores_against_hand_computations():
    truth = np.array([0.0, 1.0, 3.0, -2.0]).reshape(4, 1, 1)
    mean = np.zeros_like(truth)
    std = np.ones_like(truth)
    assert coverage(truth, mean, std)[0] == pytest.approx(0.75)  # |3| is outside 2 sigma
    sigma = truth.std()
    # NRMSE: one step per window, so the RMS over steps is |r|; the mean over windows.
    assert nrmse(truth, mean)[0] == pytest.approx(np.mean(np.abs(truth)) / (2 * sigma))
    # CRPS of N(0, 1) at y = 0 is 2 phi(0) - 1/sqrt(pi); with no spread it is |y - f|.
    at_mean = crps_gaussian(np.zeros((1, 1, 1)), np.zeros((1, 1, 1)), np.ones((1, 1, 1)))
    assert math.isnan(at_mean[0])  # one value has no spread: no 2 sigma to divide by
    two = np.array([0.0, 2.0]).reshape(2, 1, 1)
    crps = crps_gaussian(two, np.zeros_like(two), np.ones_like(two))[0] * 2 * two.std()
    phi0, phi2, cdf2 = 1 / math.sqrt(2 * math.pi), math.exp(-2) / math.sqrt(2 * math.pi), 0.97725
    expected = (
        (2 * phi0 - 1 / math.sqrt(math.pi))
        + (2 * (2 * cdf2 - 1) + 2 * phi2 - 1 / math.sqrt(math.pi))
    ) / 2
    assert crps == pytest.approx(expected, rel=1e-4)
    sharp = crps_gaussian(two, np.zeros_like(two), np.zeros_like(two))[0] * 2 * two.std()
    assert sharp == pytest.approx(1.0)  # the mean absolute error
    steps = nrmse_by_step(np.arange(6.0).reshape(3, 2, 1), np.zeros((3, 2, 1)))
    sigma = np.arange(6.0).std()
    assert steps[1, 0] == pytest.approx(np.sqrt(np.mean(np.array([1, 3, 5.0]) ** 2)) / (2 * sigma))
    moments = residual_moments(np.random.default_rng(0).standard_normal((20000, 1)))
    assert moments["kurtosis"][0] == pytest.approx(3.0, abs=0.1)


def test_calibration_widens_a_too_narrow_band_to_the_target():
    rng = np.random.default_rng(0)
    truth = rng.standard_normal((4000, 3, 2)) * np.array([1.0, 3.0])
    forecast = MonteCarloForecast(
        truth, np.zeros_like(truth), np.full_like(truth, 0.5), np.arange(4000)
    )
    assert coverage(truth, forecast.mean, forecast.std).max() < 0.7
    calibration = fit_calibration(forecast)
    calibrated = forecast.calibrated_std(calibration)
    np.testing.assert_allclose(coverage(truth, forecast.mean, calibrated), 0.95, atol=0.002)
    assert calibration.variance_scale.shape == (3, 2)
    # The right scale: 2 sqrt(scale) * 0.5 = 1.96 sigma, so scale = (1.96 sigma)^2.
    np.testing.assert_allclose(np.sqrt(calibration.variance_scale[:, 1]), 1.96 * 3, rtol=0.05)
    fresh = rng.standard_normal((4000, 3, 2)) * np.array([1.0, 3.0])
    assert np.all(np.abs(coverage(fresh, forecast.mean, calibrated) - 0.95) < 0.02)
    # Per step: a spread that grows with the step gets a scale that grows with it.
    growing = truth * np.array([1.0, 2.0, 4.0])[None, :, None]
    wide = MonteCarloForecast(growing, forecast.mean, forecast.std, forecast.index)
    per_step = fit_calibration(wide, kind="per-step").variance_scale[:, 0]
    assert per_step[0] < per_step[1] < per_step[2]
    assert np.all(
        fit_calibration(wide).variance_scale[:, 0] == fit_calibration(wide).variance_scale[0, 0]
    )


def stream_forecast(truth: np.ndarray, std: float, segments: int = 2) -> MonteCarloForecast:
    """Consecutive windows (one sample apart) cut into ``segments`` equal segments."""
    count = len(truth)
    segment = np.repeat(np.arange(segments), count // segments)
    start = np.arange(count) + 1000 * segment  # a break in time between segments
    return MonteCarloForecast(
        truth, np.zeros_like(truth), np.full_like(truth, std), np.arange(count), start, segment
    )


def test_adaptive_band_holds_the_target_where_a_static_one_does_not():
    rng = np.random.default_rng(1)
    # Variable 0's band is 3 times too narrow; variable 1's spread doubles halfway.
    spread = np.ones((4000, 1, 2)) * np.array([3.0, 1.0])
    spread[2000:, :, 1] = 2.0
    truth = rng.standard_normal((4000, 6, 2)) * spread
    forecast = stream_forecast(truth, std=1.0)
    static = coverage(truth, forecast.mean, forecast.std)
    assert static[0] < 0.55 and abs(static[1] - 0.95) > 0.05
    adapted = adaptive_std(forecast, forecast.std)
    np.testing.assert_allclose(coverage(truth, forecast.mean, adapted), 0.95, atol=0.01)
    second = slice(2500, 4000)  # after the shift, once it has caught up
    held = coverage(truth[second], forecast.mean[second], adapted[second])
    np.testing.assert_allclose(held, 0.95, atol=0.015)
    assert np.all(adaptive_std(forecast, forecast.std, gain=0.0) == forecast.std)


def test_adaptive_band_uses_only_truths_already_known():
    rng = np.random.default_rng(2)
    truth = rng.standard_normal((200, 5, 1))
    truth[10, 3, 0] = 0.0  # inside the band
    forecast = stream_forecast(truth, std=0.5, segments=1)
    before = adaptive_std(forecast, forecast.std)
    # Window 10's step 4 (index 3) is the sample 4 after window 10 was issued: window 14's.
    truth[10, 3, 0] = 100.0  # now outside
    after = adaptive_std(forecast, forecast.std)
    np.testing.assert_array_equal(after[:14], before[:14])
    assert np.all(after[14:20] > before[14:20])
    # Across a segment's end nothing is verified: the next segment starts from the factor.
    split = stream_forecast(truth, std=0.5, segments=2)
    first = adaptive_std(split, split.std)
    np.testing.assert_array_equal(first[100], first[99])
    assert np.all(before[100] != before[99])


def test_trial_report_writes_tables_and_valid_pngs(tmp_path, data):
    evaluation = evaluate_model(tiny_model(data, 0.3), data, "GRU trial 0", 0, {}, samples=20)
    files = write_trial_report(evaluation, tmp_path)
    pngs = [f for f in files if f.suffix == ".png"]
    assert {p.name for p in pngs} == {
        "residual_stats.png",
        "residual_pdf.png",
        "examples.png",
        "nrmse_by_step.png",
        "coverage.png",
    }
    for png in pngs:
        assert png.read_bytes()[:8] == PNG and png.stat().st_size > 5000
    table = table2([evaluation])
    assert [c[1] for c in table.columns] == ["GRU trial 0", "persistence", "linear"] * 2
    assert list(table.index) == ["a", "b", "c", "mean"]
    scores = (tmp_path / "scores.csv").read_text()
    assert "coverage_calibrated" in scores and "crps" in scores


def _labels_of_each_figure(monkeypatch) -> dict:
    """Figure file name -> (x label, y label, title) of each visible axis, as saved."""
    from hpo_nowcast.evaluation import figures as figures_module
    from hpo_nowcast.evaluation import report

    figures, save = {}, report.save_figure

    def kept(plt, figure, path):
        shown = [a for a in figure.axes if a.get_visible()]
        figures[path.name] = [(a.get_xlabel(), a.get_ylabel(), a.get_title()) for a in shown]
        return save(plt, figure, path)

    monkeypatch.setattr(report, "save_figure", kept)
    monkeypatch.setattr(figures_module, "save_figure", kept)  # what reproduce's figures call
    return figures


def test_units_label_the_axes_of_the_variables_and_a_variable_without_shows_its_name():
    from hpo_nowcast.config import DataConfig, RecordsConfig
    from hpo_nowcast.data.seakeeping import VARIABLES
    from hpo_nowcast.evaluation.figures import axis_label, variable_units

    units = variable_units(DataConfig())  # the embedded surrogate's
    assert set(units) == set(VARIABLES)
    assert [axis_label(v, units) for v in ("wave", "roll", "ip3")] == [
        "wave (m)",
        "roll (deg)",
        "ip3 (m)",
    ]
    records = DataConfig(source="records", records=RecordsConfig(files=("run.csv",)))
    assert variable_units(records) == {}  # users' records: their units are not known
    assert axis_label("roll", variable_units(records)) == "roll"
    assert axis_label("roll") == "roll"


def test_the_trial_report_figures_carry_units_on_their_axes(tmp_path, data, monkeypatch):
    figures = _labels_of_each_figure(monkeypatch)
    evaluation = evaluate_model(tiny_model(data, 0.3), data, "GRU trial 0", 0, {}, samples=20)
    write_trial_report(evaluation, tmp_path, units={"a": "m", "b": "deg"})
    examples = figures["examples.png"]  # Fig. 5: one panel per variable
    assert [(title, y) for _, y, title in examples] == [
        ("a", "a (m)"),
        ("b", "b (deg)"),
        ("c", "c"),  # no unit known: the bare name
    ]
    assert {x for x, _, _ in examples} == {"time from now (s)"}
    stats = figures["residual_stats.png"]  # Fig. 3: r is in units of 2 sigma
    assert [y for _, y, _ in stats[:2]] == [
        "mean of r (2 sigma units)",
        "variance of r ((2 sigma)^2 units)",
    ]
    assert all("dimensionless" in y for _, y, _ in stats[2:])
    pdfs = figures["residual_pdf.png"]  # Fig. 4
    assert all("2 sigma" in x for x, _, _ in pdfs) and "2 sigma" in pdfs[0][1]
    (steps,) = figures["nrmse_by_step.png"]
    assert steps[0] == "lead time (s)" and "2 sigma" in steps[1]
    # without units (the default), each variable panel shows the bare name
    write_trial_report(evaluation, tmp_path)
    assert [y for _, y, _ in figures["examples.png"]] == ["a", "b", "c"]


def test_the_reproduction_figures_carry_units_on_their_axes(tmp_path, monkeypatch):
    from hpo_nowcast.config import DataConfig
    from hpo_nowcast.evaluation.figures import variable_units
    from hpo_nowcast.experiments.reproduce_report import (
        plot_examples,
        plot_residual_pdfs,
        plot_residual_stats,
    )

    figures = _labels_of_each_figure(monkeypatch)
    rng = np.random.default_rng(0)
    truth = rng.standard_normal((6, 5, 3))
    forecast = {
        "targets": np.array(["roll", "heave", "x"]),
        "test_truth": truth,
        "test_mean": truth + 0.1 * rng.standard_normal(truth.shape),
        "test_std": np.full(truth.shape, 0.2),
        "variance_scale": np.ones((5, 3)),
    }
    forecasts = {"gru": forecast, "lstm": forecast}
    units = variable_units(DataConfig())
    plot_examples(forecasts, 10.0, tmp_path / "fig5.png", units=units)
    assert [y for _, y, _ in figures["fig5.png"]] == ["roll (deg)", "heave (m)", "x"]
    assert {x for x, _, _ in figures["fig5.png"]} == {"time ahead (s)"}
    plot_residual_stats(forecasts, tmp_path / "fig3.png")
    assert [y for _, y, _ in figures["fig3.png"]][:2] == [
        "NRMSE (2 sigma units)",
        "mean of r (2 sigma units)",
    ]
    plot_residual_pdfs(forecasts, tmp_path / "fig4.png", points=100)
    assert all("2 sigma" in x for x, _, _ in figures["fig4.png"])


@pytest.mark.slow
def test_evaluate_command_reports_calibrates_and_attaches_artifacts(tmp_path, monkeypatch, capsys):
    from helpers import run_tiny_grid_study

    from hpo_nowcast.cli import main
    from hpo_nowcast.models.checkpoint import load_checkpoint

    run_tiny_grid_study(tmp_path, monkeypatch, hidden=(4, 6, 8, 10))  # 4: importances
    capsys.readouterr()
    evaluate = [
        "evaluate",
        "--study",
        "gru-grid-quick-tiny-run",
        "--top",
        "2",
        "--samples",
        "30",
        "--no-progress",
    ]
    assert main(evaluate) == 0
    out = capsys.readouterr().out
    assert (
        "band coverage on test" in out
        and f"report: {tmp_path}/studies/runs/gru-grid-quick-tiny-run/report/report.md" in out
    )
    report = tmp_path / "studies" / "runs" / "gru-grid-quick-tiny-run" / "report"
    text = (report / "report.md").read_text()
    assert "Table 2" in text and "examples.png" in text
    assert "## Which hyperparameters matter" in text and "importances.png" in text
    storage = optuna.storages.RDBStorage(f"sqlite:///{tmp_path}/studies/runs/studies.db")
    loaded = optuna.load_study(study_name="gru-grid-quick-tiny-run", storage=storage)
    on_study = {m.filename for m in optuna.artifacts.get_all_artifact_meta(loaded)}
    assert on_study == {"importances.csv", "importances.png"}  # the dashboard's study page
    best = loaded.best_trial
    metas = optuna.artifacts.get_all_artifact_meta(best, storage=storage)
    assert "examples.png" in {m.filename for m in metas}
    store = optuna.artifacts.FileSystemArtifactStore(tmp_path / "studies" / "runs" / "artifacts")
    meta = next(m for m in metas if m.filename == "examples.png")
    optuna.artifacts.download_artifact(
        artifact_store=store, file_path=str(tmp_path / "back.png"), artifact_id=meta.artifact_id
    )
    assert (tmp_path / "back.png").read_bytes() == (
        report / f"trial-{best.number}" / "examples.png"
    ).read_bytes()
    calibrated = load_checkpoint(report / f"trial-{best.number}" / "model.safetensors")
    assert np.array(calibrated.calibration["variance_scale"]).shape == (5, 3)
    # Evaluating again (other masks: other figures) attaches nothing twice and replaces the
    # files the dashboard shows.
    first = (tmp_path / "back.png").read_bytes()
    assert main([*evaluate, "--seed", "7"]) == 0
    again = optuna.artifacts.get_all_artifact_meta(best, storage=storage)
    assert len(again) == len(metas)
    optuna.artifacts.download_artifact(
        artifact_store=store, file_path=str(tmp_path / "again.png"), artifact_id=meta.artifact_id
    )
    fresh = (report / f"trial-{best.number}" / "examples.png").read_bytes()
    assert fresh != first and (tmp_path / "again.png").read_bytes() == fresh
    capsys.readouterr()
    reseed = ["--top", "1", "--samples", "10", "--reseed", "2", "--refit-budget", "quick"]
    assert main([*evaluate[:3], *reseed, "--no-progress"]) == 0
    assert f"evaluating trial {best.number}: refit model of trial" in capsys.readouterr().out
    assert "## Refit at the full budget" in (report / "report.md").read_text()
    assert main(["evaluate", "--study", "nope"]) == 2
    assert "no study 'nope'" in capsys.readouterr().err


def test_the_adaptive_factor_stays_finite_for_a_band_of_zero_width():
    """A zero-width band misses every truth; its factor stops at the limit, never inf (an
    infinite factor on a zero width would make the band NaN)."""
    from hpo_nowcast.evaluation.band import ADAPTIVE_LIMIT, AdaptiveBand

    band = AdaptiveBand(2)
    for _ in range(100_000):
        band.update(np.ones((30, 2), dtype=bool))
    assert np.all(np.isfinite(band.factor * 0.0))
    np.testing.assert_allclose(band.factor, ADAPTIVE_LIMIT)
