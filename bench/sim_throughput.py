"""Env throughput against the raw render rate of the same scenes.

    python bench/sim_throughput.py [--steps N] [--repeats N] [--size PX]

Both envs run at 128x128 with the AION feature wrapper on, random actions
(no Done). The raw rate renders the poses those episodes visited, in the same
scenes, with nothing else. Medians over repeats; the ratio is the target
(>= 0.8: features, physics and bookkeeping cost under 25 %). The last line is
machine-readable.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from agents.wrappers import AionFeatures
from sim.envs import EnvConfig, ExplorationEnv, ObjectNavEnv, load_scene
from sim.world import CameraConfig

TARGET_RATIO = 0.8


def run_env(env, steps: int, seed: int) -> tuple[float, list[tuple[str, np.ndarray, float]]]:
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    poses = []
    t0 = time.perf_counter()
    for _ in range(steps):
        obs, _, term, trunc, info = env.step(int(rng.integers(5)))
        poses.append((info["scene_id"], np.array(info["pose"][:3]), info["pose"][3]))
        if term or trunc:
            env.reset()
    dt = time.perf_counter() - t0
    return steps / dt, poses


def raw_render(env, poses) -> float:
    """Render every visited pose again in the env's own PyBullet world of that scene, nothing else."""
    worlds = {sid: w for sid, (w, _, _) in env.unwrapped._worlds.items()}
    t0 = time.perf_counter()
    for sid, pos, yaw in poses:
        worlds[sid].render(pos, yaw)
    return len(poses) / (time.perf_counter() - t0)


def measure(make, steps: int, repeats: int) -> tuple[float, float]:
    env_rates, render_rates = [], []
    env = make()
    for sid in env.unwrapped.config.scene_ids:  # fill this env's caches (see main)
        for t in load_scene(sid).target_classes():
            env.reset(seed=0, options={"scene_id": sid, "target_class": t})
    for r in range(repeats):
        rate, poses = run_env(env, steps, seed=r)
        env_rates.append(rate)
        render_rates.append(raw_render(env, poses))
    env.close()
    return statistics.median(env_rates), statistics.median(render_rates)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=300, help="env steps per repeat (default %(default)s)")
    ap.add_argument("--repeats", type=int, default=5, help="repeats; medians are reported (default %(default)s)")
    ap.add_argument("--size", type=int, default=128, help="image side in pixels (default %(default)s)")
    args = ap.parse_args()
    cam = CameraConfig(width_px=args.size, height_px=args.size)
    objnav = lambda: AionFeatures(ObjectNavEnv(EnvConfig(scene_ids=("kitchen_21", "living_room_22", "bedroom_23", "bathroom_24"), camera=cam)))  # noqa: E731
    explore = lambda: AionFeatures(ExplorationEnv(EnvConfig(scene_ids=("Beechwood",), camera=cam, max_steps=150, turn_deg=15, geodesics=False)))  # noqa: E731
    # Warm the per-process caches (scene generation, lattices, geodesic fields per scene and
    # target) outside the timed part: training computes each once and reuses it for millions
    # of steps, so a short timed run must not be dominated by them.
    for make in (objnav, explore):
        e = make()
        for sid in e.unwrapped.config.scene_ids:
            for t in load_scene(sid).target_classes():
                e.reset(seed=0, options={"scene_id": sid, "target_class": t})
        e.close()
    o_env, o_render = measure(objnav, args.steps, args.repeats)
    x_env, x_render = measure(explore, args.steps, args.repeats)
    render_fps = statistics.median([o_render, x_render])
    o_ratio, x_ratio = o_env / o_render, x_env / x_render
    print(f"{'':24s}{'env steps/s':>14s}{'raw render fps':>16s}{'ratio':>8s}{'target':>8s}")
    print(f"{'objectnav (rooms)':24s}{o_env:14.1f}{o_render:16.1f}{o_ratio:8.2f}{TARGET_RATIO:8.2f}")
    print(f"{'exploration (houses)':24s}{x_env:14.1f}{x_render:16.1f}{x_ratio:8.2f}{TARGET_RATIO:8.2f}")
    print(
        f"sim_throughput: objectnav_steps_s={o_env:.1f} exploration_steps_s={x_env:.1f} render_fps={render_fps:.1f} "
        f"objectnav_ratio={o_ratio:.3f} exploration_ratio={x_ratio:.3f}"
    )


if __name__ == "__main__":
    main()
