"""The report of what a lab's own logs allow: the master's statistics, the open-loop replay's
intention over time, and what each result the logs cannot give needs.

``preshape analyze`` and ``preshape report`` come here when the study's analysis cannot run
(:func:`analysis.coverage.full_analysis_possible`): a master-only recording, trials without
labels, no comparison phase. Nothing is invented: the master's statistics come from the ingest
tables (its angular speed from the replay's ``omega_i`` when there is a replay, else from the
logged stylus quaternions), the intention from the replay's frames; ``completed`` is a
trial's only where it has a task (a target), else "no task".

Written: ``stats.json`` (``kind = "partial"``, with ``coverage``), ``tables/master.csv``,
``tables/intention.csv``, the figures (the intention over time per trial, the distribution of
the master's angular speed) and ``report.md`` / ``report.html``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from preshape.analysis.coverage import (
    HOW_MODEL,
    Result,
    full_analysis_possible,
    tables_holdings,
    what_can_be_computed,
)
from preshape.analysis.document import Banner, Block, Cell, Code, Heading, Paragraph, Table
from preshape.analysis.errors import AnalysisError
from preshape.analysis.manifest import MANIFEST, FigureInfo, read_manifest
from preshape.io import atomic_write_json, atomic_write_text, contained, relative_to, safe_component

__all__ = [
    "analyze_partial",
    "coverage_of",
    "draw_partial_figures",
    "is_partial",
    "partial_blocks",
    "write_partial_report",
]

#: the trials whose intention figure is drawn, at most (the others are in intention.csv)
MAX_TRIAL_FIGURES = 12
#: the kind of stats.json written here
KIND = "partial"


def _replay_run(replay_dir: Path | None) -> dict[str, Any]:
    if replay_dir is None:
        return {}
    try:
        run = json.loads((replay_dir / "run.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise AnalysisError(f"{replay_dir / 'run.json'}: unreadable ({exc})") from None
    return run if isinstance(run, dict) else {}


def coverage_of(tables_dir: Path, replay_dir: Path | None) -> list[Result]:
    """What can be computed from the tables and the replay run (its model and scene)."""
    run = _replay_run(replay_dir)
    holdings = tables_holdings(
        tables_dir, model_given=bool(run.get("model_sha256")), scene_given=bool(run.get("scene"))
    )
    return what_can_be_computed(holdings)


def is_partial(tables_dir: Path, replay_dir: Path | None) -> bool:
    """Whether the study's analysis cannot run on these inputs (then: :func:`analyze_partial`)."""
    return replay_dir is None or not full_analysis_possible(coverage_of(tables_dir, replay_dir))


# ---- numbers ----------------------------------------------------------------------------------


def _speed_from_quaternions(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Angular speed (rad/s) between successive unit quaternions (rows x, y, z, w)."""
    if len(t) < 2:
        return np.zeros(0)
    dot = np.abs(np.sum(q[1:] * q[:-1], axis=1)).clip(0.0, 1.0)
    dt = np.diff(t)
    ok = dt > 0
    return (2.0 * np.arccos(dot[ok])) / dt[ok]


def _percentiles(x: np.ndarray) -> dict[str, float | None]:
    if len(x) == 0:
        return {"median": None, "p90": None, "p99": None, "max": None}
    p = np.percentile(x, [50, 90, 99, 100])
    return {k: float(v) for k, v in zip(("median", "p90", "p99", "max"), p, strict=True)}


def _master_row(
    info: dict[str, Any], tf: pd.DataFrame, speed: np.ndarray | None, source: str
) -> dict[str, Any]:
    """One trial's master statistics."""
    p = tf[["master_px", "master_py", "master_pz"]].to_numpy(float)
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1) if len(p) > 1 else np.zeros(0)
    flags = str(info.get("quality_flags") or "").split(",")
    clutch_known = "absent:clutch" not in flags
    pressed = tf["clutch"].fillna(False).to_numpy(bool) if clutch_known else np.zeros(0, bool)
    target = info.get("target")
    has_task = isinstance(target, str) and bool(target)
    completed = info.get("completed")
    deg = _percentiles(np.degrees(speed)) if speed is not None else _percentiles(np.zeros(0))
    return {
        "trial_id": info["trial_id"],
        "duration_s": float(info["duration_s"]),
        "n_frames": int(info["n_frames"]),
        "rate_hz": float(info["rate_hz"]),
        "path_length_m": float(np.nansum(steps)) if len(steps) else None,
        "angular_speed_source": source if speed is not None else None,
        **{f"angular_speed_{k}_deg_s": v for k, v in deg.items()},
        "clutch_logged": clutch_known,
        "clutch_share": float(pressed.mean()) if clutch_known and len(pressed) else None,
        "clutch_presses": int(np.sum(pressed[1:] & ~pressed[:-1]) + (pressed[:1].sum()))
        if clutch_known
        else None,
        # completion only where there is a task to complete (issue 28): never a bare "yes"
        "completed": (None if pd.isna(completed) else bool(completed)) if has_task else None,
        "task": target if has_task else None,
    }


def _read(path: Path, columns: list[str]) -> pd.DataFrame:
    try:
        return pq.read_table(path, columns=columns).to_pandas()
    except (OSError, ValueError) as exc:
        raise AnalysisError(f"{path}: unreadable ({exc})") from None


def _intention_row(tid: str, f: pd.DataFrame, names: Sequence[str]) -> dict[str, Any]:
    """One trial's intention over time in numbers: time spent per configuration (and
    undecided), when it was first decided, how often it switched."""
    k = f["intention"].to_numpy(int)
    t = f["t_s"].to_numpy(float)
    decided = k >= 0
    values = k[decided]
    row: dict[str, Any] = {
        "trial_id": tid,
        "n_frames": len(k),
        "undecided_share": float(np.mean(~decided)) if len(k) else None,
        "first_decided_s": float(t[np.argmax(decided)]) if decided.any() else None,
        "switches": int(np.sum(values[1:] != values[:-1])) if len(values) > 1 else 0,
    }
    for j, name in enumerate(names):
        row[f"share_{name}"] = float(np.mean(k == j)) if len(k) else None
    return row


def analyze_partial(
    tables_dir: Path, replay_dir: Path | None, out_dir: Path, *, model_path: Path | None = None
) -> dict[str, Any]:
    """What can be computed, computed: write ``stats.json`` (``kind = "partial"``) and the CSVs
    under ``out_dir``; return the stats.

    Raises:
        AnalysisError: a table or the replay run is unreadable.
    """
    from preshape.analysis.analyze import STATS_VERSION, json_ready, write_csv
    from preshape.analysis.provenance import provenance

    run = _replay_run(replay_dir)
    coverage = coverage_of(tables_dir, replay_dir)
    ok = {r.name for r in coverage if r.computable}
    trials = _read(tables_dir / "trials.parquet", [
        "trial_id", "study", "phase", "target", "duration_s", "n_frames", "rate_hz",
        "completed", "quality_flags", "seed",
    ]).sort_values("trial_id", kind="stable")  # fmt: skip
    cols = ["trial_id", "t_s", "master_px", "master_py", "master_pz", "clutch"]
    cols += [f"master_q{c}" for c in "xyzw"]
    frames = _read(tables_dir / "frames.parquet", cols)
    replay_frames: pd.DataFrame | None = None
    names: list[str] = []
    if replay_dir is not None and "replay" in ok:
        replay_frames = _read(
            replay_dir / "frames.parquet",
            ["trial_id", "t_s", "intention", "omega_i_x", "omega_i_y", "omega_i_z"],
        )
        names = _configuration_names(replay_dir, run)
    master, intention = [], []
    for info in trials.to_dict("records"):
        tid = str(info["trial_id"])
        tf = frames[frames["trial_id"] == tid]
        speed, source = None, ""
        if replay_frames is not None:
            rf = replay_frames[replay_frames["trial_id"] == tid]
            if len(rf):
                speed = np.linalg.norm(rf[["omega_i_x", "omega_i_y", "omega_i_z"]], axis=1)
                source = "replay omega_i (the master's angular velocity on the control clock)"
                intention.append(_intention_row(tid, rf, names))
        if speed is None and tf["master_qw"].notna().any():
            good = tf[tf["master_qw"].notna()]
            q = good[[f"master_q{c}" for c in "xyzw"]].to_numpy(float)
            speed = _speed_from_quaternions(good["t_s"].to_numpy(float), q)
            source = "the logged stylus quaternions"
        master.append(_master_row(info, tf, speed, source))
    studies = sorted(trials["study"].dropna().astype(str).unique())
    seeds = [int(s) for s in trials["seed"].dropna().unique()]
    phases = trials["phase"].fillna("unlabelled").astype(str).value_counts().sort_index()
    inputs = {"tables/trials.parquet": tables_dir / "trials.parquet",
              "tables/frames.parquet": tables_dir / "frames.parquet"}  # fmt: skip
    if replay_dir is not None:
        inputs |= {"replay/trials.parquet": replay_dir / "trials.parquet",
                   "replay/frames.parquet": replay_dir / "frames.parquet"}  # fmt: skip
    stats: dict[str, Any] = {
        "stats_version": STATS_VERSION,
        "kind": KIND,
        "study": {
            "name": studies[0] if len(studies) == 1 else ",".join(studies) or "unnamed",
            "synthetic": bool(seeds),
            "n_trials": len(trials),
            "trials_per_phase": {str(k): int(v) for k, v in phases.items()},
            "configurations": names,
            "scene": run.get("scene"),
            "tables": relative_to(tables_dir, out_dir),
            "replay": relative_to(replay_dir, out_dir) if replay_dir is not None else None,
            "replay_mode": run.get("replay_mode"),
            "model_file": relative_to(model_path, out_dir) if model_path is not None else None,
        },
        "coverage": [r.to_dict() for r in coverage],
        "master": {
            "definition": (
                "per trial: duration and frames of the ingest tables; angular speed |omega| of "
                "the stylus in deg/s (median, 90th and 99th percentile, maximum); path length "
                "of the stylus tip (m); clutch: share of frames pressed and presses, where the "
                "logs have the clutch; completed only where the trial has a task (a target)"
            ),
            "trials": master,
        },
        "intention": {
            "definition": (
                "per trial of the open-loop replay: share of control frames the windowed "
                "intention held each configuration (undecided: before the first window), "
                "first decided (s), switches between configurations"
            ),
            "trials": intention,
        },
        "provenance": provenance(inputs, run, seeds),
    }
    stats = json_ready(stats)
    tables_out = contained(out_dir, "tables")
    write_csv(pd.DataFrame(master), tables_out / "master.csv")
    write_csv(
        pd.DataFrame(intention, columns=_intention_columns(names)), tables_out / "intention.csv"
    )
    atomic_write_json(contained(out_dir, "stats.json"), stats)
    return stats


def _intention_columns(names: Sequence[str]) -> list[str]:
    base = ["trial_id", "n_frames", "undecided_share", "first_decided_s", "switches"]
    return base + [f"share_{n}" for n in names]


def _configuration_names(replay_dir: Path, run: dict[str, Any]) -> list[str]:
    """The configurations the replay's intention indexes: the scene it was given, else the
    model's state names."""
    scene = run.get("scene")
    if scene:
        try:
            from preshape.datasets import load_scene

            return list(load_scene(str(scene)).configurations.names)
        except Exception as exc:  # the replay loaded it: a scene gone since is named
            raise AnalysisError(f"{replay_dir / 'run.json'}: scene {scene!r} ({exc})") from None
    model = run.get("model_file")
    if isinstance(model, str):
        from preshape.model import GaussianHMM

        try:
            return list(GaussianHMM.load(replay_dir / model).names or ())
        except Exception as exc:
            raise AnalysisError(f"{replay_dir / model}: the replay's model ({exc})") from None
    return []


# ---- figures ----------------------------------------------------------------------------------


def draw_partial_figures(out_dir: Path, replay_dir: Path | None) -> list[FigureInfo]:
    """The figures of a partial report under ``out_dir/figures`` and its ``figures.json``: the
    intention over time of (at most :data:`MAX_TRIAL_FIGURES`) trials with the master's angular
    speed above it, and the distribution of the master's angular speed."""
    import matplotlib.pyplot as plt

    from preshape.analysis.style import figure_style, save_figure

    stats = json.loads((out_dir / "stats.json").read_text(encoding="utf-8"))
    fig_dir = contained(out_dir, "figures")
    fig_dir.mkdir(parents=True, exist_ok=True)
    infos: list[FigureInfo] = []
    names = list(stats["study"]["configurations"])
    with figure_style():
        if replay_dir is not None and stats["intention"]["trials"]:
            rf = _read(
                replay_dir / "frames.parquet",
                ["trial_id", "t_s", "intention", "omega_i_x", "omega_i_y", "omega_i_z"],
            )
            speeds = []
            for row in stats["intention"]["trials"][:MAX_TRIAL_FIGURES]:
                tid = row["trial_id"]
                f = rf[rf["trial_id"] == tid]
                t = f["t_s"].to_numpy(float)
                w = np.degrees(np.linalg.norm(f[["omega_i_x", "omega_i_y", "omega_i_z"]], axis=1))
                speeds.append(w)
                fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7.0, 4.2), sharex=True)
                ax1.plot(t, w, lw=0.7, color="#0072B2")
                ax1.set_ylabel("master |ω| (deg/s)")
                ax2.step(t, f["intention"].to_numpy(int), where="post", lw=1.0, color="#D55E00")
                ax2.set_yticks(range(-1, len(names)), ["undecided", *names])
                ax2.set_ylim(-1.5, len(names) - 0.5)
                ax2.set_ylabel("intention")
                ax2.set_xlabel("time since the trial's start (s)")
                fig.suptitle(f"{tid}: the model's intention over time (open-loop replay)")
                fig.tight_layout()
                stem = f"intention_{safe_component(tid)}"
                save_figure(fig, fig_dir / stem)
                infos.append(FigureInfo(
                    stem, f"Intention over time: {tid}",
                    "Top: the master's angular speed |ω_i| driving the arm in the replay. Bottom: "
                    "the windowed intention of the given model (undecided until the first window "
                    f"is full) against the scene's configurations ({', '.join(names)}).",
                    (f"{stem}.png", f"{stem}.pdf"), ("tables/intention.csv",),
                ))  # fmt: skip
            if speeds:
                fig, ax = plt.subplots(figsize=(6.0, 3.2))
                ax.hist(np.concatenate(speeds), bins=60, color="#0072B2")
                ax.set_xlabel("master angular speed |ω_i| (deg/s)")
                ax.set_ylabel("control frames")
                fig.tight_layout()
                save_figure(fig, fig_dir / "master_speed")
                infos.append(FigureInfo(
                    "master_speed", "The master's angular speed",
                    "Distribution of the master's angular speed over every control frame of the "
                    "replayed trials (percentiles per trial in tables/master.csv).",
                    ("master_speed.png", "master_speed.pdf"), ("tables/master.csv",),
                ))  # fmt: skip
    atomic_write_json(fig_dir / "figures.json", {"figures": [asdict(i) for i in infos]})
    return infos


# ---- the page ---------------------------------------------------------------------------------


def _num(x: object, digits: int = 1) -> str:
    return "—" if x is None else f"{float(x):.{digits}f}"  # type: ignore[arg-type]


def _completed(row: dict[str, Any]) -> str:
    if row.get("task") is None:
        return "no task"
    return {True: "yes", False: "no"}.get(row.get("completed"), "unknown")  # type: ignore[arg-type]


def partial_blocks(stats: dict[str, Any], figures: Sequence[FigureInfo]) -> list[Block]:
    """The page of a partial report: what could be computed, the master, the intention, the
    figures, and what each missing result needs."""
    from preshape.analysis.report import _figures  # the study report's section

    s = stats["study"]
    coverage = stats["coverage"]
    done = [c for c in coverage if c["computable"]]
    missing = [c for c in coverage if not c["computable"]]
    blocks: list[Block] = [
        Heading(1, f"preshape report: study {s['name']} (what these logs allow)")
    ]
    blocks.append(Banner(
        f"These logs allow {len(done)} of the report's {len(coverage)} results: "
        + (", ".join(c["title"] for c in done) or "none")
        + ". The others are listed below with what each needs."
    ))  # fmt: skip
    blocks.append(Heading(2, "What could and could not be computed", "coverage"))
    rows: list[list[Cell]] = [
        [c["title"], "computed" if c["computable"] else "not computed",
         "; ".join(c["needs"]) or "—"]
        for c in coverage
    ]  # fmt: skip
    blocks.append(Table(["result", "status", "what it needs"], rows))
    if any(c["name"] == "replay" for c in missing) and s.get("replay") is None:
        blocks.append(Paragraph([
            "A model is needed for the replay and the intention, and these logs have no "
            f"training trials to train one: {HOW_MODEL}. For example: ",
            Code("make analysis LOGS=<folder> TOPIC_MAP=<map> SCENE=tripod "
                 "MODEL=data/models/paper/hmm.json"),
            ".",
        ]))  # fmt: skip
    per_phase = ", ".join(f"{n} {p}" for p, n in s["trials_per_phase"].items())
    blocks.append(Heading(2, "The master", "master"))
    definition = stats["master"]["definition"]
    blocks.append(Paragraph(f"{s['n_trials']} trial(s) ({per_phase}). {definition}."))
    mrows = [
        [r["trial_id"], _num(r["duration_s"], 2), str(r["n_frames"]), _num(r["rate_hz"], 0),
         _num(r["angular_speed_median_deg_s"]), _num(r["angular_speed_p90_deg_s"]),
         _num(r["angular_speed_max_deg_s"]), _num(r["path_length_m"], 3),
         (f"{100 * r['clutch_share']:.0f} %, {r['clutch_presses']} presses"
          if r["clutch_logged"] and r["clutch_share"] is not None else "not in the logs"),
         _completed(r)]
        for r in stats["master"]["trials"]
    ]  # fmt: skip
    blocks.append(Table(
        ["trial", "duration (s)", "frames", "rate (Hz)", "median |ω| (deg/s)", "p90 |ω|",
         "max |ω|", "path (m)", "clutch", "completed"], mrows,
        note="|ω| from " + (next((r["angular_speed_source"] for r in stats["master"]["trials"]
                                  if r["angular_speed_source"]), None) or "nothing: no replay "
                            "and no logged stylus orientation") + ".",
    ))  # fmt: skip
    blocks.append(Heading(2, "The replay and the model's intention over time", "intention"))
    if s.get("replay") is None:
        blocks.append(
            Paragraph(
                "No replay: "
                + next(("; ".join(c["needs"]) for c in coverage if c["name"] == "replay"), "")
            )
        )
    else:
        blocks.append(Paragraph(
            f"Open-loop {s.get('replay_mode')} replay of the recorded master against the scene "
            f"{s.get('scene') or '(from the logs)'} with the model "
            f"{s.get('model_file') or stats['provenance'].get('model_sha256')}: the arm is "
            f"driven by the recording. {stats['intention']['definition']}."
        ))  # fmt: skip
        names = list(s["configurations"])
        irows = [
            [r["trial_id"], *[f"{100 * r[f'share_{n}']:.0f} %" for n in names],
             f"{100 * r['undecided_share']:.0f} %", _num(r["first_decided_s"], 2),
             str(r["switches"])]
            for r in stats["intention"]["trials"]
        ]  # fmt: skip
        blocks.append(Table(["trial", *names, "undecided", "first decided (s)", "switches"], irows))
    blocks += _figures(figures)
    return blocks


def write_partial_report(out_dir: Path) -> tuple[Path, Path]:
    """``report.md`` and ``report.html`` of a partial ``stats.json`` and its figures."""
    from preshape.analysis.document import to_html, to_markdown
    from preshape.analysis.report import _data_files

    stats = json.loads((out_dir / "stats.json").read_text(encoding="utf-8"))
    figures = read_manifest(out_dir) if (out_dir / MANIFEST).is_file() else []
    blocks = partial_blocks(stats, figures) + _data_files(out_dir) + _provenance(stats)
    md, page = contained(out_dir, "report.md"), contained(out_dir, "report.html")
    atomic_write_text(md, to_markdown(blocks))
    atomic_write_text(page, to_html(blocks, f"preshape report: {stats['study']['name']}", out_dir))
    return md, page


def _provenance(stats: dict[str, Any]) -> list[Block]:
    prov = stats["provenance"]
    git = prov["git"]
    rev = str(git.get("revision") or "unknown (not a git checkout)")
    s = stats["study"]
    rows: list[list[Cell]] = [
        ["study", str(s["name"])],
        ["code revision (git)", rev + (" (with uncommitted changes)" if git.get("dirty") else "")],
        ["model sha256", str(prov.get("model_sha256") or "—")],
        ["scene", str(s.get("scene") or "—")],
        ["tables", str(s["tables"])],
        ["replay run", str(s.get("replay") or "—")],
    ]
    rows += [[f"sha256 of {k}", str(v or "—")] for k, v in prov["inputs_sha256"].items()]
    return [Heading(2, "Provenance", "provenance"), Table(["item", "value"], rows)]
