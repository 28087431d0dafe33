"""Training on a local Ray cluster: the same entry point, checkpoints, a killed worker replaced, Ctrl-C, resume."""

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agents.train import TrainConfig, load_checkpoint

pytest.importorskip("ray")


def _wait(pred, what: str, timeout_s: float = 240.0):  # noqa: ANN001, ANN202
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if (v := pred()) is not None:
            return v
        time.sleep(0.5)
    raise TimeoutError(what)


def _pids(log: Path) -> list[tuple[int, int]]:
    """(rank, pid) of every worker the run started, in order."""
    out = []
    for line in log.read_text().splitlines():
        if line.startswith("worker ") and ": pid " in line:
            rank, pid = line.removeprefix("worker ").split(": pid ")
            out.append((int(rank), int(pid)))
    return out


def _steps(out: Path) -> int:
    try:
        with open(out / "progress.csv", newline="") as f:
            return max((int(r["steps"]) for r in csv.DictReader(f)), default=0)
    except FileNotFoundError:
        return 0


def test_a_ray_run_trains_replaces_a_killed_worker_stops_on_ctrl_c_and_resumes(tmp_path):
    out, log = tmp_path / "run", tmp_path / "log.txt"
    cmd = [sys.executable, "-m", "agents.train", "--policy", "g", "--ray", "auto", "--workers", "2", "--rollout", "16",
           "--checkpoint-every", "100", "--out", str(out)]
    with open(log, "w") as f:
        proc = subprocess.Popen([*cmd, "--total-steps", "300"], stdout=f, stderr=subprocess.STDOUT)
    try:
        pids = _wait(lambda: p if len(p := _pids(log)) >= 2 else None, "two workers")
        _wait(lambda: _steps(out) if _steps(out) >= 40 else None, "training under way")
        os.kill(dict(pids)[1], signal.SIGKILL)  # the worker dies mid-run
        assert proc.wait(timeout=300) == 0, log.read_text()[-3000:]
    finally:
        proc.kill()
    text = log.read_text()
    assert "worker 1 lost" in text and "1 worker(s) lost and replaced" in text, text[-3000:]
    restarted = [pid for rank, pid in _pids(log) if rank == 1]
    assert len(restarted) == 2 and restarted[0] != restarted[1]
    first = load_checkpoint(out / "checkpoint.pt")
    assert first["steps"] >= 300 and first["train"]["ray"] == "auto"

    with open(log, "w") as f:  # resume, then Ctrl-C before the budget: the checkpoint keeps what was done
        proc = subprocess.Popen([*cmd, "--total-steps", "100000"], stdout=f, stderr=subprocess.STDOUT)
    try:
        _wait(lambda: _steps(out) if _steps(out) >= first["steps"] + 40 else None, "the resumed run under way")
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=120) == 0, log.read_text()[-3000:]
    finally:
        proc.kill()
    assert f"resuming from {out / 'checkpoint.pt'} at {first['steps']} steps" in log.read_text()
    second = load_checkpoint(out / "checkpoint.pt")
    assert first["steps"] + 40 <= second["steps"] < 100000


def test_a_bad_ray_address_is_refused_at_parse_time():
    with pytest.raises(ValueError, match="ray='nowhere': 'auto'"):
        TrainConfig(ray="nowhere")
