"""Jobs in spawned processes end with their parent: no orphan keeps flying after SIGTERM or Ctrl-C."""

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agents.parallel import map_spawned

ROOT = Path(__file__).resolve().parent.parent


def test_results_come_back_in_order_in_process_and_spawned():
    calls = [(2, 3), (3, 2), (5, 1)]
    assert map_spawned(pow, calls, jobs=1) == map_spawned(pow, calls, jobs=2) == [8, 9, 5]


def children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(d.name))
    return out


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_ends_the_workers_with_the_parent(sig):
    code = "import time\nfrom agents.parallel import map_spawned\nmap_spawned(time.sleep, [(60,), (60,), (60,)], 2)\n"
    parent = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end and len([c for c in children(parent.pid) if "spawn_main" in Path(f"/proc/{c}/cmdline").read_text()]) < 2:
        time.sleep(0.2)
    workers = [c for c in children(parent.pid) if "spawn_main" in Path(f"/proc/{c}/cmdline").read_text()]
    assert len(workers) == 2
    parent.send_signal(sig)
    parent.wait(30)
    time.sleep(0.5)
    alive = [w for w in workers if Path(f"/proc/{w}").exists() and "Z" not in (Path(f"/proc/{w}/stat").read_text().rsplit(")", 1)[1].split()[0])]
    assert not alive, f"workers {alive} outlived their parent"
    assert parent.returncode != 0 and "KeyboardInterrupt" in parent.stderr.read()


def test_jobs_run_as_ray_tasks_in_order_with_the_runs_provenance(monkeypatch):
    pytest.importorskip("ray")
    import json

    from agents.provenance import RUN_ENV, run

    stamp = {"run_command": "python -m agents.evaluate --ray auto", "run_commit": "abc", "run_date": "2026-12-23T00:00:00Z"}
    monkeypatch.setenv(RUN_ENV, json.dumps(stamp))
    assert map_spawned(json.dumps, [(8,), ([9],), ({"a": 5},)], jobs=2, ray="auto") == ["8", "[9]", '{"a": 5}']
    assert map_spawned(run, [(), ()], jobs=2, ray="auto") == [stamp, stamp]  # every task stamps the run that asked for it
