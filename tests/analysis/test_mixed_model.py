"""The mixed model on log time: equals the paired t in the balanced one-task design, matches a
direct statsmodels formula fit, and falls back to a random intercept on the boundary."""

from __future__ import annotations

import logging

import numpy as np
import pandas as pd
import pytest
import statsmodels.formula.api as smf
from scipy import stats as sps

from preshape.analysis.mixed_model import fit_mixed_model
from preshape.analysis.paired import task_paired_tests


def _balanced(
    seed: int, tasks: dict[str, float], n_subjects: int = 6, reps: int = 3, slope_sd: float = 0.25
) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n_subjects):
        b0, b1 = rng.normal(0, 0.4), rng.normal(0, slope_sd)
        for task, effect in tasks.items():
            for mode in ("unassisted", "assisted"):
                for k in range(reps):
                    y = 2.5 + b0 + ((effect + b1) if mode == "assisted" else 0.0)
                    y += rng.normal(0, 0.15)
                    rows.append(
                        {"subject": f"S{i:02d}", "task": task, "mode": mode,
                         "trial_id": f"S{i:02d}-{task}-{mode}-{k}",
                         "duration_s": float(np.exp(y)), "completed": True}
                    )  # fmt: skip
    return pd.DataFrame(rows)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_mixed_model_equals_the_paired_t_on_subject_means_in_a_balanced_design(seed: int) -> None:
    # One task, every subject with the same number of trials per mode: the REML estimates of the
    # random intercept + slope model reproduce the sample covariance of the subject cell means,
    # so the Wald t of the mode effect is exactly the paired t on subject mean log times.
    data = _balanced(seed, {"knob": -0.4})
    mm = fit_mixed_model(data, ["knob"])
    assert mm["random_effects"] == "intercept+mode slope"
    assert mm["fallback_reason"] is None
    pt = task_paired_tests(data, ["knob"])["knob"]
    assert mm["tasks"]["knob"]["t"] == pytest.approx(pt["t"], rel=1e-3)
    assert mm["tasks"]["knob"]["beta"] == pytest.approx(pt["mean_diff"], rel=1e-9)
    assert mm["tasks"]["knob"]["p"] == pytest.approx(pt["p"], rel=1e-2)
    assert mm["tasks"]["knob"]["df"] == 5


def test_mixed_model_matches_a_direct_statsmodels_formula_fit() -> None:
    tasks = {"knob": -0.5, "plate": -0.3, "plate_to_knob": -0.2, "knob_to_plate": -0.4}
    data = _balanced(7, tasks, n_subjects=5)
    mm = fit_mixed_model(data, list(tasks))
    assert mm["random_effects"] == "intercept+mode slope"
    d = data.assign(log_t=np.log(data["duration_s"]), assisted=(data["mode"] == "assisted") * 1.0)
    ref = smf.mixedlm(
        "log_t ~ C(task, Treatment('knob')) * assisted", d, groups="subject", re_formula="~assisted"
    ).fit(reml=True)
    # assisted effect in 'plate' = main effect + interaction, in treatment coding
    names = list(ref.fe_params.index)
    main = names.index("assisted")
    inter = names.index("C(task, Treatment('knob'))[T.plate]:assisted")
    L = np.zeros(len(names))
    L[[main, inter]] = 1.0
    cov = ref.cov_params().to_numpy()[: len(names), : len(names)]
    est = L @ ref.fe_params.to_numpy()
    se = np.sqrt(L @ cov @ L)
    got = mm["tasks"]["plate"]
    assert got["beta"] == pytest.approx(est, abs=1e-5)
    assert got["se"] == pytest.approx(se, rel=1e-3)
    t = est / se
    assert got["p"] == pytest.approx(2 * sps.t.sf(abs(t), 4), rel=1e-2)  # t with n - 1 df
    q = sps.t.ppf(0.975, 4)
    assert got["saving_ci_low"] == pytest.approx(1 - np.exp(est + q * se), abs=1e-3)
    assert got["saving"] == pytest.approx(1 - np.exp(est), abs=1e-5)
    betas = [mm["tasks"][t]["beta"] for t in tasks]
    assert mm["overall"]["beta"] == pytest.approx(np.mean(betas), abs=1e-12)
    assert mm["interaction"]["df1"] == 3


def test_mixed_model_falls_back_to_a_random_intercept_on_the_boundary(
    caplog: pytest.LogCaptureFixture,
) -> None:
    # Every subject has exactly the same assisted effect: the slope variance is 0 (boundary).
    data = _balanced(11, {"knob": -0.4, "plate": -0.2}, slope_sd=0.0, reps=4)
    with caplog.at_level(logging.WARNING, logger="preshape.analysis.mixed_model"):
        mm = fit_mixed_model(data, ["knob", "plate"])
    assert mm["random_effects"] == "intercept"
    assert mm["fallback_reason"]
    assert "falling back" in caplog.text
    ref = smf.mixedlm(
        "log_t ~ 0 + C(task) + C(task):assisted",
        data.assign(log_t=np.log(data["duration_s"]), assisted=(data["mode"] == "assisted") * 1.0),
        groups="subject",
    ).fit(reml=True)
    assert mm["tasks"]["knob"]["beta"] == pytest.approx(
        ref.fe_params["C(task)[knob]:assisted"], abs=1e-6
    )


def test_mixed_model_needs_two_subjects() -> None:
    data = _balanced(1, {"knob": -0.4}, n_subjects=1)
    mm = fit_mixed_model(data, ["knob"])
    assert mm["error"]
    assert "tasks" not in mm


def test_zero_subject_variance_still_gives_the_balanced_estimates() -> None:
    # No subject effects at all: both variance components sit at zero, where gradient
    # optimisers stall. The fit must still come back, and in a balanced design the fixed
    # effects are the differences of the cell means of log time whatever the variances.
    rng = np.random.default_rng(5)
    rows = []
    for i in range(3):
        for task, effect in {"knob": -0.3, "plate": -0.1}.items():
            for mode in ("unassisted", "assisted"):
                for k in range(3):
                    y = 2.0 + (effect if mode == "assisted" else 0.0) + rng.normal(0, 0.3)
                    rows.append(
                        {"subject": f"S{i}", "task": task, "mode": mode,
                         "trial_id": f"S{i}-{task}-{mode}-{k}", "duration_s": float(np.exp(y)),
                         "completed": True}
                    )  # fmt: skip
    data = pd.DataFrame(rows)
    mm = fit_mixed_model(data, ["knob", "plate"])
    assert mm["error"] is None
    assert mm["random_effects"] == "intercept"
    log_t = np.log(data["duration_s"])
    for task in ("knob", "plate"):
        sel = data["task"] == task
        diff = (
            log_t[sel & (data["mode"] == "assisted")].mean()
            - log_t[sel & (data["mode"] == "unassisted")].mean()
        )
        assert mm["tasks"][task]["beta"] == pytest.approx(diff, abs=1e-6)
