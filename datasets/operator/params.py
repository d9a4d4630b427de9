"""Parameters of the simulated operator: population distributions, per-subject and per-trial draws.

The values and their sources are tabulated in :mod:`datasets.operator.model`. Subjects differ
(the paper's Figs. 6–10 show it): each subject's parameters are drawn once from the population
distributions below with the subject's own stream, ``SeedSequence(study_seed,
spawn_key=(SUBJECT_STREAM, subject_index))``; each trial then varies them with its own stream
(the ``params`` child of the trial's generator, :func:`trial_streams`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from preshape.replay.seeds import trial_rng

__all__ = [
    "POPULATION_CENTRES",
    "SUBJECT_STREAM",
    "SubjectParams",
    "TrialParams",
    "TrialStreams",
    "draw_subject",
    "draw_trial",
    "subject_rng",
    "trial_streams",
]

#: first spawn-key element of a subject's parameter stream (trial streams use (trial_index,))
SUBJECT_STREAM = 4_000_000_002

_DEG = math.pi / 180.0

#: The centre (mean or median) of each subject parameter's population distribution in
#: :func:`draw_subject` (sources: the table in ``model.py``). A sensitivity analysis that moves a
#: centre to c multiplies every subject's drawn value by c / centre, keeping the spread relative.
POPULATION_CENTRES: dict[str, float] = {
    "feedback_delay_s": 0.16,
    "start_rt_s": 0.30,
    "key_rt_s": 0.55,
    "replan_pause_s": 0.20,
    "sub_a_s": 0.20,
    "sub_b_s": 0.15,
    "peak_speed": 45.0 * _DEG,
    "primary_gain": 0.92,
    "endpoint_noise_s": 0.06,
    "endpoint_floor": 0.3 * _DEG,
    "mapping_sd": 10.0 * _DEG,
    "mapping_tau_s": 4.0,
    "clutch_press_s": 0.15,
    "tremor_amp": 0.05 * _DEG,
    "gain_adaptation": 0.5,
    "key_press_s": 0.28,
}


@dataclass(frozen=True)
class SubjectParams:
    """One simulated subject (angles in rad, times in s).

    Attributes:
        feedback_delay_s: visual feedback delay: the pose the operator acts on is this old.
        start_rt_s: median simple reaction time to the start signal.
        key_rt_s: median time to notice a displayed intention and press the assistance key.
        replan_pause_s: median pause between the end of one submovement and the next.
        sub_a_s: intercept of the submovement duration law T = a + b·sqrt(A / W).
        sub_b_s: slope of that law.
        peak_speed: peak stylus rotation speed the subject is comfortable with (rad/s).
        primary_gain: mean fraction of the perceived error a submovement aims to remove.
        endpoint_noise_s: endpoint SD per unit mean speed (rad per rad/s), signal dependent.
        endpoint_floor: endpoint SD at zero speed (rad).
        mapping_sd: stationary SD of each component of the direction error (rad).
        mapping_tau_s: correlation time of the direction error.
        clutch_press_s: time to press (and to release) the clutch with the stylus held still.
        tremor_amp: amplitude of physiological tremor of the stylus orientation (rad).
        gain_adaptation: share of the observed gain error a submovement corrects in the
            operator's internal model of the master→gripper gain.
        key_press_s: pause of the movement while the assistance key is pressed.
    """

    feedback_delay_s: float
    start_rt_s: float
    key_rt_s: float
    replan_pause_s: float
    sub_a_s: float
    sub_b_s: float
    peak_speed: float
    primary_gain: float
    endpoint_noise_s: float
    endpoint_floor: float
    mapping_sd: float
    mapping_tau_s: float
    clutch_press_s: float
    tremor_amp: float
    gain_adaptation: float
    key_press_s: float

    def to_dict(self) -> dict[str, float]:
        """JSON-ready form (recorded in the study sidecar)."""
        return dataclasses.asdict(self)


def _lognormal(rng: np.random.Generator, median: float, sigma: float) -> float:
    return float(median * math.exp(sigma * rng.standard_normal()))


def _clipped_normal(
    rng: np.random.Generator, mean: float, sd: float, lo: float, hi: float
) -> float:
    return float(min(hi, max(lo, mean + sd * rng.standard_normal())))


def subject_rng(study_seed: int, subject_index: int) -> np.random.Generator:
    """The subject's parameter stream (module docstring)."""
    return np.random.default_rng(
        np.random.SeedSequence(int(study_seed), spawn_key=(SUBJECT_STREAM, int(subject_index)))
    )


def draw_subject(rng: np.random.Generator) -> SubjectParams:
    """Draw one subject from the population distributions (table in ``model.py``)."""
    return SubjectParams(
        feedback_delay_s=_clipped_normal(rng, 0.16, 0.03, 0.10, 0.25),
        start_rt_s=_clipped_normal(rng, 0.30, 0.05, 0.18, 0.45),
        key_rt_s=_clipped_normal(rng, 0.55, 0.12, 0.30, 0.90),
        replan_pause_s=_clipped_normal(rng, 0.20, 0.05, 0.10, 0.35),
        sub_a_s=_clipped_normal(rng, 0.20, 0.04, 0.10, 0.30),
        sub_b_s=_clipped_normal(rng, 0.15, 0.03, 0.08, 0.25),
        peak_speed=_lognormal(rng, 45.0 * _DEG, 0.25),
        primary_gain=_clipped_normal(rng, 0.92, 0.03, 0.82, 0.99),
        endpoint_noise_s=_clipped_normal(rng, 0.06, 0.015, 0.03, 0.10),
        endpoint_floor=0.3 * _DEG,
        mapping_sd=float(rng.uniform(5.0, 15.0)) * _DEG,
        mapping_tau_s=_clipped_normal(rng, 4.0, 1.0, 2.0, 8.0),
        clutch_press_s=_clipped_normal(rng, 0.15, 0.03, 0.08, 0.25),
        tremor_amp=_clipped_normal(rng, 0.05, 0.015, 0.02, 0.10) * _DEG,
        gain_adaptation=_clipped_normal(rng, 0.5, 0.1, 0.2, 0.8),
        # drawn last, so the fields above keep the values they had before it existed
        key_press_s=_clipped_normal(rng, 0.28, 0.05, 0.15, 0.45),
    )


@dataclass(frozen=True)
class TrialStreams:
    """The independent streams of one trial, all spawned from ``replay.trial_rng``.

    Attributes:
        start: start-pose sampling (``datasets.startposes``).
        params: per-trial parameter variation (:func:`draw_trial`).
        events: the operator's draws during the trial (submovements, reaction times).
    """

    start: np.random.Generator
    params: np.random.Generator
    events: np.random.Generator


def trial_streams(study_seed: int, trial_index: int) -> TrialStreams:
    """``trial_rng(study_seed, trial_index).spawn(3)`` as (start, params, events).

    Separate children keep the draws of one purpose from shifting another's: a start pose that
    needed more candidates does not change the trial's motor noise.
    """
    start, params, events = trial_rng(study_seed, trial_index).spawn(3)
    return TrialStreams(start, params, events)


@dataclass(frozen=True)
class TrialParams:
    """One trial's variation of its subject (day-to-day and trial-to-trial differences).

    Attributes:
        speed_factor: multiplies the peak speed and divides the submovement durations.
        gain_factor: multiplies the primary gain.
        start_rt_s: this trial's reaction time to the start signal.
        change_fraction: share of the initial error removed when the change is asked for.
        tremor_freq_hz: (2,) frequencies of the two tremor components.
        tremor_phase: (2,) their phases (rad).
        drift_amp_m: (3, 3) amplitudes of the slow stylus position drift per axis and component.
        drift_freq_hz: (3, 3) their frequencies.
        drift_phase: (3, 3) their phases.
        mapping0: (3,) initial direction error (rad), drawn from its stationary distribution.
    """

    speed_factor: float
    gain_factor: float
    start_rt_s: float
    change_fraction: float
    tremor_freq_hz: np.ndarray
    tremor_phase: np.ndarray
    drift_amp_m: np.ndarray
    drift_freq_hz: np.ndarray
    drift_phase: np.ndarray
    mapping0: np.ndarray


def draw_trial(
    rng: np.random.Generator, subject: SubjectParams, change_fraction: tuple[float, float]
) -> TrialParams:
    """Draw one trial's variation (fixed order of draws, so a trial's values never shift)."""
    speed = _lognormal(rng, 1.0, 0.10)
    gain = _clipped_normal(rng, 1.0, 0.02, 0.95, 1.05)
    start_rt = _lognormal(rng, subject.start_rt_s, 0.20)
    frac = float(rng.uniform(*change_fraction))
    tremor_f = rng.uniform(8.0, 12.0, size=2)
    tremor_p = rng.uniform(0.0, 2.0 * math.pi, size=2)
    drift_a = rng.uniform(0.2e-3, 1.0e-3, size=(3, 3))
    drift_f = rng.uniform(0.03, 0.3, size=(3, 3))
    drift_p = rng.uniform(0.0, 2.0 * math.pi, size=(3, 3))
    mapping0 = subject.mapping_sd * rng.standard_normal(3)
    return TrialParams(
        speed, gain, start_rt, frac, tremor_f, tremor_p, drift_a, drift_f, drift_p, mapping0
    )
