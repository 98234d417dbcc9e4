"""The formation's one timeline (companion/core/clock.py) after a scheduling stall, pure: datagrams
with their telemetry times and the local times they are read at, as a loaded host reads them.

Against the stub at 20x, 20 Hz of telemetry is 400 datagrams a wall second per vehicle; a
process starved of the CPU for 0.3 s then reads each link's backlog in one burst, every
datagram of it late by up to the stall. Before the clock kept its samples over telemetry time
(clock.BUCKET_S) and learnt the rate from their least-delay line (clock.support_line), the
rate learnt over the last 64 master samples (0.16 s of wall time) came out about 2000 after
such a burst: the watchdog's telemetry time ran tens of seconds ahead (a silent follower
ticked alone found the leader lost), and a follower not yet tied through SYSTEM_TIME was
mapped 3.4 s ahead of its true time, or 5 s behind for good when its fresh datagram was read
before the master's backlog."""

import math
import random

import pytest

from companion.core.clock import TelemetryClock

SPEEDUP, HZ = 20.0, 20.0
BOOT_OFFSET = 37.0  # s: the follower booted 37 s before the master (its own time_boot_ms)
# s of telemetry after which the errors are looked at: the least offset of the first seconds,
# learnt before the rate is (about 50 ms too small here), is kept for OFFSET_BUCKETS.
SETTLED = 45.0


def _reads(stalls, seed, seconds=120.0):
    """(local read time, source, master-timeline send time), in the order they are read: a
    jittered delay for each datagram, and every datagram sent during a stall read at its end,
    one link's backlog after the other's (each link first in, first out)."""
    rnd = random.Random(seed)
    reads, last = [], {}
    for i in range(int(HZ * seconds)):
        t = i / HZ
        sent = t / SPEEDUP
        for src in ("master", "follower"):
            r = sent + rnd.expovariate(1 / 0.001)
            for at, length, first in stalls:
                if at <= r < at + length:
                    r = at + length + (0.0 if src == first else 0.01) + (sent - at) * 0.01
            r = max(r, last.get(src, 0.0) + 1e-6)
            last[src] = r
            reads.append((r, src, t))
    return sorted(reads)


def _fly(reads):
    """Feed the clock as FleetPipeline does; the worst errors of the follower's mapped times
    (either way), of the watchdog's `now` ahead of the true master time (behind it is only
    what is not read yet: a backlog) and of the rate above the true one (below, for a few
    seconds after a stall, the watchdog and the TIMESYNC lag are late, never early)."""
    clock = TelemetryClock()
    worst_map = 0.0
    worst_now = worst_rate = -math.inf
    for local, src, t in reads:
        if src == "master":
            clock.observe_master(t, local)
        elif clock.started:
            mapped = clock.to_master("follower", t + BOOT_OFFSET, local)
            if t > SETTLED:
                worst_map = max(worst_map, mapped - t, key=abs)
        if t > SETTLED:
            # The watchdog asks 10 ms after each read; datagrams are never read before they
            # are sent, so the master's true time then is at least (local + 0.01) x speed-up.
            true_now = (local + 0.01) * SPEEDUP
            worst_now = max(worst_now, clock.now(local + 0.01) - true_now)
            worst_rate = max(worst_rate, clock.rate() / SPEEDUP - 1.0)
    return worst_map, worst_now, worst_rate


@pytest.mark.parametrize("first", ["master", "follower"])
@pytest.mark.parametrize("stall", [0.2, 0.3, 0.5, 1.0])
def test_a_stall_moves_no_clock(stall, first):
    """A stall of `stall` s of wall time (4-20 s of telemetry) at 60 s, its backlog read with
    either link first: the follower's mapped times, the watchdog's time and the rate stay
    what they were (within 20 ms of telemetry), and neither the watchdog's time nor the rate
    is ever ahead (20 ms, 2 %). Before: the follower up to 8 s off, the watchdog up to 45 s
    ahead, the rate 100 times too large."""
    worst_map, worst_now, worst_rate = _fly(_reads([(3.0, stall, first)], seed=1))
    assert abs(worst_map) < 0.02, worst_map
    assert worst_now < 0.02, worst_now
    assert worst_rate < 0.02, worst_rate


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_jitter_alone_keeps_the_timeline(seed):
    """No stall, only the delays of a busy loopback (1 ms on average): within 20 ms."""
    worst_map, worst_now, worst_rate = _fly(_reads([], seed))
    assert abs(worst_map) < 0.02 and worst_now < 0.02 and worst_rate < 0.02


def test_a_source_slower_than_its_pace_is_followed():
    """A stub starved of the CPU runs at 13x for 20 s of its telemetry, then at 20x again (no
    stall of ours: every datagram read at once): within 7 s of telemetry the rate is the
    source's own pace, and the watchdog's time is never more than 0.1 s ahead of it."""
    clock = TelemetryClock()
    sent, t, worst_now = 0.0, 0.0, -math.inf
    paces = []
    while t < 120.0:
        pace = 13.0 if 60.0 <= t < 80.0 else SPEEDUP
        clock.observe_master(t, sent + 0.0005)
        worst_now = max(worst_now, clock.now(sent + 0.01) - (t + 0.01 * pace))
        paces.append((t, pace, clock.rate()))
        t, sent = round(t + 1 / HZ, 6), sent + 1 / HZ / pace
    assert worst_now < 0.1, worst_now
    # 7 s: clock.PACE_BUCKETS (6 s of telemetry) and the bucket being filled
    settled = [(t, p, r) for t, p, r in paces if 67.0 <= t < 80.0 or t >= 87.0]
    assert len(settled) > 600
    assert all(abs(r / p - 1.0) < 0.02 for _, p, r in settled)


def test_the_support_line_is_the_least_delay_one():
    """Points on local = 2 + telemetry / 20 plus a delay each, some read late in a burst: the
    line is the zero-delay one, whatever the burst."""
    from companion.core.clock import ClockSample, support_line

    rnd = random.Random(4)
    pts = []
    for k in range(40):
        t = float(k)
        delay = 0.0 if k % 3 == 0 else rnd.uniform(0.0, 0.003)
        if 20 <= k < 30:
            delay = 0.6 - 0.05 * (k - 20)  # a backlog read at once after a stall
        pts.append(ClockSample(t, 2.0 + t / SPEEDUP + delay))
    p, rate = support_line(pts)
    assert rate == pytest.approx(SPEEDUP, rel=1e-9)
    assert p.local - p.telemetry / SPEEDUP == pytest.approx(2.0, abs=1e-12)


def test_tied_sources_stay_exact_and_a_reboot_starts_afresh():
    """SYSTEM_TIME ties stay exact whatever the filter does; a master reboot (its time back by
    more than 5 s) forgets the learnt rate and offsets."""
    clock = TelemetryClock()
    for i in range(400):
        clock.observe_master(i / HZ, i / HZ / SPEEDUP)
    clock.observe_unix("master", 10.0, 1000.0)
    clock.observe_unix("leader", 50.0, 1000.0)
    assert clock.to_master("leader", 60.0, 1.0) == 20.0
    assert clock.rate() == pytest.approx(SPEEDUP, rel=1e-6)
    clock.observe_master(0.0, 100.0)  # rebooted
    assert clock.rate() == 1.0
