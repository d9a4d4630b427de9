"""Parameter sweeps: which assistance settings and decoders help, over many simulated subjects.

A sweep file (:mod:`~preshape.sweeps.spec`) expands into points (:mod:`~preshape.sweeps.points`),
each run for the same trials (common random numbers) in batched tasks
(:mod:`~preshape.sweeps.tasks`) sequentially or on Dask (:mod:`~preshape.sweeps.execute`), whose
rows land in a resumable Parquet dataset (:mod:`~preshape.sweeps.results`). ``preshape sweep``
(:mod:`~preshape.sweeps.cli`) is the command.
"""

from __future__ import annotations

from preshape.sweeps.errors import SweepError
from preshape.sweeps.execute import ExecSummary, execute
from preshape.sweeps.points import Point, expand_points, point_hash
from preshape.sweeps.results import RESULTS, SweepStatus, load_results, sweep_status
from preshape.sweeps.spec import PAPER_SETTING, PARAMETERS, SweepSpec, load_sweep, parse_sweep
from preshape.sweeps.tasks import Task, plan_tasks

__all__ = [
    "PAPER_SETTING",
    "PARAMETERS",
    "RESULTS",
    "ExecSummary",
    "Point",
    "SweepError",
    "SweepSpec",
    "SweepStatus",
    "Task",
    "execute",
    "expand_points",
    "load_results",
    "load_sweep",
    "parse_sweep",
    "plan_tasks",
    "point_hash",
    "sweep_status",
]
