"""The inputs of the method as frozen values (what a config's [scenario], [formation],
[follower], [guidance], [[obstacles]] and [wind] sections become)."""

from __future__ import annotations

from dataclasses import dataclass, field

from companion.guidance.leader import LeaderTurn
from companion.guidance.obstacles import Obstacle

# The follower's airframe models: the values of sitl_stub's own `model` key
# (companion/offline/airframe.py)
AIRFRAMES = ("fixed_wing", "multirotor")


@dataclass(frozen=True)
class FollowerLimits:
    min_turn_radius: float = 25.0
    stall_speed: float = 8.0
    max_speed: float = 30.0
    initial_heading_deg: float | None = None  # geographic; None: the path's psi_0
    initial_speed: float | None = None  # None: the speed the ideal path needs
    model: str = "fixed_wing"  # the offline simulator's airframe (companion/offline/airframe.py)


@dataclass(frozen=True)
class GuidanceParams:
    speed_advantage: float = 10.0  # r
    kv: float = 1.0
    position_tolerance: float = 0.01  # eps_p, m
    heading_tolerance_deg: float = 0.01  # eps_psi
    speed_tolerance: float = 0.01  # eps_v, m/s
    lead_distance: float = 30.0  # virtual-target distance R, m
    obstacle_test: str = "square"  # or "exact"
    k: float | None = None  # override of Algorithm 1
    heading_gain: float = 2.0  # 1/s, follower heading-hold bandwidth (kinematic model)
    airspeed_gain: float = 1.0  # 1/s, follower airspeed-hold bandwidth
    lee_k: float = 175.0  # m, Lee et al.'s guidance constant
    lee_kp: float = 1.0  # 1/s, Lee et al.'s heading-rate gain
    lee_speed: float | None = None  # m/s, Lee's constant speed; None: the leader's speed
    replan: bool = True  # re-anchor the exponential each tick (guidance.md section 10)
    arrival_hold: float = 1.0  # s the formation must hold before it counts as reached
    # guidance.md section 12: re-plan when the leader's course or speed changed this much
    manoeuvre_course_deg: float = 2.0
    manoeuvre_speed: float = 0.5  # m/s
    slot_frame: str = "leader"  # "leader": the slot rotates with its course; "track": fixed


@dataclass(frozen=True)
class Scenario:
    leader_x0: float = 30.0
    leader_y0: float = 100.0
    leader_speed: float = 12.0
    leader_accel: float = 0.0
    leader_course_deg: float = 90.0
    forward_clearance: float = 25.0
    lateral_clearance: float = 25.0
    engagement_time: float | str = "min"  # seconds, or "min"
    follower: FollowerLimits = field(default_factory=FollowerLimits)
    guidance: GuidanceParams = field(default_factory=GuidanceParams)
    obstacles: tuple[Obstacle, ...] = ()
    wind_north: float = 0.0
    wind_east: float = 0.0
    # Offline only (plan/simulate): the leader's scripted turns, sitl_stub's key and meaning
    # (guidance/leader.py); live, the leader's telemetry says what it does.
    leader_turns: tuple[LeaderTurn, ...] = ()
    leader_turn_rate_deg_s: float | None = None  # None: the stub's 0.8 V / 25 m

    @property
    def y_final(self) -> float:
        """y_f = y_l0 - l_c (guidance.md section 1)."""
        return self.leader_y0 - self.lateral_clearance
