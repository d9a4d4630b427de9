"""Hostile sweep and prior files (issue 29, second round): they get the same limits, name rules
and engine-parameter checks, all applied when the TOML is read, and a path in them is opened
only if it is a small regular file."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from preshape.cli import main
from preshape.replay.errors import ReplayError
from preshape.replay.types import EngineConfig
from preshape.sweeps import SweepError, load_sweep, parse_sweep
from preshape.sweeps.closed_loop import prepare_closed_loop
from preshape.sweeps.sensitivity import load_sensitivity

REPO = Path(__file__).resolve().parents[2]
SMOKE_PRIORS = REPO / "sweeps" / "specs" / "sensitivity_smoke.toml"
HEAD = '[sweep]\nstudy = "smoke"\nname = "h"\nsubjects = 2\ntrials_per_subject = 1\n'


def _priors(tmp_path: Path, *edits: tuple[str, str]) -> Path:
    text = SMOKE_PRIORS.read_text(encoding="utf-8")
    for old, new in edits:
        assert old in text
        text = text.replace(old, new, 1)
    path = tmp_path / "priors.toml"
    path.write_text(text, encoding="utf-8")
    return path


# ---- class 16: a path in (or of) a spec is opened only if it is a small regular file ----------


def test_issue_29_class_16_a_sweep_or_prior_file_that_is_a_fifo_or_device_is_refused(
    tmp_path: Path,
) -> None:
    """Issue 29 class 16: a FIFO given as the sweep file or the prior file is refused at once
    (not waited on), ``/dev/zero`` unread, each naming the path and what was expected."""
    fifo = tmp_path / "sweep.toml"
    os.mkfifo(fifo)
    with pytest.raises(SweepError, match=r"expected a sweep file \(a regular file\), found a FIFO"):
        load_sweep(fifo)
    with pytest.raises(SweepError, match=r"/dev/zero: expected a prior file .*character device"):
        load_sensitivity("/dev/zero")


def test_issue_29_class_16_a_sweeps_study_that_is_a_fifo_is_refused_not_waited_on(
    tmp_path: Path,
) -> None:
    """Issue 29 class 16: ``study = "<a FIFO>"`` in a sweep file (a path the user wrote) hangs
    nothing: the closed-loop preparation refuses it, naming the sweep file, the field and the
    path."""
    fifo = tmp_path / "study.toml"
    os.mkfifo(fifo)
    spec = parse_sweep(
        HEAD.replace('"smoke"', f'"{fifo}"') + "[grid]\ns_up = [3.0]\n", path="s.toml"
    )
    with pytest.raises(SweepError) as info:
        prepare_closed_loop(spec)
    message = str(info.value)
    assert message.startswith(f"s.toml: [sweep] study '{fifo}':")
    assert "found a FIFO (named pipe)" in message


# ---- class 19: the sensitivity file has the sweep file's limits and name rule ----------------


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (("trajectories = 2", "trajectories = 1000000000"), "PRESHAPE_SWEEP_MAX_POINTS"),
        (("subjects = 1", "subjects = 1000000000"), "[sensitivity] subjects = 1000000000"),
        (("pairs_per_task = 1", "pairs_per_task = 1000000000"), "PRESHAPE_SWEEP_MAX_SUBJECTS"),
        (("resamples = 20", "resamples = 1000000000"), "PRESHAPE_SWEEP_MAX_RESAMPLES"),
        (("sobol_base = 2", "sobol_base = 1099511627776"), "the sobol design"),
        (
            ("subjects = 1\npairs_per_task = 1", "subjects = 9000\npairs_per_task = 900"),
            "MAX_TRIALS",
        ),
    ],
)
def test_issue_29_class_19_an_absurd_sensitivity_analysis_is_refused_when_read(
    tmp_path: Path, edit: tuple[str, str], needle: str
) -> None:
    """Issue 29 class 19: ``trajectories = 10^9`` (planned for ever), ``subjects = 10^9`` (a raw
    MemoryError) and the like are refused when the prior file is read, by the sweep file's
    limits, naming the file, the field and the variable that raises the limit."""
    path = _priors(tmp_path, edit)
    with pytest.raises(SweepError) as info:
        load_sensitivity(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ")
    assert needle in message
    assert "to allow more" in message


def test_issue_29_class_19_the_limits_are_the_sweeps_and_their_variables_raise_them(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 29 class 19: one place states the limits: the sweep's variable raises the
    sensitivity analysis's limit too, and a variable that is not a number is an error."""
    path = _priors(tmp_path, ("subjects = 1", "subjects = 20000"))
    with pytest.raises(SweepError, match="PRESHAPE_SWEEP_MAX_SUBJECTS"):
        load_sensitivity(path)
    monkeypatch.setenv("PRESHAPE_SWEEP_MAX_SUBJECTS", "30000")
    assert load_sensitivity(path).subjects == 20000
    monkeypatch.setenv("PRESHAPE_SWEEP_MAX_SUBJECTS", "many")
    with pytest.raises(SweepError, match="PRESHAPE_SWEEP_MAX_SUBJECTS='many': expected a whole"):
        load_sensitivity(path)


@pytest.mark.parametrize("name", ["..", "../elsewhere", ".hidden", "a/b", ""])
def test_issue_29_class_19_a_sensitivity_name_that_is_not_one_path_component_is_refused(
    tmp_path: Path, name: str
) -> None:
    """Issue 29 class 19: ``name = ".."`` would write into ``data/``: the sweep's name rule
    refuses it when the file is read, naming the file and the field."""
    path = _priors(tmp_path, ('name = "smoke"', f'name = "{name}"'))
    with pytest.raises(SweepError) as info:
        load_sensitivity(path)
    assert str(info.value).startswith(f"{path}: [sensitivity] name {name!r} cannot name a file")


def test_issue_29_class_19_the_sensitivity_command_refuses_a_dotdot_name_writing_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 19: the command exits 2 on such a file and creates no folder."""
    path = _priors(tmp_path, ('name = "smoke"', 'name = ".."'))
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    assert main(["sensitivity", str(path), "--executor", "sequential", "--no-progress"]) == 2
    assert "[sensitivity] name '..' cannot name a file" in capsys.readouterr().err
    assert list(work.iterdir()) == []


# ---- class 21: a sweep or prior file is checked by replay's own rules --------------------------


def _replay_message(**fields: object) -> str:
    with pytest.raises(ReplayError) as info:
        EngineConfig(**fields)  # type: ignore[arg-type]
    return str(info.value).removeprefix("EngineConfig.").partition(": ")[2]


@pytest.mark.parametrize(
    ("body", "field", "value"),
    [
        ("[grid]\nwindow = [100, 1000000000]\n", "window", 1_000_000_000),
        ("[grid]\ns_up = [3.0, 1000.0]\n", "s_up", 1000.0),
        ("[grid]\nfilter_threshold = [0.0]\n", "filter_threshold", 0.0),
        ("[random]\nsamples = 3\nwindow = {low = 10, high = 1000000000}\n", "window", 10**9),
    ],
)
def test_issue_29_class_21_a_sweep_refuses_the_engine_values_replay_refuses(
    body: str, field: str, value: float
) -> None:
    """Issue 29 class 21: ``window = 10^9`` (and any engine value out of replay's range) is
    refused when the sweep file is read, with replay's own words for the range."""
    with pytest.raises(SweepError) as info:
        parse_sweep(HEAD + body, path="s.toml")
    assert _replay_message(**{field: value}) in str(info.value)
    assert str(info.value).startswith("s.toml: [")


def test_issue_29_class_21_a_sweeps_time_out_is_replays(tmp_path: Path) -> None:
    """Issue 29 class 21: ``max_duration_s = 10^12`` is refused as replay refuses it."""
    body = (
        HEAD.replace('name = "h"', 'name = "h"\nmax_duration_s = 1e12') + "[grid]\ns_up = [3.0]\n"
    )
    with pytest.raises(SweepError) as info:
        parse_sweep(body, path="s.toml")
    expected = _replay_message(max_duration_s=1e12)
    assert str(info.value) == f"s.toml: [sweep] max_duration_s: {expected}"


def test_issue_29_class_21_a_grid_point_replay_would_refuse_is_refused_when_read() -> None:
    """Issue 29 class 21: s_down above s_up (eq. 12) at some grid point is named before the
    sweep runs, not recorded as failed trials at that point."""
    with pytest.raises(SweepError, match=r"the point s_up = 0\.5, s_down = 0\.8 is one replay"):
        parse_sweep(HEAD + "[grid]\ns_up = [3.0, 0.5]\ns_down = [0.2, 0.8]\n", path="s.toml")
    spec = parse_sweep(HEAD + "[grid]\ns_up = [3.0, 1.0]\ns_down = [0.2, 0.8]\n", path="s.toml")
    assert spec.values["s_down"] == (0.2, 0.8)


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (("max_duration_s = 5.0", "max_duration_s = 1e12"), "max_duration_s: expected a duration"),
        (("low = 0.6\nhigh = 1.2", "low = 0.6\nhigh = 1000.0"), "[prior.arm.qdot_max].high"),
    ],
)
def test_issue_29_class_21_a_prior_file_is_checked_by_replays_rules(
    tmp_path: Path, edit: tuple[str, str], needle: str
) -> None:
    """Issue 29 class 21: the prior file's time-out and the WMRA joint-rate prior are held to
    replay's ranges when read."""
    with pytest.raises(SweepError) as info:
        load_sensitivity(_priors(tmp_path, edit))
    assert needle in str(info.value)


def test_issue_29_class_16_a_tasks_study_name_is_a_bundled_study_never_a_local_path(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 29 class 16: a worker resolves a task's study name among the bundled studies only:
    a FIFO of that name in the worker's folder is neither opened nor waited on."""
    from preshape.sweeps.closed_loop import task_study

    monkeypatch.chdir(tmp_path)
    os.mkfifo(tmp_path / "smoke")
    os.mkfifo(tmp_path / "nosuchstudy")
    study, _ = task_study("smoke")
    assert study.path.parent.name == "studies"
    with pytest.raises(SweepError, match="'nosuchstudy' is not a bundled study"):
        task_study("nosuchstudy")
