"""The real Geomagic recording drives the kinematic WMRA against the tripod (issue 5), with the
master's orientation smoothed onto the control clock (issue 15)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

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


@pytest.fixture(scope="module")
def ingested(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The real bag ingested once for this module, and the tripod model: (tables, model)."""
    root = tmp_path_factory.mktemp("realdata")
    tables, model = root / "tables", root / "hmm.json"
    argv = ["ingest", str(shared_data / BAG), "--out", str(tables), "--topic-map", "geomagic"]
    assert main([*argv, "--quiet"]) == 0
    _tripod_model(model)
    return tables, model


def _replay(ingested: tuple[Path, Path], out: Path, *extra: str) -> int:
    tables, model = ingested
    argv = ["replay", TRIAL, "--tables", str(tables), "--model", str(model), "--out", str(out)]
    return main([*argv, "--scene", "tripod", "--mode", "counterfactual", *extra])


@pytest.fixture(scope="module")
def replayed(
    ingested: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, str]:
    """The recording replayed once with the default master estimator: (output, printed)."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("replay-auto") / "replay"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert _replay(ingested, out) == 0
    return out, printed.getvalue()


def test_the_real_recording_drives_the_wmra_against_the_tripod(
    ingested: tuple[Path, Path], replayed: tuple[Path, str]
) -> None:
    tables, _ = ingested
    out, printed = replayed
    assert "master-only recording" in printed
    # a 100 Hz stream is below the control rate: the RTS smoother is the default
    assert "resampled from 100 Hz to 450 Hz by rts" in printed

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
    assert (out / f"{TRIAL}_master.png").stat().st_size > 10_000
    run = json.loads((out / "run.json").read_text())
    assert run["scene"] == "tripod"
    estimation = run["master_estimator"]
    assert estimation["requested"] == "auto"
    assert estimation["used"] == {"rts": 1}
    noise = estimation["trials"][TRIAL]["noise"]
    # the Geomagic's gimbal encoders: a measurement noise of the order of a milliradian
    assert 1e-4 < noise["r_rad"] < 5e-3
    assert noise["n_samples"] == int(recorded["n_frames"].iloc[0])
    assert not noise["at_search_bound"]


def test_the_smoothed_master_has_no_steps_at_the_100_hz_sample_boundaries(
    ingested: tuple[Path, Path], replayed: tuple[Path, str], tmp_path: Path, capsys
) -> None:
    speed = {}
    for estimator in ("slerp", "rts"):
        if estimator == "rts":  # the default estimator of a 100 Hz stream: replayed already
            out, printed = replayed
        else:
            out = tmp_path / estimator
            assert _replay(ingested, out, "--master-estimator", estimator) == 0
            printed = capsys.readouterr().out
        assert f"by {estimator}" in printed
        run = json.loads((out / "run.json").read_text())
        assert run["master_estimator"]["used"] == {estimator: 1}
        assert (out / f"{TRIAL}_master.png").is_file()  # a resampled stream: the master figure
        frames = pd.read_parquet(out / "frames.parquet")
        speed[estimator] = np.linalg.norm(frames[[f"omega_i_{c}" for c in "xyz"]], axis=1)
    # slerp's ω_i is constant between samples and jumps at each: its frame-to-frame changes
    # are far larger than the smoothed ω_i's, while the two agree on the motion itself
    tv = {k: float(np.abs(np.diff(v)).sum()) for k, v in speed.items()}
    assert tv["rts"] < 0.5 * tv["slerp"]
    assert np.corrcoef(speed["rts"], speed["slerp"])[0, 1] > 0.8
