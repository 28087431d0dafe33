"""The dual policy's goal seat alone on its hand-over task: greedy SR from 2-8 m in-view starts in houses.

    python scripts/validate_goal_seat.py checkpoints/aion-g-dynamic.pt runs/<fine-tune>/checkpoint.pt[:sampled] [--episodes 96]

The task AION-e hands AION-g (the target just detected, 2-8 m of geodesic
away) without the explorer's variance: training-distribution houses
house_11-14 (never Table 5's), starts whose first frame shows the target
(EnvConfig.start_in_view), dynamic mode, 100 actions, seeds 900, 901, ...
Seen and unseen classes are scored apart, since a fine-tune on seen targets
can trade one for the other. A failure is "lost" when the target was never
detected again after the first LOST_AFTER_STEPS steps (the seat then turns in
place to the step limit), else "other". --range-stop-m scores the seat with
the range stop, as dual_diagnose.py does. Greedy unless a path ends in ``:sampled``
(the action drawn from the policy's distribution, seeded). ``oracle`` scores the
privileged geodesic oracle (agents/oracle.GoalOracle), the upper reference.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

HOUSES = ("house_11", "house_12", "house_13", "house_14")
SEED0 = 900
LOST_AFTER_STEPS = 15


def run_split(checkpoint: str, split: str, episodes: int, verbose: bool, range_stop_m: float = 0.0) -> dict[str, float]:
    from agents.aion_policy import policy_from_spec
    from agents.oracle import GoalOracle
    from agents.perception import DetectorNoise
    from agents.wrappers import AionFeatures
    from sim import catalog
    from sim.envs import EnvConfig, ObjectNavEnv, load_scene

    policy = GoalOracle() if checkpoint == "oracle" else policy_from_spec(checkpoint, range_stop_m=range_stop_m)
    classes = set(catalog.split_classes("18/4", split))
    env = AionFeatures(ObjectNavEnv(EnvConfig(scene_ids=HOUSES, max_steps=100, motion="dynamic", start_geodesic_m=(2.0, 8.0),
                                              start_in_view=True, geodesics=True)), DetectorNoise())
    if isinstance(policy, GoalOracle):
        policy.attach(env)  # reads the env it is attached to on every act: once is enough
    wins, lost = [], 0
    for i in range(episodes):
        house = HOUSES[i % len(HOUSES)]
        targets = sorted(classes & set(load_scene(house).target_classes()))
        if not targets:
            continue
        target = targets[(i // len(HOUSES)) % len(targets)]
        try:
            obs, info = env.reset(seed=SEED0 + i, options={"scene_id": house, "target_class": target})
        except ValueError:  # no in-view start that far from this target in this house
            continue
        policy.reset()
        done, detections, last_detection = False, 0, 0
        while not done:
            obs, _, term, trunc, info = env.step(policy.act(obs))
            done = term or trunc
            if info["target_detections"] > detections:
                detections, last_detection = info["target_detections"], info["steps"]
        wins.append(bool(info["success"]))
        lost += int(not info["success"] and last_detection <= LOST_AFTER_STEPS)
        if verbose:
            print(f"  {house} {target:12s} {'success' if info['success'] else 'fail   '} after {info['steps']:3d}, "
                  f"last detection at {last_detection:3d}, end {info['distance_to_target_m']:.2f} m", flush=True)
    env.close()
    if not wins:
        raise SystemExit(f"{checkpoint} {split}: no episode could start (no in-view 2-8 m start for its targets); try more --episodes")
    return {"sr": 100 * float(np.mean(wins)), "n": len(wins), "lost": lost, "other": len(wins) - sum(wins) - lost}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoints", nargs="+", help="goal-seat checkpoints (AION-g), each optionally with :sampled, or oracle")
    ap.add_argument("--episodes", type=int, default=96, help="episodes tried per split (default %(default)s)")
    ap.add_argument("--splits", default="seen,unseen", help="18/4 class sets to score (default %(default)s)")
    ap.add_argument("--range-stop-m", type=float, default=0.0,
                    help="the seat says Done once the centred detection is within this (agents.aion_policy.in_range; 0 = off, the default)")
    ap.add_argument("--verbose", action="store_true", help="one line per episode")
    args = ap.parse_args()
    splits = [s.strip() for s in args.splits.split(",") if s.strip()]
    if bad := [s for s in splits if s not in ("seen", "unseen")]:
        ap.error(f"--splits {bad}: allowed seen, unseen")
    if args.episodes < 1:
        ap.error(f"--episodes {args.episodes}: must be >= 1")
    for checkpoint in args.checkpoints:
        for split in splits:
            r = run_split(checkpoint, split, args.episodes, args.verbose, args.range_stop_m)
            print(f"{checkpoint} {split}: SR {r['sr']:.1f} % over {r['n']}; failures {r['lost']} lost the target "
                  f"by step {LOST_AFTER_STEPS}, {r['other']} other", flush=True)


if __name__ == "__main__":
    main()
