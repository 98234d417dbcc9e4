"""Issue 10, "no silent failure": an exception in any of the service's tasks, its receive
path, a link or a file stops the service loudly: the exit action commanded when engaged, an
error event, one stderr line naming the cause, records flushed, exit 1. Each case injects a
failure into one real part while the service flies the stub."""

import asyncio
import errno
import io
import json

import pytest

from companion.core.engagement import ACTIVE
from companion.link.connection import Link
from companion.link.recorder import EventLog, TlogRecorder
from companion.link.tlog import TlogReader

from .harness import demo_config, fly

INJECT_AT = 20.0  # telemetry s: engaged by then


def _engaged(service) -> bool:
    return service.core.state in ACTIVE and (service.pipeline.last_follower_time or 0) > INJECT_AT


def _armed_raiser(service, exc):
    """A callable that raises `exc` once the service is engaged, and otherwise does nothing."""

    def maybe_raise(*_a, **_k):
        if _engaged(service):
            raise exc

    return maybe_raise


def _failing_task(service, exc):
    async def task():
        while not _engaged(service):
            await asyncio.sleep(0.01)
        raise exc

    return task


def inject_watchdog(service, monkeypatch):
    monkeypatch.setattr(service, "_watchdog", _failing_task(service, RuntimeError("injected")))


def inject_streams(service, monkeypatch):
    monkeypatch.setattr(service, "_keep_streams", _failing_task(service, KeyError("injected")))


def inject_timesync(service, monkeypatch):
    monkeypatch.setattr(service, "_measure_lag", _failing_task(service, ValueError("injected")))


def inject_receive(service, monkeypatch):
    feed = service.pipeline.feed
    raiser = _armed_raiser(service, ZeroDivisionError("injected"))

    def failing_feed(v):
        raiser()
        return feed(v)

    monkeypatch.setattr(service.pipeline, "feed", failing_feed)


def inject_dispatch(service, monkeypatch):
    send = service._send_setpoint
    raiser = _armed_raiser(service, AttributeError("injected"))

    def failing_send(sp):
        raiser()
        return send(sp)

    monkeypatch.setattr(service, "_send_setpoint", failing_send)


def inject_tlog_write(service, monkeypatch):
    # The disk fills: every record() from then on raises, inside the link's reader.
    record = TlogRecorder.record

    def failing_record(self, *a, **k):
        if _engaged(service):
            raise OSError(errno.ENOSPC, "No space left on device")
        return record(self, *a, **k)

    monkeypatch.setattr(TlogRecorder, "record", failing_record)


def inject_tlog_flush(service, monkeypatch):
    async def failing_flush(self):
        while not _engaged(service):
            await asyncio.sleep(0.01)
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(TlogRecorder, "run_periodic_flush", failing_flush)


def inject_event_log(service, monkeypatch):
    log = EventLog.log

    def failing_log(self, kind, **fields):
        if _engaged(service):
            raise OSError(errno.EIO, "Input/output error")
        return log(self, kind, **fields)

    monkeypatch.setattr(EventLog, "log", failing_log)


def inject_link(service, monkeypatch):
    # A link's own heartbeat task dies: without our HEARTBEAT routers drop the companion.
    original = Link.heartbeat_message
    failing_heartbeat_impl = _armed_raiser(service, RuntimeError("injected"))

    def heartbeat(self):
        failing_heartbeat_impl()
        return original(self)

    monkeypatch.setattr(Link, "heartbeat_message", heartbeat)


CASES = {
    "watchdog": (inject_watchdog, "watchdog"),
    "streams": (inject_streams, "streams"),
    "timesync": (inject_timesync, "timesync"),
    "receive": (inject_receive, "receive"),
    "dispatch": (inject_dispatch, "receive"),
    "tlog_write": (inject_tlog_write, "receive"),  # the first write to fail: a setpoint sent
    "tlog_flush": (inject_tlog_flush, "tlog flush"),
    "event_log": (inject_event_log, "event log"),
    "link_heartbeat": (inject_link, "link"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_failure_anywhere_stops_the_service_loudly(tmp_path, monkeypatch, case):
    inject, where = CASES[case]
    cfg, stub = demo_config(tmp_path)
    err = io.StringIO()
    report, service, world = fly(tmp_path, cfg, stub,
                                 prepare=lambda s: inject(s, monkeypatch), errors=err)
    assert report.exit_code == 1
    assert service.failure and service.failure.startswith(where), report.summary["end_reason"]
    lines = [ln for ln in err.getvalue().splitlines() if ln]
    assert len(lines) == 1 and lines[0].startswith(f"companion: error: {where}"), lines
    # Engaged when it failed: the exit action (LOITER) was commanded and taken.
    assert world.vehicle(2).mode == "LOITER"
    assert report.summary["error"] == service.failure
    # Records flushed and closed: the tlog reads to its end; the event log holds the error
    # (unless the event log itself is what failed).
    with TlogReader(tmp_path / "flight.tlog") as reader:
        assert sum(1 for _ in reader) > 100
    if case != "event_log":
        evs = [json.loads(x) for x in (tmp_path / "flight.events.jsonl").read_text().splitlines()]
        errors = [e for e in evs if e["kind"] == "error"]
        assert errors and errors[0]["where"] == where
        assert evs[-1]["kind"] == "end"
