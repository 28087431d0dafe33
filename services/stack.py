"""Starting, driving and stopping the four services as separate processes.

Used by ``make run-stack`` (services.run_stack), ``make sweep`` and the
integration tests. Processes are started with subprocess (never forked after
a Zenoh session exists) on free loopback ports, in their own namespace.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from aion_msgs import EpisodeCommand, EpisodeResult, Health
from aion_msgs import keys as K

from .common import Node, ServiceConfig, free_port

log = logging.getLogger("aion.stack")
ROLES = ("sim", "perception", "policy", "flight_control")


@dataclass
class StackSpec:
    """How to start one stack; ``extra`` adds flags per role (e.g. injected latency)."""

    ns: str = field(default_factory=lambda: f"aion{os.getpid()}")
    zenoh_port: int = field(default_factory=free_port)
    mavlink_port: int = field(default_factory=free_port)
    extra: dict[str, list[str]] = field(default_factory=dict)
    log_dir: Path | None = None
    clock: str = "wall"
    """wall or sim (lockstep) for every service."""

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.zenoh_port}"

    def argv(self, role: str, instance: str | None = None) -> list[str]:
        base = [sys.executable, "-m", f"services.{role}", "--ns", self.ns, "--instance", instance or f"{role}-1", "--clock", self.clock]
        if role == "sim":
            base += ["--listen", self.endpoint, "--mavlink-target", f"127.0.0.1:{self.mavlink_port}"]
        else:
            base += ["--connect", self.endpoint]
        if role == "flight_control":
            base += ["--mavlink-url", f"udpin://127.0.0.1:{self.mavlink_port}"]
        return base + list(self.extra.get(role, []))


class ServiceDied(RuntimeError):
    """A service the stack started exited while the stack was in use: which, its exit code, the end of its log."""

    def __init__(self, name: str, returncode: int, log_tail: str) -> None:
        self.name, self.returncode, self.log_tail = name, returncode, log_tail
        super().__init__(f"service {name} died (exit code {returncode})")


class Stack:
    """The four services plus a driver session. Use as a context manager."""

    def __init__(self, spec: StackSpec | None = None) -> None:
        self.spec = spec or StackSpec()
        self.procs: dict[str, subprocess.Popen] = {}
        self.node: Node | None = None
        self._sim_health: Any = None
        self._sim_counters: dict[str, int] = {}

    def start_role(self, role: str, instance: str | None = None) -> subprocess.Popen:
        name = instance or f"{role}-1"
        out: Any = subprocess.DEVNULL
        if self.spec.log_dir is not None:
            self.spec.log_dir.mkdir(parents=True, exist_ok=True)
            out = open(self.spec.log_dir / f"{name}.log", "ab")  # noqa: SIM115 - owned by the process
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}
        proc = subprocess.Popen(self.spec.argv(role, instance), stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        self.procs[name] = proc
        return proc

    def start(self, timeout_s: float = 60.0) -> None:
        self.start_role("sim")
        _wait_port(self.spec.zenoh_port, timeout_s, self.procs["sim-1"])
        self.node = Node("driver", ServiceConfig(instance="driver", ns=self.spec.ns, connect=self.spec.endpoint, log_level="WARNING"))
        self._sim_health = self.node.session.declare_subscriber(K.health("sim", "*", self.spec.ns), zenoh.handlers.RingChannel(1))  # latest only: a full FIFO would block the session
        for role in ROLES[1:]:
            self.start_role(role)
        self.wait_alive(ROLES, timeout_s)
        self.wait_offboard(timeout_s)

    def wait_offboard(self, timeout_s: float) -> None:
        """Until the vehicle reports armed and OFFBOARD (flight control's handshake takes ~2 s)."""
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            c = self.sim_counters()
            if c.get("vehicle_armed") and c.get("vehicle_offboard"):
                return
            time.sleep(0.05)
        raise TimeoutError(f"the vehicle was not armed in OFFBOARD after {timeout_s} s (logs: {self.spec.log_dir})")

    def sim_counters(self) -> dict[str, int]:
        """The sim's counters in its latest Health (1 Hz): vehicle state, and in lockstep how often it went
        on without a service (lockstep_left: killed; lockstep_timeouts: alive but silent)."""
        assert self.node is not None and self._sim_health is not None
        while (s := self._sim_health.try_recv()) is not None:
            h = self.node.decode(str(s.key_expr), Health, s.payload.to_bytes())
            if h is not None:
                self._sim_counters = dict(h.counters)
        return self._sim_counters

    def wait_alive(self, names: Sequence[str], timeout_s: float) -> None:
        """Until each of ``names`` is alive: a role (any instance of it) or an instance started here
        (that one: policy-2 beside a running policy-1 needs its own wait)."""
        assert self.node is not None
        watches = {n: self.node.watch(n.rsplit("-", 1)[0] if n in self.procs else n) for n in names}

        def alive(n: str) -> bool:
            live = watches[n].poll()
            return n in live if n in self.procs else bool(live)

        t_end = time.monotonic() + timeout_s
        try:
            while time.monotonic() < t_end:
                if all(alive(n) for n in names):
                    return
                for name, p in self.procs.items():
                    if p.poll() is not None and (name in names or name.rsplit("-", 1)[0] in names):
                        raise RuntimeError(f"service {name} exited with code {p.returncode} during start-up (logs: {self.spec.log_dir})")
                time.sleep(0.1)
            raise TimeoutError(f"services {[n for n in names if not alive(n)]} not alive after {timeout_s} s")
        finally:
            for w in watches.values():
                w.sub.undeclare()

    def check_alive(self, log_lines: int = 8) -> None:
        """Raise ServiceDied for the first service that exited unasked (stop_role forgets the ones stopped on purpose)."""
        for name, p in self.procs.items():
            if p.poll() is not None:
                raise ServiceDied(name, p.returncode, self.log_tail(name, log_lines))

    def watching(self, tick: Callable[[], None]) -> Callable[[], None]:
        """``tick`` (a monitor's poll) followed by check_alive: what a driver runs while it waits for an episode."""
        def both() -> None:
            tick()
            self.check_alive()
        return both

    def log_tail(self, name: str, lines: int = 8) -> str:
        if self.spec.log_dir is None or not (path := self.spec.log_dir / f"{name}.log").is_file():
            return "(no log kept)"
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])

    def stop_role(self, name: str, sig: int = signal.SIGTERM) -> None:
        p = self.procs.pop(name)
        if p.poll() is None:
            p.send_signal(sig)
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def close(self) -> None:
        if self.node is not None and self.spec.clock == "sim":
            c = self.sim_counters()
            if lapses := c.get("lockstep_left", 0) + c.get("lockstep_timeouts", 0):
                log.warning("lockstep: the sim went on without a service %d times (logs: %s); those episodes may not replay",
                            lapses, self.spec.log_dir)
        for name in list(self.procs):
            self.stop_role(name)
        if self.node is not None:
            self.node.close()
            self.node = None

    def __enter__(self) -> Stack:
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- driving episodes -------------------------------------------------------------------
    def command(self, cmd: EpisodeCommand, timeout_s: float = 30.0) -> EpisodeCommand:
        """Query the sim's episode control; retried while no queryable answers yet."""
        assert self.node is not None
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            replies = self.node.session.get(K.episode_control(self.spec.ns), payload=cmd.to_bytes(), timeout=timeout_s)
            for r in replies:
                if r.ok is not None:
                    return EpisodeCommand.from_bytes(r.ok.payload.to_bytes())
                err = r.err.payload.to_bytes().decode(errors="replace") if r.err is not None else "?"
                raise RuntimeError(f"sim refused {cmd.command}: {err}")
            time.sleep(0.2)
        raise TimeoutError(f"no reply from the sim to {cmd.command} within {timeout_s} s")

    def results(self) -> ResultWaiter:
        assert self.node is not None
        return ResultWaiter(self.node, self.spec.ns)


class ResultWaiter:
    def __init__(self, node: Node, ns: str) -> None:
        self.node = node
        self.inbox = node.subscribe(K.episode_results(ns), EpisodeResult, latest=False)
        self.got: dict[int, EpisodeResult] = {}

    def poll(self) -> None:
        for r in self.inbox.poll():
            self.got[r.episode_id] = r

    def wait(self, episode_id: int, timeout_s: float, on_tick=None) -> EpisodeResult:  # noqa: ANN001
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            self.poll()
            if episode_id in self.got:
                return self.got.pop(episode_id)
            if on_tick is not None:
                on_tick()
            time.sleep(0.02)
        raise TimeoutError(f"episode {episode_id} gave no result within {timeout_s} s")


def _wait_port(port: int, timeout_s: float, proc: subprocess.Popen) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise RuntimeError(f"sim exited with code {proc.returncode} during start-up")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise TimeoutError(f"sim did not listen on {port} within {timeout_s} s")


def raw_put(node: Node, key: str, payload: bytes) -> None:
    """Publish arbitrary bytes (tests use it to send malformed frames)."""
    node.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


__all__ = ["ROLES", "ResultWaiter", "ServiceDied", "Stack", "StackSpec", "raw_put"]
