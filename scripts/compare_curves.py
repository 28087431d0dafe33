"""Learning curves of several training runs on one plot (recent training SR, and FCR for exploration, against steps).

    python scripts/compare_curves.py results/learning_curves.png runs/train-g/progress.csv:AION-g runs/train-mjo/progress.csv:MJO

Each input is a progress.csv from agents.train, optionally with ``:label``. Rows are smoothed over
``--window`` log rows; the curves compare runs at equal environment steps.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from agents.files import save_figure  # noqa: E402


def load(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["recent_sr"] not in ("", "nan")]
    if not rows:
        raise SystemExit(f"{path}: no rows with episode figures yet")
    steps = np.array([int(r["steps"]) for r in rows])
    order = np.argsort(steps, kind="stable")  # resumed runs append; keep the step order
    sr = np.array([float(r["recent_sr"]) for r in rows])[order]
    fcr = np.array([float(r["recent_fcr"]) * 100 if r["recent_fcr"] not in ("", "nan") else np.nan for r in rows])[order]
    return steps[order], sr, fcr


def smooth(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over ``window`` rows (no edge dip at the end of a run)."""
    c = np.cumsum(np.insert(np.nan_to_num(x), 0, 0.0))
    i = np.arange(1, len(x) + 1)
    lo = np.maximum(i - window, 0)
    return (c[i] - c[lo]) / (i - lo)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("png", type=Path, help="figure to write")
    ap.add_argument("runs", nargs="+", help="progress.csv[:label]")
    ap.add_argument("--window", type=int, default=25, help="smoothing window in log rows (default %(default)s)")
    ap.add_argument("--metric", choices=["sr", "fcr"], default="sr", help="what to plot (default %(default)s)")
    args = ap.parse_args()
    fig, ax = plt.subplots(figsize=(7, 4))
    for spec in args.runs:
        path, _, label = spec.partition(":")
        steps, sr, fcr = load(Path(path))
        y = sr if args.metric == "sr" else fcr
        ax.plot(steps, smooth(y, args.window), label=f"{label or Path(path).parent.name} ({steps[-1]:,} steps)")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("recent training SR (%)" if args.metric == "sr" else "recent training FCR (%)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, args.png)
    print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
