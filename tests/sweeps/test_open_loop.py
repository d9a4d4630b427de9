"""An open-loop sweep on hand-built ingested tables: a labelled counterfactual whose detection
metrics equal those of the engine run directly with each point's setting."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from preshape.io import atomic_write_parquet
from preshape.model import GaussianHMM, GraspConfigurations
from preshape.model.rotations import exp_map, matrix_to_quat
from preshape.replay.engine import Engine
from preshape.replay.omni import MASTER_TO_WMRA
from preshape.replay.types import EngineConfig, OpenLoopTrial
from preshape.replay.wmra import WMRA
from preshape.sweeps import load_results, parse_sweep
from preshape.sweeps.metrics import frames_to_detection, target_per_frame
from preshape.sweeps.runner import prepare, run_sweep
from preshape.sweeps.setting import diagonal_transmat
from preshape.tables import CONFIGURATIONS, TRIALS, frames_schema

RATE = 450.0
N_FRAMES = 300
# (trial id, target, rotation of the gripper toward it, mode)
TRIALS_SPEC = [
    ("S01-test-000", "knob", "assisted"),
    ("S01-test-001", "plate", "unassisted"),
    ("S02-test-000", "plate", "assisted"),
]
#: a trial whose log lost the stylus orientation and the device joints: it fails alone
BROKEN = ("S03-test-000", "knob", "assisted")


def _scene() -> tuple[GraspConfigurations, dict[str, np.ndarray]]:
    wmra = WMRA()
    R0 = wmra.fk(wmra.ready_pose)[:3, :3]
    turns = {"knob": np.array([0.15, 0.1, 0.7]), "plate": np.array([-0.1, 0.25, -0.7])}
    R = np.stack([exp_map(turns[k]) @ R0 for k in ("knob", "plate")])
    conf = GraspConfigurations.from_desired_frames(
        ["knob", "plate"], R, np.array([[0.55, -0.45, 0.48]] * 2)
    )
    return conf, turns


def _hmm(conf: GraspConfigurations) -> GaussianHMM:
    z = conf.desired_rotations[:, :, 2]
    means = z @ conf.alignment_vectors.T  # eq. 1 at each desired frame
    covars = np.stack([np.eye(2) * 0.02] * 2)
    return GaussianHMM([0.5, 0.5], diagonal_transmat(2, 0.9), means, covars, names=conf.names)


def _stylus(turn: np.ndarray, rate_scale: float) -> np.ndarray:
    """Stylus orientations turning so the (unscaled) gripper follows ``turn`` in 2 s."""
    axis_master = MASTER_TO_WMRA.T @ turn
    t = np.arange(N_FRAMES) / RATE
    frac = np.minimum(t / 2.0, 1.0) * rate_scale
    return exp_map(np.outer(frac, axis_master))


def _write_tables(root: Path, conf: GraspConfigurations, turns: dict[str, np.ndarray]) -> None:
    ready = WMRA().ready_pose
    trial_rows, frame_parts, conf_rows = [], [], []
    for k, (tid, target, mode) in enumerate([*TRIALS_SPEC, BROKEN]):
        R = _stylus(turns[target], 0.9 + 0.05 * k)
        q = matrix_to_quat(R)
        if tid == BROKEN[0]:
            q[:] = np.nan
        cols: dict[str, object] = {name: [None] * N_FRAMES for name in frames_schema(2).names}
        cols.update(
            trial_id=[tid] * N_FRAMES,
            frame=list(range(N_FRAMES)),
            t_s=(np.arange(N_FRAMES) / RATE).tolist(),
            clutch=[False] * N_FRAMES,
            assist_enabled=[True] * N_FRAMES,
            logged_state=[-1] * N_FRAMES,
            logged_intention=[-1] * N_FRAMES,
        )
        for j, c in enumerate("xyzw"):
            cols[f"master_q{c}"] = [None if np.isnan(v) else v for v in q[:, j]]
        for j, c in enumerate("xyz"):
            cols[f"master_p{c}"] = np.full(N_FRAMES, 0.01 * j).tolist()
        for j in range(7):
            cols[f"q_{j}"] = np.full(N_FRAMES, ready[j]).tolist()
        frame_parts.append(pa.table(cols, schema=frames_schema(2)))
        row = dict.fromkeys(TRIALS.names)
        row.update(
            trial_id=tid,
            study="hand",
            subject=tid[:3],
            trial_index=k,
            phase="test",
            mode=mode,
            target=target,
            task=target,
            start_kind="near",
            n_frames=N_FRAMES,
            rate_hz=RATE,
            completed=True,
            has_arm=True,
            quality_flags="",
        )
        trial_rows.append(row)
        dq = matrix_to_quat(conf.desired_rotations)
        for j, name in enumerate(conf.names):
            c, p = conf.alignment_vectors[j], conf.desired_positions_m[j]
            conf_rows.append(
                {
                    "trial_id": tid,
                    "index": j,
                    "name": name,
                    "cx": c[0],
                    "cy": c[1],
                    "cz": c[2],
                    "px": p[0],
                    "py": p[1],
                    "pz": p[2],
                    "qx": dq[j, 0],
                    "qy": dq[j, 1],
                    "qz": dq[j, 2],
                    "qw": dq[j, 3],
                }
            )
    atomic_write_parquet(root / "trials.parquet", pa.Table.from_pylist(trial_rows, TRIALS))
    atomic_write_parquet(root / "frames.parquet", pa.concat_tables(frame_parts))
    atomic_write_parquet(
        root / "configurations.parquet", pa.Table.from_pylist(conf_rows, CONFIGURATIONS)
    )


@pytest.fixture(scope="module")
def swept(tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("tables")
    conf, turns = _scene()
    _write_tables(root, conf, turns)
    hmm = _hmm(conf)
    (root / "hmm.json").write_text(hmm.to_json())
    spec = parse_sweep(
        f"""
[sweep]
name = "open"
tables = "{root}"
model = "{root / "hmm.json"}"
batch_size = 2
[grid]
window = [10, 100]
s_up = [3.0]
"""
    )
    plan = prepare(spec)
    out = tmp_path_factory.mktemp("out")
    run_sweep(plan, out, executor="sequential", progress=False)
    return plan, load_results(out), conf, hmm, root


def test_open_loop_rows_are_labelled_and_detected(swept):
    plan, res, *_ = swept
    assert plan.trials_per_point == 4
    broken = res["trial_id"] == BROKEN[0]
    assert (res.loc[broken, "status"] == "failed").all()
    assert res.loc[broken, "error"].str.contains("cannot be derived").all()
    good = res[~broken]
    assert (good["status"] == "ok").all(), good["error"].tolist()
    assert (res["kind"] == "open-loop").all()
    assert res["duration_assisted_s"].isna().all()  # no completion time in open loop
    assert good["detected"].all()


def test_detection_matches_the_engine_run_directly(swept):
    plan, res, conf, hmm, _ = swept
    _, turns = _scene()
    for point in plan.points:
        cfg = EngineConfig(window=point.params["window"], s_up=point.params["s_up"])
        engine = Engine(hmm, conf, cfg)
        trials = []
        for k, (tid, target, mode) in enumerate(TRIALS_SPEC):
            R = _stylus(turns[target], 0.9 + 0.05 * k)
            p = np.tile(np.array([0.0, 0.01, 0.02]), (N_FRAMES, 1))
            q0 = WMRA().ready_pose
            trials.append(
                OpenLoopTrial(
                    tid,
                    q0,
                    R,
                    p,
                    np.zeros(N_FRAMES, bool),
                    np.ones(N_FRAMES, bool),
                    mode == "assisted",
                )
            )
        direct = engine.run_open_loop(trials, "counterfactual")
        got = res[(res["point_hash"] == point.hash) & (res["trial_id"] != BROKEN[0])]
        got = got.sort_values("trial")
        for (tid, target, _), r, (_, row) in zip(TRIALS_SPEC, direct, got.iterrows(), strict=True):
            assert row["trial_id"] == tid
            tgt = target_per_frame(r.n_frames, RATE, conf.index(target), [])
            assert row["frames_to_detection"] == frames_to_detection(r.frames["intention"], tgt)
    ok = res[res["status"] == "ok"]
    short, long_ = (ok[ok["point_hash"] == p.hash] for p in plan.points)
    assert (
        short["frames_to_detection"].to_numpy() <= long_["frames_to_detection"].to_numpy()
    ).all()


def test_open_loop_report_is_labelled_counterfactual(swept, tmp_path: Path):
    from preshape.sweeps.report import write_sweep_report

    plan, *_ = swept
    out = tmp_path / "out"
    run_sweep(plan, out, executor="sequential", progress=False)
    text = write_sweep_report(out, tmp_path / "rep").read_text()
    assert "labelled counterfactual" in text
    assert "## Best settings (by median frames to detection)" in text
    assert "saving %" not in text  # no saving without the user's reaction
    assert (tmp_path / "rep" / "figures" / "detection_latency.png").is_file()
