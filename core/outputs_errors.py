"""The one error of the output layer (:mod:`preshape.io` and the ``outputs_*`` modules it
re-exports): every refusal to write, replace, lock, clean or read an output raises it, with a
message naming the path and what to do instead."""

from __future__ import annotations

__all__ = ["OutputPathError"]


class OutputPathError(ValueError):
    """An output path would leave the output directory it must stay in, would replace or
    write over something preshape did not write, is busy with another run, or (for readers)
    is not a complete output of the expected kind."""
