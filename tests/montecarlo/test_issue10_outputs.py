"""Issue 10's Monte Carlo items: samples.csv's columns are unique, and the ideal model does not
claim worker processes it does not use."""

import csv
import json

import numpy as np

from companion.offline.montecarlo.settings import draw, load_campaign

from .conftest import CASE2, companion


def test_samples_csv_columns_are_unique_and_say_which_engagement_time(tmp_path):
    out = tmp_path / "mc"
    p = companion("montecarlo", CASE2, "--n", "50", "--seed", "4", "--json", "--out", out)
    assert p.returncode == 0, p.stderr
    with open(out / "samples.csv", newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    header = rows[0]
    assert len(header) == len(set(header)), sorted(h for h in header if header.count(h) > 1)
    # The drawn (requested) t_f and the plan's t_f are two columns with two names.
    requested = np.array([float(r[header.index("engagement_time_requested")]) for r in rows[1:]])
    cfg, campaign = load_campaign(CASE2)
    np.testing.assert_array_equal(requested, draw(cfg, campaign, 50, 4)["engagement_time"])
    planned = [r[header.index("engagement_time")] for r in rows[1:]]
    feasible = [r[header.index("feasible")] == "True" for r in rows[1:]]
    assert all((t != "") == f for t, f in zip(planned, feasible, strict=True))


def test_the_ideal_model_reports_no_worker_processes():
    p = companion("montecarlo", CASE2, "--n", "300", "--workers", "2")
    assert p.returncode == 0, p.stderr
    wall = p.stdout.strip().splitlines()[-1]
    assert wall.startswith("wall ") and "worker" not in wall, wall
    assert "in this process" in wall
    j = companion("montecarlo", CASE2, "--n", "300", "--workers", "2", "--json")
    timing = json.loads(j.stdout)["timing"]
    assert timing["workers"] == 1 and timing["executor"] == "in-process"
