"""Cousineau–Morey within-subject standard errors against a direct computation."""

from __future__ import annotations

import numpy as np
import pytest

from preshape.analysis.errors import AnalysisError
from preshape.analysis.within import cousineau_morey_se


def test_cousineau_morey_by_hand() -> None:
    x = np.array([[10.0, 6.0], [20.0, 17.0], [14.0, 9.0]])
    subject_means = x.mean(axis=1, keepdims=True)
    y = x - subject_means + x.mean()
    expected = y.std(axis=0, ddof=1) / np.sqrt(3) * np.sqrt(2 / 1)
    np.testing.assert_allclose(cousineau_morey_se(x), expected, rtol=1e-12)


def test_within_errors_ignore_between_subject_level() -> None:
    rng = np.random.default_rng(0)
    base = rng.normal(0, 1, size=(6, 2))
    shifted = base + rng.normal(0, 100, size=(6, 1))  # huge subject offsets
    np.testing.assert_allclose(cousineau_morey_se(shifted), cousineau_morey_se(base), rtol=1e-9)
    # For two conditions the within SE equals the SE of the difference / 2 times sqrt(2).
    d = base[:, 1] - base[:, 0]
    assert cousineau_morey_se(base)[0] == pytest.approx(d.std(ddof=1) / np.sqrt(6) / np.sqrt(2))


def test_within_errors_need_two_complete_subjects() -> None:
    with pytest.raises(AnalysisError, match="2 complete subjects"):
        cousineau_morey_se(np.array([[1.0, 2.0], [np.nan, 3.0]]))
