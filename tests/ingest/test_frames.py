"""Alignment onto the control-frame clock: sample-and-hold for booleans and integers, linear
for positions and joints, nearest for quaternions, within a tolerance; slicing a long trial
into row groups changes nothing."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
from scipy.spatial.transform import Rotation

from preshape.ingest.frames import AlignedStream, estimate_rate_hz, iter_frames
from preshape.tables import frames_schema


def _streams(rng: np.random.Generator):
    clock = 1_000_000_000 + np.arange(0, 400) * 2_222_222  # 450 Hz
    slow = 1_000_000_000 + 1_000_000 + np.arange(0, 90) * 10_000_000  # 100 Hz, offset 1 ms
    late = clock[150:]  # starts late
    quats = Rotation.random(len(slow), random_state=3).as_quat()
    streams = {
        "master_pose": (
            "pose",
            AlignedStream(
                slow,
                {
                    "px": rng.normal(size=len(slow)),
                    "py": rng.normal(size=len(slow)),
                    "pz": rng.normal(size=len(slow)),
                    **{c: quats[:, k] for k, c in enumerate(("qx", "qy", "qz", "qw"))},
                },
            ),
        ),
        "clutch": ("bool", AlignedStream(slow, {"value": (rng.random(len(slow)) < 0.5) * 1.0})),
        "intention": (
            "intention",
            AlignedStream(late, {"intention": rng.integers(-1, 2, len(late)).astype(float)}),
        ),
    }
    return clock, slow, late, streams


def _table(clock, streams, rows_per_group=65_536) -> pa.Table:
    return pa.concat_tables(
        list(iter_frames("T", clock, streams, None, 0, rows_per_group=rows_per_group))
    )


def test_alignment_rules_against_direct_references() -> None:
    rng = np.random.default_rng(0)
    clock, slow, _, streams = _streams(rng)
    f = _table(clock, streams).to_pandas()
    pose = streams["master_pose"][1].columns
    inside = (clock >= slow[0] - 15_000_000) & (clock <= slow[-1] + 15_000_000)
    expected_px = np.interp(clock.astype(float), slow.astype(float), pose["px"])
    np.testing.assert_allclose(f.master_px[inside], expected_px[inside], rtol=1e-12)
    assert f.master_px[~inside].isna().all()
    nearest = np.abs(clock[:, None] - slow[None, :]).argmin(axis=1)
    np.testing.assert_array_equal(f.master_qw[inside], pose["qw"][nearest][inside])
    # sample-and-hold: the last clutch sample at or before each frame, not pressed before it
    clutch = streams["clutch"][1].columns["value"]
    for i, t in enumerate(clock):
        before = np.flatnonzero(slow <= t)
        assert f.clutch[i] == (bool(clutch[before[-1]]) if len(before) else False)
    assert f.clutch.notna().all()
    assert not f.assist_enabled.any()  # no toggle stream: off
    # integers: -1 before the stream starts
    assert (f.logged_intention[:150] == -1).all()
    np.testing.assert_array_equal(
        f.logged_intention[150:], streams["intention"][1].columns["intention"].astype(int)
    )
    assert f.t_s.iloc[-1] == (len(clock) - 1) / estimate_rate_hz(clock)


def test_slicing_into_row_groups_changes_nothing() -> None:
    rng = np.random.default_rng(1)
    clock, _, _, streams = _streams(rng)
    whole = _table(clock, streams)
    sliced = list(iter_frames("T", clock, streams, None, 0, rows_per_group=37))
    assert [len(t) for t in sliced[:-1]] == [37] * (len(sliced) - 1)
    assert pa.concat_tables(sliced).equals(whole)
    assert whole.schema.equals(frames_schema(0))


def test_recorded_rate() -> None:
    t = 5 + np.round(np.arange(1000) * 1e9 / 450.0).astype(np.int64)
    assert estimate_rate_hz(t) == 450.0
    assert np.isnan(estimate_rate_hz(t[:1]))
