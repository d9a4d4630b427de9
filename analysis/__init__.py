"""Estimands (frames to detection, completion time, savings), statistics, figures, report."""

from __future__ import annotations

from preshape.analysis.errors import AnalysisError

__all__ = ["AnalysisError"]
