"""The report's figure manifest, ``figures/figures.json``: what was drawn, with its captions.

Apart from the drawing (:mod:`analysis.figures`, matplotlib), so that writing the page
(``preshape report --no-figures``, the report stage of ``make analysis``) reads what the
figures stage drew without importing a plotting library.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from preshape.analysis.errors import AnalysisError
from preshape.io import safe_component

__all__ = ["MANIFEST", "FigureInfo", "read_manifest", "trial_figure_name"]

#: the manifest's path under the report folder
MANIFEST = Path("figures") / "figures.json"


@dataclass(frozen=True)
class FigureInfo:
    """One figure: its stem under ``figures/``, a title, the caption (says what bars are), its
    files under ``figures/`` and the data behind it (paths relative to the report folder)."""

    name: str
    title: str
    caption: str
    files: tuple[str, ...]
    data: tuple[str, ...] = field(default=())


def trial_figure_name(trial_id: str) -> str:
    """The file name of a trial's figure under ``figures/trials/``: trial ids come from logs,
    so anything but ``[A-Za-z0-9_.-]`` (and a leading dot or dash) becomes ``_``, and an id
    too long for a file name is cut with a hash of the whole id (:func:`safe_component`), so
    two ids that differ after the cut get two figures."""
    return safe_component(trial_id) + ".png"


def read_manifest(out_dir: str | Path) -> Sequence[FigureInfo]:
    """The figures listed in ``figures/figures.json``, checked to exist and be non-empty.

    Raises:
        AnalysisError: the manifest or one of its files is missing or empty.
    """
    path = Path(out_dir) / MANIFEST
    if not path.is_file():
        raise AnalysisError(f"{path}: not found (run `preshape report --figures-only` first)")
    items = json.loads(path.read_text(encoding="utf-8"))["figures"]
    infos = [
        FigureInfo(i["name"], i["title"], i["caption"], tuple(i["files"]), tuple(i.get("data", ())))
        for i in items
    ]
    for info in infos:
        for name in info.files:
            f = path.parent / name
            if not f.is_file() or f.stat().st_size == 0:
                raise AnalysisError(f"{f}: figure file missing or empty; redraw the figures")
    return infos
