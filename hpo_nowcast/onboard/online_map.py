"""An on-line linear map that learns the sea the ship is in, starting from the shipped map.

Recursive least squares (RLS) with exponential forgetting, from the flattened scaled window
(T x D = P features, an intercept appended: n = P + 1 regressors) to the flattened forecast
(T' x K = Q values): ``y ~ W' [x; 1]``, W of shape (P + 1, Q), the layout of
:attr:`hpo_nowcast.models.baselines.LinearBaseline.weights` (the intercept's row last, the
columns in (step, target) row-major order). Numpy only: it runs on the ship's computer.

Why a regulariser toward the prior, and why pseudo-observations. Plain forgetting divides the
inverse information P = R^{-1} by the forgetting factor every update, so in directions the
data do not excite (dead channels; the windows' covariance spans ~22 decades) P grows without
bound and the weights there go wild at the first excitation: wind-up. Here every update, after
the real rank-one update, also makes one pseudo-observation of the prior along coordinate j,
j cycling 0..P over successive updates: regressor sqrt(c) e_j, target sqrt(c) prior[j, :].
Both are Sherman-Morrison rank-one updates, applied together as one rank-two product:
O(n^2 + n Q) per update, never O(n^3).

What it minimises (exact, not approximate). With z_t = [x_t; 1], forgetting lambda and the
initial information R_0 = diag D_0, after N updates the weights are exactly

    W_N = argmin_W  sum_t lambda^(N-t) ||y_t - W' z_t||^2 + sum_j D_N[j] ||W[j] - prior[j]||^2,
    D_N[j] = lambda^N D_0[j] + sum over the updates t that visited j of lambda^(N-t) c,

that is W_N = (Z' L Z + diag D_N)^{-1} (Z' L Y + diag D_N prior) with L = diag lambda^(N-t).
Coordinate j receives c once every n updates, so D[j] is a sawtooth from c / (1 - lambda^n)
just after its pseudo-observation down to lambda^(n-1) c / (1 - lambda^n) just before the
next. ``c = floor (1 - lambda^n) / lambda^(n-1)`` puts the sawtooth's bottom at ``floor``:
R >= floor I, hence P <= I / floor, whatever the data leave unexcited. Its top is
floor / lambda^P (1.65 floor for lambda = 0.998, P = 250): the ripple is small when the memory
1 / (1 - lambda) is long against the cycle n. (Putting the top at floor instead, c = floor
(1 - lambda^n), would let R's diagonal sag to lambda^P floor: P up to 12 / floor at lambda =
0.99 and P = 250.) D_0 starts the sawtooth in its steady phase, D_0[j] = floor / lambda^j for
the coordinate the (j + 1)-th update visits: a start at floor I would decay for up to n
updates before its first visit and sag to lambda^P floor during a start-up of several memory
lengths. So D_N[j] lies in [floor, floor / lambda^P] for every N. With lambda = 1 nothing
decays: c = 0 and D_0 = floor I, never forgotten, so W_N is plain ridge toward the prior;
pseudo-observations of any positive weight there would pin the map to the prior ever more
tightly the longer it runs.
"""

from __future__ import annotations

import logging
import math
import numbers

import numpy as np

_logger = logging.getLogger(__name__)


class OnlineLinearMap:
    """A linear map (P + 1, Q) updated by forgetting RLS, regularised toward its prior.

    Args:
        prior: (P + 1, Q) weights the map starts from and is pulled toward (the shipped map).
        forgetting: lambda in (0, 1]; the memory is about 1 / (1 - lambda) updates.
        floor: the least information R keeps on every coordinate, so P <= I / floor: the
            least weight of ``||W[j] - prior[j]||^2`` in what the map minimises (at most
            ``floor / forgetting**P``).

    Attributes:
        pseudo_weight: c, the weight of one pseudo-observation of the prior (0 when
            ``forgetting`` is 1).
        initial_information: (P + 1,) the diagonal of R_0, ``floor / forgetting**j`` (all
            ``floor`` when ``forgetting`` is 1).
        updates: observations learnt from since the prior (or the last :meth:`reset`).
        skipped: observations refused since then for a non-finite value.
    """

    def __init__(self, prior: np.ndarray, forgetting: float = 0.998, floor: float = 1e-2) -> None:
        if not (isinstance(forgetting, numbers.Real) and 0 < forgetting <= 1):
            raise ValueError(f"forgetting: a number in (0, 1], not {forgetting!r}")
        if not (isinstance(floor, numbers.Real) and 0 < floor < np.inf):
            raise ValueError(f"floor: a positive finite number, not {floor!r}")
        prior = np.array(prior, dtype=np.float64)  # a copy: the caller's array may change
        if prior.ndim != 2 or 0 in prior.shape:
            raise ValueError(f"prior: a 2-D (P + 1, Q) array of weights, not shape {prior.shape}")
        if not np.isfinite(prior).all():
            raise ValueError("prior: has non-finite weights")
        self.forgetting = float(forgetting)
        self.floor = float(floor)
        self._prior = prior
        self._prior.flags.writeable = False
        n = prior.shape[0]
        lam = self.forgetting
        decay = lam ** (n - 1)  # over one cycle, less the visit's own update
        if decay == 0 or not math.isfinite(self.floor / decay):
            raise ValueError(
                f"forgetting: {forgetting!r} forgets too fast for {n} regressors cycled one per "
                "update (forgetting ** P underflows)"
            )
        # The sawtooth's bottom at floor (see the module's docstring); 0 when nothing decays.
        # 1 - lam^n through expm1: lam near 1 would otherwise lose digits to cancellation.
        self.pseudo_weight = self.floor * abs(math.expm1(n * math.log1p(lam - 1))) / decay
        # R_0 in the sawtooth's steady phase: coordinate j is due at the (j + 1)-th update.
        self.initial_information = self.floor / lam ** np.arange(n)
        ripple = 1 / decay
        if ripple > 10:
            _logger.warning(
                "forgetting %g with %d regressors: the pull toward the prior swings %.3g-fold "
                "over a cycle; a memory 1 / (1 - forgetting) much longer than %d keeps it even",
                lam,
                n,
                ripple,
                n,
            )
        # The rank-two products land here: no (P + 1)^2 or (P + 1) x Q allocation per update.
        self._scratch_p, self._scratch_w = np.empty((n, n)), np.empty(prior.shape)
        self.reset()

    @property
    def features(self) -> int:
        """P, the flattened window's length (without the intercept)."""
        return self._prior.shape[0] - 1

    @property
    def outputs(self) -> int:
        """Q, the flattened forecast's length."""
        return self._prior.shape[1]

    @property
    def weights(self) -> np.ndarray:
        """(P + 1, Q) the current weights, intercept last: a read-only view."""
        view = self._weights.view()
        view.flags.writeable = False
        return view

    @property
    def covariance(self) -> np.ndarray:
        """(P + 1, P + 1) P = R^{-1}, the weights' covariance per unit noise variance:
        a read-only view."""
        view = self._p.view()
        view.flags.writeable = False
        return view

    def reset(self) -> None:
        """Forget every observation: the prior's weights, the initial P, counts at 0."""
        self._weights = self._prior.copy()
        self._p = np.diag(1 / self.initial_information)
        self.updates = 0
        self.skipped = 0

    def update(self, x: np.ndarray, y: np.ndarray) -> None:
        """Learn from one observation: a (P,) or (T, D) scaled window and its (Q,) or (T', K)
        outcome, both flattened row-major. Skipped (and counted) if any value is non-finite."""
        z = self._regressors(x)
        target = np.asarray(y, dtype=np.float64).reshape(-1)
        if target.size != self.outputs:
            raise ValueError(f"y: {self.outputs} values (T' x K) expected, not {target.size}")
        if not (np.isfinite(z).all() and np.isfinite(target).all()):
            self.skipped += 1
            _logger.debug("skipped a non-finite observation (%d so far)", self.skipped)
            return
        lam, c, p, w = self.forgetting, self.pseudo_weight, self._p, self._weights
        n = len(p)
        j = self.updates % n
        # The real observation, forgetting folded in (k = P z / (lam + z'P z), W1 = W + k e',
        # P1 = (P - k z'P) / lam), then the pseudo-observation sqrt(c) e_j -> sqrt(c) prior[j]
        # on W1 and P1, written from W and P so both land in one rank-two product each:
        # numpy's rank-one outer products run ~5x slower than a rank-two BLAS matmul.
        pz = p @ z
        gain = pz / (lam + z @ pz)
        error = target - z @ w
        column = (p[:, j] - gain * pz[j]) / lam  # P1 e_j
        pseudo_gain = column * (c / (1 + c * column[j]))  # 0 when c is 0 (lam 1)
        pseudo_error = self._prior[j] - w[j] - gain[j] * error  # prior[j] - W1[j]
        np.matmul(
            np.column_stack([gain, pseudo_gain]),
            np.vstack([error, pseudo_error]),
            out=self._scratch_w,
        )
        w += self._scratch_w
        # P2 = P1 - s column' = P / lam - [k / lam, s] [P z, column]'
        np.matmul(
            np.column_stack([gain / lam, pseudo_gain]), np.vstack([pz, column]), out=self._scratch_p
        )
        if lam != 1:
            p *= 1 / lam
        p -= self._scratch_p
        self.updates += 1
        if j == n - 1:
            # The rank-two updates keep P symmetric only up to round-off; once a cycle is cheap.
            np.add(p, p.T, out=self._scratch_p)
            np.multiply(self._scratch_p, 0.5, out=p)

    def predict(self, x: np.ndarray) -> np.ndarray:
        """The flattened forecast: (Q,) for a (P,) or (T, D) window, (N, Q) for (N, P) or
        (N, T, D) windows. A 2-D array with P columns is N windows (so a (1, P) window too)."""
        x = np.asarray(x, dtype=np.float64)
        p = self.features
        if x.ndim == 1 or (x.ndim == 2 and x.shape[1] != p):
            return self._regressors(x) @ self._weights
        if x.ndim in (2, 3) and math.prod(x.shape[1:]) == p:
            flat = x.reshape(len(x), p)
            return flat @ self._weights[:-1] + self._weights[-1]
        raise ValueError(f"x: windows of {p} values (T x D) expected, not shape {x.shape}")

    def _regressors(self, x: np.ndarray) -> np.ndarray:
        """[x; 1] of one window, flattened row-major."""
        flat = np.asarray(x, dtype=np.float64).reshape(-1)
        if flat.size != self.features:
            raise ValueError(f"x: a window of {self.features} values (T x D), not {flat.size}")
        return np.append(flat, 1.0)
