"""Read a small text file the user named (a study, a scene, a sweep or prior file), safely.

A path given on the command line or in a spec may name anything: a FIFO (an ``open`` that
waits for a writer for ever), a device (``/dev/zero``, read until memory runs out), a folder.
:func:`read_small_text` opens it without blocking, refuses anything but a regular file, and
reads at most ``limit`` bytes, so a configuration file costs at most that much whatever the
path names. Every refusal is a :class:`SmallFileError` naming the path and what was expected;
callers re-raise it as their own package's error.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

__all__ = ["MAX_TEXT_BYTES", "SmallFileError", "read_small_text"]

#: the most a configuration file (TOML) may hold; the bundled ones are a few KiB
MAX_TEXT_BYTES = 1 << 20


class SmallFileError(ValueError):
    """A small text file could not be read: missing, not a regular file, too large, not text."""


def _kind(mode: int) -> str:
    """What a non-regular file is, in words."""
    for test, name in (
        (stat.S_ISDIR, "a folder"),
        (stat.S_ISFIFO, "a FIFO (named pipe)"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def read_small_text(path: str | Path, what: str, *, limit: int = MAX_TEXT_BYTES) -> str:
    """The UTF-8 text of the regular file at ``path``, of at most ``limit`` bytes.

    The file is opened with ``O_NONBLOCK`` (a FIFO's open returns at once instead of waiting
    for a writer) and checked with ``fstat`` on the open descriptor (no race between a check
    and the open); a symlink is followed to what it names, which must be a regular file.

    Args:
        path: the file.
        what: what the file should be, for messages (``"study file"``).
        limit: the most bytes read; a larger file is refused, not cut.

    Raises:
        SmallFileError: the file is missing or unreadable, not a regular file (a FIFO, a
            device, a folder), larger than ``limit``, or not UTF-8; the message names the
            path and the expected ``what``.
    """
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise SmallFileError(f"{p}: {what} not found") from None
    except OSError as exc:
        if exc.errno == errno.ENXIO:  # a socket, or a FIFO's other side on some systems
            raise SmallFileError(f"{p}: expected a {what} (a regular file), not a socket") from None
        raise SmallFileError(f"{p}: cannot read the {what} ({exc.strerror})") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise SmallFileError(
                f"{p}: expected a {what} (a regular file), found {_kind(info.st_mode)}"
            )
        if info.st_size > limit:
            raise SmallFileError(
                f"{p}: the {what} is {info.st_size} bytes, more than the {limit} allowed"
            )
        # regular files ignore O_NONBLOCK; the read is bounded even if the file grows
        data = _read_at_most(fd, limit + 1)
    except OSError as exc:
        raise SmallFileError(f"{p}: cannot read the {what} ({exc.strerror})") from None
    finally:
        os.close(fd)
    if len(data) > limit:
        raise SmallFileError(f"{p}: the {what} grew past {limit} bytes while it was read")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SmallFileError(
            f"{p}: the {what} is not UTF-8 text (byte {exc.start}: {exc.reason})"
        ) from None


def _read_at_most(fd: int, n: int) -> bytes:
    """Up to ``n`` bytes of ``fd`` (fewer only at the end of the file)."""
    parts: list[bytes] = []
    left = n
    while left > 0:
        chunk = os.read(fd, min(left, 1 << 16))
        if not chunk:
            break
        parts.append(chunk)
        left -= len(chunk)
    return b"".join(parts)
