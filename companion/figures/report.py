"""Figures (PNG) of plans and simulated flights: the figures of the paper's cases.

Everything is drawn in the engagement frame E (guidance/README.md section 1), un-mirrored: X along
the leader's course, Y to the leader's left, heading psi clockwise from +Y (the leader's is
90 deg). Equation numbers in brackets are the paper's.

matplotlib is imported lazily, inside the functions, so that commands which do not plot
(`companion plan`) never pay for it. Figures are built with the object-oriented API
(`matplotlib.figure.Figure`, Agg canvas): nothing is registered with pyplot, so no window can
open, no global figure list grows, and every figure is released when its function returns.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from companion.guidance.path import curvature, lateral

if TYPE_CHECKING:  # pragma: no cover - typing only
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from companion.guidance.obstacles import Obstacle
    from companion.guidance.plan import Plan
    from companion.offline.simulate import SimulationResult

DPI = 110
SIZE = (7.0, 4.5)  # inches; 770 x 495 pixels at DPI
WIDE = (11.0, 4.5)  # two panels side by side

LEADER = "tab:blue"
FOLLOWER = "tab:red"
DESIRED = "black"
TRACK = "0.45"
SLOT = "tab:green"
OBSTACLE_FACE = "0.75"
OBSTACLE_EDGE = "0.3"
LIMIT = "tab:orange"
# Run colours for comparisons: leader is black, so leave it out of the cycle.
RUN_COLOURS = (
    "tab:red",
    "tab:blue",
    "tab:green",
    "tab:purple",
    "tab:orange",
    "tab:brown",
    "tab:pink",
    "tab:olive",
    "tab:cyan",
)


# ----------------------------------------------------------------------------- helpers


def figure(
    size: tuple[float, float] = SIZE, nrows: int = 1, ncols: int = 1, **subplot_kw: Any
) -> tuple[Figure, Any]:
    """A new figure (no pyplot state: safe in threads and tests) with gridded axes."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=DPI, layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=True, **subplot_kw)
    for ax in np.atleast_1d(axes).ravel():
        ax.grid(True, alpha=0.35)
    return fig, axes


def save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=DPI, format="png")
    fig.clear()  # drop the artists now; the Figure itself goes with its last reference
    return path


def finish(
    fig: Figure,
    ax: Axes,
    path: Path,
    *,
    xlabel: str | None = None,
    ylabel: str | None = None,
    title: str | None = None,
    suptitle: str | None = None,
    context: str = "",
    legend: bool = True,
) -> Path:
    """The tail every figure shares: axis labels, a title (`title` on the axes, or a
    `suptitle` above the figure with the run's `context` under it), the legend, the PNG."""
    if xlabel is not None:
        ax.set_xlabel(xlabel)
    if ylabel is not None:
        ax.set_ylabel(ylabel)
    if suptitle is not None:
        headline(ax, suptitle, context)
    elif title is not None:
        ax.set_title(title)
    if legend:
        ax.legend(fontsize=8)
    return _save(fig, path)


def headline(ax: Axes, what: str, context: str = "") -> None:
    """The figure's headline (what and which case) above, the run's details under it."""
    ax.get_figure().suptitle(what, fontsize=10.5)
    if context:
        ax.set_title(context, fontsize=8.5)


# the figures here call these names: tests/test_report.py and test_figures_written.py spy on
# _save (every PNG this module writes goes through it)
_figure, _save, _title = figure, save, headline


def _num(v: Any) -> float:
    """None / inf / non-numbers -> nan (matplotlib leaves a gap there)."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return math.nan
    return f if math.isfinite(f) else math.nan


def _array(values: Iterable[Any]) -> np.ndarray:
    return np.array([_num(v) for v in values], dtype=float)


def _run_context(plan: Plan, result: SimulationResult) -> str:
    """One line naming the run: model, guidance, k, desired and actual t_f, wind."""
    s = plan.scenario
    parts = [f"{result.model} model"]
    if result.guidance != "track":
        parts[0] += f", {result.guidance} guidance"
    if result.k is not None:
        parts.append(f"k = {result.k:.2f} m")
    if result.engagement_time is not None:
        parts.append(f"t_f = {result.engagement_time:.6g} s")
    if result.reached and result.engagement_time_actual is not None:
        parts.append(f"arrived {result.engagement_time_actual:.3f} s")
    else:
        parts.append("slot not reached")
    if result.model == "kinematic" and result.guidance == "track" and (s.wind_north or s.wind_east):
        parts.append(f"wind N {s.wind_north:g}, E {s.wind_east:g} m/s")
    return ", ".join(parts)


def _slot_time(plan: Plan, result: SimulationResult) -> tuple[float | None, str]:
    """The arrival time if the follower got there, else the desired t_f."""
    if result.reached and result.engagement_time_actual is not None:
        return result.engagement_time_actual, "slot at arrival"
    if plan.engagement_time is not None:
        return plan.engagement_time, "slot at t_f (not reached)"
    return None, ""


def _slot(plan: Plan, t: float) -> tuple[float, float]:
    """The formation slot at time t: (x_l(t) - f_c, y_f)."""
    return float(plan.leader.x(t)) - plan.scenario.forward_clearance, plan.y_final


def draw_obstacles(
    ax: Axes, obstacles: Sequence[Obstacle], numbered: bool | None = None, legend: bool = True
) -> None:
    """Circles and their bounding squares [51]; numbered when there are several."""
    from matplotlib.patches import Circle, Rectangle

    numbered = len(obstacles) > 1 if numbered is None else numbered
    for i, o in enumerate(obstacles):
        ax.add_patch(
            Circle(
                (o.x, o.y),
                o.radius,
                facecolor=OBSTACLE_FACE,
                edgecolor=OBSTACLE_EDGE,
                alpha=0.8,
                lw=1.0,
                zorder=2,
                label="obstacle" if (legend and i == 0) else None,
            )
        )
        ax.add_patch(
            Rectangle(
                (o.x - o.radius, o.y - o.radius),
                2 * o.radius,
                2 * o.radius,
                fill=False,
                edgecolor=OBSTACLE_EDGE,
                ls="--",
                lw=0.9,
                zorder=2,
                label="bounding square" if (legend and i == 0) else None,
            )
        )
        if numbered:
            ax.annotate(
                f"O{i + 1}",
                (o.x, o.y + o.radius),
                xytext=(0, 3),
                textcoords="offset points",
                ha="center",
                va="bottom",
                fontsize=8,
                color=OBSTACLE_EDGE,
            )


def _zoom_on_obstacles(ax: Axes, plan: Plan) -> None:
    """Limit X to the obstacles' region (from the start to 1.3 x the farthest right edge)."""
    obstacles = plan.scenario.obstacles
    x_end = 1.3 * max(o.x + o.radius for o in obstacles)
    ax.set_xlim(min(0.0, *(o.x - o.radius for o in obstacles)) - 0.02 * x_end, x_end)
    ys = [0.0, plan.y_final, plan.scenario.leader_y0]
    ys += [o.y - o.radius for o in obstacles] + [o.y + o.radius for o in obstacles]
    pad = 0.06 * (max(ys) - min(ys) or 1.0)
    ax.set_ylim(min(ys) - pad, max(ys) + pad)


def _clearance_text(result: SimulationResult) -> str:
    c = result.min_obstacle_clearance
    if c is None:
        return ""
    return f"min clearance {c:.2f} m" + (" (COLLISION)" if c < 0.0 else "")


def _curvature_scale(ax: Axes, c_lim: float) -> None:
    """Log scale: the path's curvature (which decays exponentially) and the limit 1/R_min,
    usually an order of magnitude above it, are both readable; three decades below the peak."""
    peak = max(
        [float(np.nanmax(ln.get_ydata())) for ln in ax.get_lines() if np.size(ln.get_ydata()) > 2]
        + [0.0]
    )
    ax.set_yscale("log")
    top = 2.0 * max(peak, c_lim)
    bottom = 1e-3 * (peak if peak > 0.0 else c_lim)
    ax.set_ylim(bottom, top)
    ax.grid(True, which="minor", alpha=0.15)


def _legend_outside(ax: Axes, below: bool = False) -> None:
    """Legend right of (or below) the axes, where it cannot hide an obstacle."""
    if below:
        ax.legend(
            fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncols=2, borderaxespad=0.0
        )
    else:
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)


def _track_line(ax: Axes, y_final: float) -> None:
    ax.axhline(y_final, color=TRACK, ls="-.", lw=1.0, label=f"track line y = y_f = {y_final:g} m")


def _mark_undefined(
    ax: Axes, x: np.ndarray, undefined: np.ndarray, label: str, where: float = 0.04
) -> None:
    """Red crosses at the bottom (or top) edge where a value is undefined (None / inf)."""
    if not np.any(undefined):
        return
    ax.plot(
        x[undefined],
        np.full(int(np.sum(undefined)), where),
        ls="none",
        marker="x",
        color="tab:red",
        ms=7,
        mew=1.6,
        label=label,
        transform=ax.get_xaxis_transform(),
        clip_on=False,
    )


# ----------------------------------------------------------------------------- flights


def _trajectories(ax: Axes, plan: Plan, result: SimulationResult) -> None:
    tr = result.trace
    x_end = float(max(np.max(tr.x), 1.0))
    xs = np.linspace(0.0, x_end, 800)
    ax.plot(tr.leader_x, tr.leader_y, color=LEADER, lw=1.8, label="leader")
    ax.plot(tr.x, tr.y, color=FOLLOWER, lw=1.8, label="follower")
    ax.plot(
        xs,
        lateral(xs, result.k, plan.y_final),
        color=DESIRED,
        ls="--",
        lw=1.0,
        label="planned path y(x) [1]",
    )
    _track_line(ax, plan.y_final)
    ax.plot([tr.x[0]], [tr.y[0]], "o", color=FOLLOWER, ms=5)
    ax.plot([tr.leader_x[0]], [tr.leader_y[0]], "o", color=LEADER, ms=5)
    t_slot, label = _slot_time(plan, result)
    if t_slot is not None:
        xl = float(plan.leader.x(t_slot))
        ax.plot(
            [xl],
            [plan.scenario.leader_y0],
            "s",
            color=LEADER,
            ms=6,
            mfc="white",
            label=f"leader at t = {t_slot:.2f} s",
        )
        ax.plot(
            *_slot(plan, t_slot),
            "*",
            color=SLOT,
            ms=13,
            mec="black",
            mew=0.6,
            zorder=5,
            label=label,
        )
    draw_obstacles(ax, plan.scenario.obstacles)
    ax.set_xlabel("X (m), along the leader's course")
    ax.set_ylabel("Y (m), to the leader's left")


@dataclass(frozen=True)
class _Flight:
    """One flight's figures: what every one of them needs."""

    out_dir: Path
    plan: Plan
    result: SimulationResult
    prefix: str
    context: str

    def path(self, what: str) -> Path:
        return self.out_dir / f"{self.prefix}_{what}.png"

    def arrival_line(self, ax: Axes) -> None:
        r = self.result
        if r.reached and r.engagement_time_actual is not None:
            ax.axvline(r.engagement_time_actual, color=SLOT, ls=":", lw=1.2,
                       label=f"arrival {r.engagement_time_actual:.2f} s")  # fmt: skip

    def done(self, fig: Figure, ax: Axes, what: str, xlabel: str, ylabel: str,
             headline: str) -> Path:  # fmt: skip
        return finish(fig, ax, self.path(what), xlabel=xlabel, ylabel=ylabel,
                      suptitle=f"{self.prefix}: {headline}", context=self.context)  # fmt: skip


def write_flight_figures(
    out_dir: Path, plan: Plan, result: SimulationResult, prefix: str
) -> list[Path]:
    """The figures of one flight (Case 1, Case 2, Case 4), one per file, in this order:

    {prefix}_trajectories, [{prefix}_obstacles: zoomed on them, only with obstacles],
    _heading, _speed, _vfx_vs_error, _curvature, _acceleration (two panels), _closing_distance,
    and for the kinematic model also _airspeed, _groundspeed, _course (desired vs actual).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fl = _Flight(out_dir, plan, result, prefix, _run_context(plan, result))
    paths = _trajectory_figures(fl)
    for draw in (_heading_figure, _speed_figure, _vfx_figure, _curvature_figure,
                 _acceleration_figure, _closing_distance_figure):  # fmt: skip
        paths.append(draw(fl))
    if result.model == "kinematic" and result.trace.extra:
        paths.extend(_kinematic_figures(fl))
    return paths


def _trajectory_figures(fl: _Flight) -> list[Path]:
    """Trajectories (and, with obstacles, a view zoomed on them: the full flight is long)."""
    plan, result = fl.plan, fl.result
    fig, ax = figure()
    _trajectories(ax, plan, result)
    headline(ax, f"{fl.prefix}: leader and follower trajectories", fl.context)
    ax.legend(fontsize=8, loc="best")
    paths = [_save(fig, fl.path("trajectories"))]
    if plan.scenario.obstacles:
        fig, ax = figure((9.5, 4.5))
        _trajectories(ax, plan, result)
        _zoom_on_obstacles(ax, plan)
        headline(ax, f"{fl.prefix}: trajectories near the obstacles (axes not to scale)",
                 f"{fl.context}; {_clearance_text(result)}")  # fmt: skip
        _legend_outside(ax)
        paths.append(_save(fig, fl.path("obstacles")))
    return paths


def _heading_figure(fl: _Flight) -> Path:
    tr = fl.result.trace
    fig, ax = figure()
    ax.plot(tr.t, tr.heading_deg, color=FOLLOWER, lw=1.6, label="follower heading ψ")
    ax.axhline(90.0, color=LEADER, ls="--", lw=1.0, label="leader heading ψ_l = 90°")
    fl.arrival_line(ax)
    return fl.done(fig, ax, "heading", "time t (s)", "heading ψ (deg, clockwise from +Y)",
                   "follower heading")  # fmt: skip


def _speed_figure(fl: _Flight) -> Path:
    """Speed vs time (the leader's too: it varies in Case 4)."""
    tr, f = fl.result.trace, fl.plan.scenario.follower
    fig, ax = figure()
    ax.plot(tr.t, tr.speed, color=FOLLOWER, lw=1.6, label="follower ground speed v_f")
    ax.plot(tr.t, np.broadcast_to(fl.plan.leader.velocity(tr.t), tr.t.shape), color=LEADER,
            ls="--", lw=1.2, label="leader speed v_l")  # fmt: skip
    ax.axhline(f.stall_speed, color=LIMIT, ls=":", lw=1.2,
               label=f"stall speed {f.stall_speed:g} m/s")  # fmt: skip
    if float(np.max(tr.speed)) > 0.8 * f.max_speed:
        ax.axhline(f.max_speed, color=LIMIT, ls="-.", lw=1.2,
                   label=f"max speed {f.max_speed:g} m/s")  # fmt: skip
    fl.arrival_line(ax)
    return fl.done(fig, ax, "speed", "time t (s)", "speed (m/s)", "follower speed")


def _vfx_figure(fl: _Flight) -> Path:
    """v_fx vs along-track error [19]."""
    from companion.guidance.speed import along_track_speed

    tr, g = fl.result.trace, fl.plan.scenario.guidance
    fig, ax = figure()
    v_l = np.broadcast_to(fl.plan.leader.velocity(tr.t), tr.t.shape)
    ax.plot(tr.along_track_error, tr.v_fx, color=FOLLOWER, lw=1.6, label="follower v_fx")
    ax.plot(tr.along_track_error,
            along_track_speed(tr.along_track_error, v_l, g.speed_advantage, g.kv),
            color=DESIRED, ls="--", lw=1.0, label="speed profile [19]")  # fmt: skip
    ax.plot([tr.along_track_error[0]], [tr.v_fx[0]], "o", color=FOLLOWER, ms=5, label="start")
    ax.axvline(0.0, color=TRACK, lw=0.8)
    what = f"v_fx vs along-track error (r = {g.speed_advantage:g}, k_v = {g.kv:g})"
    return fl.done(fig, ax, "vfx_vs_error", "along-track error x_d − x (m)",
                   "along-track speed v_fx (m/s)", what)  # fmt: skip


def _curvature_figure(fl: _Flight) -> Path:
    """Curvature along the path, with the turn limit 1/R_min [18]."""
    tr, result, f = fl.result.trace, fl.result, fl.plan.scenario.follower
    fig, ax = figure()
    xs = np.linspace(0.0, float(max(np.max(tr.x), 1.0)), 2000)
    c_lim = 1.0 / f.min_turn_radius
    if result.model != "ideal":
        ax.plot(tr.x, tr.curvature, color=FOLLOWER, lw=1.2, label="flown |dχ/dt| / v_g")
    ax.plot(xs, curvature(xs, result.k, fl.plan.y_final), color=DESIRED,
            ls="-" if result.model == "ideal" else "--", lw=1.4,
            label="path curvature C(x) [9]")  # fmt: skip
    ax.axhline(c_lim, color=LIMIT, ls="-.", lw=1.2,
               label=f"1/R_min = {c_lim:.4f} 1/m (R_min = {f.min_turn_radius:g} m)")  # fmt: skip
    _curvature_scale(ax, c_lim)
    return fl.done(fig, ax, "curvature", "X (m)", "curvature (1/m), log scale",
                   "curvature along the path")  # fmt: skip


def _acceleration_figure(fl: _Flight) -> Path:
    """Lateral and longitudinal acceleration (two panels, shared time axis)."""
    tr = fl.result.trace
    fig, (ax1, ax2) = figure((7.0, 6.0), 2, 1, sharex=True)
    ax1.plot(tr.t, tr.lateral_accel, color=FOLLOWER, lw=1.3)
    ax1.set_ylabel("lateral accel. (m/s²)")
    headline(ax1, f"{fl.prefix}: lateral and longitudinal acceleration", fl.context)
    ax2.plot(tr.t, tr.longitudinal_accel, color="tab:purple", lw=1.3)
    ax2.set_ylabel("longitudinal accel. (m/s²)")
    ax2.set_xlabel("time t (s)")
    for ax in (ax1, ax2):
        fl.arrival_line(ax)
    if ax1.get_legend_handles_labels()[0]:
        ax1.legend(fontsize=8)
    return _save(fig, fl.path("acceleration"))


def _closing_distance_figure(fl: _Flight) -> Path:
    """Closing distance, log scale, with eps_p."""
    tr, eps = fl.result.trace, fl.plan.scenario.guidance.position_tolerance
    fig, ax = figure()
    d = np.where(tr.closing_distance > 0.0, tr.closing_distance, np.nan)
    ax.semilogy(tr.t, d, color=FOLLOWER, lw=1.5, label="closing distance to the slot")
    ax.axhline(eps, color=LIMIT, ls="-.", lw=1.2, label=f"ε_p = {eps:g} m")
    fl.arrival_line(ax)
    ax.grid(True, which="minor", alpha=0.15)
    return fl.done(fig, ax, "closing_distance", "time t (s)", "closing distance (m)",
                   "closing distance")  # fmt: skip


def _kinematic_figures(fl: _Flight) -> list[Path]:
    """The paper's Case 2 figures: airspeed, ground speed and course, desired vs actual."""
    result, arrival_line = fl.result, fl.arrival_line
    tr, ex, f = result.trace, result.trace.extra, fl.plan.scenario.follower
    paths: list[Path] = []
    specs = [
        (
            "airspeed",
            "airspeed V_a (m/s)",
            ex.get("airspeed_cmd"),
            ex.get("airspeed"),
            "desired V_a,d [47]-[48]",
            "actual V_a",
        ),
        (
            "groundspeed",
            "ground speed v_g (m/s)",
            ex.get("groundspeed_cmd"),
            tr.speed,
            "desired v_g,d [46]",
            "actual v_g",
        ),
    ]
    for what, ylabel, desired, actual, l_des, l_act in specs:
        if desired is None or actual is None:
            continue
        fig, ax = figure()
        ax.plot(tr.t, desired, color=DESIRED, ls="--", lw=1.2, label=l_des)
        ax.plot(tr.t, actual, color=FOLLOWER, lw=1.5, label=l_act)
        if what == "airspeed":
            ax.axhline(
                f.stall_speed,
                color=LIMIT,
                ls=":",
                lw=1.2,
                label=f"stall speed {f.stall_speed:g} m/s",
            )
        arrival_line(ax)
        paths.append(fl.done(fig, ax, what, "time t (s)", ylabel,
                             f"{what.replace('groundspeed', 'ground speed')}, desired and "
                             "actual"))  # fmt: skip

    course_cmd = ex.get("course_cmd_deg")
    if course_cmd is not None:
        actual = tr.heading_deg
        # The command is an angle: show it on the same branch as the flown course.
        desired = actual + (np.asarray(course_cmd) - actual + 180.0) % 360.0 - 180.0
        fig, ax = figure()
        ax.plot(tr.t, desired, color=DESIRED, ls="--", lw=1.2, label="desired course χ_d")
        ax.plot(tr.t, actual, color=FOLLOWER, lw=1.5, label="actual course χ")
        ax.axhline(90.0, color=LEADER, ls=":", lw=1.0, label="leader course 90°")
        arrival_line(ax)
        paths.append(fl.done(fig, ax, "course", "time t (s)", "course χ (deg, clockwise from +Y)",
                             "course, desired and actual"))  # fmt: skip
    return paths


# -------------------------------------------------------------------------- comparisons


@dataclass(frozen=True)
class _Runs:
    """Several runs to overlay: the common plan, each run with its own plan and colour."""

    out_dir: Path
    plan: Plan
    runs: list[tuple[str, Plan, SimulationResult]]
    name: str

    @property
    def coloured(self) -> list[tuple[str, Plan, SimulationResult, str]]:
        return [(t, p, r, RUN_COLOURS[i % len(RUN_COLOURS)])
                for i, (t, p, r) in enumerate(self.runs)]  # fmt: skip

    @property
    def longest(self) -> SimulationResult | None:
        return max((r for _, _, r in self.runs), key=lambda r: float(r.trace.t[-1]),
                   default=None)  # fmt: skip

    def path(self, what: str) -> Path:
        return self.out_dir / f"{self.name}_{what}.png"


def _run_label(text: str, result: SimulationResult) -> str:
    if result.reached and result.engagement_time_actual is not None:
        return f"{text} (arrived {result.engagement_time_actual:.2f} s)"
    return f"{text} (slot not reached)"


def write_comparison_figure(
    out_dir: Path, plan: Plan, runs: list[tuple[str, Plan, SimulationResult]], name: str
) -> list[Path]:
    """Several runs overlaid (Case 1 at three t_f, the Lee comparison, Case 3 flights).

    `plan` supplies the common geometry (leader, track line, obstacles); each run's own plan
    and result give its planned path (k = result.k, so Lee's constant is drawn for Lee).
    Files, in this order: {name}_trajectories, [{name}_obstacles: zoomed on them, only with
    obstacles], {name}_curvature (along the path), {name}_speed, {name}_heading,
    {name}_turn_rate.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rs = _Runs(out_dir, plan, runs, name)
    return [*_comparison_trajectories(rs), _comparison_curvature(rs), *_comparison_series(rs)]


def _overlay_trajectories(ax: Axes, rs: _Runs, zoom: bool) -> None:
    """All followers, their planned paths, one leader, obstacles, track line."""
    longest = rs.longest
    if longest is not None:
        ax.plot(longest.trace.leader_x, longest.trace.leader_y, color="black", lw=1.6,
                label="leader")  # fmt: skip
    for text, run_plan, result, c in rs.coloured:
        tr = result.trace
        run_label = _run_label(text, result)
        if zoom and result.min_obstacle_clearance is not None:
            run_label += f", {_clearance_text(result)}"
        ax.plot(tr.x, tr.y, color=c, lw=1.7, label=run_label)
        xs = np.linspace(0.0, float(max(np.max(tr.x), 1.0)), 1500)
        ax.plot(xs, lateral(xs, result.k, run_plan.y_final), color=c, ls="--", lw=0.9,
                alpha=0.8)  # fmt: skip
        t_slot, _ = _slot_time(run_plan, result)
        if t_slot is not None and result.reached:
            ax.plot(*_slot(run_plan, t_slot), "*", color=c, ms=12, mec="black", mew=0.5,
                    zorder=5)  # fmt: skip
    ax.plot([], [], color="0.3", ls="--", lw=0.9, label="planned paths y(x) [1] (dashed)")
    if not zoom:
        ax.plot([], [], "*", color="0.6", ms=10, mec="black", mew=0.5, ls="none",
                label="slot at arrival")  # fmt: skip
    _track_line(ax, rs.plan.y_final)
    draw_obstacles(ax, rs.plan.scenario.obstacles)
    ax.set_xlabel("X (m), along the leader's course")
    ax.set_ylabel("Y (m), to the leader's left")


def _comparison_trajectories(rs: _Runs) -> list[Path]:
    s = rs.plan.scenario
    context = (
        f"{len(rs.runs)} runs; leader from ({s.leader_x0:g}, {s.leader_y0:g}) m "
        f"at {s.leader_speed:g} m/s"
    )
    fig, ax = figure((8.0, 5.0))
    _overlay_trajectories(ax, rs, zoom=False)
    headline(ax, f"{rs.name}: trajectories", context)
    ax.legend(fontsize=8, loc="best")
    paths = [_save(fig, rs.path("trajectories"))]
    if s.obstacles:
        fig, ax = figure((9.0, 6.5))
        _overlay_trajectories(ax, rs, zoom=True)
        _zoom_on_obstacles(ax, rs.plan)
        headline(ax, f"{rs.name}: trajectories near the obstacles (axes not to scale)", context)
        _legend_outside(ax, below=True)
        paths.append(_save(fig, rs.path("obstacles")))
    return paths


def _comparison_curvature(rs: _Runs) -> Path:
    """Curvature along the path: the planned C(x) [9] for ideal runs, else the flown one."""
    fig, ax = figure()
    for text, run_plan, result, c in rs.coloured:
        tr = result.trace
        if result.model == "ideal":
            xs = np.linspace(0.0, float(max(np.max(tr.x), 1.0)), 2000)
            ax.plot(xs, curvature(xs, result.k, run_plan.y_final), color=c, lw=1.4, label=text)
        else:
            ax.plot(tr.x, tr.curvature, color=c, lw=1.2, label=text)
    c_lim = 1.0 / rs.plan.scenario.follower.min_turn_radius
    ax.axhline(c_lim, color=LIMIT, ls="-.", lw=1.2, label=f"1/R_min = {c_lim:.4f} 1/m")
    _curvature_scale(ax, c_lim)
    return finish(fig, ax, rs.path("curvature"), xlabel="X (m)",
                  ylabel="curvature (1/m), log scale",
                  suptitle=f"{rs.name}: curvature along the path")  # fmt: skip


_SERIES = (
    ("speed", "follower ground speed (m/s)", lambda tr: tr.speed),
    ("heading", "follower heading ψ (deg, clockwise from +Y)", lambda tr: tr.heading_deg),
    ("turn_rate", "follower turn rate (deg/s)", lambda tr: tr.turn_rate_deg_s),
)


def _comparison_series(rs: _Runs) -> list[Path]:
    """Speed, heading and turn rate vs time (dotted: each run's arrival)."""
    paths: list[Path] = []
    longest = rs.longest
    for what, ylabel, get in _SERIES:
        fig, ax = figure()
        for text, _run_plan, result, c in rs.coloured:
            tr = result.trace
            ax.plot(tr.t, get(tr), color=c, lw=1.4, label=_run_label(text, result))
            if result.reached and result.engagement_time_actual is not None:
                ax.axvline(result.engagement_time_actual, color=c, ls=":", lw=1.0)
        if what == "speed" and longest is not None:
            t = longest.trace.t
            ax.plot(t, np.broadcast_to(rs.plan.leader.velocity(t), t.shape), color="black",
                    ls="--", lw=1.0, label="leader speed")  # fmt: skip
        if what == "heading":
            ax.axhline(90.0, color="black", ls="--", lw=1.0, label="leader heading 90°")
        title = f"{rs.name}: {what.replace('_', ' ')} (dotted: arrival)"
        paths.append(finish(fig, ax, rs.path(what), xlabel="time t (s)", ylabel=ylabel,
                            suptitle=title))  # fmt: skip
    return paths


# ---------------------------------------------------------------------- limiting paths


def write_limiting_paths_figure(out_dir: Path, plan: Plan, name: str) -> Path:
    """The two limiting paths k_l, k_u [52] of every obstacle, drawn against it.

    Solid: the square test (the paper's); dashed: the exact clearance test. The limits live in
    the mirrored frame, but the path y_f (1 - e^(-x/k)) and the scenario's obstacles are the
    un-mirrored ones, so they are drawn as they are.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    s = plan.scenario
    obstacles = s.obstacles
    square = plan.obstacle_limits_square or plan.obstacle_limits
    exact = plan.obstacle_limits_exact
    x_end = max([o.x + o.radius for o in obstacles] + [100.0]) * 1.3
    xs = np.linspace(0.0, x_end, 1200)

    fig, ax = figure((10.5, 5.0))
    colours = [RUN_COLOURS[i % len(RUN_COLOURS)] for i in range(len(obstacles))]
    tag = (lambda i: f"O{i + 1}") if len(obstacles) > 1 else (lambda i: "obstacle")
    notes: list[str] = []
    for i, c in enumerate(colours):
        sq = square[i] if i < len(square) else None
        ex = exact[i] if i < len(exact) else None
        if sq is None or not sq.hindrance:
            notes.append(f"{tag(i)}: no hindrance ({sq.reason if sq else 'no limits'})")
            continue
        for side, k in (("k_l", sq.k_l), ("k_u", sq.k_u)):
            if k is None:
                notes.append(f"{tag(i)}: {side} unavailable")
                continue
            ax.plot(
                xs,
                lateral(xs, k, plan.y_final),
                color=c,
                lw=1.6,
                label=f"{tag(i)} {side} = {k:.2f} m (square)",
            )
        if ex is not None and ex.hindrance:
            for side, k in (("k_l", ex.k_l), ("k_u", ex.k_u)):
                if k is not None:
                    ax.plot(
                        xs,
                        lateral(xs, k, plan.y_final),
                        color=c,
                        ls="--",
                        lw=1.1,
                        label=f"{tag(i)} {side} = {k:.2f} m (exact)",
                    )
    if plan.k is not None and plan.feasible:
        ax.plot(
            xs,
            lateral(xs, plan.k, plan.y_final),
            color="black",
            ls=":",
            lw=1.4,
            label=f"planned k = {plan.k:.2f} m",
        )
    _track_line(ax, plan.y_final)
    draw_obstacles(ax, obstacles, legend=False)
    ax.plot(0.0, 0.0, "o", color="black", ms=5)
    ax.set_xlim(0.0, x_end)
    lo, hi = sorted((0.0, plan.y_final))
    pad = 0.12 * max(abs(plan.y_final), 1.0)
    ax.set_ylim(
        min(lo, *(o.y - o.radius for o in obstacles)) - pad if obstacles else lo - pad,
        max(hi, *(o.y + o.radius for o in obstacles)) + pad if obstacles else hi + pad,
    )
    ax.set_xlabel("X (m), along the leader's course")
    ax.set_ylabel("Y (m), to the leader's left")
    t_sq = plan.feasible_engagement_time_square.describe(" s")
    t_ex = plan.feasible_engagement_time_exact.describe(" s")
    headline(
        ax,
        f"{name}: limiting paths per obstacle [52] (axes not to scale)",
        f"achievable t_f ({s.guidance.obstacle_test} test): "
        f"{plan.feasible_engagement_time.describe(' s')}",
    )
    footer = f"square test: t_f ∈ {t_sq}\nexact test:  t_f ∈ {t_ex}"
    if notes:
        footer += "\n" + "; ".join(notes)
    ax.text(
        0.99,
        0.02,
        footer,
        transform=ax.transAxes,
        ha="right",
        va="bottom",
        fontsize=7.5,
        bbox=dict(boxstyle="round", facecolor="white", alpha=0.85, edgecolor="0.7"),
    )
    _legend_outside(ax)
    return _save(fig, out_dir / f"{name}_limiting_paths.png")


# -------------------------------------------------------------------------------- sweep


def write_sweep_figure(
    out_dir: Path, k_values: Sequence[float], error_pct: Sequence[float | None], name: str
) -> Path:
    """The paper's Figure 15: engagement-time error e_t [50] (%) vs k; crosses: not reached."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    k = _array(k_values)
    e = _array(error_pct)
    if k.shape != e.shape:
        raise ValueError(f"k_values ({k.size}) and error_pct ({e.size}) differ in length")
    order = np.argsort(k)
    k, e = k[order], e[order]
    fig, ax = figure()
    ax.plot(k, e, "o-", color=FOLLOWER, lw=1.4, ms=4, label="e_t = 100 (t_f,actual − t_f)/t_f")
    ax.axhline(0.0, color="0.3", lw=0.8)
    _mark_undefined(ax, k, np.isnan(e), "slot not reached")
    ax.set_xlabel("spatial guidance constant k (m)")
    ax.set_ylabel("engagement-time error e_t (%)")
    reached = e[~np.isnan(e)]
    context = f"{reached.size} of {e.size} runs reached the slot" + (
        f"; |e_t| ≤ {np.max(np.abs(reached)):.3g} %" if reached.size else ""
    )
    headline(ax, f"{name}: engagement-time error vs k", context)
    ax.legend(fontsize=8)
    return _save(fig, out_dir / f"{name}_sweep.png")


# -------------------------------------------------------------------------- feasibility

# A parameter's symbol and unit, by its symbol (or key) ...
_PARAM_LABELS = {"y_f": ("y_f", "m"), "f_c": ("f_c", "m"), "k": ("k", "m"), "k_v": ("k_v", "m"),
                 "v_l": ("v_l", "m/s"), "v_stall": ("v_stall", "m/s"), "r": ("r", ""),
                 "position_tolerance": ("ε_p", "m")}  # fmt: skip
# ... and by the config's name for it
_PARAM_LABELS |= {name: _PARAM_LABELS[sym] for name, sym in (
    ("y_final", "y_f"), ("forward_clearance", "f_c"), ("kv", "k_v"), ("leader_speed", "v_l"),
    ("stall_speed", "v_stall"))}  # fmt: skip


def _params_text(params: dict) -> str:
    parts = []
    for key, value in params.items():
        sym, unit = _PARAM_LABELS.get(key, (key, ""))
        if isinstance(value, float | int) and not isinstance(value, bool):
            parts.append(f"{sym} = {value:g}{(' ' + unit) if unit else ''}")
        else:
            parts.append(f"{sym} = {value}")
    return ", ".join(parts)


def _curve(
    ax: Axes, x: Sequence[Any], y: Sequence[Any], colour: str, label: str, undefined_label: str
) -> None:
    xa, ya = _array(x), _array(y)
    n = min(xa.size, ya.size)
    xa, ya = xa[:n], ya[:n]
    ax.plot(xa, ya, "o-", color=colour, lw=1.5, ms=3.5, label=label)
    _mark_undefined(ax, xa, np.isnan(ya) & ~np.isnan(xa), undefined_label, where=0.96)


# (x key, y key, colour, label, gap label, x label, y label, panel title) of each panel
_FIG7 = (
    ("r", "x_l0_max", "tab:blue", "x_l0,max (Algorithm 2)", "no feasible x_l0",
     "speed-advantage factor r", "x_l0,max (m)",
     "(a) largest leader initial position x_l0,max vs r"),
    ("r", "follower_max_speed", FOLLOWER, "follower maximum speed", "undefined",
     "speed-advantage factor r", "follower maximum speed (m/s)",
     "(b) follower maximum speed vs r"),
)  # fmt: skip
_FIG8 = (
    ("r", "x_l0_min_vs_r", "tab:blue", "x_l0,min (stall bound [38])", "no feasible x_l0",
     "speed-advantage factor r", "x_l0,min (m)",
     "(a) smallest leader initial position x_l0,min vs r"),
    ("v_stall", "x_l0_min_vs_v_stall", "tab:purple", "x_l0,min (stall bound [38])",
     "no feasible x_l0", "stall speed v_stall (m/s)", "x_l0,min (m)",
     "(b) x_l0,min vs stall speed"),
)  # fmt: skip


def write_feasibility_figures(out_dir: Path, curves: dict) -> list[Path]:
    """The paper's Figures 7 and 8 (feasible leader initial positions [34]-[38]).

    Figure 7: x_l0,max vs r (Algorithm 2) | follower maximum speed vs r.
    Figure 8: x_l0,min vs r [37]-[38] | x_l0,min vs v_stall.
    None / inf in a curve is a gap, marked with a cross at the top edge.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ptext = _params_text(dict(curves.get("params") or {}))
    paths: list[Path] = []
    for panels, title, name in (
        (_FIG7, "Fig. 7: feasible leader initial positions, upper bound (Algorithm 2)",
         "fig7_leader_x0_max.png"),
        (_FIG8, "Fig. 8: feasible leader initial positions, lower bound (stall [35]-[38])",
         "fig8_leader_x0_min.png"),
    ):  # fmt: skip
        fig, axes = figure(WIDE, 1, 2)
        for ax, (xk, yk, colour, label, gap, xlabel, ylabel, panel) in zip(
            axes, panels, strict=True
        ):
            _curve(ax, curves.get(xk, []), curves.get(yk, []), colour, label, gap)
            ax.set_xlabel(xlabel)
            ax.set_ylabel(ylabel)
            ax.set_title(panel, fontsize=10)
            ax.legend(fontsize=8)
        fig.suptitle(title + (f"\n{ptext}" if ptext else ""), fontsize=10.5)
        paths.append(_save(fig, out_dir / name))
    return paths


def write_service_figures(out_dir: Path, plan, frame, rows: Sequence, prefix: str) -> list[Path]:
    """Figures of a flight over MAVLink (companion demo / run): both tracks in the
    engagement frame with the track line and the slot, closing distance, speeds, course,
    and the setpoints sent, all against telemetry time since the engagement started."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    a = np.array([[getattr(r, f) for f in r.__dataclass_fields__] for r in rows])
    col = {n: a[:, i] for i, n in enumerate(rows[0].__dataclass_fields__)}
    t = col["time"] - col["time"][0]
    s = plan.scenario
    since = "time since engagement (s)"

    def done(fig: Figure, ax: Axes, what: str, xlabel: str, ylabel: str, title: str) -> Path:
        return finish(fig, ax, out_dir / f"{prefix}_{what}.png", xlabel=xlabel, ylabel=ylabel,
                      title=f"{prefix}: {title}")  # fmt: skip

    files = [_service_tracks(plan, frame, col, t, done)]

    fig, ax = figure()
    ax.semilogy(t, np.maximum(col["closing_distance"], 1e-4), color="tab:purple")
    ax.axhline(s.guidance.position_tolerance, color="0.4", ls="--", lw=1, label="eps_p")
    if plan.engagement_time:
        ax.axvline(plan.engagement_time, color="k", ls=":", lw=1, label="planned t_f")
    files.append(done(fig, ax, "closing_distance", since, "closing distance (m)",
                      "closing distance to the slot"))  # fmt: skip

    fig, ax = figure()
    ax.plot(t, col["follower_speed"], color="tab:red", label="follower ground speed")
    ax.plot(t, col["ground_speed"], color="tab:red", ls="--", lw=1, label="commanded [46]")
    ax.plot(t, col["airspeed"], color="tab:orange", ls=":", lw=1, label="airspeed [47]-[48]")
    ax.plot(t, col["leader_speed"], color="tab:blue", label="leader")
    files.append(done(fig, ax, "speeds", since, "speed (m/s)", "speeds"))

    fig, ax = figure()
    ax.plot(t, col["follower_course_deg"], color="tab:red", label="follower course")
    ax.plot(t, col["course_deg"], color="k", ls="--", lw=1, label="commanded course")
    files.append(done(fig, ax, "course", since, "course over ground (deg from North)",
                      "course"))  # fmt: skip

    fig, ax = figure()
    for axis in ("v_north", "v_east", "v_down"):
        ax.plot(t, col[axis], label=axis)
    files.append(done(fig, ax, "setpoints", since, "velocity setpoint (m/s)",
                      "setpoints sent (NED)"))  # fmt: skip
    return files


def _service_tracks(plan, frame, col: dict[str, np.ndarray], t: np.ndarray, done) -> Path:
    """Both tracks in the engagement frame, the track line, the planned path [1], the slot."""
    s = plan.scenario
    fx, fy = frame.to_frame(col["follower_north"], col["follower_east"])
    lx, ly = frame.to_frame(col["leader_north"], col["leader_east"])
    fig, ax = figure()
    ax.plot(lx, ly, color="tab:blue", label="leader")
    ax.plot(fx, fy, color="tab:red", label="follower")
    ax.axhline(plan.y_final, color="0.4", ls="--", lw=1, label="track line")
    if plan.k is not None:
        xs = np.linspace(0.0, max(float(np.max(fx)), 1.0), 400)
        ax.plot(xs, lateral(xs, plan.k, plan.y_final), color="k", ls=":", lw=1,
                label="planned path [1]")  # fmt: skip
    i_tf = int(np.searchsorted(t, plan.engagement_time or 0.0))
    if i_tf < len(t):
        ax.plot([lx[i_tf] - s.forward_clearance], [plan.y_final], "ks", mfc="none", ms=9,
                label="slot at planned t_f")  # fmt: skip
    if s.obstacles:
        draw_obstacles(ax, s.obstacles)
    return done(fig, ax, "tracks", "x (m, along the leader's course)", "y (m)",
                "tracks in the engagement frame (axes not to scale)")  # fmt: skip
