"""Tasks of a sweep: batches of one point's trials, the unit a worker runs in lockstep.

The plan is a pure function of the points, the trials per point, the trials already done and
the batch size; the results never depend on it (every trial's random stream is keyed by its
trial index alone), only the number and names of the files do.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from preshape.sweeps.points import Point

__all__ = ["Task", "plan_tasks"]


@dataclass(frozen=True)
class Task:
    """One batch of trials of one point.

    Attributes:
        point: the setting the trials run with.
        trials: trial indices (sorted, not yet done).
    """

    point: Point
    trials: tuple[int, ...]

    @property
    def key(self) -> str:
        """A name unique within a run (Dask key, log lines)."""
        return f"sweep-{self.point.hash[:20]}-{self.trials[0]:06d}-{self.trials[-1]:06d}"


def plan_tasks(
    points: Sequence[Point],
    trials_per_point: int,
    done: Mapping[str, set[int]],
    batch_size: int,
    order: Sequence[int] | None = None,
) -> list[Task]:
    """Tasks for every (point, trial) not in ``done``, at most ``batch_size`` trials each.

    Points are visited in expansion order, so the first tasks cover the first points whole
    (an interrupted sweep has whole points to look at); within a point, trials are batched in
    ``order`` (default: by index), e.g. similar trials together so a lockstep batch wastes
    little on rows that have already ended.
    """
    sequence = list(range(trials_per_point)) if order is None else list(order)
    if sorted(sequence) != list(range(trials_per_point)):
        raise ValueError(f"order must be a permutation of range({trials_per_point})")
    tasks: list[Task] = []
    for point in points:
        have = done.get(point.hash, set())
        todo = [t for t in sequence if t not in have]
        tasks.extend(
            Task(point, tuple(sorted(todo[start : start + batch_size])))
            for start in range(0, len(todo), batch_size)
        )
    return tasks
