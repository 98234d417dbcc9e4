"""Figures (PNG) of a formation (guidance.md section 11), planned or simulated.

Drawn in the formation frame (X along the leader's course, Y to its left; the first follower's
start frame offline), with report.py's conventions: matplotlib's object-oriented API on the
Agg canvas, imported lazily, nothing registered with pyplot.

- formation_tracks.png: every follower's track with its track line and its slot at arrival,
  the leader's track, the starts and any obstacle; right panel: the join, zoomed;
- formation_separation.png: the separation of every pair over time (follower pairs solid,
  follower-leader pairs dashed) with min_separation and separation_abort marked, and the
  closest approach annotated;
- formation_closing.png: each follower's closing distance to its slot (log scale), t_f marked;
- formation_slots.png (a leader that turns): each follower's error to its rotating slot with
  the leader's course change beside it, and the instants of the formation's re-plans.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from companion.figures.report import (
    LEADER,
    RUN_COLOURS,
    WIDE,
    draw_obstacles,
    figure,
    headline,
    save,
)

if TYPE_CHECKING:  # pragma: no cover - typing only
    from companion.guidance.formation import FormationPlan
    from companion.offline.formation_cli import FormationTracks


def _context(fplan: FormationPlan, tracks: FormationTracks) -> str:
    st = fplan.settings
    return (
        f"{tracks.label}: {len(fplan.followers)} followers, t_f = {tracks.engagement_time:.2f} s, "
        f"min_separation {st.min_separation:g} m, assign = {st.assign}"
    )


# Follower colours: report's run colours but blue (the leader is blue), black last.
COLOURS = tuple(c for c in RUN_COLOURS if c != "tab:blue") + ("black",)

# Pair colours: black is the limits', grey the follower-leader pairs'.
PAIR_COLOURS = COLOURS[:-1] + ("tab:blue", "gold", "darkred", "teal", "navy", "lime")


def _colour(i: int) -> str:
    return COLOURS[i % len(COLOURS)]


def _tracks_figure(out: Path, fplan: FormationPlan, tracks: FormationTracks) -> Path:
    fig, (ax, zoom) = figure(WIDE, 1, 2)
    t_f = tracks.engagement_time
    # the join: up to when the last follower is within 1 m of its slot (or t_f / 2)
    within = [np.nonzero(f.closing_distance < 1.0)[0] for f in tracks.followers]
    k_end = max((int(w[0]) if w.size else len(tracks.t) - 1) for w in within)
    k_end = max(k_end, int(np.searchsorted(tracks.t, 0.5 * t_f)))
    for a, upto in ((ax, len(tracks.t)), (zoom, k_end + 1)):
        a.plot(tracks.leader_x[:upto], tracks.leader_y[:upto], color=LEADER, lw=1.6, label="leader")
        for i, f in enumerate(tracks.followers):
            c = _colour(i)
            a.plot(f.x[:upto], f.y[:upto], color=c, lw=1.3, label=f.name)
            if f.slot_path is not None:  # the slot rotates with a turning leader
                a.plot(f.slot_path[0][:upto], f.slot_path[1][:upto], color=c, ls="-.", lw=0.7,
                       alpha=0.6)
            else:
                a.axhline(f.slot_y, color=c, ls="-.", lw=0.7, alpha=0.6)
            a.plot(*f.start, marker="o", color=c, ms=5)
        draw_obstacles(a, _obstacles(fplan), legend=a is ax)
        a.set_xlabel("X along the leader's course (m)")
        a.set_ylabel("Y to the leader's left (m)")
    for i, f in enumerate(tracks.followers):
        ax.plot(*f.slot_at_arrival, marker="s", mfc="none", color=_colour(i), ms=8)
    rotating = any(f.slot_path is not None for f in tracks.followers)
    ax.plot([], [], ls="-.", color="0.4", lw=0.7,
            label="slots, rotating with the leader" if rotating else "track lines y = y_l0 - l_c")
    ax.plot([], [], ls="none", marker="s", mfc="none", color="0.3", label="slots at t_f")
    ax.plot([], [], ls="none", marker="o", color="0.3", label="starts")
    zoom.set_title("the join", fontsize=8.5)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(0.0, -0.13), ncols=5, borderaxespad=0.0)
    headline(ax, "Formation: every track, its track line and its slot", _context(fplan, tracks))
    return save(fig, out / "formation_tracks.png")


def _obstacles(fplan: FormationPlan):
    """The obstacles in the formation frame (each follower's scenario has them shifted)."""
    from companion.guidance.obstacles import Obstacle

    fp = fplan.followers[0]
    return tuple(
        Obstacle(o.x + fp.spec.x0, o.y + fp.spec.y0, o.radius) for o in fp.plan.scenario.obstacles
    )


def _separation_figure(out: Path, fplan: FormationPlan, tracks: FormationTracks) -> Path:
    from companion.guidance.separation import pair_distances, pair_indices

    fig, ax = figure()
    vehicles = tracks.tracks()
    d = pair_distances(vehicles)
    ii, jj = pair_indices(len(vehicles))
    for p, (i, j) in enumerate(zip(ii, jj, strict=True)):
        leader_pair = i == 0
        ax.plot(
            tracks.t,
            d[p],
            lw=1.0,
            ls="--" if leader_pair else "-",
            color="0.55" if leader_pair else PAIR_COLOURS[p % len(PAIR_COLOURS)],
            label=f"{vehicles[i].name} / {vehicles[j].name}",
        )
    st = fplan.settings
    ax.axhline(
        st.min_separation, color="black", lw=1.8, label=f"min_separation {st.min_separation:g} m"
    )
    ax.axhline(
        st.abort_distance,
        color="black",
        lw=1.0,
        ls=":",
        label=f"separation_abort {st.abort_distance:g} m",
    )
    ax.axvline(tracks.engagement_time, color="0.3", lw=0.8, ls=":", label="t_f")
    c = tracks.separation.closest
    if c is not None:
        ax.plot(c.time, c.distance, marker="v", color="black", ms=7)
        ax.annotate(
            f"closest: {c.a} / {c.b}\n{c.distance:.2f} m at t = {c.time:.2f} s",
            (c.time, c.distance),
            xytext=(8, 14),
            textcoords="offset points",
            fontsize=7.5,
            bbox={"boxstyle": "round", "fc": "white", "ec": "0.6", "alpha": 0.9},
        )
    # every pair's final (slot) separation in view, and the limits well above the axis
    ax.set_ylim(0.0, max(3.0 * st.min_separation, 1.15 * float(np.max(d[:, -1]))))
    ax.set_xlabel("t (s)")
    ax.set_ylabel("separation (m)")
    ax.legend(fontsize=6.5, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    headline(ax, "Separation of every pair", _context(fplan, tracks))
    return save(fig, out / "formation_separation.png")


def _closing_figure(out: Path, fplan: FormationPlan, tracks: FormationTracks) -> Path:
    fig, ax = figure()
    for i, f in enumerate(tracks.followers):
        ax.semilogy(
            tracks.t,
            np.maximum(f.closing_distance, 1e-4),
            color=_colour(i),
            lw=1.2,
            label=f"{f.name}" + ("" if f.arrival is None else f" (arrives {f.arrival:.2f} s)"),
        )
    eps = fplan.followers[0].plan.scenario.guidance.position_tolerance
    ax.axhline(eps, color="0.3", lw=0.8, ls="--", label=f"position tolerance {eps:g} m")
    ax.axvline(tracks.engagement_time, color="0.3", lw=0.8, ls=":", label="t_f")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("closing distance to the slot (m)")
    ax.legend(fontsize=7.5)
    headline(ax, "Each follower's closing distance", _context(fplan, tracks))
    return save(fig, out / "formation_closing.png")


def write_formation_figures(
    out_dir: Path, fplan: FormationPlan, tracks: FormationTracks
) -> list[Path]:
    """The three formation figures into out_dir (created); returns their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    return [
        _tracks_figure(out_dir, fplan, tracks),
        _separation_figure(out_dir, fplan, tracks),
        _closing_figure(out_dir, fplan, tracks),
    ]


def write_slot_figure(out_dir: Path, fplan: FormationPlan, tracks: FormationTracks,
                      flight) -> Path:
    """formation_slots.png: the error to the rotating slot (log), the leader's course, and
    each manoeuvre re-plan of the formation (kept: grey ticks; moved: orange; refused: red)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    fig, ax = figure()
    for i, f in enumerate(tracks.followers):
        ax.semilogy(tracks.t, np.maximum(f.closing_distance, 1e-4), color=_colour(i), lw=1.1,
                    label=f.name)
    colour = {"kept": "0.6", "slipped": "tab:orange", "none": "tab:red"}
    for r in flight.replans:
        ax.axvline(r.time, color=colour[r.replan.verdict], lw=0.5, alpha=0.7)
    ax.plot([], [], color="0.6", lw=0.5, label="re-plan (kept)")
    ax.plot([], [], color="tab:orange", lw=0.5, label="re-plan moved for separation/reach")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("distance to the rotating slot (m)")
    course = ax.twinx()
    course.plot(tracks.t, flight.leader_course_deg, color=LEADER, lw=1.0, ls="--")
    course.set_ylabel("leader's course change (deg)", color=LEADER)
    ax.legend(fontsize=7, loc="upper right")
    headline(ax, "Slots rotating with the leader", _context(fplan, tracks))
    return save(fig, out_dir / "formation_slots.png")
