"""A small open-vocabulary detector trained on rendered frames, and the perception backend built on it.

Architecture (pure torch, 0.86 M parameters, ~0.1 GMAC per 128x128 frame): four stride-2 conv stages
(24-48-96-128 channels) with the 8x8 stage upsampled into the 16x16 one; on that stride-8 map, CenterNet
heads (a class-agnostic centre heatmap, sub-cell offset, log box size) and two embedding heads in the
384-d MiniLM text space (agents.text): ``embed`` at each box centre, whose cosine with a class name's text
embedding scores that class, as CLIP scores a crop; ``sem`` per cell, pooled to the 3x3 patches of
f_semantic. Because classes enter only as text embeddings, any name can be queried, seen in training or
not. Trained by agents.train_perception on every catalog class but a split's unseen targets, which stay
unlabelled (background), as in open-vocabulary detection's base/novel protocol.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from sim import catalog

from .files import atomic_write
from .text import EMBED_DIM, TextEncoder

STRIDE = 8
LOGIT_SCALE = 16.0
"""Cosine -> logit temperature of the class scores."""
TOP_K = 20
"""Box candidates kept per frame (peaks of the centre heatmap)."""
MIN_HEAT = 0.05


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def _head(cin: int, mid: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, mid, 3, 1, 1), nn.ReLU(inplace=True), nn.Conv2d(mid, cout, 1))


class OpenVocabNet(nn.Module):
    """RGB (N x 3 x H x W, 0-1) -> heat logits (N x 1 x H/8 x W/8), box (N x 4: dx, dy, log w, log h in cells),
    embed and sem (N x 384 x H/8 x W/8, unnormalised)."""

    def __init__(self, width: int = 96) -> None:
        super().__init__()
        self.stem = nn.Sequential(_conv(3, 24, 2), _conv(24, 48, 2), _conv(48, 48), _conv(48, width, 2), _conv(width, width))
        self.down = nn.Sequential(_conv(width, 128, 2), _conv(128, 128))
        self.lateral = nn.Conv2d(128, width, 1)
        add_heads(self, width)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        f = self.stem(x)
        f = f + F.interpolate(self.lateral(self.down(f)), size=f.shape[-2:], mode="nearest")
        return heads(self, f)


def add_heads(net: nn.Module, width: int) -> None:
    """The detection and embedding heads on a stride-8 feature map of ``width`` channels, shared by every
    backbone (OpenVocabNet's CNN, agents.pretrained.Dinov2Net), so decoding and scoring are one code path."""
    net.heat = _head(width, 64, 1)
    net.box = _head(width, 64, 4)
    net.embed = _head(width, 128, EMBED_DIM)
    net.sem = _head(width, 128, EMBED_DIM)
    last = net.heat[-1]
    assert isinstance(last, nn.Conv2d) and last.bias is not None
    nn.init.constant_(last.bias, -2.19)  # CenterNet's prior: ~10 % of cells start positive


def heads(net: nn.Module, f: torch.Tensor) -> dict[str, torch.Tensor]:
    return {k: getattr(net, k)(f) for k in ("heat", "box", "embed", "sem")}


def patch_vectors(sem: torch.Tensor) -> torch.Tensor:
    """N x 384 x h x w -> N x 9 x 384, unit length: the 3x3 patches, row-major from the top left."""
    p = F.adaptive_avg_pool2d(sem, 3).flatten(2).transpose(1, 2)
    return F.normalize(p, dim=-1)


@dataclass
class DetectorMeta:
    """What a checkpoint was trained on and how it decides; stored beside the weights."""

    split: str
    train_classes: list[str]
    threshold: float = 0.3
    """Score above which a box counts as a detection; chosen on validation frames (agents.train_perception)."""
    width: int = 96
    backbone: str = ""
    """'' for OpenVocabNet's own CNN; 'dinov2' for heads on a frozen DINOv2 (agents.pretrained), whose weights stay in their folder."""
    steps: int = 0
    frames: dict[str, int] = field(default_factory=dict)
    provenance: dict[str, str] = field(default_factory=dict)


def save_detector(path: Path, net: nn.Module, meta: DetectorMeta) -> Path:
    state = {"weights": net.state_dict(), "meta": json.dumps(asdict(meta)), "steps": meta.steps}  # steps: as agents.provenance reads it
    return atomic_write(path, lambda p: torch.save(state, p))


def read_detector(path: Path | str) -> tuple[dict[str, torch.Tensor], DetectorMeta]:
    """A detector file's trainable weights and metadata (weights_only)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"detector weights {path}: no such file (make train-perception writes checkpoints/perception/)")
    state = torch.load(path, map_location="cpu", weights_only=True)
    return state["weights"], DetectorMeta(**json.loads(state["meta"]))


def load_detector(path: Path | str) -> tuple[OpenVocabNet, DetectorMeta]:
    weights, meta = read_detector(path)
    if meta.backbone:
        raise ValueError(f"detector {path}: heads for a {meta.backbone} backbone; load it with --backend {meta.backbone} --weights <its folder>")
    net = OpenVocabNet(meta.width)
    net.load_state_dict(weights)
    return net.eval(), meta


def detector_path(split: str) -> Path:
    from .paths import CHECKPOINTS

    return CHECKPOINTS / "perception" / f"detector-{split.replace('/', '-')}.pt"


def sha256_short(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:12]


class Detections:
    """One frame's box candidates: boxes (K x 4 px), heat (K), class probabilities over a vocabulary (K x V)."""

    def __init__(self, boxes: np.ndarray, heat: np.ndarray, probs: np.ndarray, vocab: list[str]) -> None:
        self.boxes, self.heat, self.probs, self.vocab = boxes, heat, probs, vocab

    def scores(self, name: str) -> np.ndarray:
        return self.heat * self.probs[:, self.vocab.index(name)]


def decode(out: dict[str, torch.Tensor], vocab_emb: torch.Tensor, image_hw: tuple[int, int], top_k: int = TOP_K) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per frame: the heatmap's local maxima (3x3), their boxes in pixels, heat and class probabilities."""
    heat = torch.sigmoid(out["heat"])
    peaks = heat * (F.max_pool2d(heat, 3, 1, 1) == heat)
    n, _, gh, gw = heat.shape
    h, w = image_hw
    res = []
    for i in range(n):
        v, idx = peaks[i, 0].flatten().topk(min(top_k, gh * gw))
        keep = v >= MIN_HEAT
        v, idx = v[keep], idx[keep]
        gy, gx = idx // gw, idx % gw
        b = out["box"][i][:, gy, gx]
        cx = (gx + torch.sigmoid(b[0])) * STRIDE
        cy = (gy + torch.sigmoid(b[1])) * STRIDE
        bw, bh = torch.exp(b[2].clamp(-4, 4)) * STRIDE, torch.exp(b[3].clamp(-4, 4)) * STRIDE
        boxes = torch.stack([(cx - bw / 2).clamp(0, w), (cy - bh / 2).clamp(0, h), (cx + bw / 2).clamp(0, w), (cy + bh / 2).clamp(0, h)], 1)
        e = F.normalize(out["embed"][i][:, gy, gx].T, dim=-1)
        probs = torch.softmax(LOGIT_SCALE * e @ vocab_emb.T, dim=-1)
        res.append((boxes.numpy(), v.numpy(), probs.numpy()))
    return res


def to_tensor(rgb: np.ndarray) -> torch.Tensor:
    """H x W x 3 uint8 (or N x H x W x 3) -> N x 3 x H x W float in [0, 1]."""
    t = torch.from_numpy(np.ascontiguousarray(rgb))
    if t.dim() == 3:
        t = t[None]
    return t.permute(0, 3, 1, 2).float().div_(255.0)


class LearnedPerception:
    """agents.perception backend on pixels alone: boxes and patch similarities from OpenVocabNet.

    The vocabulary a box is classified over is every catalog class name plus the queried target, so a
    target outside the catalog still competes with the objects a house holds. ``semantic`` is ignored.
    """

    def __init__(self, weights: Path | str | None = None, split: str = "18/4", encoder: TextEncoder | None = None,
                 threshold: float | None = None, model: tuple[nn.Module, DetectorMeta] | None = None) -> None:
        """``model``: a detector already built (another backbone's, agents.pretrained) instead of a file to load."""
        self.net, self.meta = model if model is not None else load_detector(weights if weights is not None else detector_path(split))
        self.threshold = self.meta.threshold if threshold is None else threshold
        self.encoder = encoder or TextEncoder()
        self.vocab = list(catalog.CLASS_NAMES)
        self._vocab_emb = torch.from_numpy(self.encoder.matrix(self.vocab))
        self._frame: np.ndarray | None = None
        self._cache: tuple[Detections, torch.Tensor] | None = None

    def reset(self, seed: int | None, target: str = "") -> None:
        self._frame, self._cache = None, None

    def _vocab_for(self, target: str) -> tuple[list[str], torch.Tensor]:
        if target in self.vocab:
            return self.vocab, self._vocab_emb
        return [*self.vocab, target], torch.cat([self._vocab_emb, torch.from_numpy(self.encoder(target))[None]])

    def infer(self, rgb: np.ndarray, target: str = "") -> tuple[Detections, torch.Tensor]:
        """One forward per frame, shared by the three queries the feature extractor makes of it (the frame is
        held, so its identity cannot pass to a later one)."""
        if self._cache is not None and self._frame is rgb and (not target or target in self._cache[0].vocab):
            return self._cache
        vocab, emb = self._vocab_for(target) if target else (self.vocab, self._vocab_emb)
        with torch.inference_mode():
            out = self.net(to_tensor(rgb))
            boxes, heat, probs = decode(out, emb, rgb.shape[:2])[0]
            patches = patch_vectors(out["sem"])[0]
        self._frame, self._cache = rgb, (Detections(boxes, heat, probs, vocab), patches)
        return self._cache

    def detect_target(self, rgb: np.ndarray, semantic: np.ndarray | None, target: str) -> np.ndarray | None:
        det, _ = self.infer(rgb, target)
        if not len(det.heat):
            return None
        s = det.scores(target)
        j = int(s.argmax())
        return det.boxes[j].astype(np.float64) if s[j] >= self.threshold and det.boxes[j, 2] > det.boxes[j, 0] and det.boxes[j, 3] > det.boxes[j, 1] else None

    def patch_similarity(self, rgb: np.ndarray, semantic: np.ndarray | None, target_embedding: np.ndarray) -> np.ndarray:
        _, patches = self.infer(rgb)
        t = torch.from_numpy(target_embedding / max(float(np.linalg.norm(target_embedding)), 1e-8))
        return (patches @ t).numpy().astype(np.float32)

    def detect_objects(self, rgb: np.ndarray, semantic: np.ndarray | None) -> np.ndarray:
        det, _ = self.infer(rgb)
        h, w = rgb.shape[:2]
        out = np.zeros((len(catalog.CLASS_NAMES), 4), np.float32)
        if not len(det.heat):
            return out
        scores = det.heat[:, None] * det.probs[:, : len(catalog.CLASS_NAMES)]
        best = scores.argmax(0)
        for c in np.flatnonzero(scores.max(0) >= self.threshold):
            x0, y0, x1, y1 = det.boxes[best[c]]
            out[c] = (1.0, (x0 + x1) / (2 * w), (y0 + y1) / (2 * h), (x1 - x0) * (y1 - y0) / (h * w))
        return out
