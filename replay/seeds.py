"""Per-trial random streams that do not depend on execution order (DESIGN §6).

A trial's stream is spawned from the study seed with the trial's protocol index as the spawn
key, so the same trial draws the same numbers whether it runs alone, in a batch, in another
process or on another machine.
"""

from __future__ import annotations

import numpy as np

from preshape.replay.errors import ReplayError

__all__ = ["trial_rng", "trial_seed_sequence"]


def trial_seed_sequence(study_seed: int, trial_index: int) -> np.random.SeedSequence:
    """``SeedSequence(study_seed, spawn_key=(trial_index,))``.

    Raises:
        ReplayError: a negative seed or index (SeedSequence accepts only non-negative entropy).
    """
    if int(study_seed) != study_seed or study_seed < 0:
        raise ReplayError(f"study_seed: expected a non-negative integer, got {study_seed!r}")
    if int(trial_index) != trial_index or trial_index < 0:
        raise ReplayError(f"trial_index: expected a non-negative integer, got {trial_index!r}")
    return np.random.SeedSequence(int(study_seed), spawn_key=(int(trial_index),))


def trial_rng(study_seed: int, trial_index: int) -> np.random.Generator:
    """The trial's generator: ``default_rng(trial_seed_sequence(study_seed, trial_index))``."""
    return np.random.default_rng(trial_seed_sequence(study_seed, trial_index))
