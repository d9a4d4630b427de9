"""preshape: log replay and offline evaluation of intention-based scaled teleoperation.

The distribution's code lives in the top-level packages ``model``, ``replay``, ``datasets``,
``ingest`` and ``analysis`` (see DESIGN.md); this small package holds only what they share:
the ``preshape`` console command, atomic file output and the tidy-table schemas.
"""

from __future__ import annotations

__all__ = ["__version__"]

__version__ = "0.1.0"
