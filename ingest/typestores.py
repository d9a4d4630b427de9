"""Message types for decoding: the log's own definitions first, then ROS 2 and project types.

A log usually embeds the definitions of what it carries (MCAP schemas, ROS 1 connection headers,
the ``message_definitions`` table of ROS 2 bags since Iron); those are authoritative. ROS 2
sqlite3 bags before Iron carry none, so standard types come from rosbags' ROS 2 Humble store and
the project's custom types from the ``.msg`` files in ``datasets/msgs/`` (read as data files,
never by importing ``datasets``). CDR (ROS 2) and ROS 1 content get separate stores, because
their ``std_msgs/Header`` differ (ROS 1 has ``seq``).
"""

from __future__ import annotations

import functools
import re
from collections import OrderedDict
from pathlib import Path
from typing import TYPE_CHECKING

from rosbags.interfaces import Nodetype
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

from preshape.ingest.errors import IngestError

if TYPE_CHECKING:
    from rosbags.interfaces.typing import Typesdict
    from rosbags.typesys.store import Typestore

__all__ = ["MSG_ROOT", "TypeRegistry", "normalize_type", "project_types"]

#: Where the project's custom ``.msg`` files live (``<package>/msg/<Type>.msg``).
MSG_ROOT = Path(__file__).resolve().parent.parent / "datasets" / "msgs"


def normalize_type(name: str) -> str:
    """``pkg/Type`` (ROS 1 style) or ``pkg/msg/Type`` → ``pkg/msg/Type``."""
    parts = name.strip().split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name.strip()


@functools.cache
def project_types(root: Path = MSG_ROOT) -> Typesdict:
    """Parse the project's custom message definitions (ROS 2 flavour).

    Raises:
        IngestError: a ``.msg`` file cannot be read or parsed.
    """
    types: Typesdict = {}
    for path in sorted(root.glob("*/msg/*.msg")):
        name = f"{path.parent.parent.name}/msg/{path.stem}"
        try:
            types.update(get_types_from_msg(path.read_text(encoding="utf-8"), name))
        except Exception as exc:
            raise IngestError(f"{path}: cannot parse message definition {name}: {exc}") from exc
    return types


#: the line between the types of a concatenated definition (ROS 1, ROS 2 msg and idl alike)
_SEPARATOR = re.compile(r"^={80}$", re.MULTILINE)
#: preprocessor lines of rosidl's IDL: the types they include arrive as blocks of their own
_PREPROCESSOR = re.compile(r"^[ \t]*#[ \t]*(?:include|pragma)\b.*$", re.MULTILINE)


def _normalised(text: str) -> str:
    """A definition with ``\n`` line ends (Windows tools and some writers store CRLF)."""
    return text.replace("\r\n", "\n").replace("\r", "\n")


@functools.lru_cache(maxsize=256)
def _parse_definition(text: str, encoding: str, msgtype: str) -> Typesdict:
    """Types of one embedded definition (``ros2msg``/``ros1msg``/``msg`` or ``ros2idl``).

    Line ends are normalised first. A ``ros2idl`` definition is the IDL of the type and of
    each type it uses, in blocks between separator lines, each but perhaps the first headed
    ``IDL: pkg/msg/Type``, as rosbag2, ``mcap_ros2`` and Foxglove write it; each block is
    rosidl's output for one ``.idl`` file, whose ``#include`` lines name the other blocks (or
    the built-in types) and are dropped before parsing, as rosidl's own parser resolves them.

    Cached: a study's many logs embed the same few definitions, and parsing them is most of a
    small log's cost. Callers only read the result.
    """
    text = _normalised(text)
    if encoding not in {"ros2idl", "idl"}:
        return get_types_from_msg(text, msgtype)
    types: Typesdict = {}
    for block in _SEPARATOR.split(text):
        body = block.lstrip("\n")
        if body.startswith("IDL: "):
            body = body.partition("\n")[2]
        body = _PREPROCESSOR.sub("", body)
        if body.strip():
            types.update(get_types_from_idl(body))
    return types


#: (type name, definition text, its encoding, ROS 2 fallback on) of one TypeRegistry.add call
_AddKey = tuple[str, str, str, bool]

#: Typestores by (encoding, the add() calls that built them), shared across the logs of one
#: process, so that logs carrying the same definitions parse, register and compile them once.
_POOL: OrderedDict[tuple[str, tuple[_AddKey, ...]], Typestore] = OrderedDict()
_POOL_SIZE = 64


def _empty_store() -> Typestore:
    return get_typestore(Stores.EMPTY)


def _copy_store(store: Typestore) -> Typestore:
    """A new store with the same types (its compiled (de)serialisers are made again lazily)."""
    copy = _empty_store()
    if store.fielddefs:
        copy.register(dict(store.fielddefs))
    return copy


class TypeRegistry:
    """Two rosbags typestores (CDR and ROS 1), filled as a log's channels are discovered.

    Args:
        fallback_ros2: also offer the ROS 2 Humble and project types for CDR content, for
            names the log does not define (always true for ROS 2 logs; harmless otherwise
            because the log's own definitions are registered first and win).
    """

    def __init__(self, *, fallback_ros2: bool = True) -> None:
        self.stores: dict[str, Typestore] = {"cdr": _empty_store(), "ros1": _empty_store()}
        #: per encoding, every add() that changed the store so far: the key of its state
        self._history: dict[str, tuple[_AddKey, ...]] = {"cdr": (), "ros1": ()}
        self._fallback_ros2 = fallback_ros2
        #: per encoding, the definition of every type name as the log's own definitions gave it
        self._embedded: dict[str, dict[str, object]] = {"cdr": {}, "ros1": {}}

    def store(self, encoding: str) -> Typestore:
        """The typestore for ``cdr`` or ``ros1`` content."""
        return self.stores[encoding]

    def could_decode(self, msgtype: str, encoding: str, definition: str | None) -> bool:
        """Whether :meth:`add` would find the type (without registering it)."""
        if not msgtype or encoding not in self.stores:
            return False
        if definition or msgtype in self.stores[encoding].fielddefs:
            return True
        return encoding == "cdr" and self._fallback_ros2 and msgtype in _fallback_types()

    def _check_consistent(self, encoding: str, msgtype: str, new: Typesdict) -> None:
        """Two embedded definitions of one type name must agree (else which would decode?).

        Raises:
            IngestError: naming the type whose definitions differ.
        """
        seen = self._embedded[encoding]
        for name, fielddef in new.items():
            before = seen.setdefault(name, fielddef)
            if before != fielddef:
                raise IngestError(
                    f"two different embedded definitions of {name} (the second with {msgtype}): "
                    "the log's messages of that type cannot all be decoded by one of them"
                )

    def add(
        self, msgtype: str, encoding: str, definition: str | None, definition_encoding: str
    ) -> bool:
        """Make ``msgtype`` decodable; return whether it is now known.

        Args:
            msgtype: normalised type name (``pkg/msg/Type``).
            encoding: ``cdr`` or ``ros1``.
            definition: the definition text the log embeds, or None / "" when it has none.
            definition_encoding: ``ros2msg``, ``ros1msg``, ``msg``, ``ros2idl`` or ``""``.

        Raises:
            IngestError: the embedded definition cannot be parsed or contradicts one already
                registered (message names the type; the caller adds file and topic).
        """
        store = self.stores.get(encoding)
        if store is None:
            return False
        fallback = encoding == "cdr" and self._fallback_ros2
        key: _AddKey = (msgtype, definition or "", definition_encoding, fallback)
        if not definition and (msgtype in store.fielddefs or not fallback):
            return msgtype in store.fielddefs
        if definition and definition_encoding:
            try:  # before the pool: a pooled store says nothing about this log's other types
                parsed = _parse_definition(definition, definition_encoding, msgtype)
            except Exception:  # reported by the registration below, with its context
                parsed = {}
            self._check_consistent(encoding, msgtype, parsed)
        history = (*self._history[encoding], key)
        pooled = _POOL.get((encoding, history))
        if pooled is not None:
            _POOL.move_to_end((encoding, history))
            self.stores[encoding], self._history[encoding] = pooled, history
            return msgtype in pooled.fielddefs
        # A pooled store is shared by every log whose definitions arrived in the same order,
        # so it is never changed: the new state is a copy of the old one plus this definition.
        store = _copy_store(store)
        try:
            if definition:
                new = _parse_definition(definition, definition_encoding, msgtype)
                store.register({k: v for k, v in new.items() if k not in store.fielddefs})
            if msgtype not in store.fielddefs and fallback:
                self._register_fallback(store, msgtype)
            self._complete(store, msgtype, fallback)
        except IngestError:
            raise
        except Exception as exc:
            raise IngestError(
                f"message definition of {msgtype} ({definition_encoding or 'none'}) "
                f"cannot be used: {type(exc).__name__}: {exc}"
            ) from exc
        self.stores[encoding], self._history[encoding] = store, history
        _POOL[(encoding, history)] = store
        while len(_POOL) > _POOL_SIZE:
            _POOL.popitem(last=False)
        return msgtype in store.fielddefs

    @classmethod
    def _complete(cls, store: Typestore, msgtype: str, fallback: bool) -> None:
        """Every type ``msgtype`` uses must be known before its messages are decoded (else
        the first look-up fails deep in the decoder, as a bare ``KeyError``); with the ROS 2
        fallback on, the types an embedded definition uses but omits come from it.

        Raises:
            IngestError: naming the types missing and what would define them.
        """
        if msgtype not in store.fielddefs:
            return
        missing = _missing(store, msgtype)
        if missing and fallback:
            for name in missing:
                cls._register_fallback(store, name)
            missing = _missing(store, msgtype)
        if missing:
            nor = " (and no ROS 2 Humble or project type has the name)" if fallback else ""
            raise IngestError(
                f"message definition of {msgtype} uses {', '.join(missing)}, which the log "
                f"does not define{nor}: expected the definition to embed every type it uses"
            )

    @staticmethod
    def _register_fallback(store: Typestore, msgtype: str) -> None:
        """Register ``msgtype`` and what it uses from ROS 2 Humble and the project's types.

        Only names the store lacks are added, so the log's own definitions always win.
        """
        base = _fallback_types()
        needed: Typesdict = {}
        todo = [msgtype]
        while todo:
            name = todo.pop()
            if name in needed or name in store.fielddefs or name not in base:
                continue
            needed[name] = base[name]
            todo.extend(_referenced(base[name]))
        if needed:
            store.register(needed)


@functools.cache
def _fallback_types() -> Typesdict:
    base = dict(get_typestore(Stores.ROS2_HUMBLE).fielddefs)
    base.update(project_types())
    return base


def _referenced(entry: tuple[object, list[tuple[str, tuple]]]) -> list[str]:
    """Type names a definition refers to (nested messages, arrays and sequences of them)."""
    names = []
    for _, desc in entry[1]:
        kind, arg = desc
        if kind == Nodetype.NAME:
            names.append(arg)
        elif kind in (Nodetype.ARRAY, Nodetype.SEQUENCE) and arg[0][0] == Nodetype.NAME:
            names.append(arg[0][1])
    return names


def _missing(store: Typestore, msgtype: str) -> list[str]:
    """Types ``msgtype`` uses, directly or through others, that ``store`` does not hold."""
    seen: set[str] = set()
    missing: list[str] = []
    todo = [msgtype]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        entry = store.fielddefs.get(name)
        if entry is None:
            missing.append(name)
        else:
            todo.extend(_referenced(entry))
    return sorted(missing)
