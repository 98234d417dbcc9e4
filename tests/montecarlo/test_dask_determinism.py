"""Same seed, bit-for-bit the same per-sample results: in this process, on local processes, on
a two-worker dask LocalCluster (loopback), and for any chunk size; progress from the futures."""

import json
import os

import numpy as np
import pytest

from companion.offline.montecarlo.campaign import run_campaign, statistics
from companion.offline.montecarlo.settings import draw, draw_chunks, load_campaign

from .conftest import CASE2, companion

distributed = pytest.importorskip("distributed")


def _same(a, b):
    assert a.keys() == b.keys()
    for key in a:
        x, y = np.asarray(a[key]), np.asarray(b[key])
        if x.dtype.kind == "f":
            # Bit for bit (nan included): compare the raw bytes.
            assert x.tobytes() == y.tobytes(), key
        else:
            assert list(x) == list(y), key


def _without_timing(stats):
    return {k: v for k, v in stats.items() if k != "timing"}


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
    ) as c:
        with distributed.Client(c) as client:
            pids = list(client.run(os.getpid).values())
        assert len(pids) == 2
        yield c
    for pid in pids:  # every worker process the cluster started has ended
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


def test_draw_in_chunks_is_the_draw():
    cfg, campaign = load_campaign(CASE2)
    whole = draw(cfg, campaign, 1000, 9)
    for size in (1, 7, 333, 1000, 5000):
        parts = [p for _, p in draw_chunks(cfg, campaign, 1000, 9, size)]
        joined = {k: np.concatenate([p[k] for p in parts]) for k in whole}
        _same(whole, joined)


def test_kinematic_identical_in_process_on_processes_and_on_a_local_cluster(
    short_kinematic, cluster
):
    cfg, campaign = load_campaign(short_kinematic)
    n, seed = 24, 5
    here = run_campaign(cfg, campaign, n, seed, "kinematic", workers=1)
    assert here.executor == "in-process" and here.vectorised
    assert here.arrays["reached"].any()
    runs = [
        run_campaign(cfg, campaign, n, seed, "kinematic", workers=1, chunk_size=5),
        run_campaign(cfg, campaign, n, seed, "kinematic", workers=2, chunk_size=7),
    ]
    done = []
    runs.append(
        run_campaign(
            cfg,
            campaign,
            n,
            seed,
            "kinematic",
            scheduler=cluster.scheduler_address,
            chunk_size=4,
            progress=done.append,
        )
    )
    assert runs[1].executor == "processes" and runs[2].executor == "dask"
    assert runs[2].workers == 2
    # Progress came from the futures, one call per completed chunk of 4.
    assert sum(done) == n and len(done) == 6
    for r in runs:
        _same(here.samples, r.samples)
        _same(here.arrays, r.arrays)
        assert _without_timing(statistics(here)) == _without_timing(statistics(r))


def test_ideal_identical_on_a_local_cluster_for_any_chunk_size(cluster):
    cfg, campaign = load_campaign(CASE2)
    here = run_campaign(cfg, campaign, 3000, 2, "ideal")
    for size in (1000, 2999, 3000):
        there = run_campaign(
            cfg, campaign, 3000, 2, "ideal", scheduler=cluster.scheduler_address, chunk_size=size
        )
        _same(here.arrays, there.arrays)
    odd = run_campaign(cfg, campaign, 3000, 2, "ideal", chunk_size=17)
    _same(here.arrays, odd.arrays)


def test_leader_turn_and_formation_draws_identical_on_a_local_cluster(cluster, case2_raw):
    # The new draws (a leader turn from its own stream; a formation's start offsets from
    # theirs) give the same per-sample results on the cluster as in this process.
    from companion.config import from_dict
    from companion.offline.montecarlo.formation import run_formation_campaign
    from companion.offline.montecarlo.settings import parse_section

    from .conftest import ROOT

    raw = {k: dict(v) for k, v in case2_raw.items() if k != "montecarlo"}
    turn = parse_section(
        dict(
            case2_raw["montecarlo"],
            engagement_time=[45.0, 55.0],
            leader_x0=[25.0, 40.0],
            leader_turn_time=[8.0, 25.0],
            leader_turn_deg=[-90.0, 90.0],
        )
    )
    cfg = from_dict(raw)
    here = run_campaign(cfg, turn, 2, 4, "kinematic", workers=1)
    there = run_campaign(
        cfg, turn, 2, 4, "kinematic", scheduler=cluster.scheduler_address, chunk_size=1
    )
    assert here.scalar_samples == there.scalar_samples == 2
    _same(here.arrays, there.arrays)
    fcfg, fcampaign = load_campaign(ROOT / "configs" / "montecarlo" / "formation-v4.toml")
    a = run_formation_campaign(fcfg, fcampaign, 4, 1, "ideal", workers=1)
    b = run_formation_campaign(
        fcfg, fcampaign, 4, 1, "ideal", scheduler=cluster.scheduler_address, chunk_size=1
    )
    assert b.executor == "dask"
    _same(a.samples, b.samples)
    _same(a.arrays, b.arrays)


def test_cli_scheduler_option_and_config_key(cluster, short_kinematic, tmp_path):
    args = ("montecarlo", short_kinematic, "--n", "6", "--seed", "3", "--model", "kinematic")
    local = companion(*args, "--json")
    remote = companion(*args, "--json", "--scheduler", cluster.scheduler_address)
    assert local.returncode == 0 and remote.returncode == 0, remote.stderr
    a, b = json.loads(local.stdout), json.loads(remote.stdout)
    assert b["timing"]["executor"] == "dask"
    assert b["timing"]["scheduler"] == cluster.scheduler_address
    assert _without_timing(a) == _without_timing(b)
    # The same through [montecarlo] scheduler.
    text = short_kinematic.read_text(encoding="utf-8")
    cfg_path = tmp_path / "remote.toml"
    cfg_path.write_text(
        text.replace("[montecarlo]", f'[montecarlo]\nscheduler = "{cluster.scheduler_address}"'),
        encoding="utf-8",
    )
    keyed = companion("montecarlo", cfg_path, "--n", "6", "--seed", "3", "--model", "kinematic")
    assert keyed.returncode == 0, keyed.stderr
    assert f"dask scheduler {cluster.scheduler_address}, 2 workers" in keyed.stdout


@pytest.mark.parametrize("value", ["localhost:8786", "tcp://host", "tcp://h:99999", "http://h:1"])
def test_bad_scheduler_is_a_usage_error(tmp_path, short_kinematic, value):
    p = companion("montecarlo", short_kinematic, "--n", "2", "--scheduler", value)
    assert p.returncode == 2 and "--scheduler" in p.stderr
    text = short_kinematic.read_text(encoding="utf-8")
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("[montecarlo]", f'[montecarlo]\nscheduler = "{value}"'))
    q = companion("montecarlo", bad, "--n", "2")
    assert q.returncode == 2
    assert len(q.stderr.strip().splitlines()) == 1 and "montecarlo.scheduler" in q.stderr


def test_unreachable_scheduler_is_one_line_exit_1(short_kinematic):
    p = companion(
        "montecarlo", short_kinematic, "--n", "2", "--scheduler", "tcp://127.0.0.1:9", timeout=120
    )
    assert p.returncode == 1
    assert len(p.stderr.strip().splitlines()) == 1 and "127.0.0.1:9" in p.stderr
