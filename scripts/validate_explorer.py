"""Validation FCR / CR of explorer checkpoints in training-distribution houses (how the shipped AION-e was chosen).

    python scripts/validate_explorer.py checkpoints/aion-e.pt runs/imitate-e/checkpoint.pt[:sampled]

Houses house_11-14 (never the held-out Chemistry, Beechwood, Ihlen), 3 seeded
150-step runs each (seeds 500, 501, ...), dynamic mode, target Toaster; greedy
unless a path ends in ``:sampled``. The episodes are agents.evaluate's Table 4
loop (run_explore) on other houses and seeds.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

HOUSES = ("house_11", "house_12", "house_13", "house_14")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoints", nargs="+", help="AION-e checkpoints, each optionally with :sampled")
    ap.add_argument("--runs", type=int, default=3, help="seeded runs per house (default %(default)s)")
    ap.add_argument("--odometry-drift", type=float, default=0.0,
                    help="an f_map explorer's odometry: each step off by this fraction, 1 sigma (agents.memory.Odometry; default exact)")
    args = ap.parse_args()
    if not args.odometry_drift >= 0:
        ap.error(f"--odometry-drift {args.odometry_drift}: must be >= 0 (a fraction of each step; 0 = exact)")
    from agents.aion_policy import policy_from_spec
    from agents.evaluate import run_explore

    for spec in args.checkpoints:
        rows = run_explore(policy_from_spec(spec), spec, args.runs, 15.0, house_ids=HOUSES, seed0=500, target="Toaster",
                           odometry_drift=args.odometry_drift)[0]
        cr = 100 * sum(r["collisions"] for r in rows) / max(sum(r["move_steps"] for r in rows), 1)
        print(f"{spec}: validation FCR {np.mean([r['fcr'] for r in rows]):.1f} CR {cr:.1f}", flush=True)


if __name__ == "__main__":
    main()
