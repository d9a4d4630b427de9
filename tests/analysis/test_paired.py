"""Paired tests on subject mean log times against direct scipy / statsmodels computations."""

from __future__ import annotations

from unittest import mock

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats as sps
from statsmodels.stats.multitest import multipletests
from statsmodels.stats.power import TTestPower

from preshape.analysis.paired import (
    holm,
    min_detectable_dz,
    n_needed,
    paired_test,
    task_paired_tests,
    wilcoxon_floor,
)


def _study(seed: int = 0, n_subjects: int = 5, reps: int = 3) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    effects = {"knob": -0.5, "plate": -0.3, "plate_to_knob": -0.2, "knob_to_plate": -0.05}
    for i in range(n_subjects):
        level = rng.normal(0, 0.3)
        for task, eff in effects.items():
            for mode in ("unassisted", "assisted"):
                for k in range(reps):
                    y = 2.5 + level + (eff + rng.normal(0, 0.15) if mode == "assisted" else 0.0)
                    rows.append(
                        {"subject": f"S{i}", "task": task, "mode": mode,
                         "trial_id": f"S{i}-{task}-{mode}-{k}",
                         "duration_s": float(np.exp(y + rng.normal(0, 0.1))), "completed": True}
                    )  # fmt: skip
    return pd.DataFrame(rows)


def test_paired_tests_equal_scipy_on_subject_mean_log_times() -> None:
    data = _study()
    tasks = ["knob", "plate", "plate_to_knob", "knob_to_plate"]
    res = task_paired_tests(data, tasks)
    ps = []
    for task in tasks:
        g = data[data["task"] == task].assign(log_t=lambda d: np.log(d["duration_s"]))
        m = g.groupby(["subject", "mode"])["log_t"].mean().unstack()
        ref = sps.ttest_rel(m["assisted"], m["unassisted"])
        d = (m["assisted"] - m["unassisted"]).to_numpy()
        r = res[task]
        assert r["t"] == pytest.approx(ref.statistic, rel=1e-12)
        assert r["p"] == pytest.approx(ref.pvalue, rel=1e-12)
        assert r["df"] == 4
        assert r["d_z"] == pytest.approx(d.mean() / d.std(ddof=1), rel=1e-12)
        assert r["saving"] == pytest.approx(1 - np.exp(d.mean()), rel=1e-12)
        lo, hi = sps.t.interval(0.95, 4, loc=d.mean(), scale=sps.sem(d))
        assert (r["ci_low"], r["ci_high"]) == pytest.approx((lo, hi), rel=1e-12)
        assert r["saving_ci_low"] == pytest.approx(1 - np.exp(hi), rel=1e-12)
        assert r["saving_ci_high"] == pytest.approx(1 - np.exp(lo), rel=1e-12)
        w = sps.wilcoxon(m["assisted"], m["unassisted"], method="exact")
        assert r["wilcoxon_p"] == pytest.approx(w.pvalue)
        assert r["wilcoxon_p"] >= r["wilcoxon_p_floor"] == pytest.approx(0.0625)
        ps.append(ref.pvalue)
    expected = multipletests(ps, method="holm")[1]
    assert [res[t]["p_holm"] for t in tasks] == pytest.approx(list(expected), rel=1e-12)


def test_exact_wilcoxon_cannot_go_below_the_floor_with_five_subjects() -> None:
    after = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    r = paired_test(after, np.zeros(5))  # every difference positive: the most extreme data
    assert r["wilcoxon_p"] == pytest.approx(0.0625)
    assert wilcoxon_floor(5) == pytest.approx(0.0625)
    assert r["wilcoxon_method"] == "exact"


def test_wilcoxon_with_tied_differences_enumerates_the_sign_flips() -> None:
    d = np.array([1.0, 1.0, 2.0, -0.5, 3.0])
    r = paired_test(d, np.zeros(5))
    # Direct enumeration of the 2**5 sign patterns of the signed-rank statistic.
    ranks = sps.rankdata(np.abs(d))
    t_obs = min(ranks[d > 0].sum(), ranks[d < 0].sum())
    signs = np.array(np.meshgrid(*[[1, -1]] * 5)).reshape(5, -1).T
    t_all = [min(ranks[s > 0].sum(), ranks[s < 0].sum()) for s in signs]
    p = np.mean(np.array(t_all) <= t_obs + 1e-12)
    assert r["wilcoxon_p"] == pytest.approx(p)
    assert "ties" in r["wilcoxon_method"]


def test_power_numbers_equal_statsmodels() -> None:
    ref = TTestPower().solve_power(effect_size=None, nobs=5, alpha=0.05, power=0.8)
    assert min_detectable_dz(5) == pytest.approx(ref, rel=1e-9)
    n = n_needed(0.9)
    assert n == 12
    assert TTestPower().power(effect_size=0.9, nobs=n, alpha=0.05) >= 0.8
    assert TTestPower().power(effect_size=0.9, nobs=n - 1, alpha=0.05) < 0.8
    assert n_needed(-0.9) == n  # the sign of the effect does not matter
    assert n_needed(50.0) == 2
    assert n_needed(0.0) is None


def test_holm_skips_missing_p_values() -> None:
    got = holm([0.01, None, 0.04, 0.03])
    ref = multipletests([0.01, 0.04, 0.03], method="holm")[1]
    assert got[1] is None
    assert [got[0], got[2], got[3]] == list(ref)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.one_of(st.none(), st.floats(0.0, 1.0), st.sampled_from([0.0, 0.01, 0.05, 1.0])),
        max_size=12,
    )
)
def test_holm_equals_statsmodels_bit_for_bit(pvalues: list[float | None]) -> None:
    """Ties, zeros, ones and values that the step-down caps at 1 included."""
    got = holm(pvalues)
    present = [p for p in pvalues if p is not None]
    assert [g is None for g in got] == [p is None for p in pvalues]
    if present:
        # statsmodels collects garbage on every call (why ours exists): not 200 times here
        with mock.patch("gc.collect", return_value=0):
            ref = multipletests(present, method="holm")[1]
        assert [g for g in got if g is not None] == list(ref)


def test_paired_test_with_one_pair_reports_no_test() -> None:
    r = paired_test(np.array([1.0]), np.array([2.0]))
    assert r["n"] == 1
    assert r["t"] is None
    assert r["p"] is None


@pytest.mark.parametrize(("d_z", "n"), [(0.5, 5), (1.2, 3), (0.9, 10), (2.0, 2), (0.3, 90)])
def test_integrated_power_equals_statsmodels(d_z: float, n: int) -> None:
    from preshape.analysis.paired import paired_t_power

    ref = TTestPower().power(effect_size=d_z, nobs=n, alpha=0.05)
    assert paired_t_power(d_z, n) == pytest.approx(ref, abs=1e-6)


@pytest.mark.parametrize("d_z", [0.3, 0.9, 1.7, 5.86, 12.0])
def test_n_needed_is_the_smallest_n_with_80_percent_power(d_z: float) -> None:
    from preshape.analysis.paired import paired_t_power

    n = n_needed(d_z)
    assert n is not None
    assert paired_t_power(d_z, n) >= 0.8
    if n > 2:
        assert paired_t_power(d_z, n - 1) < 0.8
