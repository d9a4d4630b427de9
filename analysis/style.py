"""The figures' fixed style and byte-reproducible saving.

Everything that can change a figure's bytes is pinned here: the Agg backend, the bundled
DejaVu Sans font, sizes, colours, dpi, the SVG hash salt, and the metadata matplotlib would
otherwise stamp into PNG (``Software``) and PDF (``Creator``, ``Producer``, ``CreationDate``)
files. Same data and the same library versions give the same bytes.
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
from matplotlib.rcsetup import cycler

from preshape.analysis.labels import task_label
from preshape.io import atomic_write_bytes
from preshape.text import visible_text

if TYPE_CHECKING:
    from matplotlib.figure import Figure
    from matplotlib.typing import RcKeyType

__all__ = [
    "COLORS",
    "DPI",
    "MODE_COLORS",
    "RC",
    "SIMULATED_MARK",
    "figure_style",
    "save_figure",
    "task_label",
]

#: 200 dpi: a 7.2 in figure is 1440 px, drawn at half that width in the report (sharp on HiDPI)
DPI = 200

#: stamped on every figure of a synthetic study, so an exported figure keeps its context
SIMULATED_MARK = "simulated subjects (synthetic study)"

#: Okabe–Ito colours (distinguishable with colour-vision deficiencies).
COLORS = ("#0072B2", "#E69F00", "#009E73", "#D55E00", "#CC79A7", "#56B4E9", "#F0E442", "#000000")
MODE_COLORS = {"unassisted": "#999999", "assisted": "#0072B2"}

RC: dict[RcKeyType, Any] = {
    "backend": "Agg",
    "font.family": "DejaVu Sans",
    "font.size": 8.0,
    "axes.titlesize": 9.0,
    "axes.labelsize": 8.0,
    "legend.fontsize": 7.0,
    "xtick.labelsize": 7.0,
    "ytick.labelsize": 7.0,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.grid": True,
    "axes.grid.axis": "y",
    "grid.color": "#dddddd",
    "grid.linewidth": 0.5,
    "lines.linewidth": 1.2,
    "errorbar.capsize": 2.0,
    "figure.dpi": DPI,
    "savefig.dpi": DPI,
    "savefig.bbox": "standard",
    "pdf.fonttype": 3,  # glyph procedures: no TrueType subsetting (6x faster, same look)
    "svg.hashsalt": "preshape",
    "path.simplify": False,
    "axes.prop_cycle": cycler(color=list(COLORS)),
    # names from logs are drawn as written: a "$" pair must not start mathtext (issue 29)
    "text.parse_math": False,
    "text.usetex": False,
}


@contextmanager
def figure_style() -> Iterator[None]:
    """Draw inside the fixed style (nothing leaks into the caller's rcParams)."""
    with plt.rc_context(RC), visible_text():  # names from logs: controls drawn as escapes
        yield


def save_figure(fig: Figure, stem: Path, mark: str | None = None) -> list[Path]:
    """Save ``fig`` as ``stem.png`` and ``stem.pdf`` atomically, without varying metadata.

    ``mark`` (e.g. :data:`SIMULATED_MARK`) is written in the bottom right corner.
    """
    if mark:
        fig.text(0.995, 0.005, mark, ha="right", va="bottom", fontsize=6.0, color="#D55E00",
                 fontstyle="italic")  # fmt: skip
    written = []
    for fmt, metadata in (
        ("png", {"Software": None}),
        ("pdf", {"Creator": None, "Producer": None, "CreationDate": None}),
    ):
        buf = io.BytesIO()
        fig.savefig(buf, format=fmt, dpi=DPI, metadata=metadata)
        path = stem.with_suffix(f".{fmt}")
        atomic_write_bytes(path, buf.getvalue())
        written.append(path)
    plt.close(fig)
    return written
