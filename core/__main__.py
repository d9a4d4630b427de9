"""``python -m preshape`` is the ``preshape`` command."""

from __future__ import annotations

import sys

from preshape.cli import main

sys.exit(main())
