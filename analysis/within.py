"""Within-subject standard errors (Cousineau 2005 normalisation with Morey's 2008 correction).

For a within-subject contrast, between-subject differences in overall level are not part of the
uncertainty of the contrast. Each subject's condition means are centred on the subject's own
mean and shifted to the grand mean; the standard error of each condition over subjects is then
multiplied by sqrt(J / (J − 1)) for J conditions (Morey's bias correction).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from preshape.analysis.errors import AnalysisError

__all__ = ["cousineau_morey_se"]


def cousineau_morey_se(values: NDArray[np.floating]) -> NDArray[np.float64]:
    """Cousineau–Morey standard error per condition of a (subjects, conditions) array.

    Subjects with a missing (NaN) condition are left out.

    Raises:
        AnalysisError: fewer than 2 complete subjects or fewer than 2 conditions.
    """
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] < 2:
        raise AnalysisError(f"cousineau_morey_se: need (subjects, >=2 conditions), got {x.shape}")
    x = x[np.isfinite(x).all(axis=1)]
    n, J = x.shape
    if n < 2:
        raise AnalysisError(f"cousineau_morey_se: need at least 2 complete subjects, got {n}")
    normalised = x - x.mean(axis=1, keepdims=True) + x.mean()
    return normalised.std(axis=0, ddof=1) / np.sqrt(n) * np.sqrt(J / (J - 1))
