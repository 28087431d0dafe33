"""Training env steps/s of the A3C trainer against the raw render rate of the same scenes.

    python bench/train_throughput.py [--workers 2] [--envs-per-worker 8] [--steps 6000]

Runs the real trainer (agents.train: rollouts and learning, features on, 128x128), continuing the shipped
checkpoints with their own training settings, three times (four with ``--ray``, the batched AION-g run on Ray): today's A3C on AION-g (one env per worker), then the batched trainer (K envs per worker
behind one batched forward and backward, agents.rollout) on AION-g in the training rooms and on
AION-e in the training houses. Each rate is the trainer's steady state, read from its progress.csv
past the first quarter of the run (start-up and scene generation left out). The render capacity
renders the poses such episodes visit in the same scenes, in ``--workers`` processes at once, nothing
else. Target: ratio = new_g_steps_s / render_capacity_fps >= 0.8. The last line is machine-readable.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import multiprocessing as mp
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agents.train import TrainConfig, make_env, train  # noqa: E402

TARGET_RATIO = 0.8


def steady_rate(progress_csv: Path) -> float:
    """Steps/s between the row a quarter into the run and the last row."""
    with open(progress_csv, newline="") as f:
        rows = [(int(r["steps"]), float(r["wall_s"])) for r in csv.DictReader(f)]
    if len(rows) < 4:
        raise RuntimeError(f"{progress_csv}: {len(rows)} progress rows; run longer (--steps)")
    (s0, t0), (s1, t1) = rows[len(rows) // 4], rows[-1]
    return (s1 - s0) / (t1 - t0)


SHIPPED = {"g": "checkpoints/aion-g.pt", "e": "checkpoints/aion-e.pt"}
"""Each run continues a shipped policy with the settings it was trained with, so episodes last as long as in
a long run (a fresh AION-g calls Done within ~5 steps, and its rate is then that of resets, not of training)."""


def shipped_config(policy: str, **override: object) -> tuple[TrainConfig, int]:
    data = torch.load(SHIPPED[policy], map_location="cpu", weights_only=True)
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    kept = {k: v for k, v in data["train"].items() if k in known and k not in ("out", "init_from", "total_steps", "workers")}
    return TrainConfig(**{**kept, **override, "init_from": SHIPPED[policy]}), int(data["steps"])


def trainer_rate(policy: str, workers: int, envs: int, steps: int, root: Path, ray: str = "", rollout: int | None = None) -> float:
    out = root / f"{policy}-{envs}{'-ray' if ray else ''}"
    base, start = shipped_config(policy)
    cfg = dataclasses.replace(base, workers=workers, envs_per_worker=envs, total_steps=start + steps, rollout=rollout or base.rollout,
                              checkpoint_every=10 * steps, out=str(out), ray=ray)
    train(cfg)
    return steady_rate(out / "progress.csv")


def _render_worker(rank: int, policy: str, frames: int, queue: mp.Queue) -> None:
    """Fly random actions (untimed); after each step render its pose once more, timed: the raw render rate of
    the poses and scenes training visits, in the env's own worlds (which it evicts as it moves on)."""
    env, _ = make_env(shipped_config(policy, workers=1)[0], rank)
    base = env.unwrapped
    env.reset(seed=rank)
    rng = np.random.default_rng(rank)
    render_s = 0.0
    for _ in range(frames):
        _, _, term, trunc, _ = env.step(int(rng.integers(5)))  # no Done
        t0 = time.perf_counter()
        base.world.render(base.motion.position_m, base.motion.yaw_rad)
        render_s += time.perf_counter() - t0
        if term or trunc:
            env.reset()
    queue.put(frames / render_s)


def render_capacity(policy: str, workers: int, frames: int) -> float:
    """Frames/s of ``workers`` processes rendering at once (the cores the trainer uses)."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    procs = [ctx.Process(target=_render_worker, args=(r, policy, frames, q)) for r in range(workers)]
    for p in procs:
        p.start()
    rates = [q.get() for _ in procs]
    for p in procs:
        p.join()
    return sum(rates)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--workers", type=int, default=2, help="worker processes, also the render processes (default %(default)s)")
    ap.add_argument("--envs-per-worker", type=int, default=8, help="the batched trainer's K (default %(default)s)")
    ap.add_argument("--rollout", type=int, default=4, help="the batched trainer's rollout length; 4 keeps up with A3C's curve per "
                    "step, 32 does not (docs/training.md) (default %(default)s)")
    ap.add_argument("--steps", type=int, default=6000, help="env steps per trainer run (default %(default)s)")
    ap.add_argument("--frames", type=int, default=600, help="frames per render process (default %(default)s)")
    ap.add_argument("--ray", default="", help="also time the batched AION-g trainer on Ray: auto (a local cluster) or host:port")
    args = ap.parse_args(argv)
    for name in ("workers", "envs_per_worker", "rollout", "steps", "frames"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')}={getattr(args, name)}: must be >= 1")
    with tempfile.TemporaryDirectory(prefix="train-throughput-") as tmp:
        root = Path(tmp)
        a3c_g = trainer_rate("g", args.workers, 1, args.steps, root)
        batched = dict(workers=args.workers, envs=args.envs_per_worker, steps=args.steps, root=root, rollout=args.rollout)
        new_g = trainer_rate("g", **batched)
        new_e = trainer_rate("e", **batched)
        ray_g = trainer_rate("g", **batched, ray=args.ray) if args.ray else float("nan")
    render_g = render_capacity("g", args.workers, args.frames)
    render_e = render_capacity("e", args.workers, args.frames)
    ratio = new_g / render_g
    print(f"{'':34s}{'steps/s':>10s}{'render fps':>12s}{'ratio':>8s}{'target':>8s}")
    print(f"{'A3C, AION-g (1 env/worker)':34s}{a3c_g:10.1f}{render_g:12.1f}{a3c_g / render_g:8.2f}{'':>8s}")
    print(f"{f'batched, AION-g ({args.envs_per_worker} envs/worker)':34s}{new_g:10.1f}{render_g:12.1f}{ratio:8.2f}{TARGET_RATIO:8.2f}")
    print(f"{f'batched, AION-e ({args.envs_per_worker} envs/worker)':34s}{new_e:10.1f}{render_e:12.1f}{new_e / render_e:8.2f}{'':>8s}")
    if args.ray:
        print(f"{f'batched on Ray, AION-g ({args.envs_per_worker} envs/actor)':34s}{ray_g:10.1f}{render_g:12.1f}{ray_g / render_g:8.2f}{'':>8s}")
    print(f"train_throughput: a3c_g_steps_s={a3c_g:.1f} new_g_steps_s={new_g:.1f} new_e_steps_s={new_e:.1f} ray_g_steps_s={ray_g:.1f} "
          f"render_capacity_fps={render_g:.1f} ratio={ratio:.3f} workers={args.workers} envs_per_worker={args.envs_per_worker} "
          f"rollout={args.rollout}")


if __name__ == "__main__":
    main()
