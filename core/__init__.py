"""preshape: log replay and offline evaluation of intention-based scaled teleoperation.

The distribution's code lives in the stages ``preshape.model``, ``preshape.replay``,
``preshape.datasets``, ``preshape.ingest``, ``preshape.analysis`` and ``preshape.sweeps``; this
package holds what they share (the ``preshape`` console command, the output layer
``preshape.io``, the tidy-table schemas ``preshape.tables``) and the Python API. The README
and the guides in docs/ of the repository (docs/api.md for this API) describe them.

The Python API (``preshape.api``; its names are imported on first use, so ``import preshape``
stays cheap):

- :func:`read_tables` -- an ingest's trials, frames, events and configurations as DataFrames;
- :func:`read_run` -- a replay run's trials and frames as DataFrames, and its ``run.json``;
- :func:`read_stats` -- an analysis's ``stats.json`` and its estimates as one tidy DataFrame;
- :func:`replay_trial` -- one trial replayed in memory with changed settings (``s_up=2.0``),
  its frames as a DataFrame and its summary.

Each reader refuses a folder that is not a complete preshape output of its kind, as the
commands do.
"""

from __future__ import annotations

# No import of preshape.api here, not even for type checkers: every stage imports this package
# (``__version__``), and the import rules (pyproject.toml) keep the API above every stage.
# Type checkers see the names below as ``Any``; ``from preshape.api import ...`` has their types.
# Nor typing.TYPE_CHECKING: importing typing would be most of the time `import preshape` takes
# (every `preshape` command pays it); type checkers treat any name TYPE_CHECKING as true.
TYPE_CHECKING = False
if TYPE_CHECKING:
    from typing import Any

__all__ = [
    "ReplayedTrial",
    "Run",
    "Statistics",
    "Tables",
    "__version__",
    "read_run",
    "read_stats",
    "read_tables",
    "replay_trial",
]

__version__ = "0.1.0"

#: the API's names, defined in preshape.api and imported from there on first use (PEP 562)
_API = frozenset(__all__) - {"__version__"}


def __getattr__(name: str) -> Any:
    if name not in _API:
        raise AttributeError(f"module 'preshape' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module("preshape.api"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | _API)
