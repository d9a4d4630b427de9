"""hmmlearn's GaussianHMM holding exactly a preshape model's parameters: the independent
reference the tests (and the model benchmark's baseline) decode against."""

from __future__ import annotations

import numpy as np
from hmmlearn.hmm import GaussianHMM as RefHMM

from preshape.model import GaussianHMM


def reference(model: GaussianHMM) -> RefHMM:
    """An hmmlearn model with ``model``'s π, A, means and full covariances, never re-fitted."""
    ref = RefHMM(model.n_states, covariance_type="full", init_params="", params="")
    ref.n_features = model.n_features
    ref.startprob_ = np.array(model.startprob_)
    ref.transmat_ = np.array(model.transmat_)
    ref.means_ = np.array(model.means_)
    ref.covars_ = np.array(model.covars_)
    return ref
