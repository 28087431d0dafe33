"""Where an imitating explorer disagrees with its teacher: the confusion of its greedy action against the label.

    python scripts/label_confusion.py checkpoints/aion-e.pt runs/imitate-e/data/round00.npz [more rounds ...]

Replays recorded imitation episodes (agents.imitate's data/round<N>.npz: the inputs, the teacher's label
and the action flown before each step) through the checkpoint, its LSTM state carried over the episode as
in agents.imitate.fit, and counts (teacher label, student's most likely action). The student's accuracy
alone does not say whether the misses are one kind, such as turning left where the teacher turns right
to face a goal behind the drone, which no input of the student's can tell, or many.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from agents.aion_policy import AionPolicy
from agents.imitate import load_round
from agents.networks import obs_to_tensors
from aion_msgs.messages import ACTION_NAMES


@torch.no_grad()
def confusion(policy: AionPolicy, episodes: list[dict[str, np.ndarray]]) -> np.ndarray:
    """counts[label, predicted] over every step of the episodes."""
    n = policy.cfg.n_actions
    counts = np.zeros((n, n), np.int64)
    for ep in episodes:
        state = policy.net.initial_state()
        for t in range(len(ep["label"])):
            obs = {k: ep[k][t] for k in policy.keys}
            logits, _, state = policy.net(obs_to_tensors(obs, policy.keys), torch.tensor([int(ep["prev_action"][t])]), state)
            counts[int(ep["label"][t]), int(logits.argmax(1).item())] += 1
    return counts


def table(counts: np.ndarray) -> str:
    names = ACTION_NAMES[: len(counts)]
    rows = ["| teacher \\ student | " + " | ".join(names) + " | share of labels | recall |", "|---" * (len(names) + 3) + "|"]
    total = counts.sum()
    for a, name in enumerate(names):
        n = counts[a].sum()
        recall = f"{100 * counts[a, a] / n:.1f} %" if n else "-"  # the teacher never chose it
        rows.append(f"| {name} | " + " | ".join(str(int(c)) for c in counts[a]) + f" | {100 * n / max(total, 1):.1f} % | {recall} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python scripts/label_confusion.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", type=Path, help="an AION-e (or AION-g) checkpoint")
    ap.add_argument("rounds", type=Path, nargs="+", help="agents.imitate round files (data/round<N>.npz)")
    args = ap.parse_args(argv)
    try:
        policy = AionPolicy(args.checkpoint)
    except ValueError as e:
        ap.error(str(e))
    for path in args.rounds:
        if not path.exists():
            ap.error(f"round file {str(path)!r} not found")
        counts = confusion(policy, load_round(path))
        print(f"## {path}: {counts.sum()} steps, label accuracy {100 * np.trace(counts) / max(counts.sum(), 1):.1f} %\n")
        print(table(counts) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
