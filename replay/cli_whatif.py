"""Single-trial "what if": a synthetic trial re-simulated closed loop, and a set assistance toggle.

``preshape replay TRIAL --mode closed-loop --s-up 5`` answers "how long would this trial have
taken with s_up = 5?". An open-loop replay cannot: it re-drives the arm with the logged stylus,
so the user never reacts to the changed assistance and the completion is the logged one. A
synthetic trial's log names its study (protocol and seed); the study rebuilds that trial's
simulated operator (``datasets.synth.prepare``: its subject, start pose and random streams
from ``SeedSequence(seed, spawn_key=(stream index,))``), which then runs against the changed
system. Before the changed run, the study is checked to reproduce the trial: same protocol
row and the logged start pose. A recording of a person has no operator to re-run, and the
command says so: only the open-loop replay is possible there.

``--assist-toggle on|off|T0-T1,T2-...`` sets the user's assistance toggle of a recording (the
Geomagic recording has none): always on, off, or on during the given intervals (seconds since
the trial start; ``T0-`` runs to the end). The trial is then replayed as assisted.

This module is part of the composition root with :mod:`replay.cli` (hence its ``cli_`` name):
it imports ``datasets`` lazily, inside the functions that re-simulate an operator.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from preshape.replay.errors import ReplayError, ReplayUsageError
from preshape.replay.types import ClosedLoopTrial, EngineConfig, TrialResult
from preshape.text import for_terminal

if TYPE_CHECKING:
    from preshape.datasets.study import Study
    from preshape.model import GaussianHMM
    from preshape.replay.tables_io import TableTrial

__all__ = [
    "HUMAN_RECORDING",
    "closed_loop_replay",
    "describe_changes",
    "figure_options",
    "parse_toggle",
    "trial_study",
    "with_assist_toggle",
]

#: why a recording of a person can only be replayed open loop
HUMAN_RECORDING = (
    "is a recording of a person, not a simulated operator: only the open-loop replay is "
    "possible (the logged stylus motion re-driven; use --mode counterfactual with the "
    "overrides). A closed loop needs a model of how this person would react to the changed "
    "assistance, and the log has none."
)

_INTERVAL = re.compile(r"^\s*([0-9]*\.?[0-9]+)\s*-\s*([0-9]*\.?[0-9]+)?\s*$")


# ---- the assistance toggle of a recording -----------------------------------------------------


def parse_toggle(spec: str) -> list[tuple[float, float]]:
    """``on`` / ``off`` / ``T0-T1,T2-T3,T4-`` as intervals (seconds; an open end is +inf).

    Raises:
        ReplayError: a malformed schedule (names the part).
    """
    text = spec.strip().lower()
    if text == "on":
        return [(0.0, float("inf"))]
    if text == "off":
        return []
    out = []
    for part in text.split(","):
        m = _INTERVAL.match(part)
        if not m:
            raise ReplayUsageError(
                f"--assist-toggle {spec!r}: {part!r} is not an interval T0-T1 in seconds "
                "(expected on, off, or e.g. 2-10,15-)"
            )
        t0 = float(m.group(1))
        t1 = float(m.group(2)) if m.group(2) is not None else float("inf")
        if not t1 > t0:
            raise ReplayUsageError(f"--assist-toggle {spec!r}: {part!r} ends before it starts")
        out.append((t0, t1))
    return out


def with_assist_toggle(tt: TableTrial, spec: str) -> TableTrial:
    """``tt`` with its toggle set by ``spec`` (at its control rate) and replayed as assisted."""
    intervals = parse_toggle(spec)
    n = tt.trial.n_frames
    t = np.arange(n, dtype=np.float64) / tt.rate_hz
    toggle = np.zeros(n, dtype=bool)
    for t0, t1 in intervals:
        toggle |= (t >= t0) & (t < t1)
    trial = dataclasses.replace(tt.trial, assist_enabled=toggle, assist_available=True)
    info = {**tt.info, "assist_toggle": spec}
    return dataclasses.replace(tt, trial=trial, info=info)


# ---- the study behind a synthetic trial -------------------------------------------------------


def trial_study(tt: TableTrial, study_ref: str | None = None) -> Study:
    """The study that generated ``tt`` (its protocol and seed).

    ``study_ref`` (``--study``, the user's) is a study name or file; by default the trial's own
    ``study`` column names a study of ``datasets/studies``, looked up there by name only (a
    name from the tables is never opened as a path). The study's seed is the trial's.

    Raises:
        ReplayError: a recording of a person, or no study can be found.
    """
    info = tt.info
    seed = info.get("seed")
    if seed is None or (isinstance(seed, float) and not np.isfinite(seed)):
        raise ReplayUsageError(f"trial {tt.trial.trial_id!r} {HUMAN_RECORDING}")
    ref = study_ref or info.get("study")
    if not ref:
        raise ReplayUsageError(
            f"trial {tt.trial.trial_id!r}: the tables name no study; pass --study FILE"
        )
    try:
        from preshape.datasets import load_study
    except ImportError as exc:  # the composition root's optional dependency
        raise ReplayUsageError(f"--mode closed-loop needs the datasets package ({exc})") from None
    try:
        study = load_study(str(ref), bundled=not study_ref)
    except Exception as exc:
        raise ReplayUsageError(
            f"trial {tt.trial.trial_id!r}: its study {ref!r} cannot be loaded ({exc}); pass "
            "--study FILE"
        ) from None
    return study.with_seed(int(seed))


def _check_reproduces(tt: TableTrial, study: Study, q0: np.ndarray, spec: Any) -> None:
    """Refuse a study that does not describe this trial (edited protocol, wrong file)."""
    info, tid = tt.info, tt.trial.trial_id
    for key, logged, mine in (
        ("phase", info.get("phase"), spec.phase),
        ("mode", info.get("mode"), spec.mode),
        ("target", info.get("target"), spec.target),
        ("change_to", info.get("change_to") or None, spec.change_to),
    ):
        if logged != mine:
            raise ReplayUsageError(
                f"trial {tid!r}: study {study.name!r} (seed {study.seed}) has {key} {mine!r}, "
                f"the log {logged!r}; it is not the study this trial was generated from "
                "(pass --study FILE)"
            )
    logged_q0 = np.asarray(tt.trial.q0, dtype=np.float64)
    if not np.allclose(logged_q0, q0, rtol=0.0, atol=1e-6):
        gap = float(np.max(np.abs(logged_q0 - q0)))
        raise ReplayUsageError(
            f"trial {tid!r}: study {study.name!r} gives a start pose {gap:.3g} rad from the "
            "logged one; the study file has changed since the log was made (pass --study with "
            "the file it was generated from)"
        )


# ---- closed loop ------------------------------------------------------------------------------


def _closed_loop(
    tt: TableTrial, study: Study, hmm: GaussianHMM, config: EngineConfig
) -> tuple[TrialResult, float]:
    """Re-simulate ``tt``'s operator against the system of ``config``; (result, tolerance)."""
    from preshape.datasets.synth import prepare
    from preshape.replay.executors import EngineFactory

    prep = prepare(study)
    spec = next((s for s in prep.specs if s.trial_id == tt.trial.trial_id), None)
    if spec is None:
        raise ReplayUsageError(
            f"trial {tt.trial.trial_id!r} is not in study {study.name!r} (seed {study.seed})"
        )
    _check_reproduces(tt, study, prep.q0[spec.trial_id], spec)
    trial = ClosedLoopTrial(
        trial_id=spec.trial_id,
        trial_index=spec.trial_index,
        seed=study.seed,
        q0=prep.q0[spec.trial_id],
        assist_available=spec.assist_available,
        max_duration_s=study.max_duration_s,
    )
    engine = EngineFactory.from_parts(hmm, prep.configurations, config)()
    result = engine.run_closed_loop([trial], prep.operators([trial]))[0]
    return result, float(study.tolerance_deg)


def _value(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def describe_changes(args: argparse.Namespace, overrides: dict[str, Any]) -> str:
    """The what-if's changes, each with the paper's value: ``s_up = 5 (paper 3), window = 50
    (paper 100)``; ``A_ii`` for ``--transmat-diag``, and a set assistance toggle."""
    base = EngineConfig()
    parts = [f"{k} = {_value(v)} (paper {_value(getattr(base, k))})" for k, v in overrides.items()]
    if getattr(args, "transmat_diag", None) is not None:
        parts.append(f"A_ii = {args.transmat_diag:g} (paper: the model's)")
    if getattr(args, "assist_toggle", None) is not None:
        parts.append(f"assistance toggle {args.assist_toggle}")
    return ", ".join(parts) or "no parameter changed"


def closed_loop_replay(
    args: argparse.Namespace,
    hmm: GaussianHMM,
    tt: TableTrial,
    config: EngineConfig,
    overrides: dict[str, Any],
    meta: dict[str, Any],
) -> int:
    """``preshape replay TRIAL --mode closed-loop``: re-simulate, compare, draw, print.

    The logged run is replayed open loop (fidelity: the logged stylus, unchanged parameters)
    and the trial's operator is re-simulated against the changed system; both are drawn
    (the re-simulation dashed) and both completion times printed.

    Raises:
        ReplayError: a recording of a person, or no study reproduces the trial.
    """
    from preshape.replay.executors import EngineFactory
    from preshape.replay.figure import trial_figure
    from preshape.replay.runs import write_run
    from preshape.replay.wmra import W0

    study = trial_study(tt, getattr(args, "study", None))
    base = dataclasses.replace(EngineConfig(), rate_hz=config.rate_hz)
    logged = EngineFactory.from_parts(hmm, tt.configurations, base)().run_open_loop(
        [tt.trial], "fidelity"
    )[0]
    new_config = dataclasses.replace(config, max_duration_s=study.max_duration_s)
    new, tolerance = _closed_loop(tt, study, hmm, new_config)
    changes = describe_changes(args, overrides)
    meta = {**meta, "replay_mode": "closed-loop", "study_seed": study.seed, "changes": changes}
    tid = tt.trial.trial_id

    def extra(tmp: Path, _rows: list[TrialResult]) -> None:
        from preshape.io import contained

        if new.status != "ok" or logged.status != "ok":
            return
        name = re.sub(r"[^A-Za-z0-9_.-]", "_", tid) or "_"
        trial_figure(
            logged,
            tt.configurations,
            tt.info,
            contained(tmp, f"{name}.png"),
            w0=W0,
            weighted=bool(getattr(args, "weighted_manipulability", False)),
            tolerance_deg=tolerance,
            wmra_table=config.wmra_table,
            compare=new,
            compare_label="re-simulated",
            title=f"{tid} — logged run (solid) and its operator re-simulated closed loop "
            f"(dashed)\nchanged: {changes}",
            mark="simulated subject",
        )

    write_run(args.out, [new], n_configurations=tt.configurations.n, meta=meta, extra=extra)
    done, logged_s = tt.info.get("completed"), tt.info.get("duration_s")
    state = "unknown" if done is None else ("completed" if done else "not completed")
    head = (
        f"{tid}: closed-loop re-simulation of {tt.info.get('mode')} {tt.info.get('phase')} "
        f"trial (task {str(tt.info.get('task')).replace('_to_', ' → ')}) with {changes}"
    )
    print(for_terminal(head))  # names from logs, made visible (issue 29)
    if new.status != "ok":
        print(for_terminal(f"  failed: {new.error}"))
        return 1
    print(f"  completion (logged):      {state} in {float(logged_s or 0.0):.2f} s")
    new_state = "completed" if new.completed else "not completed (time-out)"
    text = f"  completion (closed loop): {new_state} in {new.duration_s:.2f} s"
    if logged_s:
        diff = float(logged_s) - new.duration_s
        if abs(diff) < 0.5 / config.rate_hz:
            text += " (the same time)"
        else:
            text += f" ({abs(diff):.2f} s {'faster' if diff > 0 else 'slower'}, "
            text += f"{100 * abs(diff) / float(logged_s):.1f} % {'less' if diff > 0 else 'more'})"
    print(text)
    print(f"  wrote {args.out}")
    return 0


def figure_options(tt: TableTrial, args: argparse.Namespace) -> dict[str, Any]:
    """The trial figure's tolerance line, weighted manipulability and simulated mark."""
    opts: dict[str, Any] = {
        "weighted": bool(getattr(args, "weighted_manipulability", False)),
        "wmra_table": getattr(args, "wmra_table", None) or "2014",
    }
    seed = tt.info.get("seed")
    if seed is not None and not (isinstance(seed, float) and not np.isfinite(seed)):
        opts["mark"] = "simulated subject"
        with contextlib.suppress(ReplayError):
            opts["tolerance_deg"] = float(
                trial_study(tt, getattr(args, "study", None)).tolerance_deg
            )
    return opts
