"""Fast, robust streaming reader for MAVProxy/QGC tlogs.

A tlog is a sequence of records ``>Q microsecond UNIX time`` + one raw MAVLink frame
(MAVProxy ``mavproxy.py`` and pymavlink ``mavutil.mavlogfile``).  The reader

* memory-maps the file (no full load; pages are file-backed and reclaimable),
* reads only the frame header of each record to get its length and message id, and
  skips frames whose id was not requested without touching the payload,
* decodes requested ids with pymavlink (CRC incl. CRC_EXTRA verified there),
* never raises on damaged data: it resynchronises on the next plausible
  ``timestamp + magic`` and counts what happened in ``stats``.

Counting rules (``TlogStats.counters``; ``bad_frames`` = crc_mismatch + garbage +
truncated):

``crc_mismatch``   a frame whose CRC failed (requested ids, or any frame whose length
                   could not be confirmed by the next record's header); dropped.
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
from typing import Any

from ._mav import MAVLinkMessage, mavlink2

__all__ = ["NotATlogError", "TlogReader", "TlogStats", "message_ids"]

_TS = struct.Struct(">Q")
_WINDOW_US = 3 * 24 * 3600 * 1_000_000
_V2, _V1 = 0xFD, 0xFE
_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED
_KNOWN: dict[int, Any] = mavlink2.mavlink_map
_PROBE_BYTES = 1 << 16  # how far into the file we look for a first valid record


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


def _frame_len(buf: Any, q: int, n: int) -> tuple[int, int]:
    """(frame length, msgid) of the frame at q (magic at q), or (-1, -1)/( -2,-2) if
    the header is implausible/truncated."""
    m = buf[q]
    if m == _V2:
        if q + 10 > n:
            return -2, -2
        inc = buf[q + 2]
        if inc & ~_SIGNED:
            return -1, -1
        return (
            buf[q + 1] + (25 if inc else 12),
            buf[q + 7] | (buf[q + 8] << 8) | (buf[q + 9] << 16),
        )
    if m == _V1:
        if q + 6 > n:
            return -2, -2
        return buf[q + 1] + 8, buf[q + 5]
    return -1, -1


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
        self._fh = open(self.path, "rb")  # noqa: SIM115 - closed in close()
        self._size = os.fstat(self._fh.fileno()).st_size
        self._mm: mmap.mmap | None = None
        if self._size:
            self._mm = mmap.mmap(self._fh.fileno(), 0, access=mmap.ACCESS_READ)
            if hasattr(self._mm, "madvise") and hasattr(mmap, "MADV_SEQUENTIAL"):
                self._mm.madvise(mmap.MADV_SEQUENTIAL)
            self._check_is_tlog()

    # --- context / cleanup ---------------------------------------------------------
    def close(self) -> None:
        if self._mm is not None:
            self._mm.close()
            self._mm = None
        self._fh.close()

    def __enter__(self) -> TlogReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- validation ----------------------------------------------------------------
    def _crc_ok(self, p: int, flen: int, msgid: int) -> bool:
        """CRC (with CRC_EXTRA) of the frame starting at p (magic), for a known id."""
        mm = self._mm
        assert mm is not None
        t = _KNOWN.get(msgid)
        if t is None:
            return False
        hlen = 10 if mm[p] == _V2 else 6
        plen = mm[p + 1]
        crc_at = p + hlen + plen
        if crc_at + 2 > self._size:
            return False
        body = mm[p + 1 : crc_at] + bytes((t.crc_extra,))
        return mavlink2.x25crc(body).crc == (mm[crc_at] | (mm[crc_at + 1] << 8))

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
        flen, msgid = _frame_len(mm, r + 8, n)
        if flen < 0:
            return False
        end = r + 8 + flen
        if end > n:
            return False
        if msgid in _KNOWN:
            return self._crc_ok(r + 8, flen, msgid)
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
        mm = self._mm
        if mm is None:
            return
        n = self._size
        st = self.stats
        c = st.counters
        wanted = self._wanted
        known = _KNOWN
        unpack_ts = _TS.unpack_from
        decode = self._mav.decode
        win = _WINDOW_US
        pos = 0
        last_ts: int | None = None
        records = decoded = 0
        try:
            while pos < n:
                if pos + 9 > n:
                    c["truncated"] += 1
                    st.bad_frames += 1
                    break
                ts = unpack_ts(mm, pos)[0]
                q = pos + 8
                m = mm[q]
                ok = True
                if m == _V2:
                    if q + 10 > n:
                        c["truncated"] += 1
                        st.bad_frames += 1
                        break
                    inc = mm[q + 2]
                    if inc & 0xFE:
                        ok = False
                    flen = mm[q + 1] + (25 if inc else 12)
                    msgid = mm[q + 7] | (mm[q + 8] << 8) | (mm[q + 9] << 16)
                elif m == _V1:
                    flen = mm[q + 1] + 8
                    msgid = mm[q + 5]
                else:
                    ok = False
                if ok and last_ts is not None and not last_ts - win <= ts <= last_ts + win:
                    ok = False
                if not ok:
                    nxt = self._resync(pos + 1, last_ts)
                    c["garbage"] += 1
                    c["garbage_bytes"] += nxt - pos
                    st.bad_frames += 1
                    pos = nxt
                    continue
                end = q + flen
                if end > n:
                    c["truncated"] += 1
                    st.bad_frames += 1
                    break
                # Confirm the length with the next record's magic; if it does not line
                # up, the length byte or the following bytes are damaged: the CRC decides.
                if end < n and (end + 8 >= n or mm[end + 8] not in (_V2, _V1)):
                    if not self._crc_ok(q, flen, msgid):
                        if msgid in known:
                            c["crc_mismatch"] += 1
                            st.bad_frames += 1
                            pos = self._resync(pos + 1, last_ts)
                        else:
                            nxt = self._resync(pos + 1, last_ts)
                            c["garbage"] += 1
                            c["garbage_bytes"] += nxt - pos
                            st.bad_frames += 1
                            pos = nxt
                        continue
                if last_ts is not None and ts < last_ts:
                    c["timestamp_backwards"] += 1
                if m == _V1:
                    c["mavlink1"] += 1
                elif inc:
                    c["signed"] += 1
                records += 1
                if wanted is None or msgid in wanted:
                    if msgid not in known:
                        c["unknown_msgid"] += 1
                    else:
                        try:
                            msg = decode(bytearray(mm[q:end]))
                        except Exception:
                            # CRC mismatch (pymavlink checks it with CRC_EXTRA) or a
                            # payload it cannot unpack: the record costs only itself
                            c["crc_mismatch"] += 1
                            st.bad_frames += 1
                            records -= 1
                            last_ts = ts
                            pos = end
                            continue
                        msg._timestamp = ts * 1e-6
                        decoded += 1
                        last_ts = ts
                        pos = end
                        yield ts, msg
                        continue
                elif msgid not in known:
                    c["unknown_msgid"] += 1
                last_ts = ts
                pos = end
        finally:
            st.records += records
            st.decoded += decoded
            st.skipped = st.records - st.decoded - c["unknown_msgid"]
