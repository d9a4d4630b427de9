"""``preshape train`` on hand-built tables: eqs. 7–8 on the pooled training frames, hold-out,
the recorded-model comparison, and errors that name the file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from preshape.cli import main
from preshape.model.hmm import GaussianHMM
from tests.analysis.fixtures import NAMES, random_study_specs, write_study


def _direct_fit(tables: Path, exclude: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    trials = pd.read_parquet(tables / "trials.parquet")
    frames = pd.read_parquet(tables / "frames.parquet")
    train = trials[(trials["phase"] == "train") & (trials["subject"] != exclude)]
    means, covs = [], []
    for name in NAMES:
        ids = train.loc[train["target"] == name, "trial_id"]
        K = frames.loc[frames["trial_id"].isin(ids), ["obs_0", "obs_1"]].to_numpy()
        mu = K.mean(axis=0)  # eq. 7
        X = K - mu
        means.append(mu)
        covs.append(X.T @ X / len(K))  # eq. 8 (1/tau)
    return np.array(means), np.array(covs)


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("train")
    return write_study(root, random_study_specs(n_subjects=3)).tables


def test_train_fits_eqs_7_and_8_on_the_pooled_training_frames(study: Path, tmp_path: Path) -> None:
    out = tmp_path / "models" / "hmm.json"
    assert main(["train", "--tables", str(study), "--out", str(out), "--ridge", "0"]) == 0
    hmm = GaussianHMM.load(out)
    means, covs = _direct_fit(study)
    assert tuple(hmm.names) == NAMES
    np.testing.assert_allclose(hmm.means_, means, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(hmm.covars_, covs, rtol=1e-10, atol=1e-15)
    np.testing.assert_allclose(hmm.transmat_, [[0.9, 0.1], [0.1, 0.9]])  # eq. 6
    np.testing.assert_allclose(hmm.startprob_, [0.5, 0.5])
    report = json.loads((tmp_path / "models" / "hmm.train.json").read_text())
    assert report["n_trials"] == 3 * 2 * 2
    assert report["model_sha256"] == hmm.sha256()
    assert report["recorded"] is None
    assert report["subjects"] == ["S01", "S02", "S03"]


def test_holdout_subject_is_left_out(study: Path, tmp_path: Path) -> None:
    out = tmp_path / "hmm.json"
    argv = ["train", "--tables", str(study), "--out", str(out), "--ridge", "0"]
    assert main([*argv, "--holdout-subject", "S02"]) == 0
    hmm = GaussianHMM.load(out)
    means, _ = _direct_fit(study, exclude="S02")
    np.testing.assert_allclose(hmm.means_, means, rtol=1e-12)
    report = json.loads((tmp_path / "hmm.train.json").read_text())
    assert report["holdout_subject"] == "S02"
    assert report["subjects"] == ["S01", "S03"]


def test_the_report_says_whether_the_recorded_model_agrees(
    study: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "hmm.json"
    assert main(["train", "--tables", str(study), "--out", str(out)]) == 0
    hmm = GaussianHMM.load(out)
    same = tmp_path / "same.json"
    hmm.save(same)
    assert main(["train", "--tables", str(study), "--out", str(out), "--recorded", str(same)]) == 0
    rec = json.loads((tmp_path / "hmm.train.json").read_text())["recorded"]
    assert rec["agree"] is True
    assert rec["max_abs_diff_all"] == 0.0
    assert "agrees" in capsys.readouterr().out
    other = GaussianHMM(
        hmm.startprob_, hmm.transmat_, hmm.means_ + 0.01, hmm.covars_, names=hmm.names
    )
    shifted = tmp_path / "shifted.json"
    other.save(shifted)
    argv = ["train", "--tables", str(study), "--out", str(out), "--recorded", str(shifted)]
    assert main(argv) == 0
    rec = json.loads((tmp_path / "hmm.train.json").read_text())["recorded"]
    assert rec["agree"] is False
    assert rec["max_abs_diff"]["means"] == pytest.approx(0.01)
    assert rec["max_abs_diff"]["transmat"] == 0.0


def test_counted_transmat_and_errors_name_the_file(
    study: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "hmm.json"
    assert main(["train", "--tables", str(study), "--out", str(out), "--transmat", "counted"]) == 0
    A = GaussianHMM.load(out).transmat_
    assert A[0, 0] > 0.95  # one label per trial: almost no counted transitions
    # issue 28: a path that does not exist and a subject the tables lack are usage errors
    assert main(["train", "--tables", str(tmp_path / "nope"), "--out", str(out)]) == 2
    assert "argument --tables: " in capsys.readouterr().err
    argv = ["train", "--tables", str(study), "--out", str(out), "--holdout-subject", "S99"]
    assert main(argv) == 2
    assert "S99" in capsys.readouterr().err


def test_tables_without_training_trials_are_refused_with_the_reason(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    specs = [s for s in random_study_specs(n_subjects=1) if s.phase != "train"]
    tables = write_study(tmp_path, specs).tables
    assert main(["train", "--tables", str(tables), "--out", str(tmp_path / "hmm.json")]) == 1
    err = capsys.readouterr().err
    assert "no training-phase trials" in err
    assert "['compare', 'test']" in err
    assert not (tmp_path / "hmm.json").exists()
