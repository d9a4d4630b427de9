"""The one Dask client helper: single-threaded, pinned workers; failures as the caller's error.

One test starts a real LocalCluster (a second or two); the failure paths need none: a scheduler
that never answers is a socket that listens and says nothing, and a cluster that cannot start is
a stand-in that records how it was asked to start.
"""

from __future__ import annotations

import inspect
import os
import socket
from collections.abc import Iterator
from typing import Any

import dask
import dask.distributed
import pytest

from preshape.dask_client import PINNED_ENV, dask_client, error_text


class CallerError(Exception):
    """Stands for a stage's own error type (ReplayError, SweepError)."""


#: the connect time-out of the failure tests: each waits it out (twice, for the handshake)
_TIMEOUT_S = 0.25


@pytest.fixture
def silent_scheduler() -> Iterator[str]:
    """The address of a TCP socket that accepts connections and never speaks Dask."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen(8)
        yield f"tcp://127.0.0.1:{sock.getsockname()[1]}"


def test_a_scheduler_that_never_answers_is_the_callers_error_naming_the_address(
    silent_scheduler: str,
) -> None:
    with (
        pytest.raises(CallerError) as info,
        dask_client(None, silent_scheduler, error=CallerError, timeout_s=_TIMEOUT_S),
    ):
        pytest.fail("connected to a socket that never answers")
    # without a bound of its own on Dask's handshake this test would hang, not fail
    message = str(info.value)
    assert f"connect to the Dask scheduler at {silent_scheduler} (time-out 0.25 s)" in message
    assert "accepts connections but sent no Dask handshake" in message
    assert isinstance(info.value.__cause__, TimeoutError)


def test_a_port_nobody_listens_on_is_the_callers_error_after_the_time_out() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{sock.getsockname()[1]}"  # bound, not listening: refused
        with (
            pytest.raises(CallerError) as info,
            dask_client(None, address, error=CallerError, timeout_s=_TIMEOUT_S),
        ):
            pytest.fail("connected to a port nobody listens on")
    # Dask retried until the time-out it was given, and says so
    message = str(info.value)
    assert f"at {address} (time-out 0.25 s): OSError: Timed out trying to connect" in message
    assert "after 0.25 s" in message


def test_an_address_that_is_not_one_is_the_callers_error() -> None:
    with (
        pytest.raises(CallerError, match=r"scheduler at no-port-here .*ValueError"),
        dask_client(None, "no-port-here", error=CallerError),
    ):
        pytest.fail("connected to no address")


def test_a_cluster_that_cannot_start_is_the_callers_error_and_was_asked_for_pinned_workers(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    asked: dict[str, Any] = {}

    def refuse(**kwargs: Any) -> None:
        asked.update(kwargs)
        asked["pre_spawn"] = dict(dask.config.get("distributed.nanny.pre-spawn-environ"))
        raise OSError("no free port")

    monkeypatch.setattr(dask.distributed, "LocalCluster", refuse)
    with (
        pytest.raises(
            CallerError, match=r"could not start a Dask LocalCluster of 3 worker\(s\) \(OSError: no"
        ),
        dask_client(3, None, error=CallerError),
    ):
        pytest.fail("a cluster that could not start was used")
    assert (asked["n_workers"], asked["threads_per_worker"], asked["processes"]) == (3, 1, True)
    assert asked["dashboard_address"] is None
    assert asked["env"] == PINNED_ENV
    # set before a worker process is spawned (BLAS reads it when numpy loads), Dask's own kept
    assert asked["pre_spawn"].items() >= PINNED_ENV.items()
    assert "MALLOC_TRIM_THRESHOLD_" in asked["pre_spawn"]
    # and only while the cluster starts
    assert "NUMBA_NUM_THREADS" not in dask.config.get("distributed.nanny.pre-spawn-environ")


def test_fewer_than_one_worker_is_refused() -> None:
    with (
        pytest.raises(CallerError, match="workers: expected >= 1, got 0"),
        dask_client(0, None, error=CallerError),
    ):
        pytest.fail("a cluster of no worker was started")


def _worker_pools() -> dict[str, Any]:
    import numba
    import numpy  # noqa: F401  (loaded, so that its BLAS is in the thread pools)
    import threadpoolctl

    return {
        "env": {k: os.environ.get(k) for k in PINNED_ENV},
        "numba": numba.config.NUMBA_NUM_THREADS,
        "blas": sorted({p["num_threads"] for p in threadpoolctl.threadpool_info()}),
    }


def test_local_workers_run_one_thread_with_their_pools_pinned() -> None:
    with dask_client(1, None, error=CallerError) as client:
        (pools,) = client.run(_worker_pools).values()
        assert pools == {"env": PINNED_ENV, "numba": 1, "blas": [1]}
        assert list(client.nthreads().values()) == [1]
        address = client.scheduler.address
        # the same cluster by address; an error inside the block is the block's own, not wrapped
        with dask_client(None, address, error=CallerError) as other:
            assert other.nthreads() == client.nthreads()
        with pytest.raises(KeyError), dask_client(None, address, error=CallerError):
            raise KeyError("raised by the caller")


def _raise_here() -> None:
    raise ValueError("bad value")


def test_error_text_is_type_message_and_where_it_was_raised() -> None:
    lines, first = inspect.getsourcelines(_raise_here)
    line = first + next(i for i, text in enumerate(lines) if text.strip().startswith("raise"))
    with pytest.raises(ValueError) as info:
        _raise_here()
    assert error_text(info.value) == f"ValueError: bad value (at test_dask_client.py:{line})"
    assert error_text(KeyError("never raised")) == "KeyError: 'never raised'"
