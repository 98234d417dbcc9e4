"""Same seed, same results: whatever the number of workers, N, or the run."""

import json

import numpy as np

from companion.offline.montecarlo.campaign import run_campaign, statistics
from companion.offline.montecarlo.settings import draw, load_campaign

from .conftest import CASE2, companion


def _same_arrays(a, b):
    assert a.keys() == b.keys()
    for key in a:
        x, y = np.asarray(a[key]), np.asarray(b[key])
        if x.dtype.kind == "f":
            np.testing.assert_array_equal(x, y, err_msg=key)  # nan == nan here, bit for bit
        else:
            assert list(x) == list(y), key


def _without_timing(stats):
    return {k: v for k, v in stats.items() if k != "timing"}


def test_kinematic_identical_for_one_and_two_workers(short_kinematic):
    cfg, campaign = load_campaign(short_kinematic)
    one = run_campaign(cfg, campaign, 6, 11, "kinematic", workers=1)
    two = run_campaign(cfg, campaign, 6, 11, "kinematic", workers=2)
    _same_arrays(one.samples, two.samples)
    _same_arrays(one.arrays, two.arrays)
    assert _without_timing(statistics(one)) == _without_timing(statistics(two))
    assert one.arrays["feasible"].any()


def test_sample_i_does_not_depend_on_n():
    cfg, campaign = load_campaign(CASE2)
    small, large = draw(cfg, campaign, 10, 3), draw(cfg, campaign, 1000, 3)
    for key in small:
        np.testing.assert_array_equal(small[key], large[key][:10])
    other = draw(cfg, campaign, 10, 4)
    assert not np.array_equal(small["leader_x0"], other["leader_x0"])


def test_ideal_campaign_repeatable_and_models_share_the_draw(short_kinematic):
    cfg, campaign = load_campaign(CASE2)
    a = run_campaign(cfg, campaign, 500, 5, "ideal")
    b = run_campaign(cfg, campaign, 500, 5, "ideal", workers=2)
    _same_arrays(a.arrays, b.arrays)
    assert _without_timing(statistics(a)) == _without_timing(statistics(b))
    # The kinematic campaign flies the very same engagements (same drawn inputs).
    cfg2, campaign2 = load_campaign(short_kinematic)
    k = run_campaign(cfg2, campaign2, 2, 5, "kinematic", workers=1)
    i = run_campaign(cfg2, campaign2, 2, 5, "ideal")
    _same_arrays(k.samples, i.samples)
    np.testing.assert_array_equal(k.arrays["feasible"], i.arrays["feasible"])
    np.testing.assert_allclose(k.arrays["k"], i.arrays["k"], rtol=1e-12)


def test_cli_json_identical_across_workers(short_kinematic):
    runs = [
        companion(
            "montecarlo",
            short_kinematic,
            "--n",
            "4",
            "--seed",
            "2",
            "--model",
            "kinematic",
            "--workers",
            str(w),
            "--json",
        )
        for w in (1, 2)
    ]
    for p in runs:
        assert p.returncode == 0, p.stderr
    a, b = (json.loads(p.stdout) for p in runs)
    assert (a["timing"]["workers"], b["timing"]["workers"]) == (1, 2)
    assert _without_timing(a) == _without_timing(b)
