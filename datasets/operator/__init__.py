"""The closed-loop operator model: a simulated person at the Phantom Omni (``model.py``)."""

from __future__ import annotations

from preshape.datasets.operator.model import OperatorSettings, OperatorTrial, SimulatedOperators
from preshape.datasets.operator.params import (
    SUBJECT_STREAM,
    SubjectParams,
    TrialParams,
    TrialStreams,
    draw_subject,
    draw_trial,
    subject_rng,
    trial_streams,
)

__all__ = [
    "SUBJECT_STREAM",
    "OperatorSettings",
    "OperatorTrial",
    "SimulatedOperators",
    "SubjectParams",
    "TrialParams",
    "TrialStreams",
    "draw_subject",
    "draw_trial",
    "subject_rng",
    "trial_streams",
]
