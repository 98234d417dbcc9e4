"""tlog recorder (MAVProxy format) and a JSON-lines event log beside it.

Format: each record is an 8-byte big-endian unsigned microsecond UNIX timestamp
followed by the raw MAVLink frame, exactly as MAVProxy writes it
(``mavproxy.py``: ``struct.pack('>Q', usec) + m.get_msgbuf()``) and as pymavlink's
``mavlogfile``/``mavmmaplog`` read it back.  Timestamps come from an injected wall
clock so tests (and replays) control them.

Durability: the file is buffered; it is flushed on a write when at least
``flush_interval_s`` of wall-clock time has passed since the last flush, and
``run_periodic_flush`` flushes pending data while the link is idle, so at most
``flush_interval_s`` (default 0.5 s) of data is ever only in memory.
"""

from __future__ import annotations

import json
import math
import struct
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO, TextIO

__all__ = ["EventLog", "TlogRecorder", "events_path_for"]

_TS = struct.Struct(">Q")


def events_path_for(tlog_path: str | Path) -> Path:
    """``flight.tlog`` -> ``flight.events.jsonl`` (same directory)."""
    p = Path(tlog_path)
    stem = p.name[: -len(".tlog")] if p.name.endswith(".tlog") else p.name
    return p.with_name(stem + ".events.jsonl")


class _Flushing:
    """A record file flushed at least every `flush_interval_s` of wall time (tlog, events)."""

    _BINARY: bool  # a tlog (bytes) or JSON lines (text)

    def __init__(self, path: str | Path, *, wall_clock: Callable[[], float] = time.time,
                 flush_interval_s: float = 0.5) -> None:  # fmt: skip
        if not flush_interval_s > 0:
            raise ValueError(f"flush_interval_s must be > 0, got {flush_interval_s}")
        self.path = Path(path)
        # closed in close()
        binary = self._BINARY
        encoding = None if binary else "utf-8"
        self._f: Any = open(self.path, "wb" if binary else "w", encoding=encoding)  # noqa: SIM115
        self._clock = wall_clock
        self.flush_interval_s = flush_interval_s
        self._last_flush = wall_clock()
        self._dirty = False
        self.flushes = 0
        self.closed = False

    def _file(self) -> BinaryIO | TextIO:
        return self._f

    def close(self) -> None:
        if not self.closed:
            self._f.flush()
            self._f.close()
            self.closed = True

    def _after_write(self, now: float) -> None:
        self._dirty = True
        if now - self._last_flush >= self.flush_interval_s:
            self.flush(now)

    def flush(self, now: float | None = None) -> None:
        if self.closed:
            return
        self._file().flush()
        self._dirty = False
        self.flushes += 1
        self._last_flush = self._clock() if now is None else now

    def flush_if_due(self) -> bool:
        """Flush if data is pending and the interval has elapsed; True if flushed."""
        if self._dirty and self._clock() - self._last_flush >= self.flush_interval_s:
            self.flush()
            return True
        return False

    async def run_periodic_flush(self) -> None:
        """Background task: flush pending data within ``flush_interval_s`` while idle."""
        import asyncio  # here: a replay reads events_path_for without the event loop's imports

        while not self.closed:
            await asyncio.sleep(self.flush_interval_s / 2)
            if self._dirty:
                self.flush_if_due()


class TlogRecorder(_Flushing):
    """Append every received and sent frame to a tlog."""

    _BINARY = True
    records = 0  # frames written (set on the instance by record)

    def record(self, msgbuf: bytes | bytearray, when: float | None = None) -> None:
        """Write one frame stamped `when` (the link's receive time), else the wall clock now.

        Stamping a received frame with the very time the service used for it is what lets
        a replay feed the engagement core the same inputs, bit for bit.
        """
        if self.closed:
            return
        now = self._clock() if when is None else when
        usec = round(now * 1e6) if math.isfinite(now) and now > 0 else 0
        self._f.write(_TS.pack(usec) + bytes(msgbuf))
        self.records += 1
        self._after_write(self._clock() if when is not None else now)


class EventLog(_Flushing):
    """JSON lines: ``{"t": <wall s>, "kind": ..., **fields}``, one per event."""

    _BINARY = False
    events = 0  # events written (set on the instance by write)

    @classmethod
    def beside(cls, tlog_path: str | Path, **kw: Any) -> EventLog:
        return cls(events_path_for(tlog_path), **kw)

    def log(self, kind: str, **fields: Any) -> None:
        if self.closed:
            return
        now = self._clock()
        # JSON has no NaN/inf: store them as null rather than writing invalid JSON
        clean = {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in fields.items()
        }
        rec = {"t": now, "kind": kind, **clean}
        self._f.write(json.dumps(rec, default=_jsonable, allow_nan=False) + "\n")
        self.events += 1
        self._after_write(now)


def _jsonable(o: Any) -> Any:
    if hasattr(o, "__dataclass_fields__"):
        return {k: getattr(o, k) for k in o.__dataclass_fields__}
    if isinstance(o, bytes | bytearray):
        return o.hex()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return str(o)
