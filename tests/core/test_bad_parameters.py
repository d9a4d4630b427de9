"""Issue 12, bad parameters: every impossible value is refused where it enters, with the range
in the message, and no command prints a traceback."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest

from preshape.cli import main


def _replay(tmp_path: Path, *extra: str) -> list[str]:
    # inputs that exist: a missing one is refused before any option's value (issue 28)
    (tmp_path / "tables").mkdir(exist_ok=True)
    if not (tmp_path / "hmm.json").exists():
        (tmp_path / "hmm.json").write_text("{}", encoding="utf-8")
    return [
        "replay",
        "--all",
        "--tables",
        str(tmp_path / "tables"),
        "--model",
        str(tmp_path / "hmm.json"),
        "--out",
        str(tmp_path / "run"),
        *extra,
    ]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--s-up", "-1"], "--s-up: expected a factor in (0, 100], got -1.0"),
        (["--s-down", "0"], "--s-down: expected a factor in (0, 100], got 0.0"),
        (["--s-up", "nan"], "--s-up: expected a factor in (0, 100], got nan"),
        (["--s-down", "4", "--s-up", "0.1"], "--s-down 4.0 is above --s-up 0.1"),
        (["--s-down", "5"], "--s-down 5.0 is above --s-up 3.0"),
        (["--window", "0"], "--window: expected an integer in [1, 1000000], got 0"),
        (["--threshold", "1.5"], "--threshold: expected a probability in (0, 1], got 1.5"),
    ],
)
def test_impossible_replay_overrides_are_refused_with_their_range(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    assert main(_replay(tmp_path, *extra)) == 2
    err = capsys.readouterr().err
    assert message in err
    assert "Traceback" not in err
    assert not (tmp_path / "run").exists()


def test_a_model_json_nested_too_deep_is_a_clean_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "hmm.json").write_text("[" * 100_000 + "]" * 100_000)
    assert main(_replay(tmp_path)) == 1  # bad content in an input (issue 28's exit rule)
    err = capsys.readouterr().err
    assert "nested too deeply" in err
    assert "RecursionError" not in err


# ---- issue 29 class 21: one rule for --workers and --chunk-size, bounded worker pools ----------

_COMMANDS = {
    "synth": ["synth", "--study", "smoke", "--out", "o"],
    "ingest": ["ingest", "logs", "--out", "o"],
    "replay": ["replay", "--all", "--tables", "t", "--model", "m", "--out", "o"],
    "sweep": ["sweep", "s.toml"],
    "sensitivity": ["sensitivity", "p.toml"],
    "report": ["report", "--tables", "t", "--replay", "r", "--out", "o"],
}


@pytest.mark.parametrize("command", sorted(_COMMANDS))
@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("0", "argument --workers: expected an integer ≥ 1, got 0"),
        ("-1", "argument --workers: expected an integer ≥ 1, got -1"),
        ("two", "argument --workers: expected an integer ≥ 1, got 'two'"),
        ("100000", "argument --workers: 100000 worker processes is more than the"),
    ],
)
def test_issue_29_class_21_bad_workers_are_a_usage_error_in_every_command(
    command: str, value: str, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 21: ``--workers`` exited 1 or 2 by command and 100000 started a process
    per batch; now every command refuses a bad count the same way, as a usage error (exit 2),
    before reading anything."""
    with pytest.raises(SystemExit) as exc:
        main([*_COMMANDS[command], "--workers", value])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"preshape {command}: error: {message}" in err
    if value == "100000":
        assert "set PRESHAPE_MAX_WORKERS to allow more" in err


@pytest.mark.parametrize("command", ["synth", "replay"])
@pytest.mark.parametrize("value", ["0", "-1", "1.5"])
def test_issue_29_class_21_a_chunk_size_below_one_is_refused_alike(
    command: str, value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 21: ``--chunk-size 0`` was accepted (read as "the default") where -1 was
    refused; one rule now, a positive integer, for every command that has it."""
    with pytest.raises(SystemExit) as exc:
        main([*_COMMANDS[command], "--chunk-size", value])
    assert exc.value.code == 2
    assert "argument --chunk-size: expected an integer ≥ 1, got" in capsys.readouterr().err


def test_issue_29_class_21_workers_are_bounded_by_one_helper_raised_by_its_variable(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Issue 29 class 21: one helper bounds every executor's pool: at most the stated limit
    (``PRESHAPE_MAX_WORKERS`` raises it) and no larger than the work."""
    from preshape.dask_client import WORKERS_PER_CPU, bounded_workers, max_workers

    monkeypatch.delenv("PRESHAPE_MAX_WORKERS", raising=False)
    assert max_workers() == WORKERS_PER_CPU * (os.cpu_count() or 1)
    assert bounded_workers(3, 2, error=ValueError) == 2  # two tasks: two processes
    assert bounded_workers(None, 1, error=ValueError) == 1
    with pytest.raises(KeyError, match="--workers: 100000 worker processes is more than"):
        bounded_workers(100_000, 5, error=KeyError, name="--workers")
    monkeypatch.setenv("PRESHAPE_MAX_WORKERS", "200000")
    assert bounded_workers(100_000, error=ValueError) == 100_000
    monkeypatch.setenv("PRESHAPE_MAX_WORKERS", "lots")
    with pytest.raises(ValueError, match="PRESHAPE_MAX_WORKERS='lots': expected a whole number"):
        max_workers()


def test_issue_29_class_21_every_executor_refuses_100000_workers_before_starting_any(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """Issue 29 class 21: ingest, replay and the sweeps refuse 100000 workers through the same
    helper, before a pool or cluster is made (none is: the stand-ins below would record it)."""
    import importlib

    layer = importlib.import_module("preshape.executors")
    executors = importlib.import_module("preshape.replay.executors")
    # the module, not the function preshape.sweeps exports under the same name
    sweep_execute = importlib.import_module("preshape.sweeps.execute")
    from preshape.ingest.errors import IngestError
    from preshape.replay.errors import ReplayError
    from preshape.sweeps.errors import SweepError
    from preshape.sweeps.points import Point
    from preshape.sweeps.tasks import Task
    from tests.replay import kit

    started: list[str] = []
    monkeypatch.delenv("PRESHAPE_MAX_WORKERS", raising=False)
    monkeypatch.setattr(layer, "ProcessesExecutor", lambda *a: started.append("processes"))
    monkeypatch.setattr(layer, "dask_client", lambda *a, **kw: started.append("dask"))
    from preshape.ingest.run import ingest_paths
    from preshape.ingest.topicmap import load_topic_map

    with pytest.raises(IngestError, match="--workers: 100000 worker processes"):
        ingest_paths([tmp_path], tmp_path / "t", load_topic_map("default"), workers=100_000)
    with pytest.raises(IngestError, match="--workers: 100000 worker processes"):
        ingest_paths(
            [tmp_path], tmp_path / "t", load_topic_map("default"), executor="processes",
            workers=100_000,
        )  # fmt: skip
    conf = kit.configurations()
    factory = executors.EngineFactory.from_parts(kit.hmm(conf), conf)
    with pytest.raises(ReplayError, match="workers: 100000 worker processes"):
        executors.run_trials(
            factory,
            kit.closed_loop_trials(2),
            executor="processes",
            workers=100_000,
            operator_factory=kit.proportional_operator_factory,
        )
    with (
        pytest.raises(ReplayError, match="workers: 100000 worker processes"),
        layer.open_executor(layer.ExecutorOptions("processes", 100_000), error=ReplayError),
    ):
        pass
    task = Task(Point(0, {}, {}, "h"), (0,))
    fn: Any = lambda context, task: None  # noqa: E731  (never called)
    with pytest.raises(SweepError, match="workers: 100000 worker processes"):
        sweep_execute.execute([task], fn, {}, tmp_path, executor="dask", workers=100_000)
    assert started == []
