"""The primary test (DESIGN §7): a linear mixed model on log completion time.

log(t_ijk) = α_task + β_task · assisted + b0_i + b1_i · assisted + ε_ijk, with a random
intercept b0_i and a random mode slope b1_i per subject (statsmodels ``MixedLM``, REML). The
fixed effects are parameterised per task (a cell-means form of mode × task), so β_task is the
assisted-vs-unassisted log time ratio in that task and the overall effect is the unweighted mean
of the β_task, matching the paper's unweighted overall saving.

Inference: MixedLM's Wald z p-values assume many subjects; with five they are far too small.
Each Wald statistic is referred to a t distribution with n_subjects − 1 df instead, for tests and
CIs alike. Saving = 1 − exp(β) with CI [1 − exp(hi), 1 − exp(lo)].

When the random-slope fit does not converge or lands on the boundary (a random-effect variance
≈ 0, a singular covariance), the model falls back to a random intercept only, logs a warning
and records why in the result.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Sequence

import numpy as np
import pandas as pd
from scipy import stats as sps
from statsmodels.regression.mixed_linear_model import MixedLM, MixedLMResults
from statsmodels.tools.sm_exceptions import ConvergenceWarning

from preshape.analysis.paired import holm

__all__ = ["BOUNDARY_TOL", "fit_mixed_model"]

log = logging.getLogger(__name__)

#: A random-effect covariance eigenvalue below this fraction of the residual variance counts as
#: a boundary fit.
BOUNDARY_TOL = 1e-6
#: Optimisers, tried in turn until one converges: L-BFGS alone first (it converges where
#: statsmodels' default BFGS stalls on these small designs), then statsmodels' own retry chain
#: (each optimiser warm-started from the previous one's end point), then derivative-free
#: Powell, which reaches an optimum at a zero variance where the gradient methods stall.
_METHODS: tuple[list[str], ...] = (["lbfgs"], ["bfgs", "lbfgs", "cg"], ["powell"])


def _design(data: pd.DataFrame, tasks: Sequence[str]) -> tuple[np.ndarray, list[str]]:
    task = data["task"].to_numpy()
    assisted = (data["mode"].to_numpy() == "assisted").astype(np.float64)
    cols = [(task == t).astype(np.float64) for t in tasks]
    cols += [(task == t) * assisted for t in tasks]
    names = [f"intercept[{t}]" for t in tasks] + [f"assisted[{t}]" for t in tasks]
    return np.column_stack(cols), names


def _fit_one(
    y: np.ndarray, X: np.ndarray, groups: np.ndarray, Z: np.ndarray, method: list[str]
) -> tuple[MixedLMResults | None, list[str], str | None]:
    """One optimiser: (result or None, its convergence warnings, the failure if it raised)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            result = MixedLM(y, X, groups=groups, exog_re=Z).fit(reml=True, method=method)
        except (np.linalg.LinAlgError, ValueError) as exc:
            return None, [], f"{'+'.join(method)}: {exc}"
    messages = [str(w.message) for w in caught if issubclass(w.category, ConvergenceWarning)]
    return result, messages, None


def _fit(
    y: np.ndarray, X: np.ndarray, groups: np.ndarray, Z: np.ndarray
) -> tuple[MixedLMResults | None, str | None]:
    """Fit one MixedLM; return (result, problem) where problem says why it is not acceptable.

    The optimisers of :data:`_METHODS` are tried in turn (one may raise on a singular step
    where another does not); the first that converges is judged.
    """
    result, messages, failures = None, [], []
    for method in _METHODS:
        candidate, warned, failure = _fit_one(y, X, groups, Z, method)
        if failure is not None:
            failures.append(failure)
            continue
        result, messages = candidate, warned
        if getattr(result, "converged", False):
            break
    if result is None:
        return None, "fit failed: " + "; ".join(failures)
    if not getattr(result, "converged", False):
        return result, "did not converge"
    fe = np.asarray(result.cov_params())[: X.shape[1], : X.shape[1]]
    if not np.all(np.isfinite(fe)) or np.any(np.diag(fe) <= 0):
        return result, "fixed-effect covariance not finite"
    cov_re = np.atleast_2d(np.asarray(result.cov_re, dtype=np.float64))
    eig = np.linalg.eigvalsh(cov_re)
    if not np.all(np.isfinite(eig)) or eig.min() <= BOUNDARY_TOL * float(result.scale):
        return result, "on the boundary: a random-effect covariance is singular"
    # statsmodels' own "may be on the boundary" warning fires for any variance below 0.01 in
    # absolute terms (scale-dependent), so the eigenvalue test above replaces it.
    if any("Hessian" in m for m in messages):
        return result, "on the boundary: the Hessian is not positive definite there"
    return result, None


def _wald(
    beta: np.ndarray, cov: np.ndarray, L: np.ndarray, df: int, level: float = 0.95
) -> dict[str, float | int | None]:
    est = float(L @ beta)
    se = float(np.sqrt(L @ cov @ L))
    t = est / se if se > 0 else None
    q = float(sps.t.ppf(0.5 + level / 2, df))
    lo, hi = est - q * se, est + q * se
    return {
        "beta": est,
        "se": se,
        "t": t,
        "df": df,
        "p": float(2 * sps.t.sf(abs(t), df)) if t is not None else None,
        "ci_low": lo,
        "ci_high": hi,
        "time_ratio": float(np.exp(est)),
        "saving": 1.0 - float(np.exp(est)),
        "saving_ci_low": 1.0 - float(np.exp(hi)),
        "saving_ci_high": 1.0 - float(np.exp(lo)),
    }


def fit_mixed_model(completion: pd.DataFrame, tasks: Sequence[str]) -> dict[str, object]:
    """Fit the primary model to (subject, task, mode, duration_s) rows.

    Returns:
        A JSON-ready dict: ``random_effects`` ("intercept+mode slope" or "intercept"),
        ``fallback_reason`` (None when the full model was accepted), ``n_subjects``,
        ``n_trials``, ``df``, per-task Wald results under ``tasks`` (with
        ``p_holm``, Holm across the tasks, where there is more than one), the unweighted mean of the
        task effects under ``overall``, the test that the mode effect is the same in every task
        under ``interaction`` (F with k − 1 and n_subjects − 1 df), and the variance components.
        When the model cannot be fitted at all, ``error`` says why and the estimates are absent.
    """
    data = completion[completion["task"].isin(list(tasks))].copy()
    data = data.sort_values(["subject", "task", "mode", "trial_id"], kind="stable")
    tasks = [t for t in tasks if (data["task"] == t).any()]
    subjects = sorted(data["subject"].unique())
    n_subj = len(subjects)
    out: dict[str, object] = {
        "formula": "log(duration_s) ~ 0 + task + task:assisted, random = ~1 + assisted | subject",
        "method": "REML (statsmodels MixedLM); Wald statistics referred to t(n_subjects - 1)",
        "n_subjects": n_subj,
        "n_trials": len(data),
        "df": n_subj - 1,
        "random_effects": None,
        "fallback_reason": None,
        "error": None,
    }
    if n_subj < 2 or not tasks:
        out["error"] = f"needs at least 2 subjects and 1 task, got {n_subj} and {len(tasks)}"
        return out
    y = np.log(data["duration_s"].to_numpy(np.float64))
    X, names = _design(data, tasks)
    groups = data["subject"].to_numpy()
    assisted = (data["mode"].to_numpy() == "assisted").astype(np.float64)
    ones = np.ones_like(assisted)
    result, problem = _fit(y, X, groups, np.column_stack([ones, assisted]))
    out["random_effects"] = "intercept+mode slope"
    # _fit returns no result only together with a problem; testing both lets the checker see it.
    if result is None or problem is not None:
        log.warning(
            "mixed model with a random mode slope rejected (%s); falling back to a random "
            "intercept per subject",
            problem,
        )
        out["fallback_reason"] = problem
        out["random_effects"] = "intercept"
        result, problem2 = _fit(y, X, groups, ones[:, None])
        if result is None or (problem2 is not None and not problem2.startswith("on the boundary")):
            out["error"] = f"random-intercept model failed too: {problem2}"
            return out
        if problem2 is not None:
            # A random intercept with variance ~0 is still a valid (GLS = OLS) fit.
            out["fallback_warning"] = problem2
    k = X.shape[1]
    beta = np.asarray(result.fe_params, dtype=np.float64)
    cov = np.asarray(result.cov_params(), dtype=np.float64)[:k, :k]
    df = n_subj - 1
    n_t = len(tasks)
    per_task = {}
    for j, task in enumerate(tasks):
        L = np.zeros(k)
        L[n_t + j] = 1.0
        per_task[task] = _wald(beta, cov, L, df)
    if n_t > 1:  # Holm across the tasks' Wald tests; one task is one test, not adjusted
        adjusted = holm([per_task[t]["p"] for t in tasks])
        for task, p_holm in zip(tasks, adjusted, strict=True):
            per_task[task]["p_holm"] = p_holm
    L_all = np.zeros(k)
    L_all[n_t:] = 1.0 / n_t
    out["tasks"] = per_task
    out["overall"] = _wald(beta, cov, L_all, df)
    if n_t > 1:
        C = np.zeros((n_t - 1, k))
        for j in range(n_t - 1):
            C[j, n_t + j] = 1.0
            C[j, n_t + j + 1] = -1.0
        cb = C @ beta
        W = float(cb @ np.linalg.solve(C @ cov @ C.T, cb))
        F = W / (n_t - 1)
        out["interaction"] = {
            "F": F,
            "df1": n_t - 1,
            "df2": df,
            "p": float(sps.f.sf(F, n_t - 1, df)),
        }
    cov_re = np.atleast_2d(np.asarray(result.cov_re, dtype=np.float64))
    out["variance_components"] = {
        "residual": float(result.scale),
        "intercept": float(cov_re[0, 0]),
        "mode_slope": float(cov_re[1, 1]) if cov_re.shape[0] > 1 else None,
        "intercept_slope_cov": float(cov_re[0, 1]) if cov_re.shape[0] > 1 else None,
    }
    out["fixed_effects"] = dict(zip(names, (float(b) for b in beta), strict=True))
    return out
