"""The limits ingest puts on what one record of a log may make it allocate, from the environment.

Every reader bounds a compressed chunk (MCAP chunks, ROS 1 bag chunks) by the same two limits,
so a bomb is refused the same way whatever the container:

- ``PRESHAPE_MAX_CHUNK_BYTES``: uncompressed bytes one chunk may declare
  (:data:`MAX_CHUNK_BYTES`);
- ``PRESHAPE_MAX_CHUNK_RATIO``: beyond its first MiB, a compressed chunk may declare at most this
  many times its compressed bytes (:data:`MAX_CHUNK_RATIO`; sensor messages compress 2-50x, a
  chunk of zeros 10 000x and more).

``PRESHAPE_MAX_SORT_BYTES`` (messages a log out of log-time order may hold to be sorted in
memory, read by :mod:`ingest.logfile`) is checked here too. :func:`check_environment` parses
all of them once, before any log is read, so a bad value is one error for the run (naming the
variable and what is expected) rather than one per file, or none.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass

from preshape.ingest.errors import IngestError

__all__ = [
    "MAX_CHUNK_BYTES",
    "MAX_CHUNK_RATIO",
    "ChunkLimits",
    "check_environment",
    "chunk_limits",
]

#: uncompressed bytes a chunk may declare (``PRESHAPE_MAX_CHUNK_BYTES`` overrides)
MAX_CHUNK_BYTES = 256 << 20
#: and at most this many times its compressed bytes, beyond the first MiB
#: (``PRESHAPE_MAX_CHUNK_RATIO`` overrides)
MAX_CHUNK_RATIO = 1000
#: the first MiB of a chunk is never refused for its ratio (a few small messages compress well)
_RATIO_FREE = 1 << 20
#: the limits on one message, read by their readers (checked here with the others)
_OTHER = {"PRESHAPE_MAX_SORT_BYTES": "a number of bytes"}


@dataclass(frozen=True)
class ChunkLimits:
    """How large one chunk may inflate (see the module docstring)."""

    max_bytes: int = MAX_CHUNK_BYTES
    max_ratio: int = MAX_CHUNK_RATIO

    def refusal(self, declared: int, compressed: int | None) -> str | None:
        """Why a chunk may not be inflated, or None when it may.

        Args:
            declared: the uncompressed bytes its header declares.
            compressed: its compressed bytes, or None when it is stored uncompressed.

        Returns:
            A message saying what the chunk declares and which limit (and variable) it
            exceeds; the caller adds the file and the chunk's offset.
        """
        if declared > self.max_bytes:
            return (
                f"declares {declared} uncompressed bytes, more than {self.max_bytes} "
                "(set PRESHAPE_MAX_CHUNK_BYTES to allow more)"
            )
        if compressed is not None and declared > _RATIO_FREE + self.max_ratio * compressed:
            return (
                f"declares {declared} uncompressed bytes from {compressed} compressed, more than "
                f"{self.max_ratio} times as many (set PRESHAPE_MAX_CHUNK_RATIO to allow more)"
            )
        return None


def _whole_number(name: str, raw: str, default: int, expected: str) -> int:
    """``raw`` as a whole number >= 1, the default when empty.

    Raises:
        IngestError: naming the variable, its value and what is expected.
    """
    text = raw.strip()
    if not text:
        return default
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise IngestError(f"{name}={raw!r}: expected {expected}, a whole number >= 1")
    return value


@functools.lru_cache(maxsize=8)
def _parse(max_bytes: str, max_ratio: str) -> ChunkLimits:
    return ChunkLimits(
        _whole_number("PRESHAPE_MAX_CHUNK_BYTES", max_bytes, MAX_CHUNK_BYTES, "a number of bytes"),
        _whole_number("PRESHAPE_MAX_CHUNK_RATIO", max_ratio, MAX_CHUNK_RATIO, "a ratio"),
    )


def chunk_limits() -> ChunkLimits:
    """The chunk limits the environment sets (parsed once per value, the same for every reader).

    Raises:
        IngestError: a variable is set to something other than a whole number >= 1.
    """
    env = os.environ
    return _parse(env.get("PRESHAPE_MAX_CHUNK_BYTES", ""), env.get("PRESHAPE_MAX_CHUNK_RATIO", ""))


def check_environment() -> ChunkLimits:
    """Every ingest limit the environment sets, checked before any log is read.

    Raises:
        IngestError: the first variable set to something that is not a whole number >= 1.
    """
    limits = chunk_limits()
    for name, expected in _OTHER.items():
        _whole_number(name, os.environ.get(name, ""), 1, expected)
    return limits
