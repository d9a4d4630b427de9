"""Shared fixtures: the real recording in ../shared/data and small generated studies."""

from __future__ import annotations

import contextlib
from pathlib import Path

import pytest

from preshape.pages import tune_memory

# the tests call preshape in process: the same memory settings as the `preshape` command
tune_memory()

REPO = Path(__file__).resolve().parent.parent
SHARED_DATA = REPO.parent / "shared" / "data"
REAL_BAG = SHARED_DATA / "geomagic1_2016-11-29-21-49-47.bag"
GEOMAGIC_URDF = SHARED_DATA / "geomagic.urdf"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The folder of real third-party data; tests that need it skip when it is absent."""
    if not REAL_BAG.exists() or not GEOMAGIC_URDF.exists():
        pytest.skip(f"real data not found at {SHARED_DATA} (the project's ../shared/data)")
    return SHARED_DATA


class _SharedCluster:
    """One Dask cluster for the tests that use :func:`dask_scheduler`, started by the first of
    them and closed after the last test of their group (:func:`pytest_runtest_teardown`): an
    idle cluster's processes still take CPU time from the tests that run after it."""

    def __init__(self) -> None:
        self._stack: contextlib.ExitStack | None = None
        self.address = ""

    def start(self) -> str:
        if self._stack is None:
            from preshape.dask_client import dask_client

            stack = contextlib.ExitStack()
            client = stack.enter_context(dask_client(workers=2, scheduler=None, error=RuntimeError))
            self._stack, self.address = stack, client.scheduler.address
        return self.address

    def close(self) -> None:
        if self._stack is not None:
            stack, self._stack = self._stack, None
            stack.close()


_CLUSTER = _SharedCluster()


@pytest.fixture
def dask_scheduler() -> str:
    """The address of one ``LocalCluster`` of two single-threaded worker processes, shared by
    every test that runs work on Dask (``--scheduler``), as a user's cluster is shared by runs.

    Starting a cluster costs seconds: its workers import the pipeline and load the compiled
    kernel. The tests that use this fixture are one pytest-xdist group (see
    :func:`pytest_collection_modifyitems`), so the cluster is started once per test run.
    Starting a cluster of ``workers`` processes (the path without ``--scheduler``) has its own
    tests in ``tests/core/test_dask_client.py``.
    """
    return _CLUSTER.start()


def pytest_runtest_teardown(item: pytest.Item, nextitem: pytest.Item | None) -> None:
    """Close the shared cluster once the next test is not in the cluster's group (the files
    with a test using it run one after the other, as a group of their own).

    Not as soon as the next test does not use it: the group's files mix tests that use the
    cluster with tests that do not, and a cluster closed at each switch was started six times
    per run (its two workers importing the pipeline and loading the kernel each time).
    """
    if nextitem is None or _unit(nextitem) != "dask":
        _CLUSTER.close()


#: the order in which the test files are handed to the pytest-xdist workers (``--dist
#: loadgroup --no-loadscope-reorder`` in the Makefile); the rest follow in collection order
_FIRST = (
    # compiles the frame kernel into numba's on-disk cache (~10-13 s): the others then load it
    "tests/replay/test_kernel.py",
    # meanwhile the other worker compiles the simulated operator's update (~2 s), before
    # any two tests could compile it at once, then runs tests that never compile the kernel
    "tests/datasets/test_operator_frame.py",
    "tests/ingest/",
    "tests/model/",
    "tests/core/",
    # then the longest units, so that the two workers end together
    "dask",
    "tests/datasets/test_synth.py",
    "tests/analysis/test_report.py",
    "tests/test_pipeline_smoke.py",
)


def _unit(item: pytest.Item) -> str:
    """The test's unit of scheduling: its file, or ``dask`` for files using the cluster."""
    return "dask" if item.path.name in _DASK_FILES else item.nodeid.split("::")[0]


_DASK_FILES: set[str] = set()


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Group the tests into units for pytest-xdist and order the units.

    A unit is a test file (its module fixtures, e.g. a generated study, are then made once),
    except that every file with a test using :func:`dask_scheduler` is one unit, so that one
    worker runs them all on one cluster. Units are ordered by :data:`_FIRST`, then as
    collected; the tests of a unit keep their order. Without pytest-xdist the marks do nothing.
    """
    _DASK_FILES.update(i.path.name for i in items if "dask_scheduler" in i.fixturenames)

    def rank(unit: str) -> int:
        for k, prefix in enumerate(_FIRST):
            if unit == prefix or (prefix.endswith("/") and unit.startswith(prefix)):
                return k
        return len(_FIRST)

    units = {i.nodeid: _unit(i) for i in items}
    first_seen = {u: k for k, u in reversed(list(enumerate(units.values())))}
    items.sort(key=lambda i: (rank(units[i.nodeid]), first_seen[units[i.nodeid]]))
    for item in items:
        item.add_marker(pytest.mark.xdist_group(units[item.nodeid]))
