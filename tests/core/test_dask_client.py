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

from preshape import dask_client as dask_client_module
from preshape.dask_client import (
    CONNECT_TIMEOUT_ENV,
    CONNECT_TIMEOUT_S,
    PINNED_ENV,
    connect_timeout_s,
    dask_client,
    error_text,
)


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


# ---- issue 29 class 21: short, configurable connect time-outs ---------------------------------


def test_issue_29_class_21_a_refused_port_fails_within_the_configured_time_out(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Issue 29 class 21: a refused connection waited Dask's 30 s; the time-out is now short by
    default and set by ``PRESHAPE_DASK_CONNECT_TIMEOUT_S``, and the error names the address and
    the time-out it used (asserted on the message, not on the clock)."""
    monkeypatch.setenv(CONNECT_TIMEOUT_ENV, "0.2")
    assert connect_timeout_s() == 0.2
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"  # bound, then closed: nobody listens, refused
    with (
        pytest.raises(CallerError) as info,
        dask_client(None, address, error=CallerError),
    ):
        pytest.fail("connected to a closed port")
    assert f"could not connect to the Dask scheduler at {address} (time-out 0.2 s)" in str(
        info.value
    )


def test_issue_29_class_21_a_silent_port_fails_within_the_configured_time_out(
    silent_scheduler: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 29 class 21: a port that accepts and never answers waited 61 s; now the configured
    time-out bounds the handshake too."""
    monkeypatch.setenv(CONNECT_TIMEOUT_ENV, "0.2")
    with (
        pytest.raises(CallerError) as info,
        dask_client(None, silent_scheduler, error=CallerError),
    ):
        pytest.fail("connected to a socket that never answers")
    message = str(info.value)
    assert f"at {silent_scheduler} (time-out 0.2 s)" in message
    assert "sent no Dask handshake within 0.2 s" in message


def test_issue_29_class_21_the_default_time_out_is_short_and_a_bad_setting_is_named(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Issue 29 class 21: the default is a few seconds (not Dask's 30), Dask's own connect
    time-out is set to it while the client connects, and a variable that is no positive number
    is the caller's error naming it."""
    monkeypatch.delenv(CONNECT_TIMEOUT_ENV, raising=False)
    assert connect_timeout_s() == CONNECT_TIMEOUT_S <= 10.0
    seen: dict[str, Any] = {}

    async def no_handshake(address: str, timeout_s: float) -> None:
        seen["handshake"] = timeout_s

    def client(address: str, timeout: str) -> None:
        seen["client"] = timeout
        seen["dask"] = dask.config.get("distributed.comm.timeouts.connect")
        raise OSError("stand-in")

    monkeypatch.setattr(dask_client_module, "_handshake", no_handshake)
    monkeypatch.setattr(dask.distributed, "Client", client)
    with pytest.raises(CallerError), dask_client(None, "tcp://127.0.0.1:1", error=CallerError):
        pytest.fail("the stand-in client connected")
    assert seen == {"handshake": 5.0, "client": "5s", "dask": "5s"}
    for bad in ("abc", "0", "-1", "nan", "inf"):
        monkeypatch.setenv(CONNECT_TIMEOUT_ENV, bad)
        with (
            pytest.raises(CallerError, match=f"{CONNECT_TIMEOUT_ENV}='{bad}': expected a number"),
            dask_client(None, "tcp://127.0.0.1:1", error=CallerError),
        ):
            pytest.fail("a bad time-out was used")


def test_issue_29_class_21_a_local_cluster_is_no_larger_than_the_machine_runs(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Issue 29 class 21: 100000 workers are refused before a cluster is asked for, naming the
    limit and the variable that raises it."""
    asked: list[int] = []
    monkeypatch.setattr(dask.distributed, "LocalCluster", lambda **kw: asked.append(kw))
    monkeypatch.delenv("PRESHAPE_MAX_WORKERS", raising=False)
    with (
        pytest.raises(CallerError, match=r"workers: 100000 worker processes is more than the \d+"),
        dask_client(100_000, None, error=CallerError),
    ):
        pytest.fail("a cluster of 100000 workers was started")
    assert asked == []
