"""Study protocols: the paper's counts, phases, modes, start kinds and intention changes."""

from __future__ import annotations

import collections
import re
from pathlib import Path

import pytest

from preshape.datasets import DatasetError, load_study
from preshape.datasets.study import STUDIES_DIR


def test_paper_protocol_counts_match_section_iv() -> None:
    study = load_study("paper")
    trials = study.trials()
    assert study.subjects == ("S01", "S02", "S03", "S04", "S05")
    assert study.control_hz == 450.0
    assert study.scene().configurations.names == ("knob", "plate")
    assert len(trials) == 5 * (20 + 20 + 24)
    for subject in study.subjects:
        mine = [t for t in trials if t.subject == subject]
        by = collections.Counter(
            (t.phase, t.mode, t.target, t.start_kind, t.change_to) for t in mine
        )
        for c, other in (("knob", "plate"), ("plate", "knob")):
            # §IV-A1: 10 training trials per configuration, unassisted, random starts
            assert by[("train", "unassisted", c, "random", None)] == 10
            # §IV-A2: 10 test trials per configuration, 5 near and 5 far
            assert by[("test", "unassisted", c, "near", None)] == 5
            assert by[("test", "unassisted", c, "far", None)] == 5
            # §IV-B: per mode and part 6 trials, 3 of them change midway to the other part
            for mode in ("unassisted", "assisted"):
                assert by[("compare", mode, c, "random", None)] == 3
                assert by[("compare", mode, c, "random", other)] == 3
        phases = [t.phase for t in mine]
        assert phases == sorted(phases, key=["train", "test", "compare"].index)


def test_trial_ids_indices_and_tasks_follow_the_contract() -> None:
    trials = load_study("paper").trials()
    assert [t.trial_index for t in trials] == list(range(len(trials)))
    assert len({t.trial_id for t in trials}) == len(trials)
    for t in trials:
        assert re.fullmatch(r"S0[1-5]-(train|test|compare)-\d{3}", t.trial_id)
        assert t.trial_id.startswith(f"{t.subject}-{t.phase}-")
        assert t.task == (t.target if t.change_to is None else f"{t.target}_to_{t.change_to}")
        assert t.assist_available == (t.mode == "assisted")
        assert t.phase == "compare" or t.mode == "unassisted"


def test_trial_order_is_shuffled_reproducibly_and_depends_on_the_seed() -> None:
    study = load_study("paper")
    a = [t.task + t.start_kind for t in study.trials()]
    b = [t.task + t.start_kind for t in load_study("paper").trials()]
    c = [t.task + t.start_kind for t in study.with_seed(study.seed + 1).trials()]
    assert a == b
    assert a != c
    train = [t.target for t in study.trials() if t.subject == "S01" and t.phase == "train"]
    assert train != sorted(train)


def test_smoke_study_is_small_and_has_every_phase_and_mode() -> None:
    trials = load_study("smoke").trials()
    assert len(trials) <= 40
    kinds = {(t.phase, t.mode, t.start_kind, t.change_to is not None) for t in trials}
    assert ("test", "unassisted", "near", False) in kinds
    assert ("test", "unassisted", "far", False) in kinds
    assert ("compare", "assisted", "random", True) in kinds
    assert ("compare", "unassisted", "random", True) in kinds


def _copy(tmp_path: Path, old: str, new: str) -> Path:
    text = (STUDIES_DIR / "smoke.toml").read_text(encoding="utf-8")
    assert old in text
    p = tmp_path / "study.toml"
    p.write_text(text.replace(old, new), encoding="utf-8")
    return p


@pytest.mark.parametrize(
    ("old", "new", "field"),
    [
        ("near = 1\n", "near = 2\n", "phases.test"),
        ("changes = 1", "changes = 5", "phases.compare.changes"),
        ("seed = 7", "seed = -1", ".seed"),
        ("seed = 7", 'seed = "7"', ".seed"),
        ("control_hz = 450.0", "control_hz = 0.0", "rates.control_hz"),
        ("far_deg = [45.0, 60.0]", "far_deg = [60.0, 45.0]", "start_poses.far_deg"),
        ('scene = "tripod"', 'scene = "nowhere"', "nowhere"),
        ('modes = ["unassisted", "assisted"]', 'modes = ["fast"]', "phases.compare.modes"),
        ('format = "mcap"', 'format = "csv"', "format.format"),
        ("tolerance_deg = 6.0", "tolerance_deg = 15.0", "trial.tolerance_deg"),
        ("[trial]", "[trail]", "unknown field"),
        ("subjects = 2", "subjects = 2\nconfigurations = ['knob', 'handle']", "configurations"),
        ("subjects = 2", "subjects = 1000000000", "subjects: expected an integer in [1, 100000]"),
        ("control_hz = 450.0", "control_hz = 1e9", "control_hz: expected a positive number <="),
        ("subjects = 2", "subjects = 90000", "trials, more than 1000000"),
    ],
)
def test_bad_study_files_name_the_file_and_field(
    tmp_path: Path, old: str, new: str, field: str
) -> None:
    path = _copy(tmp_path, old, new)
    with pytest.raises(DatasetError) as info:
        load_study(path)
    assert field in str(info.value)
    if field != "nowhere":
        assert str(path) in str(info.value)


def test_with_seed_rejects_seeds_seedsequence_cannot_take() -> None:
    with pytest.raises(DatasetError, match="seed"):
        load_study("smoke").with_seed(-3)
