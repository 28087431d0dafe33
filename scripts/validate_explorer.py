"""Validation FCR / CR of explorer checkpoints in training-distribution houses (how the shipped AION-e was chosen).

    python scripts/validate_explorer.py checkpoints/aion-e.pt runs/imitate-e/checkpoint.pt[:sampled]

Houses house_11-14 (never the held-out Chemistry, Beechwood, Ihlen), 3 seeded
150-step runs each, dynamic mode, target Toaster; greedy unless a path ends in
``:sampled``.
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
    args = ap.parse_args()
    from agents.aion_policy import AionPolicy
    from agents.wrappers import AionFeatures
    from sim.envs import EnvConfig, ExplorationEnv

    env = AionFeatures(ExplorationEnv(EnvConfig(scene_ids=HOUSES, max_steps=150, turn_deg=15.0, geodesics=False, motion="dynamic")))
    for spec in args.checkpoints:
        path, _, mode = spec.partition(":")
        policy = AionPolicy(path, greedy=mode != "sampled")
        fcr, collisions, moves = [], 0, 0
        for house in HOUSES:
            for k in range(args.runs):
                obs, info = env.reset(seed=500 + k, options={"scene_id": house, "target_class": "Toaster"})
                policy.reset()
                done = False
                while not done:
                    obs, _, term, trunc, info = env.step(policy.act(obs))
                    done = term or trunc
                fcr.append(100 * info["fcr"])
                collisions += info["collisions"]
                moves += info["move_steps"]
        print(f"{spec}: validation FCR {np.mean(fcr):.1f} CR {100 * collisions / max(moves, 1):.1f}", flush=True)
    env.close()


if __name__ == "__main__":
    main()
