"""The deterministic replay engine: kinematic WMRA, Phantom Omni master, the frame loop that
joins master input, intention and scaling, and the executors that run many trials.

Names are resolved lazily (PEP 562), so ``import replay.wmra`` does not pull in the engine, the
executors (Dask) or the table readers (pyarrow), and one module's import error cannot hide
another's names.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from preshape.replay.errors import ReplayError

if TYPE_CHECKING:
    from preshape.replay.engine import Engine
    from preshape.replay.executors import (
        EngineFactory,
        iter_trial_batches,
        iter_trials,
        run_trials,
    )
    from preshape.replay.omni import MASTER_TO_WMRA, Omni
    from preshape.replay.seeds import trial_rng, trial_seed_sequence
    from preshape.replay.types import (
        BatchOperator,
        ClosedLoopTrial,
        EngineConfig,
        LoggedTrial,
        MasterCommand,
        OpenLoopTrial,
        OperatorView,
        TrialResult,
    )
    from preshape.replay.wmra import WMRA, StepInfo

#: public name -> module that defines it
_EXPORTS: dict[str, str] = {
    "Engine": "preshape.replay.engine",
    "EngineFactory": "preshape.replay.executors",
    "iter_trial_batches": "preshape.replay.executors",
    "iter_trials": "preshape.replay.executors",
    "run_trials": "preshape.replay.executors",
    "MASTER_TO_WMRA": "preshape.replay.omni",
    "Omni": "preshape.replay.omni",
    "trial_rng": "preshape.replay.seeds",
    "trial_seed_sequence": "preshape.replay.seeds",
    "BatchOperator": "preshape.replay.types",
    "ClosedLoopTrial": "preshape.replay.types",
    "EngineConfig": "preshape.replay.types",
    "LoggedTrial": "preshape.replay.types",
    "MasterCommand": "preshape.replay.types",
    "OpenLoopTrial": "preshape.replay.types",
    "OperatorView": "preshape.replay.types",
    "TrialResult": "preshape.replay.types",
    "WMRA": "preshape.replay.wmra",
    "StepInfo": "preshape.replay.wmra",
}

__all__ = [
    "MASTER_TO_WMRA",
    "WMRA",
    "BatchOperator",
    "ClosedLoopTrial",
    "Engine",
    "EngineConfig",
    "EngineFactory",
    "LoggedTrial",
    "MasterCommand",
    "Omni",
    "OpenLoopTrial",
    "OperatorView",
    "ReplayError",
    "StepInfo",
    "TrialResult",
    "iter_trial_batches",
    "iter_trials",
    "run_trials",
    "trial_rng",
    "trial_seed_sequence",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'replay' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
