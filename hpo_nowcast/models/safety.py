"""What keeps a model sound off its training sea: a robust map, a novelty switch, persistence
(handed a target for good, or a still one).

On the nearly deterministic training sea the tuned map's ridge is 0: the map leans on input
directions that barely vary there, and sensor noise, another heading or spreading excites
them (forecasts a thousand times the signal's size, docs/model.md). Four parts, fitted after
training on the training and validation parts only, and carried by the model into every
export format:

- **the robust map**: least squares for inputs that carry the sensor-noise model
  (``data.sensor_noise``). Noise of variance s^2 on a feature acts, in expectation, as a
  ridge of N s^2 on it (Bishop 1995), so the map is a ridge on the features divided by their
  noise; per target variable the multiple of that penalty is chosen on validation windows
  with noise drawn from the model (seeded) and clean targets.
- **the novelty switch**: a window's squared Mahalanobis distance to the training windows,
  per feature, over every direction above round-off. Its threshold is :data:`NOVELTY_MARGIN`
  times the validation windows' 99.9th percentile; from there to :data:`BLEND` times it, the
  output moves continuously (in the log of the distance) from the model to the robust map.
- **the persistence hand-off**: a target whose persistence beats the switched model on
  validation is served by persistence (the last observed value).
- **the still gate**: a target that kept still over the whole window (its range within
  :data:`STILL_SHARE` of its training spread: an immersion probe dry for the encoder's
  steps) is served by persistence, for the targets at rest in training (still over at least
  :data:`REST_SHARE` of the training windows: the probes). A dry probe stays dry more often
  than the network, which anticipates wetting from the waves, allows; off the training sea
  (a calmer one, where the probe is dry nearly always) the network's anticipations are what
  loses to persistence. The choice is not made on validation windows: on the training sea,
  where the network has learnt the dry spells, the gate can cost a probe a few percent there
  and gain it ten times on a calmer sea (docs/measured.md). Monte Carlo
  realizations keep their spread about the held value (their mean is it), so the band stays
  the model's; one realization alone (the deterministic output) is the held value.

It also records what the on-board checks compare against (:mod:`hpo_nowcast.onboard.health`):
per target the validation NRMSE of the model, the robust map and persistence, and per lead
step the error scale of each fallback's band.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import torch
from torch import nn

from hpo_nowcast.config import SensorNoiseConfig
from hpo_nowcast.data.windows import PreparedData, WindowSet
from hpo_nowcast.models.baselines import _RidgePath, persistence
from hpo_nowcast.models.files import decode_array, encode_array

_logger = logging.getLogger(__name__)

VERSION = 1
#: The novelty threshold: this many times the validation windows' 99.9th percentile.
NOVELTY_MARGIN = 2.0
#: The switch is complete at this many times the threshold (the blend is in log distance).
BLEND = 4.0
#: Multiples of the noise model's penalty the robust map chooses from, per target.
NOISE_PATH: tuple[float, ...] = tuple(10.0 ** (e / 2) for e in range(-4, 5))
#: The fallbacks' bands: the 95 % quantile of |error| per lead step, as 2 sigma.
BAND_QUANTILE = 0.95
#: A target is still while it keeps within this share of its training spread (sigma), as
#: the on-board checks' floor (onboard/health.py SCALE_FLOOR).
STILL_SHARE = 0.01
#: The still gate holds a target that kept still over at least this share of the training
#: windows (the surrogate's probes: 0.18 to 0.99 over the packaged conditions; every other
#: target but the short-crested sea's surge at most 0.054: benchmarks/still_shares.py).
REST_SHARE = 0.1


class Safety(nn.Module):
    """The fitted switch and hand-off, applied to a model's output (see the module's doc).

    Built from its JSON ``spec`` (what the checkpoint and every export carry); its tensors are
    not part of the model's state dict, so the spec is their one copy.
    """

    def __init__(self, spec: dict[str, Any], input_size: int, output_size: int) -> None:
        super().__init__()
        self.spec = spec
        novelty = spec["novelty"]
        self.register_buffer("mean", _tensor(novelty["mean"]), persistent=False)
        self.register_buffer("whitening", _tensor(novelty["whitening"]), persistent=False)
        self.threshold, self.blend = float(novelty["threshold"]), float(novelty["blend"])
        robust = spec.get("robust_map")
        self.robust = robust is not None
        if self.robust:
            weights = _tensor(robust["weights"])  # (T*D + 1, T'*K)
            self.register_buffer("robust_weight", weights[:-1], persistent=False)
            self.register_buffer("robust_bias", weights[-1], persistent=False)
        handed = torch.zeros(output_size, dtype=torch.bool)
        source = torch.zeros(output_size, dtype=torch.long)
        for target, column in spec["persistence"]:
            handed[target], source[target] = True, column
        self.register_buffer("handed", handed, persistent=False)
        self.register_buffer("source", source, persistent=False)
        self.any_handed = bool(handed.any())
        # the still gate: per target its input column and the widest range that is still
        # (-1: never, for a target without the gate)
        still_source = torch.zeros(output_size, dtype=torch.long)
        still_width = torch.full((output_size,), -1.0)
        for target, column, width in spec.get("still_persistence", []):
            still_source[target], still_width[target] = column, width
        self.register_buffer("still_source", still_source, persistent=False)
        self.register_buffer("still_width", still_width, persistent=False)
        self.any_still = bool((still_width >= 0).any())

    def novelty(self, x: torch.Tensor) -> torch.Tensor:
        """(batch,) squared Mahalanobis distance per feature of (batch, T, D) windows."""
        centred = x.flatten(1).double() - self.mean
        return (centred @ self.whitening.T).pow(2).mean(dim=1)

    def switch_weight(self, x: torch.Tensor) -> torch.Tensor:
        """(batch,) 0 where the window looks like training, 1 where the robust map serves."""
        ratio = torch.log(self.novelty(x) / self.threshold) / float(np.log(self.blend))
        return ratio.clamp(0.0, 1.0)

    def forward(self, x: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """The served output for (batch, T, D) windows and the model's (R * batch, T', K),
        realization-major."""
        batch = x.shape[0]
        steps, count = out.shape[1:]
        out = out.view(-1, batch, steps, count)
        if self.robust:
            robust = (x.flatten(1).double() @ self.robust_weight + self.robust_bias).to(out.dtype)
            weight = self.switch_weight(x).to(out.dtype)[None, :, None, None]
            out = out + weight * (robust.view(1, batch, steps, count) - out)
        if self.any_still:  # held at the last value, each realization's spread kept
            window = x[:, :, self.still_source]  # (batch, T, K)
            still = (window.amax(dim=1) - window.amin(dim=1)) <= self.still_width
            held = window[:, -1, :][None, :, None, :].to(out.dtype)
            spread = out - out.mean(dim=0, keepdim=True)  # 0 for one realization
            out = torch.where(still[None, :, None, :], held + spread, out)
        if self.any_handed:
            last = x[:, -1, :][:, self.source]  # (batch, K)
            out = torch.where(self.handed, last[None, :, None, :].to(out.dtype), out)
        return out.reshape(-1, steps, count)


def _tensor(encoded: dict[str, Any]) -> torch.Tensor:
    return torch.from_numpy(decode_array(encoded))


def noise_std(data: PreparedData, noise: SensorNoiseConfig) -> np.ndarray:
    """(D,) each input channel's sensor-noise std, in scaled units."""
    values = np.concatenate([s.values for s in data.train.segments])
    columns = [data.variables.index(v) for v in data.inputs]
    spread = values[:, columns].std(axis=0)
    physical = np.array(
        [
            noise.channels.get(v, noise.relative * s)
            for v, s in zip(data.inputs, spread, strict=True)
        ]
    )
    scaler = data.scaler.subset(data.inputs)
    return physical * 2 / (scaler.maximum - scaler.minimum)


@torch.no_grad()
def fit_safety(model: nn.Module, data: PreparedData) -> dict[str, Any]:
    """Fit the robust map, the novelty switch and the hand-off of ``model`` (a Seq2Seq) on
    ``data``'s training and validation parts, for its sensor-noise model; sets
    ``model.safety`` and returns its spec."""
    noise = data.config.sensor_noise
    model.safety = None
    train, validation = data.train.with_stride(1), data.validation.with_stride(1)
    x, y = train.tensors()
    xv, yv = validation.tensors()
    features, targets = _flat(x), y.reshape(len(y), -1).double().numpy()
    truth = yv.double().numpy()
    flat_targets = y.double().numpy().reshape(-1, y.shape[2])
    scale = 2 * flat_targets.std(axis=0)  # 2 sigma, scaled
    scale = np.where(scale > 0, scale, 1.0)

    def nrmse(guess: np.ndarray) -> np.ndarray:  # (K,) on the validation windows
        return (np.sqrt(np.mean(((truth - guess) / scale) ** 2, axis=1))).mean(axis=0)

    path = _RidgePath(features, targets)
    keep = path.eigenvalues > path.cut
    whitening = path.eigenvectors[:, keep].T / np.sqrt(path.eigenvalues[keep])[:, None]
    distance = np.mean(((_flat(xv) - path.x_mean) @ whitening.T) ** 2, axis=1)
    p999 = float(np.quantile(distance, 0.999)) if len(distance) else 1.0
    spec: dict[str, Any] = {
        "version": VERSION,
        "novelty": {
            "mean": encode_array(path.x_mean),
            "whitening": encode_array(whitening),
            "threshold": NOVELTY_MARGIN * p999,
            "blend": BLEND,
            "validation_p999": p999,
        },
        "robust_map": None,
        "persistence": [],
        "target_scale": scale.tolist(),
        "target_mean": flat_targets.mean(axis=0).tolist(),
        "still_s": still_seconds(data, scale),
    }
    std = noise_std(data, noise)
    noisy = xv + torch.from_numpy(np.random.default_rng(0).normal(size=xv.shape) * std).to(xv.dtype)
    robust_nrmse = robust_band = None
    if not noise.off:
        weights, multipliers = _robust_map(
            features, targets, noisy_validation=_flat(noisy), truth=truth, std=std, shape=x.shape
        )
        spec["robust_map"] = {"weights": encode_array(weights), "noise_multipliers": multipliers}
        guess = (_with_intercept(_flat(noisy)) @ weights).reshape(truth.shape)
        robust_nrmse, robust_band = nrmse(guess), _band(truth - guess)
    model.safety = Safety(spec, x.shape[2], y.shape[2])
    served = _predict(model, validation)
    model_nrmse = nrmse(served)
    held = persistence(xv, data.inputs, data.targets, decoder_steps=yv.shape[1])
    persistence_nrmse = persistence_band = None
    if held is not None:
        persistence_nrmse, persistence_band = nrmse(held), _band(truth - held)
        spec["persistence"] = [
            [k, data.inputs.index(target)]
            for k, target in enumerate(data.targets)
            if persistence_nrmse[k] < model_nrmse[k]
        ]
        if spec["persistence"]:
            model.safety = Safety(spec, x.shape[2], y.shape[2])
            model_nrmse = nrmse(_predict(model, validation))
        spec["still_persistence"] = _still_gate(x, spec, data)
        model.safety = Safety(spec, x.shape[2], y.shape[2])  # the spec's later keys join it
        if spec["still_persistence"]:
            model_nrmse = nrmse(_predict(model, validation))
    spec["validation_nrmse"] = {
        "model": model_nrmse.tolist(),
        "robust_map": None if robust_nrmse is None else robust_nrmse.tolist(),
        "persistence": None if persistence_nrmse is None else persistence_nrmse.tolist(),
    }
    spec["bands"] = {
        "robust_map": None if robust_band is None else encode_array(robust_band),
        "persistence": None if persistence_band is None else encode_array(persistence_band),
    }
    if spec["persistence"]:
        names = ", ".join(data.targets[k] for k, _ in spec["persistence"])
        _logger.info("persistence beats the model on validation for %s: handed over", names)
    return spec


def still_shares(x: torch.Tensor, data: PreparedData, scale: np.ndarray) -> dict[int, float]:
    """Per target that is also an input, the share of the (batch, T, D) windows ``x`` over
    which it kept still (its range within :data:`STILL_SHARE` of ``scale``, its 2 sigma)."""
    shares = {}
    for k, target in enumerate(data.targets):
        if target in data.inputs:
            window = x[:, :, data.inputs.index(target)]
            still = (window.amax(dim=1) - window.amin(dim=1)) <= STILL_SHARE * scale[k]
            shares[k] = float(still.double().mean())
    return shares


def _still_gate(x: torch.Tensor, spec: dict, data: PreparedData) -> list[list]:
    """The still gate's ``[target, column, width]`` for the targets (inputs too, not handed
    over) that kept still over at least :data:`REST_SHARE` of the (batch, T, D) training
    windows ``x``."""
    handed = {k for k, _ in spec["persistence"]}
    scale = np.asarray(spec["target_scale"])
    at_rest = {
        k: share
        for k, share in still_shares(x, data, scale).items()
        if share >= REST_SHARE and k not in handed
    }
    if at_rest:
        names = ", ".join(f"{data.targets[k]} {share:.0%}" for k, share in at_rest.items())
        _logger.info("still gate (still over this share of training windows): %s", names)
    return [[k, data.inputs.index(data.targets[k]), float(STILL_SHARE * scale[k])] for k in at_rest]


def _robust_map(
    features: np.ndarray,
    targets: np.ndarray,
    noisy_validation: np.ndarray,
    truth: np.ndarray,
    std: np.ndarray,
    shape: tuple[int, ...],
) -> tuple[np.ndarray, list[float]]:
    """(T*D + 1, T'*K) weights of the least squares map for noisy inputs, intercept last, and
    each target's multiple of the noise penalty (chosen on the noisy validation windows)."""
    per_feature = np.tile(std, shape[1])  # flattened (step, channel) order
    per_feature = np.where(per_feature > 0, per_feature, per_feature.max(initial=1.0) * 1e-6)
    path = _RidgePath(features / per_feature, targets)
    errors = path.validation_mse(noisy_validation / per_feature, truth, NOISE_PATH)
    chosen = np.array(NOISE_PATH)[np.argmin(errors, axis=0)]
    steps, count = truth.shape[1:]
    weights = np.empty((features.shape[1] + 1, steps * count))
    for multiple in np.unique(chosen):
        columns = np.flatnonzero(np.tile(chosen == multiple, steps))
        weights[:, columns] = path.weights(multiple)[:, columns]
    weights[:-1] /= per_feature[:, None]  # back to the unscaled features; the intercept stays
    return weights, chosen.tolist()


def still_seconds(data: PreparedData, scale: np.ndarray) -> list[float]:
    """Per target, the longest stretch of the training and validation runs over which it kept
    within :data:`STILL_SHARE` of its training spread (a probe dry for a while), in seconds:
    a target still for longer on board is out of what training showed."""
    width = STILL_SHARE * scale  # 2 sigma, scaled: a range of 2 x the share of sigma
    columns = [data.variables.index(t) for t in data.targets]
    target_scaler = data.scaler.subset(data.targets)
    longest = np.zeros(len(columns))
    for segment in (*data.train.segments, *data.validation.segments):
        values = target_scaler.transform(segment.values[:, columns])
        for k in range(len(columns)):
            longest[k] = max(longest[k], _longest_within(values[:, k], width[k]))
    return (longest / data.config.rate_hz).tolist()


def _longest_within(series: np.ndarray, width: float) -> int:
    """The most consecutive samples of ``series`` whose range is at most ``width``."""
    from collections import deque

    low: deque[int] = deque()
    high: deque[int] = deque()
    best = start = 0
    for i, value in enumerate(series):
        while low and series[low[-1]] >= value:
            low.pop()
        low.append(i)
        while high and series[high[-1]] <= value:
            high.pop()
        high.append(i)
        while series[high[0]] - series[low[0]] > width:
            start += 1
            if low[0] < start:
                low.popleft()
            if high[0] < start:
                high.popleft()
        best = max(best, i - start + 1)
    return best


def _band(error: np.ndarray) -> np.ndarray:
    """(T', K) half the 95 % quantile of |error| per lead step: a band of +- 2 of it."""
    if not len(error):
        return np.zeros(error.shape[1:])
    return np.quantile(np.abs(error), BAND_QUANTILE, axis=0) / 2


def _flat(x: torch.Tensor) -> np.ndarray:
    return x.reshape(len(x), -1).double().numpy()


def _with_intercept(flat: np.ndarray) -> np.ndarray:
    return np.hstack([flat, np.ones((len(flat), 1))])


def _predict(model: nn.Module, windows: WindowSet) -> np.ndarray:
    """(N, T', K) deterministic outputs of ``model`` (dropout off), float64."""
    was_training, was_mc = model.training, model.mc_dropout
    model.eval()
    model.mc_dropout = False
    try:
        out = [model(x).double().numpy() for x, _ in windows.loader(4096, shuffle=False)]
    finally:
        model.train(was_training)
        model.mc_dropout = was_mc
    return np.concatenate(out)
