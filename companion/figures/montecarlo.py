"""Figures of a campaign (PNG, the Figure API of companion.figures.report): histograms of e_t and of
the terminal error, scatter of e_t against k and against wind speed."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.figures.report import FOLLOWER, LIMIT, figure, headline, save
from companion.offline.montecarlo.campaign import Result

SCATTER_MAX = 50_000  # markers per group in a scatter plot


def _context(result: Result) -> str:
    col = result.column
    return (
        f"{result.model} model, N = {result.n}, seed {result.seed}: "
        f"{int(col('feasible').sum())} feasible, {int(col('reached').sum())} reached"
    )


def _hist(
    out: Path,
    values: np.ndarray,
    label: str,
    what: str,
    name: str,
    ctx: str,
    log: bool = False,
    limit: tuple[float, str] | None = None,
) -> Path:
    fig, ax = figure()
    v = values[np.isfinite(values)]
    if limit is not None:  # (value, label): a limit the runs are judged against
        ax.axvline(limit[0], color=LIMIT, lw=1.2, label=limit[1])
    if v.size:
        if log:
            v = v[v > 0]
            bins = np.geomspace(v.min(), v.max() * (1 + 1e-12), 41) if v.size else 40
            ax.set_xscale("log")
        else:
            bins = 40
        ax.hist(v, bins=bins, color=FOLLOWER, alpha=0.8, edgecolor="white", lw=0.4)
        med = float(np.median(v))
        ax.axvline(med, color="0.2", lw=1.0, ls="--", label=f"median {med:.4g}")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no runs", transform=ax.transAxes, ha="center")
    ax.set_xlabel(label)
    ax.set_ylabel("runs")
    headline(ax, what, ctx)
    return save(fig, out / f"{name}.png")


def _scatter(
    out: Path,
    x: np.ndarray,
    y: np.ndarray,
    failed: np.ndarray,
    xlabel: str,
    what: str,
    name: str,
    ctx: str,
) -> Path:
    fig, ax = figure()
    ok = np.isfinite(x) & np.isfinite(y)
    good = ok & ~failed
    bad = ok & failed
    # A million markers take minutes and hundreds of MB to draw and show no more than fifty
    # thousand: every m-th run of each group beyond SCATTER_MAX (deterministic, by index).
    shown = []
    for sel in (good, bad):
        idx = np.nonzero(sel)[0]
        step = max(1, -(-idx.size // SCATTER_MAX))
        shown.append(idx[::step])
        if step > 1:
            ctx = f"{ctx}; 1 in {step} {'failed ' if sel is bad else ''}runs shown"
    good, bad = shown
    ax.scatter(x[good], y[good], s=6, color=FOLLOWER, alpha=0.6, lw=0, label="no failure")
    if bad.size:
        ax.scatter(
            x[bad], y[bad], s=10, color=LIMIT, marker="x", lw=0.8, label="stall / turn-rate failure"
        )
    ax.axhline(0.0, color="0.3", lw=0.8)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("engagement-time error e_t (%)")
    headline(ax, what, ctx)
    ax.legend(fontsize=8, loc="upper right")
    return save(fig, out / f"{name}.png")


def write_figures(out_dir: str | Path, result: Result) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # Column by column (Result.column): a streamed campaign is read back from its Parquet file.
    col = result.column
    ctx = _context(result)
    e_t = np.where(col("reached").astype(bool), col("engagement_time_error_pct"), np.nan)
    failed = col("fail_stall").astype(bool) | col("fail_turn_rate").astype(bool)
    wind = np.hypot(result.drawn("wind_north"), result.drawn("wind_east"))
    terminal = np.where(col("feasible").astype(bool), col("terminal_error"), np.nan)
    k = col("k")
    return [
        _hist(
            out,
            e_t,
            "engagement-time error e_t = 100 (t_f,actual − t_f)/t_f (%)",
            "Monte Carlo: engagement-time error e_t [50]",
            "mc_et_hist",
            ctx,
        ),
        _hist(
            out,
            terminal,
            "closing distance at the planned t_f (m)",
            "Monte Carlo: terminal error at t_f",
            "mc_terminal_error_hist",
            ctx,
            log=True,
        ),
        _scatter(
            out,
            k,
            e_t,
            failed,
            "spatial guidance constant k (m)",
            "Monte Carlo: e_t vs k",
            "mc_et_vs_k",
            ctx,
        ),
        _scatter(
            out,
            wind,
            e_t,
            failed,
            "wind speed (m/s)",
            "Monte Carlo: e_t vs wind speed",
            "mc_et_vs_wind",
            ctx,
        ),
    ]
