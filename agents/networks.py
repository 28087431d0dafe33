"""AION-g and AION-e networks (docs/reference.md section 3).

Goal reaching: f_rgb -> 128, f_semantic 9 (raw), f_bbox MLP 6->64->64,
f_dist Conv1d(1->16, k5) -> Conv1d(16->32, k3) -> global average pool -> 32,
previous action embedding 32; concatenated (265) -> LSTMCell(512) -> actor (6)
and critic (1). Exploration: f_rgb 128, f_ROI MLP 4->32->32, f_dist 32,
previous action 32 -> LSTMCell(512) -> actor (5), critic.

f_rgb is a small CNN trained with the policy by default; ``rgb_encoder`` can
name a frozen TorchScript encoder file instead (the seam for DINOv2-small,
384-d, projected to 128). Any input can be switched off for ablations; the
concatenation then shrinks. ``memory`` (not in the paper) adds f_map, the
egocentric map of agents.memory, through a small CNN -> 64.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .memory import LAYERS, MAP_CELLS

N_SECTORS = 30
ARCHS = ("aion", "basemodel", "sceneprior", "mjo", "ssnet")


@dataclass(frozen=True)
class NetConfig:
    kind: str = "g"
    """g: goal reaching (6 actions); e: exploration (5 actions)."""
    arch: str = "aion"
    """aion, or a Table 2 baseline (agents.baselines.ARCHS: basemodel, sceneprior, mjo, ssnet; goal reaching only)."""
    rgb: bool = True
    semantic: bool = True
    bbox: bool = True
    dist: bool = True
    roi: bool = True
    prev_action: bool = True
    rgb_encoder: str = "cnn"
    """cnn (trained with the policy) or a path to a frozen TorchScript image encoder."""
    rgb_norm: bool = False
    """LayerNorm on the CNN's 128-d output instead of a ReLU, so f_rgb keeps the scale of a normalised
    embedding (as DINOv2's is). Without it AION-e's CNN features grew to |x| ~ 26 and drowned f_ROI and
    f_dist (gate-input spread 4.3 against 0.006, scripts/policy_inputs.py). False: checkpoints made before it."""
    dist_bearing: bool = False
    """Not the reference: the f_dist encoder flattens its 32 x 30 conv features and projects them to 32
    instead of averaging over the sectors. The average is blind to where an obstacle is (left, ahead,
    right), which an explorer must know to turn away from it. False: the reference encoder."""
    memory: bool = False
    """Not in the paper: f_map (agents.memory), an egocentric map of what the drone has seen, built from depth
    and odometry, enters through MapEncoder (exploration only). False: the paper's inputs."""
    hidden: int = 512

    def __post_init__(self) -> None:
        if self.kind not in ("g", "e"):
            raise ValueError(f"kind {self.kind!r} unknown; valid: ['e', 'g']")
        if self.arch not in ARCHS:
            raise ValueError(f"arch {self.arch!r} unknown; valid: {list(ARCHS)}")
        if self.arch != "aion" and self.kind != "g":
            raise ValueError(f"arch {self.arch!r} is a goal-reaching baseline: kind must be 'g', not {self.kind!r}")
        if self.memory and (self.kind != "e" or self.arch != "aion"):
            raise ValueError(f"memory (f_map) is an input of AION-e: kind must be 'e' and arch 'aion', not {self.kind!r}, {self.arch!r}")

    @property
    def n_actions(self) -> int:
        return 6 if self.kind == "g" else 5


class SmallCnn(nn.Module):
    """RGB (any size) -> 128, trained end to end; ``norm`` ends in a LayerNorm instead of a ReLU."""

    def __init__(self, out: int = 128, norm: bool = False) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(3, 16, 5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(16, 32, 5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.ReLU(),
            nn.AdaptiveAvgPool2d(2), nn.Flatten(), nn.Linear(256, out), nn.LayerNorm(out) if norm else nn.ReLU(),
        )

    def forward(self, rgb_u8: torch.Tensor) -> torch.Tensor:
        x = rgb_u8.permute(0, 3, 1, 2).float() / 255.0
        return self.net(x)


class FrozenEncoder(nn.Module):
    """A frozen TorchScript image encoder (e.g. DINOv2-small exported to a local file) + a trained projection."""

    def __init__(self, path: str, out: int = 128) -> None:
        super().__init__()
        self.encoder = torch.jit.load(path, map_location="cpu").eval()
        for p in self.encoder.parameters():
            p.requires_grad_(False)
        with torch.no_grad():
            dim = self.encoder(torch.zeros(1, 3, 64, 64)).shape[-1]
        self.proj = nn.Linear(dim, out)

    def forward(self, rgb_u8: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            feats = self.encoder(rgb_u8.permute(0, 3, 1, 2).float() / 255.0)
        return torch.relu(self.proj(feats))


class DistEncoder(nn.Module):
    """f_dist (N_SECTORS) -> 32: two 1-D convolutions, then the sector average (reference) or, with
    ``bearing``, a linear map of all sectors that keeps where each obstacle is."""

    def __init__(self, bearing: bool = False) -> None:
        super().__init__()
        self.c1 = nn.Conv1d(1, 16, 5, padding=2)
        self.c2 = nn.Conv1d(16, 32, 3, padding=1)
        self.proj = nn.Linear(32 * N_SECTORS, 32) if bearing else None

    def forward(self, f_dist: torch.Tensor) -> torch.Tensor:
        x = torch.relu(self.c2(torch.relu(self.c1(f_dist.unsqueeze(1)))))
        return x.mean(dim=2) if self.proj is None else torch.relu(self.proj(x.flatten(1)))


class MapEncoder(nn.Module):
    """f_map (layers x MAP_CELLS x MAP_CELLS, uint8 0/1) -> 64. Three strided convolutions, then a linear map of the 6 x 6
    cells that keeps where each thing lies around the drone (left, ahead, behind), which an average would lose."""

    def __init__(self, layers: int = len(LAYERS), cells: int = MAP_CELLS, out: int = 64) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(layers, 16, 5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=2, padding=1), nn.ReLU(), nn.Flatten(),
            nn.Linear(32 * ((cells + 7) // 8) ** 2, out), nn.ReLU(),
        )

    def forward(self, f_map: torch.Tensor) -> torch.Tensor:
        return self.net(f_map.float())


def mlp(i: int, h: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, h), nn.ReLU(), nn.Linear(h, o), nn.ReLU())


class PolicyNet(nn.Module):
    """What the trainer, evaluation and the policy service rely on: forward(obs, prev_action, state)
    -> (logits, value, state), an initial LSTM state and the config it was built from."""

    cfg: NetConfig
    input_size: int

    def initial_state(self, batch: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        z = torch.zeros(batch, self.cfg.hidden)
        return z, z.clone()


class AionNet(PolicyNet):
    def __init__(self, cfg: NetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.blocks: list[tuple[str, int]] = []
        """(name, width) of the LSTM input's feature blocks, in forward's order."""
        if cfg.rgb:
            self.rgb_enc: nn.Module = SmallCnn(norm=cfg.rgb_norm) if cfg.rgb_encoder == "cnn" else FrozenEncoder(cfg.rgb_encoder)
            self.blocks.append(("f_rgb", 128))
        if cfg.kind == "g" and cfg.semantic:
            self.blocks.append(("f_semantic", 9))
        if cfg.kind == "g" and cfg.bbox:
            self.bbox_enc = mlp(6, 64, 64)
            self.blocks.append(("f_bbox", 64))
        if cfg.kind == "e" and cfg.roi:
            self.roi_enc = mlp(4, 32, 32)
            self.blocks.append(("f_ROI", 32))
        if cfg.dist:
            self.dist_enc = DistEncoder(cfg.dist_bearing)
            self.blocks.append(("f_dist", 32))
        if cfg.memory:
            self.map_enc = MapEncoder()
            self.blocks.append(("f_map", 64))
        if cfg.prev_action:
            self.act_emb = nn.Embedding(cfg.n_actions + 1, 32)  # index n_actions = "no action yet"
            self.blocks.append(("prev_action", 32))
        size = sum(w for _, w in self.blocks)
        if size == 0:
            raise ValueError("every input is switched off")
        self.input_size = size
        self.lstm = nn.LSTMCell(size, cfg.hidden)
        self.actor = nn.Linear(cfg.hidden, cfg.n_actions)
        self.critic = nn.Linear(cfg.hidden, 1)

    def forward(
        self, obs: dict[str, torch.Tensor], prev_action: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        cfg = self.cfg
        parts = []
        if cfg.rgb:
            parts.append(self.rgb_enc(obs["rgb"]))
        if cfg.kind == "g" and cfg.semantic:
            parts.append(obs["f_semantic"])
        if cfg.kind == "g" and cfg.bbox:
            parts.append(self.bbox_enc(obs["f_bbox"]))
        if cfg.kind == "e" and cfg.roi:
            parts.append(self.roi_enc(obs["f_roi"]))
        if cfg.dist:
            parts.append(self.dist_enc(obs["f_dist"]))
        if cfg.memory:
            parts.append(self.map_enc(obs["f_map"]))
        if cfg.prev_action:
            parts.append(self.act_emb(prev_action))
        h, c = self.lstm(torch.cat(parts, dim=1), state)
        return self.actor(h), self.critic(h).squeeze(1), (h, c)


def obs_keys(cfg: NetConfig) -> tuple[str, ...]:
    """Observation entries the network reads (what a policy must be given)."""
    if cfg.arch != "aion":
        return ("rgb", "f_bbox", "f_objects", "target_embedding") if cfg.arch in ("basemodel", "sceneprior") else ("f_bbox", "f_objects", "target_embedding")
    g = cfg.kind == "g"
    used = {"rgb": cfg.rgb, "f_semantic": g and cfg.semantic, "f_bbox": g and cfg.bbox, "f_roi": not g and cfg.roi, "f_dist": cfg.dist, "f_map": cfg.memory}
    return tuple(k for k, on in used.items() if on)


def obs_to_tensors(obs: dict, keys: tuple[str, ...] = ("rgb", "f_semantic", "f_bbox", "f_roi", "f_dist")) -> dict[str, torch.Tensor]:
    """One observation dict (numpy) -> a batch of one."""
    out = {}
    for k in keys:
        if k in obs:
            t = torch.from_numpy(obs[k].copy() if not obs[k].flags.writeable else obs[k])
            out[k] = t.unsqueeze(0)
    return out
