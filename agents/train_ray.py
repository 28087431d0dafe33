"""A3C past one machine: the rollout workers as Ray actors, the learner in the trainer's process.

    python -m agents.train --policy g --ray auto            # a local cluster (or the one `ray start --head` runs here)
    python -m agents.train --policy g --ray HEAD_IP:6379    # join a cluster (docs/training.md, "On a Ray cluster")

Each actor holds what a worker process holds (agents.train.WorkerCore: its envs, its network), takes the
latest weights, rolls out, and returns the clipped gradients; the learner applies each gradient as it
arrives (A3C's asynchronous updates: a gradient may come from weights a few updates old), broadcasts the
new weights through Ray's object store, and keeps progress.csv and the checkpoints as agents.train does.
An actor that dies (its node lost, its process killed) costs its current rollout: it is replaced under
the same rank with other episode seeds, and the run goes on. The learner is on the head node, on a GPU
when torch sees one.

Ray moves objects with pickle between the members of a cluster, so every member trusts every other: run it on
a private network, with Ray's token authentication on (the default for a local cluster from Ray 2.59), and
never expose its ports. Ray's servers listen on every interface (it has no loopback-only bind), so even a
local cluster relies on the token.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:
    from .train import Run, TrainConfig

OBJECT_STORE_BYTES = 256 * 2**20
"""A local cluster's object store: weights and gradients are a few MB, Ray's default is 30 % of RAM."""


class RolloutActor:
    """What a Ray actor runs (made remote in ``train_on_ray``, so importing this module needs no Ray)."""

    def __init__(self, cfg: dict[str, Any], rank: int, seed_offset: int) -> None:
        from .train import TrainConfig, WorkerCore

        self.core = WorkerCore(TrainConfig(**cfg), rank, seed_offset)

    def pid(self) -> int:
        return os.getpid()

    def gradients(self, weights: dict[str, np.ndarray]) -> tuple[list[np.ndarray | None], int, list[tuple]]:
        self.core.net.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in weights.items()})  # Ray's arrays are read-only
        steps, episodes = self.core.gradients()
        grads = [None if p.grad is None else p.grad.numpy() for p in self.core.net.parameters()]
        return grads, steps, episodes


def connect(address: str, workers: int) -> None:
    """Join or start the cluster (the caller's ray.shutdown() stops a local one, or leaves a joined one)."""
    import ray

    if address == "auto":
        ray.init(num_cpus=max(workers, 1), include_dashboard=False, object_store_memory=OBJECT_STORE_BYTES,
                 _node_ip_address="127.0.0.1", log_to_driver=True, logging_level=logging.WARNING,
                 _system_config={"worker_niceness": 0})  # Ray's default, 15, starves the actors of the learner's cores
        return
    ray.init(address=address, log_to_driver=True, logging_level=logging.WARNING)


def weights_of(model: torch.nn.Module) -> dict[str, np.ndarray]:
    return {k: v.detach().cpu().numpy() for k, v in model.state_dict().items()}


def train_on_ray(cfg: TrainConfig, run: Run) -> Path:
    import ray
    from ray.exceptions import RayActorError

    connect(cfg.ray, cfg.workers)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    to_device(run, device)
    remote = ray.remote(num_cpus=1, max_restarts=0)(RolloutActor)
    cfg_dict = {**dataclasses.asdict(cfg), "ray": ""}  # an actor runs no cluster of its own
    generation = [0] * cfg.workers

    def start(rank: int) -> Any:
        actor = remote.remote(cfg_dict, rank, 1000 * generation[rank])
        print(f"worker {rank}: pid {ray.get(actor.pid.remote())}", flush=True)  # type: ignore[attr-defined]
        return actor

    actors = [start(r) for r in range(cfg.workers)]
    weights = ray.put(weights_of(run.model))
    pending = {a.gradients.remote(weights): r for r, a in enumerate(actors)}
    stop = [False]

    def ask_stop() -> None:
        stop[0] = True

    from .train import on_stop_signals

    on_stop_signals(ask_stop)
    steps, lost = run.start, 0
    try:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
            for ref in done:
                rank = pending.pop(ref)
                try:
                    grads, n, episodes = ray.get(ref)
                except RayActorError as e:
                    lost += 1
                    generation[rank] += 1
                    print(f"worker {rank} lost ({type(e).__name__}); its rollout is dropped, a new one takes its place", flush=True)
                    actors[rank] = start(rank)
                else:
                    apply(run, grads, device)
                    steps += n
                    for ep in episodes:
                        run.episode((rank, *ep))
                    weights = ray.put(weights_of(run.model))
                if steps < cfg.total_steps and not stop[0]:
                    pending[actors[rank].gradients.remote(weights)] = rank
            run.tick(steps)
    finally:
        for a in actors:
            ray.kill(a)
        to_device(run, torch.device("cpu"))
        ckpt = run.close(steps)
        if lost:
            print(f"{lost} worker(s) lost and replaced")
        ray.shutdown()
    return ckpt


def apply(run: Run, grads: list[np.ndarray | None], device: torch.device) -> None:
    """One optimiser step on the learner with a worker's gradients."""
    for p, g in zip(run.model.parameters(), grads, strict=True):
        p.grad = None if g is None else torch.from_numpy(g.copy()).to(device)
    run.optim.step()


def to_device(run: Run, device: torch.device) -> None:
    """The learner's model and Adam moments (not its step counts, which torch keeps on the CPU)."""
    run.model.to(device)
    for st in run.optim.state.values():
        for k, v in st.items():
            if k != "step" and torch.is_tensor(v):
                st[k] = v.to(device)
