"""Leave-one-out influence of single pairs / trials on the savings, and the damped time of a run,
against hand computations on small tables (and through ``analyze`` and the report)."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from preshape.analysis.analyze import analyze
from preshape.analysis.completion import (
    damped_seconds,
    damped_summary,
    subject_savings,
    task_savings,
)
from preshape.analysis.document import to_markdown
from preshape.analysis.errors import AnalysisError
from preshape.analysis.influence import influence_sentence, influence_summary, influence_table
from preshape.analysis.report import build_blocks
from tests.analysis.fixtures import TrialSpec, detection_intention, write_study

# (subject, pair, unassisted s, assisted s), one task "knob". By hand, the paper's estimand:
# S01 mean u 10, mean a (3 + 18 + 9) / 3 = 10 -> 0; S02 mean u 20, mean a 25 -> -0.25;
# task = -0.125. Leaving out one pair:
#   p1: S01 a 13.5 -> -0.35, task -0.300;  p2: S01 a 6 -> 0.4, task 0.075 (sign flips)
#   p3: S01 a 10.5 -> -0.05, task -0.150; q1: S02 a 30 -> -0.5, task -0.250
#   q2: S02 a 20 -> 0, task 0.0 (zero: no flip)
PAIRS = [
    ("S01", "p1", 10.0, 3.0),
    ("S01", "p2", 10.0, 18.0),
    ("S01", "p3", 10.0, 9.0),
    ("S02", "q1", 20.0, 20.0),
    ("S02", "q2", 20.0, 30.0),
]
BY_HAND = {"p1": -0.300, "p2": 0.075, "p3": -0.150, "q1": -0.250, "q2": 0.0}
# the paired estimand: pair savings p1 .7, p2 -.8, p3 .1 (S01 0), q1 0, q2 -.5 (S02 -.25)
PAIRED_BY_HAND = {"p1": -0.300, "p2": 0.075, "p3": -0.150, "q1": -0.250, "q2": 0.0}


def _completion(rows: list[tuple[str, str | None, str, float]], task: str = "knob") -> pd.DataFrame:
    """A completion table from (subject, pair or None, mode, duration)."""
    return pd.DataFrame(
        [
            {"subject": s, "task": task, "mode": m, "trial_id": f"{s}-{i:03d}",
             "duration_s": d, "completed": True, "pair_id": p, "start_error_deg": np.nan,
             "start_error_other_deg": np.nan}
            for i, (s, p, m, d) in enumerate(rows)
        ]
    )  # fmt: skip


def _paired_completion() -> pd.DataFrame:
    rows: list[tuple[str, str | None, str, float]] = []
    for s, p, u, a in PAIRS:
        rows += [(s, p, "unassisted", u), (s, p, "assisted", a)]
    return _completion(rows)


def test_leave_one_pair_out_matches_the_hand_computation() -> None:
    completion = _paired_completion()
    table = influence_table(completion, ["knob"])
    for estimand, expected in (("unpaired", BY_HAND), ("paired", PAIRED_BY_HAND)):
        g = table[table["estimand"] == estimand].set_index("left_out")
        assert list(g.index) == sorted(expected)
        assert set(g["unit"]) == {"pair"}
        assert g["estimate"].to_numpy() == pytest.approx(-0.125)
        for pair, value in expected.items():
            assert g.loc[pair, "estimate_without"] == pytest.approx(value, abs=1e-12)
            assert g.loc[pair, "shift"] == pytest.approx(value + 0.125, abs=1e-12)
        assert list(g.index[g["flips_sign"]]) == ["p2"]  # q2 lands on zero: not a flip
    # the full estimate is the paper's, as completion.task_savings computes it
    paper = task_savings(subject_savings(completion, ["knob"]), ["knob"])["knob"]["mean"]
    assert table["estimate"].iloc[0] == paper

    summary = influence_summary(table, ["knob"])
    s = summary["unpaired"]["knob"]
    assert s["unit"] == "pair"
    assert s["n_units"] == 5
    assert s["n_sign_flips"] == 1
    assert s["loo_min"] == pytest.approx(-0.300)
    assert s["loo_max"] == pytest.approx(0.075)
    top = s["most_influential"]
    assert top["left_out"] == "p2"
    assert top["subject"] == "S01"
    assert top["flips_sign"]
    assert top["shift"] == pytest.approx(0.2)


def test_unpaired_data_leaves_one_trial_out() -> None:
    # one subject, u 10 and 20, a 15: saving 0. Without u=10: (20-15)/20 = .25; without u=20:
    # (10-15)/10 = -.5; without the only assisted trial: no saving at all (None)
    completion = _completion(
        [("S01", None, "unassisted", 10.0), ("S01", None, "unassisted", 20.0),
         ("S01", None, "assisted", 15.0)]
    )  # fmt: skip
    table = influence_table(completion, ["knob"])
    assert set(table["estimand"]) == {"unpaired"}  # no pairs: no paired estimand
    g = table.set_index("left_out")
    assert set(g["unit"]) == {"trial"}
    assert g.loc["S01-000", "estimate_without"] == pytest.approx(0.25)
    assert g.loc["S01-001", "estimate_without"] == pytest.approx(-0.5)
    assert np.isnan(g.loc["S01-002", "estimate_without"])
    s = influence_summary(table, ["knob"])["unpaired"]["knob"]
    assert (s["loo_min"], s["loo_max"]) == (pytest.approx(-0.5), pytest.approx(0.25))
    assert s["most_influential"]["left_out"] == "S01-001"
    assert s["n_sign_flips"] == 0  # from exactly zero nothing flips


def test_sentences_say_whether_one_pair_decides_the_sign() -> None:
    s = influence_summary(influence_table(_paired_completion(), ["knob"]), ["knob"])
    text = influence_sentence("knob", s["unpaired"]["knob"])
    assert text == "leaving out p2 moves knob from -12.5 % to 7.5 %: one pair decides the sign"
    # the sign held by every pair: no flip said, the largest shift named
    held = {
        "unit": "pair", "n_units": 30, "estimate": 0.244, "n_sign_flips": 0,
        "most_influential": {"left_out": "S02-pair-01", "estimate_without": 0.201,
                             "shift": -0.043, "flips_sign": False},
    }  # fmt: skip
    text = influence_sentence("plate_to_knob", held)
    assert text == (
        "leaving out S02-pair-01 moves plate → knob from 24.4 % to 20.1 % (the largest shift "
        "of its 30 pairs); no single pair changes the sign"
    )
    several = {**held, "n_sign_flips": 3, "estimate": -0.01}
    several["most_influential"] = {**held["most_influential"], "flips_sign": True}
    assert influence_sentence("plate_to_knob", several).endswith(
        "; 3 of its 30 pairs each change the sign when left out"
    )


def test_damped_time_counts_frames_with_damping_on() -> None:
    frames = pd.DataFrame(
        {
            "trial_id": ["b", "b", "a", "a", "a", "a", "a"],
            "frame": [0, 1, 0, 1, 2, 3, 4],
            "damping": [0.0, 0.0, 0.0, 0.5, 3.5e5, 0.0, np.nan],
        }
    )
    got = damped_seconds(frames, rate_hz=50.0)
    assert list(got.index) == ["a", "b"]
    assert got["a"] == pytest.approx(2 / 50)
    assert got["b"] == 0.0
    with pytest.raises(AnalysisError, match="rate_hz"):
        damped_seconds(frames, rate_hz=0.0)
    completion = _completion(
        [("S01", None, "unassisted", 5.0), ("S01", None, "assisted", 9.0),
         ("S02", None, "assisted", 7.0)]
    ).assign(damped_s=[0.0, 4.0, np.nan])  # fmt: skip
    summary = damped_summary(completion, ["knob"])
    assert summary["n_without_replay"] == 1
    assert summary["per_mode"]["assisted"] == {
        "n_runs": 1, "n_damped_runs": 1, "mean_s": 4.0, "max_s": 4.0, "total_s": 4.0
    }  # fmt: skip
    assert summary["per_mode"]["unassisted"]["mean_s"] == 0.0
    assert summary["longest"]["trial_id"] == "S01-001"
    assert summary["longest"]["damped_s"] == 4.0


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    tmp_path = tmp_path_factory.mktemp("influence")
    """The PAIRS study through ``analyze``: S01's assisted p2 run damped for its first 0.5 s."""
    rate = 50.0
    specs: list[TrialSpec] = []
    for subject in ("S01", "S02"):
        for j, target in enumerate(("knob", "plate")):
            specs.append(
                TrialSpec(subject, "test", "unassisted", target, 2.0,
                          intention=detection_intention(100, j, 10))
            )  # fmt: skip
    for s, p, u, a in PAIRS:
        for mode, d in (("unassisted", u), ("assisted", a)):
            n = round(d * rate)
            damping = np.zeros(n)
            if (p, mode) == ("p2", "assisted"):
                damping[:25] = 1.0e3
            specs.append(
                TrialSpec(s, "compare", mode, "knob", d, intention=[0] * n, pair_id=p,
                          damping=damping.tolist())
            )  # fmt: skip
    w = write_study(tmp_path, specs, rate_hz=rate)
    stats = analyze(w.tables, w.replay, tmp_path / "out", progress=False)
    return tmp_path / "out", stats


def test_analyze_writes_influence_and_damped_time(study: tuple[Path, dict]) -> None:
    out, stats = study
    block = stats["completion"]["influence"]["unpaired"]["knob"]
    assert block["most_influential"]["left_out"] == "p2"
    assert block["loo_min"] == pytest.approx(-0.3)
    assert block["loo_max"] == pytest.approx(0.075)
    csv = pd.read_csv(out / "tables" / "influence.csv")
    assert len(csv) == 2 * len(PAIRS)  # both estimands, one row per pair
    assert json.loads((out / "stats.json").read_text())["completion"]["influence"] is not None
    ct = pd.read_csv(out / "tables" / "completion_times.csv")
    assert ct.columns[-1] == "damped_s"
    damped = ct.set_index(["pair_id", "mode"])["damped_s"]
    assert damped[("p2", "assisted")] == pytest.approx(0.5)
    assert damped.drop(("p2", "assisted")).eq(0.0).all()
    d = stats["completion"]["damped"]
    assert d["available"]
    assert d["longest"]["pair_id"] == "p2"
    assert d["per_mode"]["assisted"]["mean_s"] == pytest.approx(0.5 / 5)

    md = to_markdown(build_blocks(stats, []))
    section = md.split("## Influence of single pairs on the savings")[1].split("\n## ")[0]
    assert "leaving out p2 moves knob from -12.5 % to 7.5 %: one pair decides the sign" in section
    assert "the longest is " in section
    assert "pair p2): 0.5 s of its 18.0 s" in section


def test_report_says_no_pair_flips_a_sign_when_none_does(study: tuple[Path, dict]) -> None:
    stats = copy.deepcopy(study[1])
    for estimand in ("unpaired", "paired"):  # as if leaving out p2 kept the sign
        s = stats["completion"]["influence"][estimand]["knob"]
        s["n_sign_flips"] = 0
        s["most_influential"].update(estimate_without=-0.2, shift=-0.075, flips_sign=False)
    md = to_markdown(build_blocks(stats, []))
    assert "No single pair left out changes the sign of any task's saving" in md
    assert "largest move: leaving out p2 moves knob from -12.5 % to -20.0 %" in md
    assert "decides the sign" not in md


def test_the_pair_that_decides_a_sign_is_flagged_with_its_partner(study: tuple[Path, dict]) -> None:
    """Issue 28 item 3: the most influential pair (both runs, each naming the other), the
    longest trial and the most damped one are the trials a reader is sent to first."""
    out, stats = study
    ct = pd.read_csv(out / "tables" / "completion_times.csv").set_index(["pair_id", "mode"])
    p2 = {m: str(ct.loc[("p2", m), "trial_id"]) for m in ("unassisted", "assisted")}
    flagged = {h["trial_id"]: h for h in stats["highlighted_trials"]}
    for mode, other in (("unassisted", "assisted"), ("assisted", "unassisted")):
        h = flagged[p2[mode]]
        assert h["pair_id"] == "p2"
        assert h["partner"] == p2[other]
        assert any("most influential pair of the paper's estimand" in w and "flips the sign" in w
                   for w in h["why"])  # fmt: skip
    assert any("most time damped" in w for w in flagged[p2["assisted"]]["why"])
    longest = str(ct["duration_s"].idxmax()[0])
    longest_id = str(ct.reset_index().sort_values("duration_s").iloc[-1]["trial_id"])
    assert longest  # a pair id
    assert any("the longest comparison trial" in w for w in flagged[longest_id]["why"])
    md = to_markdown(build_blocks(stats, []))
    summary = md.split("## Summary")[1].split("\n## ")[0]
    assert (
        f"Open first: {p2['assisted']} (" in summary
        or f"Open first: {p2['unassisted']} (" in summary
    )
    assert f"pair partner {p2['assisted']}" in summary
