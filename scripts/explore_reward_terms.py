"""Sum of each r_e term over exploration episodes, per policy: which behaviour the exploration reward prefers.

    python scripts/explore_reward_terms.py [--houses Beechwood,Chemistry] [--seed 3]

    python scripts/explore_reward_terms.py centre wiggle spin scripted wall \
        --houses Beechwood,Chemistry,Ihlen,house_2,house_3,house_4,house_5,house_6,house_7,house_8,house_9,house_10

Flies each policy (a checkpoint, `scripted` for the hand-written explorer, or a
reference behaviour: centre, wiggle, spin, wall) for 150 steps in each house and
prints the summed R_forward, R_dir, R_safe and step terms, the FCR reached and
the actions taken, then each policy's median return and FCR. Which behaviour
r_e ranks first says what training can be expected to find.
"""

from __future__ import annotations

import argparse
from collections import Counter

import numpy as np

from agents.aion_policy import AionPolicy
from agents.rewards import SAFETY_RHO_THR, ExploreReward, ExploreRewardConfig
from agents.scripted import ScriptedPolicy
from agents.wrappers import AionFeatures
from aion_msgs.messages import ACTION_NAMES
from sim.drone import FORWARD, TURN_LEFT, TURN_RIGHT
from sim.envs import MOTIONS, EnvConfig, ExplorationEnv


class Reflex:
    """Hand-made reference behaviours that read only f_ROI and f_dist (no Done):
    centre: turn towards the ROI, fly at it when it is within +-0.1 of the image centre and nothing is within 1 m;
    wiggle: the same without ever flying; spin: TurnRight every step; wall: Forward every step."""

    def __init__(self, kind: str) -> None:
        self.kind = kind

    def reset(self) -> None:
        pass

    def act(self, obs: dict) -> int:
        if self.kind in ("spin", "wall"):
            return TURN_RIGHT if self.kind == "spin" else FORWARD
        dx, _, depth, _ = obs["f_roi"]
        if depth < 0 or dx > 0.1:
            return TURN_RIGHT
        if dx < -0.1:
            return TURN_LEFT
        safe = float(obs["f_dist"].min()) > SAFETY_RHO_THR
        return FORWARD if self.kind == "centre" and safe else TURN_LEFT


REFLEXES = ("centre", "wiggle", "spin", "wall")


def episode(policy: AionPolicy | ScriptedPolicy | Reflex, house: str, seed: int, steps: int,
            reward: ExploreRewardConfig | None = None, motion: str = "discrete") -> tuple[Counter[str], Counter[str], float]:
    env = ExploreReward(AionFeatures(ExplorationEnv(EnvConfig(scene_ids=(house,), max_steps=steps, motion=motion))), reward or ExploreRewardConfig())
    obs, info = env.reset(seed=seed, options={"scene_id": house, "target_class": "Toaster"})
    policy.reset()
    terms: Counter[str] = Counter()
    actions: Counter[str] = Counter()
    for _ in range(steps):
        a = policy.act(obs)
        actions[ACTION_NAMES[a]] += 1
        obs, _, term, trunc, info = env.step(a)
        terms.update(info["reward_terms"])
        if term or trunc:
            break
    env.close()
    return terms, actions, float(info["fcr"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("policies", nargs="*", default=["checkpoints/aion-e.pt", "scripted"], help="checkpoints, 'scripted' or a reference behaviour (centre, wiggle, spin, wall) (default: %(default)s)")
    ap.add_argument("--houses", default="Beechwood,Chemistry", help="houses (default %(default)s)")
    ap.add_argument("--seed", type=int, default=3, help="episode seed (default %(default)s)")
    ap.add_argument("--steps", type=int, default=150, help="steps per episode (default %(default)s)")
    ap.add_argument("--forward-sign", type=int, default=1, choices=(1, -1), help="score with this R_forward sign (default %(default)s)")
    ap.add_argument("--forward-depth-m", action="store_true", help="score R_forward on the ROI depth in metres")
    ap.add_argument("--no-roi-penalty", action="store_true", help="score 'no ROI in view' with R_dir's equation (-1.68) instead of 0")
    ap.add_argument("--coverage-per-m2", type=float, default=0.0, help="score R_cov, this much per m^2 of free floor first seen (default %(default)s: the paper's r_e)")
    ap.add_argument("--motion", choices=MOTIONS, default="discrete", help="0.15 m steps or velocity references held 0.5 s (default %(default)s)")
    args = ap.parse_args()
    reward = ExploreRewardConfig(forward_sign=args.forward_sign, forward_depth_m=args.forward_depth_m, no_roi_penalty=args.no_roi_penalty,
                                 coverage_per_m2=args.coverage_per_m2)
    results: dict[str, list[tuple[float, float]]] = {}
    for house in args.houses.split(","):
        for name in args.policies:
            policy = make_policy(name)
            terms, actions, fcr = episode(policy, house, args.seed, args.steps, reward, args.motion)
            results.setdefault(name, []).append((terms["total"], 100 * fcr))
            sums = " ".join(f"{k}={v:+.1f}" for k, v in terms.items())
            print(f"{house:10s} {name:28s} FCR {100 * fcr:5.1f} %  {sums}  actions {dict(actions)}")
    print(f"medians over {len(args.houses.split(','))} houses:")
    for name, rows in results.items():
        ret, fcr = np.median(np.array(rows), axis=0)
        print(f"  {name:28s} return {ret:7.1f}  FCR {fcr:5.1f} %")


def make_policy(name: str) -> AionPolicy | ScriptedPolicy | Reflex:
    if name == "scripted":
        return ScriptedPolicy(allow_done=False)
    return Reflex(name) if name in REFLEXES else AionPolicy(name)

if __name__ == "__main__":
    main()
