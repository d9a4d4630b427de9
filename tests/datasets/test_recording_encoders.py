"""The vectorised encoders give byte for byte what rosbags' serialisers give, message by message.

rosbags' generated ``serialize_cdr`` / ``serialize_ros1`` are the independent reference: random
messages of every fixed-layout type of the log contract (hypothesis) are serialised both ways.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from preshape.datasets.errors import DatasetError
from preshape.datasets.recording import encoders, msgs

ENCODINGS = ("cdr", "ros1")
NS = 1_000_000_000

names_st = st.text(
    alphabet=st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"),
    max_size=9,
)


def _store(encoding: str):
    return msgs.typestore(2 if encoding == "cdr" else 1)


def _serialize(encoding: str, msg: object) -> bytes:
    store = _store(encoding)
    fn = store.serialize_cdr if encoding == "cdr" else store.serialize_ros1
    return bytes(fn(msg, msg.__msgtype__))


def _header(encoding: str, stamp_ns: int, frame_id: str, seq: int = 0) -> object:
    types = _store(encoding).types
    sec, nsec = divmod(int(stamp_ns), NS)
    stamp = types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
    if encoding == "ros1":
        return types["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id=frame_id)
    return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)


@st.composite
def batches(draw: st.DrawFn, width: int) -> tuple[str, np.ndarray, np.ndarray, np.random.Generator]:
    """An encoding, n stamps (within the encoding's time range), and a seeded generator."""
    encoding = draw(st.sampled_from(ENCODINGS))
    n = draw(st.integers(1, 4))
    top = 2**31 * NS - 1
    stamps = np.array(draw(st.lists(st.integers(0, top), min_size=n, max_size=n)), np.int64)
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    values = rng.normal(scale=draw(st.sampled_from([1e-300, 1.0, 1e300])), size=(n, width))
    return encoding, stamps, values, rng


def _vec(types: dict, name: str, v: np.ndarray) -> object:
    return types[name](*map(float, v))


@settings(max_examples=40, deadline=None)
@given(batches(7), names_st)
def test_pose_stamped_equals_rosbags(batch, frame_id):
    encoding, stamps, values, _ = batch
    seq = np.arange(len(stamps)) + 5
    rows = encoders.encode_pose_stamped(
        encoding, stamps, frame_id, values[:, :3], values[:, 3:], seq=seq
    )
    types = _store(encoding).types
    for i, t in enumerate(stamps):
        pose = types["geometry_msgs/msg/Pose"](
            position=_vec(types, "geometry_msgs/msg/Point", values[i, :3]),
            orientation=_vec(types, "geometry_msgs/msg/Quaternion", values[i, 3:]),
        )
        msg = types["geometry_msgs/msg/PoseStamped"](
            header=_header(encoding, t, frame_id, int(seq[i])), pose=pose
        )
        assert rows[i].tobytes() == _serialize(encoding, msg)


@settings(max_examples=40, deadline=None)
@given(
    batches(0),
    st.lists(names_st, max_size=8),
    st.integers(0, 8),
    st.integers(0, 8),
    names_st,
)
def test_joint_state_equals_rosbags(batch, names, k_vel, k_eff, frame_id):
    encoding, stamps, _, rng = batch
    n = len(stamps)
    position = rng.normal(size=(n, len(names)))
    velocity = rng.normal(size=(n, k_vel))
    effort = rng.normal(size=(n, k_eff)) if k_eff else None
    rows = encoders.encode_joint_state(
        encoding, stamps, frame_id, names, position, velocity, effort, seq=np.arange(n)
    )
    types = _store(encoding).types
    for i, t in enumerate(stamps):
        msg = types["sensor_msgs/msg/JointState"](
            header=_header(encoding, t, frame_id, i),
            name=list(names),
            position=position[i],
            velocity=velocity[i],
            effort=effort[i] if effort is not None else np.zeros(0),
        )
        assert rows[i].tobytes() == _serialize(encoding, msg)


@settings(max_examples=20, deadline=None)
@given(st.sampled_from(ENCODINGS), st.lists(st.booleans(), min_size=1, max_size=6))
def test_bool_equals_rosbags(encoding, values):
    rows = encoders.encode_bool(encoding, np.array(values))
    types = _store(encoding).types
    for i, v in enumerate(values):
        assert rows[i].tobytes() == _serialize(encoding, types["std_msgs/msg/Bool"](data=v))


@settings(max_examples=40, deadline=None)
@given(batches(0), st.integers(0, 6), st.integers(0, 6), names_st)
def test_joy_equals_rosbags(batch, k_buttons, k_axes, frame_id):
    encoding, stamps, _, rng = batch
    n = len(stamps)
    buttons = rng.integers(-(2**31), 2**31 - 1, size=(n, k_buttons), dtype=np.int64)
    axes = rng.normal(size=(n, k_axes)).astype(np.float32) if k_axes else None
    rows = encoders.encode_joy(encoding, stamps, frame_id, buttons, axes, seq=np.arange(n))
    types = _store(encoding).types
    for i, t in enumerate(stamps):
        msg = types["sensor_msgs/msg/Joy"](
            header=_header(encoding, t, frame_id, i),
            axes=axes[i] if axes is not None else np.zeros(0, np.float32),
            buttons=buttons[i].astype(np.int32),
        )
        assert rows[i].tobytes() == _serialize(encoding, msg)


@settings(max_examples=40, deadline=None)
@given(batches(0), st.integers(0, 6), names_st)
def test_intention_equals_rosbags(batch, n_states, frame_id):
    encoding, stamps, _, rng = batch
    n = len(stamps)
    online = rng.integers(-1, max(n_states, 1), n)
    intention = rng.integers(-1, max(n_states, 1), n)
    active = rng.integers(0, 2, n).astype(bool)
    scores = rng.normal(size=(n, n_states))
    rows = encoders.encode_intention(
        encoding, stamps, frame_id, online, intention, active, scores, seq=np.arange(n)
    )
    types = _store(encoding).types
    for i, t in enumerate(stamps):
        msg = types["preshape_msgs/msg/Intention"](
            header=_header(encoding, t, frame_id, i),
            online_state=int(online[i]),
            intention=int(intention[i]),
            assist_active=bool(active[i]),
            log_scores=scores[i],
        )
        assert rows[i].tobytes() == _serialize(encoding, msg)


@settings(max_examples=30, deadline=None)
@given(batches(0), st.lists(st.tuples(names_st, names_st), max_size=5))
def test_tf_equals_rosbags(batch, frames):
    encoding, stamps, _, rng = batch
    n, n_links = len(stamps), len(frames)
    parents, children = [f[0] for f in frames], [f[1] for f in frames]
    p = rng.normal(size=(n, n_links, 3))
    q = rng.normal(size=(n, n_links, 4))
    rows = encoders.encode_tf(encoding, stamps, parents, children, p, q)
    types = _store(encoding).types
    for i, t in enumerate(stamps):
        transforms = [
            types["geometry_msgs/msg/TransformStamped"](
                header=_header(encoding, t, parents[j]),
                child_frame_id=children[j],
                transform=types["geometry_msgs/msg/Transform"](
                    translation=_vec(types, "geometry_msgs/msg/Vector3", p[i, j]),
                    rotation=_vec(types, "geometry_msgs/msg/Quaternion", q[i, j]),
                ),
            )
            for j in range(n_links)
        ]
        msg = types["tf2_msgs/msg/TFMessage"](transforms=transforms)
        assert rows[i].tobytes() == _serialize(encoding, msg)


def test_ros1_md5_of_standard_types_match_ros():
    # md5sums published by ROS 1 (rosmsg md5): an independent check of the definition texts
    assert msgs.ros1_definition("geometry_msgs/msg/PoseStamped")[1] == (
        "d3812c3cbc69362b77dc0b19b345f8f5"
    )
    assert msgs.ros1_definition("sensor_msgs/msg/JointState")[1] == (
        "3066dcd76a6cfaef579bd0f34173e9fd"
    )
    assert msgs.ros1_definition("tf2_msgs/msg/TFMessage")[1] == "94810edda583a504dfda3829e70d7eec"


def test_custom_definitions_embed_their_dependencies():
    text, _ = msgs.ros2_definition("preshape_msgs/msg/GraspConfigurations")
    for dep in ("std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Vector3"):
        assert f"MSG: {dep}\n" in text
    ros1_text, md5 = msgs.ros1_definition("preshape_msgs/msg/Intention")
    assert "uint32 seq" in ros1_text
    assert len(md5) == 32


def test_stamp_outside_the_time_field_is_refused():
    with pytest.raises(DatasetError, match=r"header\.stamp"):
        encoders.encode_pose_stamped(
            "cdr", np.array([2**31 * NS]), "base", np.zeros((1, 3)), np.zeros((1, 4))
        )
    with pytest.raises(DatasetError, match=r"pose\.position"):
        encoders.encode_pose_stamped(
            "cdr", np.array([0]), "base", np.zeros((1, 2)), np.zeros((1, 4))
        )


def test_integer_fields_refuse_values_that_do_not_fit():
    t = np.array([0, 1])
    with pytest.raises(DatasetError, match="online_state"):
        encoders.encode_intention("cdr", t, "", [0, 2**31], [0, 0], [True, False], np.zeros((2, 2)))
    with pytest.raises(DatasetError, match="intention"):
        encoders.encode_intention("ros1", t, "", [0, 1], [0.5, 0], [True, False], np.zeros((2, 2)))
    with pytest.raises(DatasetError, match="buttons"):
        encoders.encode_joy("cdr", t, "", np.array([[0], [2**31]]))


def test_non_numeric_field_values_are_refused_naming_the_field():
    """numpy would parse "1.5" into a float field silently, and raise a bare ValueError on a
    ragged list; both are DatasetErrors that name the field."""
    t = np.array([0, 1])
    with pytest.raises(DatasetError, match=r"pose\.position: expected numbers"):
        encoders.encode_pose_stamped("cdr", t, "b", [["1.5", "0", "0"]] * 2, np.zeros((2, 4)))
    with pytest.raises(DatasetError, match="position: expected an array of numbers"):
        encoders.encode_joint_state("cdr", t, "", ["a", "b"], [[0.0], [1.0, 2.0]])
    with pytest.raises(DatasetError, match="buttons: expected numbers"):
        encoders.encode_joy("ros1", t, "", [["1"], ["0"]])
    with pytest.raises(DatasetError, match="data: expected numbers"):
        encoders.encode_bool("cdr", np.array(["yes", ""]))
