"""Sum of each r_e term over exploration episodes, per policy: which behaviour the exploration reward prefers.

    python scripts/explore_reward_terms.py [--houses Beechwood,Chemistry] [--seed 3]

Flies each policy (a checkpoint, or `scripted` for the hand-written explorer)
for 150 steps in each house and prints the summed R_forward, R_dir, R_safe and
step terms, the FCR reached and the actions taken. A policy that scores below
the scripted explorer while exploring less is stuck in a local optimum of
training, not at the reward's best.
"""

from __future__ import annotations

import argparse
from collections import Counter

from agents.aion_policy import AionPolicy
from agents.rewards import ExploreReward, ExploreRewardConfig
from agents.scripted import ScriptedPolicy
from agents.wrappers import AionFeatures
from aion_msgs.messages import ACTION_NAMES
from sim.envs import EnvConfig, ExplorationEnv


def episode(policy: AionPolicy | ScriptedPolicy, house: str, seed: int, steps: int,
            reward: ExploreRewardConfig | None = None) -> tuple[Counter[str], Counter[str], float]:
    env = ExploreReward(AionFeatures(ExplorationEnv(EnvConfig(scene_ids=(house,), max_steps=steps))), reward or ExploreRewardConfig())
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
    ap.add_argument("policies", nargs="*", default=["checkpoints/aion-e.pt", "scripted"], help="checkpoints or 'scripted' (default: %(default)s)")
    ap.add_argument("--houses", default="Beechwood,Chemistry", help="houses (default %(default)s)")
    ap.add_argument("--seed", type=int, default=3, help="episode seed (default %(default)s)")
    ap.add_argument("--steps", type=int, default=150, help="steps per episode (default %(default)s)")
    ap.add_argument("--forward-sign", type=int, default=1, choices=(1, -1), help="score with this R_forward sign (default %(default)s)")
    ap.add_argument("--forward-depth-m", action="store_true", help="score R_forward on the ROI depth in metres")
    ap.add_argument("--no-roi-penalty", action="store_true", help="score 'no ROI in view' with R_dir's equation (-1.68) instead of 0")
    args = ap.parse_args()
    reward = ExploreRewardConfig(forward_sign=args.forward_sign, forward_depth_m=args.forward_depth_m, no_roi_penalty=args.no_roi_penalty)
    for house in args.houses.split(","):
        for name in args.policies:
            policy = ScriptedPolicy(allow_done=False) if name == "scripted" else AionPolicy(name)
            terms, actions, fcr = episode(policy, house, args.seed, args.steps, reward)
            sums = " ".join(f"{k}={v:+.1f}" for k, v in terms.items())
            print(f"{house:10s} {name:28s} FCR {100 * fcr:5.1f} %  {sums}  actions {dict(actions)}")


if __name__ == "__main__":
    main()
