"""The commands users type: --help everywhere, and tiny runs of run_stack and sweep."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

MODULES = ["services.sim", "services.perception", "services.policy", "services.flight_control", "services.monitor",
           "services.run_stack", "services.sweep", "services.dual_eval", "services.recorder", "services.replay", "services.episode_report", "services.router", "services.topology", "services.certs", "services.wire", "services.deploy",
           "aion_msgs.jsonio", "sim.stats", "agents.demo", "agents.train", "agents.imitate", "agents.evaluate",
           "agents.train_perception", "agents.eval_perception", "agents.perception_data"]


SCRIPTS = sorted(str(p.relative_to(ROOT)) for d in ("scripts", "bench") for p in (ROOT / d).glob("*.py"))


def run_entry(target: str, args: list[str], monkeypatch, capsys) -> tuple[int, str, str]:
    """An entry point run in this interpreter as ``python -m target`` (or ``python target`` for a file) would run it:
    the same __main__ code, without a fresh interpreter importing torch each time. (exit code, stdout, stderr)"""
    import runpy
    import warnings

    monkeypatch.setattr(sys, "argv", [target, *args])
    code = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # "found in sys.modules": the module was imported by an earlier case
        try:
            if target.endswith(".py"):
                runpy.run_path(str(ROOT / target), run_name="__main__")
            else:
                runpy.run_module(target, run_name="__main__", alter_sys=True)
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize("mod", MODULES)
def test_help(mod, monkeypatch, capsys):
    code, out, err = run_entry(mod, ["--help"], monkeypatch, capsys)
    assert code == 0, err
    assert "usage" in out.lower()


@pytest.mark.parametrize("script", SCRIPTS)
def test_script_help(script, monkeypatch, capsys):
    """Scripts and benchmarks print --help and do nothing else (none may run its job on --help)."""
    code, out, err = run_entry(script, ["--help"], monkeypatch, capsys)
    assert code == 0, err
    assert "usage" in out.lower() and "wrote" not in out


def test_help_from_a_fresh_interpreter():
    """One entry point started as users start it, so an import that only works inside pytest would show."""
    out = subprocess.run([sys.executable, "-m", "services.run_stack", "--help"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0 and "usage" in out.stdout.lower(), out.stderr


def test_generated_flags_document_themselves_and_take_step_budgets_as_written():
    from agents.cli import dataclass_parser
    from agents.train import TrainConfig

    ap = dataclass_parser(TrainConfig, "train", None)
    assert "Environment steps over all workers" in ap.format_help()  # the field's docstring is its --help
    assert ap.parse_args(["--total-steps", "1e7"]).total_steps == 10_000_000
    with pytest.raises(SystemExit):
        ap.parse_args(["--total-steps", "2.5"])


def test_stall_injection_bounds_name_the_fields():
    from services.flight_control import FlightConfig
    from services.perception import PerceptionConfig
    from services.policy import PolicyConfig

    for cls in (PolicyConfig, PerceptionConfig, FlightConfig):  # each service's config checks the shared fields too
        with pytest.raises(ValueError, match="stall_ms=-1"):
            cls(inject_stall_ms=-1)
        with pytest.raises(ValueError, match="stall_every_s=0"):
            cls(inject_stall_ms=100, inject_stall_every_s=0)


def test_bad_flag_value_is_a_clear_error():
    out = subprocess.run([sys.executable, "-m", "services.flight_control", "--backend", "ardupilot"], capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and "backend" in out.stderr and "pymavlink" in out.stderr


BAD_VALUES = [
    ("services.run_stack", ["--episodes", "0"], "--episodes"), ("services.run_stack", ["--inference-hz", "-5"], "--inference-hz"),
    ("services.run_stack", ["--inference-hz", "nan"], "--inference-hz"), ("services.run_stack", ["--max-steps", "-1"], "--max-steps"),
    ("services.sweep", ["--max-steps", "0"], "--max-steps"), ("services.sweep", ["--latencies-ms", "0,-5"], "--latencies-ms"),
    ("services.sweep", ["--inference-hz", "inf"], "--inference-hz"), ("services.dual_eval", ["--episodes", "-2"], "--episodes"),
    ("agents.evaluate", ["--explore-runs", "-1"], "--explore-runs"), ("agents.evaluate", ["--dual-episodes", "0"], "--dual-episodes"),
    ("agents.evaluate", ["--per-type", "151"], "--per-type"), ("agents.evaluate", ["--range-stop-m", "nan"], "--range-stop-m"),
    ("services.policy", ["--inference-hz", "nan"], "--inference-hz"), ("services.flight_control", ["--setpoint-hz", "nan"], "--setpoint-hz"),
    ("services.sim", ["--frame-hz", "nan"], "--frame-hz"), ("services.policy", ["--inject-delay-ms", "-5"], "inject_delay_ms"),
    ("services.policy", ["--inject-drop", "2"], "inject_drop"), ("services.perception", ["--inject-delay-ms", "nan"], "--inject-delay-ms"),
    ("services.policy", ["--impl", "aion", "--g-checkpoint", "nofile.pt"], "g_checkpoint"),
    ("services.sim", ["--idle-scene", "NoSuch"], "idle_scene"), ("services.sim", ["--mavlink-target", "nohostport"], "mavlink_target"),
    ("services.run_stack", ["--listen", "tcp/nohost"], "listen"), ("services.dual_eval", ["--mavlink-port", "65535"], "--mavlink-port"),
    ("services.sweep", ["--zenoh-port", "0"], "--zenoh-port"),
]


@pytest.mark.parametrize("case", range(len(BAD_VALUES)), ids=[f"{m}{a}" for m, a, _ in BAD_VALUES])
def test_bad_values_are_one_usage_line_at_parse_time(case, monkeypatch, capsys):
    """Refused before anything starts: exit 2, the option named with the value and what is allowed, no traceback."""
    mod, args, field = BAD_VALUES[case]
    monkeypatch.chdir(ROOT)
    code, _, err = run_entry(mod, args, monkeypatch, capsys)
    last = err.strip().splitlines()[-1]
    assert code == 2 and "Traceback" not in err, err[-1500:]
    assert field in last and args[-1].split(",")[-1] in last and any(w in last for w in ("must be", "finite", "no such", "unknown")), last


def test_defaults_resolve_from_the_package_not_the_working_directory(tmp_path, monkeypatch):
    from services.policy import AION_G_STACK, PolicyConfig, resolve_impl

    monkeypatch.chdir(tmp_path)  # nothing named checkpoints/ here
    assert resolve_impl("auto") == "aion" and Path(PolicyConfig(impl="aion").g_checkpoint).is_file()
    assert Path(PolicyConfig().e_checkpoint).is_file()
    import services.policy as P

    monkeypatch.setattr(P, "AION_G_STACK", str(tmp_path / "gone.pt"))  # auto never falls back to the scripted pilot silently
    with pytest.raises(ValueError, match="gone.pt is missing.*--impl scripted"):
        resolve_impl("auto")
    assert Path(AION_G_STACK).is_file()


def test_run_stack_tiny(tmp_path):
    out = subprocess.run([sys.executable, "-m", "services.run_stack", "--episodes", "1", "--max-steps", "4", "--out", str(tmp_path), "--ns", "aiontest",
                          "--record", "--perception", "learned"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    # pixels alone: the sim sent no ground truth and perception counted none reaching it
    assert "perception learned: 0 frame(s) with ground truth reached it" in out.stdout
    assert json.loads((tmp_path / "summary.json").read_text())["perception"] == "learned"
    assert "SR" in out.stdout and "latency frame_to_setpoint" in out.stdout
    assert "Zenoh tcp/127.0.0.1:17447; MAVLink udp 127.0.0.1:14640 (a swapped-in flight control: 14641)" in out.stdout  # beside zenohd's and PX4 SITL's ports
    data = json.loads((tmp_path / "episodes.json").read_text())
    assert len(data["episodes"]) == 1 and (tmp_path / "latency.csv").exists()
    lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 1 and json.loads(lines[0])["target"] == data["episodes"][0]["target"]
    assert json.loads((tmp_path / "summary.json").read_text())["ending"] == "done"
    # --record: every key in the MCAP, Foxglove's channels beside, counts as the monitor heard them, a report per episode
    from mcap.reader import make_reader

    from services.recording import messages

    rec = next((tmp_path / "logs").glob("recording-*.mcap"))
    with open(rec, "rb") as f:
        summary = make_reader(f).get_summary()
    names = {ch.topic: (summary.schemas[ch.schema_id].name if ch.schema_id else '') for ch in summary.channels.values()}
    assert {names[t] for t in ("/camera/rgb", "/camera/depth", "/tf", "/drone/pose", "/drone/trajectory", "/camera/detections", "/scene")} == {
        "foxglove.RawImage", "foxglove.FrameTransform", "foxglove.PoseInFrame", "foxglove.PosesInFrame", "foxglove.ImageAnnotations",
        "foxglove.SceneUpdate"}
    by_topic = {ch.topic: summary.statistics.channel_message_counts.get(i, 0) for i, ch in summary.channels.items()}
    assert by_topic["/mavlink/tx/SET_POSITION_TARGET_LOCAL_NED"] > 20 and by_topic["/mavlink/rx/LOCAL_POSITION_NED"] > 20  # the tap, both ways
    counts = {}
    for r in messages(rec):
        counts[r.topic] = counts.get(r.topic, 0) + 1
    latency = json.loads((tmp_path / "latency.json").read_text())
    assert counts["/policy/action"] == latency["frame_to_action"]["n"] == 4
    assert counts["/perception/features"] >= latency["frame_to_features"]["n"] > 0 and counts["/sim/result"] == 1
    assert "episode reports:" in out.stdout and (tmp_path / "logs" / f"{rec.stem}-episodes" / "episode-1.png").is_file()


def start_run_stack(tmp_path, *args):
    """run_stack as a user starts it, read line by line until the stack is up; the services' pids from that line."""
    import re
    import select

    from services.common import free_port

    proc = subprocess.Popen([sys.executable, "-m", "services.run_stack", "--impl", "scripted", "--out", str(tmp_path), "--ns", f"aion{os.getpid()}",
                             "--zenoh-port", str(free_port()), "--mavlink-port", str(free_port()), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    t_end, seen = time.monotonic() + 120, ""
    while time.monotonic() < t_end and "stack up in" not in seen:
        if select.select([proc.stdout], [], [], 1.0)[0]:
            seen += proc.stdout.readline()
        assert proc.poll() is None, seen + proc.stderr.read()
    pids = {n: int(p) for n, p in re.findall(r"(\S+-\d) \(pid (\d+)\)", seen)}
    assert set(pids) == {"sim-1", "perception-1", "policy-1", "flight_control-1"}, seen
    return proc, pids


def gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_run_stack_stops_everything_on_each_signal_and_keeps_what_it_flew(tmp_path, sig):
    proc, pids = start_run_stack(tmp_path, "--episodes", "3", "--max-steps", "30")
    time.sleep(2.0)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err, err[-2000:]
    assert "interrupted after" in out and "SR" in out
    assert all(gone(p) for p in pids.values()), {n: p for n, p in pids.items() if not gone(p)}
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["ending"] == "interrupted" and summary["asked"] == 3
    assert len((tmp_path / "episodes.jsonl").read_text().splitlines()) == summary["episodes"]


@pytest.mark.parametrize("victim", ["perception-1", *(pytest.param(v, marks=pytest.mark.slow) for v in ("sim-1", "policy-1", "flight_control-1"))])
def test_run_stack_names_a_service_that_dies_within_two_seconds(tmp_path, victim):
    proc, pids = start_run_stack(tmp_path, "--episodes", "2", "--max-steps", "60")
    time.sleep(3.0)
    os.kill(pids[victim], signal.SIGKILL)
    t_kill = time.monotonic()
    line = ""
    while "died" not in line and time.monotonic() - t_kill < 30:
        line = proc.stdout.readline()
    reported_s = time.monotonic() - t_kill
    out, err = proc.communicate(timeout=60)
    assert f"service {victim} died (exit code -9)" in line and reported_s < 2.0, (line, reported_s)
    assert proc.returncode == 3 and "Traceback" not in err, err[-2000:]
    assert json.loads((tmp_path / "summary.json").read_text())["died"] == victim
    last = json.loads((tmp_path / "episodes.jsonl").read_text().splitlines()[-1])
    assert last["reason"] == f"service {victim} died (exit code -9)" and not last["success"]
    assert all(gone(p) for p in pids.values())


def test_run_stack_restarts_a_killed_service_and_flies_on(tmp_path):
    """--restart on-failure: perception killed mid-episode is started again, the episode ends on its own, exit 0."""
    proc, pids = start_run_stack(tmp_path, "--episodes", "1", "--max-steps", "24", "--restart", "on-failure")
    time.sleep(3.0)
    os.kill(pids["perception-1"], signal.SIGKILL)
    out, err = proc.communicate(timeout=180)
    assert proc.returncode == 0 and "Traceback" not in err, out[-2000:] + err[-2000:]
    assert "service perception-1 died (exit code -9); restarting it as perception-2" in out
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["ending"] == "done" and [(r["service"], r["as"]) for r in summary["restarts"]] == [("perception-1", "perception-2")]
    row = json.loads((tmp_path / "episodes.jsonl").read_text().splitlines()[-1])
    assert row["reason"] in ("timeout", "done") and row["restarts"] == ["service perception-1 died (exit code -9); restarted as perception-2"]
    assert all(gone(p) for p in pids.values())


def test_sweep_tiny(tmp_path):
    out = subprocess.run([sys.executable, "-m", "services.sweep", "--latencies-ms", "0,300", "--episodes", "1", "--max-steps", "4", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    pts = json.loads((tmp_path / "sweep.json").read_text())["points"]
    assert [p["delay_ms"] for p in pts] == [0.0, 300.0]
    # Lockstep latencies are sim time, named so; the delay is applied once: at most one frame period (100 ms), one tick
    # (25 ms) and one setpoint period (50 ms) beyond it, never twice and never dropped
    assert "e2e_p50_ms" not in pts[0] and pts[0]["sim_e2e_p50_ms"] < 175
    assert 300 <= pts[1]["sim_e2e_p50_ms"] <= 300 + 175, pts[1]
    assert (tmp_path / "sweep_metrics.png").stat().st_size > 1000 and (tmp_path / "sweep_latency.png").exists()


def test_dual_eval_tiny(tmp_path):
    """Table 5 through the stack: the shipped AION-g behind the AION-e seat, one house, a few actions per episode."""
    out = subprocess.run([sys.executable, "-m", "services.dual_eval", "--impls", "aion,aion+scripted-explorer,aion+shield+learned", "--episodes", "1", "--max-steps", "3", "--houses", "Ihlen",
                          "--out", str(tmp_path), "--logs", str(tmp_path / "logs")], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    data = json.loads((tmp_path / "table5.json").read_text())
    assert {r["house"] for r in data["rows"]} == {"Ihlen"} and len(data["rows"]) >= 1
    assert "scripted explorer & AION-g" in data["overall_sr"] and len(data["overall_sr"]) == 3 and "CR (collision rate)" in (tmp_path / "table5.md").read_text()
    (shielded,) = data["shield"].values()  # the judge's veto counts, for the shielded pairing alone
    assert set(shielded) == {"vetoes", "false_vetoes", "needless_vetoes"} and 0 <= shielded["needless_vetoes"] <= shielded["false_vetoes"] <= shielded["vetoes"]
    log = (tmp_path / "logs" / "aion+scripted-explorer" / "policy-1.log").read_text()
    assert "scripted explorer stands in" in log
    from agents.provenance import sha256_file

    seats = {r["impl"]: r["checkpoints"] for r in data["rows"]}  # each row names both seats with their hashes
    g_sha, e_sha = sha256_file(ROOT / "checkpoints" / "aion-g-seat.pt"), sha256_file(ROOT / "checkpoints" / "aion-e.pt")
    assert seats["aion"].startswith("checkpoints/aion-e.pt sha256=" + e_sha) and g_sha in seats["aion"]
    assert seats["aion+scripted-explorer"].startswith("scripted + checkpoints/aion-g-seat.pt sha256=" + g_sha)
    assert "checkpoints/perception/detector-18-4.pt sha256=" in seats["aion+shield+learned"]  # flown on the learned detector
    assert "## Provenance" in (tmp_path / "table5.md").read_text()


def test_evaluate_table4_tiny(tmp_path):
    """Exploration table with no checkpoints: the scripted explorer row, FCR and CR per held-out house."""
    short = ["--explore-runs", "1", "--explore-steps", "20"]  # the paper's 150 steps a run cost minutes here
    out = subprocess.run([sys.executable, "-m", "agents.evaluate", "--tables", "4", *short, "--checkpoints", str(tmp_path / "none"),
                          "--out", str(tmp_path), "--jobs", "2"], capture_output=True, text=True, timeout=300)  # two rows, two spawned processes
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    md = (tmp_path / "table4_quick.md").read_text()  # fewer runs than the paper's 5: never over the committed table4.*
    assert not (tmp_path / "table4.md").exists()
    assert "20 steps, target absent" in md and "scripted explorer" in md and "FCR" in md and all(h in md for h in ("Chemistry", "Beechwood", "Ihlen"))
    assert "dynamic mode" in md and "held 0.5 s" in md  # the paper's IsaacSim protocol by default
    assert "e_fcr_min=nan" in out.stdout.strip().splitlines()[-1]
    csv_path = tmp_path / "table4_quick.csv"
    rows = list(csv.DictReader(csv_path.open()))
    for r in rows:
        if r["model"].startswith("oracle"):
            r["fcr"] = "1.5"  # a row --only does not name must come back untouched
    with csv_path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    out = subprocess.run([sys.executable, "-m", "agents.evaluate", "--tables", "4", "--only", "scripted-explorer", "--explore-runs", "1",
                          "--checkpoints", str(tmp_path / "none"), "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 1 and "--explore-steps 150" in out.stderr and "runs of [20] steps" in out.stderr  # no mixed budgets in one table
    out = subprocess.run([sys.executable, "-m", "agents.evaluate", "--tables", "4", "--only", "scripted-explorer", *short,
                          "--checkpoints", str(tmp_path / "none"), "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert "oracle explorer" not in out.stderr  # not flown again
    again = list(csv.DictReader(csv_path.open()))
    run_keys = ("run_command", "run_date", "run_commit")

    def figures(rr):
        return [{k: v for k, v in r.items() if k not in run_keys} for r in rr]

    assert figures(again) == figures(rows)  # the scripted rows flown again, in this process, give the same numbers (seeded), in place
    for old, new in zip(rows, again, strict=True):  # each row names the run it came from: the re-flown ones this run, the kept ones theirs
        flown = new["model"].startswith("scripted")
        assert ("--only scripted-explorer" in new["run_command"]) == flown and (new == old) == (not flown)
    assert "| oracle explorer (privileged: true map and pose; upper reference) | 1.5 |" in (tmp_path / "table4_quick.md").read_text()
    out = subprocess.run([sys.executable, "-m", "agents.evaluate", "--tables", "4", "--only", "mjo", "--checkpoints", str(tmp_path / "none"),
                          "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and "names no Table 4 row" in out.stdout and list(csv.DictReader(csv_path.open())) == again


def test_dual_eval_seats_another_aion_g(tmp_path):
    """--g-checkpoint puts another AION-g in the goal seat of the aion pairings only, and names it in the label."""
    from services.dual_eval import g_path, label, policy_args

    ck = "runs/x/aion-g-dynamic.pt"
    assert policy_args("aion", ck)[-2:] == ["--g-checkpoint", ck] and "--g-checkpoint" not in policy_args("mjo", ck)
    assert g_path("aion+scripted-explorer", ck) == Path(ck) and g_path("mjo", ck) == ROOT / "checkpoints" / "mjo.pt"  # from the package
    assert label("aion", ck).endswith("& AION-g (aion-g-dynamic)") and label("aion").endswith("& AION-g")
    assert "--done-gate" in policy_args("aion+done-gate") and "--done-gate" not in policy_args("aion+scripted-explorer")
    assert label("mjo+done-gate").endswith("& MJO + Done gate") and label("aion+scripted-explorer+done-gate").startswith("scripted explorer &")
    assert policy_args("aion+paper-handover")[-2:] == ["--switch-window", "0"] and "--switch-window" not in policy_args("aion")
    assert label("aion+paper-handover").endswith("& AION-g, hand-over on any 2 detections")
    out = subprocess.run([sys.executable, "-m", "services.dual_eval", "--g-checkpoint", str(tmp_path / "nope.pt")], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "--g-checkpoint" in out.stderr and "no such file" in out.stderr
    assert policy_args("aion+map-explorer")[:4] == ["--impl", "aion", "--e-checkpoint", str(ROOT / "checkpoints/ablations/aion-e-egocentric-map.pt")]
    assert label("aion+map-explorer").startswith("AION-e with f_map &")
    out = subprocess.run([sys.executable, "-m", "services.dual_eval", "--impls", "aion+map-explorer+scripted-explorer"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "one explorer at most" in out.stderr
    assert label("aion+shield+guided").endswith(", shield in flight control, guided")
    out = subprocess.run([sys.executable, "-m", "services.dual_eval", "--impls", "aion+guided"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "+guided and +shield-aware only with +shield" in out.stderr
    assert label("aion+shield+shield-aware").endswith(", shield in flight control, seats shield-aware")
    assert "--shield-aware" in policy_args("aion+shield+shield-aware") and "--shield-aware" not in policy_args("aion+shield")


def test_stack_flies_the_dynamic_mode_aion_g():
    """The policy service's aion goal seat is the shipped (gate-trained) AION-g fine-tuned in the dynamic mode and taught the seat's task, not the 0.15 m one."""
    import torch

    from agents.aion_policy import AionPolicy
    from services.policy import AION_G_STACK, PolicyConfig, resolve_impl

    assert PolicyConfig(impl="aion").g_checkpoint == AION_G_STACK and PolicyConfig(impl="mjo").g_checkpoint == str(ROOT / "checkpoints" / "mjo.pt")
    assert resolve_impl("auto") == "aion" and resolve_impl("ssnet") == "ssnet"
    data = torch.load(AION_G_STACK, weights_only=True)
    assert data["train"]["policy"] == "g" and data["train"]["motion"] == "dynamic" and data["imitation"]["motion"] == "dynamic"
    assert data["imitation"]["student_from"] == "checkpoints/aion-g-dynamic.pt" and data["imitation"]["student_steps"] > 585_764
    assert data["train"]["done_gate"] and AionPolicy(AION_G_STACK).done_gate, "trained under the Done gate, so flown with it"


def test_policy_service_done_gate_reaches_the_goal_seat_only():
    """--done-gate on the policy service's command line gates the goal policy's Done, not the explorer's."""
    from agents.cli import parse_dataclass
    from services.policy import PolicyConfig, make_policy

    cfg = parse_dataclass(PolicyConfig, "policy", None, ["--impl", "mjo", "--done-gate"])
    dual = make_policy(cfg.impl, cfg.g_checkpoint, cfg.e_checkpoint, cfg.done_gate)
    assert cfg.done_gate and dual.goal.done_gate and not getattr(dual.explore, "done_gate", False)
    plain = parse_dataclass(PolicyConfig, "policy", None, ["--impl", "mjo"])
    assert not make_policy(plain.impl, plain.g_checkpoint, plain.e_checkpoint, plain.done_gate).goal.done_gate


def test_policy_service_range_stop_reaches_the_goal_seat_with_the_measured_range():
    """--range-stop-m sets the goal seat's range stop (off by default, refused below 0), and the
    policy service hands the perception's target_range_m to the policy as an observation."""
    import numpy as np

    from agents.cli import parse_dataclass
    from aion_msgs import Features, Header
    from services.policy import PolicyConfig, make_policy, obs_of

    cfg = parse_dataclass(PolicyConfig, "policy", None, ["--impl", "aion", "--range-stop-m", "1.2"])
    dual = make_policy(cfg.impl, cfg.g_checkpoint, cfg.e_checkpoint, cfg.done_gate, cfg.switch_window, cfg.range_stop_m)
    assert dual.goal.range_stop_m == 1.2 and not getattr(dual.explore, "range_stop_m", 0.0)
    assert PolicyConfig(impl="aion").range_stop_m == 0.0
    with pytest.raises(ValueError, match="range_stop_m=-0.5"):
        PolicyConfig(impl="aion", range_stop_m=-0.5)
    f = Features(header=Header(seq=0, stamp_ns=0, source="t"), episode_id=1, frame_seq=0, frame_stamp_ns=0, target_class="Mug",
                 f_dist=np.ones(30, np.float32), f_roi=np.zeros(4, np.float32), f_bbox=np.zeros(6, np.float32), f_semantic=np.zeros(9, np.float32),
                 target_detected=True, detection_count=1, altitude_m=1.2, target_range_m=1.1)
    assert obs_of(f, np.zeros(384, np.float32))["target_range_m"][0] == pytest.approx(1.1)


def test_dual_eval_keeps_the_pairings_not_flown_again(tmp_path):
    """Re-flying one pairing replaces its rows in place and keeps the others, only when the episode list is the same."""
    from services.dual_eval import merge_earlier

    def rows(pairing: str, success: bool) -> list[dict]:
        return [{"pairing": pairing, "house": "Ihlen", "target": "Laptop", "success": success}]

    flown = {"per_target": 2, "max_steps": 150, "seed": 0, "houses": ["Chemistry", "Beechwood", "Ihlen"]}
    earlier = tmp_path / "table5.json"
    earlier.write_text(json.dumps({"rows": rows("A", True) + rows("B", False) + rows("C", True), "per_target": 2, "max_steps": 150}))
    merged = merge_earlier(rows("B", True) + rows("D", False), earlier, flown)
    assert [(r["pairing"], r["success"]) for r in merged] == [("A", True), ("B", True), ("C", True), ("D", False)]
    assert merge_earlier(rows("B", True), earlier, flown | {"max_steps": 80}) == rows("B", True)  # another episode list: nothing kept
    assert merge_earlier(rows("B", True), tmp_path / "none.json", flown) == rows("B", True)


def test_policy_service_switch_window_reaches_the_dual_policy():
    """--switch-window sets the hand-over rule (0: the paper's any two); a negative one is a usage error naming it."""
    from agents.cli import parse_dataclass
    from agents.dual import SWITCH_WINDOW_DECISIONS
    from services.policy import PolicyConfig, make_policy

    for argv, window in (([], SWITCH_WINDOW_DECISIONS), (["--switch-window", "0"], 0), (["--switch-window", "5"], 5)):
        cfg = parse_dataclass(PolicyConfig, "policy", None, ["--impl", "scripted", *argv])
        assert make_policy(cfg.impl, switch_window=cfg.switch_window).switch_window == window
    out = subprocess.run([sys.executable, "-m", "services.policy", "--switch-window", "-1"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "switch_window=-1" in out.stderr


def test_guard_reaches_both_trained_seats_of_the_policy_service():
    """--guard-m guards the explorer and the goal seat (off by default, refused below 0); the dual_eval
    pairing '+guard' passes the calibrated reach and is labelled apart."""
    from agents.aion_policy import GUARD_AHEAD_M
    from agents.cli import parse_dataclass
    from services.dual_eval import label, policy_args
    from services.policy import PolicyConfig, make_policy

    cfg = parse_dataclass(PolicyConfig, "policy", None, ["--impl", "aion", "--guard-m", "0.8"])
    dual = make_policy(cfg.impl, cfg.g_checkpoint, cfg.e_checkpoint, cfg.done_gate, cfg.switch_window, cfg.range_stop_m, cfg.guard_m)
    assert dual.explore.guard_m == dual.goal.guard_m == 0.8
    plain = make_policy("aion", PolicyConfig(impl="aion").g_checkpoint, "checkpoints/aion-e.pt")
    assert PolicyConfig(impl="aion").guard_m == 0.0 and plain.explore.guard_m == plain.goal.guard_m == 0.0
    with pytest.raises(ValueError, match="guard_m=-0.5"):
        PolicyConfig(impl="aion", guard_m=-0.5)
    args = policy_args("aion+guard+range-stop")
    assert args[args.index("--guard-m") + 1] == str(GUARD_AHEAD_M) and "--guard-m" not in policy_args("aion")
    assert label("aion+guard").endswith(", trained seats with the forward guard") and "guard" not in label("aion")


def test_policy_service_guard_turns_away_from_a_wall_and_counts_it():
    """Over a real Zenoh session, the guarded policy service answers Features whose f_dist shows a wall
    0.4 m ahead with the explorer's next choice instead of its Forward, and counts the veto for Health;
    with the way clear it flies Forward."""
    import dataclasses

    import numpy as np

    from aion_msgs import Features, Header
    from aion_msgs import keys as K
    from services.common import Node, free_port
    from services.policy import PolicyConfig, PolicyService
    from sim.drone import FORWARD, TURN_LEFT
    from tests.helpers import forward_then_left_net, publish_and_step

    cfg = PolicyConfig(impl="aion", guard_m=1.056, connect="", listen=f"tcp/127.0.0.1:{free_port()}", ns="policyguardtest", action_hold_s=0.0,
                       inference_hz=0.0)
    wall = Features(header=Header(seq=0, stamp_ns=0, source="perception-1"), episode_id=1, frame_seq=0, frame_stamp_ns=0, target_class="Laptop",
                    f_dist=np.full(30, 0.4 / 3.0, np.float32), f_roi=np.zeros(4, np.float32), f_bbox=np.zeros(6, np.float32),
                    f_semantic=np.zeros(9, np.float32), target_detected=False, detection_count=0, altitude_m=1.2, rgb=np.zeros((64, 64, 3), np.uint8))
    with Node("policy", cfg) as node:
        svc = PolicyService(cfg, node)
        svc.policy.explore.net = forward_then_left_net(n_actions=5)

        def answer(f: Features):  # noqa: ANN202
            return publish_and_step(node, svc, K.features(cfg.ns), f)

        a = answer(wall)
        assert a is not None and a.action == TURN_LEFT and a.policy == "aion-e" and node.counters["forward_guard_vetoes"] == 1
        clear = dataclasses.replace(wall, header=Header(seq=1, stamp_ns=0, source="perception-1"), frame_seq=1, frame_stamp_ns=1,
                                    f_dist=np.ones(30, np.float32))
        a = answer(clear)
        assert a is not None and a.action == FORWARD and node.counters["forward_guard_vetoes"] == 1


def test_shield_aware_policy_turns_after_a_forward_the_shield_held_back():
    """--shield-aware: a seat preferring Forward asks it, flight control's setpoints for it fly nothing (stopped),
    so the next decision masks Forward and turns; after the turn, and after a Forward that flew, Forward again."""
    import dataclasses
    import time

    import numpy as np

    from aion_msgs import Features, Header, VelocitySetpoint
    from aion_msgs import keys as K
    from services.common import Node, free_port
    from services.policy import PolicyConfig, PolicyService
    from sim.drone import FORWARD, TURN_LEFT
    from tests.helpers import forward_then_left_net, publish_and_step

    cfg = PolicyConfig(impl="aion", shield_aware=True, connect="", listen=f"tcp/127.0.0.1:{free_port()}", ns="policyawaretest",
                       action_hold_s=0.0, inference_hz=0.0)
    clear = Features(header=Header(seq=0, stamp_ns=0, source="perception-1"), episode_id=1, frame_seq=0, frame_stamp_ns=0, target_class="Laptop",
                     f_dist=np.ones(30, np.float32), f_roi=np.zeros(4, np.float32), f_bbox=np.zeros(6, np.float32),
                     f_semantic=np.zeros(9, np.float32), target_detected=False, detection_count=0, altitude_m=1.2, rgb=np.zeros((64, 64, 3), np.uint8))
    with Node("policy", cfg) as node:
        svc = PolicyService(cfg, node)
        svc.policy.explore.net = forward_then_left_net(n_actions=5)

        def flown(seq: int, asked_m_s: float, forward_m_s: float) -> None:
            for k in range(10):
                node.publish(K.setpoints(cfg.ns), VelocitySetpoint(Header(seq=k, stamp_ns=0, source="flight_control-1"), forward_m_s, 0.0, 0.0, 0.0, seq, seq,
                                                                   "stopped" if forward_m_s < asked_m_s else "", asked_m_s))
            t0 = time.monotonic()
            while svc.flown_m_s[0] < 10 * asked_m_s - 1e-6 and time.monotonic() - t0 < 2.0:
                svc.step()
                time.sleep(0.005)

        def answer(seq: int) -> int:
            a = publish_and_step(node, svc, K.features(cfg.ns), dataclasses.replace(
                clear, header=Header(seq=seq, stamp_ns=0, source="perception-1"), frame_seq=seq, frame_stamp_ns=seq))
            assert a is not None and a.frame_seq == seq
            return a.action

        assert answer(0) == FORWARD
        flown(0, 0.8, 0.0)  # the shield stopped it
        assert answer(1) == TURN_LEFT and node.counters["forwards_held_back"] == 1 and node.counters["held_back_vetoes"] == 1
        flown(1, 0.0, 0.0)  # a turn asks no forward speed
        assert answer(2) == FORWARD
        flown(2, 0.8, 0.8)  # flown as asked
        assert answer(3) == FORWARD and node.counters["forwards_held_back"] == 1


def test_run_stack_refuses_a_port_in_use_in_one_line():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        out = subprocess.run([sys.executable, "-m", "services.run_stack", "--zenoh-port", str(port)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and f"--zenoh-port {port}: already in use" in out.stderr.strip().splitlines()[-1]
