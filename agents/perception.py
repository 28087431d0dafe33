"""Perception backends and the feature extractor shared by training,
evaluation and the perception service.

A backend turns one frame into the target's box and the 3x3 patch
similarities. The default :class:`SimPerception` needs no downloads: boxes
come from the simulator's masks through a seeded detector-error model, and
patch similarities from sentence embeddings of the classes each patch shows.

``learned`` (agents.detector.LearnedPerception) sees pixels alone: a small
open-vocabulary detector trained on rendered frames (agents.train_perception).
Any backend has the methods of :class:`PerceptionBackend` and is registered in
:data:`BACKENDS`; the target only ever enters as its name or text embedding, so
unseen classes stay unseen. ``semantic`` (the class map from the simulator's
masks) is None wherever frames carry no ground truth.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np
from scipy import ndimage

from sim import catalog

from .features import DepthGeometry, bbox_feature, bbox_from_mask, f_dist, f_roi, target_range_m
from .text import STRUCTURE_NAME, TextEncoder

PATCH_GRID = 3
N_OBJECTS = len(catalog.CLASS_NAMES)
"""Rows of the per-class object states (the baselines' detector output), in catalog order."""


@dataclass(frozen=True)
class DetectorNoise:
    """Detector-error model; rates are per frame. Dim light multiplies the miss rate."""

    miss_rate: float = 0.05
    box_jitter: float = 0.05
    """Std of box-edge noise as a fraction of the box size."""
    false_positive_rate: float = 0.01
    dim_miss_factor: float = 3.0
    dim_brightness: float = 60.0
    """Mean RGB level under which a frame counts as dim."""

    def __post_init__(self) -> None:
        for name in ("miss_rate", "false_positive_rate"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"DetectorNoise.{name}={v} outside [0, 1]")
        if self.box_jitter < 0:
            raise ValueError(f"DetectorNoise.box_jitter={self.box_jitter} must be >= 0")

    @classmethod
    def exact(cls) -> DetectorNoise:
        """Ground-truth boxes, as the reference uses in simulation."""
        return cls(0.0, 0.0, 0.0, 1.0)


@functools.lru_cache(maxsize=8)
def _patch_base(shape: tuple[int, int], n_cls: int) -> np.ndarray:
    """Per pixel: its 3x3 patch index times the class count (the bincount offset)."""
    h, w = shape
    ys = np.minimum(np.arange(h) * PATCH_GRID // h, PATCH_GRID - 1)
    xs = np.minimum(np.arange(w) * PATCH_GRID // w, PATCH_GRID - 1)
    return ((ys[:, None] * PATCH_GRID + xs[None, :]) * n_cls).ravel()


class PerceptionBackend(Protocol):
    def reset(self, seed: int | None, target: str = "") -> None:
        """A new episode: its noise seed and the class it looks for."""

    def detect_target(self, rgb: np.ndarray, semantic: np.ndarray | None, target: str) -> np.ndarray | None:
        """Pixel box (x0, y0, x1, y1) of the target or None."""

    def patch_similarity(self, rgb: np.ndarray, semantic: np.ndarray | None, target_embedding: np.ndarray) -> np.ndarray:
        """3x3 cosine similarities, row-major from the top-left patch."""

    def detect_objects(self, rgb: np.ndarray, semantic: np.ndarray | None) -> np.ndarray:
        """Per catalog class (N_OBJECTS rows): [detected, box cx, box cy, area ratio], image-normalised."""


def needs_masks(semantic: np.ndarray | None) -> np.ndarray:
    if semantic is None:
        raise ValueError("the sim perception backend reads the simulator's instance masks and this frame has none; "
                         "use --backend learned for frames without ground truth")
    return semantic


class SimPerception:
    """Ground-truth masks + detector noise; class-name embeddings for patches."""

    def __init__(self, noise: DetectorNoise | None = None, encoder: TextEncoder | None = None, seed: int | None = 0) -> None:
        self.noise = noise or DetectorNoise()
        self.encoder = encoder or TextEncoder()
        names = [*catalog.CLASS_NAMES, STRUCTURE_NAME]
        emb = self.encoder.matrix(names)
        self._class_emb = emb  # row -1 (last) = structure
        self.rng = np.random.default_rng(seed)
        self.objects_rng = np.random.default_rng(seed)

    def reset(self, seed: int | None, target: str = "") -> None:
        self.rng = np.random.default_rng(seed)
        # its own stream, so object states never shift the target detector's noise
        self.objects_rng = np.random.default_rng(None if seed is None else [seed, 1])

    def _miss_rate(self, rgb: np.ndarray) -> float:
        n = self.noise
        return min(1.0, n.miss_rate * (n.dim_miss_factor if float(rgb.mean()) < n.dim_brightness else 1.0))

    def detect_objects(self, rgb: np.ndarray, semantic: np.ndarray | None) -> np.ndarray:
        semantic = needs_masks(semantic)
        h, w = semantic.shape
        out = np.zeros((N_OBJECTS, 4), np.float32)
        counts = np.bincount(semantic[semantic >= 0].ravel(), minlength=N_OBJECTS)
        # one C pass for every class's bounding box (labels are class index + 1)
        boxes = ndimage.find_objects(semantic + 1, max_label=N_OBJECTS)
        kept = self.objects_rng.random(N_OBJECTS) >= self._miss_rate(rgb)
        for c, sl in enumerate(boxes):
            if sl is None or not kept[c]:
                continue
            ys, xs = sl
            out[c] = (1.0, (xs.start + xs.stop) / (2 * w), (ys.start + ys.stop) / (2 * h), counts[c] / (h * w))
        return out

    def detect_target(self, rgb: np.ndarray, semantic: np.ndarray | None, target: str) -> np.ndarray | None:
        semantic = needs_masks(semantic)
        n = self.noise
        mask = semantic == catalog.CLASS_INDEX[target]
        h, w = semantic.shape
        miss = self._miss_rate(rgb)
        if mask.any():
            if self.rng.random() < miss:
                return None
            rows = np.flatnonzero(mask.any(axis=1))
            cols = np.flatnonzero(mask.any(axis=0))
            box = np.array([cols[0], rows[0], cols[-1] + 1, rows[-1] + 1], dtype=np.float64)
            if n.box_jitter > 0:
                bw, bh = box[2] - box[0], box[3] - box[1]
                box += self.rng.normal(0, n.box_jitter, 4) * np.array([bw, bh, bw, bh])
            box = np.clip(box, 0, [w, h, w, h])
            return box if box[2] > box[0] and box[3] > box[1] else None
        if self.rng.random() < n.false_positive_rate:
            # a confusion with another object in view, else a random blob
            others = np.unique(semantic[semantic >= 0])
            if len(others):
                m = semantic == others[self.rng.integers(len(others))]
                rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
                return np.array([cols[0], rows[0], cols[-1] + 1, rows[-1] + 1], dtype=np.float64)
            bw, bh = self.rng.uniform(0.05, 0.3) * w, self.rng.uniform(0.05, 0.3) * h
            x0, y0 = self.rng.uniform(0, w - bw), self.rng.uniform(0, h - bh)
            return np.array([x0, y0, x0 + bw, y0 + bh])
        return None

    def patch_similarity(self, rgb: np.ndarray, semantic: np.ndarray | None, target_embedding: np.ndarray) -> np.ndarray:
        semantic = needs_masks(semantic)
        n_cls = len(self._class_emb)
        codes = np.where(semantic >= 0, semantic, n_cls - 1)
        base = _patch_base(semantic.shape, n_cls)
        hist = np.bincount(base + codes.ravel(), minlength=PATCH_GRID * PATCH_GRID * n_cls)
        weights = hist.reshape(PATCH_GRID * PATCH_GRID, n_cls).astype(np.float32)
        vec = weights @ self._class_emb
        vec /= np.maximum(np.linalg.norm(vec, axis=1, keepdims=True), 1e-8)
        t = target_embedding / max(float(np.linalg.norm(target_embedding)), 1e-8)
        return (vec @ t).astype(np.float32)


def _learned(**kwargs: Any) -> PerceptionBackend:
    from .detector import LearnedPerception  # torch only where it is used

    return LearnedPerception(**kwargs)


def _owlvit(**kwargs: Any) -> PerceptionBackend:
    from .pretrained import OwlVitPerception  # transformers only where it is used

    return OwlVitPerception(**kwargs)


def _clip(**kwargs: Any) -> PerceptionBackend:
    from .pretrained import ClipPerception

    return ClipPerception(**kwargs)


def _dinov2(**kwargs: Any) -> PerceptionBackend:
    from .pretrained import dinov2_perception

    return dinov2_perception(**kwargs)


def _yolo(**kwargs: Any) -> PerceptionBackend:
    from .pretrained import YoloPerception

    return YoloPerception(**kwargs)


BACKENDS: dict[str, Callable[..., PerceptionBackend]] = {"sim": SimPerception, "learned": _learned, "owlvit": _owlvit, "clip": _clip,
                                                         "dinov2": _dinov2, "yolo": _yolo}
"""Perception backends by name: ``sim`` reads the simulator's masks; ``learned`` (our detector), ``owlvit``,
``clip``, ``dinov2`` (pretrained folders) and ``yolo`` (an ONNX export; agents.pretrained) read pixels alone."""
PIXEL_BACKENDS = ("learned", "owlvit", "clip", "dinov2", "yolo")
"""The backends that never read ground truth; all but ``learned`` need --weights."""


def make_backend(name: str, **kwargs: Any) -> PerceptionBackend:
    if name not in BACKENDS:
        raise ValueError(f"perception backend {name!r} unknown; valid: {sorted(BACKENDS)}")
    return BACKENDS[name](**kwargs)


class FeatureExtractor:
    """One frame in, the AION feature dict out; keeps the per-episode detection count."""

    def __init__(self, geometry: DepthGeometry, backend: PerceptionBackend | None = None, encoder: TextEncoder | None = None, rgb_size: int = 64,
                 objects: bool = False) -> None:
        self.geo = geometry
        self.objects = objects
        """Also output f_objects, the per-class states the object-graph baselines read."""
        self.encoder = encoder or TextEncoder()
        self.backend = backend or SimPerception(encoder=self.encoder)
        self.rgb_size = rgb_size
        self.detection_count = 0
        self._target = ""
        self._target_emb = np.zeros(0, dtype=np.float32)

    def reset(self, target: str, seed: int | None) -> None:
        self.detection_count = 0
        self._target = target
        self._target_emb = self.encoder(target)
        self.backend.reset(seed, target)

    @property
    def target_embedding(self) -> np.ndarray:
        return self._target_emb

    def __call__(self, rgb: np.ndarray, depth_m: np.ndarray, semantic: np.ndarray | None, altitude_m: float) -> dict[str, np.ndarray]:
        h, w = depth_m.shape
        box = self.backend.detect_target(rgb, semantic, self._target)
        detected = box is not None
        self.detection_count += int(detected)
        if box is None:
            fb = bbox_from_mask(np.zeros((1, 1), bool), altitude_m)
        else:
            fb = bbox_feature(float(box[0]), float(box[1]), float(box[2]), float(box[3]), w, h, altitude_m)
        z = self.geo.valid_depth(depth_m)
        out = {
            "f_dist": f_dist(self.geo, depth_m, altitude_m, z),
            "f_roi": f_roi(self.geo, depth_m, altitude_m, z),
            "f_bbox": fb,
            "f_semantic": self.backend.patch_similarity(rgb, semantic, self._target_emb),
            "detected": np.array([float(detected)], dtype=np.float32),
            "target_range_m": np.array([target_range_m(self.geo, z, box)], dtype=np.float32),
        }
        if self.objects:
            out["f_objects"] = self.backend.detect_objects(rgb, semantic)
        if self.rgb_size:
            out["rgb"] = cv2.resize(rgb, (self.rgb_size, self.rgb_size), interpolation=cv2.INTER_AREA)
        return out
