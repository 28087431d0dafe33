"""Where the repository's own files are: defaults resolve from the package, never the working directory."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CHECKPOINTS = ROOT / "checkpoints"
EPISODES = ROOT / "data" / "episodes"
RESULTS = ROOT / "results"


def display_path(path: Path | str) -> str:
    """A path as tables and logs print it: relative to the repository when inside it."""
    p = Path(path).resolve()
    try:
        return str(p.relative_to(ROOT))
    except ValueError:
        return str(p)
