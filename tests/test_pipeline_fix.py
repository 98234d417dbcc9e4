"""pipeline._MasterTimeline._fix builds each Fix without the frozen dataclass's __init__ (it
runs for every sample of every vehicle): the value must be the one Fix(...) makes, field for
field, and stay so if Fix gains a field."""

from __future__ import annotations

import dataclasses

from companion.core.engagement import Engagement
from companion.core.estimator import Fix
from companion.core.pipeline import Pipeline
from companion.geo import LocalFrame
from companion.guidance.scenario import Scenario
from companion.link.telemetry import PositionSample


def test_fix_is_the_dataclass_value():
    p = Pipeline(Engagement(Scenario()), leader_sysid=1, follower_sysid=2)
    p.frame = LocalFrame(-35.36, 149.16, 584.0)
    v = PositionSample(2, "GLOBAL_POSITION_INT", 12.5, 100.0, -35.3612, 149.1634, 612.5, 28.5,
                       3.25, -7.5, 0.125, 45.0)
    made = p._fix(v, 41.75)
    n, e, d = p.frame.to_ned(v.lat, v.lon, v.alt_msl)
    want = Fix(41.75, n, e, d, 3.25, -7.5, 0.125)
    assert made == want
    assert type(made) is Fix
    assert vars(made) == {f.name: getattr(want, f.name) for f in dataclasses.fields(Fix)}
