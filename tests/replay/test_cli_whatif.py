"""``preshape replay TRIAL --mode closed-loop``: a synthetic trial's operator re-simulated against
a changed system, and ``--assist-toggle`` for recordings without a toggle (issue 13)."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from preshape.cli import main
from preshape.io import seal
from preshape.replay import ReplayError
from preshape.replay.cli_whatif import parse_toggle

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def synth(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A one-subject synthetic study: logs, tables and the study's own model."""
    root = tmp_path_factory.mktemp("whatif")
    text = (REPO / "datasets" / "studies" / "smoke.toml").read_text(encoding="utf-8")
    text = re.sub(r"(?m)^subjects = \d+", "subjects = 1", text)
    text = re.sub(r'(?m)^name = "smoke"', 'name = "whatif"', text)
    study = root / "whatif.toml"
    study.write_text(text, encoding="utf-8")
    raw, tables = root / "raw", root / "tables"
    assert main(["synth", "--study", str(study), "--out", str(raw)]) == 0
    assert main(["ingest", str(raw), "--out", str(tables), "--study", "whatif"]) == 0
    trials = pq.read_table(tables / "trials.parquet").to_pandas()
    return {"root": root, "study": study, "tables": tables, "model": raw / "hmm.json",
            "trials": trials}  # fmt: skip


def _trial(synth: dict[str, Any], mode: str) -> Any:
    t = synth["trials"]
    rows = t[(t["phase"] == "compare") & (t["mode"] == mode) & t["completed"]]
    return rows.sort_values("trial_id").iloc[0]


def _closed_loop(synth: dict[str, Any], trial_id: str, out: Path, *extra: str) -> int:
    argv = ["replay", trial_id, "--tables", str(synth["tables"]), "--model", str(synth["model"])]
    argv += ["--out", str(out), "--mode", "closed-loop", "--study", str(synth["study"])]
    return main([*argv, *extra])


def test_closed_loop_without_changes_reproduces_the_logged_completion(
    synth: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    row = _trial(synth, "assisted")
    assert _closed_loop(synth, row["trial_id"], tmp_path / "same") == 0
    out = capsys.readouterr().out
    assert f"completion (logged):      completed in {row['duration_s']:.2f} s" in out
    assert (
        f"completion (closed loop): completed in {row['duration_s']:.2f} s (the same time)" in out
    )
    run = pq.read_table(tmp_path / "same" / "trials.parquet").to_pylist()[0]
    assert run["replay_mode"] == "closed-loop"
    assert run["duration_s"] == pytest.approx(row["duration_s"], abs=1e-9)


def test_closed_loop_with_changed_scaling_prints_both_times_and_draws_both(
    synth: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    row = _trial(synth, "assisted")
    out_dir = tmp_path / "changed"
    assert _closed_loop(synth, row["trial_id"], out_dir, "--s-up", "1", "--s-down", "1") == 0
    out = capsys.readouterr().out
    assert "with s_up = 1 (paper 3), s_down = 1 (paper 0.2)" in out
    logged = re.search(r"completion \(logged\): +completed in ([0-9.]+) s", out)
    new = re.search(
        r"completion \(closed loop\): +(?:completed|not completed \(time-out\)) in ([0-9.]+) s", out
    )
    assert logged
    assert new
    assert float(logged.group(1)) == pytest.approx(row["duration_s"], abs=0.01)
    run = pq.read_table(out_dir / "trials.parquet").to_pylist()[0]
    assert float(new.group(1)) == pytest.approx(run["duration_s"], abs=0.01)
    # without the scaling the re-simulated operator moves the arm otherwise than the logged
    # one (its time may still land on the same frame by chance, as in this trial's draw)
    q_new = pq.read_table(out_dir / "frames.parquet", columns=["q_0"]).column("q_0").to_numpy()
    only = [("trial_id", "==", row["trial_id"])]
    logged = pq.read_table(synth["tables"] / "frames.parquet", columns=["q_0"], filters=only)
    q_old = logged.column("q_0").to_numpy()
    n = min(len(q_new), len(q_old))
    assert np.abs(q_new[:n] - q_old[:n]).max() > 1e-3
    meta = json.loads((out_dir / "run.json").read_text())
    assert meta["changes"] == "s_up = 1 (paper 3), s_down = 1 (paper 0.2)"
    png = out_dir / f"{row['trial_id']}.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_closed_loop_on_a_recording_of_a_person_says_why_not(
    synth: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    tables = tmp_path / "human"
    tables.mkdir()
    for f in synth["tables"].glob("*.parquet"):
        t = pq.read_table(f)
        if f.name == "trials.parquet":
            i = t.schema.get_field_index("seed")
            t = t.set_column(i, t.schema.field(i), pa.nulls(t.num_rows, t.schema.field(i).type))
        pq.write_table(t, tables / f.name)
    seal(tables, "ingest-tables")  # complete tables, as an ingest of such a recording leaves
    row = _trial(synth, "assisted")
    argv = ["replay", row["trial_id"], "--tables", str(tables), "--model", str(synth["model"])]
    assert main([*argv, "--out", str(tmp_path / "o"), "--mode", "closed-loop"]) == 2
    err = capsys.readouterr().err
    assert "is a recording of a person" in err
    assert "only the open-loop replay is possible" in err


def test_closed_loop_refuses_a_study_that_does_not_describe_the_trial(
    synth: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    other = tmp_path / "other.toml"
    text = synth["study"].read_text(encoding="utf-8")
    other.write_text(re.sub(r"(?m)^near_deg = .*$", "near_deg = [14.0, 22.0]", text))
    text2 = re.sub(r"(?m)^random_deg = .*$", "random_deg = [15.0, 39.0]", other.read_text())
    other.write_text(text2, encoding="utf-8")
    row = _trial(synth, "assisted")
    argv = ["replay", row["trial_id"], "--tables", str(synth["tables"]), "--model"]
    argv += [str(synth["model"]), "--out", str(tmp_path / "o"), "--mode", "closed-loop"]
    assert main([*argv, "--study", str(other)]) == 2
    assert "start pose" in capsys.readouterr().err


def test_assist_toggle_schedules() -> None:
    assert parse_toggle("on") == [(0.0, float("inf"))]
    assert parse_toggle("off") == []
    assert parse_toggle("1-2.5, 4-") == [(1.0, 2.5), (4.0, float("inf"))]
    for bad in ("2-1", "soon", "1-2,x"):
        with pytest.raises(ReplayError, match="--assist-toggle"):
            parse_toggle(bad)


def test_assist_toggle_replays_a_trial_assisted(
    synth: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    row = _trial(synth, "unassisted")
    argv = ["replay", row["trial_id"], "--tables", str(synth["tables"]), "--model"]
    argv += [str(synth["model"]), "--out", str(tmp_path / "t"), "--assist-toggle", "0.5-"]
    assert main(argv) == 0
    assert "assistance toggle set to '0.5-': scaling applied" in capsys.readouterr().out
    frames = pq.read_table(tmp_path / "t" / "frames.parquet").to_pandas()
    t, on = frames["t_s"].to_numpy(), frames["assist_enabled"].to_numpy(bool)
    np.testing.assert_array_equal(on, t >= 0.5)
    assert frames["assist_active"].any()  # the toggle makes the trial assisted
    assert json.loads((tmp_path / "t" / "run.json").read_text())["replay_mode"] == "counterfactual"


def test_out_mcap_relative_lands_in_the_output_folder_and_cannot_leave_it(
    synth: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    row = _trial(synth, "assisted")
    argv = ["replay", row["trial_id"], "--tables", str(synth["tables"]), "--model"]
    argv += [str(synth["model"]), "--out", str(tmp_path / "run")]
    assert main([*argv, "--out-mcap", "trial.mcap"]) == 0
    assert (tmp_path / "run" / "trial.mcap").read_bytes()[:8] == b"\x89MCAP0\r\n"
    assert "trial.mcap" in capsys.readouterr().out
    assert main([*argv, "--out-mcap", "../escape.mcap"]) == 2
    assert "must stay inside --out" in capsys.readouterr().err
    assert not (tmp_path / "escape.mcap").exists()


def _layout(synth: dict[str, Any], root: Path) -> None:
    """make's layout for study ``whatif`` under ``root``: data/tables/whatif and its model."""
    import shutil

    shutil.copytree(synth["tables"], root / "data" / "tables" / "whatif")
    (root / "data" / "models" / "whatif").mkdir(parents=True)
    shutil.copy(synth["model"], root / "data" / "models" / "whatif" / "hmm.json")


def test_what_if_folders_default_to_the_make_layout(
    synth: dict[str, Any],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Issue 28 item 4: ``--tables``, ``--model`` and ``--out`` default to make's layout of the
    study (``--study``): the what-if lands in reports/<study>/whatif/<trial>_<changes>."""
    _layout(synth, tmp_path)
    monkeypatch.chdir(tmp_path)
    tid = _trial(synth, "assisted")["trial_id"]
    argv = ["replay", tid, "--mode", "closed-loop", "--study", str(synth["study"])]
    assert main([*argv, "--s-up", "5"]) == 0
    run = tmp_path / "reports" / "whatif" / "whatif" / f"{tid}_s_up-5"
    meta = json.loads((run / "run.json").read_text())
    assert meta["tables"] == "../../../../data/tables/whatif"
    assert meta["overrides"] == {"s_up": 5.0}
    assert main([*argv, "--window", "50"]) == 0  # another what-if does not replace the first
    assert (tmp_path / "reports" / "whatif" / "whatif" / f"{tid}_window-50" / "run.json").is_file()
    assert run.is_dir()
    capsys.readouterr()
    assert main(["replay", "--all", "--study", str(synth["study"])]) == 2
    assert "--all needs --out" in capsys.readouterr().err
    assert main(["replay", tid, "--study", "nosuch"]) == 2
    err = capsys.readouterr().err
    assert "--tables not given and its default data/tables/nosuch" in err
    assert not (tmp_path / "reports" / "nosuch").exists()


def test_the_replay_help_names_the_defaults() -> None:
    """Issue 28 item 4: --help says where --tables, --model and --out default to."""
    from preshape.cli import build_parser

    parser = build_parser(["replay"])
    sub = {a.dest: a for a in parser._actions}["command"].choices["replay"]  # type: ignore[union-attr]
    text = " ".join(sub.format_help().split())
    assert "default: make's data/tables/<study>" in text
    assert "default: make's data/models/<study>/hmm.json" in text
    assert "reports/<study>/whatif/<trial>" in text


def test_assist_toggle_is_recorded_in_run_json_and_the_mcap_metadata(
    synth: dict[str, Any], tmp_path: Path
) -> None:
    """Issue 28 item 4: a replay with its toggle set says so in run.json and in the MCAP's
    metadata (a replay without one has neither key: its outputs are unchanged)."""
    from mcap.reader import make_reader

    row = _trial(synth, "unassisted")
    argv = ["replay", row["trial_id"], "--tables", str(synth["tables"]), "--model"]
    argv += [str(synth["model"]), "--out-mcap", "t.mcap"]
    assert main([*argv, "--out", str(tmp_path / "t"), "--assist-toggle", "0.5-"]) == 0
    assert main([*argv, "--out", str(tmp_path / "plain")]) == 0
    for name, toggle in (("t", "0.5-"), ("plain", None)):
        assert json.loads((tmp_path / name / "run.json").read_text()).get("assist_toggle") == toggle
        with (tmp_path / name / "t.mcap").open("rb") as fh:
            meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
        assert meta["replay"].get("assist_toggle") == toggle
    layout = json.loads((tmp_path / "t" / "foxglove_layout.json").read_text(encoding="utf-8"))
    errors = layout["configById"]["Plot!errors"]["paths"]  # issue 28 item 10: the trial's names
    names = pq.read_table(synth["tables"] / "configurations.parquet").column("name").to_pylist()
    assert [p["label"] for p in errors] == sorted(set(names), key=names.index)


def test_closed_loop_refuses_what_it_would_not_use(
    synth: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A closed loop writes no MCAP and cannot set a simulated operator's toggle: both are
    refused (exit 2) rather than dropped silently."""
    tid = _trial(synth, "assisted")["trial_id"]
    assert _closed_loop(synth, tid, tmp_path / "a", "--out-mcap", "x.mcap") == 2
    assert "--out-mcap is written by open-loop replays" in capsys.readouterr().err
    assert _closed_loop(synth, tid, tmp_path / "b", "--assist-toggle", "on") == 2
    assert "toggles the assistance itself" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()
    assert not (tmp_path / "b").exists()


def test_the_what_if_figure_shows_both_runs_on_every_panel_with_room_for_its_title(
    synth: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 28 item 4: every one of the seven panels draws the re-simulated run, the legends
    sit right of the panels (not over the completion lines at the trial's end), and the
    two-line title, which names the changes, lies inside the figure."""
    import matplotlib.pyplot as plt

    figures: list[Any] = []
    close = plt.close
    monkeypatch.setattr(plt, "close", figures.append)  # keep the figure to look at
    tid = _trial(synth, "assisted")["trial_id"]
    assert _closed_loop(synth, tid, tmp_path / "fig", "--s-up", "5") == 0
    (fig,) = figures
    axes = fig.get_axes()
    assert len(axes) == 7
    for ax in axes:
        labels = [a.get_label() for a in [*ax.lines, *ax.collections]]
        assert any("re-simulated" in str(label) for label in labels), ax.get_ylabel()
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    for ax in axes:
        legend = ax.get_legend()
        if legend is not None:
            assert legend.get_window_extent(renderer).x0 >= ax.get_window_extent(renderer).x1
    title = fig._suptitle
    assert "changed: s_up = 5 (paper 3)" in title.get_text()
    box, top_axes = title.get_window_extent(renderer), axes[0].get_window_extent(renderer)
    assert box.y1 <= fig.bbox.y1
    assert box.y0 >= top_axes.y1
    close(fig)
