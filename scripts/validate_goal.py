"""Validation SR / SPL / CR of goal-reaching checkpoints in the training rooms (how an AION-g round is picked).

    python scripts/validate_goal.py runs/imitate-g/students/round05.pt checkpoints/aion-g.pt [--per-type 15]
    python scripts/validate_goal.py oracle     # the privileged geodesic teacher (agents/oracle.GoalOracle)

The test rooms (21-30) and the unseen classes are what Table 2 reports, so
neither picks a checkpoint: these episodes are in the training rooms, with
the split's seen classes as targets, on seeds Table 2 never uses (700, 701,
...), uniform starts, 100 steps, discrete motion, greedy (agents.evaluate's
Table 2 loop, run_policy, on other episodes).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

SEED0 = 700


def validation_episodes(per_type: int, split: str) -> list[dict]:
    from sim import catalog, rooms
    from sim.envs import load_scene

    seen = set(catalog.split_classes(split, "seen"))
    rng = np.random.default_rng(SEED0)
    out = []
    for room_type in catalog.ROOM_TYPES:
        ids = rooms.room_ids("train", room_type)
        for _ in range(per_type):
            scene = ids[int(rng.integers(len(ids)))]
            targets = sorted(seen & set(load_scene(scene).target_classes()))
            out.append({"scene_id": scene, "room_type": room_type, "target_class": targets[int(rng.integers(len(targets)))],
                        "seed": SEED0 + len(out)})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoints", nargs="+", help="AION-g or baseline checkpoints, or 'oracle' for the geodesic teacher")
    ap.add_argument("--per-type", type=int, default=15, help="episodes per room type (default %(default)s)")
    ap.add_argument("--split", default="18/4", help="whose seen classes are the targets (default %(default)s)")
    args = ap.parse_args()
    from agents.evaluate import load_policy, run_policy
    from agents.oracle import GoalOracle
    from sim.metrics import summarize

    episodes = validation_episodes(args.per_type, args.split)
    for path in args.checkpoints:
        policy = GoalOracle() if path == "oracle" else load_policy(Path(path))
        results, _ = run_policy(policy, episodes, Path(path).name)
        s = summarize([r for _, r in results])
        print(f"{path}: validation SR {s['sr']:.1f} SPL {s['spl']:.1f} CR {s['cr']:.1f} ({len(results)} episodes)", flush=True)


if __name__ == "__main__":
    main()
