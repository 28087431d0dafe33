"""Train the open-vocabulary detector (agents.detector) for one class split on rendered, labelled frames.

    python -m agents.train_perception --split 18/4          # both splits: make train-perception
    python -m agents.train_perception --split 14/8 --epochs 2 --frames 400   # a quick try
    python -m agents.train_perception --split 18/4 --backbone /models/dinov2-small   # heads on a frozen DINOv2

Frames (agents.perception_data) are rendered once into --data and reused by both splits: the training
rooms 1-20 and 60 training houses to learn from, 10 houses outside the training ids to choose the
detection threshold on. A split's unseen targets are never labelled: their pixels are background and
their boxes absent, so AP on them (agents.eval_perception) measures the text-embedding head alone.
Resumes from --run-dir/checkpoint.pt (written atomically every epoch); the chosen model goes to --out.
"""

from __future__ import annotations

import argparse
import functools
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from sim import catalog

from .cli import HelpFormatter, float_in, int_in
from .detector import STRIDE, DetectorMeta, OpenVocabNet, decode, detector_path, patch_vectors, save_detector
from .files import atomic_write
from .paths import ROOT
from .perception_data import SCENE_SETS, FrameSet, cached_frames, trainable_classes
from .provenance import begin_run
from .text import STRUCTURE_NAME, TextEncoder

DATA = ROOT / "runs" / "perception"
THRESHOLDS = np.round(np.arange(0.05, 0.95, 0.05), 2)


def frame_sets(data: Path, frames: int, seed: int = 0) -> dict[str, FrameSet]:
    """train (rooms + houses) and val frame sets, rendered on first use and kept under ``data``."""
    plan = {"train-rooms": frames // 2, "train-houses": frames - frames // 2, "val-houses": max(50, frames // 12)}
    return {name: cached_frames(data, name, n, seed) for name, n in plan.items()}


class Targets:
    """Per-frame training targets on the stride-8 grid for one split (class indices into ``vocab``)."""

    def __init__(self, fs: FrameSet, split: str) -> None:
        self.vocab = list(trainable_classes(split))
        learn = np.full(len(catalog.CLASS_NAMES) + 1, len(self.vocab), np.int64)  # last: structure / unlabelled
        for i, c in enumerate(self.vocab):
            learn[catalog.CLASS_INDEX[c]] = i
        n, h, w = fs.semantic.shape
        gh, gw = h // STRIDE, w // STRIDE
        self.heat = np.zeros((n, gh, gw), np.float32)
        self.box = np.zeros((n, 4, gh, gw), np.float32)
        self.cls = np.full((n, gh, gw), -1, np.int64)
        for f, c, x0, y0, x1, y1, _px in fs.boxes:
            k = learn[int(c)]
            if k == len(self.vocab):
                continue  # an unseen target: unlabelled
            self._draw(int(f), k, x0, y0, x1, y1)
        codes = learn[np.where(fs.semantic >= 0, fs.semantic, len(catalog.CLASS_NAMES)).astype(np.int64)]
        nv = len(self.vocab) + 1
        ys, xs = np.mgrid[0:h, 0:w]
        cell = ((ys // STRIDE) * gw + xs // STRIDE).ravel() * nv
        patch = (np.minimum(ys * 3 // h, 2) * 3 + np.minimum(xs * 3 // w, 2)).ravel() * nv
        flat = codes.reshape(n, -1)
        self.cell_hist = np.stack([np.bincount(cell + c, minlength=gh * gw * nv) for c in flat]).reshape(n, gh, gw, nv).astype(np.uint8)
        self.patch_hist = np.stack([np.bincount(patch + c, minlength=9 * nv) for c in flat]).reshape(n, 9, nv).astype(np.int16)

    def _draw(self, f: int, k: int, x0: float, y0: float, x1: float, y1: float) -> None:
        cx, cy, bw, bh = (x0 + x1) / 2 / STRIDE, (y0 + y1) / 2 / STRIDE, (x1 - x0) / STRIDE, (y1 - y0) / STRIDE
        gh, gw = self.heat.shape[1:]
        gx, gy = min(int(cx), gw - 1), min(int(cy), gh - 1)
        sigma = max(0.5, (bw + bh) / 12)  # CenterNet's size-adaptive Gaussian, in cells
        ys, xs = np.mgrid[0:gh, 0:gw]
        g = np.exp(-((xs - gx) ** 2 + (ys - gy) ** 2) / (2 * sigma**2))
        np.maximum(self.heat[f], g, out=self.heat[f])
        if self.cls[f, gy, gx] < 0 or bw * bh > math.exp(self.box[f, 2, gy, gx] + self.box[f, 3, gy, gx]):
            self.box[f, :, gy, gx] = (cx - gx, cy - gy, math.log(bw), math.log(bh))
            self.cls[f, gy, gx] = k


def _augment(x: torch.Tensor, t: dict[str, torch.Tensor], gen: torch.Generator) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Brightness/colour gains (dimmer and brighter than the scenes) and a horizontal flip of half the batch."""
    n = x.shape[0]
    gain = torch.empty(n, 1, 1, 1).uniform_(0.45, 1.3, generator=gen) * torch.empty(n, 3, 1, 1).uniform_(0.9, 1.1, generator=gen)
    x = (x * gain).clamp_(0, 1)
    flip = torch.rand(n, generator=gen) < 0.5
    if flip.any():
        x[flip] = x[flip].flip(-1)
        t = dict(t)
        for k in ("heat", "box", "cls", "cell_hist"):
            v = t[k].clone()
            dim = {"heat": -1, "box": -1, "cls": -1, "cell_hist": -2}[k]
            v[flip] = v[flip].flip(dim)
            t[k] = v
        b = t["box"]
        b[flip, 0] = torch.where(t["cls"][flip] >= 0, 1 - b[flip, 0], b[flip, 0])
        ph = t["patch_hist"].clone()
        ph[flip] = ph[flip].reshape(-1, 3, 3, ph.shape[-1]).flip(2).reshape(-1, 9, ph.shape[-1])
        t["patch_hist"] = ph
    return x, t


def focal_heat_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss, normalised by the number of centres."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).float()
    pos_loss = -torch.log(p) * (1 - p) ** 2 * pos
    neg_loss = -torch.log(1 - p) * p**2 * (1 - target) ** 4 * (1 - pos)
    return (pos_loss.sum() + neg_loss.sum()) / pos.sum().clamp(min=1)


def losses(out: dict[str, torch.Tensor], t: dict[str, torch.Tensor], text: torch.Tensor) -> dict[str, torch.Tensor]:
    """``text``: unit text embeddings of the vocabulary, structure last (V+1 x 384)."""
    heat = focal_heat_loss(out["heat"][:, 0], t["heat"])
    pos = t["cls"] >= 0
    if pos.any():
        b = out["box"].permute(0, 2, 3, 1)[pos]
        bt = t["box"].permute(0, 2, 3, 1)[pos]
        box = F.l1_loss(torch.sigmoid(b[:, :2]), bt[:, :2]) + F.l1_loss(b[:, 2:], bt[:, 2:])
        e = F.normalize(out["embed"].permute(0, 2, 3, 1)[pos], dim=-1)
        cls = F.cross_entropy(16.0 * e @ text[:-1].T, t["cls"][pos])
    else:
        box = cls = out["heat"].sum() * 0
    cell_t = F.normalize(t["cell_hist"].float() @ text, dim=-1)  # N x gh x gw x 384
    sem = (1 - (F.normalize(out["sem"].permute(0, 2, 3, 1), dim=-1) * cell_t).sum(-1)).mean()
    patch_t = F.normalize(t["patch_hist"].float() @ text, dim=-1)
    patch = (1 - (patch_vectors(out["sem"]) * patch_t).sum(-1)).mean()
    return {"heat": heat, "box": box, "cls": cls, "sem": sem, "patch": patch}


def _tensors(fs: FrameSet, tg: Targets) -> dict[str, torch.Tensor]:
    return {"rgb": torch.from_numpy(fs.rgb), "heat": torch.from_numpy(tg.heat), "box": torch.from_numpy(tg.box),
            "cls": torch.from_numpy(tg.cls), "cell_hist": torch.from_numpy(tg.cell_hist), "patch_hist": torch.from_numpy(tg.patch_hist)}


def concat(sets: list[FrameSet]) -> FrameSet:
    offset, boxes = 0, []
    for s in sets:
        b = s.boxes.copy()
        b[:, 0] += offset
        boxes.append(b)
        offset += len(s)
    def cat(k: str) -> np.ndarray:
        return np.concatenate([getattr(s, k) for s in sets])

    return FrameSet(cat("rgb"), cat("depth_m"), cat("semantic"), cat("altitude_m"), np.concatenate(boxes), cat("scene_ids"))


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every box in a (K x 4) with every box in b (M x 4)."""
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=-1)
    area = lambda x: np.prod(x[:, 2:] - x[:, :2], axis=-1)  # noqa: E731
    return inter / np.maximum(area(a)[:, None] + area(b)[None, :] - inter, 1e-9)


def predict(net: nn.Module, fs: FrameSet, vocab: list[str], encoder: TextEncoder, batch: int = 128) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """decode() of every frame of ``fs`` against ``vocab``."""
    emb = torch.from_numpy(encoder.matrix(vocab))
    res = []
    net.eval()
    with torch.inference_mode():
        for i in range(0, len(fs), batch):
            x = torch.from_numpy(fs.rgb[i : i + batch]).permute(0, 3, 1, 2).float().div_(255.0)
            res += decode(net(x), emb, fs.rgb.shape[1:3])
    return res


def detection_f1(preds: list, fs: FrameSet, classes: tuple[str, ...], vocab: list[str], threshold: float) -> float:
    """Box-level F1 at IoU 0.5 of the best box per frame and class query, pooled over ``classes``: what the
    policy sees (one target box a frame)."""
    tp = fp = fn = 0
    for i, (boxes, heat, probs) in enumerate(preds):
        gt = fs.boxes_of(i)
        for c in classes:
            g = gt[gt[:, 1] == catalog.CLASS_INDEX[c], 2:6]
            s = heat * probs[:, vocab.index(c)] if len(heat) else np.zeros(0)
            hit = len(s) and s.max() >= threshold
            if hit:
                good = len(g) and box_iou(boxes[[int(s.argmax())]], g).max() >= 0.5
                tp, fp = tp + int(bool(good)), fp + int(not good)
                fn += int(len(g) > 0 and not good)
            else:
                fn += int(len(g) > 0)
    return 2 * tp / max(2 * tp + fp + fn, 1)


def choose_threshold(net: nn.Module, val: FrameSet, split: str, encoder: TextEncoder) -> tuple[float, float]:
    """The threshold with the best detection F1 over the split's seen targets on the validation houses."""
    vocab = list(catalog.CLASS_NAMES)
    preds = predict(net, val, vocab, encoder)
    seen = catalog.split_classes(split, "seen")
    f1 = [detection_f1(preds, val, seen, vocab, float(t)) for t in THRESHOLDS]
    k = int(np.argmax(f1))
    return float(THRESHOLDS[k]), float(f1[k])


def make_net(backbone: str = "") -> nn.Module:
    """OpenVocabNet, or with ``backbone`` (a DINOv2 folder) the heads on that frozen backbone (agents.pretrained)."""
    if not backbone:
        return OpenVocabNet()
    from .pretrained import Dinov2Net

    return Dinov2Net(backbone)


def train(split: str, epochs: int, frames: int, batch: int, lr: float, data: Path, run_dir: Path, out: Path, seed: int = 0,
          backbone: str = "", sets: dict[str, FrameSet] | None = None) -> Path:
    """``sets``: frame sets already made (train-rooms, train-houses, val-houses) instead of those under ``data``."""
    provenance = begin_run()  # the code that trains, fixed before any work
    torch.manual_seed(seed)
    sets = sets or frame_sets(data, frames, seed)
    run_dir.mkdir(parents=True, exist_ok=True)
    train_fs = concat([sets["train-rooms"], sets["train-houses"]])
    tg = Targets(train_fs, split)
    tensors = _tensors(train_fs, tg)
    encoder = TextEncoder()
    text = F.normalize(torch.from_numpy(encoder.matrix([*tg.vocab, STRUCTURE_NAME])), dim=-1)
    net = make_net(backbone)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)  # a backbone's weights are not among them
    steps_per_epoch = math.ceil(len(train_fs) / batch)
    total = epochs * steps_per_epoch
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=total, pct_start=0.05)
    ckpt = run_dir / "checkpoint.pt"
    epoch = 0
    if ckpt.exists():
        state = torch.load(ckpt, map_location="cpu", weights_only=True)
        net.load_state_dict(state["net"])
        opt.load_state_dict(state["opt"])
        sched.load_state_dict(state["sched"])
        epoch = int(state["epoch"])
        print(f"train_perception: resumed {ckpt} at epoch {epoch}", flush=True)
    gen = torch.Generator().manual_seed(seed)
    log = run_dir / "progress.csv"
    for ep in range(epoch, epochs):
        gen.manual_seed(seed * 1000 + ep)
        order = torch.randperm(len(train_fs), generator=gen)
        net.train()
        sums: dict[str, float] = {}
        t0 = time.monotonic()
        for s in range(steps_per_epoch):
            idx = order[s * batch : (s + 1) * batch]
            t = {k: v[idx] for k, v in tensors.items() if k != "rgb"}
            x = tensors["rgb"][idx].permute(0, 3, 1, 2).float().div_(255.0)
            x, t = _augment(x, t, gen)
            parts = losses(net(x), t, text)
            loss = parts["heat"] + parts["box"] + parts["cls"] + 2 * (parts["sem"] + parts["patch"])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
        row = {k: v / steps_per_epoch for k, v in sums.items()}
        rate = steps_per_epoch * batch / (time.monotonic() - t0)
        print(f"train_perception {split} epoch {ep + 1}/{epochs}: " + " ".join(f"{k}={v:.3f}" for k, v in row.items()) + f" ({rate:.0f} frames/s)", flush=True)
        _append_csv(log, {"epoch": ep + 1, **row, "frames_s": rate})
        state = {"net": net.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(), "epoch": ep + 1}
        atomic_write(ckpt, functools.partial(_save, state))
    threshold, f1 = choose_threshold(net, sets["val-houses"], split, encoder)
    print(f"train_perception {split}: threshold {threshold} (validation F1 {f1:.3f} on {len(sets['val-houses'])} frames of {', '.join(SCENE_SETS['val-houses'][:2])}, ...)")
    meta = DetectorMeta(split, tg.vocab, threshold, backbone="dinov2" if backbone else "", steps=total,
                        frames={k: len(v) for k, v in sets.items()}, provenance=provenance)
    return save_detector(out, net, meta)


def _save(state: dict, path: Path) -> None:
    torch.save(state, path)


def _append_csv(path: Path, row: dict[str, float]) -> None:
    new = not path.exists()
    with path.open("a") as f:
        if new:
            f.write(",".join(row) + "\n")
        f.write(",".join(f"{v:.5g}" if isinstance(v, float) else str(v) for v in row.values()) + "\n")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m agents.train_perception", description=__doc__, formatter_class=HelpFormatter)
    p.add_argument("--split", choices=sorted(catalog.SPLITS), default="18/4", help="class split: its unseen targets stay unlabelled")
    p.add_argument("--epochs", type=int_in(1, 1000), default=12)
    p.add_argument("--frames", type=int_in(40, 1_000_000), default=9600, help="training frames, half rooms, half houses")
    p.add_argument("--batch", type=int_in(1, 4096), default=64)
    p.add_argument("--lr", type=float_in(1e-6, 1.0), default=3e-3)
    p.add_argument("--seed", type=int_in(0), default=0)
    p.add_argument("--threads", type=int_in(1, 256), default=0, help="torch threads (0: torch's default)")
    p.add_argument("--data", type=Path, default=DATA, help="where rendered frame sets are kept")
    p.add_argument("--run-dir", type=Path, default=None, help="checkpoint and progress.csv (default runs/train-perception-<split>)")
    p.add_argument("--out", type=Path, default=None, help="the model to write (default checkpoints/perception/detector-<split>.pt; "
                   "with --backbone, aion-heads-<split>.pt in its folder)")
    p.add_argument("--backbone", default="", help="a DINOv2 folder written by save_pretrained: train the heads on that frozen backbone "
                   "instead of OpenVocabNet (the dinov2 backend, agents.pretrained)")
    a = p.parse_args(argv)
    if a.backbone and not (Path(a.backbone) / "config.json").is_file():
        p.error(f"--backbone {a.backbone}: no config.json there; need a DINOv2 folder written by save_pretrained")
    if a.threads:
        torch.set_num_threads(a.threads)
    tag = a.split.replace("/", "-")
    run_dir = a.run_dir or ROOT / "runs" / f"train-perception-{'dinov2-' if a.backbone else ''}{tag}"
    default_out = detector_path(a.split)
    if a.backbone:
        from .pretrained import dinov2_head_path

        default_out = dinov2_head_path(a.backbone, a.split)
    out = train(a.split, a.epochs, a.frames, a.batch, a.lr, a.data, run_dir, a.out or default_out, a.seed, a.backbone)
    print(f"train_perception: wrote {out}")


if __name__ == "__main__":
    main()
