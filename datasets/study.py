"""Study protocols: who does which trials, in which phase and mode, from which kind of start.

A study file (TOML, ``datasets/studies/<name>.toml``) holds the counts of the paper's protocol
(§IV) as fields, the rates, the trial's time-out and completion rule, the start-pose ranges and
the study seed. :meth:`Study.trials` expands it into the ordered list of :class:`TrialSpec`.

Order and indices. Subjects ``S01, S02, ...`` in turn; per subject the phases train, test,
compare; within a phase the trials are shuffled by the subject's protocol stream
``SeedSequence(seed, spawn_key=(PROTOCOL_STREAM, subject_index))`` (as a lab would counterbalance).
``trial_index`` counts from 0 over the whole study (it is the spawn key of the trial's random
stream, DESIGN §6); ``trial_id = f"{subject}-{phase}-{index:03d}"`` with the index within the
subject's phase (docs/contracts.md). In a comparison trial with a change of intention, the trial
is asked midway for the next configuration of the study's list (cyclically); with the tripod this
is "the other part", as in the paper.

Pairs (DESIGN §8). With both modes in the comparison phase, its trials come in pairs: for each
configuration, change or not, and repetition, one unassisted and one assisted trial that share
the start pose and every operator random stream (common random numbers). Both members use the
random stream of the pair's unassisted trial (``stream_index``); each keeps its own place in
the shuffled order and its own ``trial_index``. ``pair_id = f"{subject}-pair-{k:02d}"`` with k
the pair's place in (configuration, change, repetition) order.

Start poses (``datasets.startposes``) do not depend on the trial's target: they are drawn about
a neutral orientation between the configurations, and a kind's acceptance ranges bound the
error to the target *and* to every other configuration (``start_poses.*_other_deg``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from preshape.datasets.errors import DatasetError
from preshape.datasets.scene import Scene, load_scene
from preshape.datasets.tomlfields import Fields, builtin_named, read_toml, resolve_named
from preshape.model import GraspConfigurations

__all__ = [
    "FORMATS",
    "LAYOUTS",
    "PROTOCOL_STREAM",
    "STUDIES_DIR",
    "Study",
    "TrialSpec",
    "load_study",
]

STUDIES_DIR = Path(__file__).resolve().parent / "studies"
#: first spawn-key element of a subject's protocol (trial order) stream
PROTOCOL_STREAM = 4_000_000_001
FORMATS = ("mcap", "bag", "ros2-sqlite", "ros2-mcap")
LAYOUTS = ("per-trial", "per-session")
#: One trial of a phase before shuffling: (mode, target, change_to or None, start kind).
_PhaseRow = tuple[str, str, str | None, str]


@dataclass(frozen=True)
class TrialSpec:
    """One trial of the protocol.

    Attributes:
        trial_id: ``f"{subject}-{phase}-{index:03d}"``.
        trial_index: position in the whole study (spawn key of the trial's random stream).
        subject: subject id, e.g. ``"S01"``.
        subject_index: 0-based subject number.
        phase: ``train`` | ``test`` | ``compare``.
        mode: ``unassisted`` | ``assisted``.
        target: configuration the trial starts toward.
        change_to: configuration asked for midway, or ``None``.
        start_kind: ``near`` | ``far`` | ``random``.
        pair_id: the comparison pair the trial belongs to, or ``None``.
        stream_index: the trial index whose random streams (start pose, parameters, events)
            the trial uses: its own, or for a pair member the pair's unassisted trial's.
    """

    trial_id: str
    trial_index: int
    subject: str
    subject_index: int
    phase: str
    mode: str
    target: str
    change_to: str | None
    start_kind: str
    pair_id: str | None = None
    stream_index: int = -1

    @property
    def streams(self) -> int:
        """The trial index keying this trial's random streams (``stream_index`` or its own)."""
        return self.stream_index if self.stream_index >= 0 else self.trial_index

    @property
    def task(self) -> str:
        """``target``, or ``f"{target}_to_{change_to}"`` for a change (docs/contracts.md)."""
        return self.target if self.change_to is None else f"{self.target}_to_{self.change_to}"

    @property
    def assist_available(self) -> bool:
        """Whether the online system may scale (only assisted comparison trials)."""
        return self.mode == "assisted"


@dataclass(frozen=True)
class Study:
    """A study protocol read from a TOML file (see the module docstring).

    Attributes mirror the file's fields; ranges are ``(low, high)`` in degrees.
    """

    name: str
    description: str
    seed: int
    scene_name: str
    n_subjects: int
    configurations: tuple[str, ...]
    control_hz: float
    tf_hz: float
    max_duration_s: float
    tolerance_deg: float
    dwell_s: float
    near_deg: tuple[float, float]
    far_deg: tuple[float, float]
    random_deg: tuple[float, float]
    near_other_deg: tuple[float, float]
    far_other_deg: tuple[float, float]
    random_other_deg: tuple[float, float]
    home_spread_deg: tuple[float, float]
    min_manipulability: float
    min_joint_margin_deg: float
    train_per_configuration: int
    test_per_configuration: int
    test_near: int
    test_far: int
    compare_per_mode_configuration: int
    compare_changes: int
    compare_modes: tuple[str, ...]
    compare_paired: bool
    key_initially_on: bool
    estimand: str
    change_fraction_removed: tuple[float, float]
    hmm_transmat: str
    hmm_ridge: float
    format: str
    layout: str
    path: Path
    raw: dict[str, Any] = field(repr=False, compare=False)

    @property
    def subjects(self) -> tuple[str, ...]:
        """Subject ids ``S01, S02, ...``."""
        return tuple(f"S{i + 1:02d}" for i in range(self.n_subjects))

    def scene(self) -> Scene:
        """The study's scene: a ``.toml`` path relative to the study file, else the name of a
        bundled scene of ``datasets/scenes`` (never a path of the working folder)."""
        if self.scene_name.endswith(".toml"):
            return load_scene(self.path.parent / self.scene_name)
        return load_scene(self.scene_name, bundled=True)

    def grasp_configurations(self) -> GraspConfigurations:
        """The HMM's states: the study's configurations of its scene, in the study's order."""
        scene = self.scene().configurations
        idx = [scene.index(name) for name in self.configurations]
        # Frames defined by the quaternions the log will carry, so a fidelity replay from the
        # log uses the very matrices the online system used (bit for bit).
        return GraspConfigurations.from_quaternions(
            tuple(self.configurations),
            scene.alignment_vectors[idx],
            np.asarray(scene.desired_quaternions)[idx],  # set by GraspConfigurations, never None
            scene.desired_positions_m[idx],
        )

    def with_seed(self, seed: int) -> Study:
        """The same protocol with another study seed."""
        if not 0 <= seed < 2**63:
            raise DatasetError(f"seed: expected 0 <= seed < 2**63, got {seed}")
        return replace(self, seed=int(seed))

    def range_deg(self, start_kind: str) -> tuple[float, float]:
        """Start-pose orientation-error range to the target of a start kind."""
        return {"near": self.near_deg, "far": self.far_deg, "random": self.random_deg}[start_kind]

    def other_range_deg(self, start_kind: str) -> tuple[float, float]:
        """Start-pose orientation-error range to every other configuration of a start kind."""
        return {
            "near": self.near_other_deg,
            "far": self.far_other_deg,
            "random": self.random_other_deg,
        }[start_kind]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (``study.json`` and the MCAP ``study`` metadata)."""
        return {
            "name": self.name,
            "description": self.description,
            "seed": self.seed,
            "scene": self.scene_name,
            "subjects": list(self.subjects),
            "configurations": list(self.configurations),
            "control_hz": self.control_hz,
            "tf_hz": self.tf_hz,
            "max_duration_s": self.max_duration_s,
            "tolerance_deg": self.tolerance_deg,
            "dwell_s": self.dwell_s,
            "near_deg": list(self.near_deg),
            "far_deg": list(self.far_deg),
            "random_deg": list(self.random_deg),
            "near_other_deg": list(self.near_other_deg),
            "far_other_deg": list(self.far_other_deg),
            "random_other_deg": list(self.random_other_deg),
            "home_spread_deg": list(self.home_spread_deg),
            "min_manipulability": self.min_manipulability,
            "min_joint_margin_deg": self.min_joint_margin_deg,
            "train_per_configuration": self.train_per_configuration,
            "test_per_configuration": self.test_per_configuration,
            "test_near": self.test_near,
            "test_far": self.test_far,
            "compare_per_mode_configuration": self.compare_per_mode_configuration,
            "compare_changes": self.compare_changes,
            "compare_modes": list(self.compare_modes),
            "compare_paired": self.compare_paired,
            "key_initially_on": self.key_initially_on,
            "estimand": self.estimand,
            "change_fraction_removed": list(self.change_fraction_removed),
            "hmm_transmat": self.hmm_transmat,
            "hmm_ridge": self.hmm_ridge,
            "format": self.format,
            "layout": self.layout,
        }

    def trials(self) -> list[TrialSpec]:
        """Every trial of the protocol, in study order (see the module docstring)."""
        specs: list[TrialSpec] = []
        configs = self.configurations
        for s, subject in enumerate(self.subjects):
            rng = np.random.default_rng(
                np.random.SeedSequence(self.seed, spawn_key=(PROTOCOL_STREAM, s))
            )
            train: list[_PhaseRow] = [
                ("unassisted", c, None, "random")
                for c in configs
                for _ in range(self.train_per_configuration)
            ]
            test: list[_PhaseRow] = [
                ("unassisted", c, None, kind)
                for c in configs
                for kind in ["near"] * self.test_near + ["far"] * self.test_far
            ]
            compare: list[_PhaseRow] = []
            for mode in self.compare_modes:
                for k, c in enumerate(configs):
                    other = configs[(k + 1) % len(configs)]
                    n = self.compare_per_mode_configuration
                    changes = [other] * self.compare_changes + [None] * (n - self.compare_changes)
                    compare += [(mode, c, ch, "random") for ch in changes]
            block = len(compare) // max(1, len(self.compare_modes))
            paired = self.compare_paired and len(self.compare_modes) == 2
            phases = [("train", train), ("test", test), ("compare", compare)]
            for phase, rows in phases:
                order = rng.permutation(len(rows))
                first = len(specs)
                for i, k in enumerate(order):
                    mode, target, change_to, kind = rows[int(k)]
                    pair = int(k) % block if phase == "compare" and paired else None
                    specs.append(
                        TrialSpec(
                            trial_id=f"{subject}-{phase}-{i:03d}",
                            trial_index=len(specs),
                            subject=subject,
                            subject_index=s,
                            phase=phase,
                            mode=mode,
                            target=target,
                            change_to=change_to,
                            start_kind=kind,
                            pair_id=None if pair is None else f"{subject}-pair-{pair:02d}",
                        )
                    )
                if phase == "compare" and paired:
                    # both members of a pair draw from the unassisted member's streams
                    owner = {
                        sp.pair_id: sp.trial_index
                        for sp in specs[first:]
                        if sp.mode == "unassisted"
                    }
                    specs[first:] = [
                        replace(sp, stream_index=owner[sp.pair_id]) for sp in specs[first:]
                    ]
        return specs


def _bool(fields: Fields, key: str, default: bool) -> bool:
    """A boolean field (``true`` / ``false``)."""
    v = fields.get(key, default, "true or false")
    if not isinstance(v, bool):
        raise DatasetError(f"{fields.where}.{key}: expected true or false, got {v!r}")
    return v


#: the largest count a study file may give for subjects or trials per cell
_MAX_COUNT = 100_000
#: trials a study may expand to (``PRESHAPE_MAX_STUDY_TRIALS``): 80 subjects of the paper's
#: protocol are ~5,100; a million is beyond one machine's day
MAX_STUDY_TRIALS = 1_000_000


def _check_study_size(study: Study, path: Path | str) -> None:
    """Refuse a study whose trial list would not fit before it is expanded (issue 12)."""
    raw = os.environ.get("PRESHAPE_MAX_STUDY_TRIALS", "")
    if raw and not raw.isdigit():
        raise DatasetError(f"PRESHAPE_MAX_STUDY_TRIALS={raw!r}: expected a whole number")
    limit = int(raw) if raw else MAX_STUDY_TRIALS
    per_conf = (
        study.train_per_configuration
        + study.test_per_configuration
        + len(study.compare_modes) * study.compare_per_mode_configuration
    )
    n_conf = len(study.scene().configurations.names)
    total = study.n_subjects * n_conf * per_conf
    if total > limit:
        raise DatasetError(
            f"{path}: {study.n_subjects} subjects x {n_conf} configurations x {per_conf} trials "
            f"= {total} trials, more than {limit} (set PRESHAPE_MAX_STUDY_TRIALS to allow more)"
        )


def load_study(name_or_path: str | Path, *, bundled: bool = False) -> Study:
    """Read and validate a study file.

    Args:
        name_or_path: a study name in ``datasets/studies`` (``"paper"``, ``"smoke"``) or a path
            (a regular file of at most 1 MiB: a FIFO or a device is refused unread).
        bundled: the name came from data (a log's or a report's ``study``), not from the
            user: look it up among the bundled studies only, never as a path.

    Returns:
        The study; its scene is checked to exist and to have the study's configurations.

    Raises:
        DatasetError: missing file, bad TOML, or a missing / malformed field (named).
    """
    if bundled:
        path = builtin_named(str(name_or_path), STUDIES_DIR, "study")
    else:
        path = resolve_named(name_or_path, STUDIES_DIR, "study")
    data = read_toml(path, "study")
    top = Fields(
        data,
        str(path),
        {
            "name",
            "description",
            "seed",
            "scene",
            "subjects",
            "configurations",
            "rates",
            "trial",
            "start_poses",
            "phases",
            "change",
            "hmm",
            "format",
            "assistance",
        },
    )
    seed = top.int("seed")
    if seed >= 2**63:
        raise DatasetError(f"{path}.seed: expected < 2**63, got {seed}")
    rates = top.sub("rates", {"control_hz", "tf_hz"})
    trial = top.sub("trial", {"max_duration_s", "tolerance_deg", "dwell_s", "estimand"})
    starts = top.sub(
        "start_poses",
        {
            "near_deg",
            "far_deg",
            "random_deg",
            "near_other_deg",
            "far_other_deg",
            "random_other_deg",
            "home_spread_deg",
            "min_manipulability",
            "min_joint_margin_deg",
        },
    )
    assistance = top.sub("assistance", {"key_initially_on"})
    phases = top.sub("phases", {"train", "test", "compare"})
    train = phases.sub("train", {"per_configuration", "start"})
    test = phases.sub("test", {"per_configuration", "near", "far"})
    compare = phases.sub(
        "compare", {"per_mode_configuration", "changes", "start", "modes", "paired"}
    )
    change = top.sub("change", {"fraction_removed"})
    hmm = top.sub("hmm", {"transmat", "ridge"})
    fmt = top.sub("format", {"format", "layout"})
    train.str("start", "random", ("random",))
    compare.str("start", "random", ("random",))

    modes_raw = compare.get("modes", ["unassisted", "assisted"], "a list of modes")
    if (
        not isinstance(modes_raw, list)
        or not modes_raw
        or any(m not in ("unassisted", "assisted") for m in modes_raw)
        or len(set(modes_raw)) != len(modes_raw)
    ):
        raise DatasetError(
            f"{compare.where}.modes: expected distinct modes from ['unassisted', 'assisted'], "
            f"got {modes_raw!r}"
        )
    paired = _bool(compare, "paired", True)
    key_on = _bool(assistance, "key_initially_on", False)
    test_n = test.int("per_configuration", 10, maximum=_MAX_COUNT)
    near, far = test.int("near", test_n // 2), test.int("far", test_n - test_n // 2)
    if near + far != test_n:
        raise DatasetError(
            f"{test.where}: near ({near}) + far ({far}) must equal per_configuration ({test_n})"
        )
    n_cmp = compare.int("per_mode_configuration", 6, maximum=_MAX_COUNT)
    n_changes = compare.int("changes", n_cmp // 2)
    if n_changes > n_cmp:
        raise DatasetError(
            f"{compare.where}.changes: {n_changes} exceeds per_mode_configuration ({n_cmp})"
        )
    study = Study(
        name=top.str("name"),
        description=top.str("description", ""),
        seed=seed,
        scene_name=top.str("scene"),
        n_subjects=top.int("subjects", minimum=1, maximum=_MAX_COUNT),
        configurations=(),
        control_hz=rates.float("control_hz", 450.0, maximum=10_000.0),
        tf_hz=rates.float("tf_hz", 30.0, maximum=10_000.0),
        max_duration_s=trial.float("max_duration_s", 60.0, maximum=3600.0),
        tolerance_deg=trial.float("tolerance_deg", 6.0, maximum=90.0),
        dwell_s=trial.float("dwell_s", 0.5, maximum=60.0),
        near_deg=starts.range("near_deg", 0.0, 180.0),
        far_deg=starts.range("far_deg", 0.0, 180.0),
        random_deg=starts.range("random_deg", 0.0, 180.0),
        near_other_deg=starts.range("near_other_deg", 0.0, 180.0, [0.0, 180.0]),
        far_other_deg=starts.range("far_other_deg", 0.0, 180.0, [0.0, 180.0]),
        random_other_deg=starts.range("random_other_deg", 0.0, 180.0, [0.0, 180.0]),
        home_spread_deg=starts.range("home_spread_deg", 0.0, 180.0, [0.0, 60.0]),
        min_manipulability=starts.float("min_manipulability", 5.0e7),
        min_joint_margin_deg=starts.float("min_joint_margin_deg", 5.0, positive=False),
        train_per_configuration=train.int("per_configuration", 10, minimum=1, maximum=_MAX_COUNT),
        test_per_configuration=test_n,
        test_near=near,
        test_far=far,
        compare_per_mode_configuration=n_cmp,
        compare_changes=n_changes,
        compare_modes=tuple(modes_raw),
        compare_paired=paired,
        key_initially_on=key_on,
        estimand=trial.str("estimand", ""),
        change_fraction_removed=change.range("fraction_removed", 0.0, 1.0, [0.4, 0.6]),
        hmm_transmat=hmm.str("transmat", "paper", ("paper", "counted")),
        hmm_ridge=hmm.float("ridge", 1e-6),
        format=fmt.str("format", "mcap", FORMATS),
        layout=fmt.str("layout", "per-trial", LAYOUTS),
        path=path,
        raw=data,
    )
    _check_study_size(study, path)
    if study.tolerance_deg >= study.near_deg[0]:
        raise DatasetError(
            f"{path}.trial.tolerance_deg: {study.tolerance_deg} must be below the smallest start "
            f"error start_poses.near_deg[0] = {study.near_deg[0]}"
        )
    scene = study.scene()
    names = data.get("configurations", list(scene.configurations.names))
    if (
        not isinstance(names, list)
        or len(names) < 2
        or len(set(names)) != len(names)
        or any(n not in scene.configurations.names for n in names)
    ):
        raise DatasetError(
            f"{path}.configurations: expected at least 2 distinct names of scene {scene.name!r} "
            f"{list(scene.configurations.names)}, got {names!r}"
        )
    return replace(study, configurations=tuple(names))
