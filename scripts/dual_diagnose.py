"""Where the dual policy's episodes fail: in process, Table 5's episodes, the hand-over step and what the drone saw.

    python scripts/dual_diagnose.py [--episodes 2] [--g-checkpoint checkpoints/aion-g-seat.pt] [--houses house_11 house_12 house_13 house_14]
    python scripts/dual_diagnose.py --e-checkpoint oracle [--max-steps 250]   # the explorer's share: a privileged one in its seat
    python scripts/dual_diagnose.py --g-checkpoint oracle                     # the goal seat's share: the geodesic oracle in its seat

For each (house, unseen target, seed) of services.dual_eval's list: the step
AION-e handed over (the target detected in two frames), the distance to the
nearest target instance then and at the end, whether the target class was
really in view at the hand-over (for a search that never hands over: in how many
decisions it was), and the outcome. A search that never hands
over is the explorer's failure; one that hands over and still fails is the
goal seat's. Same envs and policies as the stack, without the processes
(dynamic mode, 150 actions unless --max-steps). A change to the dual policy is judged on
training-distribution houses (--houses house_11 ... house_14, as
scripts/validate_explorer.py) before Table 5's held-out ones.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def covered_env(config):  # noqa: ANN001, ANN201
    """An ObjectNav env that also keeps the exploration env's coverage map, which the oracle explorer plans on."""
    from sim.envs import ExplorationEnv, ObjectNavEnv

    class CoveredObjectNavEnv(ObjectNavEnv):
        _on_reset, _after_observe, coverage = ExplorationEnv._on_reset, ExplorationEnv._after_observe, ExplorationEnv.coverage
        _coverage = None

    return CoveredObjectNavEnv(config)


def main() -> None:
    from agents.dual import SWITCH_WINDOW_DECISIONS, DualPolicy
    from services.policy import AION_G_STACK

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=2, help="episodes per (house, unseen target) (default %(default)s)")
    ap.add_argument("--g-checkpoint", default=AION_G_STACK,
                    help="goal seat, optionally with :sampled; 'oracle' seats the privileged geodesic oracle (agents/oracle.GoalOracle: the "
                         "true map, pose and target), an upper reference for what a better goal seat would give (default %(default)s)")
    ap.add_argument("--e-checkpoint", default="checkpoints/aion-e.pt",
                    help="explorer seat, optionally with :sampled; 'oracle' seats the privileged oracle explorer (agents/oracle.py: the true map "
                         "and pose), an upper reference for what a better explorer would give (default %(default)s)")
    ap.add_argument("--houses", nargs="+", default=None,
                    help="house ids (default the held-out Chemistry Beechwood Ihlen; house_<n> for training-distribution ones)")
    ap.add_argument("--false-positive-rate", type=float, default=None,
                    help="detector false detections per frame (default agents.perception.DetectorNoise's)")
    ap.add_argument("--switch-window", type=int, default=SWITCH_WINDOW_DECISIONS,
                    help="decisions the two detections must fall within; 0 = the whole episode, the paper's rule (default %(default)s)")
    ap.add_argument("--max-steps", type=int, default=150,
                    help="actions per episode, as services.dual_eval --max-steps (default %(default)s, Table 5's)")
    ap.add_argument("--range-stop-m", type=float, default=0.0,
                    help="the goal seat says Done once the centred detection is within this (agents.aion_policy.in_range; 0 = off, the default)")
    args = ap.parse_args()
    from agents.aion_policy import policy_from_spec
    from agents.memory import reads_map
    from agents.oracle import GoalOracle, OracleExplorer
    from agents.perception import DetectorNoise
    from agents.wrappers import AionFeatures
    from services.dual_eval import episode_list
    from sim import houses
    from sim.envs import EnvConfig, ObjectNavEnv

    oracle, g_oracle = args.e_checkpoint == "oracle", args.g_checkpoint == "oracle"
    dual = DualPolicy(OracleExplorer() if oracle else policy_from_spec(args.e_checkpoint),
                      GoalOracle() if g_oracle else policy_from_spec(args.g_checkpoint, range_stop_m=args.range_stop_m),
                      switch_window=args.switch_window)
    noise = DetectorNoise() if args.false_positive_rate is None else DetectorNoise(false_positive_rate=args.false_positive_rate)
    house_ids = tuple(args.houses or houses.EVAL_HOUSES)
    env = AionFeatures((covered_env if oracle else ObjectNavEnv)(EnvConfig(scene_ids=house_ids, max_steps=args.max_steps, motion="dynamic",
                                                                            geodesics=g_oracle)), noise,
                       memory=reads_map(dual.explore))
    for seat, privileged in ((dual.explore, oracle), (dual.goal, g_oracle)):
        if privileged:
            seat.attach(env)  # an oracle reads the env it is attached to on every act: once is enough
    rows = []
    for house, target, seed in episode_list(args.episodes, 0, house_ids):
        obs, info = env.reset(seed=seed, options={"scene_id": house, "target_class": target})
        dual.reset()
        handover, done, in_view = None, False, 0
        while not done:
            in_view += dual.mode == "explore" and target in info.get("visible_classes", [])
            action = dual.act(obs)
            if handover is None and dual.mode == "goal":
                handover = (dual.steps, info["distance_to_target_m"], target in info.get("visible_classes", []))
            obs, _, term, trunc, info = env.step(action)
            done = term or trunc
        h = f"hand-over at {handover[0]:3d}, {handover[1]:4.1f} m, in view {handover[2]!s:5s}" if handover else f"no hand-over, in view {in_view:3d} decisions"
        print(f"{house:9s} {target:11s} {h}  end {info['distance_to_target_m']:4.1f} m after {info['steps']:3d}: "
              f"{'success' if info['success'] else 'fail'}", flush=True)
        rows.append((handover, info["success"]))
    env.close()
    fails = [h for h, s in rows if not s]
    print(f"SR {100 * np.mean([s for _, s in rows]):.1f} % over {len(rows)}; failures: {sum(h is None for h in fails)} without a hand-over, "
          f"{sum(h is not None for h in fails)} after one")


if __name__ == "__main__":
    main()
