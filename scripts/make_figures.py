"""Redraw every learning-curve figure under results/ from the training logs kept there (make figures).

    python scripts/make_figures.py [--only learning_curves_table2.png] [--window 25]

Each figure is a list of results/train-*_progress.csv logs (what agents.train writes as progress.csv,
copied here when a run ships or is cited) plotted against environment steps: recent training SR for goal
policies, recent training FCR for explorers, smoothed over --window log rows. FIGURES below is the one
place that says which logs make which figure; each PNG carries its source CSVs and their sha256 in its
text chunks (agents.provenance).
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agents.cli import int_in  # noqa: E402
from agents.files import save_figure  # noqa: E402
from agents.paths import RESULTS, display_path  # noqa: E402
from agents.provenance import sha256_file  # noqa: E402

BASELINES = (("basemodel", "BaseModel"), ("sceneprior", "Scene Prior"), ("mjo", "MJO"), ("ssnet", "SSNet"))
FIGURES: dict[str, tuple[str, str, list[tuple[str, str]]]] = {
    "learning_curves_table2.png": ("sr", "AION-g and the baselines at equal steps (18/4)",
                                   [("train-g", "AION-g"), *((f"train-{a}", n) for a, n in BASELINES)]),
    "learning_curves_14-8.png": ("sr", "AION-g and the baselines at equal steps (14/8)",
                                 [("train-g-14-8", "AION-g"), *((f"train-{a}-14-8", n) for a, n in BASELINES)]),
    "aion-g_learning_curve.png": ("sr", "AION-g (18/4): A3C, then under the Done gate",
                                  [("train-g", "A3C"), ("train-g-gate", "under the Done gate")]),
    "aion-g-14-8_learning_curve.png": ("sr", "AION-g (14/8): A3C, then under the Done gate",
                                       [("train-g-14-8", "A3C"), ("train-g-14-8-gate", "under the Done gate")]),
    "aion-g-dynamic_learning_curve.png": ("sr", "AION-g fine-tuned in the dynamic mode",
                                          [("train-g-dynamic", "ungated"), ("train-g-dynamic-gate", "under the Done gate")]),
    "aion-g_splits_curve.png": ("sr", "AION-g on the 14/8 split: seed 0 (one worker, the early-Done trap) and seed 1",
                                [("train-g-14-8-seed0", "seed 0, 1 worker"), ("train-g-14-8", "seed 1, 2 workers")]),
    "aion-g_ablations_curve.png": ("sr", "AION-g and its input ablations (Table 3)",
                                   [("train-g", "AION-g"), ("train-g-no-bbox", "w/o f_bbox"), ("train-g-no-dist", "w/o f_dist"),
                                    ("train-g-no-rgb", "w/o f_rgb"), ("train-g-no-semantic", "w/o f_semantic")]),
    "aion-g_reward_ablations_curve.png": ("sr", "AION-g and its reward ablations (Table 3)",
                                          [("train-g", "AION-g"), ("train-g-no-bbox-reward", "w/o R_bbox"),
                                           ("train-g-no-distance-reward", "w/o R_d"), ("train-g-no-parent-reward", "w/o R_parent"),
                                           ("train-g-no-collision", "w/o R_c")]),
    "aion-g_curriculum_collapse.png": ("sr", "AION-g's curriculum continuation (starts 0.5-50 m), which collapsed",
                                       [("train-g-start0.5-50-collapsed", "starts 0.5-50 m")]),
    "aion-g_batched_vs_a3c_curve.png": ("sr", "AION-g from scratch, 2 workers: A3C (1 env each) and batched (8 envs each)",
                                        [("train-g-curve-a3c", "A3C, 1 env/worker, rollout 32, seed 0"),
                                         ("train-g-curve-a3c-s1", "A3C, 1 env/worker, rollout 32, seed 1"),
                                         ("train-g-curve-batched", "batched, 8 envs/worker, rollout 32, seed 0"),
                                         ("train-g-curve-batched-r4", "batched, 8 envs/worker, rollout 4, seed 0"),
                                         ("train-g-curve-batched-r4-s1", "batched, 8 envs/worker, rollout 4, seed 1")]),
    "aion-e_fcr_curve.png": ("fcr", "AION-e with the paper's r_e", [("train-e", "AION-e, r_e")]),
    "aion-e_coverage_fcr.png": ("fcr", "AION-e with a coverage reward (not in the paper), dynamic mode",
                                [("train-e-cov0.3-dynamic", "R_cov 0.3"), ("train-e-cov1-dynamic", "R_cov 1"),
                                 ("train-e-bc-cov1-dynamic", "imitation, then R_cov 1"), ("train-e-bc-cov3-dynamic", "imitation, then R_cov 3")]),
    "aion-e_variants_fcr.png": ("fcr", "AION-e reward and optimiser variants (each ended in one fixed action)",
                                [("train-e-approach", "approach"), ("train-e-approach-metres", "approach (m)"), ("train-e-combo", "combo"),
                                 ("train-e-dironly", "direction only"), ("train-e-ent05", "entropy 0.05"), ("train-e-gae95", "GAE 0.95"),
                                 ("train-e-rgbnorm", "rgb_norm"), ("train-e-rs0.1", "reward scale 0.1")]),
}


def load(path: Path, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """Steps and the metric (%) of the rows that have it, in step order (a resumed run appends)."""
    col = "recent_sr" if metric == "sr" else "recent_fcr"
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get(col) not in (None, "", "nan")]
    if not rows:
        raise SystemExit(f"{display_path(path)}: no rows with {col}")
    steps = np.array([int(r["steps"]) for r in rows])
    order = np.argsort(steps, kind="stable")
    scale = 1.0 if metric == "sr" else 100.0
    return steps[order], np.array([float(r[col]) * scale for r in rows])[order]


def smooth(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over ``window`` rows (no edge dip at the end of a run)."""
    c = np.cumsum(np.insert(x, 0, 0.0))
    i = np.arange(1, len(x) + 1)
    lo = np.maximum(i - window, 0)
    return (c[i] - c[lo]) / (i - lo)


def draw(name: str, window: int, results: Path = RESULTS) -> Path:
    metric, title, runs = FIGURES[name]
    fig, ax = plt.subplots(figsize=(7, 4))
    sources = {}
    for stem, label in runs:
        path = results / f"{stem}_progress.csv"
        steps, y = load(path, metric)
        ax.plot(steps, smooth(y, window), label=f"{label} ({steps[-1]:,} steps)")
        sources[display_path(path)] = sha256_file(path)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("recent training SR (%)" if metric == "sr" else "recent training FCR (%)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, results / name, drawn_from={"progress_csv_sha256": str(sources), "window_rows": str(window)})


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", default="", help=f"comma-separated figure names (default: all {len(FIGURES)})")
    ap.add_argument("--window", type=int_in(1, 1000), default=25, help="smoothing window in log rows (default %(default)s)")
    args = ap.parse_args(argv)
    names = [n for n in args.only.split(",") if n] or list(FIGURES)
    if bad := sorted(set(names) - set(FIGURES)):
        ap.error(f"--only {','.join(bad)}: no such figure; valid: {','.join(FIGURES)}")
    for name in names:
        print(f"wrote {display_path(draw(name, args.window))}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
