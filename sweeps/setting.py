"""From a point's parameters to the online system it describes: A, the HMM and the engine.

Shared by the closed- and open-loop task functions. Workers parse the model JSON once per
process (cached by its hash), not once per task.
"""

from __future__ import annotations

import functools
import hashlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from preshape.model.hmm import GaussianHMM
from preshape.replay.types import EngineConfig
from preshape.sweeps.errors import SweepError

__all__ = [
    "code_fingerprint",
    "diagonal_transmat",
    "engine_config",
    "hmm_for_point",
    "parse_hmm",
]


_REPLAY = tuple(
    f"replay/{m}.py"
    for m in ("engine", "kernel", "frame_math", "omni", "seeds", "types", "wmra", "urdf")
)
_SWEEP = tuple(f"sweeps/{m}.py" for m in ("metrics", "setting"))
#: the code a sweep's results come from, by kind: relative to the folder that holds the stages,
#: which is the checkout's root and, installed, the ``preshape`` package's folder alike
_SOURCES = {
    "closed-loop": (
        "model",
        *_REPLAY,
        "datasets/operator",
        "datasets/startposes.py",
        "datasets/study.py",
        "datasets/scene.py",
        "datasets/synth.py",
        *_SWEEP,
        "sweeps/closed_loop.py",
    ),
    "open-loop": ("model", *_REPLAY, "replay/tables_io.py", *_SWEEP, "sweeps/open_loop.py"),
}


def _stages_root() -> Path:
    """The folder that holds ``model/``, ``replay/``, ``sweeps/``, ...: this file's grandparent."""
    return Path(__file__).resolve().parents[1]


def code_fingerprint(kind: str) -> str:
    """SHA-256 of the Python sources that produce a sweep's results.

    Part of every point's hash, so that resuming after the engine, the operator model or the
    metrics changed recomputes instead of mixing results of two versions.

    Raises:
        SweepError: a source the fingerprint covers is missing (a fingerprint of fewer files
            would silently stop telling versions apart).
    """
    root = _stages_root()
    files: list[Path] = []
    for rel in _SOURCES[kind]:
        p = root / rel
        if not p.exists():
            raise SweepError(f"{p}: a source of the {kind} sweep's code fingerprint is missing")
        files += sorted(p.rglob("*.py")) if p.is_dir() else [p]
    h = hashlib.sha256()
    for f in files:
        h.update(f.relative_to(root).as_posix().encode("utf-8") + b"\0")
        h.update(f.read_bytes() + b"\0")
    return h.hexdigest()


def diagonal_transmat(n: int, diagonal: float) -> NDArray[np.float64]:
    """A of eq. 6 generalised: ``diagonal`` on the diagonal, (1 − diagonal)/(N − 1) elsewhere."""
    A = np.full((n, n), (1.0 - diagonal) / (n - 1))  # eq. 6
    np.fill_diagonal(A, diagonal)
    return A


@functools.lru_cache(maxsize=8)
def _parse(digest: str, text: str) -> GaussianHMM:
    del digest  # the key: equal texts share one parsed model
    return GaussianHMM.from_json(text, source="sweep model")


def parse_hmm(text: str) -> GaussianHMM:
    """The model of a JSON text, parsed once per process."""
    return _parse(hashlib.sha256(text.encode("utf-8")).hexdigest(), text)


def hmm_for_point(hmm: GaussianHMM, params: Mapping[str, Any]) -> GaussianHMM:
    """``hmm`` with A replaced by the point's diagonal (means and covariances unchanged).

    The emission parameters (eqs. 7–8) do not depend on A, so swapping A is the same model a
    labelled fit with that A would give.
    """
    A = diagonal_transmat(hmm.n_states, float(params["transmat_diagonal"]))
    return hmm.replace(transmat=A, transmat_source="given")


def engine_config(
    params: Mapping[str, Any], *, rate_hz: float, max_duration_s: float | None
) -> EngineConfig:
    """The engine configuration of a point."""
    threshold = params.get("filter_threshold")
    extra: dict[str, Any] = {} if max_duration_s is None else {"max_duration_s": max_duration_s}
    return EngineConfig(
        rate_hz=rate_hz,
        window=int(params["window"]),
        rule=str(params["rule"]),
        decoder=str(params["decoder"]),
        filter_threshold=0.9 if threshold is None else float(threshold),
        s_up=float(params["s_up"]),
        s_down=float(params["s_down"]),
        scaling_mode=str(params["scaling_mode"]),
        **extra,
    )
