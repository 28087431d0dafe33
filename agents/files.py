"""Atomic file writes: a result, a figure or a checkpoint is either the old file or the whole new one."""

from __future__ import annotations

import csv
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any


def atomic_write(path: Path, write: Callable[[Path], object]) -> Path:
    """Call ``write`` on a temporary file beside ``path``, then rename it over ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=path.suffix + ".tmp")
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_text(path: Path, text: str) -> Path:
    return atomic_write(path, lambda p: p.write_text(text))


def write_csv(path: Path, rows: list[dict[str, Any]]) -> Path:
    """Every key of every row is a column (a row kept from an older table may lack newer ones: left empty)."""
    def write(p: Path) -> None:
        with open(p, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(dict.fromkeys(k for r in rows for k in r)), restval="")
            w.writeheader()
            w.writerows(rows)

    return atomic_write(path, write)


def save_figure(fig: Any, path: Path, dpi: int = 90, drawn_from: dict[str, str] | None = None) -> Path:
    """Save a matplotlib figure atomically and close it; a PNG carries the run's provenance and ``drawn_from``
    (what its data was: a CSV, checkpoints, episodes) in its text chunks."""
    import matplotlib.pyplot as plt

    from .provenance import png_provenance

    fmt = path.suffix.lstrip(".") or "png"
    meta = png_provenance(drawn_from) if fmt == "png" else None
    try:
        return atomic_write(path, lambda p: fig.savefig(p, dpi=dpi, format=fmt, metadata=meta))
    finally:
        plt.close(fig)
