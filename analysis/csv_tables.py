"""The report's CSV tables: written with fixed formats and safe to open in a spreadsheet.

Every CSV the report links holds names from logs (tasks, subjects, trial ids). A text cell
that begins with ``=``, ``+``, ``-``, ``@``, a tab or a carriage return is a formula to a
spreadsheet, so it is written with a leading ``'`` (OWASP, CSV injection;
:func:`preshape.text.csv_safe_frame`); numbers are written as numbers. The analysis reads its
own tables back with :func:`read_csv`, which removes that quote again.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from preshape.text import csv_safe_frame, csv_unescape_frame

__all__ = ["csv_text", "read_csv"]


def csv_text(df: pd.DataFrame) -> str:
    """``df`` as CSV with a fixed float format (equal data, equal bytes), text cells made
    safe for a spreadsheet."""
    return csv_safe_frame(df).to_csv(index=False, lineterminator="\n", float_format="%.12g")


def read_csv(path: Path) -> pd.DataFrame:
    """A CSV written by :func:`csv_text`, its text cells as they were (ids as strings)."""
    return csv_unescape_frame(pd.read_csv(path, dtype={"subject": str, "trial_id": str}))
