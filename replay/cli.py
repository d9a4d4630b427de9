"""``preshape replay``: replay every trial, or one, of ingested tables against the WMRA.

    preshape replay --all --tables DIR --model FILE --out DIR [--executor ...] [--phase ...]
    preshape replay TRIAL_ID --tables DIR --model FILE --out DIR [--scene NAME]
                    [--out-mcap FILE] [--s-up X --s-down X --window N --transmat-diag X ...]

The default mode is fidelity (logged inputs, the model and the paper's parameters); any
parameter override switches to counterfactual (still open loop: the user could not react to
the changed assistance) and the outputs say so. One trial also gets a figure, a short summary
(frames to detection, completion, divergence from the log) and optionally an MCAP of the
replay that opens in Foxglove.

This module is a composition root: it may import ``datasets`` (scenes, the log writer) lazily.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from preshape.cli import check_inputs, input_path, positive_int, worker_count
from preshape.executors import EXECUTORS, executor_options
from preshape.io import (
    OutputPathError,
    atomic_path,
    check_output_dir,
    check_output_file,
    contained,
    file_output,
    require_complete,
    safe_component,
)
from preshape.replay.errors import ReplayError, ReplayUsageError
from preshape.replay.executors import EngineFactory
from preshape.replay.resample import MASTER_ESTIMATORS
from preshape.replay.types import DECODERS, MAX_SCALE, SCALING_MODES, EngineConfig, TrialResult
from preshape.text import for_terminal

if TYPE_CHECKING:
    from preshape.model import GaussianHMM, GraspConfigurations
    from preshape.replay.tables_io import TableTrial
    from preshape.replay.types import OpenLoopTrial

__all__ = ["DEFAULT_STUDY", "add_arguments", "detection_summary", "run"]

#: command-line overrides → EngineConfig fields (any of them makes the replay counterfactual)
_CONFIG_OVERRIDES = {
    "s_up": "s_up",
    "s_down": "s_down",
    "window": "window",
    "rule": "rule",
    "decoder": "decoder",
    "threshold": "filter_threshold",
    "scaling_mode": "scaling_mode",
    "wmra_table": "wmra_table",
}
#: the study whose make layout gives the default folders (the Makefile's STUDY)
DEFAULT_STUDY = "paper"
#: the kind of output a replay run folder is (``preshape.io`` manifest)
_RUN_KIND = "replay-run"
#: largest --s-up / --s-down accepted (the paper's s_up is 3)
_MAX_SCALE = MAX_SCALE
#: largest --window accepted (frames; the paper's is 100)
_MAX_WINDOW = 1_000_000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``preshape replay``."""
    parser.add_argument("trial_id", nargs="?", help="replay this one trial (else --all)")
    parser.add_argument("--all", action="store_true", help="replay every trial of the tables")
    parser.add_argument(
        "--tables",
        type=input_path,
        default=None,
        help="ingested tables folder (default: make's data/tables/<study>)",
    )
    parser.add_argument(
        "--model",
        type=input_path,
        default=None,
        help="the HMM (default: make's data/models/<study>/hmm.json)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="run folder to write (run.json, frames, figure); needed with --all; default for "
        "one trial reports/<study>/trials/<trial>, closed loop reports/<study>/whatif/<trial>",
    )
    parser.add_argument(
        "--executor",
        choices=EXECUTORS,
        default=None,
        help="where the trials run (default: sequential; dask with --scheduler)",
    )
    parser.add_argument("--workers", type=worker_count, default=None, help="worker processes")
    parser.add_argument("--scheduler", default=None, help="Dask scheduler address (tcp://…)")
    parser.add_argument(
        "--chunk-size", type=positive_int, default=32, help="trials per lockstep task"
    )
    parser.add_argument(
        "--phase", default=None, help="comma-separated phases to replay (train,test,compare)"
    )
    parser.add_argument(
        "--scene", default=None, help="scene (name or file) for trials without configurations"
    )
    parser.add_argument(
        "--out-mcap",
        type=Path,
        default=None,
        help="one trial: write an MCAP for Foxglove (a relative path is inside --out)",
    )
    parser.add_argument(
        "--master-estimator",
        choices=MASTER_ESTIMATORS,
        default=None,
        help="how the stylus orientation reaches the control clock (default: rts where the "
        "master stream is below the control rate or has gaps, else slerp)",
    )
    parser.add_argument(
        "--mode",
        choices=("fidelity", "counterfactual", "closed-loop"),
        default=None,
        help="default fidelity; any override below makes it counterfactual (open loop: the "
        "logged stylus); closed-loop re-simulates a synthetic trial's operator against the "
        "changed system",
    )
    # issue 13: the closed-loop "what if", the toggle of recordings without one, the figure
    parser.add_argument(
        "--study",
        default=None,
        help=f"the study (name or file; default {DEFAULT_STUDY}): names the default folders "
        "and, closed loop, the trial's study (default: the one the tables name)",
    )
    parser.add_argument(
        "--assist-toggle",
        default=None,
        metavar="on|off|T0-T1,...",
        help="set the assistance toggle (always on, off, or on in these intervals, seconds)",
    )
    parser.add_argument(
        "--weighted-manipulability",
        action="store_true",
        help="figure: also the weighted manipulability the damping law uses",
    )
    over = parser.add_argument_group("parameter overrides (counterfactual replay)")
    over.add_argument("--s-up", type=float, default=None, help="eq. 12 factor along ω_d")
    over.add_argument("--s-down", type=float, default=None, help="eq. 12 factor across ω_d")
    over.add_argument("--window", type=int, default=None, help="intention window W (frames)")
    over.add_argument("--rule", choices=("majority", "mean"), default=None)
    over.add_argument("--decoder", choices=DECODERS, default=None)
    over.add_argument("--threshold", type=float, default=None, help="filter decoder threshold")
    over.add_argument("--scaling-mode", choices=SCALING_MODES, default=None)
    over.add_argument("--wmra-table", choices=("2014", "2010"), default=None)
    over.add_argument(
        "--transmat-diag", type=float, default=None, help="A with this diagonal (eq. 6 form)"
    )


# ---- inputs ---------------------------------------------------------------------------------


def _load_model(path: Path, transmat_diag: float | None) -> GaussianHMM:
    from preshape.model import GaussianHMM, ModelError

    try:
        hmm = GaussianHMM.load(path)
        if transmat_diag is None:
            return hmm
        n = hmm.n_states
        if not 0.0 < transmat_diag < 1.0:
            raise ReplayUsageError(
                f"--transmat-diag: expected a value in (0, 1), got {transmat_diag}"
            )
        A = np.full((n, n), (1.0 - transmat_diag) / (n - 1))
        np.fill_diagonal(A, transmat_diag)
        # eq. 6 generalised: a on the diagonal, (1 - a)/(N - 1) elsewhere; emissions kept
        return hmm.replace(transmat=A, transmat_source="given")
    except ModelError as exc:
        text = str(exc)  # the model's errors name the file already: do not repeat it
        raise ReplayError(text if text.startswith(str(path)) else f"{path}: {text}") from None
    except RecursionError:  # JSON nested deeper than any model file
        raise ReplayError(f"{path}: not a model file (JSON nested too deeply)") from None


def _scene_configurations(scene: str | None) -> GraspConfigurations | None:
    if scene is None:
        return None
    try:
        from preshape.datasets import load_scene
    except ImportError as exc:  # the composition root's optional dependency
        raise ReplayUsageError(f"--scene needs the datasets package ({exc})") from None
    try:
        return load_scene(scene).configurations
    except Exception as exc:
        raise ReplayUsageError(f"--scene {scene}: {exc}") from None


def _check_names(hmm: GaussianHMM, conf: GraspConfigurations, where: str) -> None:
    names = tuple(getattr(hmm, "names", ()) or ())
    if names and names != tuple(conf.names):
        raise ReplayError(
            f"{where}: the model's states {list(names)} are not the trial's configurations "
            f"{list(conf.names)} (same names in the same order are needed)"
        )


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The EngineConfig fields the command line overrides, each checked where it enters.

    Raises:
        ReplayError: a value outside its range (the message gives the range).
    """
    out = {
        field: getattr(args, arg)
        for arg, field in _CONFIG_OVERRIDES.items()
        if getattr(args, arg) is not None
    }
    for name in ("s_up", "s_down"):
        value = out.get(name)
        if value is not None and not (math.isfinite(value) and 0.0 < value <= _MAX_SCALE):
            flag = "--" + name.replace("_", "-")
            raise ReplayUsageError(f"{flag}: expected a factor in (0, {_MAX_SCALE:g}], got {value}")
    s_up = out.get("s_up", EngineConfig.s_up)
    s_down = out.get("s_down", EngineConfig.s_down)
    if s_down > s_up:
        # eq. 12 scales up along the intended direction and down across it
        raise ReplayUsageError(
            f"--s-down {s_down} is above --s-up {s_up}: eq. 12 needs s_down <= s_up"
        )
    window = out.get("window")
    if window is not None and not 1 <= window <= _MAX_WINDOW:
        raise ReplayUsageError(f"--window: expected an integer in [1, {_MAX_WINDOW}], got {window}")
    threshold = out.get("filter_threshold")
    if threshold is not None and not (math.isfinite(threshold) and 0.0 < threshold <= 1.0):
        raise ReplayUsageError(f"--threshold: expected a probability in (0, 1], got {threshold}")
    return out


def _groups(
    trials: list[TableTrial],
) -> list[tuple[GraspConfigurations, float, list[TableTrial]]]:
    """Trials grouped by (configurations, rate): one engine per group, in first-seen order."""
    groups: dict[tuple[str, float], tuple[GraspConfigurations, float, list[TableTrial]]] = {}
    for tt in trials:
        key = (json.dumps(tt.configurations.to_dict(), sort_keys=True), tt.rate_hz)
        if key not in groups:
            groups[key] = (tt.configurations, tt.rate_hz, [])
        groups[key][2].append(tt)
    return list(groups.values())


# ---- single-trial summary -------------------------------------------------------------------


def detection_summary(
    intention: np.ndarray, truth: np.ndarray
) -> list[tuple[int, int, int | None, int | None]]:
    """Per segment of constant true target: (target index, start frame, first frame the
    intention equals it, first frame from which it stays equal to the segment's end); None
    when never (right-censored)."""
    out: list[tuple[int, int, int | None, int | None]] = []
    if len(truth) == 0:
        return out
    change = np.flatnonzero(truth[1:] != truth[:-1]) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(truth)]])
    for s, e in zip(starts, ends, strict=True):
        hit = intention[s:e] == truth[s]
        first = int(s + np.argmax(hit)) if hit.any() else None
        stable = None
        if hit.any() and hit[-1]:
            miss = np.flatnonzero(~hit)
            stable = int(s + (miss[-1] + 1 if miss.size else 0))
        out.append((int(truth[s]), int(s), first, stable))
    return out


def _print_summary(
    res: TrialResult, tt: TableTrial, out: Path, mcap: Path | None, rate_hz: float
) -> None:
    from preshape.replay.figure import target_index_over_time

    info = tt.info
    names = tt.configurations.names
    master_only = not bool(info.get("has_arm", True))
    if info.get("phase") is None:
        kind = "master-only recording" if master_only else "trial without protocol metadata"
        what = f"{res.replay_mode} replay of a {kind}"
    else:
        kind = f"{info.get('mode')} {info.get('phase')}"
        article = "an" if kind[:1] in "aeiou" else "a"
        task = info.get("task") or info.get("target")
        what = f"{res.replay_mode} replay of {article} {kind} trial (task {task})"
    rate_note = ""
    estimator = info.get("master_estimator", "slerp")
    if info.get("recorded_rate_hz") is not None:
        rate_note = (
            f", master resampled from {info['recorded_rate_hz']:g} Hz to {rate_hz:g} Hz "
            f"by {estimator}"
        )
    elif estimator != "slerp":
        rate_note = f", master orientation estimated by {estimator}"
    head = f"{res.trial_id}: {what}, {res.n_frames} frames = {res.duration_s:.2f} s{rate_note}"
    print(for_terminal(head))  # names from logs, made visible (issue 29)
    if res.status != "ok":
        print(for_terminal(f"  failed: {res.error}"))
        return
    truth = target_index_over_time(info, tt.configurations, res.frames["t_s"])
    if (truth < 0).all():
        shares = [float(np.mean(res.frames["intention"] == j)) for j in range(len(names))]
        spent = ", ".join(f"{n} {100 * v:.0f} %" for n, v in zip(names, shares, strict=True))
        print(for_terminal(f"  no true target in the log; windowed intention over time: {spent}"))
    for target, start, first, stable in detection_summary(res.frames["intention"], truth):
        if target < 0:
            continue
        name = for_terminal(names[target])
        if first is None:
            print(f"  detection of {name}: never (censored after {res.n_frames - start} frames)")
            continue
        text = f"  detection of {name}: {first - start} frames ({(first - start) / rate_hz:.3f} s)"
        if stable is not None:
            text += f", held from {stable - start} frames on"
        print(text + (f" after the change at frame {start}" if start else ""))
    if info.get("phase") is not None:
        done, logged_s = info.get("completed"), info.get("duration_s")
        state = "unknown" if done is None else ("completed" if done else "not completed")
        when = f" in {logged_s:.2f} s" if logged_s is not None else ""
        print(f"  completion (logged): {state}{when} (an open-loop replay has none of its own)")
    div = res.divergence
    if div:
        print(
            f"  divergence from the log: max |Δq| {div['max_q_divergence_rad']:.3g} rad, "
            f"max gripper gap {div['max_gripper_divergence_rad']:.3g} rad, "
            f"intention agreement {div['intention_agreement']:.3f}"
        )
    if info.get("assist_toggle") is not None:  # --assist-toggle (issue 13)
        share = 100.0 * float(np.mean(res.frames["assist_active"]))
        print(
            f"  assistance toggle set to {info['assist_toggle']!r}: scaling applied {share:.0f} %"
        )
    if mcap is not None:
        print(f"  wrote {out} and {mcap}; in Foxglove open {mcap.name}, then import the layout "
              f"{out / 'foxglove_layout.json'} (Layouts menu, Import from file)")  # fmt: skip
        return
    print(f"  wrote {out}")


def _master_figure(
    path: Path, raw: TableTrial, tt: TableTrial, rate_hz: float, estimation: dict[str, Any]
) -> None:
    """The master's angular speed (samples, slerp, filter, smoother) of a trial whose master
    stream was resampled or estimated, next to the trial figure."""
    from preshape.replay.figure import master_estimate_figure
    from preshape.replay.master_estimate import NoiseFit, compare_estimators

    rec = estimation["trials"].get(raw.trial.trial_id, {})
    noise = NoiseFit.from_dict(rec["noise"]) if "noise" in rec else None
    t_src, quat, estimates = compare_estimators(raw, rate_hz, noise)
    master_estimate_figure(
        t_src,
        quat,
        estimates,
        path,
        title=f"{raw.trial.trial_id}: master stylus recorded at {raw.rate_hz:g} Hz, "
        f"control clock {rate_hz:g} Hz",
        used=str(tt.info.get("master_estimator", "slerp")),
    )


# ---- MCAP of one replay -----------------------------------------------------------------------


def _write_mcap(
    path: Path, res: TrialResult, tt: TableTrial, hmm: GaussianHMM, config: EngineConfig
) -> None:
    """The replay as an MCAP for Foxglove: one tf tree, the URDF, the scene's markers and the
    figure's signals (``datasets.recording.foxglove``)."""
    try:
        from preshape.datasets.recording.foxglove import write_replay_mcap
    except ImportError as exc:
        raise ReplayUsageError(f"--out-mcap needs datasets.recording ({exc})") from None
    from preshape.replay.omni import MASTER_TO_WMRA

    f = res.frames
    t0 = int(tt.info.get("t_start_ns") or 0)
    t_ns = t0 + np.round(f["t_s"] * 1e9).astype(np.int64)
    meta = {
        "replay": {
            "trial_id": res.trial_id,
            "replay_mode": res.replay_mode,
            "model_sha256": hmm.sha256(),
            "config": json.dumps(config.to_dict(), sort_keys=True),
        }
    }
    if tt.info.get("assist_toggle") is not None:  # --assist-toggle: the input was changed
        meta["replay"]["assist_toggle"] = str(tt.info["assist_toggle"])
    try:
        with atomic_path(path, suffix=".mcap") as tmp:  # refuses a FIFO, a device, a user's file
            write_replay_mcap(
                tmp,
                f,
                t_ns,
                tt.configurations,
                wmra_table=config.wmra_table,
                rate_hz=config.rate_hz,
                master_to_wmra=np.array(MASTER_TO_WMRA),
                metadata=meta,
                attachments={"hmm.json": hmm.to_json().encode()},
            )
    except (ReplayError, OutputPathError):
        raise
    except Exception as exc:
        raise ReplayError(f"{path}: could not write the MCAP ({exc})") from exc


def _write_layout(run: Path, tt: TableTrial) -> None:
    """The Foxglove layout of the trial's MCAP, its plots naming the trial's configurations,
    in the run folder (``foxglove_layout.json``)."""
    try:
        from preshape.datasets.recording.foxglove import LAYOUT_NAME, write_foxglove_layout
    except ImportError as exc:
        raise ReplayError(f"--out-mcap needs datasets.recording ({exc})") from None
    write_foxglove_layout(contained(run, LAYOUT_NAME), tt.configurations.names)


def _inside(out: Path, mcap: Path) -> str | None:
    """``mcap`` relative to the run folder ``out`` when it is inside it (then it is written
    into the run before the run is swapped in, and listed in its manifest), else ``None``."""
    base, target = out.resolve(), mcap.resolve()
    return target.relative_to(base).as_posix() if base in target.parents else None


def _mcap_path(out: Path, mcap: Path) -> Path:
    """Where ``--out-mcap`` goes: a relative path inside the output folder (never outside it),
    an absolute path as given."""
    if mcap.is_absolute():
        return mcap
    base = out.resolve()
    target = (base / mcap).resolve()
    if target != base and base not in target.parents:
        raise ReplayUsageError(f"--out-mcap {mcap}: a relative path must stay inside --out {out}")
    return target


# ---- the command ------------------------------------------------------------------------------


def study_name(study: str | None) -> str:
    """The study that names make's folders: ``--study`` (a file by its stem) or the default."""
    ref = study or DEFAULT_STUDY
    return Path(ref).stem if ref.endswith(".toml") else ref


def whatif_name(trial_id: str, args: argparse.Namespace) -> str:
    """The default what-if folder's name: the trial and its changes (``S03-compare-002_s_up-5``),
    so what-ifs of one trial with different changes do not replace each other."""
    parts = [f"{k}-{v:g}" if isinstance(v, float) else f"{k}-{v}" for k, v in
             sorted(_overrides(args).items())]  # fmt: skip
    if args.transmat_diag is not None:
        parts.append(f"transmat_diag-{args.transmat_diag:g}")
    if args.assist_toggle is not None:
        parts.append(f"toggle-{args.assist_toggle}")
    name = "_".join([trial_id, *parts])
    return "".join(c if c.isalnum() or c in "._-" else "-" for c in name)


def _layout_defaults(args: argparse.Namespace) -> None:
    """``--tables``, ``--model`` and (one trial) ``--out`` from make's layout when not given:
    ``data/tables/<study>``, ``data/models/<study>/hmm.json``, ``reports/<study>/trials/<trial>``
    (closed loop: ``reports/<study>/whatif/<trial>_<changes>``).

    Raises:
        ReplayUsageError: a default input that does not exist, or ``--all`` without ``--out``.
    """
    study = study_name(args.study)
    for option, attr, path in (
        ("--tables", "tables", Path("data") / "tables" / study),
        ("--model", "model", Path("data") / "models" / study / "hmm.json"),
    ):
        if getattr(args, attr) is not None:
            continue
        if not path.exists():
            raise ReplayUsageError(
                f"{option} not given and its default {path} (make's layout for study "
                f"{study!r}) does not exist: give {option}, --study, or run make first"
            )
        setattr(args, attr, path)
    if args.out is None:
        if args.all:
            raise ReplayUsageError("--all needs --out (the run folder to write)")
        if args.mode == "closed-loop":
            args.out = Path("reports") / study / "whatif" / whatif_name(args.trial_id, args)
        else:
            args.out = Path("reports") / study / "trials" / safe_component(args.trial_id)


def _meta(
    args: argparse.Namespace,
    hmm: GaussianHMM,
    config: EngineConfig,
    mode: str,
    infos: list[dict[str, Any]],
) -> dict[str, Any]:
    from preshape.io import relative_to

    studies = sorted({str(i.get("study")) for i in infos if i.get("study")})
    return {
        "replay_mode": mode,
        "executor": executor_options(
            args.executor, args.workers, args.scheduler, error=ReplayError, prefix="--"
        ).name,
        "workers": args.workers,
        "chunk_size": args.chunk_size,
        "config": config.to_dict(),
        "overrides": {
            **_overrides(args),
            **({"transmat_diag": args.transmat_diag} if args.transmat_diag is not None else {}),
        },
        "model_sha256": hmm.sha256(),
        "model_file": relative_to(args.model, args.out),
        "tables": relative_to(args.tables, args.out),
        "phases": args.phase.split(",") if args.phase else None,
        "scene": args.scene,
        "study": studies[0] if len(studies) == 1 else studies,
        "trial_ids": [args.trial_id] if args.trial_id else None,
        # issue 28: a run with its toggle set says so (absent otherwise: bytes unchanged)
        **({"assist_toggle": args.assist_toggle} if args.assist_toggle is not None else {}),
    }


def _mode_after_estimation(args: argparse.Namespace, mode: str, changed_logged: bool) -> str:
    """The replay's mode once its master estimates are known: an estimate that changed the
    logged input of a trial with a logged arm makes the replay counterfactual.

    Raises:
        ReplayError: that, with ``--mode fidelity``.
    """
    if not changed_logged:
        return mode
    if args.mode == "fidelity":
        raise ReplayUsageError(
            f"--master-estimator {args.master_estimator} changes the logged master input of "
            "trials with a logged arm, which makes the replay counterfactual; drop --mode fidelity"
        )
    return "counterfactual"


def _replay(args: argparse.Namespace) -> int:

    from preshape.replay.figure import trial_figure
    from preshape.replay.master_estimate import estimate_trials
    from preshape.replay.runs import write_run
    from preshape.replay.tables_io import load_trials

    if bool(args.trial_id) == bool(args.all):
        raise ReplayUsageError("give either a TRIAL_ID or --all")
    _layout_defaults(args)
    # before the replay: a folder preshape did not make (or of another kind: an ingest's
    # tables) is refused, and so are tables a killed or unfinished ingest left
    check_output_dir(args.out, _RUN_KIND)
    if args.out_mcap is not None and not args.trial_id:
        raise ReplayUsageError("--out-mcap is for one trial (TRIAL_ID)")
    if args.out_mcap is not None:  # relative: inside --out (issue 13)
        args.out_mcap = _mcap_path(args.out, args.out_mcap)
        if _inside(args.out, args.out_mcap) is None:  # before the replay: a FIFO, a device,
            check_output_file(args.out_mcap)  # a user's file is refused, never written over
    check_inputs(args)  # after the outputs: a refused --out is named first
    if args.mode == "closed-loop" and not args.trial_id:
        raise ReplayUsageError("--mode closed-loop is for one trial (TRIAL_ID)")
    if args.mode == "closed-loop" and args.out_mcap is not None:
        raise ReplayUsageError(
            "--out-mcap is written by open-loop replays; drop --mode closed-loop"
        )
    if args.mode == "closed-loop" and args.assist_toggle is not None:
        raise ReplayUsageError(
            "--assist-toggle sets a recording's toggle; a re-simulated operator toggles the "
            "assistance itself (drop one of --assist-toggle, --mode closed-loop)"
        )
    overrides = _overrides(args)  # checked before anything is loaded
    hmm = _load_model(args.model, args.transmat_diag)
    counterfactual = bool(overrides) or args.transmat_diag is not None
    if args.mode == "fidelity" and counterfactual:
        raise ReplayUsageError(
            "parameter overrides make the replay counterfactual; drop --mode fidelity"
        )
    mode = "counterfactual" if counterfactual else (args.mode or "fidelity")
    if args.mode == "closed-loop":
        mode = "closed-loop"
    phases = [p.strip() for p in args.phase.split(",")] if args.phase else None
    try:  # never a killed or unfinished ingest's tables (their content: exit 1)
        require_complete(args.tables, "ingest-tables")
    except OutputPathError as exc:
        raise ReplayError(str(exc)) from None
    if args.all:
        return _replay_all(args, hmm, overrides, mode, phases)
    trials = load_trials(
        args.tables,
        [args.trial_id] if args.trial_id else None,
        phases=phases,
        configurations=_scene_configurations(args.scene),
    )
    if not trials:
        raise ReplayError(f"{args.tables}: no trials to replay (phases {phases})")
    control_rate = overrides.get("rate_hz", EngineConfig().rate_hz)
    loaded = trials
    trials, estimation, changed_logged = estimate_trials(
        loaded, control_rate, args.master_estimator
    )
    mode = _mode_after_estimation(args, mode, changed_logged)
    if args.assist_toggle is not None:  # issue 13: a recording replayed with the toggle set
        from preshape.replay.cli_whatif import with_assist_toggle

        if args.mode == "fidelity":
            raise ReplayUsageError("--assist-toggle changes the logged input; drop --mode fidelity")
        trials = [with_assist_toggle(tt, args.assist_toggle) for tt in trials]
        mode = "closed-loop" if args.mode == "closed-loop" else "counterfactual"
    groups = _groups(trials)
    n_conf = {conf.n for conf, _, _ in groups}
    if len(n_conf) != 1:
        raise ReplayError(
            f"{args.tables}: trials have different numbers of configurations {n_conf}"
        )
    base = EngineConfig()
    configs = []
    for conf, rate, members in groups:
        _check_names(hmm, conf, f"{args.model} vs trial {members[0].trial.trial_id!r}")
        configs.append(dataclasses.replace(base, **overrides, rate_hz=rate))
    meta = _meta(args, hmm, configs[0], mode, [tt.info for tt in trials])
    meta["master_estimator"] = estimation
    if len(configs) > 1:
        meta["configs"] = [c.to_dict() for c in configs]

    # one trial (--all is _replay_all)
    tt = trials[0]
    config = configs[0]
    if args.mode == "closed-loop":  # issue 13: re-simulate the trial's operator
        from preshape.replay.cli_whatif import closed_loop_replay

        return closed_loop_replay(args, hmm, tt, config, overrides, meta)
    res = EngineFactory.from_parts(hmm, tt.configurations, config)().run_open_loop(
        [tt.trial], mode
    )[0]

    def extra(tmp: Path, _rows: list[TrialResult]) -> None:
        if res.status == "ok":
            from preshape.replay.wmra import W0

            figure = contained(tmp, f"{safe_component(res.trial_id)}.png")
            from preshape.replay.cli_whatif import figure_options

            opts = figure_options(tt, args)
            trial_figure(res, tt.configurations, tt.info, figure, w0=W0, **opts)
            if tt.info.get("recorded_rate_hz") is not None or estimation["trials"]:
                master_png = figure.with_name(f"{figure.stem}_master.png")
                _master_figure(master_png, loaded[0], tt, config.rate_hz, estimation)

        inside = _inside(args.out, args.out_mcap) if args.out_mcap is not None else None
        if inside is not None and res.status == "ok":  # part of the run: swapped in with it
            _write_mcap(contained(tmp, inside), res, tt, hmm, config)
        if args.out_mcap is not None and res.status == "ok":  # the layout that opens it
            _write_layout(tmp, tt)

    write_run(args.out, [res], n_configurations=tt.configurations.n, meta=meta, extra=extra)
    mcap: Path | None = args.out_mcap
    if mcap is not None and _inside(args.out, mcap) is None and res.status == "ok":
        with file_output(mcap, "replay-mcap"):  # never over a file it did not write
            _write_mcap(mcap, res, tt, hmm, config)
    _print_summary(res, tt, args.out, args.out_mcap, config.rate_hz)
    return 0 if res.status == "ok" else 1


#: trials read from the tables at a time by ``replay --all`` (rounded up to whole chunks): the
#: replay holds a part of this size and the chunks in flight, whatever the study's size
_LOAD_TRIALS = 128


def _replay_all(
    args: argparse.Namespace,
    hmm: GaussianHMM,
    overrides: dict[str, Any],
    mode: str,
    phases: list[str] | None,
) -> int:
    """``replay --all``: every trial, read from the tables a part at a time.

    What the run is (its mode, engines, ``run.json``) is decided from the trials table and the
    configurations before any frames are read; the trials are then read, their master streams
    estimated, replayed and written :data:`_LOAD_TRIALS` at a time, one engine per
    (configurations, rate) group in the order the groups first appear, each group's trials in
    the table's order.
    """
    from tqdm import tqdm

    from preshape.replay.executors import iter_trial_batches
    from preshape.replay.master_estimate import estimate_trials
    from preshape.replay.runs import write_run
    from preshape.replay.tables_io import load_planned, plan_trials, replay_rate

    scene = _scene_configurations(args.scene)
    planned = plan_trials(args.tables, None, phases=phases, configurations=scene)
    if not planned:
        raise ReplayError(f"{args.tables}: no trials to replay (phases {phases})")
    control_rate = overrides.get("rate_hz", EngineConfig().rate_hz)
    infos = [p.info for p in planned]
    # estimate_trial's rule, known from the table: trials with a logged arm get slerp (their
    # logged input, unchanged) unless another estimator is asked for by name
    changes_logged = args.master_estimator not in (None, "slerp") and any(
        bool(i.get("has_arm", True)) for i in infos
    )
    mode = _mode_after_estimation(args, mode, changes_logged)
    if args.assist_toggle is not None:
        if args.mode == "fidelity":
            raise ReplayUsageError("--assist-toggle changes the logged input; drop --mode fidelity")
        mode = "counterfactual"
    groups: dict[tuple[str, float], tuple[GraspConfigurations, float, list[str]]] = {}
    for p in planned:
        rate = replay_rate(p.info, control_rate)
        key = (json.dumps(p.configurations.to_dict(), sort_keys=True), rate)
        groups.setdefault(key, (p.configurations, rate, []))[2].append(p.trial_id)
    n_conf = {conf.n for conf, _, _ in groups.values()}
    if len(n_conf) != 1:
        raise ReplayError(
            f"{args.tables}: trials have different numbers of configurations {n_conf}"
        )
    base = EngineConfig()
    configs = []
    for conf, rate, ids in groups.values():
        _check_names(hmm, conf, f"{args.model} vs trial {ids[0]!r}")
        configs.append(dataclasses.replace(base, **overrides, rate_hz=rate))
    meta = _meta(args, hmm, configs[0], mode, infos)
    if len(configs) > 1:
        meta["configs"] = [c.to_dict() for c in configs]
    # filled in as the parts are read; run.json is written after the last
    used: dict[str, int] = {}
    estimation: dict[str, Any] = {
        "requested": args.master_estimator or "auto", "used": {}, "trials": {},
    }  # fmt: skip
    meta["master_estimator"] = estimation
    chunk = max(1, int(args.chunk_size))  # a chunk size below 1 is refused by the executor
    load = -(-_LOAD_TRIALS // chunk) * chunk

    by_id = {p.trial_id: p for p in planned}

    def parts(ids: list[str]) -> Iterator[list[OpenLoopTrial]]:
        for k in range(0, len(ids), load):
            loaded = load_planned(args.tables, [by_id[t] for t in ids[k : k + load]])
            trials, record, changed = estimate_trials(loaded, control_rate, args.master_estimator)
            if changed and mode == "fidelity":  # the rule above is estimate_trial's
                raise ReplayError("a master estimate changed a logged input in a fidelity replay")
            for name, n in record["used"].items():
                used[name] = used.get(name, 0) + n
            estimation["used"] = dict(sorted(used.items()))
            estimation["trials"].update(record["trials"])
            if args.assist_toggle is not None:  # issue 13: the toggle set for every trial
                from preshape.replay.cli_whatif import with_assist_toggle

                trials = [with_assist_toggle(tt, args.assist_toggle) for tt in trials]
            yield [tt.trial for tt in trials]

    bar = tqdm(
        total=len(planned),
        desc="replay",
        unit="trial",
        file=sys.stderr,
        disable=bool(getattr(args, "quiet", False)),
    )

    def results() -> Iterator[TrialResult]:
        for (conf, _, ids), config in zip(groups.values(), configs, strict=True):
            yield from iter_trial_batches(
                EngineFactory.from_parts(hmm, conf, config),
                parts(ids),
                executor=args.executor,
                workers=args.workers,
                scheduler=args.scheduler,
                chunk_size=args.chunk_size,
                replay_mode=mode,
                progress=bar.update,
            )

    try:
        summary = write_run(args.out, results(), n_configurations=n_conf.pop(), meta=meta)
    finally:
        bar.close()
    print(f"replay ({mode}): {summary.line()} → {args.out}")
    return 0 if summary.n_ok > 0 else 1


def run(args: argparse.Namespace) -> int:
    """Run ``preshape replay``; an error is reported on one line: exit 2 for a usage error
    (:class:`ReplayUsageError`, an output folder refused), 1 for inputs the replay cannot use
    or a failed trial (``preshape.cli``'s rule)."""
    try:
        return _replay(args)
    except (ReplayUsageError, OutputPathError) as exc:
        print(f"preshape replay: {for_terminal(str(exc))}", file=sys.stderr)
        return 2
    except ReplayError as exc:
        print(f"preshape replay: {for_terminal(str(exc))}", file=sys.stderr)
        return 1
