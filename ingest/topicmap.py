"""Topic maps: which topic, type and fields carry each logical stream (TOML files).

A map binds the logical streams of the log contract to topics. Built-in maps live in
``ingest/topicmaps/<name>.toml`` (``default``, ``geomagic``, ``omni_common``, ``phantom_omni``);
``--topic-map`` takes one of those names or a path to a TOML file of the same shape:

.. code-block:: toml

    name = "mine"
    clock = ["master_pose", "master_joints"]      # first present stream = one frame per message
    required_any = [["master_pose", "master_joints"]]
    [streams.master_pose]
    topic = "/my/pose"
    type = "geometry_msgs/msg/PoseStamped"        # optional: any type with these fields
    units = "mm"                                  # m (default) or mm, for px, py, pz
    [streams.master_pose.fields]
    px = "pose.position.x"                         # ... py, pz, and optionally qx, qy, qz, qw

Joint streams take ``values = "position"`` and ``count = n`` (or ``fields = {j0 = ...}``),
optionally ``names = [...]`` to pick the joints by name from the message's ``name`` array (any
order in the log) rather than by position (the built-in maps state them: a log that publishes
its joints in another order gives the same table; a message whose names are unknown, repeated
or more than the map's is refused, naming the topic and the names; one with no names is taken
by position only when it carries exactly ``count`` values), and optional limits ``lower_deg`` /
``upper_deg``;
boolean streams take ``value = "buttons[0]"``.
``scene`` and ``events`` carry the project's own message types and take only ``topic``.
"""

from __future__ import annotations

import hashlib
import math
import os
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path

from preshape.ingest.errors import IngestError
from preshape.ingest.fastpath import FieldPath, parse_path
from preshape.ingest.typestores import normalize_type
from preshape.small_files import SmallFileError, read_small_text

__all__ = ["BUILTIN_DIR", "STREAMS", "QualitySettings", "StreamSpec", "TopicMap", "load_topic_map"]

BUILTIN_DIR = Path(__file__).resolve().parent / "topicmaps"

_POSE_REQUIRED = ("px", "py", "pz")
_QUAT = ("qx", "qy", "qz", "qw")
#: logical stream -> (kind, required columns, optional columns)
STREAMS: dict[str, tuple[str, tuple[str, ...], tuple[str, ...]]] = {
    "master_pose": ("pose", _POSE_REQUIRED, _QUAT),
    "master_joints": ("joints", (), ()),
    "clutch": ("bool", ("value",), ()),
    "assist_enabled": ("bool", ("value",), ()),
    "arm_joints": ("joints", (), ()),
    "gripper_pose": ("pose", (*_POSE_REQUIRED, *_QUAT), ()),
    "intention": ("intention", (), ("online_state", "intention", "assist_active")),
    "scene": ("scene", (), ()),
    "events": ("events", (), ()),
}
_JOINT_COUNTS = {"master_joints": 6, "arm_joints": 7}
_FIXED_TYPES = {
    "scene": "preshape_msgs/msg/GraspConfigurations",
    "events": "preshape_msgs/msg/TrialEvent",
}
_UNITS = {"m": 1.0, "mm": 1e-3}
_STREAM_KEYS = {"topic", "type", "units", "fields", "value", "values", "count"}
_STREAM_KEYS |= {"lower_deg", "upper_deg", "names", "names_field"}


@dataclass(frozen=True)
class StreamSpec:
    """One logical stream of a topic map.

    Attributes:
        name: logical stream (a key of :data:`STREAMS`).
        topic: topic name (matched with or without a leading ``/``).
        joint_names: joints picked by name from ``names_field`` (``j0..`` in this order)
            rather than by position; empty: by position.
        msgtype: required message type, "" for any type that has the fields.
        columns: logical column -> message field.
        scale: factor to m for the position columns (``units``).
        lower_rad, upper_rad: joint limits, or empty.
    """

    name: str
    topic: str
    msgtype: str
    columns: dict[str, FieldPath]
    scale: float = 1.0
    units: str = "m"
    lower_rad: tuple[float, ...] = ()
    upper_rad: tuple[float, ...] = ()
    joint_names: tuple[str, ...] = ()
    names_field: str = "name"

    @property
    def kind(self) -> str:
        """pose, joints, bool, intention, scene or events."""
        return STREAMS[self.name][0]


@dataclass(frozen=True)
class QualitySettings:
    """Thresholds of the quality flags."""

    gap_factor: float = 5.0
    max_position_m: float = 3.0
    quaternion_tolerance: float = 1e-3
    #: a longer step of the clock inside a trial is a clock jump, not a pause: left out
    max_gap_s: float = 60.0


@dataclass(frozen=True)
class TopicMap:
    """A parsed topic map (see the module docstring)."""

    name: str
    streams: dict[str, StreamSpec]
    clock: tuple[str, ...]
    required_any: tuple[tuple[str, ...], ...]
    quality: QualitySettings = field(default_factory=QualitySettings)
    source: str = ""
    digest: str = ""

    def by_topic(self) -> dict[str, StreamSpec]:
        """Streams keyed by normalised topic (leading ``/``)."""
        return {_norm_topic(s.topic): s for s in self.streams.values()}


def _norm_topic(topic: str) -> str:
    return "/" + topic.strip().lstrip("/")


def _fail(where: str, message: str) -> IngestError:
    return IngestError(f"topic map {where}: {message}")


def _columns(where: str, name: str, body: dict[str, object]) -> dict[str, FieldPath]:
    kind, required, optional = STREAMS[name]
    raw: dict[str, object] = {}
    if "fields" in body:
        if not isinstance(body["fields"], dict):
            raise _fail(where, f"streams.{name}.fields must be a table")
        raw.update(body["fields"])
    if "value" in body:
        raw["value"] = body["value"]
    if "values" in body:
        count = body.get("count", _JOINT_COUNTS.get(name))
        most = _JOINT_COUNTS.get(name, 1)
        if not isinstance(count, int) or isinstance(count, bool) or not 1 <= count <= most:
            # checked before the columns are made: a count of 1e11 must not be looped over
            raise _fail(where, f"streams.{name}.count must be an integer in [1, {most}]")
        for i in range(count):
            raw[f"j{i}"] = f"{body['values']}[{i}]"
    if kind == "joints":
        expected = _JOINT_COUNTS[name]
        required = tuple(f"j{i}" for i in range(expected))
    allowed = set(required) | set(optional)
    if unknown := sorted(set(raw) - allowed):
        raise _fail(
            where, f"streams.{name}: unknown column(s) {unknown}; allowed {sorted(allowed)}"
        )
    if missing := [c for c in required if c not in raw]:
        raise _fail(where, f"streams.{name}: missing column(s) {missing}")
    if name == "master_pose" and 0 < len(set(_QUAT) & set(raw)) < 4:
        raise _fail(where, f"streams.{name}: give all of {list(_QUAT)} or none")
    out: dict[str, FieldPath] = {}
    for column, text in raw.items():
        if not isinstance(text, str):
            raise _fail(where, f"streams.{name}.{column} must be a field path string")
        try:
            out[column] = parse_path(text)
        except IngestError as exc:
            raise _fail(where, f"streams.{name}.{column}: {exc}") from None
    return out


def _limits(where: str, name: str, body: dict[str, object], key: str) -> tuple[float, ...]:
    values = body.get(key, [])
    if not isinstance(values, list) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in values
    ):
        raise _fail(where, f"streams.{name}.{key} must be a list of finite numbers (degrees)")
    if values and len(values) != _JOINT_COUNTS.get(name, -1):
        raise _fail(where, f"streams.{name}.{key}: expected {_JOINT_COUNTS.get(name)} values")
    return tuple(math.radians(float(v)) for v in values)


def _names(where: str, key: str, value: object) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise _fail(where, f"{key} must be a list of stream names, got {value!r}")
    return tuple(value)


def _quality(where: str, table: object) -> QualitySettings:
    if not isinstance(table, dict):
        raise _fail(where, f"[quality] must be a table, got {table!r}")
    allowed = {f.name for f in fields(QualitySettings)}
    if unknown := sorted(set(table) - allowed):
        raise _fail(where, f"[quality]: unknown key(s) {unknown}; allowed {sorted(allowed)}")
    for key, value in table.items():
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not (value > 0 and math.isfinite(value))
        ):
            raise _fail(where, f"[quality].{key} must be a positive finite number, got {value!r}")
    return QualitySettings(**{k: float(v) for k, v in table.items()})


def _parse(text: str, where: str) -> TopicMap:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise _fail(where, f"not valid TOML ({exc})") from None
    if unknown := sorted(
        set(doc) - {"name", "description", "clock", "required_any", "quality", "streams"}
    ):
        raise _fail(where, f"unknown key(s) {unknown}")
    streams_doc = doc.get("streams", {})
    if not isinstance(streams_doc, dict) or not streams_doc:
        raise _fail(where, "needs a [streams.<name>] table per logical stream")
    streams: dict[str, StreamSpec] = {}
    for name, body in streams_doc.items():
        if name not in STREAMS:
            raise _fail(where, f"unknown stream {name!r}; known: {sorted(STREAMS)}")
        if not isinstance(body, dict) or not isinstance(body.get("topic"), str):
            raise _fail(where, f"streams.{name} needs a topic")
        if unknown := sorted(set(body) - _STREAM_KEYS):
            raise _fail(where, f"streams.{name}: unknown key(s) {unknown}")
        units = body.get("units", "m")
        if not isinstance(units, str) or units not in _UNITS:
            raise _fail(where, f"streams.{name}.units must be 'm' or 'mm', got {units!r}")
        msgtype = body.get("type", _FIXED_TYPES.get(name, ""))
        if not isinstance(msgtype, str):
            raise _fail(where, f"streams.{name}.type must be a string")
        joint_names = body.get("names", [])
        if joint_names and (
            STREAMS[name][0] != "joints"
            or "values" not in body
            or not isinstance(joint_names, list)
            or not all(isinstance(n, str) for n in joint_names)
            or len(joint_names) != _JOINT_COUNTS[name]
            or len(set(joint_names)) != len(joint_names)
        ):
            raise _fail(
                where,
                f"streams.{name}.names: a list of {_JOINT_COUNTS.get(name, 'n')} distinct joint "
                "names, for a joint stream given with values = ...",
            )
        lower = _limits(where, name, body, "lower_deg")
        upper = _limits(where, name, body, "upper_deg")
        if bool(lower) != bool(upper) or any(lo > hi for lo, hi in zip(lower, upper, strict=True)):
            raise _fail(
                where, f"streams.{name}: lower_deg and upper_deg go together, lower <= upper"
            )
        taken = next(
            (n for n, sp in streams.items() if _norm_topic(sp.topic) == _norm_topic(body["topic"])),
            None,
        )
        if taken is not None:
            # by_topic() keys streams by topic: one of the two would be left all null
            raise _fail(where, f"streams.{name} and streams.{taken} both read {body['topic']!r}")
        streams[name] = StreamSpec(
            name=name,
            topic=body["topic"],
            msgtype=normalize_type(msgtype) if msgtype else "",
            columns=_columns(where, name, body),
            scale=_UNITS[units],
            units=units,
            lower_rad=lower,
            upper_rad=upper,
            joint_names=tuple(joint_names),
            names_field=str(body.get("names_field", "name")),
        )
    clock = _names(where, "clock", doc.get("clock", ["master_pose", "master_joints"]))
    groups = doc.get("required_any", [list(clock)])
    if not isinstance(groups, list):
        raise _fail(where, f"required_any must be a list of lists of stream names, got {groups!r}")
    required_any = tuple(_names(where, f"required_any[{i}]", g) for i, g in enumerate(groups))
    if not clock or not all(required_any):
        # no clock, no frames: every trial would be empty and still look ingested
        raise _fail(where, "clock and each required_any group must name at least one stream")
    for group in (clock, *required_any):
        if bad := [s for s in group if s not in streams]:
            raise _fail(where, f"clock/required_any name stream(s) {bad} the map does not define")
    quality = _quality(where, doc.get("quality", {}))
    return TopicMap(
        name=str(doc.get("name", where)),
        streams=streams,
        clock=clock,
        required_any=required_any,
        quality=quality,
        source=where,
        digest=hashlib.sha256(text.encode("utf-8")).hexdigest(),
    )


def builtin_names() -> list[str]:
    """Names of the built-in maps."""
    return sorted(p.stem for p in BUILTIN_DIR.glob("*.toml"))


def load_topic_map(name_or_path: str | Path) -> TopicMap:
    """Load a built-in map by name, or a TOML file by path.

    Raises:
        IngestError: unknown name, unreadable file, or an invalid map (the message names the
            map and the key).
    """
    text_name = str(name_or_path)
    builtin = BUILTIN_DIR / f"{text_name}.toml"
    path = builtin if builtin.is_file() and "/" not in text_name else Path(name_or_path)
    if not os.path.lexists(path):
        raise IngestError(
            f"topic map {text_name!r}: no such file, and not a built-in map "
            f"({', '.join(builtin_names())})"
        )
    try:  # a FIFO, a device or a folder is named as such, never opened to wait or read on
        text = read_small_text(path, "topic map (a TOML file)")
    except SmallFileError as exc:
        raise IngestError(f"topic map {exc}") from None
    return _parse(text, text_name if path == builtin else str(path))
