"""Why goal-reaching episodes fail: each failure of a policy on Table 2's test episodes, by cause.

    python scripts/goal_failures.py checkpoints/aion-g.pt [checkpoints/mjo.pt ...] [--per-type 150] [--split 18/4] [--done-gate]

Table 2 gives SR; this says what the missing episodes did, which is what
decides the next change (more search, better stopping, or better approach):

- done, target not in view: Done with no target pixel in the last frame;
- done, target too far: a target in view but farther than 1.5 m (nearest instance, 3D);
- done, box off-centre: in view and near, but its box centre outside the central 80 %;
- timeout, target never seen: 100 steps without the target ever in the camera;
- timeout, target seen, near: it ended within 1.5 m of a target without calling Done;
- timeout, target seen, far: saw it at some step but ended farther away.

Same episodes as `python -m agents.evaluate --tables 2` (the first --per-type of
each room type of the committed list), greedy, discrete motion. Prints one line
per cause as percentages of all episodes, seen | unseen classes of the split.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

CAUSES = ("done, target not in view", "done, target too far", "done, box off-centre",
          "timeout, target never seen", "timeout, target seen, near", "timeout, target seen, far")


def cause(info: dict) -> str | None:
    """The failure cause of an episode from its last step info; None for a success."""
    from sim.navgrid import SUCCESS_DIST_M

    if info["success"]:
        return None
    near = info["distance_to_target_m"] <= SUCCESS_DIST_M
    if info["done_called"]:
        if info["target_class"] not in info["visible_classes"]:
            return CAUSES[0]
        return CAUSES[2] if near else CAUSES[1]
    if info["target_detections"] == 0:
        return CAUSES[3]
    return CAUSES[4] if near else CAUSES[5]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoints", nargs="+", type=Path, help="goal-reaching checkpoints (AION-g or a baseline)")
    ap.add_argument("--per-type", type=int, default=150, help="episodes per room type (default %(default)s, Table 2's all)")
    ap.add_argument("--done-gate", action="store_true", help="mask Done until the detected box is centred (agents.aion_policy.box_centred)")
    ap.add_argument("--split", default="18/4", help="whose unseen classes make the unseen column (default %(default)s)")
    args = ap.parse_args()
    from agents.evaluate import episode_list, load_policy, run_policy
    from sim import catalog

    unseen = set(catalog.split_classes(args.split, "unseen"))
    episodes = episode_list(args.per_type)
    for path in args.checkpoints:
        ends: list[dict] = []
        policy = load_policy(path, done_gate=args.done_gate)  # a checkpoint trained with the gate flies with it
        run_policy(policy, episodes, path.name, ends=ends)
        groups = {"seen": [i for i in ends if i["target_class"] not in unseen], "unseen": [i for i in ends if i["target_class"] in unseen]}
        counts = {g: Counter(cause(i) for i in infos) for g, infos in groups.items()}
        gate = ", Done gate" if policy.done_gate else ""
        print(f"{path} ({args.split}{gate}; % of episodes, seen | unseen; n = {len(groups['seen'])} | {len(groups['unseen'])})")
        for c in (None, *CAUSES):
            cells = [100.0 * counts[g][c] / max(len(groups[g]), 1) for g in groups]
            print(f"  {c or 'success':28s} {cells[0]:5.1f} | {cells[1]:5.1f}")


if __name__ == "__main__":
    main()
