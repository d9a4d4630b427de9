"""What every reader gives the ingest: channels, raw messages in file order, declared counts.

Readers are context managers and stream: ``batches()`` yields ``(channel_ids, log_times_ns,
raws)`` (two int64 arrays and the raw messages as :class:`~ingest.readers.raws.Raws`, in file
order) without decoding, so the caller routes and decodes whole batches. Channels may
appear while streaming (MCAP channel records precede their first message); ``channels`` always
holds every channel seen so far. ``declared`` is what the container says it holds (MCAP summary
statistics, ``metadata.yaml``, the ROS 1 bag index), or None when it says nothing; ``damage``
describes what stopped a salvaged read early (None when the whole file was read).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from preshape.ingest.errors import IngestError
from preshape.ingest.readers.raws import Raws

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator
    from pathlib import Path
    from types import TracebackType

__all__ = ["BATCH", "Batch", "Channel", "LogReader", "library_errors"]

#: messages per batch for readers that get them one at a time
BATCH = 4096
#: channel ids (int64), log times in ns (int64), raw messages
Batch = tuple[np.ndarray, np.ndarray, Raws]


@dataclass(frozen=True)
class Channel:
    """One topic connection of a log.

    Attributes:
        id: reader-local channel id.
        topic: topic name as recorded.
        msgtype: normalised type name (``pkg/msg/Type``), "" when the log gives none.
        encoding: ``cdr`` or ``ros1`` (message serialisation).
        definition: embedded definition text, or "" when the log carries none.
        definition_encoding: ``ros2msg``, ``ros1msg``, ``msg``, ``ros2idl`` or "".
    """

    id: int
    topic: str
    msgtype: str
    encoding: str
    definition: str = ""
    definition_encoding: str = ""


@dataclass
class LogReader:
    """Base of the container readers (see the module docstring)."""

    path: Path
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    flags: list[str] = field(default_factory=list)
    damage: str | None = None
    #: whether the caller needs the messages of a channel (None: every channel's); a reader
    #: may skip the bodies of the others unread, and yields them with empty data
    wanted: Callable[[Channel], bool] | None = None
    _declared: dict[str, int] | None = None
    _stack: contextlib.ExitStack | None = None

    @property
    def declared(self) -> dict[str, int] | None:
        """Per-topic message counts the container declares (None when unknown)."""
        return self._declared

    def note_damage(self, message: str, flag: str) -> None:
        """Record what was wrong (messages accumulate) and its flag."""
        self.damage = f"{self.damage}; {message}" if self.damage else message
        if flag not in self.flags:
            self.flags.append(flag)

    def open(self) -> None:
        """Open the container; raise :class:`IngestError` when it cannot be read at all."""
        raise NotImplementedError

    def messages(self) -> Iterator[tuple[int, int, bytes]]:
        """Yield ``(channel_id, log_time_ns, data)`` in file order (readers of one message at
        a time implement this; :meth:`batches` groups them)."""
        raise NotImplementedError

    def batches(self) -> Iterator[Batch]:
        """Batches of at most :data:`BATCH` messages, in file order."""
        cids: list[int] = []
        times: list[int] = []
        datas: list[bytes] = []
        for cid, t, data in self.messages():
            cids.append(cid)
            times.append(t)
            datas.append(data)
            if len(cids) >= BATCH:
                yield _batch(cids, times, datas)
                cids, times, datas = [], [], []
        if cids:
            yield _batch(cids, times, datas)

    def close(self) -> None:
        """Release the container."""
        if self._stack is not None:
            stack, self._stack = self._stack, None
            stack.close()

    def __enter__(self) -> LogReader:
        self._stack = contextlib.ExitStack()
        try:
            self.open()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _batch(cids: list[int], times: list[int], datas: list[bytes]) -> Batch:
    return (
        np.array(cids, dtype=np.int64),
        np.array(times, dtype=np.int64),
        Raws.from_list(datas),
    )


@contextlib.contextmanager
def library_errors(path: Path, what: str, topic: str | None = None) -> Iterator[None]:
    """Turn any exception a container library raises into :class:`IngestError`.

    mcap, rosbags, sqlite3, zstd and lz4 raise many unrelated types (McapError,
    CRCValidationError, struct.error, UnicodeDecodeError, ReaderError, AssertionError,
    KeyError, ...); the message names the file, the topic where known, and what was expected.
    """
    try:
        yield
    except IngestError:
        raise
    except Exception as exc:
        where = f"{path}" + (f", topic {topic}" if topic else "")
        raise IngestError(f"{where}: {what} ({type(exc).__name__}: {exc})") from exc
