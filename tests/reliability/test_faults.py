"""Issue 6: the service under faults, against the stub through the fault proxy."""

import json

import pytest

from companion.core.engagement import LeaderFix
from companion.link.tlog import TlogReader
from companion.testing.faultproxy import Faults
from tests.harness import assert_reached

from .proxied import fly_proxied


def _events(tmp):
    return [json.loads(x) for x in (tmp / "flight.events.jsonl").read_text().splitlines()]


def test_loss_and_delay_still_reach_formation(tmp_path):
    """20 % loss and 100 ms +- 50 ms delay on both links, both directions: |e_t| <= 1 %."""
    f = Faults(loss=0.2, delay_s=0.1, jitter_s=0.05)
    report, service, _, proxies = fly_proxied(tmp_path, f, f)
    s = report.summary
    assert_reached(report, tmp_path / "flight.events.jsonl")
    print(f"loss+delay: e_t {s['engagement_time_error_pct']:+.3f} %")
    assert abs(s["engagement_time_error_pct"]) <= 1.0
    for p in proxies.values():
        assert p.stats["up"]["dropped"] > 100 and p.stats["up"]["delayed"] > 1000
    assert proxies["follower"].stats["down"]["delayed"] > 100  # the setpoints were delayed too
    assert proxies["follower"].stats["down"]["dropped"] > 50


def test_corruption_never_crashes_and_no_setpoint_from_a_bad_frame(tmp_path):
    f = Faults(corrupt_per_byte=1e-3)
    report, service, _, proxies = fly_proxied(tmp_path, f, f)
    s = report.summary
    assert report.exit_code in (0, 1)  # ended by the engagement, not by an exception
    assert s["links"]["follower"]["bad_data"] + s["links"]["leader"]["bad_data"] > 0
    assert sum(p.stats["up"]["corrupted"] for p in proxies.values()) > 50
    # Every setpoint was computed from a follower fix that arrived intact (CRC-checked, in
    # the tlog: the recorder keeps only valid frames).
    fixes, setpoints = set(), []
    with TlogReader(tmp_path / "flight.tlog",
                    types=["GLOBAL_POSITION_INT", "SET_POSITION_TARGET_LOCAL_NED"]) as r:
        for _, m in r:
            if m.get_type() == "GLOBAL_POSITION_INT" and m.get_srcSystem() == 2:
                fixes.add(m.time_boot_ms)
            elif m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.get_srcComponent() == 191:
                setpoints.append(m.time_boot_ms)
    # ...except the first, sent at the HEARTBEAT that showed GUIDED (the engagement start,
    # computed from the latest intact fix).
    t0 = next(e["t0"] for e in _events(tmp_path) if e["kind"] == "engagement")
    assert setpoints and set(setpoints) - {round(t0 * 1000)} <= fixes
    print(f"corruption: bad frames {s['links']['follower']['bad_data']}"
          f" + {s['links']['leader']['bad_data']}, e_t {s['engagement_time_error_pct']:+.3f} %")
    assert_reached(report, tmp_path / "flight.events.jsonl")


def test_leader_cut_for_3_s_then_restored(tmp_path):
    """leader_timeout 1 s + failsafe_hold 3 s: a 3 s cut dead-reckons and resumes (README)."""

    def cut(proxies, world):
        proxies["leader"].cut("up", 3.0)

    report, service, _, _ = fly_proxied(tmp_path, actions=[(40.0, cut)])
    evs = _events(tmp_path)
    notices = [e["text"] for e in evs if e["kind"] == "notice"]
    assert any("holding its last course" in t for t in notices)
    assert any("regained" in t for t in notices)
    assert not [e for e in evs if e["kind"] == "transition" and e["new"] == "failsafe"]
    print(f"leader cut 3 s: e_t {report.summary['engagement_time_error_pct']:+.3f} %")
    assert_reached(report, tmp_path / "flight.events.jsonl")
    assert abs(report.summary["engagement_time_error_pct"]) <= 1.0


def test_duplicated_and_reordered_telemetry_never_moves_the_estimate_backwards(tmp_path):
    # A held-back unit goes out after its successor, or after reorder_hold_s if none comes.
    # The companion's uplink is sparse (HEARTBEAT, TIMESYNC), so a held TIMESYNC request waits
    # the whole hold: with the default 1 s, three in a row measure a 0.5 s lag against the
    # 1 s max_telemetry_lag, and a scheduler hiccup of 50 ms wall (proxied.SPEEDUP, 10x) on a
    # busy machine then fails the flight safe. A quarter second keeps reordering a reordering.
    f = Faults(duplicate=0.2, reorder=0.2, reorder_hold_s=0.25)
    seen = []

    def hook(service):
        core = service.core
        handle = core.handle

        def watched(event):
            out = handle(event)
            latest = core.leader.latest
            if isinstance(event, LeaderFix) and latest is not None:
                seen.append((latest.time, core.follower.time if core.follower else None))
            return out

        core.handle = watched

    report, service, _, proxies = fly_proxied(tmp_path, f, f, service_hook=hook)
    assert sum(p.stats["up"]["duplicated"] + p.stats["up"]["reordered"]
               for p in proxies.values()) > 100
    leader_times = [a for a, _ in seen]
    follower_times = [b for _, b in seen if b is not None]
    assert leader_times == sorted(leader_times)
    assert follower_times == sorted(follower_times)
    assert_reached(report, tmp_path / "flight.events.jsonl")
    assert report.summary["rejected"].get("follower_old", 0) > 0  # duplicates were refused


@pytest.mark.parametrize("stream", ["GLOBAL_POSITION_INT"])
def test_cut_of_one_message_stream_only(tmp_path, stream):
    """A cut filtered by message id: positions lost, heartbeats still flowing -> failsafe."""

    def cut(proxies, world):
        proxies["leader"].cut("up", None, msg_ids=[stream])

    report, service, world, _ = fly_proxied(tmp_path, actions=[(30.0, cut)])
    assert service.core.state.value == "failsafe"
    assert world.vehicle(2).mode == "LOITER"
