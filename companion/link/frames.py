"""The one MAVLink frame splitter: header, length and CRC (with CRC_EXTRA) of v1, v2, signed.

Wire layout (mavlink.io "Packet Serialization"; pymavlink ``MAVLink.parse_char`` /
``decode``)::

    v1: FE len seq sys comp msgid(1)           payload[len] crc(2)
    v2: FD len incompat compat seq sys comp msgid(3) payload[len] crc(2) [signature(13)]

The CRC is X.25 (CRC-16/MCRF4XX) over every byte after the magic up to the end of the
payload, then the message's CRC_EXTRA byte; it does not cover the signature. A v2 frame
with an incompat flag other than SIGNED cannot be parsed (pymavlink rejects it too).

Users: `link.tlog.TlogReader` (tlogs: 8-byte timestamp + frame), hence `companion replay`,
and `testing.faultproxy.split_frames` (datagrams). Two ways to check CRCs:

* `crc_ok` -- one frame, with pymavlink's own native CRC (``fastcrc``, the Rust CRC-16 that
  pymavlink's ``x25crc`` uses when it is installed);
* `crc_ok_many` -- many frames at once with numpy: frames of equal length are stacked into a
  2-D array and the CRC runs over its *columns* (16 bits a step through a 65,536-entry table),
  so the Python work is per column, not per frame. This is what lets the tlog reader check
  every frame of a 1M-message log (not only the decoded ids) and still read it faster than
  pymavlink (tests/benchmarks/bench_tlog.py).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from companion.link._mav import mavlink2

__all__ = ["V1_MAGIC", "V2_MAGIC", "Header", "crc_extra", "crc_ok", "crc_ok_many",
           "header_at", "payloads", "small_unique", "walk_records"]  # fmt: skip

V2_MAGIC, V1_MAGIC = 0xFD, 0xFE
IFLAG_SIGNED = 0x01  # MAVLINK_IFLAG_SIGNED
SIGNATURE_LEN = 13
V2_HEADER, V1_HEADER = 10, 6
V2_MIN, V1_MIN = V2_HEADER + 2, V1_HEADER + 2  # frame lengths with an empty payload

_KNOWN: dict[int, Any] = mavlink2.mavlink_map
_TABLE_IDS = 1 << 16  # ids below this go through the numpy tables (ardupilotmega: <= 52001)


class Header(NamedTuple):
    """What the header of the frame at `start` says (a NamedTuple: built per frame)."""

    start: int  # offset of the magic byte
    length: int  # whole frame, signature included
    version: int  # 1 or 2
    msgid: int
    sysid: int
    compid: int
    header_len: int  # bytes before the payload
    signed: bool


def crc_extra(msgid: int) -> int | None:
    """CRC_EXTRA of a message id of the ardupilotmega dialect, None if it is unknown."""
    t = _KNOWN.get(msgid)
    return None if t is None else t.crc_extra


# ----------------------------------------------------------------------------- header


def header_at(buf: Any, i: int, n: int) -> Header | None | bool:
    """The header of a frame whose magic is at `i`: a `Header` if the header is plausible and
    the whole frame fits in ``buf[:n]``; False if it is plausible but the frame is cut short
    at `n`; None if `i` holds no frame start (wrong magic, unknown incompat flags)."""
    m = buf[i]
    if m == V2_MAGIC:
        if i + V2_HEADER > n:
            return False
        inc = buf[i + 2]
        if inc & ~IFLAG_SIGNED:
            return None
        sig = SIGNATURE_LEN if inc else 0
        length = V2_MIN + buf[i + 1] + sig
        if i + length > n:
            return False
        return Header(i, length, 2, buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16),
                      buf[i + 5], buf[i + 6], V2_HEADER, bool(inc))  # fmt: skip
    if m == V1_MAGIC:
        if i + V1_HEADER > n:
            return False
        length = V1_MIN + buf[i + 1]
        if i + length > n:
            return False
        return Header(i, length, 1, buf[i + 5], buf[i + 3], buf[i + 4], V1_HEADER, False)
    return None


def walk_records(a: np.ndarray, pos: int, n: int, prefix: int,
                 window: int) -> tuple[np.ndarray, int, bool]:  # fmt: skip
    """Consecutive records (`prefix` bytes, then one frame) from `pos`, by header only, in the
    bytes ``a[pos : pos + window]`` (`a`: the buffer as uint8).

    Returns (record offsets, where it stopped, clean). Clean: it stopped at the end of the
    window (walk on from there) or of the buffer. Not clean: at a record it cannot confirm --
    a header that is implausible or cut short, or a frame not followed by the next record's
    magic (nor by the end of the buffer exactly): then its length byte or what follows is
    damaged, and the caller decides (by CRC).

    This is the tlog reader's hot loop, vectorised: every offset whose magic byte is in place
    is a candidate, numpy works out each candidate's end and whether the next record lines up
    there, and the only Python left is following the chain from `pos`, a run of records
    whose successors are the next candidates at a time; the candidates inside payloads are
    never visited."""
    hi = min(n, pos + window)
    seg = a[pos + prefix : min(n, hi + prefix)]
    r = np.flatnonzero(seg >= V2_MAGIC)  # 0xFD, 0xFE and (dropped next) 0xFF: one compare
    r = r[seg[r] != 0xFF] + pos
    if not len(r) or r[0] != pos:
        return r[:0], pos, pos >= n
    q = r + prefix
    top = n - 1
    head_ok = q + V2_HEADER <= n
    m = a[q]
    plen = a[np.minimum(q + 1, top)].astype(np.int64)
    inc = a[np.minimum(q + 2, top)]
    v2 = m == V2_MAGIC
    end = q + plen + np.where(v2, np.where(inc & IFLAG_SIGNED, 25, 12), 8)
    nm = a[np.minimum(end + prefix, top)]
    lines_up = (end == n) | ((end + prefix < n) & ((nm == V2_MAGIC) | (nm == V1_MAGIC)))
    ok = head_ok & ~(v2 & ((inc & 0xFE) != 0)) & lines_up  # other incompat flags: no frame
    # Following the chain: nearly always a record's successor is the next candidate, so a
    # run of such records is taken whole, and Python only visits the breaks: the records
    # followed by a candidate that stands inside a frame (a magic byte in a payload or a
    # timestamp: about one record in eight) and the records that end the chain.
    follows = np.zeros(len(r), bool)
    follows[:-1] = ok[:-1] & (r[1:] == end[:-1])
    brk = np.flatnonzero(~follows)  # holds the last candidate
    j = np.searchsorted(r, end[brk])  # where each break leads, if anywhere
    lands = (j < len(r)) & (r[np.minimum(j, len(r) - 1)] == end[brk])
    nxt_brk = np.searchsorted(brk, j)  # the first break at or after it
    ok_l, to_l = ok[brk].tolist(), np.where(lands, nxt_brk, -1).tolist()
    brk_l, j_l = brk.tolist(), j.tolist()
    run_lo: list[int] = []
    run_hi: list[int] = []
    i = b = 0
    while True:
        k = brk_l[b]  # i .. k-1 follow each other; k does not lead to k + 1
        if not ok_l[b]:
            if k > i:
                run_lo.append(i)
                run_hi.append(k)
            return r[_ranges(run_lo, run_hi)], int(r[k]), False
        run_lo.append(i)
        run_hi.append(k + 1)
        if to_l[b] < 0:  # the end of the buffer, or a record that starts past the window
            return r[_ranges(run_lo, run_hi)], int(end[k]), True
        i, b = j_l[b], to_l[b]


def small_unique(x: np.ndarray) -> list[int]:
    """The distinct values of small non-negative integers (frame lengths, ids below 2^16,
    system ids), ascending: np.unique without its import of numpy.ma (15 ms a process)."""
    return np.flatnonzero(np.bincount(x)).tolist() if len(x) else []


def _ranges(lo: list[int], hi: list[int]) -> np.ndarray:
    """The indices of the ranges [lo, hi) one after the other (increasing, disjoint)."""
    if not lo:
        return np.zeros(0, np.int64)
    a, b = np.array(lo, np.int64), np.array(hi, np.int64)
    lens = b - a
    return np.repeat(a - np.cumsum(lens) + lens, lens) + np.arange(int(lens.sum()))


def payloads(a: np.ndarray, at: np.ndarray, plen: np.ndarray, size: int) -> np.ndarray:
    """The payloads at offsets `at` (lengths `plen`) of many frames, as the rows of an
    (n, size) uint8 array: zero-padded, as MAVLink 2 trims a payload's trailing zeros, and
    cut to `size` (a newer dialect's extensions), as pymavlink's unpack does."""
    out = np.zeros((len(at), size), np.uint8)
    plen = np.minimum(plen, size)
    for length in small_unique(plen):
        rows = np.flatnonzero(plen == length)
        if length:
            view = np.lib.stride_tricks.sliding_window_view(a, length)
            out[rows, :length] = view[at[rows]]  # one memcpy per frame
    return out


# -------------------------------------------------------------------------------- CRC

try:  # pymavlink's own CRC backend (a pymavlink dependency); pure Python otherwise
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx
except ImportError:  # pragma: no cover
    _mcrf4xx = None


def _x25(data: Any, crc: int = 0xFFFF) -> int:
    if _mcrf4xx is not None:
        return _mcrf4xx(bytes(data), crc)
    x = mavlink2.x25crc()
    x.crc = crc
    x.accumulate(bytes(data))
    return x.crc


def crc_ok(buf: Any, start: int, n: int | None = None) -> bool:
    """Does the frame at `start` carry the right CRC (with CRC_EXTRA)? False for an unknown id
    (no CRC_EXTRA to check it with) or a frame cut short."""
    n = len(buf) if n is None else n
    h = header_at(buf, start, n)
    if not h:
        return False
    extra = crc_extra(h.msgid)
    if extra is None:
        return False
    at = start + h.header_len + buf[start + 1]
    crc = _x25(bytes((extra,)), _x25(buf[start + 1 : at]))
    return crc == buf[at] | (buf[at + 1] << 8)


def _tables() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(8-bit table, 16-bit table, CRC_EXTRA by id, id known) for `crc_ok_many`."""
    t8 = np.zeros(256, np.uint32)
    for i in range(256):  # reflected polynomial 0x1021 -> 0x8408 (CRC-16/MCRF4XX)
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x8408 if c & 1 else c >> 1
        t8[i] = c
    # Two bytes a step: a 16-bit CRC shifts its whole register out in 16 bits, so the next
    # value depends on (crc ^ little-endian word) alone.
    c = np.arange(1 << 16, dtype=np.uint32)
    c = (c >> 8) ^ t8[c & 0xFF]
    c = (c >> 8) ^ t8[c & 0xFF]
    extra = np.zeros(_TABLE_IDS, np.uint8)
    known = np.zeros(_TABLE_IDS, bool)
    for msgid, cls in _KNOWN.items():
        if msgid < _TABLE_IDS:
            extra[msgid] = cls.crc_extra
            known[msgid] = True
    return t8, c.astype(np.uint16), extra, known


_T8, _T16, EXTRA_BY_ID, KNOWN_BY_ID = _tables()
_CHUNK = 1 << 15  # frames stacked at a time (bounds the temporary arrays to a few MB)


def known_ids(msgid: np.ndarray) -> np.ndarray:
    """Which ids the dialect knows (vectorised `crc_extra(i) is not None`)."""
    small = msgid < _TABLE_IDS
    return small & KNOWN_BY_ID[np.where(small, msgid, 0)]


def crc_ok_many(a: np.ndarray, starts: np.ndarray, crc_len: np.ndarray,
                msgid: np.ndarray) -> np.ndarray:
    """CRC check of many frames: `a` the buffer (uint8), `starts` the magic offsets,
    `crc_len` header + payload length (the CRC is at ``start + crc_len``), `msgid` known ids
    (use `known_ids` first). Same answer as `crc_ok` frame by frame."""
    ok = np.zeros(len(starts), bool)
    if not len(starts):
        return ok
    for length in small_unique(crc_len):
        rows_of = np.flatnonzero(crc_len == length)
        nb = length - 1  # CRC'd frame bytes (after the magic); CRC_EXTRA makes nb + 1
        window = np.lib.stride_tricks.sliding_window_view(a, nb)
        for c0 in range(0, len(rows_of), _CHUNK):
            idx = rows_of[c0 : c0 + _CHUNK]
            s = starts[idx]
            rows = np.empty((len(idx), nb + 1), np.uint8)
            rows[:, :nb] = window[s + 1]  # one memcpy per frame, not an index per byte
            rows[:, nb] = EXTRA_BY_ID[msgid[idx]]
            odd = (nb + 1) % 2
            words = rows[:, : nb + 1 - odd].view("<u2").T.copy()  # (words, frames)
            crc = np.full(len(idx), 0xFFFF, np.uint16)
            for w in words:  # a loop over columns: the Python work is per column
                crc = _T16[crc ^ w]
            if odd:
                c32 = crc.astype(np.uint32)
                crc = ((c32 >> 8) ^ _T8[(c32 ^ rows[:, nb]) & 0xFF]).astype(np.uint16)
            at = s + length
            ok[idx] = crc == (a[at].astype(np.uint16) | (a[at + 1].astype(np.uint16) << 8))
    return ok
