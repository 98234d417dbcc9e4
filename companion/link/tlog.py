"""Fast, robust streaming reader for MAVProxy/QGC tlogs.

A tlog is a sequence of records ``>Q microsecond UNIX time`` + one raw MAVLink frame
(MAVProxy ``mavproxy.py`` and pymavlink ``mavutil.mavlogfile``).  The reader

* memory-maps the file (no full load; pages are file-backed and reclaimable),
* splits it into records by frame header with `companion.link.frames` (the one MAVLink
  splitter), a window of 4 MiB at a time, vectorised (`frames.walk_records`),
* checks the CRC (with CRC_EXTRA) of EVERY frame, vectorised over the block
  (`frames.crc_ok_many`), so a corrupt frame of an id nobody decodes is a bad frame too --
  as for pymavlink's ``mavlogdump.py``, which reports it as BAD_DATA,
* decodes only the requested ids of the good frames, with pymavlink (or `wrap_decoder`),
* never raises on damaged data: it resynchronises on the next plausible
  ``timestamp + magic`` and counts what happened in ``stats``.

Counting rules (``TlogStats.counters``; ``bad_frames`` = crc_mismatch + garbage +
truncated):

``crc_mismatch``   a frame of a known id whose CRC failed, or that pymavlink cannot
                   unpack; dropped (the next record starts after it, by its length
                   byte, as in pymavlink's parser).
``garbage``        a run of bytes that is not a record (one per run; bytes in
                   ``garbage_bytes``), including MAVLink 2 headers with unknown
                   incompat flags; skipped up to the next plausible record.
``truncated``      the last record is cut short; dropped.
``unknown_msgid``  a well-formed frame whose id the ardupilotmega dialect does not
                   know; skipped (not a bad frame -- it may be a newer dialect).
``timestamp_backwards``  a record older than its predecessor; still yielded.
``mavlink1`` / ``signed``  frames of that kind seen; still yielded.

A record's timestamp is plausible if it is within 3 days of the previous good one --
the same window pymavlink's ``mavlogfile.scan_timestamp`` uses to resync.
"""

from __future__ import annotations

import collections
import mmap
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from companion.link._mav import MAVLinkMessage, mavlink2
from companion.link.frames import crc_ok, crc_ok_many, header_at, known_ids, payloads, walk_records

__all__ = ["Block", "NotATlogError", "TlogReader", "TlogStats", "message_ids"]

_TS = struct.Struct(">Q")
_WINDOW_US = 3 * 24 * 3600 * 1_000_000
_V2, _V1 = 0xFD, 0xFE
_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED
_KNOWN: dict[int, Any] = mavlink2.mavlink_map
_PROBE_BYTES = 1 << 16  # how far into the file we look for a first valid record
_WINDOW = 1 << 22  # bytes walked, then CRC-checked together (bounds the block's arrays)


class Block(NamedTuple):
    """The requested good records of one window of the file, in file order (a NamedTuple of
    arrays, one entry a record): what `TlogReader.blocks` yields."""

    ts: np.ndarray  # record time, microseconds (int64)
    start: np.ndarray  # offset of the frame's magic byte in the file
    end: np.ndarray  # offset just past the frame (signature included)
    msgid: np.ndarray
    sysid: np.ndarray
    compid: np.ndarray


class NotATlogError(ValueError):
    """The file does not contain timestamped MAVLink records."""


@dataclass
class TlogStats:
    records: int = 0  # well-formed records (yielded or skipped)
    decoded: int = 0
    skipped: int = 0
    bad_frames: int = 0
    counters: collections.Counter[str] = field(default_factory=collections.Counter)


def message_ids(names: Iterable[str]) -> frozenset[int]:
    """Message names (``"GLOBAL_POSITION_INT"``) -> ids, ValueError for unknown names."""
    out = set()
    for n in names:
        key = "MAVLINK_MSG_ID_" + n.upper()
        if not hasattr(mavlink2, key):
            raise ValueError(f"unknown MAVLink message name {n!r}")
        out.add(int(getattr(mavlink2, key)))
    return frozenset(out)


class TlogReader:
    """Iterate ``(timestamp_us, message)`` over a tlog, decoding only requested ids.

    ``msg_ids``/``types``: what to decode (None for both = every known id).  Iterate
    once per reader; ``stats`` is filled as you go.  Use as a context manager or call
    ``close()``.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        msg_ids: Iterable[int] | None = None,
        types: Iterable[str] | None = None,
        wrap_decoder: Any = None,
    ) -> None:
        """`wrap_decoder(mav) -> decoder`: replace the payload decoder (an object with pymavlink's
        `decode(msgbuf)`), e.g. a faster one for a few message types; it gets the default."""
        self.path = Path(path)
        wanted: set[int] = set()
        if msg_ids is not None:
            wanted |= {int(i) for i in msg_ids}
        if types is not None:
            wanted |= message_ids(types)
        self._wanted: frozenset[int] | None = (
            frozenset(wanted) if (msg_ids is not None or types is not None) else None
        )
        self.stats = TlogStats()
        self._mav = mavlink2.MAVLink(None)
        self._mav.robust_parsing = False
        if wrap_decoder is not None:
            self._mav = wrap_decoder(self._mav)
        self._decode = self._mav.decode
        self._wanted_by_id: np.ndarray | None = None
        if self._wanted is not None:
            self._wanted_by_id = np.zeros(1 << 16, bool)
            self._wanted_by_id[[i for i in self._wanted if 0 <= i < 1 << 16]] = True
        self._fh = open(self.path, "rb")  # noqa: SIM115 - closed in close()
        self._size = os.fstat(self._fh.fileno()).st_size
        self._mm: mmap.mmap | None = None
        self._a = np.zeros(0, np.uint8)
        if self._size:
            self._mm = mmap.mmap(self._fh.fileno(), 0, access=mmap.ACCESS_READ)
            self._a = np.frombuffer(self._mm, np.uint8)
            if hasattr(self._mm, "madvise") and hasattr(mmap, "MADV_SEQUENTIAL"):
                self._mm.madvise(mmap.MADV_SEQUENTIAL)
            self._check_is_tlog()

    # --- context / cleanup ---------------------------------------------------------
    def close(self) -> None:
        self._a = np.zeros(0, np.uint8)  # the mmap cannot close while numpy views it
        if self._mm is not None:
            self._mm.close()
            self._mm = None
        self._fh.close()

    def __enter__(self) -> TlogReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- validation ----------------------------------------------------------------
    def _plausible(self, r: int, last_ts: int | None) -> bool:
        """Is there a valid record starting at r (timestamp at r, magic at r+8)?"""
        mm, n = self._mm, self._size
        assert mm is not None
        if r + 9 > n:
            return False
        if last_ts is not None:
            ts = _TS.unpack_from(mm, r)[0]
            if not last_ts - _WINDOW_US <= ts <= last_ts + _WINDOW_US:
                return False
        h = header_at(mm, r + 8, n)
        if not h:
            return False
        end = r + 8 + h.length
        if h.msgid in _KNOWN:
            return crc_ok(mm, r + 8, n)
        # unknown id: accept only if the next record's magic lines up (or EOF)
        return end == n or (end + 8 < n and mm[end + 8] in (_V2, _V1))

    def _resync(self, start: int, last_ts: int | None) -> int:
        """Smallest r >= start holding a plausible record, or the file size."""
        mm, n = self._mm, self._size
        assert mm is not None
        s = start + 8
        while True:
            a = mm.find(b"\xfd", s)
            b = mm.find(b"\xfe", s)
            cands = [x for x in (a, b) if x >= 0]
            if not cands:
                return n
            m = min(cands)
            r = m - 8
            if r >= start and self._plausible(r, last_ts):
                return r
            s = m + 1

    def _check_is_tlog(self) -> None:
        mm = self._mm
        assert mm is not None
        head = mm[:4]
        if self._plausible(0, None):
            return
        if head[:2] == b"\xa3\x95":
            raise NotATlogError(f"{self.path} is an ArduPilot DataFlash (.bin) log, not a tlog")
        if head[:1] in (b"\xfd", b"\xfe"):
            raise NotATlogError(
                f"{self.path} looks like raw MAVLink without the 8-byte tlog timestamps"
            )
        probe_end = min(self._size, _PROBE_BYTES)
        r = self._resync(0, None)
        if r >= probe_end:
            raise NotATlogError(
                f"{self.path} is not a tlog: no timestamped MAVLink frame (8-byte "
                f"big-endian microseconds + 0xFD/0xFE frame with valid CRC) in its first "
                f"{probe_end} bytes"
            )

    # --- iteration -----------------------------------------------------------------
    def __iter__(self) -> Iterator[tuple[int, MAVLinkMessage]]:
        """``(timestamp_us, message)`` of every requested good record, in file order."""
        mm, decode = self._mm, self._decode
        st, c = self.stats, self.stats.counters
        for blk in self.blocks():
            decoded = 0
            try:
                for t, s, e in zip(blk.ts.tolist(), blk.start.tolist(), blk.end.tolist(),
                                   strict=True):  # fmt: skip
                    try:
                        msg = decode(bytearray(mm[s:e]))
                    except Exception:
                        # the CRC is right but pymavlink cannot unpack the payload
                        c["crc_mismatch"] += 1
                        st.bad_frames += 1
                        st.records -= 1
                        continue
                    msg._timestamp = t * 1e-6
                    decoded += 1
                    yield t, msg
            finally:
                st.decoded += decoded
                st.skipped = st.records - st.decoded - c["unknown_msgid"]

    def blocks(self) -> Iterator[Block]:
        """The requested good records, a block (window) at a time, as arrays: records found
        by header (`frames.walk_records`), each block's CRCs checked at once
        (`frames.crc_ok_many`) and counted; damage in between is handled one record at a
        time by `_repair` (the rules in the module docstring). Decode a record with `decode`
        or many of one id with `unpack`: what is not decoded is not counted as decoded."""
        if self._mm is None:
            return
        n = self._size
        pos = 0
        last_ts: int | None = None
        while pos < n:
            r, stop, clean = walk_records(self._a, pos, n, 8, _WINDOW)
            if len(r):
                ts = self._timestamps(r)
                cut = _first_out_of_window(ts, last_ts)
                if cut < len(r):  # that record is garbage: _repair resyncs past it (rare)
                    r, ts, stop, clean = r[:cut], ts[:cut], int(r[cut]), False
                if len(r):
                    yield self._block(r, ts, last_ts)
                    last_ts = int(ts[-1])
            pos = stop
            if clean or pos >= n:
                continue  # the end of a window, nothing wrong: walk on
            one, pos = self._repair(pos, last_ts)
            if one is not None:
                r = np.array([one], np.int64)
                ts = self._timestamps(r)
                yield self._block(r, ts, last_ts)
                last_ts = int(ts[0])

    def decode(self, start: int, end: int, ts: int) -> MAVLinkMessage | None:
        """The frame ``[start, end)`` of a block's record decoded (``_timestamp`` from `ts`),
        or None if pymavlink cannot unpack it although its CRC is right (a crc_mismatch)."""
        mm = self._mm
        assert mm is not None
        st = self.stats
        try:
            msg = self._decode(bytearray(mm[start:end]))
        except Exception:
            st.counters["crc_mismatch"] += 1
            st.bad_frames += 1
            st.records -= 1
            st.skipped -= 1
            return None
        msg._timestamp = ts * 1e-6
        st.decoded += 1
        st.skipped -= 1
        return msg

    def unpack(self, blk: Block, sel: np.ndarray, cls: Any) -> np.ndarray:
        """The payloads of the block's records `sel` (all of message class `cls`, pymavlink's)
        as one numpy structured array in wire order, counted as decoded: a struct unpack of
        many frames at once. Only classes without array fields (``cls.unpacker.format``
        of plain scalars); a payload cannot fail to unpack (zero-padded, as MAVLink 2 trims)."""
        dtype = _wire_dtype(cls)
        start = blk.start[sel]
        hlen = np.where(self._a[start] == _V2, 10, 6)
        raw = payloads(self._a, start + hlen, self._a[start + 1], dtype.itemsize)
        self.stats.decoded += len(start)
        self.stats.skipped -= len(start)
        return raw.view(dtype).reshape(-1)

    def _timestamps(self, r: np.ndarray) -> np.ndarray:
        a = self._a
        ts = np.zeros(len(r), np.uint64)
        for k in range(8):  # big-endian microseconds
            ts = (ts << np.uint64(8)) | a[r + k].astype(np.uint64)
        return ts.astype(np.int64)

    def _repair(self, pos: int, last_ts: int | None) -> tuple[int | None, int]:
        """The record at `pos` could not be confirmed by header: (its offset if it is a record
        after all, the next position). Counts what is wrong with it."""
        mm, n = self._mm, self._size
        assert mm is not None
        st, c = self.stats, self.stats.counters
        h = header_at(mm, pos + 8, n) if pos + 9 <= n else False
        ts = _TS.unpack_from(mm, pos)[0] if pos + 8 <= n else None
        in_window = ts is None or last_ts is None or abs(ts - last_ts) <= _WINDOW_US
        if h is False and in_window:
            c["truncated"] += 1
            st.bad_frames += 1
            return None, n
        if h and in_window:
            end = pos + 8 + h.length
            if end == n or (end + 8 < n and mm[end + 8] in (_V2, _V1)):
                return pos, end
            if crc_ok(mm, pos + 8, n):  # the next record is damaged, not this one
                return pos, end
            if h.msgid in _KNOWN:
                c["crc_mismatch"] += 1
                st.bad_frames += 1
                return None, self._resync(pos + 1, last_ts)
        nxt = self._resync(pos + 1, last_ts)
        c["garbage"] += 1
        c["garbage_bytes"] += nxt - pos
        st.bad_frames += 1
        return None, nxt

    def _block(self, r: np.ndarray, ts: np.ndarray, last_ts: int | None) -> Block:
        """Check the CRC of every record of a block and count; the requested good ones.
        They are counted as skipped until decoded (`decode`, `unpack`)."""
        a = self._a
        st, c = self.stats, self.stats.counters
        q = r + 8
        v2 = a[q] == _V2
        plen = a[q + 1].astype(np.int64)
        inc = np.where(v2, a[q + 2], 0)
        msgid = np.where(v2, a[q + 7].astype(np.int64) | (a[q + 8].astype(np.int64) << 8)
                         | (a[q + 9].astype(np.int64) << 16), a[q + 5])  # fmt: skip
        known = known_ids(msgid)
        good = ~known  # an unknown id cannot be checked: counted apart, not a bad frame
        kq = np.flatnonzero(known)
        good[kq] = crc_ok_many(a, q[kq], np.where(v2, 10, 6)[kq] + plen[kq], msgid[kq])
        prev = np.empty_like(ts)
        prev[1:] = ts[:-1]
        prev[0] = ts[0] if last_ts is None else last_ts
        n_bad = len(r) - int(good.sum())
        if n_bad:
            c["crc_mismatch"] += n_bad
            st.bad_frames += n_bad
        for key, hits in (("unknown_msgid", ~known), ("mavlink1", good & ~v2),
                          ("signed", good & (inc != 0)),
                          ("timestamp_backwards", good & (ts < prev))):  # fmt: skip
            k = int(hits.sum())
            if k:
                c[key] += k
        st.records += len(r) - n_bad
        wanted = good & known
        if self._wanted_by_id is not None:
            wanted &= self._wanted_by_id[np.where(known, msgid, 0)]
        sel = np.flatnonzero(wanted)
        st.skipped = st.records - st.decoded - c["unknown_msgid"]
        q = q[sel]
        length = np.where(v2, 12 + 13 * (inc != 0), 8)[sel] + plen[sel]
        v1 = ~v2[sel]
        return Block(ts[sel], q, q + length, msgid[sel],
                     a[np.where(v1, q + 3, q + 5)].astype(np.int64),
                     a[np.where(v1, q + 4, q + 6)].astype(np.int64))


_WIRE_TYPES = {"B": "u1", "b": "i1", "H": "<u2", "h": "<i2", "I": "<u4", "i": "<i4",
               "Q": "<u8", "q": "<i8", "f": "<f4", "d": "<f8", "c": "S1"}  # fmt: skip


def _wire_dtype(cls: Any) -> np.dtype:
    """numpy's dtype of a pymavlink message class's wire payload (its struct format)."""
    fmt = cls.unpacker.format
    fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
    codes = fmt.lstrip("<")
    if any(ch not in _WIRE_TYPES for ch in codes):
        raise ValueError(f"{cls.msgname}: array fields, no bulk unpack ({fmt})")
    return np.dtype([(name, _WIRE_TYPES[ch]) for name, ch in zip(cls.ordered_fieldnames,
                                                                  codes, strict=True)])


def _first_out_of_window(ts: np.ndarray, last_ts: int | None) -> int:
    """Index of the first record whose timestamp is more than 3 days from its predecessor's
    (the first one against `last_ts`), or len(ts)."""
    prev = np.empty_like(ts)
    prev[1:] = ts[:-1]
    prev[0] = ts[0] if last_ts is None else last_ts
    bad = np.flatnonzero(np.abs(ts - prev) > _WINDOW_US)
    return int(bad[0]) if len(bad) else len(ts)
