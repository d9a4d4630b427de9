"""A replay as an MCAP that opens well in Foxglove: one tf tree, the arm, the scene, the signals.

What :func:`write_replay_mcap` writes (ROS 2 messages, CDR; times on the trial's log clock):

- ``/tf_static`` (``tf2_msgs/TFMessage``, once): ``wmra_base → omni_base``, where the master's
  base is drawn beside the arm (rotated as the master-to-WMRA mapping turns motions; the
  translation :data:`OMNI_BASE_IN_WMRA_M` is only where it is shown), and ``wmra_base →
  scene_object``. So ``/omni/pose`` (frame ``omni_base``) is in the tree.
- ``/tf`` at about 30 Hz: the arm's chain ``wmra_base → wmra_link1 … wmra_link6 → wmra_tool``,
  the same frame names as the synthetic logs' (:data:`replay.urdf.WMRA_LINKS`).
- ``/robot_description`` (``std_msgs/String``, once): the WMRA's URDF, generated from the DH
  table (:func:`replay.urdf.wmra_urdf`), with the same link names; Foxglove's 3D panel draws the
  arm from it and ``/tf``.
- ``/scene/markers`` (``visualization_msgs/MarkerArray``, once): the object, and per grasp
  configuration its desired gripper position, its alignment vector C_j (eq. 1) as an arrow, and
  its name.
- ``/signals/...`` (``std_msgs/Float64`` at the control rate): what the replay figure plots,
  ``/signals/zC/<name>`` (eq. 1), ``/signals/omega_i`` and ``/signals/omega_new`` (|ω|, rad/s,
  eqs. 11–13), ``/signals/orientation_error_deg/<name>``.
- the replay's own topics: ``/omni/pose``, ``/wmra/joint_states``, ``/wmra/gripper_pose``,
  ``/intention``, ``/assist/enabled``; the model as attachment, the replay's metadata.

:func:`foxglove_layout` is the Foxglove layout of such a file (a 3D panel following
``wmra_base`` with the URDF and the markers, a plot of the signals, one of the orientation
errors, the intention): the panels that depend on the scene (a curve of z·C and of the
orientation error per grasp configuration) are generated from the trial's configurations, the
rest comes from the template :data:`LAYOUT`, which names no configuration. ``preshape replay
TRIAL --out-mcap FILE`` writes it beside the run as ``foxglove_layout.json``
(:func:`write_foxglove_layout`); in Foxglove, open the MCAP, then import that file from the
Layouts menu ("Import from file…").
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from preshape.datasets.errors import DatasetError
from preshape.datasets.recording.writer import LogWriter

if TYPE_CHECKING:
    from numpy.typing import NDArray

    from preshape.model import GraspConfigurations

__all__ = [
    "LAYOUT",
    "LAYOUT_NAME",
    "OMNI_BASE_IN_WMRA_M",
    "SIGNALS",
    "TOPICS",
    "foxglove_layout",
    "scene_markers",
    "write_foxglove_layout",
    "write_replay_mcap",
]

#: where the master's base is drawn in the WMRA base frame (m): beside the arm, for display
OMNI_BASE_IN_WMRA_M = (0.0, -0.6, 0.0)
#: the template of the Foxglove layout (:func:`foxglove_layout` adds the configurations' curves)
LAYOUT = Path(__file__).resolve().parent / "foxglove_layout.json"
#: the name of the generated layout beside a replay's MCAP
LAYOUT_NAME = "foxglove_layout.json"

TOPICS = {
    "master_pose": "/omni/pose",
    "joints": "/wmra/joint_states",
    "gripper": "/wmra/gripper_pose",
    "intention": "/intention",
    "assist": "/assist/enabled",
    "tf": "/tf",
    "tf_static": "/tf_static",
    "robot_description": "/robot_description",
    "markers": "/scene/markers",
}
#: the plotted signals' topics (``{name}``: a configuration's name)
SIGNALS = {
    "zC": "/signals/zC/{name}",
    "omega_i": "/signals/omega_i",
    "omega_new": "/signals/omega_new",
    "error": "/signals/orientation_error_deg/{name}",
}

_ARROW, _SPHERE, _CUBE, _TEXT = 0, 2, 1, 9
_COLORS = ((0.0, 0.447, 0.698), (0.902, 0.624, 0.0), (0.0, 0.62, 0.451), (0.8, 0.475, 0.655))


#: a topic that Foxglove's message-path syntax takes unquoted
_PLAIN_TOPIC = re.compile(r"^[A-Za-z0-9_/]+$")


def _plot_path(topic: str, label: str) -> dict[str, Any]:
    """One plotted series: ``topic``'s ``data`` field (the topic quoted when a configuration's
    name puts a space, a dot or a quote in it)."""
    if not _PLAIN_TOPIC.match(topic):
        topic = '"' + topic.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return {"value": f"{topic}.data", "enabled": True, "timestampMethod": "receiveTime",
            "label": label}  # fmt: skip


def foxglove_layout(names: Sequence[str]) -> dict[str, Any]:
    """The Foxglove layout of a replay MCAP of a scene with grasp configurations ``names``.

    The template :data:`LAYOUT` with, per configuration, its z·C curve (eq. 1) in the signal
    plot (before |ω_i| and |ω_new|) and its orientation-error curve in the error plot.

    Raises:
        DatasetError: the template is missing its plots (an edited file).
    """
    layout = json.loads(LAYOUT.read_text(encoding="utf-8"))
    try:
        signals = layout["configById"]["Plot!signals"]
        errors = layout["configById"]["Plot!errors"]
    except (KeyError, TypeError):
        raise DatasetError(f"{LAYOUT}: no Plot!signals and Plot!errors panels") from None
    zc = [_plot_path(SIGNALS["zC"].format(name=n), f"z·C {n}") for n in names]
    signals["paths"] = [*zc, *signals.get("paths", [])]
    errors["paths"] = [_plot_path(SIGNALS["error"].format(name=n), str(n)) for n in names]
    return dict(layout)


def write_foxglove_layout(path: str | os.PathLike[str], names: Sequence[str]) -> None:
    """Write :func:`foxglove_layout` of ``names`` to ``path`` (deterministic JSON, UTF-8); the
    caller puts ``path`` inside its output (the replay's run folder)."""
    text = json.dumps(foxglove_layout(names), indent=2, ensure_ascii=False) + "\n"
    Path(path).write_text(text, encoding="utf-8")


def _default(store: Any, msgtype: str) -> Any:
    """A message of ``msgtype`` with every field at its zero value (strings empty, lists empty)."""
    consts, fields = store.fielddefs[msgtype]
    del consts
    values: dict[str, Any] = {}
    for name, (kind, spec) in fields:
        kind = int(kind)
        if kind == 1:  # base type
            base = spec[0]
            values[name] = "" if base == "string" else (False if base == "bool" else 0)
            if base.startswith("float"):
                values[name] = 0.0
        elif kind == 2:  # message
            values[name] = _default(store, spec)
        elif kind == 3:  # fixed array
            inner, n = spec
            if int(inner[0]) == 1:
                values[name] = np.zeros(n, dtype=np.float64)
            else:
                values[name] = [_default(store, inner[1]) for _ in range(n)]
        else:  # sequence
            inner = spec[0]
            is_bytes = int(inner[0]) == 1 and inner[1][0] == "uint8"
            values[name] = np.zeros(0, dtype=np.uint8) if is_bytes else []
    return store.types[msgtype](**values)


def scene_markers(
    writer: LogWriter,
    t_ns: int,
    configurations: GraspConfigurations,
    object_position_m: NDArray[np.float64] | None,
    frame_id: str = "wmra_base",
    arrow_m: float = 0.12,
) -> Any:
    """The scene as a ``visualization_msgs/MarkerArray``: object, goals, alignment vectors."""
    store = writer.typestore
    T = store.types
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    stamp = T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
    point, color = T["geometry_msgs/msg/Point"], T["std_msgs/msg/ColorRGBA"]
    goals = np.asarray(configurations.desired_positions_m, dtype=np.float64)
    obj = goals.mean(axis=0) if object_position_m is None else np.asarray(object_position_m)
    markers = []

    def marker(ns: str, mid: int, kind: int, rgb: tuple[float, float, float], **kw: Any) -> Any:
        m = _default(store, "visualization_msgs/msg/Marker")
        m.header.stamp, m.header.frame_id = stamp, frame_id
        m.ns, m.id, m.type, m.action = ns, mid, kind, 0
        m.pose.orientation.w = 1.0
        m.color = color(r=rgb[0], g=rgb[1], b=rgb[2], a=1.0)
        m.frame_locked = True
        for k, v in kw.items():
            setattr(m, k, v)
        return m

    o = marker("object", 0, _CUBE, (0.55, 0.55, 0.55))
    o.pose.position = point(x=float(obj[0]), y=float(obj[1]), z=float(obj[2]))
    o.scale.x = o.scale.y = o.scale.z = 0.06
    o.color.a = 0.6
    markers.append(o)
    for j, name in enumerate(configurations.names):
        rgb = _COLORS[j % len(_COLORS)]
        p = goals[j]
        c = np.asarray(configurations.alignment_vectors[j], dtype=np.float64)
        g = marker("desired gripper position", j, _SPHERE, rgb)
        g.pose.position = point(x=float(p[0]), y=float(p[1]), z=float(p[2]))
        g.scale.x = g.scale.y = g.scale.z = 0.02
        a = marker("alignment vector C (eq. 1)", j, _ARROW, rgb)
        tip = p + arrow_m * c / np.linalg.norm(c)
        a.points = [point(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                    point(x=float(tip[0]), y=float(tip[1]), z=float(tip[2]))]  # fmt: skip
        a.scale.x, a.scale.y, a.scale.z = 0.008, 0.016, 0.02
        label = marker("configuration name", j, _TEXT, rgb, text=str(name))
        label.pose.position = point(x=float(tip[0]), y=float(tip[1]), z=float(tip[2]) + 0.02)
        label.scale.z = 0.03
        markers += [g, a, label]
    return T["visualization_msgs/msg/MarkerArray"](markers=markers)


def _static_tf(writer: LogWriter, t_ns: int, master_to_wmra: NDArray[np.float64], obj: Any) -> None:
    from preshape.model import matrix_to_quat

    q_omni = matrix_to_quat(np.asarray(master_to_wmra, dtype=np.float64)[None])[0]
    p = np.array([[OMNI_BASE_IN_WMRA_M, obj]], dtype=np.float64)
    q = np.array([[q_omni, (0.0, 0.0, 0.0, 1.0)]], dtype=np.float64)
    writer.write_tf(
        TOPICS["tf_static"], [t_ns], ["wmra_base", "wmra_base"], ["omni_base", "scene_object"], p, q
    )


def write_replay_mcap(
    path: str | os.PathLike[str],
    frames: Mapping[str, NDArray[Any]],
    t_ns: NDArray[np.int64],
    configurations: GraspConfigurations,
    *,
    wmra_table: str,
    rate_hz: float,
    master_to_wmra: NDArray[np.float64],
    metadata: Mapping[str, Mapping[str, str]],
    attachments: Mapping[str, bytes],
    object_position_m: NDArray[np.float64] | None = None,
) -> None:
    """Write one replayed trial as an MCAP for Foxglove (see the module docstring).

    Args:
        path: the ``.mcap`` file.
        frames: the replay's per-frame arrays (``TrialResult.frames``).
        t_ns: (T,) log time of each frame.
        configurations: the trial's grasp configurations.
        wmra_table: the arm's DH table (URDF and ``/tf``).
        rate_hz: the control rate (``/tf`` is thinned to about 30 Hz).
        master_to_wmra: (3, 3) the rotation taking master-frame motion to the WMRA frame.
        metadata: named string maps (the replay's mode, model hash, configuration).
        attachments: named blobs (the model).
        object_position_m: the object's position in the WMRA base frame (default: the
            centroid of the desired gripper positions).

    Raises:
        DatasetError: a writer failure (names the file).
    """
    from preshape.model import matrix_to_quat
    from preshape.replay.frame_math import quat_angle
    from preshape.replay.urdf import WMRA_JOINTS, WMRA_LINKS, wmra_urdf
    from preshape.replay.wmra import WMRA

    f = frames
    n = len(t_ns)
    if n == 0:
        raise DatasetError(f"{path}: no frames to write")
    vec = {
        k: np.stack([np.asarray(f[f"{k}_{c}"]) for c in "xyz"], axis=1)
        for k in ("omega_i", "omega_new")
    }
    q = np.stack([np.asarray(f[f"q_{j}"], dtype=np.float64) for j in range(7)], axis=1)
    gp = np.stack([f[f"gripper_p{c}"] for c in "xyz"], axis=1)
    gq = np.stack([f[f"gripper_q{c}"] for c in "xyzw"], axis=1)
    mp = np.stack([f[f"master_p{c}"] for c in "xyz"], axis=1)
    mq = np.stack([f[f"master_q{c}"] for c in "xyzw"], axis=1)
    every = max(1, round(rate_hz / 30.0))
    sub = np.arange(0, n, every)
    links = WMRA(wmra_table).link_frames(q[sub])  # (S, 8, 4, 4), mm
    R_par, R_ch = links[:, :-1, :3, :3], links[:, 1:, :3, :3]
    R_rel = np.swapaxes(R_par, -1, -2) @ R_ch
    p_rel = np.einsum("slji,slj->sli", R_par, links[:, 1:, :3, 3] - links[:, :-1, :3, 3]) / 1000.0
    goals = np.asarray(configurations.desired_positions_m, dtype=np.float64)
    obj = goals.mean(axis=0) if object_position_m is None else np.asarray(object_position_m)
    desired_q = matrix_to_quat(np.asarray(configurations.desired_rotations))
    t0 = int(t_ns[0])
    with LogWriter(path, "mcap", metadata=metadata, attachments=attachments) as w:
        _static_tf(w, t0, master_to_wmra, obj)
        w.write_message(
            TOPICS["robot_description"], "std_msgs/msg/String", t0,
            w.typestore.types["std_msgs/msg/String"](data=wmra_urdf(wmra_table)),
        )  # fmt: skip
        w.write_message(
            TOPICS["markers"], "visualization_msgs/msg/MarkerArray", t0,
            scene_markers(w, t0, configurations, obj),
        )  # fmt: skip
        w.write_pose_stamped(TOPICS["master_pose"], t_ns, "omni_base", mp, mq)
        w.write_joint_states(TOPICS["joints"], t_ns, list(WMRA_JOINTS), q)
        w.write_pose_stamped(TOPICS["gripper"], t_ns, "wmra_base", gp, gq)
        w.write_intention(
            TOPICS["intention"],
            t_ns,
            f["online_state"],
            f["intention"],
            f["assist_active"],
            np.nan_to_num(np.asarray(f["online_log_scores"]), nan=0.0),
        )
        w.write_bool(TOPICS["assist"], t_ns, f["assist_enabled"])
        w.write_tf(TOPICS["tf"], t_ns[sub], WMRA_LINKS[:-1], WMRA_LINKS[1:], p_rel,
                   matrix_to_quat(R_rel))  # fmt: skip
        for j, name in enumerate(configurations.names):
            w.write_float64(SIGNALS["zC"].format(name=name), t_ns, f[f"obs_{j}"])
            err = quat_angle(gq, np.broadcast_to(desired_q[j], gq.shape))
            w.write_float64(SIGNALS["error"].format(name=name), t_ns, np.degrees(err))
        for key in ("omega_i", "omega_new"):
            w.write_float64(SIGNALS[key], t_ns, np.linalg.norm(vec[key], axis=1))
