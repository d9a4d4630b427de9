"""The write-behind worker process: results in submission order, errors raised in the caller,
and a bounded number of jobs in flight."""

from __future__ import annotations

import os

import pytest

from preshape.datasets.write_behind import WriteBehind


class _Writer:
    """A toy writer: records what it was given, in its own process."""

    def __init__(self, tag: str) -> None:
        self.tag = tag
        self.seen: list[int] = []

    def write(self, k: int) -> tuple[str, int, int, list[int]]:
        if k < 0:
            raise ValueError(f"cannot write {k}")
        self.seen.append(k)
        return self.tag, k, os.getpid(), list(self.seen)


def test_jobs_run_in_another_process_in_submission_order() -> None:
    got = []
    with WriteBehind(_Writer("w"), "write", max_pending=3) as behind:
        for k in range(10):
            got += behind.submit(k)
            assert len(behind._pending) <= 3  # the caller waits for the oldest beyond that
        got += list(behind.drain())
    assert [k for _, k, _, _ in got] == list(range(10))
    assert {tag for tag, *_ in got} == {"w"}
    pids = {pid for _, _, pid, _ in got}
    assert len(pids) == 1
    assert os.getpid() not in pids
    assert got[-1][3] == list(range(10))  # one writer object, given every job in order


def test_a_jobs_error_is_raised_in_the_caller_and_the_rest_are_dropped() -> None:
    with WriteBehind(_Writer("w"), "write") as behind:
        for k in (1, -1, 2):
            behind.submit(k)
        with pytest.raises(ValueError, match="cannot write -1"):
            list(behind.drain())


def test_max_pending_must_be_positive() -> None:
    with pytest.raises(ValueError, match="max_pending"):
        WriteBehind(_Writer("w"), "write", max_pending=0)
