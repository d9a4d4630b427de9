"""The numpy fast path decodes exactly what rosbags' deserialiser gives, for any mix of layouts
(frame ids, joint names, sequence lengths, big-endian CDR), in CDR and ROS 1."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_typestore

from preshape.ingest import IngestError
from preshape.ingest.fastpath import decode_fields, parse_path, resolve_path
from preshape.ingest.readers.raws import Raws
from preshape.ingest.typestores import TypeRegistry

ROS2 = get_typestore(Stores.ROS2_HUMBLE)
ROS1 = get_typestore(Stores.ROS1_NOETIC)

frame_ids = st.sampled_from(["", "b", "base", "omni_base_link", "é"])
floats = st.floats(allow_nan=False, width=64)


def _stamp(store, ns: int):
    return store.types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)


def _header(store, ros1: bool, ns: int, frame_id: str):
    h = store.types["std_msgs/msg/Header"]
    if ros1:
        return h(seq=ns % 1000, stamp=_stamp(store, ns), frame_id=frame_id)
    return h(stamp=_stamp(store, ns), frame_id=frame_id)


@st.composite
def pose_messages(draw, store, ros1: bool):
    T = store.types
    ns = draw(st.integers(0, 2**40))
    v = [draw(floats) for _ in range(7)]
    return T["geometry_msgs/msg/PoseStamped"](
        header=_header(store, ros1, ns, draw(frame_ids)),
        pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=v[0], y=v[1], z=v[2]),
            orientation=T["geometry_msgs/msg/Quaternion"](x=v[3], y=v[4], z=v[5], w=v[6]),
        ),
    )


@st.composite
def joint_messages(draw, store, ros1: bool):
    n = draw(st.integers(0, 7))
    names = draw(st.lists(st.sampled_from(["a", "joint_2", "wrist"]), min_size=n, max_size=n))
    arr = lambda k: np.array(draw(st.lists(floats, min_size=k, max_size=k)), dtype=np.float64)  # noqa: E731
    return store.types["sensor_msgs/msg/JointState"](
        header=_header(store, ros1, draw(st.integers(0, 2**40)), draw(frame_ids)),
        name=names,
        position=arr(n),
        velocity=arr(draw(st.sampled_from([0, n]))),
        effort=arr(draw(st.integers(0, 3))),
    )


@st.composite
def joy_messages(draw, store, ros1: bool):
    axes = draw(st.lists(st.floats(width=32, allow_nan=False), max_size=4))
    buttons = draw(st.lists(st.integers(-(2**31), 2**31 - 1), max_size=4))
    return store.types["sensor_msgs/msg/Joy"](
        header=_header(store, ros1, draw(st.integers(0, 2**40)), draw(frame_ids)),
        axes=np.array(axes, dtype=np.float32),
        buttons=np.array(buttons, dtype=np.int32),
    )


def _library(store, raw: bytes, msgtype: str, ros1: bool):
    return store.deserialize_ros1(raw, msgtype) if ros1 else store.deserialize_cdr(raw, msgtype)


def _expected(msg, path) -> float:
    value = msg
    for attr in path.attrs:
        value = getattr(value, attr)
    if path.index is not None:
        return float(value[path.index]) if path.index < len(value) else np.nan
    return float(value)


CASES = {
    "geometry_msgs/msg/PoseStamped": (
        pose_messages,
        ["header.stamp.sec", "header.stamp.nanosec", "pose.position.x", "pose.orientation.w"],
    ),
    "sensor_msgs/msg/JointState": (
        joint_messages,
        ["position[0]", "position[3]", "position[6]", "header.stamp.nanosec", "effort[0]"],
    ),
    "sensor_msgs/msg/Joy": (joy_messages, ["buttons[0]", "buttons[1]", "axes[0]"]),
}


@pytest.mark.parametrize("ros1", [False, True], ids=["cdr", "ros1"])
@pytest.mark.parametrize("msgtype", sorted(CASES))
@settings(max_examples=25, deadline=None, derandomize=True)
@given(data=st.data())
def test_fast_path_equals_the_library_deserialiser(msgtype: str, ros1: bool, data) -> None:
    store = ROS1 if ros1 else ROS2
    strategy, texts = CASES[msgtype]
    paths = [parse_path(t) for t in texts]
    messages = data.draw(st.lists(strategy(store, ros1), min_size=1, max_size=30))
    big_endian = data.draw(st.lists(st.booleans(), min_size=len(messages), max_size=len(messages)))
    raws = []
    for msg, be in zip(messages, big_endian, strict=True):
        if ros1:
            raws.append(bytes(store.serialize_ros1(msg, msgtype)))
        else:
            raws.append(bytes(store.serialize_cdr(msg, msgtype, little_endian=not be)))
    encoding = "ros1" if ros1 else "cdr"
    values, n_library = decode_fields(
        raws, store, msgtype, encoding, paths, lambda r: _library(store, r, msgtype, ros1)
    )
    expected = np.array([[_expected(m, p) for p in paths] for m in messages])
    np.testing.assert_array_equal(values, expected)
    if not ros1 and not any(big_endian):
        assert n_library == 0


def _scattered(raws: list[bytes], cuts: list[int], pad: bytes) -> Raws:
    """``raws`` as views into several buffers (one per run between ``cuts``), each message
    between filler bytes, assembled by ``take`` and ``extend`` as the reader and the streams do."""
    out = Raws()
    bounds = sorted({0, len(raws), *(c % (len(raws) + 1) for c in cuts)})
    for lo, hi in itertools.pairwise(bounds):
        chunk, offsets = bytearray(), []
        for raw in raws[lo:hi]:
            chunk += pad
            offsets.append(len(chunk))
            chunk += raw
        lengths = np.array([len(r) for r in raws[lo:hi]], dtype=np.int64)
        whole = Raws.of(bytes(chunk + pad), np.array(offsets, dtype=np.int64), lengths)
        # every other message, then the rest: a split batch, put back in order by take
        order = np.r_[np.arange(0, hi - lo, 2), np.arange(1, hi - lo, 2)]
        out.extend(whole.take(order).take(np.argsort(order, kind="stable")))
    return out


@pytest.mark.parametrize("msgtype", sorted(CASES))
@settings(max_examples=20, deadline=None, derandomize=True)
@given(data=st.data())
def test_views_into_chunk_buffers_decode_as_bytes_do(msgtype: str, data) -> None:
    """Messages as views into several buffers (``Raws``) give the values and the library calls
    of the same messages as one ``bytes`` each."""
    strategy, texts = CASES[msgtype]
    paths = [parse_path(t) for t in texts]
    messages = data.draw(st.lists(strategy(ROS2, False), min_size=1, max_size=30))
    raws = [bytes(ROS2.serialize_cdr(m, msgtype)) for m in messages]
    cuts = data.draw(st.lists(st.integers(0, 40), max_size=4))
    pad = data.draw(st.binary(max_size=5))
    views = _scattered(raws, cuts, pad)
    assert list(views) == raws
    asked: list[bytes] = []

    def library(raw: bytes) -> object:
        asked.append(raw)
        return ROS2.deserialize_cdr(raw, msgtype)

    expected, n_expected = decode_fields(raws, ROS2, msgtype, "cdr", paths, library)
    from_bytes = list(asked)
    asked.clear()
    values, n_library = decode_fields(views, ROS2, msgtype, "cdr", paths, library)
    np.testing.assert_array_equal(values, expected)
    assert (n_library, asked) == (n_expected, from_bytes)


def test_a_few_messages_do_not_keep_their_large_buffers() -> None:
    """A stream that keeps one message from each of many chunks copies them out rather than
    holding every chunk (the memory a sparse topic would otherwise pin)."""
    kept = Raws()
    for k in range(40):
        chunk = bytes([k]) * (1 << 20)
        kept.extend(Raws.of(chunk, np.array([k], dtype=np.int64), np.array([3], dtype=np.int64)))
    assert list(kept) == [bytes([k]) * 3 for k in range(40)]
    assert len(kept._buffers) < 10
    assert sum(len(b) for b in kept._buffers) < 10 << 20


def test_fast_path_takes_the_contract_types_without_the_library() -> None:
    """A batch of constant-layout messages never touches the library deserialiser."""
    T = ROS2.types
    msgs = [
        T["sensor_msgs/msg/JointState"](
            header=_header(ROS2, False, 10**9 + i, "base"),
            name=[f"j{k}" for k in range(7)],
            position=np.arange(7.0) + i,
            velocity=np.zeros(0),
            effort=np.zeros(0),
        )
        for i in range(500)
    ]
    raws = [bytes(ROS2.serialize_cdr(m, "sensor_msgs/msg/JointState")) for m in msgs]

    def refuse(raw: bytes) -> object:
        raise AssertionError("the library was asked")

    paths = [parse_path(f"position[{k}]") for k in range(7)]
    values, n_library = decode_fields(
        raws, ROS2, "sensor_msgs/msg/JointState", "cdr", paths, refuse
    )
    assert n_library == 0
    np.testing.assert_array_equal(values, np.arange(7.0) + np.arange(500)[:, None])


def test_project_types_resolve_and_missing_fields_are_named() -> None:
    registry = TypeRegistry()
    assert registry.add("preshape_msgs/msg/Intention", "cdr", "", "")
    store = registry.store("cdr")
    assert resolve_path(store, "preshape_msgs/msg/Intention", parse_path("intention")) == "int32"
    with pytest.raises(IngestError, match=r"has no field 'intent'"):
        resolve_path(store, "preshape_msgs/msg/Intention", parse_path("intent"))
    with pytest.raises(IngestError, match=r"is an array"):
        resolve_path(store, "preshape_msgs/msg/Intention", parse_path("log_scores"))
