"""In-process demo: the scripted policy flies ObjectNav episodes in held-out
test rooms with unseen targets, then prints SR/SPL/CR and writes top-down
trajectory plots.

    python -m agents.demo [--episodes N] [--seed S] [--out DIR]

The quickest look at the simulator and the features without any trained
weights; ``make run-stack`` flies the trained policies through the services.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sim import catalog, rooms
from sim.envs import EnvConfig, ObjectNavEnv
from sim.metrics import CR_DEFINITION, SPL_DEFINITION, EpisodeRecord, summarize

from .figures import Track, plot_tracks
from .scripted import ScriptedPolicy
from .wrappers import AionFeatures


def run(episodes: int, seed: int, out: Path) -> dict[str, float]:
    unseen = catalog.split_classes("18/4", "unseen")
    env = AionFeatures(ObjectNavEnv(EnvConfig(scene_ids=tuple(rooms.room_ids("test")), max_steps=100)))
    policy = ScriptedPolicy()
    rng = np.random.default_rng(seed)
    records, tracks = [], []
    for ep in tqdm(range(episodes), desc="episodes", unit="ep"):
        target = unseen[ep % len(unseen)]
        room_type = catalog.room_type_of_target(target)
        scene = rooms.room_id(room_type, int(rng.integers(21, 31)))
        obs, info = env.reset(seed=int(rng.integers(2**31)), options={"scene_id": scene, "target_class": target})
        policy.reset()
        track = [info["pose"]]
        done = False
        while not done:
            obs, _, term, trunc, info = env.step(policy.act(obs))
            track.append(info["pose"])
            done = term or trunc
        rec = EpisodeRecord(info["success"], info["shortest_path_m"], info["path_length_m"], info["collisions"], info["move_steps"])
        records.append(rec)
        spec = env.unwrapped.world.spec  # type: ignore[attr-defined]
        tracks.append(Track(spec, np.array(track), f"{scene} -> {target} ({'success' if rec.success else 'fail'})", target))
        tqdm.write(f"  {scene:16s} {target:12s} success={rec.success!s:5s} steps={info['steps']:3d} "
                   f"path={rec.path_length_m:5.2f} m shortest={rec.shortest_path_m:5.2f} m collisions={rec.collisions}")
    env.close()
    s = summarize(records)
    print(f"\nscripted policy, {episodes} episodes, test rooms, unseen targets (18/4 split):")
    print(f"  SR {s['sr']:.1f} %   SPL {s['spl']:.1f} %   CR {s['cr']:.1f} %")
    print(f"  {CR_DEFINITION}\n  {SPL_DEFINITION}")
    out.mkdir(parents=True, exist_ok=True)
    plot_tracks(tracks, out / "demo_trajectories.png")
    print(f"  trajectories: {out / 'demo_trajectories.png'}")
    return s


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m agents.demo", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=8, help="episodes to fly (default %(default)s)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the episode list (default %(default)s)")
    ap.add_argument("--out", type=Path, default=Path("runs/demo"), help="where plots go (default %(default)s)")
    args = ap.parse_args()
    if args.episodes < 1:
        ap.error(f"--episodes must be >= 1, got {args.episodes}")
    run(args.episodes, args.seed, args.out)


if __name__ == "__main__":
    main()
