"""Which inputs a trained AION policy listens to: each feature block's share of the LSTM's gate input.

    python scripts/policy_inputs.py checkpoints/aion-e.pt [checkpoints/aion-g.pt ...] [--steps 60]

Flies each AION checkpoint with random actions (seeded) in training scenes
(houses for AION-e, rooms for AION-g), captures the LSTM input at every step,
splits it into its feature blocks (f_rgb, f_semantic, f_bbox, f_ROI, f_dist,
f_map when it has a memory, previous action) and prints, per block, the mean |x| of the block and how much
its contribution W_block x to the gate pre-activations varies over the steps.
A block whose spread is ~0 next to another's cannot steer the policy: this is
how AION-e's CNN was found drowning f_ROI and f_dist (4.3 against 0.006).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from agents.aion_policy import AionPolicy
from agents.memory import reads_map
from agents.wrappers import AionFeatures
from sim import houses, rooms
from sim.envs import EnvConfig, ExplorationEnv, ObjectNavEnv


def lstm_inputs(policy: AionPolicy, steps: int, seed: int) -> torch.Tensor:
    g = policy.cfg.kind == "g"
    scenes = tuple(rooms.room_ids("train"))[:10] if g else tuple(houses.house_ids(10))
    env = AionFeatures(ObjectNavEnv(EnvConfig(scene_ids=scenes, max_steps=100)) if g else
                       ExplorationEnv(EnvConfig(scene_ids=scenes, max_steps=150, turn_deg=15.0, geodesics=False)),
                       memory=reads_map(policy))
    captured: list[torch.Tensor] = []
    hook = policy.net.lstm.register_forward_hook(lambda _m, args, _out: captured.append(args[0].detach().clone()))
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    policy.reset()
    with torch.no_grad():
        for _ in range(steps):
            policy.act(obs)
            obs, _, term, trunc, _ = env.step(int(rng.integers(5)))  # random moves: varied views, no Done
            if term or trunc:
                obs, _ = env.reset()
                policy.reset()
    hook.remove()
    env.close()
    return torch.cat(captured)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoints", nargs="+", help="AION checkpoints (aion-g / aion-e)")
    ap.add_argument("--steps", type=int, default=60, help="steps flown per checkpoint (default %(default)s)")
    ap.add_argument("--seed", type=int, default=1, help="episode and action seed (default %(default)s)")
    args = ap.parse_args()
    for path in args.checkpoints:
        policy = AionPolicy(path)
        if policy.cfg.arch != "aion":
            raise SystemExit(f"{path}: a {policy.cfg.arch} baseline; this reads AION's input blocks only")
        x = lstm_inputs(policy, args.steps, args.seed)
        w = policy.net.lstm.weight_ih.detach()
        off = 0
        print(f"{path} ({policy.cfg.kind}, rgb_norm={policy.cfg.rgb_norm}, {policy.steps_trained:,} steps)")
        for name, width in policy.net.blocks:
            xb = x[:, off:off + width]
            spread = (xb @ w[:, off:off + width].T).std(dim=0).mean()
            print(f"  {name:12s} {width:4d} dims  mean |x| {xb.abs().mean():7.3f}  gate-input spread {spread:6.3f}")
            off += width


if __name__ == "__main__":
    main()
