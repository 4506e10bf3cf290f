"""A study that stops once more trials cannot beat the noise: ``study --stop-below-noise``.

After each trial, a Gaussian process fitted to the best half of the trials bounds how much
better than the best so far any point of the space can still be (Optuna's regret bound,
Makarova et al. 2022). When that bound falls below the objective's noise, the seed-to-seed
spread of one configuration's value, a better trial could not be told from a luckier seed,
and the study stops. The noise is given in the objective's units or as a share of the best
value so far (``3%``); ``benchmarks/objective_noise.py`` measures it
(``benchmarks/results/objective-noise.md``).

Optuna deprecated ``optuna.terminator`` in 4.9 (it leaves in 6.0, for OptunaHub); this
package pins Optuna below 6, and this module is the one place that uses it.
"""

from __future__ import annotations

import argparse
import math
import warnings
from dataclasses import dataclass

import optuna

from hpo_nowcast.study.attrs import STOPPED

MIN_TRIALS = 10  # complete trials before the rule may stop a study (start-up trials: 8)


@dataclass(frozen=True)
class Noise:
    """The objective's noise: an absolute standard deviation, or a share of the best value."""

    value: float
    relative: bool = False

    @classmethod
    def parse(cls, text: str) -> Noise:
        """``0.0002`` (the objective's units) or ``3%`` (of the best value so far)."""
        relative = text.strip().endswith("%")
        try:
            value = float(text.strip().removesuffix("%"))
        except ValueError:
            raise argparse.ArgumentTypeError(f"a number or a percentage, not {text!r}") from None
        if not value > 0:
            raise argparse.ArgumentTypeError("the noise must be above 0")
        return cls(value / 100 if relative else value, relative)

    def at(self, best: float) -> float:
        return self.value * abs(best) if self.relative else self.value


def regret_bound(trials: list[optuna.trial.FrozenTrial]) -> float:
    """How much better than the best complete trial the space may still be (NaN where the
    bound cannot be fitted: fewer than two complete trials)."""
    from optuna.study import StudyDirection
    from optuna.terminator import RegretBoundEvaluator

    complete = [t for t in trials if t.state == optuna.trial.TrialState.COMPLETE]
    if len(complete) < 2:
        return math.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the module's deprecation, experimental warnings
        evaluator = RegretBoundEvaluator(seed=0)
        return float(evaluator.evaluate(complete, StudyDirection.MINIMIZE))


@dataclass(frozen=True)
class StopBelowNoise:
    """Optuna callback: stop the study once its regret bound is below the noise (and at
    least ``min_trials`` trials are complete). Picklable, so every worker process runs it."""

    noise: Noise
    min_trials: int = MIN_TRIALS

    def should_stop(self, trials: list[optuna.trial.FrozenTrial]) -> tuple[bool, float, float]:
        """(stop?, the regret bound, the noise) after ``trials``."""
        complete = [t for t in trials if t.state == optuna.trial.TrialState.COMPLETE]
        if len(complete) < self.min_trials:
            return False, math.nan, math.nan
        best = min(t.values[0] for t in complete)
        bound, noise = regret_bound(complete), self.noise.at(best)
        return bool(bound < noise), bound, noise

    def __call__(self, study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
        if len(study.directions) > 1:
            return  # the regret bound is of one objective
        stop, bound, noise = self.should_stop(study.get_trials(deepcopy=False))
        if stop:
            optuna.logging.get_logger(__name__).warning(
                "stopping the study: the regret bound %.3g is below the noise %.3g", bound, noise
            )
            study.set_user_attr(STOPPED, {"regret_bound": bound, "noise": noise})
            study.stop()


def replay(rule: StopBelowNoise, trials: list[optuna.trial.FrozenTrial]) -> int | None:
    """The trial count (1-based) after which ``rule`` would have stopped a study that ran
    ``trials`` in this order; None if it never would."""
    for count in range(rule.min_trials, len(trials) + 1):
        if rule.should_stop(trials[:count])[0]:
            return count
    return None
