"""From a point to the online system: the code fingerprint in every point's hash, and A swapped
into the study's model with everything else kept."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import numpy as np
import pytest

from preshape.model import GaussianHMM
from preshape.sweeps import SweepError, setting
from preshape.sweeps.setting import code_fingerprint, diagonal_transmat, hmm_for_point

EMPTY = hashlib.sha256().hexdigest()


def _copy_sources(kind: str, to: Path) -> None:
    root = Path(setting.__file__).resolve().parents[1]
    for rel in setting._SOURCES[kind]:
        src, dst = root / rel, to / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.is_dir():
            shutil.copytree(src, dst, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(src, dst)


def test_the_fingerprint_hashes_the_code_a_sweep_runs():
    closed, opened = code_fingerprint("closed-loop"), code_fingerprint("open-loop")
    assert EMPTY not in (closed, opened)  # it found its files
    assert closed != opened


def test_the_fingerprint_is_of_the_sources_wherever_installed_and_changes_with_them(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    here = code_fingerprint("open-loop")
    _copy_sources("open-loop", tmp_path)
    monkeypatch.setattr(setting, "_stages_root", lambda: tmp_path)
    assert code_fingerprint("open-loop") == here  # paths relative to the stages' folder
    metrics = tmp_path / "sweeps" / "metrics.py"
    metrics.write_text(metrics.read_text() + "\n# an edit\n")
    assert code_fingerprint("open-loop") != here


def test_a_missing_source_is_refused_not_left_out(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    _copy_sources("open-loop", tmp_path)
    (tmp_path / "sweeps" / "open_loop.py").unlink()
    monkeypatch.setattr(setting, "_stages_root", lambda: tmp_path)
    with pytest.raises(SweepError, match=r"open_loop.py: a source of the open-loop sweep's code"):
        code_fingerprint("open-loop")


def test_a_point_swaps_a_into_the_model_and_keeps_everything_else():
    means = np.array([[0.9, -0.2], [-0.1, 0.8]])
    covars = np.stack([np.eye(2) * 0.05, np.eye(2) * 0.07])
    hmm = GaussianHMM(
        [0.5, 0.5],
        diagonal_transmat(2, 0.9),
        means,
        covars,
        names=("knob", "plate"),
        ridge=1e-4,
        n_train=(7, 5),
        transmat_source="paper",
        training={"study": "smoke"},
    )
    got = hmm_for_point(hmm, {"transmat_diagonal": 0.75})
    np.testing.assert_array_equal(got.transmat_, [[0.75, 0.25], [0.25, 0.75]])  # eq. 6
    assert got.transmat_source_ == "given"
    assert (got.names, got.ridge_, got.n_train_, got.training_) == (
        hmm.names,
        hmm.ridge_,
        hmm.n_train_,
        hmm.training_,
    )
    np.testing.assert_array_equal(got.means_, hmm.means_)
    np.testing.assert_array_equal(got.covars_, hmm.covars_)
    np.testing.assert_array_equal(got.startprob_, hmm.startprob_)
