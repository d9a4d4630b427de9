"""The replay MCAP for Foxglove, read back with the official ``mcap`` reader: its frames form one
tf tree (``/omni/pose``'s frame included), the WMRA's URDF and the scene markers are present,
the figure's signals are topics, and the shipped layout opens topics the file has (issue 13)."""

from __future__ import annotations

import itertools
import json
import xml.etree.ElementTree as ET
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from preshape.datasets.recording.foxglove import (
    LAYOUT,
    foxglove_layout,
    write_foxglove_layout,
    write_replay_mcap,
)
from preshape.datasets.trial_log import _LINKS as SYNTH_LINKS
from preshape.replay import Engine
from preshape.replay.omni import MASTER_TO_WMRA
from preshape.replay.urdf import WMRA_JOINTS, WMRA_LINKS
from tests.replay import kit


@pytest.fixture(scope="module")
def mcap_file(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any, int]:
    conf = kit.configurations()
    trials = kit.closed_loop_trials(1, max_duration_s=1.0)
    res = Engine(kit.hmm(conf), conf).run_closed_loop(
        trials, kit.proportional_operator_factory(trials)
    )[0]
    path = tmp_path_factory.mktemp("fox") / "replay.mcap"
    t_ns = 10**18 + np.round(res.frames["t_s"] * 1e9).astype(np.int64)
    write_replay_mcap(
        path, res.frames, t_ns, conf, wmra_table="2014", rate_hz=450.0,
        master_to_wmra=np.array(MASTER_TO_WMRA), metadata={"replay": {"trial_id": res.trial_id}},
        attachments={"hmm.json": b"{}"},
    )  # fmt: skip
    return path, conf, res.n_frames


def _messages(path: Path) -> dict[str, list[Any]]:
    out: dict[str, list[Any]] = defaultdict(list)
    with path.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _schema, channel, _message, decoded in reader.iter_decoded_messages():
            out[channel.topic].append(decoded)
    return out


def test_frames_form_one_tree_with_the_master(mcap_file: tuple[Path, Any, int]) -> None:
    msgs = _messages(mcap_file[0])
    parent: dict[str, str] = {}
    for topic in ("/tf_static", "/tf"):
        for m in msgs[topic]:
            for tr in m.transforms:
                child, par = tr.child_frame_id, tr.header.frame_id
                assert parent.setdefault(child, par) == par, f"{child} has two parents"
    nodes = set(parent) | set(parent.values())
    roots = {n for n in nodes if n not in parent}
    assert roots == {"wmra_base"}
    for n in nodes:  # no cycles: every frame reaches the root
        seen = set()
        while n in parent:
            assert n not in seen
            seen.add(n)
            n = parent[n]
        assert n == "wmra_base"
    used = {m.header.frame_id for t in ("/omni/pose", "/wmra/gripper_pose") for m in msgs[t]}
    used |= {mk.header.frame_id for m in msgs["/scene/markers"] for mk in m.markers}
    assert "omni_base" in used
    assert used <= nodes
    # the arm's chain, with the synthetic logs' tool frame name
    assert [parent[c] for c in WMRA_LINKS[1:]] == list(WMRA_LINKS[:-1])
    assert tuple(SYNTH_LINKS) == WMRA_LINKS
    assert list(msgs["/wmra/joint_states"][0].name) == list(WMRA_JOINTS)


def test_urdf_and_markers_are_present(mcap_file: tuple[Path, Any, int]) -> None:
    msgs = _messages(mcap_file[0])
    conf = mcap_file[1]
    (desc,) = msgs["/robot_description"]
    robot = ET.fromstring(desc.data)
    assert robot.tag == "robot"
    assert [e.get("name") for e in robot.findall("link")] == list(WMRA_LINKS)
    joints = robot.findall("joint")
    assert [(j.find("parent").get("link"), j.find("child").get("link")) for j in joints] == list(
        itertools.pairwise(WMRA_LINKS)
    )
    (array,) = msgs["/scene/markers"]
    kinds = defaultdict(list)
    for mk in array.markers:
        kinds[mk.type].append(mk)
    arrows = kinds[0]
    assert len(arrows) == conf.n
    for mk, c, p in zip(arrows, conf.alignment_vectors, conf.desired_positions_m, strict=True):
        a, b = (np.array([q.x, q.y, q.z]) for q in mk.points)
        np.testing.assert_allclose(a, p, atol=1e-12)
        np.testing.assert_allclose((b - a) / np.linalg.norm(b - a), c / np.linalg.norm(c))
    assert len(kinds[1]) == 1  # the object
    assert sorted(mk.text for mk in kinds[9]) == sorted(conf.names)


def test_signals_are_topics_and_the_layout_opens_them(mcap_file: tuple[Path, Any, int]) -> None:
    path, conf, n = mcap_file
    msgs = _messages(path)
    for name in conf.names:
        assert len(msgs[f"/signals/zC/{name}"]) == n
        assert len(msgs[f"/signals/orientation_error_deg/{name}"]) == n
    omega_i = np.array([m.data for m in msgs["/signals/omega_i"]])
    omega_new = np.array([m.data for m in msgs["/signals/omega_new"]])
    assert omega_i.shape == omega_new.shape == (n,)
    assert np.isfinite(omega_i).all()
    wanted = _layout_topics(foxglove_layout(conf.names))
    assert {f"/signals/zC/{name}" for name in conf.names} <= wanted
    assert wanted <= set(msgs), wanted - set(msgs)


def _layout_topics(layout: dict[str, Any]) -> set[str]:
    """Every topic a layout's panels open (plot paths with quoted topics unquoted)."""
    wanted = set()
    for panel in layout["configById"].values():
        for p in panel.get("paths", []):
            topic = p["value"].rsplit(".", 1)[0]
            wanted.add(json.loads(topic) if topic.startswith('"') else topic)
        wanted |= set(panel.get("topics", {}))
        wanted |= {lay["topic"] for lay in panel.get("layers", {}).values() if "topic" in lay}
    return wanted


def test_the_layout_is_generated_from_the_scenes_configurations(tmp_path: Path) -> None:
    """Issue 28 item 10: the template names no configuration; the layout's z·C and error
    plots have one curve per configuration of the scene, in its order, whatever the names
    (quoted where Foxglove's path syntax needs it), and nothing else is changed."""
    template = LAYOUT.read_text(encoding="utf-8")
    assert "knob" not in template
    assert "plate" not in template
    names = ["mug handle", "pen", 'lid "top"']
    path = tmp_path / "layout.json"
    write_foxglove_layout(path, names)
    layout = json.loads(path.read_text(encoding="utf-8"))
    panels = layout["configById"]
    assert [p["label"] for p in panels["Plot!errors"]["paths"]] == names
    labels = [p["label"] for p in panels["Plot!signals"]["paths"]]
    assert labels == [f"z·C {n}" for n in names] + ["|ω_i| (rad/s)", "|ω_new| (rad/s)"]
    topics = _layout_topics(layout)
    assert {f"/signals/orientation_error_deg/{n}" for n in names} <= topics
    assert '"/signals/zC/mug handle".data' in {p["value"] for p in panels["Plot!signals"]["paths"]}
    base = json.loads(template)
    for key in ("3D!preshape", "RawMessages!intention"):
        assert panels[key] == base["configById"][key]
    assert layout["layout"] == base["layout"]
    again = tmp_path / "again.json"
    write_foxglove_layout(again, names)
    assert again.read_bytes() == path.read_bytes()
