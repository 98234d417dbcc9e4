"""Bit-identity check for tick optimisations: every output of the engagement core, exactly.

    python tests/benchmarks/setpoint_digest.py [--out FILE] [--compare FILE] [--only A,B] [--quick]

Flies `companion simulate --model kinematic` (in-process, the CLI's own code path) on the paper
cases, the obstacle cases (square and exact test), the open loop, manoeuvring leaders (turns
mid-engagement and through station keeping) and formations (one core per follower), records every output of
`Engagement.handle` (Setpoints as float.hex of every field, events by repr) and prints one
SHA-256 per run. `--out` writes them as JSON; `--compare` checks them against such a file and
exits 1 on any difference. A speed-up that changes one bit of one setpoint shows here: run it
with `--out` before the change and with `--compare` after. `--quick`: the first run only (CI).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from companion.cli import main as cli_main  # noqa: E402
from companion.config import load  # noqa: E402
from companion.core import engagement  # noqa: E402
from companion.guidance.plan import make_plan  # noqa: E402
from companion.offline.simulate import simulate_kinematic  # noqa: E402

TURN_LATE = "\n[leader]\nturns = [{ time = 80.0, course_change_deg = 45.0 }]\nturn_rate_deg_s = 3.0\n"
TURN_EARLY = "\n[leader]\nturns = [{ time = 40.0, course_change_deg = 45.0 }]\nturn_rate_deg_s = 3.0\n"
# Turns after the arrival (station keeping on the rotating slot) and a racetrack.
TURN_KEEP = (
    "\n[leader]\nturns = [{ time = 20.0, course_change_deg = -30.0 }, "
    "{ time = 110.0, course_change_deg = 90.0 }, { time = 150.0, course_change_deg = 180.0 }]"
    "\nturn_rate_deg_s = 6.0\n"
)


def _variant(base: str, extra: str = "", guidance: str = "") -> str:
    text = (ROOT / base).read_text()
    if guidance:
        text = text.replace("[guidance]\n", "[guidance]\n" + guidance, 1)
    return text + extra


RUNS = {
    "case1-60": ("configs/paper/case1-60.toml", ""),
    "case1-150": ("configs/paper/case1-150.toml", ""),
    "case2": ("configs/paper/case2.toml", ""),
    "case2-open-loop": ("configs/paper/case2.toml", 'replan = false\n'),
    "case3-one": ("configs/paper/case3-one-obstacle.toml", ""),
    "case3-one-exact": ("configs/paper/case3-one-obstacle.toml", 'obstacle_test = "exact"\n'),
    "case3-three-200": ("configs/paper/case3-three-obstacles-200.toml", ""),
    "case3-three-50": ("configs/paper/case3-three-obstacles-50.toml", ""),
    "demo-turn-80": ("configs/demo/case2.toml", TURN_LATE),
    "demo-turn-40": ("configs/demo/case2.toml", TURN_EARLY),
    "demo-turns-keep": ("configs/demo/case2.toml", TURN_KEEP),
    # formations (fleet.Fleet: a core per follower, the formation's re-plans)
    "formation-obstacle": ("configs/formation/obstacle.toml", ""),
    "formation-v4-turn": ("configs/formation/v4-turn.toml", ""),
    "formation-reversal": ("configs/formation/reversal.toml", ""),
}
# Flown past the simulator's usual end (10 s after arrival) by simulate_kinematic(t_end=...):
# station keeping on the rotating slot through the turns.
T_END = {"demo-turns-keep": 200.0}


def _encode(o) -> str:
    if isinstance(o, engagement.Setpoint):
        return "S " + " ".join(float(v).hex() for v in o)
    return repr(o)


def digest(name: str, cfg_text: str, tmp: Path) -> tuple[str, int]:
    lines: list[str] = []
    original = engagement.Engagement.handle

    def recording(self, event):
        out = original(self, event)
        lines.extend(_encode(o) for o in out)
        return out

    p = tmp / f"{name}.toml"
    p.write_text(cfg_text)
    engagement.Engagement.handle = recording
    try:
        if name in T_END:
            cfg = load(p)
            res = simulate_kinematic(
                make_plan(cfg.scenario), rate_hz=cfg.mavlink.rate_hz, t_end=T_END[name]
            )
            lines.append(json.dumps(res.summary(), sort_keys=True, default=repr))
        else:
            buf = io.StringIO()
            with contextlib.redirect_stdout(buf):
                rc = cli_main(["simulate", str(p), "--model", "kinematic", "--json"])
            lines.append(f"rc {rc}")
            lines.append(buf.getvalue())  # the summary too
    finally:
        engagement.Engagement.handle = original
    setpoints = sum(1 for s in lines if s.startswith("S "))
    return hashlib.sha256("\n".join(lines).encode()).hexdigest(), setpoints


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path)
    ap.add_argument("--compare", type=Path)
    ap.add_argument("--only", help="comma-separated run names")
    ap.add_argument("--quick", action="store_true", help="the first run only")
    a = ap.parse_args(argv)
    names = a.only.split(",") if a.only else list(RUNS)[:1] if a.quick else list(RUNS)
    got: dict[str, list] = {}
    with tempfile.TemporaryDirectory() as d:
        for name in names:
            base, extra = RUNS[name]
            if extra.startswith("[leader]") or extra.startswith("\n[leader]"):
                text = _variant(base, extra)
            else:
                text = _variant(base, guidance=extra)
            h, n = digest(name, text, Path(d))
            got[name] = [h, n]
            print(f"{name:<18} {n:>6} setpoints  {h}")
    if a.out:
        a.out.write_text(json.dumps(got, indent=1))
    if a.compare:
        ref = json.loads(a.compare.read_text())
        bad = [k for k in got if ref.get(k) != got[k]]
        print("IDENTICAL" if not bad else f"DIFFERENT: {', '.join(bad)}")
        return 1 if bad else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
