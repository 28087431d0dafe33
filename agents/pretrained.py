"""Seams for big pretrained models: CLIP and OWL-ViT backends from local Hugging Face folders (docs/perception.md).

    python -m services.perception --backend owlvit --weights /models/owlvit-base-patch32
    python -m services.perception --backend clip --weights /models/clip-vit-base-patch32

Nothing is downloaded: ``--weights`` names a folder that ``save_pretrained`` wrote (config.json, the
weights, the tokenizer files). ``owlvit`` is an open-vocabulary detector queried by class names, the job
YOLO-World does in the paper's pipeline: boxes from its text-conditioned head, f_semantic from its patch
embeddings pooled over the 3x3 patches. ``clip`` gives f_semantic from CLIP crops of the 3x3 patches, as
the paper does, and the target box from the window (of a fixed 1x1, 2x2 and 3x3 grid) that CLIP, choosing
among every catalog class name, gives most to the target. Both read pixels alone. transformers is already
installed with the MiniLM text encoder (sentence-transformers); a DINOv2 backbone needs a head aligned to
text, which agents.train_perception does not train yet.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from sim import catalog

from .text import STRUCTURE_NAME, phrase

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
PROMPT = "a photo of a {}"
WINDOW_GRIDS = (1, 2, 3)
"""The clip backend's candidate boxes: the image split into 1x1, 2x2 and 3x3 windows (14 in all)."""


def _folder(weights: Path | str | None, backend: str) -> Path:
    if not weights:
        raise ValueError(f"--backend {backend} needs --weights, a local folder written by save_pretrained (docs/perception.md)")
    path = Path(weights)
    if not (path / "config.json").is_file():
        raise FileNotFoundError(f"--weights {path}: no config.json there; need a folder written by save_pretrained")
    return path


def _norm(folder: Path) -> tuple[torch.Tensor, torch.Tensor]:
    """The model's pixel normalisation (preprocessor_config.json), CLIP's when the folder has none."""
    cfg_path = folder / "preprocessor_config.json"
    cfg = json.loads(cfg_path.read_text()) if cfg_path.is_file() else {}
    mean, std = cfg.get("image_mean", CLIP_MEAN), cfg.get("image_std", CLIP_STD)
    return torch.tensor(mean).view(1, 3, 1, 1), torch.tensor(std).view(1, 3, 1, 1)


def _pixels(rgb: np.ndarray, side: int, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].float() / 255.0
    x = F.interpolate(x, size=(side, side), mode="bilinear", antialias=True, align_corners=False)
    return (x - mean) / std


def _pooled(out: Any) -> torch.Tensor:
    """transformers >= 5 returns a model output from get_*_features; older versions the tensor."""
    return out.pooler_output if hasattr(out, "pooler_output") else out


def _patch_regions(grid: int) -> list[np.ndarray]:
    """Row-major 3x3 patch masks over a grid x grid token map (a token belongs to the patch holding its centre)."""
    centres = (np.arange(grid) + 0.5) / grid
    idx = np.minimum((centres * 3).astype(int), 2)
    return [np.outer(idx == r, idx == c).ravel() for r in range(3) for c in range(3)]


class _TextQueries:
    """Tokenised prompts for the catalog's names (and a queried one), kept per vocabulary."""

    def __init__(self, folder: Path) -> None:
        from transformers import AutoTokenizer

        self.tok = AutoTokenizer.from_pretrained(folder)
        self.vocab = list(catalog.CLASS_NAMES)

    def names(self, target: str) -> list[str]:
        return self.vocab if not target or target in self.vocab else [*self.vocab, target]

    def __call__(self, names: list[str], max_length: int) -> dict[str, torch.Tensor]:
        return self.tok([PROMPT.format(phrase(n)) for n in names], padding="max_length", truncation=True, max_length=max_length,
                        return_tensors="pt")


class _Pretrained:
    """A transformers model from a local folder with its tokenizer and pixel normalisation; one result per frame."""

    MODEL = ""
    NAME = ""

    def __init__(self, weights: Path | str | None = None, threshold: float = 0.1, **_: Any) -> None:
        import transformers

        folder = _folder(weights, self.NAME)
        self.model = getattr(transformers, self.MODEL).from_pretrained(folder).eval()
        self.queries = _TextQueries(folder)
        self.mean, self.std = _norm(folder)
        self.side = int(self.model.config.vision_config.image_size)
        self.max_len = int(self.model.config.text_config.max_position_embeddings)
        self.threshold = threshold
        self._frame: np.ndarray | None = None
        self._out: Any = None
        self.target = ""

    def reset(self, seed: int | None, target: str = "") -> None:
        self._frame, self._out, self.target = None, None, target


class OwlVitPerception(_Pretrained):
    """OWL-ViT from a local folder: text-queried boxes and patch embeddings (open vocabulary, pixels alone)."""

    MODEL = "OwlViTForObjectDetection"
    NAME = "owlvit"

    def _infer(self, rgb: np.ndarray) -> tuple[list[str], np.ndarray, np.ndarray, torch.Tensor, torch.Tensor]:
        """(names, scores patches x names, boxes patches x 4 px, patch embeddings, name embeddings), once per frame."""
        if self._out is not None and self._frame is rgb:
            return self._out
        names = self.queries.names(self.target)
        q = self.queries(names, self.max_len)
        with torch.inference_mode():
            out = self.model(input_ids=q["input_ids"], attention_mask=q["attention_mask"], pixel_values=_pixels(rgb, self.side, self.mean, self.std))
        h, w = rgb.shape[:2]
        cx, cy, bw, bh = out.pred_boxes[0].unbind(-1)
        boxes = torch.stack([(cx - bw / 2) * w, (cy - bh / 2) * h, (cx + bw / 2) * w, (cy + bh / 2) * h], -1).clamp(min=0)
        boxes = torch.minimum(boxes, torch.tensor([w, h, w, h], dtype=boxes.dtype))
        self._frame = rgb
        self._out = (names, torch.sigmoid(out.logits[0]).numpy(), boxes.numpy(), F.normalize(out.class_embeds[0], dim=-1),
                     F.normalize(out.text_embeds[0], dim=-1))
        return self._out

    def detect_target(self, rgb: np.ndarray, semantic: np.ndarray | None, target: str) -> np.ndarray | None:
        self.target = target
        names, scores, boxes, _, _ = self._infer(rgb)
        s = scores[:, names.index(target)]
        j = int(s.argmax())
        b = boxes[j].astype(np.float64)
        return b if s[j] >= self.threshold and b[2] > b[0] and b[3] > b[1] else None

    def patch_similarity(self, rgb: np.ndarray, semantic: np.ndarray | None, target_embedding: np.ndarray) -> np.ndarray:
        """The target's text embedding (OWL-ViT's, not MiniLM's) against the mean patch embedding of each 3x3 patch."""
        names, _, _, patches, text = self._infer(rgb)
        t = text[names.index(self.target)] if self.target in names else text[names.index(STRUCTURE_NAME)] if STRUCTURE_NAME in names else text[0]
        regions = _patch_regions(int(round(len(patches) ** 0.5)))
        return np.array([float(F.normalize(patches[torch.from_numpy(m)].mean(0), dim=0) @ t) for m in regions], np.float32)

    def detect_objects(self, rgb: np.ndarray, semantic: np.ndarray | None) -> np.ndarray:
        names, scores, boxes, _, _ = self._infer(rgb)
        h, w = rgb.shape[:2]
        out = np.zeros((len(catalog.CLASS_NAMES), 4), np.float32)
        for c in range(len(catalog.CLASS_NAMES)):
            j = int(scores[:, c].argmax())
            if scores[j, c] >= self.threshold:
                x0, y0, x1, y1 = boxes[j]
                out[c] = (1.0, (x0 + x1) / (2 * w), (y0 + y1) / (2 * h), (x1 - x0) * (y1 - y0) / (h * w))
        return out


class ClipPerception(_Pretrained):
    """CLIP from a local folder: f_semantic from crops of the 3x3 patches; the target box from CLIP-scored windows."""

    MODEL = "CLIPModel"
    NAME = "clip"

    def __init__(self, weights: Path | str | None = None, threshold: float = 0.5, **kw: Any) -> None:
        super().__init__(weights, threshold, **kw)
        self._text: dict[str, torch.Tensor] = {}

    def _text_emb(self, names: list[str]) -> torch.Tensor:
        todo = [n for n in names if n not in self._text]
        if todo:
            with torch.inference_mode():
                e = F.normalize(_pooled(self.model.get_text_features(**self.queries(todo, self.max_len))), dim=-1)
            self._text.update(zip(todo, e, strict=True))
        return torch.stack([self._text[n] for n in names])

    def _image_emb(self, rgb: np.ndarray, boxes: np.ndarray) -> torch.Tensor:
        crops = torch.cat([_pixels(rgb[int(y0):int(y1), int(x0):int(x1)], self.side, self.mean, self.std) for x0, y0, x1, y1 in boxes])
        with torch.inference_mode():
            return F.normalize(_pooled(self.model.get_image_features(pixel_values=crops)), dim=-1)

    def _window_embeddings(self, rgb: np.ndarray) -> tuple[np.ndarray, torch.Tensor]:
        """Boxes of the 1x1, 2x2 and 3x3 windows (the 3x3 ones last, row-major) and their CLIP embeddings, once per frame."""
        if self._out is not None and self._frame is rgb:
            return self._out
        h, w = rgb.shape[:2]
        boxes = np.array([(w * c // g, h * r // g, w * (c + 1) // g, h * (r + 1) // g) for g in WINDOW_GRIDS for r in range(g) for c in range(g)], float)
        self._frame, self._out = rgb, (boxes, self._image_emb(rgb, boxes))
        return self._out

    def detect_target(self, rgb: np.ndarray, semantic: np.ndarray | None, target: str) -> np.ndarray | None:
        self.target = target
        names = self.queries.names(target)
        boxes, emb = self._window_embeddings(rgb)
        probs = torch.softmax(100.0 * emb @ self._text_emb(names).T, dim=-1)[:, names.index(target)]  # CLIP's logit scale
        j = int(probs.argmax())
        return boxes[j].copy() if float(probs[j]) >= self.threshold else None

    def patch_similarity(self, rgb: np.ndarray, semantic: np.ndarray | None, target_embedding: np.ndarray) -> np.ndarray:
        """CLIP's own text embedding of the target (not MiniLM's) against each 3x3 patch crop."""
        _, emb = self._window_embeddings(rgb)
        t = self._text_emb([self.target or STRUCTURE_NAME])[0]
        return (emb[-9:] @ t).numpy().astype(np.float32)

    def detect_objects(self, rgb: np.ndarray, semantic: np.ndarray | None) -> np.ndarray:
        boxes, emb = self._window_embeddings(rgb)
        probs = torch.softmax(100.0 * emb @ self._text_emb(self.queries.vocab).T, dim=-1).numpy()
        h, w = rgb.shape[:2]
        out = np.zeros((len(catalog.CLASS_NAMES), 4), np.float32)
        for c in np.flatnonzero(probs.max(0) >= self.threshold):
            x0, y0, x1, y1 = boxes[int(probs[:, c].argmax())]
            out[c] = (1.0, (x0 + x1) / (2 * w), (y0 + y1) / (2 * h), (x1 - x0) * (y1 - y0) / (h * w))
        return out
