"""The grid's synchronous ladder: which points each rung trains, from complete rungs only.

A :class:`~hpo_nowcast.study.definitions.Ladder` trains the grid in rungs. Which points rung k + 1
continues is decided only once every point of rung k is done, by validation loss with ties
to the earlier point in the grid's order; so the result depends on no trial's order, on how
many workers ran the rung, or on where a killed study was resumed. Optuna's asynchronous
halving pruners decide as each trial reports, so their result depends on that order.

This module is pure bookkeeping on :class:`RungResult` values; the study
(:mod:`hpo_nowcast.study.climb`) reads them from its trials, enqueues the rung this module names
and continues each promoted point from the training state its last rung wrote.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

from hpo_nowcast.study.definitions import Ladder


@dataclass(frozen=True)
class RungResult:
    """A (point, rung) that is done: its validation loss at the rung's end, or None (failed)."""

    point: int  # the point's place in the grid's order
    rung: int
    value: float | None
    trial: int  # the trial that ran it


@dataclass(frozen=True)
class Rung:
    """One rung: the points it trains, in the grid's order, and those of them done so far."""

    number: int
    points: tuple[int, ...]
    final: bool  # the finalists' rung: they train on to early stopping
    results: dict[int, RungResult] = field(default_factory=dict)  # by point

    @property
    def complete(self) -> bool:
        return all(p in self.results for p in self.points)

    @property
    def waiting(self) -> tuple[int, ...]:
        return tuple(p for p in self.points if p not in self.results)


@dataclass(frozen=True)
class LadderState:
    """The rungs decided so far, rung 0 first; the last is under way unless ``finished``."""

    rungs: tuple[Rung, ...]

    @property
    def current(self) -> Rung | None:
        """The rung to run now (the first that is not complete); None once all are."""
        return next((r for r in self.rungs if not r.complete), None)

    @property
    def finished(self) -> bool:
        return self.current is None

    def last_results(self) -> dict[int, RungResult]:
        """Each point's result at the last rung it reached, by point."""
        last: dict[int, RungResult] = {}
        for rung in self.rungs:
            last.update(rung.results)
        return last

    def needed(self) -> set[int]:
        """The trials whose training state a later rung may still continue."""
        keep = set()
        for rung, after in zip(self.rungs, (*self.rungs[1:], None), strict=True):
            for point, result in rung.results.items():
                undecided = after is None and not rung.final and not rung.complete
                promoted = after is not None and point in after.points
                if undecided or (promoted and point not in after.results):
                    keep.add(result.trial)
        return keep


def promote(rung: Rung, count: int) -> tuple[int, ...]:
    """The ``count`` best points of a complete rung, in the grid's order; a failed point is
    never promoted, and ties go to the earlier point."""
    assert rung.complete, "a rung is promoted from only once it is complete"
    finite = [r for r in rung.results.values() if r.value is not None and math.isfinite(r.value)]
    best = sorted(finite, key=lambda r: (r.value, r.point))[:count]
    return tuple(sorted(r.point for r in best))


def ladder_state(ladder: Ladder, points: int, results: Iterable[RungResult]) -> LadderState:
    """The rungs as the done (point, rung) pairs decide them; the first result of a pair
    (by trial number) counts, should two copies both have run."""
    by_rung: dict[int, dict[int, RungResult]] = {}
    for result in sorted(results, key=lambda r: r.trial):
        by_rung.setdefault(result.rung, {}).setdefault(result.point, result)
    sizes = ladder.sizes(points)
    rungs, members = [], tuple(range(points))
    for number in range(len(sizes)):
        done = by_rung.get(number, {})
        rung = Rung(
            number,
            members,
            final=number == len(sizes) - 1,
            results={p: done[p] for p in members if p in done},
        )
        rungs.append(rung)
        if not rung.complete or rung.final:
            break
        members = promote(rung, sizes[number + 1])
        if not members:  # every point of the rung failed
            break
    return LadderState(tuple(rungs))
