"""The on-line linear map: exactly the batch ridge-toward-prior fit it claims, no wind-up on dead
channels, tracking a change of sea, refusals, and the shapes the Nowcaster hands it."""

import re

import numpy as np
import pytest
import torch

from hpo_nowcast.models.baselines import LinearBaseline
from hpo_nowcast.onboard.online_map import OnlineLinearMap

FLOOR = 1e-2


def _record(seed: int, count: int, features: int, outputs: int, noise: float = 0.1, decades=4):
    """A stationary noisy linear record: windows whose feature scales fall over ``decades``
    decades (variances over twice as many), a true map, and the targets."""
    rng = np.random.default_rng(seed)
    scales = 10.0 ** (-decades * np.arange(features) / max(features - 1, 1))
    x = rng.uniform(-1, 1, (count, features)) * scales
    true = rng.standard_normal((features + 1, outputs))
    y = x @ true[:-1] + true[-1] + noise * rng.standard_normal((count, outputs))
    return x, y, true


def _regulariser(model: OnlineLinearMap, count: int) -> np.ndarray:
    """D after ``count`` updates, accumulated from the pseudo-observation schedule: D_0[j] =
    floor / lambda^j, then lambda^N D_0[j] + sum of lambda^(N - t) c over the updates t (from
    0) with t mod (P + 1) = j."""
    lam, n = model.forgetting, model.features + 1
    information = FLOOR / lam ** np.arange(n)  # the sawtooth's steady phase
    for t in range(count):
        information *= lam
        information[t % n] += model.pseudo_weight
    return information


def _apply(x: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """W' [x; 1] for (N, P) windows."""
    return x @ weights[:-1] + weights[-1]


def _batch_weights(model: OnlineLinearMap, prior: np.ndarray, x: np.ndarray, y: np.ndarray):
    """The closed-form minimiser of the problem the module's docstring states, with the same
    regulariser D: W = (Z' L Z + diag D)^-1 (Z' L Y + diag D prior), L = diag lambda^(N - t)."""
    lam, count = model.forgetting, len(x)
    information = _regulariser(model, count)
    z = np.hstack([x, np.ones((count, 1))])
    weighted = z * (lam ** np.arange(count - 1, -1, -1))[:, None]
    weights = np.linalg.solve(
        weighted.T @ z + np.diag(information), weighted.T @ y + information[:, None] * prior
    )
    return weights, information


def _learn(model: OnlineLinearMap, x: np.ndarray, y: np.ndarray) -> OnlineLinearMap:
    for window, target in zip(x, y, strict=True):
        model.update(window, target)
    return model


def test_the_pseudo_weight_is_the_one_derived():
    """c = floor (1 - lambda^n) / lambda^(n - 1), n = P + 1; 0 without forgetting."""
    lam, n = 0.998, 251
    model = OnlineLinearMap(np.zeros((n, 3)), forgetting=lam, floor=FLOOR)
    assert model.pseudo_weight == pytest.approx(FLOOR * (1 - lam**n) / lam ** (n - 1), rel=1e-12)
    assert OnlineLinearMap(np.zeros((n, 3)), forgetting=1.0, floor=FLOOR).pseudo_weight == 0.0


def test_without_forgetting_it_is_ridge_toward_the_prior():
    """With forgetting 1 the regulariser is exactly floor I (c = 0, nothing decays): the on-line
    forecasts equal W* = (Z'Z + floor I)^-1 (Z'Y + floor prior)'s to rtol 1e-6 (atol 1e-9)."""
    x, y, _ = _record(0, 500, 20, 6)
    prior = 0.5 * np.random.default_rng(1).standard_normal((21, 6))
    model = _learn(OnlineLinearMap(prior, forgetting=1.0, floor=FLOOR), x, y)
    z = np.hstack([x, np.ones((len(x), 1))])
    expected = np.linalg.solve(z.T @ z + FLOOR * np.eye(21), z.T @ y + FLOOR * prior)
    probe, _, _ = _record(2, 50, 20, 6)
    np.testing.assert_allclose(model.predict(probe), _apply(probe, expected), 1e-6, 1e-9)
    np.testing.assert_allclose(model.weights, expected, rtol=1e-6, atol=1e-6)
    assert model.updates == 500 and model.skipped == 0


@pytest.mark.parametrize("forgetting", [0.99, 0.95])
def test_with_forgetting_it_is_the_weighted_batch_fit(forgetting):
    """After every number of updates (within a first cycle, after a few, after many memory
    lengths) the forecasts equal the closed form of the same forgetting-weighted problem with
    the same pseudo-observations to rtol 1e-6 (atol 1e-9); its regulariser stays in
    [floor, floor / lambda^P]."""
    x, y, _ = _record(3, 400, 20, 6)
    prior = 0.5 * np.random.default_rng(4).standard_normal((21, 6))
    probe, _, _ = _record(5, 50, 20, 6)
    for count in (7, 60, 400):
        model = _learn(
            OnlineLinearMap(prior, forgetting=forgetting, floor=FLOOR), x[:count], y[:count]
        )
        expected, information = _batch_weights(model, prior, x[:count], y[:count])
        np.testing.assert_allclose(
            model.predict(probe), _apply(probe, expected), rtol=1e-6, atol=1e-9
        )
        np.testing.assert_allclose(model.weights, expected, rtol=1e-6, atol=1e-6)
        assert information.min() >= FLOOR * (1 - 1e-12)
        assert information.max() <= FLOOR / forgetting**20 * (1 + 1e-12)


def test_the_window_s_22_decades_at_full_size_still_match_the_batch_fit():
    """P = 250, Q = 300, feature scales over 11 decades (variances over 22): the forecasts equal
    the batch fit's to rtol 1e-6 (atol 1e-9) after 600 updates."""
    x, y, _ = _record(6, 600, 250, 300, decades=11)
    prior = 0.1 * np.random.default_rng(7).standard_normal((251, 300))
    model = _learn(OnlineLinearMap(prior, forgetting=0.998, floor=FLOOR), x, y)
    expected, _ = _batch_weights(model, prior, x, y)
    probe, _, _ = _record(8, 20, 250, 300, decades=11)
    np.testing.assert_allclose(model.predict(probe), _apply(probe, expected), rtol=1e-6, atol=1e-9)


def test_dead_channels_do_not_wind_up():
    """20,000 updates at forgetting 0.99 (plain forgetting would grow P by 0.99^-20000 ~ 1e87)
    with two dead channels and one at 1e-11 (variance 1e-22): P stays below I / floor, the
    dead channels' weights stay exactly the prior's, and everything stays finite."""
    count, features, outputs, lam = 20_000, 20, 4, 0.99
    x, y, _ = _record(9, count, features, outputs, decades=1)
    dead = [3, 11]
    x[:, dead] = 0.0
    x[:, 7] *= 1e-11
    prior = 0.5 * np.random.default_rng(10).standard_normal((features + 1, outputs))
    model = OnlineLinearMap(prior, forgetting=lam, floor=FLOOR)
    largest = 0.0
    for window, target in zip(x, y, strict=True):
        model.update(window, target)
        largest = max(largest, float(np.diagonal(model.covariance).max()))
    assert largest <= (1 + 1e-9) / FLOOR
    p = model.covariance
    assert np.linalg.eigvalsh((p + p.T) / 2).max() <= (1 + 1e-9) / FLOOR
    np.testing.assert_allclose(p, p.T, rtol=0, atol=1e-9 / FLOOR)
    np.testing.assert_array_equal(model.weights[dead], prior[dead])
    # A dead channel's information is its regulariser alone, exactly the derived schedule's.
    information = _regulariser(model, count)
    np.testing.assert_allclose(1 / np.diagonal(p)[dead], information[dead], rtol=1e-9)
    assert np.isfinite(model.weights).all() and np.isfinite(p).all()
    assert model.updates == count


def test_it_tracks_a_change_of_sea():
    """The true map switches halfway: at forgetting 0.98 (memory 50 updates) the a priori
    forecast error is far above the noise just after the switch and back within 30 % of it
    5 to 10 memory lengths later; without forgetting it is still far above it then."""
    half, features, outputs, noise, lam = 1500, 6, 3, 0.05, 0.98
    rng = np.random.default_rng(11)
    x = rng.uniform(-1, 1, (2 * half, features))
    before, after = rng.standard_normal((2, features + 1, outputs))
    y = np.concatenate(
        [_apply(x[:half], before), _apply(x[half:], after)]
    ) + noise * rng.standard_normal((2 * half, outputs))

    def errors(forgetting: float) -> np.ndarray:
        model = OnlineLinearMap(np.zeros((features + 1, outputs)), forgetting, floor=FLOOR)
        squared = np.empty(2 * half)
        for t, (window, target) in enumerate(zip(x, y, strict=True)):
            squared[t] = np.mean((model.predict(window) - target) ** 2)
            model.update(window, target)
        return squared

    memory = round(1 / (1 - lam))
    settled = slice(half + 5 * memory, half + 10 * memory)
    tracking, fixed = errors(lam), errors(1.0)
    assert tracking[half : half + 10].mean() > 20 * noise**2
    assert tracking[settled].mean() < 1.3 * noise**2
    assert fixed[settled].mean() > 5 * noise**2


def test_non_finite_observations_are_skipped_and_counted():
    x, y, _ = _record(12, 3, 4, 2)
    prior = np.ones((5, 2))
    model = OnlineLinearMap(prior, forgetting=0.99, floor=FLOOR)
    initial = model.covariance.copy()
    model.update(np.array([0.1, np.nan, 0.2, 0.3]), y[0])
    model.update(x[0], np.array([np.inf, 1.0]))
    model.update(x[0], np.array([0.0, -np.inf]))
    assert (model.updates, model.skipped) == (0, 3)
    np.testing.assert_array_equal(model.weights, prior)
    np.testing.assert_array_equal(model.covariance, initial)
    # A skip is not a step: the cycle and the forgetting carry on as if it never came.
    model.update(x[1], y[1])
    fresh = OnlineLinearMap(prior, forgetting=0.99, floor=FLOOR)
    fresh.update(x[1], y[1])
    np.testing.assert_array_equal(model.weights, fresh.weights)
    assert (model.updates, model.skipped) == (1, 3)


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        ({"forgetting": 0}, "forgetting: a number in (0, 1], not 0"),
        ({"forgetting": 1.5}, "forgetting: a number in (0, 1], not 1.5"),
        ({"forgetting": float("nan")}, "forgetting: a number in (0, 1], not nan"),
        ({"forgetting": "0.99"}, "forgetting: a number in (0, 1], not '0.99'"),
        ({"floor": 0.0}, "floor: a positive finite number, not 0.0"),
        ({"floor": -1}, "floor: a positive finite number, not -1"),
        ({"floor": float("inf")}, "floor: a positive finite number, not inf"),
        ({"prior": np.ones(5)}, "prior: a 2-D (P + 1, Q) array of weights, not shape (5,)"),
        ({"prior": np.ones((4, 0))}, "prior: a 2-D (P + 1, Q) array of weights, not shape (4, 0)"),
        ({"prior": np.array([[1.0], [np.nan]])}, "prior: has non-finite weights"),
        (
            {"prior": np.ones((251, 2)), "forgetting": 0.05},
            "forgetting: 0.05 forgets too fast for 251 regressors cycled one per update",
        ),
    ],
)
def test_bad_arguments_name_the_argument(arguments, message):
    arguments = {"prior": np.ones((5, 2))} | arguments
    with pytest.raises(ValueError, match=re.escape(message)):
        OnlineLinearMap(**arguments)


def test_windows_and_targets_of_the_wrong_size_are_refused():
    model = OnlineLinearMap(np.ones((7, 4)))
    with pytest.raises(ValueError, match=re.escape("x: a window of 6 values (T x D), not 5")):
        model.update(np.ones(5), np.ones(4))
    with pytest.raises(ValueError, match=re.escape("y: 4 values (T' x K) expected, not 3")):
        model.update(np.ones(6), np.ones(3))
    with pytest.raises(ValueError, match=re.escape("x: windows of 6 values (T x D) expected")):
        model.predict(np.ones((2, 2, 2)))


def test_windows_and_forecasts_of_any_shape():
    """(T, D) windows and (T', K) targets are flattened row-major; (N, P) and (N, T, D) batches
    give (N, Q) forecasts, one window (Q,)."""
    steps, variables, ahead, targets = 3, 2, 2, 2
    x, y, _ = _record(13, 40, steps * variables, ahead * targets)
    shaped = _learn(
        OnlineLinearMap(np.zeros((7, 4)), forgetting=0.99),
        x.reshape(-1, steps, variables),
        y.reshape(-1, ahead, targets),
    )
    flat = _learn(OnlineLinearMap(np.zeros((7, 4)), forgetting=0.99), x, y)
    np.testing.assert_array_equal(shaped.weights, flat.weights)
    expected = _apply(x[:5], flat.weights)
    assert shaped.predict(x[0].reshape(steps, variables)).shape == (4,)
    np.testing.assert_allclose(shaped.predict(x[0].reshape(steps, variables)), expected[0])
    np.testing.assert_allclose(shaped.predict(x[:5]), expected)
    np.testing.assert_allclose(shaped.predict(x[:5].reshape(5, steps, variables)), expected)


def test_the_layout_is_the_linear_baseline_s():
    """A fitted LinearBaseline's weights as the prior forecast what the baseline does."""
    rng = np.random.default_rng(14)
    windows = torch.tensor(rng.uniform(-1, 1, (60, 5, 3)))
    outcomes = torch.tensor(rng.uniform(-1, 1, (60, 4, 2)))

    class Windows:
        def tensors(self):
            return windows, outcomes

    baseline = LinearBaseline(1e-3).fit(Windows())
    model = OnlineLinearMap(baseline.weights)
    np.testing.assert_allclose(
        model.predict(windows.numpy()), baseline.predict(windows).reshape(60, 8), rtol=1e-12
    )


def test_the_ship_size_map_runs_and_resets():
    """P = 250 (25 steps x 10 variables), Q = 300 (30 x 10): shapes, symmetry, a bounded P,
    read-only views, and a reset that replays identically."""
    rng = np.random.default_rng(15)
    prior = 0.01 * rng.standard_normal((251, 300))
    x = rng.uniform(-1, 1, (200, 25, 10))
    y = rng.uniform(-1, 1, (200, 30, 10))
    model = _learn(OnlineLinearMap(prior), x, y)
    assert model.features == 250 and model.outputs == 300 and model.updates == 200
    assert model.weights.shape == (251, 300) and model.covariance.shape == (251, 251)
    assert model.predict(x[0]).shape == (300,) and model.predict(x[:3]).shape == (3, 300)
    p = model.covariance
    np.testing.assert_allclose(p, p.T, rtol=0, atol=1e-9 / FLOOR)
    assert np.linalg.eigvalsh((p + p.T) / 2).max() <= (1 + 1e-9) / FLOOR
    with pytest.raises(ValueError, match="read-only"):
        model.weights[0, 0] = 1.0
    learnt = model.weights.copy()
    model.reset()
    assert (model.updates, model.skipped) == (0, 0)
    np.testing.assert_array_equal(model.weights, prior)
    np.testing.assert_array_equal(np.diagonal(model.covariance), 1 / model.initial_information)
    np.testing.assert_array_equal(_learn(model, x, y).weights, learnt)
