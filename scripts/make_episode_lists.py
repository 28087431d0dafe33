"""Write the fixed, seeded episode lists (committed under data/episodes/; docs/evaluation.md says which figure uses which).

    python scripts/make_episode_lists.py

objectnav_test.json: 150 episodes per room type in the test rooms (21-30),
targets drawn over the room type's classes (seen and unseen of both splits); Tables 2-3.
objectnav_val.json: per split, VAL_PER_TYPE episodes per room type in the training
rooms (1-20), targets among that split's seen classes present in the room, on a seed
of their own: what picks a goal-reaching checkpoint or rule (agents.validate).
explore_val.json: VAL_EXPLORE_RUNS runs in each of VAL_HOUSES, generated houses
outside the exploration training ids (house_0 .. house_9999) and never the held-out
ones: what picks an explorer or rule. Nothing in a validation list is in a test list.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from agents.files import write_text
from sim import catalog, houses, rooms

OUT = Path(__file__).resolve().parent.parent / "data" / "episodes"
PER_TYPE = 150
VAL_PER_TYPE = 25
VAL_SEED = 20261222
VAL_HOUSES = houses.VAL_HOUSES
VAL_EXPLORE_RUNS = 3


def test_list() -> dict:
    rng = np.random.default_rng(20261212)
    episodes = []
    for rt in catalog.ROOM_TYPES:
        ids = rooms.room_ids("test", rt)
        targets = catalog.ROOM_TARGETS[rt]
        for i in range(PER_TYPE):
            episodes.append({"room_type": rt, "scene_id": ids[i % len(ids)], "target_class": targets[int(rng.integers(len(targets)))],
                             "seed": int(rng.integers(2**31))})
    return {"per_room_type": PER_TYPE, "episodes": episodes}


def goal_val_list() -> dict:
    from sim.envs import load_scene

    rng = np.random.default_rng(VAL_SEED)
    splits: dict[str, list[dict]] = {}
    for split in catalog.SPLITS:
        seen = set(catalog.split_classes(split, "seen"))
        out = splits[split] = []
        for rt in catalog.ROOM_TYPES:
            ids = rooms.room_ids("train", rt)
            for i in range(VAL_PER_TYPE):
                scene = ids[i % len(ids)]
                targets = sorted(seen & set(load_scene(scene).target_classes()))
                out.append({"room_type": rt, "scene_id": scene, "target_class": targets[int(rng.integers(len(targets)))],
                            "seed": int(rng.integers(2**31))})
    return {"per_room_type": VAL_PER_TYPE, "seed": VAL_SEED, "splits": splits}


def explore_val_list() -> dict:
    from agents.evaluate import explore_target

    rng = np.random.default_rng(VAL_SEED + 1)
    runs = [{"scene_id": h, "target_class": explore_target(h), "seed": int(rng.integers(2**31))}
            for h in VAL_HOUSES for _ in range(VAL_EXPLORE_RUNS)]
    return {"runs_per_house": VAL_EXPLORE_RUNS, "seed": VAL_SEED + 1, "runs": runs}


def main() -> None:
    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    for name, make in (("objectnav_test", test_list), ("objectnav_val", goal_val_list), ("explore_val", explore_val_list)):
        path = OUT / f"{name}.json"
        write_text(path, json.dumps(make(), indent=1) + "\n")
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
