"""Seams for big pretrained models: CLIP, OWL-ViT and DINOv2 from local Hugging Face folders, YOLO from an ONNX export (docs/perception.md).

    python -m services.perception --backend owlvit --weights /models/owlvit-base-patch32
    python -m services.perception --backend clip --weights /models/clip-vit-base-patch32
    python -m agents.train_perception --split 18/4 --backbone /models/dinov2-small    # its text-aligned heads, once
    python -m services.perception --backend dinov2 --weights /models/dinov2-small --split 18/4
    python -m services.perception --backend yolo --weights /models/yolov8n.onnx

Nothing is downloaded: ``--weights`` names a folder that ``save_pretrained`` wrote (config.json, the
weights, the tokenizer files). ``owlvit`` is an open-vocabulary detector queried by class names, the job
YOLO-World does in the paper's pipeline: boxes from its text-conditioned head, f_semantic from its patch
embeddings pooled over the 3x3 patches. ``clip`` gives f_semantic from CLIP crops of the 3x3 patches, as
the paper does, and the target box from the window (of a fixed 1x1, 2x2 and 3x3 grid) that CLIP, choosing
among every catalog class name, gives most to the target. ``dinov2`` has no text tower, so it is a frozen
backbone under the heads of agents.detector, trained on the rendered frames into the MiniLM text space as
OpenVocabNet's are (Dinov2Net). ``yolo`` is closed-vocabulary: a queried name is the nearest of its class
names, when near enough (YoloPerception). All read pixels alone. transformers is already installed with the MiniLM
text encoder (sentence-transformers).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from sim import catalog

from .detector import STRIDE, DetectorMeta, LearnedPerception, add_heads, heads, read_detector
from .text import STRUCTURE_NAME, TextEncoder, phrase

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


def _norm(folder: Path, mean0: tuple[float, ...] = CLIP_MEAN, std0: tuple[float, ...] = CLIP_STD) -> tuple[torch.Tensor, torch.Tensor]:
    """The model's pixel normalisation (preprocessor_config.json), ``mean0``/``std0`` (CLIP's) when the folder has none."""
    cfg_path = folder / "preprocessor_config.json"
    cfg = json.loads(cfg_path.read_text()) if cfg_path.is_file() else {}
    mean, std = cfg.get("image_mean", mean0), cfg.get("image_std", std0)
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


IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
"""DINOv2's pixel normalisation where the folder has no preprocessor_config.json."""


class Dinov2Net(nn.Module):
    """A frozen DINOv2 under agents.detector's heads: the frame is resized so that the patch grid is the
    stride-8 grid the heads and decode expect (128 px -> 224 px for 14 px patches, 16 x 16 tokens), the
    patch tokens are projected to ``width`` channels, and the same heads give boxes, their text-space
    embeddings and f_semantic. Only the projection and the heads train (agents.train_perception --backbone);
    the backbone is held outside the module tree, so it is neither trained nor saved with them."""

    def __init__(self, folder: Path | str, width: int = 96) -> None:
        super().__init__()
        from transformers import Dinov2Model

        folder = _folder(folder, "dinov2")
        backbone = Dinov2Model.from_pretrained(folder).eval()
        for p in backbone.parameters():
            p.requires_grad_(False)
        self._backbone = [backbone]  # a list: not a registered submodule
        self.patch = int(backbone.config.patch_size)
        self.mean, self.std = _norm(folder, IMAGENET_MEAN, IMAGENET_STD)
        hidden = int(backbone.config.hidden_size)
        self.proj = nn.Sequential(nn.Conv2d(hidden, width, 1, bias=False), nn.BatchNorm2d(width), nn.ReLU(inplace=True),
                                  nn.Conv2d(width, width, 3, 1, 1), nn.ReLU(inplace=True))
        add_heads(self, width)

    def tokens(self, x: torch.Tensor) -> torch.Tensor:
        """N x 3 x H x W in [0, 1] -> N x hidden x H/8 x W/8 patch tokens of the frozen backbone."""
        gh, gw = x.shape[-2] // STRIDE, x.shape[-1] // STRIDE
        x = F.interpolate(x, size=(gh * self.patch, gw * self.patch), mode="bilinear", align_corners=False)
        with torch.no_grad():
            h = self._backbone[0](pixel_values=(x - self.mean) / self.std).last_hidden_state
        return h[:, -gh * gw :].transpose(1, 2).reshape(len(x), -1, gh, gw)  # the CLS token (and any registers) come first

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        return heads(self, self.proj(self.tokens(x)))


def dinov2_head_path(folder: Path | str, split: str) -> Path:
    """Where agents.train_perception --backbone writes the heads for a DINOv2 folder: beside its weights."""
    return Path(folder) / f"aion-heads-{split.replace('/', '-')}.pt"


def load_dinov2(folder: Path | str, split: str) -> tuple[Dinov2Net, DetectorMeta]:
    head = dinov2_head_path(_folder(folder, "dinov2"), split)
    if not head.is_file():
        raise FileNotFoundError(f"--weights {folder}: no {head.name} there; train the heads with "
                                f"python -m agents.train_perception --split {split} --backbone {folder}")
    weights, meta = read_detector(head)
    if meta.backbone != "dinov2":
        raise ValueError(f"{head}: heads for backbone {meta.backbone or 'OpenVocabNet'!r}, not dinov2")
    net = Dinov2Net(folder, meta.width)
    net.load_state_dict(weights)
    return net.eval(), meta


def dinov2_perception(weights: Path | str | None = None, split: str = "18/4", **kw: Any) -> LearnedPerception:
    """The dinov2 backend: agents.detector's LearnedPerception on a DINOv2 folder and the heads trained for it."""
    return LearnedPerception(model=load_dinov2(_folder(weights, "dinov2"), split), split=split, **kw)


NAME_MATCH_COS = 0.75
"""A queried class is the YOLO class whose name's MiniLM embedding is nearest, if their cosine reaches this
(television -> tv 0.96, sofa -> couch 0.86, alarm clock -> clock 0.77; toilet paper -> toilet 0.72 and
mug -> cup 0.71 stay unmatched): a closed-vocabulary detector answers only for names it has."""
LETTERBOX_GREY = 114
"""The pad value of Ultralytics' letterbox, which its exported models were trained with."""


def _yolo_names(meta: dict[str, str], path: Path) -> list[str]:
    """Class names from an Ultralytics export's metadata: ``names`` is a dict literal {0: 'person', ...}."""
    import ast

    if "names" not in meta:
        raise ValueError(f"--weights {path}: no 'names' in the ONNX metadata; export it with Ultralytics (yolo export format=onnx)")
    names = ast.literal_eval(meta["names"])  # a literal, never code
    if isinstance(names, dict):
        names = [names[i] for i in sorted(names)]
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise ValueError(f"--weights {path}: metadata 'names' is {meta['names'][:80]!r}; need a dict or list of class names")
    return names


class YoloPerception:
    """A YOLO detector exported to ONNX by Ultralytics (``yolo export model=yolov8n.pt format=onnx``), run by
    onnxruntime: boxes from its own classes, a queried name answered by the nearest class name (NAME_MATCH_COS),
    and f_semantic as the sim backend builds it with boxes for masks: per 3x3 patch, the MiniLM embeddings of
    the detected classes weighted by the area their boxes cover (and score), the rest of the patch structure.
    The ONNX file, not Ultralytics' .pt: that one is a pickle of module objects, which weights_only loading refuses."""

    def __init__(self, weights: Path | str | None = None, threshold: float = 0.25, encoder: TextEncoder | None = None, **_: Any) -> None:
        import onnxruntime as ort

        if not weights:
            raise ValueError("--backend yolo needs --weights, an ONNX file exported by Ultralytics (docs/perception.md)")
        path = Path(weights)
        if not path.is_file() or path.suffix != ".onnx":
            raise FileNotFoundError(f"--weights {path}: no such .onnx file; export one with `yolo export model=yolov8n.pt format=onnx`")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads, opts.inter_op_num_threads = 1, 1
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        self.names = _yolo_names(dict(self.session.get_modelmeta().custom_metadata_map), path)
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        h, w = inp.shape[2:4]
        self.side = (int(h), int(w)) if isinstance(h, int) and isinstance(w, int) else (640, 640)
        self.threshold = threshold
        self.encoder = encoder or TextEncoder()
        emb = self.encoder.matrix(self.names)
        self.name_emb = emb / np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-8)
        self.structure = self.encoder(STRUCTURE_NAME)
        self._frame: np.ndarray | None = None
        self._out: tuple[np.ndarray, np.ndarray] | None = None

    def reset(self, seed: int | None, target: str = "") -> None:
        self._frame, self._out = None, None

    def class_of(self, name: str) -> int | None:
        """The YOLO class a queried name is, or None when no class name is near enough."""
        v = self.encoder(name)
        s = self.name_emb @ (v / max(float(np.linalg.norm(v)), 1e-8))
        j = int(s.argmax())
        return j if s[j] >= NAME_MATCH_COS else None

    def infer(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(boxes K x 4 in frame pixels, scores K x classes), once per frame: the letterboxed frame through the model."""
        if self._out is not None and self._frame is rgb:
            return self._out
        import cv2

        h, w = rgb.shape[:2]
        sh, sw = self.side
        scale = min(sh / h, sw / w)
        nh, nw = round(h * scale), round(w * scale)
        top, left = (sh - nh) // 2, (sw - nw) // 2
        canvas = np.full((sh, sw, 3), LETTERBOX_GREY, np.uint8)
        canvas[top : top + nh, left : left + nw] = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_LINEAR)
        x = canvas.transpose(2, 0, 1)[None].astype(np.float32) / 255.0
        out = self.session.run(None, {self.input_name: x})[0][0]  # (4 + classes) x candidates
        cx, cy, bw, bh = out[:4]
        boxes = np.stack([cx - bw / 2 - left, cy - bh / 2 - top, cx + bw / 2 - left, cy + bh / 2 - top], 1) / scale
        boxes = np.clip(boxes, 0, [w, h, w, h])
        self._frame, self._out = rgb, (boxes.astype(np.float64), out[4:].T.astype(np.float32))
        return self._out

    def _best(self, rgb: np.ndarray, c: int) -> np.ndarray | None:
        boxes, scores = self.infer(rgb)
        j = int(scores[:, c].argmax())
        b = boxes[j]
        return b.copy() if scores[j, c] >= self.threshold and b[2] > b[0] and b[3] > b[1] else None

    def detect_target(self, rgb: np.ndarray, semantic: np.ndarray | None, target: str) -> np.ndarray | None:
        c = self.class_of(target)
        return None if c is None else self._best(rgb, c)

    def patch_similarity(self, rgb: np.ndarray, semantic: np.ndarray | None, target_embedding: np.ndarray) -> np.ndarray:
        boxes, scores = self.infer(rgb)
        h, w = rgb.shape[:2]
        cls, conf = scores.argmax(1), scores.max(1)
        keep = conf >= self.threshold
        t = target_embedding / max(float(np.linalg.norm(target_embedding)), 1e-8)
        out = np.zeros(9, np.float32)
        for p in range(9):
            r, c = divmod(p, 3)
            px0, py0, px1, py1 = w * c / 3, h * r / 3, w * (c + 1) / 3, h * (r + 1) / 3
            ix = np.clip(np.minimum(boxes[keep, 2], px1) - np.maximum(boxes[keep, 0], px0), 0, None)
            iy = np.clip(np.minimum(boxes[keep, 3], py1) - np.maximum(boxes[keep, 1], py0), 0, None)
            cover = ix * iy * conf[keep]
            area = (px1 - px0) * (py1 - py0)
            vec = cover @ self.name_emb[cls[keep]] + max(area - float(cover.sum()), 0.0) * self.structure
            out[p] = float(vec @ t) / max(float(np.linalg.norm(vec)), 1e-8)
        return out

    def detect_objects(self, rgb: np.ndarray, semantic: np.ndarray | None) -> np.ndarray:
        h, w = rgb.shape[:2]
        out = np.zeros((len(catalog.CLASS_NAMES), 4), np.float32)
        for i, name in enumerate(catalog.CLASS_NAMES):
            if (c := self.class_of(name)) is not None and (b := self._best(rgb, c)) is not None:
                x0, y0, x1, y1 = b
                out[i] = (1.0, (x0 + x1) / (2 * w), (y0 + y1) / (2 * h), (x1 - x0) * (y1 - y0) / (h * w))
        return out
