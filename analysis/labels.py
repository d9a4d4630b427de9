"""How ids read in tables, figures and the report (no plotting library needed)."""

from __future__ import annotations

__all__ = ["task_label"]


def task_label(task: str) -> str:
    """A task id as a reader says it: ``plate_to_knob`` -> ``plate → knob``."""
    start, sep, final = task.partition("_to_")
    return f"{start} → {final}" if sep and start and final else task
