"""A trained AION-g or AION-e network as a policy: features in, action out.

Checkpoints come from agents.train and are loaded with weights_only=True.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .networks import AionNet, NetConfig, obs_to_tensors


class AionPolicy:
    def __init__(self, checkpoint: str | Path, greedy: bool = True, seed: int = 0) -> None:
        path = Path(checkpoint)
        if not path.exists():
            raise ValueError(f"checkpoint {str(path)!r} not found; train one with `make train-g` / `make train-e`")
        data = torch.load(path, map_location="cpu", weights_only=True)
        self.net = AionNet(NetConfig(**data["net"]))
        self.net.load_state_dict(data["model"])
        self.net.eval()
        self.name = f"aion-{self.net.cfg.kind}"
        self.steps_trained = int(data.get("steps", 0))
        self.greedy = greedy
        self.gen = torch.Generator().manual_seed(seed)
        self.reset()

    def reset(self) -> None:
        self.state = self.net.initial_state()
        self.prev = torch.tensor([self.net.cfg.n_actions])

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray]) -> int:
        if self.net.cfg.rgb and "rgb" not in obs:
            raise ValueError("this policy needs the 64x64 RGB thumbnail in the features (perception --rgb-size 64)")
        logits, _, self.state = self.net(obs_to_tensors(obs), self.prev, self.state)
        if self.greedy:
            a = int(torch.argmax(logits, dim=1).item())
        else:
            a = int(torch.distributions.Categorical(logits=logits).sample().item())
        self.prev = torch.tensor([a])
        return a
