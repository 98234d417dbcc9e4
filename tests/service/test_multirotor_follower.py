"""Issue 13: the companion's velocity output flies the stub's multirotor model too (the
ArduCopter face's default), not only the fixed wing."""

from .harness import demo_config, events, fly, slot_distance_from_tlog


def test_velocity_output_flies_the_multirotor_follower_into_formation(tmp_path):
    cfg, stub = demo_config(tmp_path)
    head, sep, follower = stub.partition('role = "follower"')
    assert 'model = "fixed_wing"' in follower
    stub = head + sep + follower.replace('model = "fixed_wing"', 'model = "multirotor"')
    report, service, world = fly(tmp_path, cfg, stub)
    s = report.summary
    assert world.vehicle(2).cfg.model == "multirotor"
    assert report.exit_code == 0 and s["reached"], s["end_reason"]
    assert abs(s["engagement_time_error_pct"]) <= 0.5, s["engagement_time_error_pct"]
    assert slot_distance_from_tlog(tmp_path / "flight.tlog", events(tmp_path)) < 1.0
