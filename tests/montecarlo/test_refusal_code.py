"""make_plan's refusal code (issue 15): one code that the scalar and vectorised campaigns read,
and no import cycle between companion.config and the Monte Carlo settings."""

import copy
import subprocess
import sys

import numpy as np
import pytest

from companion.config import from_dict
from companion.guidance.plan import RefusalCode, make_plan
from companion.offline.montecarlo import ideal
from companion.offline.montecarlo.scalar import run_one
from companion.offline.montecarlo.settings import draw, parse_section

OBSTACLE = [{"x": 150.0, "y": 40.0, "radius": 15.0}]  # across case2's path for t_f in (76, 302)


def _scenario(raw, **changes):
    raw = copy.deepcopy(raw)
    raw.pop("montecarlo", None)
    for where, value in changes.items():
        section, key = where.split("__")
        if section == "obstacles":
            raw["obstacles"] = value
        else:
            raw.setdefault(section, {})[key] = value
    return from_dict(raw).scenario


@pytest.mark.parametrize(
    ("changes", "code", "says"),
    [
        ({"formation__engagement_time": 5.0}, RefusalCode.K_MIN, "outside the achievable set"),
        ({"scenario__leader_x0": 1500.0}, RefusalCode.CATCH_UP, "outside the achievable set"),
        ({"scenario__leader_x0": 10.0}, RefusalCode.STALL, "stall: initial speed below stall"),
        ({"follower__max_speed": 13.0}, RefusalCode.MAX_SPEED, "follower speed exceeds"),
        ({"obstacles__": OBSTACLE}, RefusalCode.OBSTACLES, "[42.186 s, 75.528 s] U [302.166"),
        (
            {"formation__lateral_clearance": 100.0},
            RefusalCode.ENGAGEMENT_TIME,
            "already on the track line",
        ),
    ],
)
def test_make_plan_names_the_refusing_constraint(case2_raw, changes, code, says):
    plan = make_plan(_scenario(case2_raw, **changes))
    assert not plan.feasible
    assert plan.refusal_code is code
    assert says in plan.refusal  # the sentence for a person is still there, beside the code


def test_a_feasible_plan_has_no_code(case2_raw):
    plan = make_plan(_scenario(case2_raw))
    assert plan.feasible and plan.refusal_code is None and plan.refusal is None


def test_scalar_and_vectorised_campaigns_read_the_plans_code(case2_raw):
    # x_l0 in [-40, 1500], t_f in [5, 200]: stall, k_min and catch-up refusals beside feasible ones.
    raw = copy.deepcopy(case2_raw)
    mc = {"leader_x0": [-40.0, 1500.0], "engagement_time": [5.0, 200.0], "leader_y0": [70, 130]}
    campaign = parse_section(mc)
    raw.pop("montecarlo")
    cfg = from_dict(raw)
    s = draw(cfg, campaign, 40, seed=3)
    p = ideal.plan(
        cfg.scenario,
        s["leader_x0"],
        s["leader_y0"],
        s["leader_speed"],
        s["forward_clearance"],
        s["lateral_clearance"],
        s["engagement_time"],
    )
    seen = set()
    for i in range(40):
        row = run_one(cfg, s, i, "ideal", 20.0)
        code = row["reason"]
        assert code == p["reason"][i], i
        if code:
            assert RefusalCode(code).value == code
            seen.add(code)
    assert {"k_min", "catch_up", "stall"} <= seen
    assert np.count_nonzero(p["feasible"]) > 0


def test_config_and_montecarlo_settings_import_one_way():
    # companion.config reads the [montecarlo] key tables (montecarlo.keys), which import
    # nothing of companion; settings imports config. A fresh interpreter shows the direction.
    code = (
        "import sys, companion.config as c\n"
        "assert 'companion.offline.montecarlo.settings' not in sys.modules\n"
        "c.reference_markdown()\n"
        "assert 'companion.offline.montecarlo.settings' not in sys.modules\n"
        "import companion.offline.montecarlo.keys as k\n"
        "src = open(k.__file__).read()\n"
        "assert 'from ..' not in src and 'import companion' not in src\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
