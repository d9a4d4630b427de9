"""Pure math of the paper: observations (eq. 1), the Gaussian HMM (eqs. 2–8), log-domain
Viterbi (batch and online), forward filtering, the windowed intention, and the orientation
scaling law (eqs. 9–13). numpy and scipy only; no I/O beyond the model's own JSON file."""

from __future__ import annotations

from preshape.model.configurations import GraspConfigurations
from preshape.model.errors import ModelError
from preshape.model.hmm import GaussianHMM, paper_transmat
from preshape.model.observations import observations
from preshape.model.online import OnlineDecoder
from preshape.model.rotations import (
    exp_map,
    matrix_to_quat,
    quat_to_matrix,
    rotation_increment,
    rotation_vector,
    slerp,
    triad,
)
from preshape.model.scaling import scale_angular_velocity

__all__ = [
    "GaussianHMM",
    "GraspConfigurations",
    "ModelError",
    "OnlineDecoder",
    "exp_map",
    "matrix_to_quat",
    "observations",
    "paper_transmat",
    "quat_to_matrix",
    "rotation_increment",
    "rotation_vector",
    "scale_angular_velocity",
    "slerp",
    "triad",
]
