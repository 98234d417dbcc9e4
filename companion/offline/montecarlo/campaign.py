"""A campaign: draw N engagements, fly them with one model, collect per-sample arrays and
statistics (the JSON of `companion montecarlo`).

The campaign is cut into chunks of consecutive sample indices. Each chunk is one pure task,
`run_chunk(cfg, campaign, model, rate_hz, part)`, on the chunk's own drawn values (never a
random generator): the vectorised ideal model (ideal.py) or the vectorised kinematic closed loop
(kinematic.py), with the samples they do not cover flown one by one by the scalar path
(scalar.py) inside the same task. The tasks run in this process, on a pool of local processes
(`workers`), or on a dask.distributed cluster (`scheduler`); their results are put back in
index order, so the per-sample results are bit for bit the same whatever runs them and
whatever the chunk size. A `sink` (store.TableSink) receives each chunk in index order as
it completes: a campaign of any size then holds only a few chunks in memory, and the
statistics are computed afterwards from the stored columns, one at a time.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companion.config import Config
from companion.offline.montecarlo import ideal
from companion.offline.montecarlo.fields import FAILURES, FIELDS, IDEAL_FLOWN, OUTPUTS, STAT_FIELDS
from companion.offline.montecarlo.scalar import run_one
from companion.offline.montecarlo.settings import ALL_RANGE_KEYS, Campaign, draw_chunks, turns_drawn

CHUNK = 2500  # vectorised samples per task (memory, and a progress bar that moves)
KINEMATIC_CHUNK = 5000  # vectorised kinematic samples per task (~2 KB of state each)
MIN_PER_PROCESS = 1500  # vectorised samples worth a process of their own (workers = 0)
SCALAR_CHUNK = 16  # scalar samples per task: keeps the cores busy to the end
SCHEDULER_TIMEOUT = 10  # s to reach a dask scheduler before giving up
INPUTS = [k.name for k in ALL_RANGE_KEYS] + ["wind_north", "wind_east"]
# The per-sample table's input columns: the drawn engagement_time is the *requested* t_f
# (nan: "min"); the outcome column engagement_time is the plan's t_f.
INPUT_COLUMNS = [("engagement_time_requested" if c == "engagement_time" else c) for c in INPUTS]


@dataclass
class Result:
    model: str
    n: int
    seed: int
    workers: int
    samples: dict[str, np.ndarray] | None  # the drawn inputs (None: streamed to the sink)
    arrays: dict[str, np.ndarray] | None  # per-sample outcomes (None: streamed to the sink)
    limits: dict[str, float]
    scalar_samples: int = 0  # samples flown by the scalar path (make_plan + simulate_*)
    timing: dict[str, float] = field(default_factory=dict)
    executor: str = "in-process"  # "in-process", "processes" or "dask"
    scheduler: str | None = None
    vectorised: bool = True  # False: the model ran through the scalar path throughout
    note: str | None = None  # why the scalar path, when it was
    sample_note: str | None = None  # why some samples took the scalar path (e.g. a leader turn)
    turns: bool = False  # the leader turns (drawn or [leader] turns): slip statistics
    sink: Any = None  # where the per-sample table went (column(name) reads one back)

    def column(self, name: str) -> np.ndarray:
        """One per-sample outcome column (OUTPUTS), from memory or read back from the sink."""
        if self.arrays is not None:
            return self.arrays[name]
        return self.sink.column(name)

    def drawn(self, name: str) -> np.ndarray:
        """One drawn input (INPUTS, by its name in settings.draw)."""
        if self.samples is not None:
            return self.samples[name]
        return self.sink.column(INPUT_COLUMNS[INPUTS.index(name)])


def _limits(cfg: Config, campaign: Campaign) -> dict[str, float]:
    f = cfg.scenario.follower
    turn_limit = (
        campaign.max_turn_rate_deg_s
        if campaign.max_turn_rate_deg_s is not None
        else math.degrees(f.max_speed / f.min_turn_radius)
    )
    return {
        "stall_speed": f.stall_speed,
        "min_stall_margin": campaign.min_stall_margin,
        "max_turn_rate_deg_s": turn_limit,
    }


def _empty(n: int) -> dict[str, np.ndarray]:
    arrays = {name: np.full(n, np.nan) for name in FIELDS}
    arrays["feasible"] = np.zeros(n, dtype=bool)
    arrays["reached"] = np.zeros(n, dtype=bool)
    arrays["reason"] = np.full(n, "", dtype=object)
    return arrays


def _put_rows(arrays: dict, rows: dict[int, dict]) -> None:
    for i, row in rows.items():
        for name, value in row.items():
            arrays[name][i] = math.nan if value is None else value


def vectorised_cover(cfg: Config, model: str) -> str | None:
    """None when the vectorised model covers the campaign, else why it does not."""
    if model == "ideal":
        return None
    from companion.offline.montecarlo.kinematic import unsupported

    return unsupported(cfg.scenario)


def run_chunk(
    cfg: Config, campaign: Campaign, model: str, rate_hz: float, part: dict[str, np.ndarray]
) -> dict[str, np.ndarray]:
    """Fly one chunk of drawn engagements: per-sample outcome arrays (with `scalar`, the
    samples the vectorised model handed to the scalar path). Pure: the same part gives the
    same arrays in any process."""
    s = cfg.scenario
    n = part["leader_x0"].size
    arrays = _empty(n)
    scalar = np.zeros(n, dtype=bool)
    if vectorised_cover(cfg, model) is not None:
        scalar[:] = True
    else:
        p = ideal.plan(
            s,
            part["leader_x0"],
            part["leader_y0"],
            part["leader_speed"],
            part["forward_clearance"],
            part["lateral_clearance"],
            part["engagement_time"],
        )
        if model == "ideal":
            fl = ideal.fly(s, p, part["leader_speed"], part["forward_clearance"])
            arrays["min_airspeed"] = fl["min_speed"]  # no wind in the ideal model
            scalar = fl["scalar"].copy()
        else:
            from companion.offline.montecarlo import kinematic

            # A drawn leader turn is not covered by the vectorised loop: those samples are
            # left out of it and flown one by one by the scalar path (the core's re-plan).
            p["scalar"] = p["scalar"] | kinematic.turning(part)
            fl = kinematic.fly(s, p, part, rate_hz)
            arrays["min_airspeed"] = fl["min_airspeed"]
            scalar = p["scalar"] | fl["scalar"]  # and what fly() leaves to the scalar path
        for name in ("engagement_time", "feasible", "reason"):
            arrays[name] = p[name].copy() if name != "reason" else p[name].astype(object)
        for name in IDEAL_FLOWN + ("reached",):
            arrays[name] = fl[name].copy()
        arrays["k"] = np.where(p["feasible"], p["k"], np.nan)
        # A straight leader never moves the instant (the vectorised loops keep it).
        arrays["arrival_slip_s"] = np.where(p["feasible"], 0.0, np.nan)
        arrays["feasible"] = arrays["feasible"].astype(bool)
        arrays["reached"] = arrays["reached"].astype(bool)
    rows = {int(j): run_one(cfg, part, int(j), model, rate_hz) for j in np.nonzero(scalar)[0]}
    _put_rows(arrays, rows)
    _derive(arrays, cfg, campaign)
    arrays["scalar"] = scalar
    return arrays


def _derive(arrays: dict, cfg: Config, campaign: Campaign) -> None:
    """e_t, stall margin and failure flags, elementwise."""
    f = cfg.scenario.follower
    turn_limit = _limits(cfg, campaign)["max_turn_rate_deg_s"]
    with np.errstate(invalid="ignore", divide="ignore"):
        arrays["engagement_time_error_s"] = (
            arrays["engagement_time_actual"] - arrays["engagement_time"]
        )
        arrays["engagement_time_error_pct"] = (
            100.0 * arrays["engagement_time_error_s"] / arrays["engagement_time"]
        )
        arrays["stall_margin"] = arrays["min_airspeed"] - f.stall_speed
        feasible = arrays["feasible"].astype(bool)
        arrays["fail_infeasible"] = ~feasible
        arrays["fail_not_reached"] = feasible & ~arrays["reached"].astype(bool)
        arrays["fail_stall"] = feasible & (arrays["stall_margin"] < campaign.min_stall_margin)
        arrays["fail_turn_rate"] = feasible & (arrays["max_turn_rate_deg_s"] > turn_limit)
        arrays["arrival_error_reported_s"] = (
            arrays["engagement_time_error_s"] - arrays["arrival_slip_s"]
        )
    arrays["reason"] = np.array([str(r) for r in arrays["reason"]], dtype=object)


# ------------------------------------------------------------------------- executors


def _ordered(
    tasks: Iterator[tuple[int, dict]],
    fn: Callable,
    submit: Callable | None,
    wait_any: Callable | None,
    in_flight: int,
    progress: Callable[[int], None] | None,
) -> Iterator[tuple[int, dict, dict]]:
    """(first index, drawn part, outcome) in index order, at most `in_flight` tasks out at a
    time (memory stays bounded whatever N); progress as each task completes."""
    if submit is None:
        for lo, part in tasks:
            out = fn(part)
            if progress:
                progress(part["leader_x0"].size)
            yield lo, part, out
        return
    pending: dict[Any, tuple[int, dict]] = {}
    ready: dict[int, tuple[dict, dict]] = {}
    order: list[int] = []
    exhausted = False
    while True:
        while not exhausted and len(pending) + len(ready) < in_flight:
            nxt = next(tasks, None)
            if nxt is None:
                exhausted = True
                break
            lo, part = nxt
            pending[submit(part)] = (lo, part)
            order.append(lo)
        if not pending and not ready:
            return
        if pending and (not order or order[0] not in ready):
            for fut in wait_any(list(pending)):
                lo, part = pending.pop(fut)
                ready[lo] = (part, fut.result())
                if progress:
                    progress(part["leader_x0"].size)
        while order and order[0] in ready:
            lo = order.pop(0)
            part, out = ready.pop(lo)
            yield lo, part, out


def _executor(workers: int, scheduler: str | None):
    """(submit factory, wait_any, closer, workers actually used, label)."""
    if scheduler:
        from distributed import Client, wait

        client = Client(scheduler, timeout=f"{SCHEDULER_TIMEOUT}s")
        n_workers = len(client.nthreads()) or 1

        def make_submit(fn):
            return lambda part: client.submit(fn, part, pure=False)

        def wait_any(futs):
            return wait(futs, return_when="FIRST_COMPLETED").done

        return make_submit, wait_any, client.close, n_workers, "dask"
    if workers <= 1:
        return None, None, lambda: None, 1, "in-process"
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    pool = ProcessPoolExecutor(max_workers=workers)

    def make_submit(fn):
        return lambda part: pool.submit(fn, part)

    def wait_any_local(futs):
        return wait(futs, return_when=FIRST_COMPLETED).done

    return make_submit, wait_any_local, pool.shutdown, workers, "processes"


class _Task:
    """run_chunk with the campaign's fixed arguments (picklable for processes and dask)."""

    def __init__(self, cfg: Config, campaign: Campaign, model: str, rate_hz: float) -> None:
        self.args = (cfg, campaign, model, rate_hz)

    def __call__(self, part: dict) -> dict:
        return run_chunk(*self.args, part)


def default_chunk_size(n: int, model: str, workers: int, vectorised: bool) -> int:
    if not vectorised:
        return max(1, min(SCALAR_CHUNK, n // (max(workers, 1) * 4) or 1))
    if model == "ideal" or workers <= 1:
        return CHUNK
    # One chunk per worker up to KINEMATIC_CHUNK: every chunk ends in a tail of a few samples
    # flown to the horizon, where numpy's per-operation overhead, not the samples, sets the
    # pace; fewer, larger chunks have fewer tails.
    return max(64, min(KINEMATIC_CHUNK, math.ceil(n / workers)))


def run_campaign(
    cfg: Config,
    campaign: Campaign,
    n: int,
    seed: int,
    model: str,
    workers: int = 0,
    progress: Callable[[int], None] | None = None,
    scheduler: str | None = None,
    chunk_size: int | None = None,
    sink: Any = None,
) -> Result:
    """Draw and fly N engagements.

    workers: local processes when there is no scheduler (1: this process; 0: one per core, and
    for a vectorised model no more than have MIN_PER_PROCESS samples each);
    scheduler: a dask.distributed scheduler address ("tcp://HOST:8786"); sink: receives each
    chunk's per-sample table in index order (the Result then keeps no arrays)."""
    import time

    t0 = time.perf_counter()
    auto = not workers
    workers = workers or os.cpu_count() or 1
    rate = campaign.rate_hz if campaign.rate_hz is not None else cfg.mavlink.rate_hz
    turns = bool(cfg.scenario.leader_turns) or turns_drawn(campaign)
    if turns and model == "ideal":
        # The ideal follower flies a fixed line (simulate refuses it too): only the engagement
        # core follows a turning leader.
        from companion.config import ConfigError

        if turns_drawn(campaign):
            key, value = "montecarlo.leader_turn_deg", list(campaign.ranges["leader_turn_deg"])
        else:
            key = "leader.turns"
            value = [[tr.time, tr.course_change_deg] for tr in cfg.scenario.leader_turns]
        raise ConfigError(key, value, "flown with --model kinematic only")
    note = vectorised_cover(cfg, model)
    vectorised = note is None
    sample_note = None
    if vectorised and model == "kinematic" and turns_drawn(campaign):
        from companion.offline.montecarlo.kinematic import TURNING

        sample_note = TURNING
    # A campaign of drawn leader turns is flown sample by sample: size it as a scalar one.
    batch = vectorised and sample_note is None
    if auto and batch:
        # Below ~MIN_PER_PROCESS samples a vectorised step costs numpy's per-operation
        # overhead, the same for 50 samples as for 1000: another process only adds its start.
        workers = max(1, min(workers, math.ceil(n / MIN_PER_PROCESS)))
    if model == "ideal" and not scheduler:
        workers = 1  # vectorised in this process: a pool would only add start-up time
    size = chunk_size or default_chunk_size(n, model, workers, batch)
    make_submit, wait_any, close, used, label = _executor(workers, scheduler)
    fn = _Task(cfg, campaign, model, rate)
    submit = make_submit(fn) if make_submit else None
    tasks = draw_chunks(cfg, campaign, n, seed, size)
    keep = sink is None
    samples_parts: list[dict] = []
    array_parts: list[dict] = []
    n_scalar = 0
    try:
        for lo, part, out in _ordered(tasks, fn, submit, wait_any, 2 * used + 2, progress):
            n_scalar += int(np.count_nonzero(out.pop("scalar")))
            if keep:
                samples_parts.append(part)
                array_parts.append(out)
            else:
                sink.write(lo, part, out)
    finally:
        close()
    t1 = time.perf_counter()
    samples = arrays = None
    if keep:
        samples = _concat(samples_parts, n)
        arrays = _concat(array_parts, n)
    else:
        sink.close()
    return Result(
        model=model,
        n=n,
        seed=seed,
        workers=used,
        samples=samples,
        arrays=arrays,
        limits=_limits(cfg, campaign),
        scalar_samples=n_scalar,
        timing={"fly_s": t1 - t0, "total_s": time.perf_counter() - t0},
        executor=label,
        scheduler=scheduler,
        vectorised=vectorised,
        note=note,
        sample_note=sample_note,
        turns=turns,
        sink=sink,
    )


def _concat(parts: list[dict], n: int) -> dict[str, np.ndarray]:
    if not parts:
        return {}
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}


# ------------------------------------------------------------------------ statistics


def describe(values: np.ndarray) -> dict[str, Any]:
    """count, mean, std (population), min, p5, p25, p50, p75, p95, max, max_abs of the finite
    values (null when there are none)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {
            "count": 0,
            **{
                k: None
                for k in ("mean", "std", "min", "p5", "p25", "p50", "p75", "p95", "max", "max_abs")
            },
        }
    p = np.percentile(v, [5, 25, 50, 75, 95])
    return {
        "count": int(v.size),
        "mean": float(np.mean(v)),
        "std": float(np.std(v)),
        "min": float(np.min(v)),
        "p5": float(p[0]),
        "p25": float(p[1]),
        "p50": float(p[2]),
        "p75": float(p[3]),
        "p95": float(p[4]),
        "max": float(np.max(v)),
        "max_abs": float(np.max(np.abs(v))),
    }


def statistics(result: Result, config_path: str | None = None) -> dict[str, Any]:
    """The JSON object of `companion montecarlo --json` (timing under "timing" only).

    Reads one per-sample column at a time (Result.column), so a streamed campaign needs the
    memory of a few columns, not of the table."""
    col = result.column
    reached = col("reached").astype(bool)
    feasible = col("feasible").astype(bool)
    any_fail = np.zeros(result.n, dtype=bool)
    failures = {}
    for name in FAILURES:
        flag = col(f"fail_{name}").astype(bool)
        failures[name] = int(flag.sum())
        any_fail |= flag
    reason = col("reason")
    reasons, counts = np.unique(reason.astype(str), return_counts=True)
    infeasible_by = {str(r): int(c) for r, c in zip(reasons, counts, strict=True) if r}
    del reason
    stats: dict[str, Any] = {}
    for name, unit in STAT_FIELDS:
        # Arrival-dependent figures over the runs that arrived; the rest over feasible runs.
        mask = reached if name.startswith("engagement_time_error") else feasible
        stats[name] = dict(describe(col(name)[mask]), unit=unit)
    ranges = {}
    for key in ALL_RANGE_KEYS:
        v = result.drawn(key.name)
        finite = v[np.isfinite(v)]
        ranges[key.name] = [float(finite.min()), float(finite.max())] if finite.size else None
    turn = _turn_statistics(result, feasible, reached) if result.turns else None
    timing = {"workers": result.workers, "executor": result.executor}
    if result.scheduler:
        timing["scheduler"] = result.scheduler
    return {
        "model": result.model,
        "n": result.n,
        "seed": result.seed,
        "config": config_path,
        "feasible": int(feasible.sum()),
        "reached": int(reached.sum()),
        "failed": int(any_fail.sum()),
        "failures": failures,
        "infeasible_by": infeasible_by,
        "limits": result.limits,
        "engagement_time_error_pct": stats["engagement_time_error_pct"],
        "terminal_error": stats["terminal_error"],
        "max_turn_rate_deg_s": stats["max_turn_rate_deg_s"],
        "stall_margin": stats["stall_margin"],
        "statistics": stats,
        "sampled_ranges": ranges,
        **({"leader_turn": turn} if turn is not None else {}),
        "scalar_samples": result.scalar_samples,
        "vectorised": result.vectorised,
        "scalar_reason": result.note or (result.sample_note if result.scalar_samples else None),
        # How the run went, not what it found: differs between runs and executors.
        "timing": {**timing, **{k: round(v, 6) for k, v in result.timing.items()}},
    }


def _turn_statistics(result: Result, feasible: np.ndarray, reached: np.ndarray) -> dict:
    """A manoeuvring leader's campaign: how often the core had to move the arrival instant
    (slip fraction among the feasible plans), by how much, and how well the follower met the
    instant it reported (e_t against t_f + slip, over the runs that arrived)."""
    slip = result.column("arrival_slip_s")
    slipped = feasible & (slip > 0.0)
    n_feasible = int(feasible.sum())
    t_f = result.column("engagement_time")
    with np.errstate(invalid="ignore", divide="ignore"):
        reported_pct = 100.0 * result.column("arrival_error_reported_s") / (t_f + slip)
    return {
        "slipped": int(slipped.sum()),
        "slip_fraction": (float(slipped.sum()) / n_feasible) if n_feasible else None,
        "arrival_slip_s": dict(describe(slip[slipped]), unit="s"),
        "arrival_error_reported_pct": dict(describe(reported_pct[reached]), unit="%"),
        "arrival_error_reported_pct_slipped": dict(
            describe(reported_pct[reached & slipped]), unit="%"
        ),
    }


def chunk_table(lo: int, part: dict, out: dict) -> tuple[list[str], list[np.ndarray]]:
    """Columns and column arrays of one chunk of the per-sample table (index, the drawn
    inputs, then the outcomes)."""
    n = part["leader_x0"].size
    cols = ["index"] + INPUT_COLUMNS + OUTPUTS
    data = [np.arange(lo, lo + n, dtype=np.int64)]
    data += [part[c] for c in INPUTS]
    data += [out[c] for c in OUTPUTS]
    return cols, data


def per_sample_table(result: Result) -> tuple[list[str], list[list[Any]]]:
    """Columns and rows of samples.csv: the drawn inputs, then the outcomes."""
    cols, data = chunk_table(0, result.samples, result.arrays)
    rows = [list(r) for r in zip(*data, strict=True)]
    return cols, rows
