"""The per-sample outcome fields of a campaign, named once: what a flight returns (the
vectorised models and the scalar path alike), what a scalar row holds, and the columns of the
per-sample table (samples.parquet / samples.csv) in their order.

No imports: the models, the scalar path, the campaign and the store all read these lists.
"""

from __future__ import annotations

# What a flight measures, per sample (nan where not flown); both models and the scalar path.
FLOWN = (
    "engagement_time_actual",
    "terminal_error",
    "terminal_distance",
    "max_turn_rate_deg_s",
    "min_speed",
    "max_speed",
    "max_curvature",
)
# The ideal model has no air mass: its min_airspeed is its min_speed (set by the campaign).
IDEAL_FLOWN = FLOWN
KINEMATIC_FLOWN = FLOWN + ("min_airspeed",)

# A scalar row's numbers (scalar.run_one; feasible / reason / reached beside them).
# arrival_slip_s: how far the engagement core moved the arrival instant past t_f (a turning
# leader made it unachievable; 0 when it held).
FIELDS = ("k", "engagement_time") + KINEMATIC_FLOWN + ("arrival_slip_s",)

# Failure flags, each a fail_<name> column.
FAILURES = ("infeasible", "not_reached", "stall", "turn_rate")

# The outcome columns of the per-sample table, in the table's order (after index and inputs).
OUTPUTS = [
    "feasible",
    "reason",  # plan.RefusalCode's value ("" when feasible)
    "k",
    "engagement_time",
    "reached",
    "engagement_time_actual",
    "engagement_time_error_s",
    "engagement_time_error_pct",
    "terminal_error",
    "terminal_distance",
    "max_turn_rate_deg_s",
    "min_speed",
    "max_speed",
    "min_airspeed",
    "stall_margin",
    "max_curvature",
] + [f"fail_{f}" for f in FAILURES]
# Appended (earlier columns keep their places): the slip, and the arrival error against the
# instant the core reported after it (t_f + slip), for manoeuvring-leader campaigns.
OUTPUTS += ["arrival_slip_s", "arrival_error_reported_s"]

# The statistics of the summary (name, unit): arrival errors over the runs that arrived, the
# rest over the feasible runs.
STAT_FIELDS = (
    ("engagement_time_error_pct", "%"),
    ("engagement_time_error_s", "s"),
    ("terminal_error", "m"),
    ("terminal_distance", "m"),
    ("max_turn_rate_deg_s", "deg/s"),
    ("stall_margin", "m/s"),
    ("min_speed", "m/s"),
    ("max_speed", "m/s"),
    ("k", "m"),
    ("engagement_time", "s"),
)
