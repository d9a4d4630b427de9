"""The one lock of an output folder.

Whatever the command and whether the folder is written in place or swapped, the lock of folder
``F`` is ``.F.lock`` beside it (:func:`lock_path`, ``fcntl.flock``): ``replay --all`` and
``analyze`` into one folder take turns. A second run waits up to ``PRESHAPE_LOCK_TIMEOUT``
seconds, then refuses with a message. The lock file is opened with ``O_NOFOLLOW`` (a dangling
link named like the lock creates nothing), made with ``O_EXCL`` and holds a preshape mark; a
regular file there holding anything else is the user's: refused, never used, truncated or
removed (only a marked lock is removed).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import stat
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from preshape.outputs_errors import OutputPathError

__all__ = ["lock_path", "output_lock"]

#: what a lock file preshape made holds (:func:`output_lock`): a file holding anything else is
#: not preshape's and is neither used as a lock nor removed
_LOCK_CONTENT = b"preshape output lock\n"
_LOCK_TIMEOUT_S = 600.0


def lock_path(folder: str | os.PathLike[str]) -> Path:
    """The one lock file of output folder ``folder``, whichever command writes it and however
    (in place or swapped): ``.<name>.lock`` beside it."""
    final = Path(folder)
    return final.with_name(f".{final.name}.lock")


def _lock_timeout() -> float:
    raw = os.environ.get("PRESHAPE_LOCK_TIMEOUT", "")
    try:
        value = float(raw) if raw else _LOCK_TIMEOUT_S
    except ValueError:
        raise OutputPathError(
            f"PRESHAPE_LOCK_TIMEOUT={raw!r}: expected a number of seconds >= 0"
        ) from None
    if not value >= 0:
        raise OutputPathError(f"PRESHAPE_LOCK_TIMEOUT={raw!r}: expected a number of seconds >= 0")
    return value


def _open_lock(path: Path, what: str) -> tuple[int, bool]:
    """Open the lock file, never through a link, and say whether this run made it.

    It is made with ``O_CREAT | O_EXCL | O_NOFOLLOW`` and given :data:`_LOCK_CONTENT`, which
    marks it as a preshape lock. An existing one is opened (``O_NOFOLLOW``: a link there,
    dangling or not, is refused) only when it is a regular file that is empty or holds that
    content (a lock of another or a killed run, or one being made); any other file there is
    the user's, refused and never used, truncated or removed.

    Raises:
        OutputPathError: a link or another kind of file, or a regular file that is not a
            preshape lock, is at ``path``; or it cannot be made.
    """
    flags = os.O_RDWR | os.O_CLOEXEC | os.O_NOFOLLOW | os.O_NONBLOCK
    try:
        fd = os.open(path, flags | os.O_CREAT | os.O_EXCL, 0o666)
    except FileExistsError:
        pass
    except OSError as exc:
        raise _lock_error(path, what, exc) from None
    else:
        try:
            os.write(fd, _LOCK_CONTENT)
        except OSError as exc:
            os.close(fd)
            with contextlib.suppress(OSError):
                os.unlink(path)
            raise OutputPathError(f"{what}: cannot make the lock file {path} ({exc})") from None
        return fd, True
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        return -1, False  # its holder removed it meanwhile: try again
    except OSError as exc:
        raise _lock_error(path, what, exc) from None
    try:
        st = os.fstat(fd)
        head = os.pread(fd, len(_LOCK_CONTENT) + 1, 0) if stat.S_ISREG(st.st_mode) else b""
    except OSError as exc:
        os.close(fd)
        raise OutputPathError(f"{what}: cannot read the lock file {path} ({exc})") from None
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise _lock_error(path, what, None)
    if not _LOCK_CONTENT.startswith(head):
        os.close(fd)
        raise OutputPathError(
            f"{what}: {path} exists and is not a preshape lock file (it holds other data: a "
            "file of yours?); refusing to use or remove it. Move it away, or name another "
            "output"
        )
    return fd, False


def _lock_error(path: Path, what: str, exc: OSError | None) -> OutputPathError:
    if exc is None or exc.errno == errno.ELOOP:
        return OutputPathError(
            f"{what}: the lock file {path} is a symbolic link or another kind of file, not "
            "a regular file; refusing to follow or replace it. Remove it yourself"
        )
    return OutputPathError(f"{what}: cannot make the lock file {path} ({exc})")


def _is_our_lock(fd: int) -> bool:
    """Whether the locked file holds :data:`_LOCK_CONTENT` (a preshape lock: ours to remove)."""
    try:
        return os.pread(fd, len(_LOCK_CONTENT) + 1, 0) == _LOCK_CONTENT
    except OSError:
        return False


@contextlib.contextmanager
def output_lock(lock_file: str | os.PathLike[str], what: str) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``lock_file`` while the block runs.

    A second run waits up to ``PRESHAPE_LOCK_TIMEOUT`` seconds (default 600; 0 refuses at
    once), saying once on stderr that it waits, then raises. The lock file is made by the
    first run (``O_EXCL``, marked by its content as a preshape lock: :func:`_open_lock`) and
    removed on the way out only when it is one; a waiter that finds its file removed takes a
    new one (so the lock stays exclusive although the file comes and goes). A killed run's
    stale lock file holds no lock. A link (dangling or not), a non-regular file or a user's
    file where the lock file goes is refused, never followed, used or removed.

    Raises:
        OutputPathError: the lock is held by another run for longer than the timeout, or the
            lock file cannot be made or is not preshape's.
    """
    path = Path(lock_file)
    deadline = time.monotonic() + _lock_timeout()
    said = False
    while True:
        fd, _made = _open_lock(path, what)
        if fd < 0:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise OutputPathError(f"{what}: cannot lock {path} ({exc})") from None
            if time.monotonic() >= deadline:
                raise OutputPathError(
                    f"{what} is being written by another preshape run (lock {path}); wait for "
                    "it to finish, or raise PRESHAPE_LOCK_TIMEOUT (seconds) to wait longer"
                ) from None
            if not said:
                print(f"preshape: waiting for another run writing {what} ...", file=sys.stderr)
                said = True
            time.sleep(0.05)
            continue
        try:
            same = os.fstat(fd).st_ino == os.lstat(path).st_ino
        except FileNotFoundError:
            same = False
        if not same:  # the holder removed it between our open and our lock: take a new one
            os.close(fd)
            continue
        break
    try:
        yield
    finally:
        try:  # only a preshape lock, and only the file we hold (not one made since)
            if _is_our_lock(fd) and os.fstat(fd).st_ino == os.lstat(path).st_ino:
                os.unlink(path)
        except OSError:
            pass
        os.close(fd)
