"""The study fixture itself: what write_study writes follows the table contracts."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from preshape import tables as T
from tests.analysis.fixtures import detection_intention, random_study_specs, write_study


def test_write_study_has_the_contract_schemas(tmp_path: Path) -> None:
    specs = random_study_specs(n_subjects=2)
    w = write_study(tmp_path, specs)
    assert pq.read_schema(w.tables / "trials.parquet").equals(T.TRIALS)
    assert pq.read_schema(w.tables / "frames.parquet").equals(T.frames_schema(2))
    assert pq.read_schema(w.tables / "configurations.parquet").equals(T.CONFIGURATIONS)
    assert pq.read_schema(w.replay / "trials.parquet").equals(T.REPLAY_TRIALS)
    assert pq.read_schema(w.replay / "frames.parquet").equals(T.replay_frames_schema(2))
    trials = pq.read_table(w.tables / "trials.parquet").to_pandas()
    assert len(trials) == len(specs)
    assert set(trials["task"]) == {"knob", "plate", "plate_to_knob", "knob_to_plate"}


def test_detection_intention_is_what_it_says() -> None:
    x = np.asarray(detection_intention(20, 1, 3, wrong_until=12))
    assert (x[:3] == -1).all()
    assert (x[3:8] == 1).all()
    assert (x[8:12] == 0).all()
    assert (x[12:] == 1).all()
