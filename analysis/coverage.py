"""What can be computed from a study's tables, and what each result that cannot needs.

A lab's own logs may hold only the master (a stylus recording), or the master, the arm and the
scene but no trial labels. The pipeline does not stop at the first stage that finds nothing to
do: :func:`what_can_be_computed`, a pure function of what the tables hold (:class:`Holdings`:
which streams carry data, which phases, modes and targets the trials have) and of what was
given besides (a model, a scene), lists every result of the report with whether it can be
computed and, for each that cannot, what it needs, in words a user can act on. ``preshape
analyze`` and ``preshape report`` use it to write the report of what could be computed
(:mod:`analysis.partial`); make asks it whether a model can be trained
(``python -m preshape.analysis.coverage TABLES model``).
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "RESULTS",
    "Holdings",
    "Result",
    "full_analysis_possible",
    "holdings_of",
    "main",
    "what_can_be_computed",
]

#: the results of a report, in the order the report lists them: (name, what it is)
RESULTS = (
    ("master_statistics", "the master's statistics (duration, angular speed, clutch use)"),
    ("model", "an HMM trained on these logs"),
    ("replay", "the open-loop replay of the master against the scene, with a model"),
    ("intention", "the model's intention over time"),
    ("divergence", "the replay's divergence from the logged arm"),
    ("completion", "completion of each trial's task"),
    ("detection", "frames to detection of the true target"),
    ("savings", "time savings of the assistance (assisted against unassisted)"),
)

#: how to give what the tables lack (the guide: docs/own-logs.md)
HOW_MODEL = (
    "give one: make MODEL=<a model json> (preshape replay/analyze --model), e.g. a study's "
    "data/models/<study>/hmm.json"
)
HOW_SCENE = "give one: make SCENE=<scene name or file> (preshape replay --scene), e.g. tripod"
HOW_LABELS = (
    "label the trials: a sidecar <log>.toml, the file name <subject>-<phase>-<index>, or one "
    "trials.csv of trial windows (docs/own-logs.md)"
)


@dataclass(frozen=True)
class Holdings:
    """What a study's tables hold, as far as the results depend on it.

    Attributes:
        n_trials: trials in the tables.
        streams: streams with data in some trial: ``master_pose``, ``master_orientation``
            (the stylus quaternion, or the device joints replay turns into it), ``clutch``,
            ``arm`` (the logged joints), ``gripper`` (the logged gripper pose).
        phases: the trials' phases (train, test, compare; unlabelled trials add none).
        targeted_phases: the phases with a trial that names its target (its task).
        compare_modes: the modes of the comparison trials with a target.
        configurations: the tables carry the scene's grasp configurations.
        model_given: a model was given (``MODEL=`` / ``--model``), or the replay used one.
        scene_given: a scene was given (``SCENE=`` / ``--scene``), or the replay used one.
    """

    n_trials: int
    streams: frozenset[str] = frozenset()
    phases: frozenset[str] = frozenset()
    targeted_phases: frozenset[str] = frozenset()
    compare_modes: frozenset[str] = frozenset()
    configurations: bool = False
    model_given: bool = False
    scene_given: bool = False


@dataclass(frozen=True)
class Result:
    """One result of the report: whether it can be computed; if not, what it ``needs`` (each
    a missing stream, label or input, with how to give it)."""

    name: str
    title: str
    computable: bool
    needs: tuple[str, ...] = field(default=())

    def to_dict(self) -> dict[str, object]:
        """The JSON form (``stats.json``'s ``coverage``)."""
        return {"name": self.name, "title": self.title, "computable": self.computable,
                "needs": list(self.needs)}  # fmt: skip


def _needs(h: Holdings, name: str) -> list[str]:
    """What ``name`` lacks (empty: it can be computed)."""
    master = [] if "master_orientation" in h.streams else [
        "the master's orientation (a stylus pose with orientation, or the device joints)"
    ]  # fmt: skip
    scene = [] if h.configurations or h.scene_given else [f"a scene: {HOW_SCENE}"]
    if name == "master_statistics":
        return [] if {"master_pose", "master_orientation"} & h.streams else [
            "a master stream (the stylus pose or the device joints) in the topic map"
        ]  # fmt: skip
    if name == "model":
        out = [] if "train" in h.targeted_phases else [
            f"training-phase trials (phase = train) with a target each: {HOW_LABELS}"
        ]  # fmt: skip
        out += [] if h.configurations else [
            "the scene's grasp configurations in the logs (the scene stream)"
        ]  # fmt: skip
        return out + ([] if "gripper" in h.streams else ["the arm's gripper pose"])
    if name in ("replay", "intention"):
        model = [] if h.model_given or not _needs(h, "model") else [f"a model: {HOW_MODEL}"]
        return master + scene + model
    if name == "divergence":
        arm = [] if "arm" in h.streams else ["the logged arm (its joint states)"]
        return _needs(h, "replay") + arm
    if name == "completion":
        return [] if h.targeted_phases else [
            f"a task per trial (a target: the task it completes): {HOW_LABELS}"
        ]  # fmt: skip
    if name == "detection":
        out = [] if "test" in h.targeted_phases else [
            f"test-phase trials (phase = test) with a target: {HOW_LABELS}"
        ]  # fmt: skip
        return out + _needs(h, "replay") + _study_scene(h)
    if name == "savings":
        missing = sorted({"assisted", "unassisted"} - h.compare_modes)
        out = [] if not missing else [
            "comparison-phase trials (phase = compare) with a target and mode "
            f"{' and '.join(missing)}: {HOW_LABELS}"
        ]  # fmt: skip
        return out + _needs(h, "replay") + _study_scene(h)
    raise KeyError(name)


def _study_scene(h: Holdings) -> list[str]:
    """The study's analysis reads the configurations from the tables (SCENE= serves the
    replay, not the analysis of labelled trials)."""
    return [] if h.configurations else [
        "the scene's grasp configurations in the logs (the scene stream; SCENE= serves the "
        "replay only)"
    ]  # fmt: skip


def what_can_be_computed(holdings: Holdings) -> list[Result]:
    """Every result of :data:`RESULTS`, computable or with what it needs (pure)."""
    out = []
    for name, title in RESULTS:
        needs = tuple(dict.fromkeys(_needs(holdings, name)))
        out.append(Result(name, title, not needs, needs))
    return out


def full_analysis_possible(results: Sequence[Result]) -> bool:
    """Whether the study's analysis (savings and detection, :mod:`analysis.analyze`) can run:
    a replay and at least one of its two results (a study without comparison trials still has
    its detection results, one without test trials its savings); else the report says what
    could be computed (:mod:`analysis.partial`)."""
    ok = {r.name for r in results if r.computable}
    return "replay" in ok and bool({"savings", "detection"} & ok)


def holdings_of(
    trials: Iterable[dict[str, object]],
    streams: Iterable[str],
    *,
    configurations: bool,
    model_given: bool = False,
    scene_given: bool = False,
) -> Holdings:
    """:class:`Holdings` of trial records (``phase``, ``mode``, ``target``: None or NaN when
    not labelled) and the streams with data."""
    rows = list(trials)

    def text(v: object) -> str | None:
        return v if isinstance(v, str) and v else None

    phases = {p for r in rows if (p := text(r.get("phase")))}
    targeted = {p for r in rows if (p := text(r.get("phase"))) and text(r.get("target"))}
    modes = {
        m
        for r in rows
        if text(r.get("phase")) == "compare"
        and text(r.get("target"))
        and (m := text(r.get("mode")))
    }
    return Holdings(
        n_trials=len(rows),
        streams=frozenset(streams),
        phases=frozenset(phases),
        targeted_phases=frozenset(targeted),
        compare_modes=frozenset(modes),
        configurations=configurations,
        model_given=model_given,
        scene_given=scene_given,
    )


#: frames columns of the tables whose data says a stream is there (any non-null value)
STREAM_COLUMNS = {
    "master_pose": ("master_px",),
    "master_orientation": ("master_qw", "master_joint_0"),
    "arm": ("q_0",),
    "gripper": ("gripper_qw",),
}


def tables_holdings(
    tables_dir: Path, *, model_given: bool = False, scene_given: bool = False
) -> Holdings:
    """:class:`Holdings` of an ingest tables folder (reads the trials, the configurations and
    a few frame columns; the clutch counts where the logs had it: not flagged ``absent``).

    Raises:
        AnalysisError: a table is missing or unreadable.
    """
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from preshape.analysis.errors import AnalysisError

    try:
        trials = pq.read_table(
            tables_dir / "trials.parquet", columns=["phase", "mode", "target", "quality_flags"]
        ).to_pylist()
        n_conf = pq.read_metadata(tables_dir / "configurations.parquet").num_rows
        wanted = sorted({c for cols in STREAM_COLUMNS.values() for c in cols})
        frames = pq.read_table(tables_dir / "frames.parquet", columns=wanted)
    except (OSError, ValueError) as exc:  # pyarrow's ArrowInvalid is a ValueError
        raise AnalysisError(f"{tables_dir}: tables unreadable ({exc})") from None
    streams = {
        name
        for name, cols in STREAM_COLUMNS.items()
        if any(frames.num_rows and pc.count(frames[c]).as_py() > 0 for c in cols)
    }
    if frames.num_rows and any(
        "absent:clutch" not in str(r.get("quality_flags") or "").split(",") for r in trials
    ):
        streams.add("clutch")
    return holdings_of(
        trials, streams, configurations=n_conf > 0, model_given=model_given,
        scene_given=scene_given,
    )  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m preshape.analysis.coverage TABLES [RESULT]``: print what can be computed;
    with RESULT, exit 0 when it can, 3 when it cannot (make's question: can a model be
    trained?), 2 when the tables cannot be read."""
    from preshape.analysis.errors import AnalysisError

    args = list(sys.argv[1:] if argv is None else argv)
    if not 1 <= len(args) <= 2 or (len(args) == 2 and args[1] not in dict(RESULTS)):
        print(f"usage: python -m preshape.analysis.coverage TABLES [{'|'.join(dict(RESULTS))}]",
              file=sys.stderr)  # fmt: skip
        return 2
    try:
        results = what_can_be_computed(tables_holdings(Path(args[0])))
    except AnalysisError as exc:
        print(f"coverage: {exc}", file=sys.stderr)
        return 2
    chosen = [r for r in results if len(args) == 1 or r.name == args[1]]
    for r in chosen:
        print(
            f"{r.name}: " + ("can be computed" if r.computable else "needs " + "; ".join(r.needs))
        )
    return 0 if all(r.computable for r in chosen) else 3


if __name__ == "__main__":
    raise SystemExit(main())
