"""The one error type of ``replay``."""

from __future__ import annotations

__all__ = ["ReplayError", "ReplayUsageError"]


class ReplayError(Exception):
    """Replay failed: bad trial input, unknown trial id, or an executor error.

    The message names the trial or file.
    """


class ReplayUsageError(ReplayError):
    """A replay asked for in a way that cannot run: a bad or missing command-line value (an
    override out of range, a trial id the tables do not hold, trials without configurations and
    no ``--scene``). ``preshape replay`` exits 2 on it, 1 on every other :class:`ReplayError`.
    """
