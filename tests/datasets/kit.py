"""Small study files for the datasets tests."""

from __future__ import annotations

from pathlib import Path

from preshape.datasets.study import STUDIES_DIR

__all__ = ["tiny_study"]


def tiny_study(tmp_path: Path, seed: int = 7, subjects: int = 1) -> Path:
    """``subjects`` subjects, one trial of each kind: two quick lockstep phases."""
    text = (STUDIES_DIR / "smoke.toml").read_text(encoding="utf-8")
    for old, new in (
        ("subjects = 2", f"subjects = {subjects}"),
        ("per_configuration = 2\nstart", "per_configuration = 1\nstart"),
        ("per_configuration = 2\nnear = 1\nfar = 1", "per_configuration = 1\nnear = 1\nfar = 0"),
        ("per_mode_configuration = 2\nchanges = 1", "per_mode_configuration = 1\nchanges = 0"),
        ('modes = ["unassisted", "assisted"]', 'modes = ["assisted"]'),
        ("seed = 7", f"seed = {seed}"),
        ("random_deg = [25.0, 55.0]", "random_deg = [30.0, 45.0]"),
    ):
        assert old in text, old
        text = text.replace(old, new)
    p = tmp_path / f"tiny{seed}-{subjects}.toml"
    p.write_text(text, encoding="utf-8")
    return p
