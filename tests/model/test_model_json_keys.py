"""Issue 29 class 13: a model file that gives a key twice is refused, naming the key."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from preshape.model import GaussianHMM, ModelError, paper_transmat


def _text() -> str:
    model = GaussianHMM([0.5, 0.5], paper_transmat(2), [[1.0, -1.0], [-1.0, 1.0]], [np.eye(2)] * 2)
    return model.to_json()


def test_a_model_file_with_two_means_keys_is_refused(tmp_path: Path) -> None:
    """Issue 29 class 13: a model JSON with two "means" keys is refused naming the key, rather
    than the last one silently winning."""
    text = _text()
    assert GaussianHMM.from_json(text).means_.tolist() == [[1.0, -1.0], [-1.0, 1.0]]
    twice = text.replace('  "means": [', '  "means": [[9.0, 9.0], [9.0, 9.0]],\n  "means": [', 1)
    assert twice.count('"means"') == 2
    path = tmp_path / "hmm.json"
    path.write_text(twice, encoding="utf-8")
    with pytest.raises(ModelError, match=r"hmm\.json: key 'means' is given twice"):
        GaussianHMM.load(path)


def test_a_key_repeated_in_a_nested_object_is_refused() -> None:
    """Issue 29 class 13: the refusal holds at any depth of the document (here inside the
    training record), not only at the top."""
    text = _text().replace('"training": {}', '"training": {"n": 1, "n": 2}')
    assert '"n": 2' in text
    with pytest.raises(ModelError, match="key 'n' is given twice"):
        GaussianHMM.from_json(text, source="m.json")
