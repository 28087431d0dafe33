"""Check the forward guard's corridor: FCR and CR of an explorer in training houses, dynamic mode, for each
(half width, reach) setting; the best is the one with the fewest collisions, then the highest mean FCR.
The shipped reach, agents.aion_policy.GUARD_AHEAD_M, is derived (a Forward's stopping distance); this sweep
is what showed shorter reaches let contacts through.

    python scripts/forward_guard.py checkpoints/aion-e.pt [--houses 8] [--runs 2] [--settings 0.2:0.8,0.15:1.0]

Training houses (house_1 ...) with seeds from 500, never the held-out houses or Table 4's seeds, so the pick is
not made on the table it is reported in. Setting 'w:0' flies without the guard. About 3.5 min a setting on 2 cores.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

SETTINGS = "0.2:0,0.2:0.6,0.2:0.8,0.2:0.9,0.2:1.0,0.2:1.2,0.15:0.8,0.15:1.0,0.15:1.056,0.25:0.8,0.25:1.0"


def fly(checkpoint: Path, half_width_m: float, ahead_m: float, house_ids: tuple[str, ...], runs: int) -> tuple[list[dict], int]:
    from agents.evaluate import load_policy, run_explore

    pol = load_policy(checkpoint, guard_m=ahead_m, guard_half_width_m=half_width_m)
    rows, _ = run_explore(pol, f"guard {half_width_m}:{ahead_m}", runs, 15.0, house_ids=house_ids, seed0=500)
    return rows, pol.guard_vetoes


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python scripts/forward_guard.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", type=Path, help="explorer checkpoint (AION-e)")
    ap.add_argument("--houses", type=int, default=8, help="training houses house_1 .. house_N (default %(default)s)")
    ap.add_argument("--runs", type=int, default=2, help="runs per house, 150 actions each (default %(default)s)")
    ap.add_argument("--settings", default=SETTINGS, help="comma-separated half_width_m:reach_m, reach 0 = no guard (default %(default)s)")
    args = ap.parse_args(argv)
    if not args.checkpoint.is_file():
        ap.error(f"checkpoint {str(args.checkpoint)!r} not found")
    try:
        settings = [tuple(float(x) for x in s.split(":")) for s in args.settings.split(",") if s]
    except ValueError:
        ap.error(f"--settings {args.settings!r}: each must be half_width_m:reach_m, e.g. 0.2:0.8")
    if any(len(s) != 2 or s[0] <= 0 or s[1] < 0 for s in settings) or args.houses < 1 or args.runs < 1:
        ap.error("each setting needs half_width_m > 0 and reach_m >= 0; --houses and --runs >= 1")
    house_ids = tuple(f"house_{i}" for i in range(1, args.houses + 1))
    print("| half width m | reach m | mean FCR | CR | max house CR | vetoes |\n|---|---|---|---|---|---|")
    best: tuple[int, float, float, float] | None = None
    for hw, ahead in settings:
        rows, vetoes = fly(args.checkpoint, hw, ahead, house_ids, args.runs)
        fcr = float(np.mean([r["fcr"] for r in rows]))
        cr = 100.0 * sum(r["collisions"] for r in rows) / max(1, sum(r["move_steps"] for r in rows))
        worst = max(r["cr"] for r in rows)
        print(f"| {hw} | {ahead} | {fcr:.1f} | {cr:.2f} | {worst:.1f} | {vetoes} |", flush=True)
        hits = sum(r["collisions"] for r in rows)
        if best is None or (hits, -fcr) < (best[0], -best[1]):
            best = (hits, fcr, hw, ahead)
    assert best is not None
    print(f"best: {best[2]} m either side, {best[3]} m ahead ({best[0]} collisions, mean FCR {best[1]:.1f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
