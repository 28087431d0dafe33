"""The paper's Table 2 ObjectNav baselines, each given the 3D action space and f_bbox.

All four take the same observation dict as AION-g (plus ``f_objects``, the
per-class detector states, and ``target_embedding``) and the same
``forward(obs, prev_action, state) -> (logits, value, state)``, so the A3C
trainer, evaluation and the policy service treat them like AION-g.

Substitutions, stated once (they also head the Table 2 notes):
- Word embeddings: 384-d MiniLM class-name embeddings (the project's text
  table) instead of 300-d GloVe: no GloVe table ships in a package here.
- Image backbone: SAVN feeds frozen ImageNet ResNet-18 features (512x7x7).
  No pretrained weights can be downloaded, so a small CNN trained with the
  policy makes a 128x7x7 map from the 64x64 thumbnail; everything after it
  keeps the published sizes.
- Scene Prior's node input uses ResNet-18's 1000 ImageNet class scores; here
  the detector's per-class visible area (65 catalog classes) stands in.
- Previous action: SAVN embeds the previous action probabilities; here the
  previous action one-hot (the interface every policy of the project shares).

The object-relation graph (Scene Prior, MJO) is built from the catalog: an
edge joins a target and each of its parents (PARENT_PRIORS), and any two
classes that the generator places in the same room type (ROOM_TARGETS,
ROOM_FURNITURE, ROOM_PROPS); self loops are added and the adjacency is
normalised symmetrically, D^-1/2 (A + I) D^-1/2, as in Kipf and Welling.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from sim import catalog

from .networks import NetConfig, PolicyNet, mlp
from .perception import N_OBJECTS
from .text import EMBED_DIM, TextEncoder

ARCHS = ("basemodel", "sceneprior", "mjo", "ssnet")
LABELS = {"basemodel": "BaseModel", "sceneprior": "Scene Prior", "mjo": "MJO", "ssnet": "SSNet"}


@functools.lru_cache(maxsize=1)
def relation_graph() -> np.ndarray:
    """Normalised catalog adjacency over the 65 classes (row/column order = catalog.CLASS_NAMES)."""
    idx = catalog.CLASS_INDEX
    a = np.zeros((N_OBJECTS, N_OBJECTS), np.float32)
    for target, parents in catalog.PARENT_PRIORS.items():
        for p in parents:
            if p in idx:
                a[idx[target], idx[p]] = a[idx[p], idx[target]] = 1.0
    for room in catalog.ROOM_TYPES:
        names = {*catalog.ROOM_TARGETS[room], *(f[0] for f in catalog.ROOM_FURNITURE[room]), *catalog.ROOM_PROPS[room]}
        ids = [idx[n] for n in names if n in idx]
        for i in ids:
            a[i, ids] = 1.0
    a = np.maximum(a, np.eye(N_OBJECTS, dtype=np.float32))
    d = 1.0 / np.sqrt(a.sum(axis=1))
    return (a * d[:, None] * d[None, :]).astype(np.float32)


@functools.lru_cache(maxsize=1)
def class_embeddings() -> np.ndarray:
    """(65, 384) unit-norm class-name embeddings in catalog order."""
    return TextEncoder().matrix(list(catalog.CLASS_NAMES)).astype(np.float32)


class _Baseline(PolicyNet):
    """Shared tail: LSTMCell(512) actor-critic; previous action one-hot (with a 'none yet' slot)."""

    words: torch.Tensor

    def __init__(self, cfg: NetConfig, input_size: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.input_size = input_size
        self.register_buffer("words", torch.from_numpy(class_embeddings()))
        self.lstm = nn.LSTMCell(input_size, cfg.hidden)
        self.actor = nn.Linear(cfg.hidden, cfg.n_actions)
        self.critic = nn.Linear(cfg.hidden, 1)

    def prev_onehot(self, prev_action: torch.Tensor) -> torch.Tensor:
        return F.one_hot(prev_action, self.cfg.n_actions + 1).float()

    def features(self, obs: dict[str, torch.Tensor], prev_action: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def forward(self, obs: dict[str, torch.Tensor], prev_action: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor]):  # noqa: ANN201
        h, c = self.lstm(self.features(obs, prev_action), state)
        return self.actor(h), self.critic(h).squeeze(1), (h, c)

    def target_similarity(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, 65) cosine similarity of each class name to the target name."""
        t = F.normalize(obs["target_embedding"], dim=1)
        return t @ self.words.T


class ImageMap(nn.Module):
    """64x64 RGB -> (B, 128, 7, 7): stands in for SAVN's frozen ResNet-18 map (see module notes)."""

    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(3, 32, 5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(64, 128, 3, stride=2, padding=1), nn.ReLU(),
            nn.AdaptiveAvgPool2d(7),
        )

    def forward(self, rgb_u8: torch.Tensor) -> torch.Tensor:
        return self.net(rgb_u8.permute(0, 3, 1, 2).float() / 255.0)


class BaseModel(_Baseline):
    """SAVN's BaseModel + f_bbox. Image map -> 1x1 conv 64; target word -> 64 and previous action -> 10,
    both tiled over 7x7; pointwise conv 138 -> 64; flatten 3136; f_bbox MLP 6->64->64; LSTMCell(3200, 512)."""

    def __init__(self, cfg: NetConfig, extra: int = 0) -> None:
        super().__init__(cfg, 7 * 7 * 64 + 64 + extra)
        self.image = ImageMap()
        self.conv1 = nn.Conv2d(128, 64, 1)
        self.embed_word = nn.Linear(EMBED_DIM, 64)
        self.embed_action = nn.Linear(cfg.n_actions + 1, 10)
        self.pointwise = nn.Conv2d(64 + 64 + 10, 64, 1)
        self.bbox_enc = mlp(6, 64, 64)

    def features(self, obs: dict[str, torch.Tensor], prev_action: torch.Tensor) -> torch.Tensor:
        img = F.relu(self.conv1(self.image(obs["rgb"])))
        b = img.shape[0]
        word = F.relu(self.embed_word(obs["target_embedding"])).view(b, 64, 1, 1).expand(b, 64, 7, 7)
        act = F.relu(self.embed_action(self.prev_onehot(prev_action))).view(b, 10, 1, 1).expand(b, 10, 7, 7)
        x = F.relu(self.pointwise(torch.cat([img, word, act], dim=1))).flatten(1)
        return torch.cat([x, self.bbox_enc(obs["f_bbox"])], dim=1)


class ScenePrior(BaseModel):
    """Yang et al.'s Scene Prior (SAVN's GCN model) + f_bbox: BaseModel plus a 3-layer GCN over the
    catalog graph. Node input: per-class visible area (65 -> 512, for ResNet's class scores) beside each
    node's word embedding (384 -> 512); W0 1024->1024, W1 1024->1024, W2 1024->1 (ReLU, A-propagated);
    the 65 node outputs -> 512, appended to the LSTM input (3200 + 512)."""

    adj: torch.Tensor

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__(cfg, extra=512)
        self.register_buffer("adj", torch.from_numpy(relation_graph()))
        self.get_class_embed = nn.Linear(N_OBJECTS, 512)
        self.get_word_embed = nn.Linear(EMBED_DIM, 512)
        self.w0 = nn.Linear(1024, 1024, bias=False)
        self.w1 = nn.Linear(1024, 1024, bias=False)
        self.w2 = nn.Linear(1024, 1, bias=False)
        self.final_mapping = nn.Linear(N_OBJECTS, 512)

    def gcn(self, f_objects: torch.Tensor) -> torch.Tensor:
        b = f_objects.shape[0]
        cls = self.get_class_embed(f_objects[:, :, 3] * f_objects[:, :, 0])  # (B, 512)
        word = self.get_word_embed(self.words)  # (N, 512)
        x = torch.cat([cls[:, None, :].expand(b, N_OBJECTS, 512), word[None].expand(b, N_OBJECTS, 512)], dim=2)
        x = F.relu(self.w0(self.adj @ x))
        x = F.relu(self.w1(self.adj @ x))
        x = F.relu(self.w2(self.adj @ x)).squeeze(2)  # (B, N)
        return self.final_mapping(x)

    def features(self, obs: dict[str, torch.Tensor], prev_action: torch.Tensor) -> torch.Tensor:
        return torch.cat([super().features(obs, prev_action), self.gcn(obs["f_objects"])], dim=1)


def object_states(obs: dict[str, torch.Tensor], sim: torch.Tensor) -> torch.Tensor:
    """(B, N, 5): [detected, cx, cy, area, similarity to the target] per class."""
    return torch.cat([obs["f_objects"], sim.unsqueeze(2)], dim=2)


class Mjo(_Baseline):
    """MJO (MJOLNIR-o) + f_bbox, no image backbone. Node input: the word embedding (384 -> 64) beside the
    node's detection state (5: detected, box centre, area, similarity to the target); two GCN layers over
    the catalog graph (69 -> 256 -> 1), the 65 node outputs -> 512; with the flattened detection states
    (325 -> 128), the target word (384 -> 64), the previous action (-> 10) and f_bbox (6->64->64):
    LSTMCell(778, 512). Trained with the parent reward, as every goal policy here is."""

    adj: torch.Tensor

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__(cfg, 512 + 128 + 64 + 10 + 64)
        self.register_buffer("adj", torch.from_numpy(relation_graph()))
        self.node_word = nn.Linear(EMBED_DIM, 64)
        self.g0 = nn.Linear(64 + 5, 256)
        self.g1 = nn.Linear(256, 1)
        self.graph_out = nn.Linear(N_OBJECTS, 512)
        self.context = nn.Linear(N_OBJECTS * 5, 128)
        self.embed_word = nn.Linear(EMBED_DIM, 64)
        self.embed_action = nn.Linear(cfg.n_actions + 1, 10)
        self.bbox_enc = mlp(6, 64, 64)

    def features(self, obs: dict[str, torch.Tensor], prev_action: torch.Tensor) -> torch.Tensor:
        s = object_states(obs, self.target_similarity(obs))
        b = s.shape[0]
        x = torch.cat([self.node_word(self.words)[None].expand(b, N_OBJECTS, 64), s], dim=2)
        x = F.relu(self.g0(self.adj @ x))
        x = F.relu(self.g1(self.adj @ x)).squeeze(2)
        return torch.cat([
            F.relu(self.graph_out(x)), F.relu(self.context(s.flatten(1))), F.relu(self.embed_word(obs["target_embedding"])),
            F.relu(self.embed_action(self.prev_onehot(prev_action))), self.bbox_enc(obs["f_bbox"]),
        ], dim=1)


class SsNet(_Baseline):
    """SSNet + f_bbox: one token per object class (detection state 4 + word 384 -> 64), two self-attention
    layers (4 heads, d 64) whose logits are biased by each key's semantic similarity to the target, pooled
    with softmax(similarity / 0.1) weights -> 64; with the target word (-> 64), previous action (-> 10)
    and f_bbox (6->64->64): LSTMCell(202, 512). Zero-shot: the classes in ``hidden_objects`` (the split's
    unseen ones, set by the trainer) are masked out of the token set in training. The image branch of the
    original is left out (object tokens carry the semantic signal here; budget on 2 CPU cores)."""

    SIM_TEMPERATURE = 0.1
    HEADS = 4
    hidden_mask: torch.Tensor

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__(cfg, 64 + 64 + 10 + 64)
        self.token = nn.Linear(4 + EMBED_DIM, 64)
        self.attn = nn.ModuleList([nn.MultiheadAttention(64, self.HEADS, batch_first=True) for _ in range(2)])
        self.sim_bias = nn.Parameter(torch.tensor(1.0))
        self.embed_word = nn.Linear(EMBED_DIM, 64)
        self.embed_action = nn.Linear(cfg.n_actions + 1, 10)
        self.bbox_enc = mlp(6, 64, 64)
        self.register_buffer("hidden_mask", torch.zeros(N_OBJECTS, dtype=torch.bool), persistent=False)  # training-time only

    def hide_objects(self, names: list[str] | tuple[str, ...]) -> None:
        """Remove classes from the object list (zero-shot training); an empty list restores all."""
        self.hidden_mask.zero_()
        for n in names:
            self.hidden_mask[catalog.CLASS_INDEX[n]] = True

    def features(self, obs: dict[str, torch.Tensor], prev_action: torch.Tensor) -> torch.Tensor:
        sim = self.target_similarity(obs)  # (B, N)
        b = sim.shape[0]
        x = F.relu(self.token(torch.cat([obs["f_objects"], self.words[None].expand(b, N_OBJECTS, -1)], dim=2)))
        hidden = self.hidden_mask[None].expand(b, N_OBJECTS)
        bias = (self.sim_bias * sim)[:, None, :].expand(b, N_OBJECTS, N_OBJECTS)
        bias = bias.masked_fill(hidden[:, None, :], float("-inf"))
        mask = bias.repeat_interleave(self.HEADS, dim=0)
        for layer in self.attn:
            x = x + layer(x, x, x, attn_mask=mask, need_weights=False)[0]
        w = torch.softmax((sim / self.SIM_TEMPERATURE).masked_fill(hidden, float("-inf")), dim=1)
        pooled = (w.unsqueeze(2) * x).sum(dim=1)
        return torch.cat([
            pooled, F.relu(self.embed_word(obs["target_embedding"])), F.relu(self.embed_action(self.prev_onehot(prev_action))),
            self.bbox_enc(obs["f_bbox"]),
        ], dim=1)


BUILDERS: dict[str, Callable[[NetConfig], PolicyNet]] = {"basemodel": BaseModel, "sceneprior": ScenePrior, "mjo": Mjo, "ssnet": SsNet}
