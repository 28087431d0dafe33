"""Pick the range stop's threshold: SR / SPL / CR of a goal policy as if it had called Done at the first
step where the centred detection's measured range was within each threshold.

    python scripts/range_stop.py checkpoints/aion-g.pt [--rooms train|test] [--per-type 75] [--split 18/4]

One greedy flight per episode (Done gate on, range stop off) records at every step whether the
detector's box is centred, its range (target_range_m) and whether Done would succeed there; since the
policy is deterministic, stopping at step k leaves steps 0..k unchanged, so each threshold's figures
are exact, not estimated. The default is the training rooms (rooms 1-20, the split's seen classes),
so the threshold is not picked on Table 2's test episodes; --rooms test replays those.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

THRESHOLDS_M = (0.8, 1.0, 1.1, 1.2, 1.3, 1.4)


def train_episodes(per_type: int, split: str, seed: int = 7) -> list[dict]:
    """Seeded episodes in the training rooms, targets among the split's seen classes."""
    from sim import catalog, rooms

    rng, seen, out = np.random.default_rng(seed), set(catalog.split_classes(split, "seen")), []
    for rt in catalog.ROOM_TYPES:
        ids, targets = rooms.room_ids("train", rt), [c for c in catalog.ROOM_TARGETS[rt] if c in seen]
        for i in range(per_type):
            out.append({"room_type": rt, "scene_id": ids[i % len(ids)], "target_class": targets[int(rng.integers(len(targets)))],
                        "seed": int(rng.integers(2**31))})
    return out


def fly(checkpoint: Path, episodes: list[dict]) -> list[dict]:
    """Per episode: the target, its shortest path, the outcome, and per step (in_range inputs, would-succeed, counters)."""
    from agents.evaluate import load_policy
    from agents.wrappers import AionFeatures
    from sim.envs import EnvConfig, ObjectNavEnv

    policy = load_policy(checkpoint, done_gate=True)
    env = AionFeatures(ObjectNavEnv(EnvConfig(scene_ids=tuple(sorted({e["scene_id"] for e in episodes})), max_steps=100)))
    out = []
    for e in tqdm(episodes, desc=checkpoint.name, unit="ep"):
        obs, info = env.reset(seed=e["seed"], options={"scene_id": e["scene_id"], "target_class": e["target_class"]})
        policy.reset()
        steps, done = [], False
        while not done:
            steps.append({"obs": {k: obs[k] for k in ("f_bbox", "target_range_m")}, "ok": env.unwrapped._judge(),  # type: ignore[attr-defined]
                          "path_m": info["path_length_m"], "collisions": info["collisions"], "moves": info["move_steps"]})
            obs, _, term, trunc, info = env.step(policy.act(obs))
            done = term or trunc
        out.append({"target_class": e["target_class"], "l": info["shortest_path_m"], "steps": steps,
                    "end": (info["success"], info["path_length_m"], info["collisions"], info["move_steps"])})
    env.close()
    return out


def replay(flights: list[dict], range_m: float | None) -> list[tuple[str, float, bool, float, int, int]]:
    """(target, l, success, path, collisions, moves) per episode with the stop at range_m (None: as flown)."""
    from agents.aion_policy import in_range

    res = []
    for f in flights:
        end = f["end"]
        if range_m is not None:
            end = next(((s["ok"], s["path_m"], s["collisions"], s["moves"]) for s in f["steps"] if in_range(s["obs"], range_m)), end)
        res.append((f["target_class"], f["l"], *end))
    return res


def figures(res: list[tuple[str, float, bool, float, int, int]]) -> str:
    from sim.metrics import EpisodeRecord, summarize

    s = summarize([EpisodeRecord(ok, shortest, p, c, m) for _, shortest, ok, p, c, m in res])
    return f"{s['sr']:5.1f} {s['spl']:5.1f} {s['cr']:4.1f}" if res else "    -     -    -"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", type=Path, help="a goal-reaching checkpoint (AION-g)")
    ap.add_argument("--rooms", choices=("train", "test"), default="train", help="training rooms (default) or Table 2's test episodes")
    ap.add_argument("--per-type", type=int, default=75, help="episodes per room type (default %(default)s)")
    ap.add_argument("--split", default="18/4", help="the split: seen classes for --rooms train, the unseen column for test (default %(default)s)")
    args = ap.parse_args()
    from agents.evaluate import episode_list
    from sim import catalog

    episodes = train_episodes(args.per_type, args.split) if args.rooms == "train" else episode_list(args.per_type)
    flights = fly(args.checkpoint, episodes)
    unseen = set(catalog.split_classes(args.split, "unseen"))
    print(f"{args.checkpoint} in the {args.rooms} rooms, {len(flights)} episodes ({args.split}): SR SPL CR, seen | unseen")
    for r in (None, *THRESHOLDS_M):
        res = replay(flights, r)
        cells = [figures([x for x in res if (x[0] in unseen) == u]) for u in (False, True)]
        print(f"  {'no range stop' if r is None else f'stop at {r:.1f} m':14s} {cells[0]} | {cells[1]}")


if __name__ == "__main__":
    main()
