"""The real Geomagic recording drives the kinematic WMRA against the tripod (issue 5)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from preshape.cli import main
from preshape.datasets import load_scene
from preshape.model import GaussianHMM, quat_to_matrix, rotation_vector

BAG = "geomagic1_2016-11-29-21-49-47.bag"
TRIAL = "geomagic1_2016-11-29-21-49-47"


def _tripod_model(path: Path) -> None:
    """A two-state model centred on the tripod's desired frames (eq. 1 at each goal)."""
    conf = load_scene("tripod").configurations
    C = conf.alignment_vectors
    z_goal = conf.desired_rotations[:, :, 2]  # the gripper z-axis at each desired frame
    means = z_goal @ C.T  # row j: observation when aligned with configuration j
    covars = np.stack([0.05 * np.eye(2)] * 2)
    hmm = GaussianHMM(
        np.full(2, 0.5), np.array([[0.9, 0.1], [0.1, 0.9]]), means, covars, names=list(conf.names)
    )
    hmm.save(path)


def test_the_real_recording_drives_the_wmra_against_the_tripod(
    shared_data: Path, tmp_path: Path, capsys
) -> None:
    tables, model, out = tmp_path / "tables", tmp_path / "hmm.json", tmp_path / "replay"
    assert (
        main(
            [
                "ingest",
                str(shared_data / BAG),
                "--out",
                str(tables),
                "--topic-map",
                "geomagic",
                "--quiet",
            ]
        )
        == 0
    )
    _tripod_model(model)
    capsys.readouterr()
    argv = [
        "replay",
        TRIAL,
        "--tables",
        str(tables),
        "--model",
        str(model),
        "--out",
        str(out),
        "--scene",
        "tripod",
        "--mode",
        "counterfactual",
    ]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "master-only recording" in printed
    assert "resampled from 100 Hz to 450 Hz" in printed

    trials = pd.read_parquet(out / "trials.parquet")
    assert trials["replay_mode"].tolist() == ["counterfactual"]
    assert trials["status"].tolist() == ["ok"]
    frames = pd.read_parquet(out / "frames.parquet")
    recorded = pd.read_parquet(tables / "trials.parquet")
    span_s = float(recorded["n_frames"].iloc[0] - 1) / float(recorded["rate_hz"].iloc[0])
    assert len(frames) == int(np.floor(span_s * 450.0 + 1e-9)) + 1  # on the 450 Hz clock
    np.testing.assert_allclose(np.diff(frames["t_s"]), 1 / 450.0, rtol=1e-9)

    # the person's stylus motion turned the gripper, and never past a joint limit
    q = quat_to_matrix(frames[[f"gripper_q{c}" for c in "xyzw"]].to_numpy())
    turned = np.degrees(np.linalg.norm(rotation_vector(q[0], q), axis=-1)).max()
    assert turned > 10.0
    assert frames["min_limit_margin_rad"].min() >= 0.0
    # both configurations were considered; the windowed intention is decided after W frames
    assert set(frames["intention"].unique()) <= {-1, 0, 1}
    assert (frames["intention"].iloc[:99] == -1).all()
    assert (frames["intention"].iloc[99:] >= 0).all()
    assert (out / f"{TRIAL}.png").stat().st_size > 10_000
    assert json.loads((out / "run.json").read_text())["scene"] == "tripod"
