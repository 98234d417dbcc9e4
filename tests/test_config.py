"""The key reference: one table feeds the validator and the README."""

import dataclasses
from pathlib import Path

from companion.config import KEYS, MavlinkConfig, from_dict, reference_markdown
from companion.guidance.formation import FormationSettings
from companion.guidance.scenario import FollowerLimits, GuidanceParams, Scenario

ROOT = Path(__file__).resolve().parents[1]


def _defaults(cls):
    return {f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}


def test_key_defaults_equal_the_dataclass_defaults():
    owners = {
        "scenario": Scenario, "formation": Scenario, "follower": FollowerLimits,
        "guidance": GuidanceParams, "mavlink": MavlinkConfig,
    }
    for key in KEYS:
        cls = owners.get(key.section)
        if cls is None:
            continue
        if key.section == "formation" and key.name not in _defaults(Scenario):
            cls = FormationSettings  # the keys of several followers (guidance.md section 11)
        assert _defaults(cls)[key.name] == key.default, key.path


def test_every_key_has_unit_range_and_meaning():
    for key in KEYS:
        assert key.unit and key.allowed and key.meaning, key.path


def test_readme_reference_is_generated_from_keys():
    readme = (ROOT / "README.md").read_text()
    start, end = "<!-- config-reference:start -->\n", "<!-- config-reference:end -->"
    section = readme[readme.index(start) + len(start):readme.index(end)]
    assert section == reference_markdown(), "regenerate it: python -m companion.config"


def test_empty_config_is_valid_and_all_defaults():
    cfg = from_dict({})
    assert cfg.scenario == Scenario()
    assert cfg.mavlink == MavlinkConfig()
