"""Test-suite settings shared by every folder."""

import os

import pytest
from hypothesis import HealthCheck, settings

# CI must be reproducible: derandomised hypothesis there (a fixed example sequence), random
# exploration on developers' machines where a new failing example is a finding.
settings.register_profile(
    "ci", derandomize=True, print_blob=True, suppress_health_check=[HealthCheck.too_slow]
)
if os.environ.get("CI"):
    settings.load_profile("ci")


# Under pytest-xdist (`.ci/run`'s first pass: `-n 2 --dist loadgroup`) the suite splits in two
# xdist groups, one per worker. A *flight* runs paced vehicles and a service in real time: it
# mostly sleeps (about a quarter to a half of one core), but at 20x one second of telemetry is
# only 50 ms of wall time, so it must never wait for a core. The flights run one after another
# on one worker at normal priority; every other test is CPU-bound, and they run one after
# another on the other worker, at nice 19 (below). Measured: two flights at once beside a
# CPU-bound test, or a flight started from the niced worker, lose their lag or their start.
# A module that flies is listed here, or marks itself `pytest.mark.flight`.
FLIGHT_MODULES = frozenset({
    "faults/test_faultproxy_stub.py",
    "fleet/test_formation_flight.py",
    "fleet/test_loiter_radius.py",
    "fleet/test_shared_link.py",
    "fleet/test_turning_formation_flight.py",
    "manoeuvre/test_mission_leader.py",
    "manoeuvre/test_replay_manoeuvre.py",
    "manoeuvre/test_stub_manoeuvre.py",
    "reliability/test_faults.py",
    "reliability/test_processes.py",
    "reliability/test_signing.py",
    "service/test_failures.py",
    "service/test_follower_state.py",
    "service/test_mavproxy_router.py",
    "service/test_multirotor_follower.py",
    "service/test_service_stub.py",
    "stub/test_mavproxy.py",
    "stub/test_mavproxy_mission.py",
    "stub/test_mavsdk.py",
    "stub/test_mavsdk_mission.py",
    "test_demo_geometry.py",
})
# Flights whose tests share one module-scoped flight (all flights run on one worker, so the
# flight is flown once). The session-scoped `demo_flight` of tests/replay serves CPU-bound
# modules too, so its users stay in the CPU group.
SHARED_FLIGHT_MODULES = frozenset({
    "replay/test_replay_formation.py",
})
_TESTS = os.path.dirname(os.path.abspath(__file__))


def _module(item) -> str:
    return os.path.relpath(str(item.path), _TESTS).replace(os.sep, "/")


def _is_flight(item) -> bool:
    m = _module(item)
    return (m in FLIGHT_MODULES or m in SHARED_FLIGHT_MODULES
            or item.get_closest_marker("flight") is not None)


# CPU-bound tests that use both cores on their own (process pools, a dask LocalCluster, the
# benchmarks' smoke runs that start several processes or pools): `.ci/run` runs them in a
# second, serial pass, with nothing beside them, so that no flight ever shares the machine with
# one. The other Monte Carlo and benchmark tests are one process each: they run in the CPU
# group beside the flights (which are pass 1's longer half: 515 s of flights against 273 s of
# CPU-bound tests, measured on 0e1e3e1). A test marks itself `pytest.mark.exclusive` when it
# needs the machine to itself for another reason (the formation demo at 20x:
# tests/fleet/test_formation_flight.py).
EXCLUSIVE_MODULES = frozenset({
    "montecarlo/test_bench_scale_smoke.py",
    "montecarlo/test_bench_smoke.py",
    "montecarlo/test_dask_determinism.py",
    "montecarlo/test_determinism.py",
    "montecarlo/test_issue10_outputs.py",
    "montecarlo/test_mc_cli.py",
    "benchmarks/test_bench_formation_smoke.py",
    "benchmarks/test_bench_service_smoke.py",
    # Four or five vehicles in a stub process and the service with its proxies in this one:
    # beside the CPU-bound tests (niced) two fresh-clone CI runs of nine each lost one of
    # these flights to an early lag failsafe (the vCPUs slow each other; niceness does not help)
    "fleet/test_formation_flight.py",
})


_NICED = False


def pytest_runtest_setup(item):
    """Under xdist, the worker that runs the CPU-bound tests lowers its priority (and its
    children's) once: a flight's stub and service then always get the CPU they ask for,
    while the CPU-bound tests take what is left of the two cores."""
    global _NICED
    if not _NICED and os.environ.get("PYTEST_XDIST_WORKER") and not _is_flight(item):
        _NICED = True
        os.nice(19)


def pytest_collection_modifyitems(config, items):
    # xdist schedules its largest unit first (loadscope reorder), so the CPU group starts at
    # once on one worker and the flights, one unit each, share the others.
    for item in items:
        if _module(item) in EXCLUSIVE_MODULES:
            item.add_marker(pytest.mark.exclusive)
        item.add_marker(pytest.mark.xdist_group("flights" if _is_flight(item) else "cpu"))
