"""Within-subject tests on subject means (DESIGN §7, secondary analysis).

Per task, each subject contributes one pair: the mean log completion time unassisted and
assisted. On the differences d_i (assisted − unassisted):

- paired t test, df = n − 1, with Holm's correction across tasks;
- Cohen's d_z = mean(d) / sd(d) (sd with n − 1);
- the time ratio exp(mean d) and saving 1 − exp(mean d) with its t-based 95 % CI (scipy's
  ``ttest_rel(...).confidence_interval()`` of the mean difference, mapped through exp);
- exact two-sided Wilcoxon signed-rank test as a sensitivity check. With n pairs and no ties or
  zeros, its smallest attainable two-sided p is 2 / 2**n (0.0625 at n = 5): it can never reach
  0.05 with five subjects, whatever the data;
- sensitivity power: the smallest |d_z| a two-sided paired t test at α = 0.05 detects with 80 %
  power at this n, and the n needed for the observed |d_z| (statsmodels ``TTestPower``).

Why not statsmodels' ``multipletests(..., method="holm")`` for Holm's correction: it runs a full
garbage collection on every call (0.1 s each in a loaded process); :func:`holm` is the same
arithmetic in five lines, held to ``multipletests`` by the tests.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NotRequired, TypedDict

import numpy as np
import pandas as pd
from scipy import stats as sps
from statsmodels.stats.power import TTestPower

__all__ = [
    "ALPHA",
    "POWER",
    "PairedTest",
    "TaskPairedTest",
    "holm",
    "min_detectable_dz",
    "n_needed",
    "overall_paired_test",
    "paired_t_power",
    "paired_test",
    "subject_mean_log_times",
    "task_paired_tests",
    "wilcoxon_floor",
]

ALPHA = 0.05
POWER = 0.80


class PairedTest(TypedDict):
    """The result of :func:`paired_test`; None where the statistic is not defined at this n."""

    n: int
    mean_diff: float | None
    sd_diff: float | None
    t: float | None
    df: int | None
    p: float | None
    ci_low: float | None
    ci_high: float | None
    d_z: float | None
    wilcoxon_statistic: float | None
    wilcoxon_p: float | None
    wilcoxon_p_floor: float | None
    wilcoxon_method: str | None
    min_detectable_dz: float | None
    n_needed_80: int | None


class TaskPairedTest(PairedTest):
    """One task's entry of :func:`task_paired_tests`: the test, its subjects and the savings."""

    subjects: list[str]
    time_ratio: float | None
    saving: float | None
    saving_ci_low: float | None
    saving_ci_high: float | None
    p_holm: NotRequired[float | None]  # set once every task's p is known


def wilcoxon_floor(n: int) -> float:
    """Smallest two-sided p of the exact Wilcoxon signed-rank test with n untied, non-zero pairs."""
    return min(1.0, 2.0 / 2.0**n)


def min_detectable_dz(n: int, alpha: float = ALPHA, power: float = POWER) -> float | None:
    """Smallest |d_z| detected with ``power`` by a two-sided paired t test with n pairs."""
    if n < 2:
        return None
    return float(TTestPower().solve_power(effect_size=None, nobs=n, alpha=alpha, power=power))


def n_needed(
    d_z: float | None, alpha: float = ALPHA, power: float = POWER, n_max: int = 100_000
) -> int | None:
    """Pairs a follow-up study needs to detect |d_z| with ``power`` (two-sided paired t).

    The smallest n >= 2 whose power reaches ``power``, found by bisection on the power curve
    (increasing in n). Power is statsmodels' ``TTestPower``; where its noncentral t series is
    not finite (small df, large noncentrality) the integral :func:`paired_t_power` is used.
    """
    if d_z is None or not np.isfinite(d_z) or d_z == 0:
        return None
    effect = abs(float(d_z))
    analysis = TTestPower()

    def power_at(n: int) -> float:
        value = float(analysis.power(effect_size=effect, nobs=n, alpha=alpha))
        return value if np.isfinite(value) else paired_t_power(effect, n, alpha)

    if power_at(2) >= power:
        return 2
    lo, hi = 2, 4  # double until power is reached, then bisect: power_at(lo) < power <= hi's
    while power_at(hi) < power:
        lo, hi = hi, 2 * hi
        if hi > n_max:
            return None
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if power_at(mid) >= power:
            hi = mid
        else:
            lo = mid
    return hi


def paired_t_power(d_z: float, n: int, alpha: float = ALPHA) -> float:
    """Power of the two-sided paired t test, by integrating over the chi-square of the SD.

    T = (Z + δ) / sqrt(V / df) with δ = d_z sqrt(n), V ~ χ²(df), df = n − 1; the power is
    E_V[Φ(δ − c sqrt(V/df)) + Φ(−δ − c sqrt(V/df))] with c the two-sided critical t. Used where
    the noncentral t's series is not finite (df = 1, large δ).
    """
    from scipy import integrate

    df = n - 1
    c = float(sps.t.ppf(1 - alpha / 2, df))
    delta = abs(d_z) * np.sqrt(n)

    # Integrate over the chi-square's probability scale u in (0, 1), V = F⁻¹(u): a bounded,
    # smooth integrand whatever df (on the V scale the mass is too narrow for large df).
    def integrand(u: float) -> float:
        s = c * np.sqrt(float(sps.chi2.ppf(u, df)) / df)
        return float(sps.norm.cdf(delta - s) + sps.norm.cdf(-delta - s))

    value, _ = integrate.quad(integrand, 0.0, 1.0, limit=200)
    return float(min(1.0, max(0.0, value)))


def holm(pvalues: Sequence[float | None]) -> list[float | None]:
    """Holm-adjusted p values; None entries (tests not computed) stay None and are not counted.

    Holm's step-down (1979): the k-th smallest of m p values becomes max over j ≤ k of
    (m − j + 1)·p_(j), capped at 1. The same arithmetic as statsmodels' ``multipletests(...,
    method="holm")`` (the tests compare them), written out because that function runs a full
    garbage collection on every call (0.1 s each in a loaded process).
    """
    idx = [i for i, p in enumerate(pvalues) if p is not None and np.isfinite(p)]
    out: list[float | None] = [None] * len(pvalues)
    if idx:
        p = np.asarray([pvalues[i] for i in idx], dtype=float)
        order = np.argsort(p, kind="stable")
        stepped = np.maximum.accumulate(p[order] * np.arange(p.size, 0, -1))
        adjusted = np.empty_like(p)
        adjusted[order] = np.minimum(stepped, 1.0)
        for i, q in zip(idx, adjusted, strict=True):
            out[i] = float(q)
    return out


def paired_test(after: np.ndarray, before: np.ndarray, level: float = 0.95) -> PairedTest:
    """Paired t, d_z, exact Wilcoxon and power on the differences ``after − before``.

    Returns:
        n, mean_diff, sd_diff, t, df, p, ci_low / ci_high (of the mean difference), d_z,
        wilcoxon_statistic, wilcoxon_p, wilcoxon_p_floor, wilcoxon_method, min_detectable_dz,
        n_needed_80.
    """
    after = np.asarray(after, dtype=np.float64)
    before = np.asarray(before, dtype=np.float64)
    d = after - before
    n = int(d.size)
    out: PairedTest = {
        "n": n,
        "mean_diff": float(d.mean()) if n else None,
        "sd_diff": None, "t": None, "df": n - 1 if n else None, "p": None,
        "ci_low": None, "ci_high": None, "d_z": None,
        "wilcoxon_statistic": None, "wilcoxon_p": None,
        "wilcoxon_p_floor": wilcoxon_floor(n) if n else None, "wilcoxon_method": None,
        "min_detectable_dz": min_detectable_dz(n), "n_needed_80": None,
    }  # fmt: skip
    if n < 2:
        return out
    sd = float(d.std(ddof=1))
    out["sd_diff"] = sd
    if sd > 0:
        res = sps.ttest_rel(after, before)
        ci = res.confidence_interval(confidence_level=level)
        d_z = float(d.mean() / sd)
        out["t"] = float(res.statistic)
        out["p"] = float(res.pvalue)
        out["ci_low"] = float(ci.low)
        out["ci_high"] = float(ci.high)
        out["d_z"] = d_z
        out["n_needed_80"] = n_needed(d_z)
    if np.any(d != 0):
        nz = d[d != 0]
        ties = np.unique(np.abs(nz)).size < nz.size
        # With tied |d| scipy's "exact" table does not apply; enumerating all 2**n sign flips
        # (a permutation test, exact for small n) does.
        if not ties:
            method: object = "exact"
            label = "exact"
        elif 2**nz.size <= 9999:
            method = sps.PermutationMethod(n_resamples=9999)
            label = "exact (sign-flip enumeration, ties)"
        else:
            method = "asymptotic"
            label = "asymptotic (ties)"
        w = sps.wilcoxon(after, before, method=method, zero_method="wilcox")
        out["wilcoxon_statistic"] = float(w.statistic)
        out["wilcoxon_p"] = float(w.pvalue)
        out["wilcoxon_method"] = label
    return out


def subject_mean_log_times(completion: pd.DataFrame) -> pd.DataFrame:
    """Mean log completion time per subject, task and mode (columns unassisted, assisted)."""
    df = completion.assign(log_t=np.log(completion["duration_s"].to_numpy(float)))
    wide = df.pivot_table(
        index=["task", "subject"], columns="mode", values="log_t", aggfunc="mean", observed=True
    )
    return wide.reindex(columns=["unassisted", "assisted"]).reset_index()


def task_paired_tests(completion: pd.DataFrame, tasks: Sequence[str]) -> dict[str, TaskPairedTest]:
    """Per task: the paired test on subject mean log times, with Holm across tasks and savings.

    Subjects lacking one of the two modes in a task are left out of that task's test.
    """
    means = subject_mean_log_times(completion)
    results: dict[str, TaskPairedTest] = {}
    for task in tasks:
        g = means[means["task"] == task].dropna(subset=["unassisted", "assisted"])
        g = g.sort_values("subject")
        res = paired_test(g["assisted"].to_numpy(float), g["unassisted"].to_numpy(float))
        md, lo, hi = res["mean_diff"], res["ci_low"], res["ci_high"]
        results[task] = {
            **res,
            "subjects": [str(s) for s in g["subject"]],
            "time_ratio": float(np.exp(md)) if md is not None else None,
            "saving": 1.0 - float(np.exp(md)) if md is not None else None,
            "saving_ci_low": 1.0 - float(np.exp(hi)) if hi is not None else None,
            "saving_ci_high": 1.0 - float(np.exp(lo)) if lo is not None else None,
        }
    adjusted = holm([results[t]["p"] for t in tasks])
    for task, p in zip(tasks, adjusted, strict=True):
        results[task]["p_holm"] = p
    return results


def overall_paired_test(completion: pd.DataFrame, tasks: Sequence[str]) -> TaskPairedTest:
    """The subject-level overall test: one pair per subject, over all tasks at once.

    Per subject, the mean over ``tasks`` of its task mean log times, assisted and unassisted;
    the paired test is on their difference, i.e. on each subject's mean log time ratio over
    the tasks (a one-sample t test of those ratios against 0). Subjects are the independent
    units, as in the per-task tests; only subjects with both modes in every task are used, so
    each subject's ratio averages the same tasks.
    """
    means = subject_mean_log_times(completion)
    means = means[means["task"].isin(list(tasks))].dropna(subset=["unassisted", "assisted"])
    counts = means.groupby("subject")["task"].nunique()
    keep = sorted(str(s) for s in counts[counts == len(tasks)].index) if len(tasks) else []
    g = means[means["subject"].astype(str).isin(keep)]
    per = g.groupby("subject")[["unassisted", "assisted"]].mean().sort_index()
    res = paired_test(per["assisted"].to_numpy(float), per["unassisted"].to_numpy(float))
    md, lo, hi = res["mean_diff"], res["ci_low"], res["ci_high"]
    return {
        **res,
        "subjects": [str(s) for s in per.index],
        "time_ratio": float(np.exp(md)) if md is not None else None,
        "saving": 1.0 - float(np.exp(md)) if md is not None else None,
        "saving_ci_low": 1.0 - float(np.exp(hi)) if hi is not None else None,
        "saving_ci_high": 1.0 - float(np.exp(lo)) if lo is not None else None,
    }
