"""Influence of single pairs (or trials) on the task savings: leave-one-out (DESIGN §7, §8).

The paper's estimand is a mean over subjects of per-subject means of three trials per mode
(paper §V), so one stalled run can decide a task's saving, even its sign. This module recomputes
each task's saving with one unit left out at a time and reports the range of those estimates,
the single most influential unit and whether leaving it out flips the sign:

- unit: a pair (``pair_id``, both of its runs left out together) where the comparison trials
  come in pairs (synthetic studies); a single trial where they do not (recordings of people,
  ``pair_id`` empty);
- estimands: ``unpaired`` (the paper's: subject saving = (mean unassisted − mean assisted) /
  mean unassisted, task = mean over subjects, :func:`analysis.completion.subject_savings`) and
  ``paired`` (pair saving, subject = mean over its pairs, task = mean over subjects,
  :func:`analysis.completion.paired_savings`);
- shift = estimate without the unit − estimate with all; the most influential unit has the
  largest |shift| (ties: the first unit id); a sign flip is an estimate without the unit on the
  other side of zero (their product < 0).

Only the left-out unit's subject changes, so each leave-one-out estimate recomputes one
subject's saving; the arithmetic (means in subject order) is that of the full estimate.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from preshape.analysis import completion as comp
from preshape.analysis.labels import task_label

__all__ = [
    "ESTIMANDS",
    "INFLUENCE_COLUMNS",
    "influence_move",
    "influence_sentence",
    "influence_summary",
    "influence_table",
]

#: The estimands, in the order the report shows them.
ESTIMANDS = ("unpaired", "paired")
INFLUENCE_COLUMNS = [
    "estimand", "task", "unit", "left_out", "subject", "estimate", "estimate_without", "shift",
    "flips_sign",
]  # fmt: skip


def _task_mean(savings: Mapping[str, float]) -> float:
    """Mean of the finite subject savings in subject order (NaN when none): as ``_mean_ci``."""
    x = np.array([savings[s] for s in sorted(savings)], dtype=float)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else float("nan")


def _unpaired_saving(g: pd.DataFrame) -> float:
    """One subject's saving in one task from its trials (NaN when a mode has none)."""
    u = g.loc[g["mode"] == "unassisted", "duration_s"].to_numpy(float)
    a = g.loc[g["mode"] == "assisted", "duration_s"].to_numpy(float)
    if not (u.size and a.size):
        return float("nan")
    mu, ma = float(u.mean()), float(a.mean())
    return (mu - ma) / mu


def _rows(
    estimand: str,
    task: str,
    base: dict[str, float],
    units: Sequence[tuple[str, str, str, float]],
) -> list[dict[str, object]]:
    """Rows for ``units`` (unit kind, id, subject, that subject's saving without the unit)."""
    estimate = _task_mean(base)
    rows: list[dict[str, object]] = []
    for kind, uid, subject, subject_without in units:
        est = _task_mean({**base, subject: subject_without})
        finite = bool(np.isfinite(est) and np.isfinite(estimate))
        rows.append(
            {
                "estimand": estimand,
                "task": task,
                "unit": kind,
                "left_out": uid,
                "subject": subject,
                "estimate": estimate,
                "estimate_without": est,
                "shift": est - estimate if finite else float("nan"),
                "flips_sign": bool(finite and est * estimate < 0),
            }
        )
    return rows


def _unpaired_units(g: pd.DataFrame) -> tuple[dict[str, float], list[tuple[str, str, str, float]]]:
    """One task's subject savings and its units (a pair, else a trial) with the saving of the
    unit's subject when the unit is left out (the paper's estimand)."""
    subject = g["subject"].astype(str)
    unit_id = g["pair_id"].where(g["pair_id"].notna(), g["trial_id"]).astype(str)
    kind = pd.Series(np.where(g["pair_id"].notna(), "pair", "trial"), index=g.index)
    base = {s: _unpaired_saving(g[subject == s]) for s in sorted(subject.unique())}
    keys = sorted(set(zip(unit_id, subject, kind, strict=True)))
    units = [(k, u, s, _unpaired_saving(g[(subject == s) & (unit_id != u)])) for u, s, k in keys]
    return base, units


def _paired_units(p: pd.DataFrame) -> tuple[dict[str, float], list[tuple[str, str, str, float]]]:
    """One task's subject paired savings and each pair with its subject's saving without it."""
    subject = p["subject"].astype(str)
    pair = p["pair_id"].astype(str)
    saving = p["saving"].to_numpy(float)

    def mean(mask: np.ndarray) -> float:
        return float(saving[mask].mean()) if mask.any() else float("nan")

    base = {s: mean((subject == s).to_numpy()) for s in sorted(subject.unique())}
    keys = sorted(set(zip(pair, subject, strict=True)))
    units = [("pair", u, s, mean(((subject == s) & (pair != u)).to_numpy())) for u, s in keys]
    return base, units


def influence_table(completion: pd.DataFrame, tasks: Sequence[str]) -> pd.DataFrame:
    """Every leave-one-out estimate: one row per estimand, task and left-out unit.

    Args:
        completion: :func:`analysis.completion.completion_table`.
        tasks: the tasks, in report order.

    Returns:
        Columns :data:`INFLUENCE_COLUMNS`, ordered by estimand, task and unit id. The paired
        estimand has rows only where the task has complete pairs.
    """
    rows: list[dict[str, object]] = []
    for task in tasks:
        g = completion[completion["task"] == task]
        if len(g):
            rows += _rows("unpaired", task, *_unpaired_units(g))
    pairs = comp.pair_table(completion)
    for task in tasks:
        p = pairs[pairs["task"] == task]
        if len(p):
            rows += _rows("paired", task, *_paired_units(p))
    return pd.DataFrame(rows, columns=INFLUENCE_COLUMNS)


def _finite(x: object) -> float | None:
    f = float(x)  # type: ignore[arg-type]
    return f if np.isfinite(f) else None


def influence_summary(table: pd.DataFrame, tasks: Sequence[str]) -> dict[str, dict[str, object]]:
    """Per estimand and task: the leave-one-out range and the most influential unit.

    Returns:
        ``{estimand: {task: {unit, n_units, estimate, loo_min, loo_max, n_sign_flips,
        most_influential: {left_out, subject, estimate_without, shift, flips_sign}}}}``;
        a task without units (or without an estimate) has None in place of the numbers.
    """
    out: dict[str, dict[str, object]] = {}
    for estimand in ESTIMANDS:
        block: dict[str, object] = {}
        for task in tasks:
            g = table[(table["estimand"] == estimand) & (table["task"] == task)]
            if g.empty:
                continue
            est = g["estimate_without"].to_numpy(float)
            shift = g["shift"].to_numpy(float)
            ok = np.isfinite(est)
            kinds = sorted(set(g["unit"].astype(str)))
            top: dict[str, object] | None = None
            if np.isfinite(shift).any():
                i = int(np.nanargmax(np.abs(shift)))  # first of equal |shift|: units are sorted
                r = g.iloc[i]
                top = {
                    "left_out": str(r["left_out"]),
                    "subject": str(r["subject"]),
                    "estimate_without": float(r["estimate_without"]),
                    "shift": float(r["shift"]),
                    "flips_sign": bool(r["flips_sign"]),
                }
            block[task] = {
                "unit": kinds[0] if len(kinds) == 1 else "pair or trial",
                "n_units": len(g),
                "estimate": _finite(g["estimate"].iloc[0]),
                "loo_min": float(est[ok].min()) if ok.any() else None,
                "loo_max": float(est[ok].max()) if ok.any() else None,
                "n_sign_flips": int(g["flips_sign"].sum()),
                "most_influential": top,
            }
        out[estimand] = block
    return out


def _pct(x: float) -> str:
    return f"{100 * x:.1f} %"


def influence_move(task: str, s: Mapping[str, Any]) -> str | None:
    """ "leaving out <unit> moves <task> from <saving> to <saving without it>" for the most
    influential unit of one task's summary (None when there is no estimate to move)."""
    top = s.get("most_influential")
    estimate = s.get("estimate")
    if top is None or estimate is None:
        return None
    return (
        f"leaving out {top['left_out']} moves {task_label(task)} from {_pct(estimate)} to "
        f"{_pct(top['estimate_without'])}"
    )


def influence_sentence(task: str, s: Mapping[str, Any]) -> str:
    """What one task's leave-one-out summary says, in words generated from its numbers.

    E.g. "leaving out S02-pair-03 moves plate → knob from -12.0 % to 4.0 %: one pair decides
    the sign" or "... from 22.0 % to 19.5 % (the largest shift of its 30 pairs); no single pair
    changes the sign".
    """
    unit = str(s.get("unit", "unit"))
    head = influence_move(task, s)
    if head is None:
        return f"{task_label(task)}: no saving to leave a {unit} out of"
    top = s["most_influential"]
    n, flips = int(s["n_units"]), int(s["n_sign_flips"])
    plural = unit if n == 1 else f"{unit}s"
    if top["flips_sign"] and flips == 1:
        return f"{head}: one {unit} decides the sign"
    if flips:
        verb = "changes" if flips == 1 else "each change"
        return f"{head}; {flips} of its {n} {plural} {verb} the sign when left out"
    return f"{head} (the largest shift of its {n} {plural}); no single {unit} changes the sign"
