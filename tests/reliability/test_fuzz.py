"""Issue 6: everything that reads input, fuzzed: >= 100,000 generated inputs, no exception
escapes; generated invalid configs always exit 2 naming the key."""

import math
import random
import string

from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from companion.config import ConfigError, from_dict
from companion.core.engagement import (
    Engagement,
    EngagementSettings,
    FollowerFix,
    FollowerMode,
    FollowerWind,
    LeaderFix,
    Stop,
    Tick,
)
from companion.core.estimator import Fix
from companion.core.pipeline import Pipeline
from companion.guidance.scenario import Scenario
from companion.link._mav import mavlink2
from companion.link.telemetry import TelemetryDecoder

floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
sane = st.floats(-2000.0, 2000.0)
EVENTS_PER_EXAMPLE = 200
EXAMPLES = 600  # 600 x 200 = 120,000 core inputs (plus the decoder's below)


def _fix(draw_t, n, e, vn, ve):
    return Fix(draw_t, n, e, -100.0, vn, ve)


event = st.one_of(
    st.builds(lambda t, n, e, vn, ve: LeaderFix(_fix(t, n, e, vn, ve)),
              st.one_of(st.floats(0, 300), floats), st.one_of(sane, floats), sane, sane, sane),
    st.builds(lambda t, n, e, vn, ve: FollowerFix(_fix(t, n, e, vn, ve)),
              st.one_of(st.floats(0, 300), floats), sane, st.one_of(sane, floats), sane, sane),
    st.builds(FollowerMode, st.floats(0, 300), st.sampled_from(["GUIDED", "LOITER", "AUTO", "RTL",
                                                                "Mode(99)"]), st.booleans()),
    st.builds(FollowerWind, st.floats(0, 300), floats, floats),
    st.builds(Tick, st.one_of(st.floats(0, 1000), floats)),
    st.builds(Stop, st.floats(0, 300), st.text(max_size=5)),
)


@settings(max_examples=EXAMPLES, deadline=None,
          suppress_health_check=[HealthCheck.large_base_example, HealthCheck.data_too_large,
                                 HealthCheck.too_slow])
@given(st.lists(event, min_size=EVENTS_PER_EXAMPLE, max_size=EVENTS_PER_EXAMPLE),
       st.booleans())
# Found by CI-seeded runs of this test alone (issue 10): a huge wind overflowed the wind
# triangle, and back-dated leader fixes skipped the jump test, so the line fit gave make_plan a
# leader speed for which log(1 - eps_v r / v_l) was exactly 0.
@example(events=[FollowerWind(1.0, 0.1, 1e200), FollowerFix(_fix(1.0, 0.0, 0.0, 0.0, 10.0)),
                 FollowerFix(_fix(1.05, 0.0, 0.5, 0.0, 10.0))], takeover=False)
@example(events=[LeaderFix(_fix(0.25, 100.0, 3.6e16, 0.0, 12.0)),
                 LeaderFix(_fix(0.25 - 1e-12, 100.0, -3.6e16, 0.0, 12.0)),
                 LeaderFix(_fix(0.1, 100.0, 1.6e16, 0.0, 12.0)),
                 FollowerMode(0.3, "LOITER", True), FollowerMode(0.31, "GUIDED", True),
                 FollowerFix(_fix(0.3, 0.0, 0.0, 0.0, 10.0))], takeover=True)
# Found by CI's run after the coordinated-turn leader fit landed: Tick(inf) made the status's
# arc extrapolation take sin(inf).
@example(events=[LeaderFix(_fix(0.3, 100.0, 30.0, 0.0, 12.0)), Tick(math.inf),
                 LeaderFix(_fix(7.0, 100.0, 34.0, 20.0, -973.0))], takeover=False)
def test_engagement_core_never_raises(events, takeover):
    core = Engagement(Scenario(engagement_time="min"),
                      EngagementSettings(takeover=takeover, min_leader_fixes=3))
    # A plausible start so that the fuzz reaches the engaged states too.
    for i in range(6):
        core.handle(LeaderFix(Fix(i * 0.05, 100.0, 30.0 + 0.6 * i, -100.0, 0.0, 12.0)))
    core.handle(FollowerMode(0.0, "GUIDED", True))
    for ev in events:
        for out in core.handle(ev):
            fields = out._asdict() if hasattr(out, "_asdict") else vars(out)
            for v in fields.values():
                if isinstance(v, float):
                    assert not math.isnan(v), out  # nothing NaN is ever commanded
    core.summary()
    core.status()


def _random_frames(rng: random.Random, n: int) -> list[bytes]:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    out = []
    for _ in range(n):
        kind = rng.randrange(4)
        if kind == 0:
            msg = mavlink2.MAVLink_global_position_int_message(
                rng.randrange(2**32), rng.randrange(-2**31, 2**31), rng.randrange(-2**31, 2**31),
                rng.randrange(-2**31, 2**31), rng.randrange(-2**31, 2**31),
                rng.randrange(-2**15, 2**15), rng.randrange(-2**15, 2**15),
                rng.randrange(-2**15, 2**15), rng.randrange(2**16))
        elif kind == 1:
            msg = mavlink2.MAVLink_heartbeat_message(rng.randrange(40), rng.randrange(20),
                                                     rng.randrange(256), rng.randrange(2**32),
                                                     rng.randrange(9), 3)
        elif kind == 2:
            msg = mavlink2.MAVLink_wind_message(rng.uniform(-1e9, 1e9), rng.uniform(-1e9, 1e9),
                                                rng.uniform(-1e9, 1e9))
        else:
            msg = mavlink2.MAVLink_system_time_message(rng.randrange(2**64), rng.randrange(2**32))
        frame = bytearray(msg.pack(mav))
        for _ in range(rng.randrange(3)):  # corrupt some bytes: most then fail their CRC
            frame[rng.randrange(len(frame))] = rng.randrange(256)
        out.append(bytes(frame))
    return out


def test_telemetry_decoding_and_pipeline_never_raise():
    """60,000 random and corrupted frames through the parser, the decoder and the pipeline."""
    rng = random.Random(6)
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    decoder = TelemetryDecoder()
    core = Engagement(Scenario(engagement_time="min"))
    pipe = Pipeline(core, leader_sysid=1, follower_sysid=2)
    decoded = 0
    frames = _random_frames(rng, 60_000)
    for i, frame in enumerate(frames):
        for msg in parser.parse_buffer(frame) or []:
            if msg.get_type() == "BAD_DATA":
                continue
            # Alternate the claimed system so both leader and follower paths are exercised.
            msg._header.srcSystem = 1 + (i % 2)
            value = decoder.decode(msg, 1000.0 + i * 0.01)
            if value is not None:
                decoded += 1
                pipe.feed(value)
        parser.buf = bytearray()
        parser.buf_index = 0
        parser.expected_length = mavlink2.HEADER_LEN_V1 + 2
    assert decoded > 5_000
    assert sum(decoder.rejected.values()) > 100  # implausible values are refused and counted


SECTIONS = ["scenario", "formation", "follower", "guidance", "wind", "mavlink", "obstacles"]
junk = st.one_of(st.integers(-10**9, 10**9), st.floats(), st.text(max_size=8), st.booleans(),
                 st.lists(st.integers(), max_size=3), st.none())


@settings(max_examples=1500, deadline=None)
@given(st.dictionaries(st.sampled_from(SECTIONS + ["bogus"]),
                       st.one_of(st.dictionaries(st.text(string.ascii_lowercase + "_", max_size=20),
                                                 junk, max_size=4), junk,
                                 st.lists(st.dictionaries(st.sampled_from(["x", "y", "radius", "z"]),
                                                          junk), max_size=2)),
                       max_size=4))
def test_generated_configs_are_valid_or_name_the_key(raw):
    try:
        from_dict({k: v for k, v in raw.items() if v is not None})
    except ConfigError as exc:
        assert exc.key and str(exc).startswith("invalid configuration: ")
        assert "\n" not in str(exc)
