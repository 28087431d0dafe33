"""Hand-made scenes with known answers."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sim.layout import make_parts
from sim.rooms import room_structure
from sim.scene import Lighting, RoomInfo, SceneObject, SceneSpec


def empty_room(w: float = 10.0, d: float = 4.0, ceiling: float = 3.0, objects: tuple[SceneObject, ...] = (),
               x0: float = 0.0, y0: float = 0.0) -> SceneSpec:
    rect = (x0, y0, x0 + w, y0 + d)
    return SceneSpec(
        scene_id="test_room",
        kind="room",
        rooms=(RoomInfo(0, "kitchen", (rect,)),),
        ceiling_m=ceiling,
        objects=objects,
        structure=tuple(room_structure(rect, ceiling, (0.8, 0.8, 0.8), (0.5, 0.4, 0.3))),
        lighting=Lighting((0.3, 0.2, 1.0), (1.0, 1.0, 1.0), 0.6, 0.4),
    )


def box_object(iid: int, cls: str, pos: tuple[float, float, float], size: tuple[float, float, float]) -> SceneObject:
    return SceneObject(iid, cls, pos, 0.0, size, (0.9, 0.1, 0.1), "", make_parts("box", size))


def untrained_checkpoint(path: Path, steps: int = 8, **train: Any) -> Path:
    """A checkpoint as agents.train writes it, without training (tested elsewhere): for tests of what reads it,
    where only the training config (ablation, arch, split) and the step count matter."""
    from agents.registry import make_net
    from agents.train import SharedAdam, TrainConfig, save_checkpoint

    cfg = TrainConfig(**train)
    net = make_net(cfg.net_config())
    save_checkpoint(path, net, SharedAdam(net.parameters(), cfg.lr), steps, cfg)
    return path


def forward_then_left_net(n_actions: int = 6) -> Any:
    """A stand-in policy net whose greedy choice is Forward, then TurnLeft: for tests of what acts on its logits."""
    import torch

    from sim.drone import FORWARD, TURN_LEFT

    class ForwardThenLeft(torch.nn.Module):
        def forward(self, obs, prev, state):  # noqa: ANN001, ANN201
            logits = torch.zeros(1, n_actions)
            logits[0, FORWARD], logits[0, TURN_LEFT] = 2.0, 1.0
            return logits, torch.zeros(1, 1), state

        def initial_state(self) -> None:
            return None

    return ForwardThenLeft()


def publish_and_step(node: Any, svc: Any, key: str, msg: Any, timeout_s: float = 1.0) -> Any:
    """Publish ``msg`` on ``key`` through the service's own Zenoh node and step the service until it answers
    (or ``timeout_s`` passes, None)."""
    import time

    node.publish(key, msg)
    t0 = time.monotonic()
    while (a := svc.step()) is None and time.monotonic() - t0 < timeout_s:
        time.sleep(0.005)
    return a
