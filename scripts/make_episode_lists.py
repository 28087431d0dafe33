"""Write the fixed, seeded evaluation episode lists (committed under data/episodes/).

    python scripts/make_episode_lists.py

objectnav_test.json: 150 episodes per room type in the test rooms (21-30),
targets drawn over the room type's classes (seen and unseen of both splits).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from agents.files import write_text
from sim import catalog, rooms

OUT = Path(__file__).resolve().parent.parent / "data" / "episodes"
PER_TYPE = 150


def main() -> None:
    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args()
    rng = np.random.default_rng(20261212)
    episodes = []
    for rt in catalog.ROOM_TYPES:
        ids = rooms.room_ids("test", rt)
        targets = catalog.ROOM_TARGETS[rt]
        for i in range(PER_TYPE):
            episodes.append({"room_type": rt, "scene_id": ids[i % len(ids)], "target_class": targets[int(rng.integers(len(targets)))],
                             "seed": int(rng.integers(2**31))})
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / "objectnav_test.json"
    write_text(path, json.dumps({"per_room_type": PER_TYPE, "episodes": episodes}, indent=1) + "\n")
    print(f"wrote {len(episodes)} episodes to {path}")


if __name__ == "__main__":
    main()
