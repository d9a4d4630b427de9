"""Conversion of the caller's arrays at the model's public entry points.

Every public function of ``model`` takes array-likes; ``np.asarray`` raises bare ``ValueError``
or ``TypeError`` on strings, ragged lists or objects, which would escape the package. Converting
here turns them into a :class:`~model.errors.ModelError` that names the argument.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from preshape.model.errors import ModelError

__all__ = ["as_float_array"]


def as_float_array(value: ArrayLike, field: str) -> NDArray[np.float64]:
    """``np.asarray(value, dtype=float64)`` (no copy when it already is one).

    Args:
        value: the caller's array-like.
        field: the argument's name, for the message.

    Raises:
        ModelError: ``value`` is not an array of numbers.
    """
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"{field}: expected an array of numbers ({exc})") from None
