"""[[followers]] and the formation keys of [formation]: parsing, defaults, errors naming the key."""

import copy
import json

import pytest

from companion.cli import plan_json
from companion.config import ConfigError, from_dict, load
from companion.guidance.plan import make_plan

from .conftest import CONFIGS, ROOT, companion, raw


def test_v4_parses_with_per_follower_overrides_and_shared_defaults():
    cfg = load(CONFIGS / "v4.toml")
    assert [f.sysid for f in cfg.followers] == [2, 3, 4, 5]
    first, second = cfg.followers[0], cfg.followers[1]
    assert (first.x0, first.y0) == (None, None)  # the first defaults to the origin
    assert first.spec().x0 == 0.0 and first.spec().y0 == 0.0
    assert (second.x0, second.y0) == (-25.0, -30.0)
    assert first.limits.initial_heading_deg == 20.0 and first.limits.initial_speed == 10.0
    assert second.limits.initial_heading_deg is None  # [follower] has none
    assert second.limits.min_turn_radius == 25.0  # from [follower]
    assert first.connection == cfg.mavlink.follower and first.output == cfg.mavlink.output
    assert cfg.formation.min_separation == 15.0
    assert cfg.formation.abort_distance == 7.5  # default: min_separation / 2
    assert cfg.formation.engagement_time == 100.0
    assert cfg.formation.assign == "fixed" and cfg.formation.on_follower_loss == "continue"


def test_follower_limits_override_and_output_and_connection():
    doc = raw("v4.toml")
    doc["followers"][1].update(
        max_speed=22.0, output="arduplane", connection="udpin:127.0.0.1:14561"
    )
    doc["formation"]["separation_abort"] = 5.0
    cfg = from_dict(doc)
    f = cfg.followers[1]
    assert f.limits.max_speed == 22.0 and f.output == "arduplane"
    assert f.connection == "udpin:127.0.0.1:14561"
    assert cfg.followers[0].limits.max_speed == 30.0
    assert cfg.formation.abort_distance == 5.0


ONE_FOLLOWER = sorted((ROOT / "configs").glob("paper/*.toml")) + sorted(
    (ROOT / "configs").glob("demo/case*.toml")
)


@pytest.mark.parametrize("config", ONE_FOLLOWER, ids=lambda p: p.name)
def test_every_existing_one_follower_config_has_no_followers(config):
    assert load(config).followers == ()


def test_one_follower_plan_json_is_exactly_todays():
    p = companion("plan", ROOT / "configs/paper/case2.toml", "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert "followers" not in out and "formation" not in out
    expected = plan_json(make_plan(load(ROOT / "configs/paper/case2.toml").scenario))
    assert out == json.loads(json.dumps(expected))


def _mutate(fn):
    doc = copy.deepcopy(raw("v4.toml"))
    fn(doc)
    return doc


BAD = [
    ("followers[1].speed", lambda d: d["followers"][1].update(speed=3.0)),
    ("followers[2].sysid", lambda d: d["followers"][2].pop("sysid")),
    ("followers[0].forward_clearance", lambda d: d["followers"][0].pop("forward_clearance")),
    ("followers[3].sysid", lambda d: d["followers"][3].update(sysid=2)),
    ("followers[1].sysid", lambda d: d["followers"][1].update(sysid=1)),  # the leader's
    ("followers[1].sysid", lambda d: d["followers"][1].update(sysid=300)),
    ("followers[2].output", lambda d: d["followers"][2].update(output="position")),
    ("followers[1].max_speed", lambda d: d["followers"][1].update(max_speed=7.0)),
    ("formation.assign", lambda d: d["formation"].update(assign="random")),
    ("formation.on_follower_loss", lambda d: d["formation"].update(on_follower_loss="panic")),
    ("formation.min_separation", lambda d: d["formation"].update(min_separation=0.0)),
    ("formation.separation_abort", lambda d: d["formation"].update(separation_abort=20.0)),
    ("formation.forward_clearance", lambda d: d["formation"].update(forward_clearance=25.0)),
    ("guidance.k", lambda d: d["guidance"].update(k=100.0)),
    ("followers", lambda d: d.update(followers=[])),
    ("followers[0]", lambda d: d.update(followers=[3])),
]


@pytest.mark.parametrize("key,change", BAD, ids=[b[0] + str(i) for i, b in enumerate(BAD)])
def test_invalid_formation_configs_name_the_key(key, change):
    with pytest.raises(ConfigError) as err:
        from_dict(_mutate(change))
    assert err.value.key == key


def test_cli_exit_2_one_line_naming_the_missing_start(tmp_path):
    text = (CONFIGS / "v4.toml").read_text().replace("x0 = -25.0\ny0 = -30.0\n", "")
    path = tmp_path / "nostart.toml"
    path.write_text(text)
    p = companion("plan", path)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "followers[1].x0" in lines[0], p.stderr


def test_cli_exit_2_for_slots_closer_than_min_separation(tmp_path):
    text = (CONFIGS / "v4.toml").read_text().replace(
        "min_separation = 15.0", "min_separation = 40.0"
    )
    path = tmp_path / "close.toml"
    path.write_text(text)
    p = companion("plan", path, "--json")
    assert p.returncode == 2
    err = json.loads(p.stdout)  # --json: exactly one object, also on a usage error
    assert err["exit_code"] == 2 and "followers[0].lateral_clearance" in err["error"]
    assert "followers[0].lateral_clearance" in p.stderr  # (25, 25) is 35.4 m from the leader
    assert len(p.stderr.strip().splitlines()) == 1
