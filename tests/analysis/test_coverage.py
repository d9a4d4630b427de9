"""What can be computed from what the tables hold (issue 28 item 1): the pure function that
lists each result of the report and, for each that cannot be computed, what it needs."""

from __future__ import annotations

from pathlib import Path

import pytest

from preshape.analysis.coverage import (
    RESULTS,
    Holdings,
    full_analysis_possible,
    holdings_of,
    main,
    what_can_be_computed,
)

MASTER = frozenset({"master_pose", "master_orientation"})
FULL = MASTER | {"arm", "gripper", "clutch"}


def _by_name(h: Holdings) -> dict[str, tuple[bool, tuple[str, ...]]]:
    return {r.name: (r.computable, r.needs) for r in what_can_be_computed(h)}


def test_every_result_is_listed_once_in_the_report_order() -> None:
    names = [r.name for r in what_can_be_computed(Holdings(n_trials=0))]
    assert names == [name for name, _ in RESULTS]


def test_a_master_only_recording_without_model_or_scene() -> None:
    got = _by_name(Holdings(n_trials=1, streams=MASTER))
    assert got["master_statistics"] == (True, ())
    ok, needs = got["replay"]
    assert not ok
    assert any("a scene" in n and "SCENE=" in n for n in needs)
    assert any("a model" in n and "MODEL=" in n for n in needs)
    assert not got["model"][0]
    assert any("phase = train" in n for n in got["model"][1])
    assert any("grasp configurations" in n for n in got["model"][1])
    assert any("gripper pose" in n for n in got["model"][1])
    assert any("a task per trial" in n for n in got["completion"][1])
    assert any("phase = compare" in n and "assisted and unassisted" in n for n in got["savings"][1])
    assert any("logged arm" in n for n in got["divergence"][1])


def test_a_master_only_recording_with_a_model_and_a_scene_replays() -> None:
    got = _by_name(Holdings(n_trials=1, streams=MASTER, model_given=True, scene_given=True))
    assert got["replay"] == (True, ())
    assert got["intention"] == (True, ())
    assert not got["divergence"][0]  # no logged arm to diverge from
    assert not got["detection"][0]
    assert "phase = test" in got["detection"][1][0]
    assert "SCENE= serves the replay only" in got["detection"][1][1]


def test_labelled_comparison_trials_without_the_scene_in_the_logs_are_not_analysed() -> None:
    """The study's analysis reads the configurations from the tables: SCENE= replays a
    master-only recording, but its labelled trials are not a study until the logs carry the
    scene (the analysis would find no configuration names)."""
    labelled = frozenset({"compare"})
    h = Holdings(n_trials=2, streams=MASTER, phases=labelled, targeted_phases=labelled,
                 compare_modes=frozenset({"assisted", "unassisted"}), model_given=True,
                 scene_given=True)  # fmt: skip
    got = _by_name(h)
    assert got["completion"] == (True, ())
    assert got["replay"] == (True, ())
    assert got["savings"] == (False, (got["savings"][1][0],))
    assert "grasp configurations in the logs" in got["savings"][1][0]
    assert not full_analysis_possible(what_can_be_computed(h))


def test_no_orientation_no_replay() -> None:
    got = _by_name(Holdings(n_trials=1, streams=frozenset({"master_pose"}), model_given=True,
                            scene_given=True))  # fmt: skip
    assert got["master_statistics"][0]
    assert not got["replay"][0]
    assert "orientation" in got["replay"][1][0]


def test_a_labelled_study_computes_everything_and_trains_its_model() -> None:
    h = Holdings(
        n_trials=12, streams=FULL, phases=frozenset({"train", "test", "compare"}),
        targeted_phases=frozenset({"train", "test", "compare"}),
        compare_modes=frozenset({"assisted", "unassisted"}), configurations=True,
    )  # fmt: skip
    results = what_can_be_computed(h)
    assert all(r.computable for r in results), [r for r in results if not r.computable]
    assert full_analysis_possible(results)  # no model given: the tables train one


def test_savings_name_the_missing_mode() -> None:
    h = Holdings(
        n_trials=4, streams=FULL, phases=frozenset({"train", "compare"}),
        targeted_phases=frozenset({"train", "compare"}), compare_modes=frozenset({"assisted"}),
        configurations=True,
    )  # fmt: skip
    got = _by_name(h)
    assert not got["savings"][0]
    assert "mode unassisted" in got["savings"][1][0]
    assert not full_analysis_possible(what_can_be_computed(h))


def test_a_study_with_one_of_its_two_results_gets_the_studys_analysis() -> None:
    """Without comparison trials a study still has its detection results, and without test
    trials its savings: either is the study's analysis, not the partial report."""
    for phases in ({"train", "test"}, {"train", "compare"}):
        h = Holdings(
            n_trials=8, streams=FULL, phases=frozenset(phases), targeted_phases=frozenset(phases),
            compare_modes=frozenset({"assisted", "unassisted"} if "compare" in phases else ()),
            configurations=True,
        )  # fmt: skip
        assert full_analysis_possible(what_can_be_computed(h)), phases


def test_holdings_of_trial_records_ignore_unlabelled_trials() -> None:
    nan = float("nan")
    h = holdings_of(
        [
            {"phase": None, "mode": None, "target": None},
            {"phase": "compare", "mode": "assisted", "target": "knob"},
            {"phase": "compare", "mode": "unassisted", "target": nan},  # no task: not counted
            {"phase": "train", "mode": nan, "target": ""},
        ],
        ["master_pose"],
        configurations=False,
    )
    assert h.n_trials == 4
    assert h.phases == {"compare", "train"}
    assert h.targeted_phases == {"compare"}
    assert h.compare_modes == {"assisted"}


def test_the_command_answers_make_whether_a_model_can_be_trained(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([str(tmp_path / "nothing")]) == 2  # unreadable tables: make tries train
    assert "tables unreadable" in capsys.readouterr().err
    assert main([str(tmp_path), "colour"]) == 2
