"""Memory pages: numpy's huge-page advice and Arrow's allocator, changed only when asked.

numpy advises transparent huge pages (``madvise(MADV_HUGEPAGE)``) on every array of 4 MB or
more, and Arrow's Linux wheels allocate from mimalloc. On the virtual machine this was first
measured on (2026-12-18), which could not hand out huge pages, each first touch of advised
memory tried to compact memory and fell back to a small page: turning the advice off and using
Arrow's system allocator made the replay 2-3 times faster. On this project's machine of
2026-12-25 (THP on ``madvise``) it did not win: ``bench/bench_pages.py`` measured the smoke
study's synth 17-23 % slower with it (wall; the same CPU) and its replay as fast (wall; 15-19 %
less CPU), and it raised their minor page faults by 17-40 % (CHANGELOG.md). So it is measured
where it runs (``make bench``), not assumed, and off unless the user asks for it.

``PRESHAPE_HUGEPAGES`` chooses, for the ``preshape`` command and every process it starts:

- unset, ``on``: numpy and Arrow as they come (numpy advises huge pages, Arrow's default pool);
- ``off``: ``NUMPY_MADVISE_HUGEPAGE=0`` and ``ARROW_DEFAULT_MEMORY_POOL=system``, set in the
  environment before numpy or Arrow is imported (numpy reads its switch at import) and
  inherited by worker processes; a value of either variable the user set is kept.

Only the command's entry (:func:`preshape.cli.main`) calls :func:`tune_memory`, and the test
suite's conftest, which runs commands in process; importing preshape as a library changes
nothing, and nothing here calls numpy's private switch. A library user who wants the same sets
the two variables before importing numpy.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import MutableMapping

__all__ = ["ARROW_ENV", "CHOICES", "HUGEPAGES_ENV", "NUMPY_ENV", "settings_for", "tune_memory"]

#: the user's choice (see the module docstring)
HUGEPAGES_ENV = "PRESHAPE_HUGEPAGES"
#: its values: ``on`` is numpy's and Arrow's default, ``off`` the tuning
CHOICES = ("on", "off")
#: numpy's environment switch, read when numpy is imported
NUMPY_ENV = "NUMPY_MADVISE_HUGEPAGE"
#: Arrow's default memory pool, read when the pool is first used
ARROW_ENV = "ARROW_DEFAULT_MEMORY_POOL"
#: what ``off`` sets
_OFF = {NUMPY_ENV: "0", ARROW_ENV: "system"}


def settings_for(environ: MutableMapping[str, str] | None = None) -> dict[str, str]:
    """The variables ``PRESHAPE_HUGEPAGES`` asks for in ``environ`` (default ``os.environ``):
    empty for ``on`` or unset.

    Raises:
        ValueError: another value, naming the variable and the values it takes.
    """
    env = os.environ if environ is None else environ
    choice = env.get(HUGEPAGES_ENV, "").strip().lower() or "on"
    if choice not in CHOICES:
        raise ValueError(
            f"{HUGEPAGES_ENV}={env[HUGEPAGES_ENV]!r}: expected one of {', '.join(CHOICES)}"
        )
    return dict(_OFF) if choice == "off" else {}


def tune_memory(environ: MutableMapping[str, str] | None = None) -> dict[str, str]:
    """Set what ``PRESHAPE_HUGEPAGES`` asks for in ``environ`` (default ``os.environ``, so for
    this process, if numpy is not imported yet, and every process it starts); a variable the
    user set is kept. Returns the variables set or kept.

    Arrow's pool is also set in this process when pyarrow is imported already (its public
    ``set_memory_pool``): its pool may exist by then.

    Raises:
        ValueError: an unknown ``PRESHAPE_HUGEPAGES`` value.
    """
    env = os.environ if environ is None else environ
    wanted = settings_for(env)
    for name, value in wanted.items():
        env.setdefault(name, value)
    pa = sys.modules.get("pyarrow")
    if wanted and pa is not None:
        pool = getattr(pa, f"{env[ARROW_ENV].strip()}_memory_pool", None)
        if pool is not None:
            # a pool this build of Arrow lacks: keep its default
            with contextlib.suppress(NotImplementedError):
                pa.set_memory_pool(pool())
    return {name: env[name] for name in wanted}
