"""Where a figure came from: the command, commit and date of the run, and per row the checkpoints and episodes.

Every results file says what produced it (docs/evaluation.md, "Provenance"): a table's rows carry
``run_*`` columns (command, commit, date) and ``checkpoints`` / ``episodes_sha256``, so a row kept
from an earlier run keeps its own; the Markdown table ends with the same per row, and a PNG holds
the run's provenance in its text chunks (``png_provenance``).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import os
import shlex
import subprocess
import sys
from functools import cache
from pathlib import Path
from typing import Any

from .paths import ROOT, display_path

KEYS = ("checkpoints", "episodes_sha256", "run_command", "run_commit", "run_date")
"""The provenance columns of every results CSV, last in each row."""


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def episodes_sha256(episodes: list[dict]) -> str:
    """The hash of exactly the episodes flown (canonical JSON), so a subset or another list never passes for the full one."""
    return hashlib.sha256(json.dumps(episodes, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


@cache
def _checkpoint(path: Path, mtime_ns: int) -> str:
    import torch

    steps = int(torch.load(path, map_location="cpu", weights_only=True).get("steps", 0))
    return f"{display_path(path)} sha256={sha256_file(path)} steps={steps}"


def checkpoint_id(path: Path | str | None) -> str:
    """``checkpoints/aion-g.pt sha256=<64 hex> steps=<n>``; a reference with no checkpoint is named as such."""
    if path is None or str(path) in ("", "scripted", "oracle"):
        return str(path or "none")
    path = Path(str(path).split(":", 1)[0])  # policy specs may carry ':sampled'
    return _checkpoint(path.resolve(), path.stat().st_mtime_ns)


def checkpoints_id(*paths: Path | str | None) -> str:
    """Several checkpoints (the dual policy's two seats) in one cell, joined by ' + '."""
    return " + ".join(checkpoint_id(p) for p in paths)


@cache
def git_commit() -> str:
    """HEAD's hash, with '-dirty' when tracked files other than results and prose differ from it (a figure from
    uncommitted code or data says so; an edited README does not move a figure)."""
    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, check=True).stdout.strip()

    try:
        head = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no", "--", ".", ":(exclude)results", ":(exclude)*.md"))
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout)"
    return head + ("-dirty" if dirty else "")


def command_line(argv: list[str] | None = None) -> str:
    """The command as a user would type it again: ``python -m agents.evaluate --quick`` or ``python scripts/x.py``."""
    argv = list(sys.argv if argv is None else argv)
    head = Path(argv[0]).resolve() if argv else Path("python")
    try:
        rel = head.relative_to(ROOT)
        if rel.parts[0] in ("agents", "services", "sim", "aion_msgs"):
            mod = ".".join(rel.with_suffix("").parts).removesuffix(".__main__")
            prog = ["python", "-m", mod]
        else:
            prog = ["python", str(rel)]
    except ValueError:
        prog = [head.name]
    return shlex.join([*prog, *argv[1:]])


RUN_ENV = "AION_RUN_PROVENANCE"
"""Set by the first process of a run (``begin_run``) so the processes it starts stamp the same command, commit and date."""


@cache
def run() -> dict[str, str]:
    """The run's command, commit and start date (UTC), the same for every row it writes, in every process it started."""
    if inherited := os.environ.get(RUN_ENV):
        return dict(json.loads(inherited))
    date = dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    return {"run_command": command_line(), "run_commit": git_commit(), "run_date": date}


def begin_run() -> dict[str, str]:
    """Fix this run's provenance now, before any work (a commit made while it runs does not change it), and hand it to
    the processes it starts."""
    r = run()
    os.environ[RUN_ENV] = json.dumps(r)
    return r


def stamp(row: dict[str, Any], checkpoints: str, episodes: list[dict] | str) -> dict[str, Any]:
    """``row`` with its provenance columns: which checkpoints and episodes, and this run."""
    eps = episodes if isinstance(episodes, str) else episodes_sha256(episodes)
    return {**{k: v for k, v in row.items() if k not in KEYS}, "checkpoints": checkpoints, "episodes_sha256": eps, **run()}


def markdown(rows: list[dict[str, Any]], name_key: str = "model", group_key: str = "") -> str:
    """The provenance section closing a Markdown table: the run that wrote the file, then each row's origin."""
    r = run()
    lines = ["## Provenance", "", f"Written by `{r['run_command']}` at commit `{r['run_commit']}` on {r['run_date']}.", "",
             f"| {name_key} | {group_key + ' | ' if group_key else ''}checkpoints | episodes sha256 | command | commit | date |",
             "|---|" + ("---|" if group_key else "") + "---|---|---|---|---|"]
    for row in rows:
        group = f"{row.get(group_key, '')} | " if group_key else ""
        lines.append(f"| {row.get(name_key, '')} | {group}{row.get('checkpoints', 'unknown')} | {str(row.get('episodes_sha256', 'unknown'))[:16]} | "
                     f"`{row.get('run_command', 'unknown')}` | {str(row.get('run_commit', 'unknown'))[:12]} | {row.get('run_date', 'unknown')} |")
    return "\n".join(lines) + "\n"


def png_provenance(extra: dict[str, str] | None = None) -> dict[str, str]:
    """PNG text chunks for matplotlib's ``savefig(metadata=...)``: the run, and what the figure was drawn from."""
    r = run()
    return {"Software": "aion-stack", "Source": r["run_command"],
            "Comment": json.dumps({**r, **(extra or {})}, sort_keys=True)}


def read_png_provenance(path: Path) -> dict[str, str]:
    """The provenance a figure was saved with (tests and `make figures` read it back)."""
    from PIL import Image

    with Image.open(path) as im:
        text = dict(getattr(im, "text", {}))
    return json.loads(text["Comment"]) if "Comment" in text else {}
