import numpy as np
import pytest
import torch

from hpo_nowcast.metrics import nrmse
from hpo_nowcast.models.baselines import LinearBaseline, persistence


def test_nrmse_hand_computed():
    # Two windows, two steps, one variable. True values 0, 2, 4, 6: sigma = sqrt(5).
    y = np.array([[[0.0], [2.0]], [[4.0], [6.0]]])
    f = np.array([[[1.0], [2.0]], [[4.0], [3.0]]])
    sigma = np.sqrt(5.0)
    window_1 = np.sqrt(((1 / (2 * sigma)) ** 2 + 0) / 2)
    window_2 = np.sqrt((0 + (3 / (2 * sigma)) ** 2) / 2)
    assert nrmse(y, f)[0] == pytest.approx((window_1 + window_2) / 2)


def test_no_spread_has_no_nrmse():
    y = np.zeros((3, 4, 2))
    y[..., 0] = np.arange(12).reshape(3, 4)
    result = nrmse(y, y + 0.1)
    assert np.isfinite(result[0]) and np.isnan(result[1])


def test_perfect_prediction_is_zero():
    y = np.random.default_rng(0).standard_normal((5, 30, 3))
    np.testing.assert_allclose(nrmse(y, y), 0.0)


def test_persistence_holds_the_last_value():
    x = torch.arange(24, dtype=torch.float32).reshape(2, 4, 3)
    guess = persistence(x, ("a", "b", "c"), ("c", "a"), decoder_steps=3)
    assert guess.shape == (2, 3, 2)
    np.testing.assert_array_equal(guess[1, :, 0], [23, 23, 23])
    np.testing.assert_array_equal(guess[0, :, 1], [9, 9, 9])
    assert persistence(x, ("a", "b", "c"), ("d",), 3) is None


class _Windows:
    def __init__(self, x, y):
        self.x, self.y = x, y

    def tensors(self):
        return self.x, self.y


def test_linear_baseline_recovers_a_linear_map():
    rng = np.random.default_rng(0)
    x = torch.tensor(rng.standard_normal((500, 4, 2)), dtype=torch.float32)
    weights = rng.standard_normal((8, 6))
    y = torch.tensor((x.reshape(500, 8).numpy() @ weights + 0.5).reshape(500, 3, 2))
    model = LinearBaseline(ridge=1e-9).fit(_Windows(x, y))
    np.testing.assert_allclose(model.predict(x), y.numpy(), atol=1e-4)
