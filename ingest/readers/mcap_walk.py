"""The compiled walk of a decompressed MCAP chunk's records: the fallback of
:mod:`ingest.readers.mcap_reader` for chunks that its message indexes do not describe exactly
(no index, an index that misses or misplaces a message, damage). Imported only then: its
first call sets up numba in the process (0.3 s)."""

from __future__ import annotations

import numpy as np

from preshape.jit import njit_cached

__all__ = ["SCAN_ERRORS", "scan_chunk"]

_INT64_END = np.uint64(2**63)
#: what a non-zero code of :func:`scan_chunk` means
SCAN_ERRORS = {
    1: "a record header runs past the chunk end",
    2: "a record runs past the chunk end",
    3: "a message record shorter than its fixed fields",
    4: "a message log time beyond the int64 range",
}


@njit_cached(nogil=True)
def scan_chunk(buf, base):  # pragma: no cover - compiled
    """Walk the records of a decompressed chunk (opcode u8, length u64, body; little-endian).

    Returns ``(n, m, err, cids, times, offsets, lengths, others, other_ops)``: the first ``n``
    entries of the four message arrays (channel id ``base | id``, log time, offset and length
    of the message data), the body positions and opcodes of the first ``m`` schema and channel
    records, and an error code (``SCAN_ERRORS``; 0 when every record fitted). Message index
    and other records are skipped. The walk stops at the first error.
    """
    end = buf.shape[0]
    cids = np.empty(end // 31 + 1, dtype=np.int64)  # a message record is at least 31 bytes
    times = np.empty_like(cids)
    offsets = np.empty_like(cids)
    lengths = np.empty_like(cids)
    others = np.empty(end // 9 + 1, dtype=np.int64)
    other_ops = np.empty_like(others)
    n = 0
    m = 0
    err = 0
    pos = 0
    while pos < end:
        if end - pos < 9:
            err = 1
            break
        op = buf[pos]
        length = np.uint64(0)
        for k in range(8):
            length |= np.uint64(buf[pos + 1 + k]) << np.uint64(8 * k)
        body = pos + 9
        if length > np.uint64(end - body):
            err = 2
            break
        if op == 5:
            if length < np.uint64(22):
                err = 3
                break
            t = np.uint64(0)
            for k in range(8):
                t |= np.uint64(buf[body + 6 + k]) << np.uint64(8 * k)
            if t >= _INT64_END:
                err = 4
                break
            cids[n] = base | (np.int64(buf[body]) | (np.int64(buf[body + 1]) << 8))
            times[n] = np.int64(t)
            offsets[n] = body + 22
            lengths[n] = np.int64(length) - 22
            n += 1
        elif op == 3 or op == 4:
            others[m] = body
            other_ops[m] = np.int64(op)
            m += 1
        pos = int(body + np.int64(length))
    return n, m, err, cids, times, offsets, lengths, others, other_ops
