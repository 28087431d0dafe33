"""Measure the learned detectors as detectors: results/perception.{md,csv}.

    python -m agents.eval_perception            # both splits' detectors (make eval runs it)
    python -m agents.eval_perception --frames-rooms 200 --frames-houses 90   # a quick look

Frames come from the test rooms 21-30 and the held-out houses (agents.perception_data), aimed at any
object. Per split's detector and scene set: box AP50 (VOC all-point, IoU >= 0.5, every box candidate
scored for the queried class) and recall / precision at the detector's threshold, each averaged over
the seen and over the unseen target classes; f_semantic against the sim backend's on the same frames
(every target class queried); and one-core CPU time of the whole learned backend per 128x128 frame.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
import torch

from sim import catalog

from .cli import HelpFormatter, int_in
from .detector import LearnedPerception, detector_path, sha256_short
from .files import write_csv, write_text
from .paths import RESULTS, ROOT, display_path
from .perception import SimPerception
from .perception_data import MIN_BOX_PX, SCENE_SETS, FrameSet, cached_frames
from .provenance import begin_run, run
from .text import TextEncoder
from .train_perception import box_iou, predict

TARGET_FPS = 30.0
EVAL_SEED = 1


def average_precision(scores: np.ndarray, hits: np.ndarray, n_gt: int) -> float:
    """VOC all-point AP from detections' scores and whether each matched a new ground-truth box."""
    if n_gt == 0:
        return float("nan")
    order = np.argsort(-scores, kind="stable")
    tp = np.cumsum(hits[order])
    fp = np.cumsum(~hits[order])
    recall = tp / n_gt
    precision = tp / np.maximum(tp + fp, 1)
    r = np.concatenate([[0.0], recall, [1.0]])
    p = np.concatenate([[0.0], precision, [0.0]])
    p = np.maximum.accumulate(p[::-1])[::-1]
    return float(np.sum((r[1:] - r[:-1]) * p[1:]))


def class_scores(preds: list, fs: FrameSet, cls: str, vocab: list[str], threshold: float) -> dict[str, float]:
    """AP50 of ``cls`` over the frames, and recall / precision of the candidates scoring >= threshold."""
    k = catalog.CLASS_INDEX[cls]
    scores, hits = [], []
    n_gt = 0
    for i, (boxes, heat, probs) in enumerate(preds):
        gt = fs.boxes_of(i)
        g = gt[gt[:, 1] == k, 2:6]
        n_gt += len(g)
        if not len(heat):
            continue
        s = heat * probs[:, vocab.index(cls)]
        order = np.argsort(-s)
        used = np.zeros(len(g), bool)
        iou = box_iou(boxes[order], g) if len(g) else np.zeros((len(order), 0))
        for j, row in zip(order, iou, strict=True):
            m = int(row.argmax()) if len(g) else -1
            hit = m >= 0 and row[m] >= 0.5 and not used[m]
            if hit:
                used[m] = True
            scores.append(s[j])
            hits.append(hit)
    sc, ht = np.array(scores), np.array(hits, bool)
    above = sc >= threshold
    return {"gt": n_gt, "ap50": average_precision(sc, ht, n_gt), "recall": ht[above].sum() / n_gt if n_gt else float("nan"),
            "precision": ht[above].sum() / above.sum() if above.any() else float("nan")}


def found_and_named(preds: list, fs: FrameSet, cls: str, vocab: list[str]) -> str:
    """Of the frames showing ``cls``: how often a candidate box overlaps it (IoU >= 0.5), the median heat of the best
    such box, and what the vocabulary softmax names it most often: why a class is or is not detected."""
    from collections import Counter

    k = catalog.CLASS_INDEX[cls]
    heats: list[float] = []
    names: Counter[str] = Counter()
    shown = 0
    for i, (boxes, heat, probs) in enumerate(preds):
        g = fs.boxes_of(i)
        g = g[g[:, 1] == k, 2:6]
        if not len(g):
            continue
        shown += 1
        if not len(heat):
            continue
        m = box_iou(boxes, g).max(1) >= 0.5
        if m.any():
            j = np.flatnonzero(m)[heat[m].argmax()]
            heats.append(float(heat[j]))
            names[vocab[int(probs[j].argmax())]] += 1
    top = ", ".join(f"{n} {c}" for n, c in names.most_common(3))
    return (f"{cls}: a box in {100 * len(heats) / max(shown, 1):.0f} % of {shown} frames, median heat "
            f"{np.median(heats) if heats else 0:.2f}, named {top or '-'}")


def semantic_agreement(backend: LearnedPerception, fs: FrameSet, encoder: TextEncoder, n: int) -> dict[str, float]:
    """Pearson r and mean |difference| of f_semantic, learned against sim (exact masks), every target queried."""
    sim = SimPerception(encoder=encoder)
    names = list(catalog.TARGETS)
    emb = encoder.matrix(names)
    a, b = [], []
    for i in np.linspace(0, len(fs) - 1, min(n, len(fs))).astype(int):
        sem = fs.semantic[i].astype(np.int32)
        rgb = fs.rgb[i]
        for e in emb:
            a.append(backend.patch_similarity(rgb, None, e))
            b.append(sim.patch_similarity(rgb, sem, e))
    x, y = np.concatenate(a), np.concatenate(b)
    return {"semantic_r": float(np.corrcoef(x, y)[0, 1]), "semantic_mae": float(np.abs(x - y).mean())}


def cpu_time_ms(backend: LearnedPerception, fs: FrameSet, encoder: TextEncoder, frames: int = 200) -> float:
    """Median one-thread time of the three queries a frame gets (target box, patches, object states)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    emb = encoder("Mug")
    ts = []
    try:
        for i in range(min(frames, len(fs))):
            rgb = fs.rgb[i].copy()
            t0 = time.perf_counter()
            backend.detect_target(rgb, None, "Mug")
            backend.patch_similarity(rgb, None, emb)
            backend.detect_objects(rgb, None)
            ts.append(time.perf_counter() - t0)
    finally:
        torch.set_num_threads(threads)
    return float(np.median(ts[10:] if len(ts) > 20 else ts) * 1e3)


def eval_sets(data: Path, n_rooms: int, n_houses: int) -> dict[str, FrameSet]:
    return {name: cached_frames(data, name, n, EVAL_SEED) for name, n in (("test-rooms", n_rooms), ("eval-houses", n_houses))}


def evaluate(split: str, weights: Path, sets: dict[str, FrameSet], encoder: TextEncoder, semantic_frames: int) -> list[dict]:
    backend = LearnedPerception(weights, encoder=encoder)
    vocab = list(catalog.CLASS_NAMES)
    rows = []
    for name, fs in sets.items():
        preds = predict(backend.net, fs, vocab, encoder)
        per = {c: class_scores(preds, fs, c, vocab, backend.threshold) for c in catalog.TARGETS}
        row: dict = {"split": split, "scenes": name, "frames": len(fs)}
        for which in ("seen", "unseen"):
            cs = [c for c in catalog.split_classes(split, which) if per[c]["gt"] > 0]
            row[f"{which}_classes"] = len(cs)
            row[f"{which}_gt_boxes"] = sum(per[c]["gt"] for c in cs)
            for m in ("ap50", "recall", "precision"):
                vals = [per[c][m] for c in cs if not math.isnan(per[c][m])]  # precision is undefined for a class never detected
                row[f"{which}_{m}"] = float(np.mean(vals)) * 100 if vals else float("nan")
        row.update(semantic_agreement(backend, fs, encoder, semantic_frames))
        row["found_and_named"] = "; ".join(found_and_named(preds, fs, c, vocab) for c in catalog.TARGETS if per[c]["gt"] > 0)
        row["per_class_ap50"] = " ".join(f"{c}:{per[c]['ap50'] * 100:.0f}" for c in catalog.TARGETS if per[c]["gt"] > 0)
        rows.append(row)
        print(f"eval_perception {split} {name}: AP50 seen {row['seen_ap50']:.1f} unseen {row['unseen_ap50']:.1f}, "
              f"recall seen {row['seen_recall']:.1f} unseen {row['unseen_recall']:.1f}, f_semantic r {row['semantic_r']:.2f}", flush=True)
    ms = cpu_time_ms(backend, sets["test-rooms"], encoder)
    for r in rows:
        r.update({"cpu_ms_per_frame": ms, "fps_one_core": 1e3 / ms, "threshold": backend.threshold,
                  "checkpoint": f"{display_path(weights)} sha256={sha256_short(weights)}"})
    return rows


def markdown(rows: list[dict], sets: dict[str, FrameSet]) -> str:
    r = run()
    lines = ["# Perception from pixels: the learned open-vocabulary detector (agents.detector)", "",
             "Box AP50 and recall/precision at each detector's validation-chosen threshold, averaged over the target classes "
             "present (seen and unseen of the detector's split; an unseen class was never labelled in its training frames). "
             f"Boxes under {MIN_BOX_PX} visible pixels are not counted. f_semantic: Pearson r and mean |difference| against "
             "the sim backend (exact masks) over every target class queried. CPU: one thread, the three queries of one "
             f"128x128 frame (target box, patches, object states); target >= {TARGET_FPS:.0f} frames/s.", "",
             "| split | scenes | frames | AP50 seen | AP50 unseen | recall seen | recall unseen | precision seen | precision unseen | "
             "f_semantic r | f_semantic MAE | ms/frame | frames/s (1 core) | vs 30 fps |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for x in rows:
        lines.append(f"| {x['split']} | {x['scenes']} | {x['frames']} | {x['seen_ap50']:.1f} | {x['unseen_ap50']:.1f} | {x['seen_recall']:.1f} | "
                     f"{x['unseen_recall']:.1f} | {x['seen_precision']:.1f} | {x['unseen_precision']:.1f} | {x['semantic_r']:.2f} | "
                     f"{x['semantic_mae']:.3f} | {x['cpu_ms_per_frame']:.1f} | {x['fps_one_core']:.0f} | {x['fps_one_core'] / TARGET_FPS:.2f} |")
    lines += ["", "Per-class AP50 (%):", ""]
    lines += [f"- {x['split']} {x['scenes']}: {x['per_class_ap50']}" for x in rows]
    lines += ["", "Found and named: per target class, how often a candidate box overlaps it (IoU >= 0.5) in the frames that show "
              "it, the median centre heat of the best such box, and the names the vocabulary softmax gives those boxes most often "
              "(an unseen class named after a seen one is why its AP is low):", ""]
    lines += [f"- {x['split']} {x['scenes']}: {x['found_and_named']}" for x in rows]
    lines += ["", "## Provenance", "", f"Written by `{r['run_command']}` at commit `{r['run_commit']}` on {r['run_date']}.", ""]
    lines += [f"- detector {s}: `{c}`, threshold {t}" for s, c, t in sorted({(x["split"], x["checkpoint"], x["threshold"]) for x in rows})]
    lines += [f"- frames {name}: {len(fs)} rendered with seed {EVAL_SEED} from {', '.join(SCENE_SETS[name][:3])}, ... "
              f"({len(SCENE_SETS[name])} scenes; agents.perception_data)" for name, fs in sets.items()]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m agents.eval_perception", description=__doc__, formatter_class=HelpFormatter)
    p.add_argument("--splits", default="18/4,14/8", help="detectors to measure, by class split")
    p.add_argument("--frames-rooms", type=int_in(1, 100_000), default=1000, help="frames from the 40 test rooms")
    p.add_argument("--frames-houses", type=int_in(1, 100_000), default=600, help="frames from the held-out houses")
    p.add_argument("--semantic-frames", type=int_in(1, 100_000), default=150, help="frames per scene set for f_semantic agreement")
    p.add_argument("--data", type=Path, default=ROOT / "runs" / "perception", help="where rendered frame sets are kept")
    p.add_argument("--out", type=Path, default=RESULTS, help="folder of perception.md / perception.csv")
    a = p.parse_args(argv)
    splits = [s.strip() for s in a.splits.split(",") if s.strip()]
    for s in splits:
        if s not in catalog.SPLITS:
            p.error(f"--splits: {s!r} unknown; valid: {sorted(catalog.SPLITS)}")
        if not detector_path(s).is_file():
            p.error(f"--splits {s}: {display_path(detector_path(s))} is missing (make train-perception)")
    begin_run()
    encoder = TextEncoder()
    sets = eval_sets(a.data, a.frames_rooms, a.frames_houses)
    rows = [row for s in splits for row in evaluate(s, detector_path(s), sets, encoder, a.semantic_frames)]
    stem = "perception" if a.frames_rooms >= 1000 and a.frames_houses >= 600 else "perception_quick"
    write_csv(a.out / f"{stem}.csv", [{**x, **run()} for x in rows])
    write_text(a.out / f"{stem}.md", markdown(rows, sets))
    print(f"eval_perception: wrote {display_path(a.out / (stem + '.md'))}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
