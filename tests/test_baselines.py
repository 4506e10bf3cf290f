"""The linear baseline: its closed-form ridge path, and the ridge chosen on validation."""

import numpy as np
import pytest
import torch

from hpo_nowcast.models.baselines import RIDGE_PATH, LinearBaseline


class _Windows:
    def __init__(self, x, y):
        self.x, self.y = x, y

    def tensors(self):
        return self.x, self.y


def _windows(seed: int, n: int = 400, noise: float = 0.3) -> _Windows:
    """Windows of a noisy linear map whose inputs are nearly collinear (ridge matters)."""
    rng = np.random.default_rng(seed)
    base = rng.standard_normal((n, 1, 3))
    x = base + 0.01 * rng.standard_normal((n, 5, 3))  # 5 steps of almost the same 3 values
    weights = np.random.default_rng(99).standard_normal((15, 8))
    y = x.reshape(n, 15) @ weights + 0.2 + noise * rng.standard_normal((n, 8))
    return _Windows(torch.tensor(x), torch.tensor(y.reshape(n, 4, 2)))


@pytest.mark.parametrize("ridge", [1e-6, 1e-3, 1e-1])
def test_the_closed_form_path_equals_a_direct_solve(ridge):
    train = _windows(0)
    model = LinearBaseline(ridge).fit(train)
    x = train.x.reshape(len(train.x), -1).numpy()
    y = train.y.reshape(len(train.y), -1).numpy()
    features = np.hstack([x, np.ones((len(x), 1))])
    penalty = ridge * np.eye(features.shape[1])
    penalty[-1, -1] = 0.0  # the intercept is not penalised
    n = len(features)
    direct = np.linalg.solve(features.T @ features / n + penalty, features.T @ y / n)
    expected = (features @ direct).reshape(train.y.shape)
    predicted = model.predict(train.x)
    assert np.max(np.abs(predicted - expected)) <= 1e-8 * np.max(np.abs(expected))


def test_auto_chooses_per_variable_the_ridge_with_the_lowest_validation_mse():
    train, validation = _windows(0, n=60, noise=1.0), _windows(1)
    auto = LinearBaseline("auto").fit(train, validation)
    xv, yv = validation.tensors()
    errors = np.array(
        [
            np.mean((LinearBaseline(r).fit(train).predict(xv) - yv.numpy()) ** 2, axis=(0, 1))
            for r in RIDGE_PATH
        ]
    )  # (ridges, K), each ridge fitted on its own
    np.testing.assert_array_equal(auto.ridges, np.array(RIDGE_PATH)[errors.argmin(axis=0)])
    auto_errors = np.mean((auto.predict(xv) - yv.numpy()) ** 2, axis=(0, 1))
    np.testing.assert_allclose(auto_errors, errors.min(axis=0), rtol=1e-10)
    assert "chosen on validation" in auto.describe()


def test_auto_needs_validation_windows_and_bad_ridges_are_refused():
    with pytest.raises(ValueError, match="validation"):
        LinearBaseline("auto").fit(_windows(0))
    with pytest.raises(ValueError, match="non-negative"):
        LinearBaseline(-1.0)


def test_ridge_zero_is_least_squares_on_an_exactly_linear_map():
    rng = np.random.default_rng(0)
    x = torch.tensor(rng.standard_normal((300, 4, 2)))
    weights = rng.standard_normal((8, 6))
    y = torch.tensor((x.reshape(300, 8).numpy() @ weights + 0.5).reshape(300, 3, 2))
    np.testing.assert_allclose(LinearBaseline(0.0).fit(_Windows(x, y)).predict(x), y, atol=1e-9)


LINEAR_MAP_SCORES = """
import numpy as np
from hpo_nowcast.models.baselines import linear_baseline
from hpo_nowcast.config import RunConfig
from hpo_nowcast.metrics import nrmse
from hpo_nowcast.data.windows import prepare_data
data = prepare_data(RunConfig().data)
x, y = data.test.tensors()
scores = nrmse(data.to_physical(y.numpy()), data.to_physical(linear_baseline(data).predict(x)))
print(" ".join(repr(float(s)) for s in scores))
"""


@pytest.mark.slow
def test_the_tuned_linear_map_does_not_move_with_the_blas_threads():
    """The surrogate's near-exact motion maps once moved by up to 40 % between 1 and 2 BLAS
    threads (an eigendecomposition of X'X inverting its round-off); the SVD resolves them."""
    import os
    import subprocess
    import sys

    scores = []
    for threads in ("1", "2"):
        env = {**os.environ, "OMP_NUM_THREADS": threads, "OPENBLAS_NUM_THREADS": threads}
        done = subprocess.run(
            [sys.executable, "-c", LINEAR_MAP_SCORES], env=env, capture_output=True, text=True
        )
        assert done.returncode == 0, done.stderr
        scores.append(np.array(done.stdout.split(), dtype=float))
    np.testing.assert_allclose(scores[0], scores[1], rtol=1e-5)
