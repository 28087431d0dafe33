"""Starting, driving and stopping the four services as separate processes.

Used by ``make run-stack`` (services.run_stack), ``make sweep`` and the
integration tests. Processes are started with subprocess (never forked after
a Zenoh session exists) on free loopback ports, in their own namespace.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from agents.cli import int_in
from aion_msgs import EpisodeCommand, EpisodeResult, Health
from aion_msgs import keys as K

from .certs import ROLES as CERT_ROLES
from .certs import make_pki, topology_identities
from .common import Node, ServiceConfig, free_port, stop_process
from .topology import ROUTER_PORT, Host, Hosts, Topology, TopologyError, can_make_hosts, load
from .zenoh_config import auth_settings, tls_settings

log = logging.getLogger("aion.stack")
ROLES = ("sim", "perception", "policy", "flight_control")
SILENT_AFTER_S = 10.0
"""A live process whose 1 Hz Health has not come for this long is reported silent (hung, stopped, cut off): ten beats
missed, so a loaded 2-core machine (a lockstep stack beside a test run) never reads as a hang."""
START_GRACE_S = 60.0
"""A restarted service has this long to load its models and go live."""
MAX_RESTARTS = 3
"""Restarts per role with --restart on-failure; one more failure ends the run."""
RESTART_CHOICES = ("no", "on-failure")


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
    mavlink_swap_port: int = field(default_factory=free_port)
    """The vehicle's second MAVLink link, where a flight control swapped in (or restarted) beside a live one listens."""
    listen: str = ""
    """Zenoh endpoint the sim listens on ('' = tcp/127.0.0.1:<zenoh_port>, loopback only)."""
    connect: str = ""
    """Comma-separated Zenoh endpoints every service and the driver also connect to (a zenohd router, another host)."""
    restart: str = "no"
    """on-failure: a service (not the sim, which holds the episode) that dies or goes silent is started again, MAX_RESTARTS per role."""
    record: bool = False
    """Start the recorder (services.recorder): every key of the namespace into ``record_path``."""
    record_compress: bool = False
    """The recording's camera RGB as PNG."""
    foxglove_port: int | None = None
    """Serve the recorder's channels live to Foxglove on this loopback port (None: no live view)."""
    record_meta: dict[str, str] = field(default_factory=dict)
    """What the driver adds to the recording's metadata: the scene, the episodes and their seeds, the checkpoints."""
    topology: Topology | None = None
    """Hosts as network namespaces, a router each, the services as their routers' clients (services.topology);
    None: every process a loopback peer on this host."""
    hosts: Hosts | None = None
    """The topology's namespaces while the stack is up (Stack makes and removes them)."""
    pki: Path | None = None
    """The run's CA and certificates while a topology's stack is up (made at start, removed at close)."""
    attach: Path | None = None
    """A certificate folder (make certs): drive the topology's services already running on real hosts (services.deploy
    started them) as its ``driver`` identity; start no host, router or service (but the recorder), stop none."""
    started_utc: str = field(default_factory=lambda: time.strftime("%Y-%m-%dT%H-%M-%SZ", time.gmtime()))

    def __post_init__(self) -> None:
        if self.restart not in RESTART_CHOICES:
            raise ValueError(f"restart={self.restart!r} unknown; valid: {list(RESTART_CHOICES)}")
        if self.listen:
            self.zenoh_port = parse_tcp_endpoint(self.listen)[1]

    @property
    def record_path(self) -> Path:
        """Where the recording goes: beside the services' logs, named by the stack's start (UTC)."""
        return (self.log_dir or Path("runs/recordings")) / f"recording-{self.started_utc}.mcap"

    @property
    def endpoint(self) -> str:
        """Where the services reach the sim: its listen endpoint, a wildcard host read as loopback."""
        if not self.listen:
            return f"tcp/127.0.0.1:{self.zenoh_port}"
        host, port = parse_tcp_endpoint(self.listen)
        return f"tcp/{'127.0.0.1' if host in ('0.0.0.0', '[::]') else host}:{port}"

    def connects(self) -> str:
        return ",".join(e for e in (self.endpoint, self.connect) if e)

    def argv(self, role: str, instance: str | None = None, mavlink_port: int | None = None) -> list[str]:
        base = [sys.executable, "-m", f"services.{role}", "--ns", self.ns, "--instance", instance or f"{role}-1", "--clock", self.clock]
        if self.topology is not None:
            return self._host_argv(role, instance, mavlink_port, base)
        if role == "sim":
            base += ["--listen", self.listen or self.endpoint, "--mavlink-target",
                     f"127.0.0.1:{self.mavlink_port},127.0.0.1:{self.mavlink_swap_port}"]
            base += ["--connect", self.connect] if self.connect else []
        else:
            base += ["--connect", self.connects()]
        if role == "flight_control":
            base += ["--mavlink-url", f"udpin://127.0.0.1:{mavlink_port or self.mavlink_port}"]
        return base + self._loopback_argv(role, instance)

    def _host_argv(self, role: str, instance: str | None, mavlink_port: int | None, base: list[str]) -> list[str]:
        """A service (or router) inside its host's namespace, a client of that host's router."""
        assert self.topology is not None and self.pki is not None
        t = self.topology
        if role == "router":
            name = instance or "router-1"
            host = t.hosts[int(name.rsplit("-", 1)[1]) - 1]
            others = t.router_connects(host)
            routers = [f"router-{i + 1}" for i in range(len(t.hosts)) if f"router-{i + 1}" != name]
            return [*self._prefix(host), *base, "--listen", t.router_endpoint(host), "--connect", ",".join(others),
                    "--tls-dir", str(self.pki), "--tls-identity", name, "--acl-identities", ",".join(CERT_ROLES),
                    "--acl-routers", ",".join(routers)]
        host = t.host_of("sim" if role == "recorder" else role)
        companion = t.host_of("flight_control").address
        base += ["--zenoh-mode", "client", "--connect", t.router_endpoint(host), "--tls-dir", str(self.pki)]
        if role == "recorder":  # where the user is: the root namespace, over the bridge (its live view on this loopback)
            return [*base, *self._loopback_argv(role, instance)]
        signing = ["--mavlink-signing-key", str(self.pki / "mavlink.key")] if self.mavlink_signed else []
        if role == "sim":
            base += ["--listen", "", "--mavlink-target", f"{companion}:{self.mavlink_port},{companion}:{self.mavlink_swap_port}", *signing]
        if role == "flight_control":
            base += ["--mavlink-url", f"udpin://{companion}:{mavlink_port or self.mavlink_port}", *signing]
        loopback = self._loopback_argv(role, instance)
        return [*self._prefix(host), *base, *loopback]

    @property
    def mavlink_signed(self) -> bool:
        """Across hosts the vehicle link is MAVLink 2 signed (services.mavlink_signing), as PX4 can be; but on the
        mavsdk backend, which signing is not wired to."""
        fc = self.extra.get("flight_control", [])
        return self.topology is not None and not any(a == "mavsdk" and fc[i - 1] == "--backend" for i, a in enumerate(fc) if i)

    def _prefix(self, host: Host) -> list[str]:
        """What runs a command on ``host``: inside its namespace, or nothing on a real machine (services.deploy)."""
        return self.hosts.exec_prefix(host) if self.hosts is not None else []

    def _loopback_argv(self, role: str, instance: str | None) -> list[str]:
        """The flags that do not depend on where the service runs: the recorder's, the tap, the driver's extras."""
        out: list[str] = []
        if role == "flight_control" and (self.record or self.foxglove_port is not None):
            out += ["--tap-mavlink"]
        if role == "recorder":
            n = (instance or "recorder-1").rsplit("-", 1)[1]
            path = self.record_path if n == "1" else self.record_path.with_name(f"{self.record_path.stem}-{n}.mcap")  # a restart's own file
            services = json.dumps({r: self.extra.get(r, []) for r in ROLES})
            topology = f"{self.topology.source}: {self.topology.describe()}" if self.topology is not None else "one host, loopback peers"
            meta = {"services": services, "topology": topology, **self.record_meta}
            out += ["--meta", json.dumps(meta), *(["--compress"] if self.record_compress else [])]
            out += ["--out", str(path.resolve()), "--overwrite"] if self.record else []
            out += ["--foxglove-port", str(self.foxglove_port)] if self.foxglove_port is not None else []
        return out + list(self.extra.get(role, []))

    def describe(self) -> str:
        """The ports and endpoints a run uses, as it prints them."""
        if self.topology is not None:
            return (f"topology {self.topology.source}: {self.topology.describe()}; a Zenoh router on each (port {ROUTER_PORT}), "
                    f"the driver on the bridge {self.topology.bridge_address}; MAVLink udp {self.topology.host_of('flight_control').address}:"
                    f"{self.mavlink_port}, {'signed' if self.mavlink_signed else 'unsigned (mavsdk backend)'}")
        extra = f", also connected to {self.connect}" if self.connect else ""
        return (f"Zenoh {self.listen or self.endpoint}{extra}; MAVLink udp 127.0.0.1:{self.mavlink_port} "
                f"(a swapped-in flight control: {self.mavlink_swap_port})")


def parse_tcp_endpoint(endpoint: str) -> tuple[str, int]:
    """``tcp/<host>:<port>`` -> (host, port); a ValueError naming the value otherwise."""
    proto, _, hostport = endpoint.partition("/")
    host, _, port = hostport.rpartition(":")
    if proto != "tcp" or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"listen={endpoint!r} must be tcp/<host>:<port> with a port in 1..65535, e.g. tcp/127.0.0.1:17447")
    return host, int(port)


class ServiceDied(RuntimeError):
    """A service the stack started exited (or went silent) while the stack was in use: which, its exit code, the end of its log."""

    def __init__(self, name: str, returncode: int | None, log_tail: str, why: str = "") -> None:
        self.name, self.returncode, self.log_tail = name, returncode, log_tail
        self.when = time.strftime("%Y-%m-%d %H:%M:%S")
        """Local time it was found (a second of the exit: check_alive runs while every episode is awaited)."""
        super().__init__(f"service {name} {why or f'died (exit code {returncode})'}")


def exit_died(err: ServiceDied) -> int:
    """What a driver prints when a service died and was not restarted: its name, exit code, the end of its log; exit status 3."""
    print(f"\n{err} at {err.when}; the last lines of its log:\n{err.log_tail}", file=sys.stderr, flush=True)
    return 3


def add_stack_args(ap: argparse.ArgumentParser, zenoh_port: int | None = None, mavlink_port: int | None = None) -> None:
    """The flags every driver of a stack takes: ports, endpoints, restarts (defaults None: free ports)."""
    free = "a free one"
    ap.add_argument("--zenoh-port", type=int_in(1, 65535), default=zenoh_port, help="loopback TCP port the sim listens on for the other "
                    f"services (default {zenoh_port or free}; zenohd's own 7447 is left alone)")
    ap.add_argument("--listen", default="", help="Zenoh endpoint the sim listens on instead, tcp/<host>:<port> "
                    "(e.g. tcp/0.0.0.0:17447 for services on other hosts; default: loopback only)")
    ap.add_argument("--connect", default="", help="comma-separated Zenoh endpoints every service also connects to (a zenohd router)")
    ap.add_argument("--mavlink-port", type=int_in(1, 65535), default=mavlink_port, help="loopback UDP port of the vehicle's MAVLink link "
                    f"(default {mavlink_port or free}; PX4 SITL's own 14540 is left alone); the next port is its second link, for a swap")
    ap.add_argument("--record", action="store_true", help="record every key into an MCAP file beside the logs (services.recorder; "
                    "open it in Foxglove, replay it with services.replay)")
    ap.add_argument("--compress", action="store_true", help="with --record or --foxglove: the camera's RGB as PNG")
    ap.add_argument("--foxglove", type=int_in(0, 65535), nargs="?", const=8765, default=None, metavar="PORT",
                    help="serve the recording's channels live to Foxglove on ws://127.0.0.1:PORT (default port 8765; loopback only)")
    ap.add_argument("--topology", type=Path, default=None, help="a topology file (topologies/*.toml): each host a network namespace "
                    "with its own Zenoh router, the services as clients of their host's router (root only; default: one host, "
                    "loopback peers)")
    ap.add_argument("--attach", type=Path, default=None, metavar="CERTS",
                    help="with --topology: drive its services already running on real hosts (python -m services.deploy started "
                         "them; docs/deploy.md) as the driver identity from the CERTS folder (make certs); start none of them")
    ap.add_argument("--restart", default="no", choices=RESTART_CHOICES, help="on-failure: start a service that died or went silent "
                    f"again (not the sim; at most {MAX_RESTARTS} per role); default %(default)s")


def spec_args(ap: argparse.ArgumentParser, args: argparse.Namespace) -> dict[str, Any]:
    """StackSpec keywords from add_stack_args' flags, checked at parse time (a port in use, a malformed endpoint)."""
    try:
        zenoh_port = parse_tcp_endpoint(args.listen)[1] if args.listen else args.zenoh_port
    except ValueError as e:
        ap.error(str(e))
    zenoh_port = zenoh_port or free_port()
    mavlink_port = args.mavlink_port or free_udp_pair()
    if not port_free(zenoh_port):
        ap.error(f"--zenoh-port {zenoh_port}: already in use on 127.0.0.1 (another stack or router?); pick another")
    for port in (mavlink_port, mavlink_port + 1):
        if port > 65535 or not port_free(port, socket.SOCK_DGRAM):
            ap.error(f"--mavlink-port {mavlink_port}: udp {port} must be free and at most 65535 (the vehicle's links are this port and "
                     "the next; a PX4 SITL or another stack?); pick another")
    topology = None
    if args.topology is not None:
        try:
            topology = load(args.topology)
        except TopologyError as e:
            ap.error(str(e))
        if args.attach is None and (why := can_make_hosts()):
            ap.error(why)
    if args.attach is not None:
        if topology is None:
            ap.error("--attach drives a topology's services on real hosts: give --topology too")
        try:
            tls_settings(str(args.attach), "driver")
            auth_settings(str(args.attach), "driver", router=False)
        except ValueError as e:
            ap.error(f"--attach {args.attach}: {e}")
    return {"topology": topology, "attach": args.attach, "zenoh_port": zenoh_port, "mavlink_port": mavlink_port, "mavlink_swap_port": mavlink_port + 1, "listen": args.listen,
            "connect": args.connect, "restart": args.restart, "record": args.record, "record_compress": args.compress,
            "foxglove_port": args.foxglove}


def port_free(port: int, kind: int = socket.SOCK_STREAM) -> bool:
    """Whether 127.0.0.1:port can be bound (TCP by default, SOCK_DGRAM for UDP); a TCP port in TIME_WAIT counts as free."""
    with socket.socket(socket.AF_INET, kind) as s:
        if kind == socket.SOCK_STREAM:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_udp_pair() -> int:
    """A UDP port p with p + 1 free too (the vehicle's two MAVLink links)."""
    for _ in range(100):
        p = free_port(socket.SOCK_DGRAM)
        if p < 65535 and port_free(p, socket.SOCK_DGRAM) and port_free(p + 1, socket.SOCK_DGRAM):
            return p
    raise RuntimeError("no two adjacent free UDP ports on 127.0.0.1")


class Stack:
    """The four services plus a driver session. Use as a context manager."""

    def __init__(self, spec: StackSpec | None = None) -> None:
        self.spec = spec or StackSpec()
        self.procs: dict[str, subprocess.Popen] = {}
        self.node: Node | None = None
        self._health: Any = None
        self._counters: dict[str, dict[str, int]] = {}
        self._heard: dict[str, float] = {}
        """Instance -> monotonic time of its latest Health (started: the start time plus START_GRACE_S)."""
        self._mavlink_ports: dict[str, int] = {}
        self.restarts: list[dict[str, Any]] = []
        """What --restart on-failure did: the service, why, the instance that replaced it, when (monotonic s)."""

    def start_role(self, role: str, instance: str | None = None) -> subprocess.Popen:
        """Start one instance; a second flight control listens on the vehicle's other MAVLink link."""
        name = instance or f"{role}-1"
        port = None
        if role == "flight_control":
            held = {self._mavlink_ports[n] for n, p in self.procs.items() if n in self._mavlink_ports and p.poll() is None}
            port = next((p for p in (self.spec.mavlink_port, self.spec.mavlink_swap_port) if p not in held), None)
            if port is None:
                raise RuntimeError(f"both MAVLink links are held by live flight controls; stop one before starting {name}")
            self._mavlink_ports[name] = port
        proc = self.procs[name] = self._spawn(name, self.spec.argv(role, instance, port))
        self._heard[name] = time.monotonic() + START_GRACE_S
        return proc

    def _spawn(self, name: str, argv: list[str]) -> subprocess.Popen:
        """A process of the stack, its output in <log_dir>/<name>.log; never forked from this one."""
        out: Any = subprocess.DEVNULL
        if self.spec.log_dir is not None:
            self.spec.log_dir.mkdir(parents=True, exist_ok=True)
            out = open(self.spec.log_dir / f"{name}.log", "ab")  # noqa: SIM115 - owned by the process
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}
        return subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)

    def start(self, timeout_s: float = 60.0) -> None:
        if self.spec.topology is not None:
            if self.spec.attach is not None:
                self.spec.pki = self.spec.attach
            else:
                self._start_hosts(timeout_s)
            sim_host = self.spec.topology.host_of("sim")
            driver = ServiceConfig(instance="driver", ns=self.spec.ns, zenoh_mode="client", connect=self.spec.topology.router_endpoint(sim_host),
                                   tls_dir=str(self.spec.pki), log_level="WARNING")
            if self.spec.attach is None:
                self.start_role("sim")
        else:
            self.start_role("sim")
            wait_port(self.spec.zenoh_port, timeout_s, self.procs["sim-1"])
            driver = ServiceConfig(instance="driver", ns=self.spec.ns, connect=self.spec.connects(), log_level="WARNING")
        self.node = Node("driver", driver)
        self._health = self.node.session.declare_subscriber(K.health("*", "*", self.spec.ns), zenoh.handlers.RingChannel(256))
        recording = self.spec.record or self.spec.foxglove_port is not None
        roles = (*ROLES, "recorder") if recording else ROLES
        if recording:  # first, so that it hears every service from its first message
            self.start_role("recorder")
            self.wait_alive(["recorder"], timeout_s)
        for role in ROLES[1:] if self.spec.attach is None else ():
            self.start_role(role)
        self.wait_alive(roles, timeout_s)
        self.wait_offboard(timeout_s)

    def _start_hosts(self, timeout_s: float) -> None:
        """The topology's namespaces, then a router in each, each listening before any service starts."""
        assert self.spec.topology is not None
        self.spec.pki = make_pki(Path(tempfile.mkdtemp(prefix="aion-pki-")), topology_identities(self.spec.topology))
        self.spec.hosts = Hosts(self.spec.topology, stats_dir=self.spec.log_dir).up(self._spawn)
        self.procs.update(self.spec.hosts.wires)  # a wire that dies is named like any service
        for i, host in enumerate(self.spec.topology.hosts):
            name = f"router-{i + 1}"
            self.start_role("router", name)
            wait_port(ROUTER_PORT, timeout_s, self.procs[name], host.address, f"{name} (host {host.name})")

    def wait_offboard(self, timeout_s: float) -> None:
        """Until the vehicle reports armed and OFFBOARD (flight control's handshake takes ~2 s)."""
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            c = self.counters()
            if c.get("vehicle_armed") and c.get("vehicle_offboard"):
                return
            time.sleep(0.05)
        raise TimeoutError(f"the vehicle was not armed in OFFBOARD after {timeout_s} s (logs: {self.spec.log_dir})")

    def counters(self, role: str = "sim") -> dict[str, int]:
        """A role's counters in the latest Health (1 Hz) heard from any instance of it, or one instance's (router-2's
        refused sessions, perception-1's reconnects): the sim's hold vehicle
        state and, in lockstep, how often it went on without a service (lockstep_left: killed; lockstep_timeouts:
        alive but silent); perception's, what frames it dropped or read."""
        self._read_health()
        return self._counters.get(role, {})

    def _read_health(self) -> None:
        """Every instance's Health: when each was last heard, and each role's counters."""
        assert self.node is not None and self._health is not None
        while (s := self._health.try_recv()) is not None:
            h = self.node.decode(str(s.key_expr), Health, s.payload.to_bytes())
            if h is None:
                continue
            self._heard[h.instance] = time.monotonic()
            self._counters[h.role] = self._counters[h.instance] = dict(h.counters)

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
        """Raise ServiceDied for the first service that exited unasked (stop_role forgets the ones stopped on purpose)
        or went silent for SILENT_AFTER_S; with restart on-failure, start it again instead (the sim excepted)."""
        self._read_health()
        now = time.monotonic()
        for name, p in list(self.procs.items()):
            if p.poll() is not None:
                self._failed(ServiceDied(name, p.returncode, self.log_tail(name, log_lines)))
            elif now - self._heard.get(name, now) > SILENT_AFTER_S:
                self._failed(ServiceDied(name, None, self.log_tail(name, log_lines), f"went silent (no Health for {now - self._heard[name]:.1f} s)"))

    def _failed(self, err: ServiceDied) -> None:
        role = err.name.rsplit("-", 1)[0]
        if self.spec.restart != "on-failure" or role in ("sim", "wire") or sum(r["role"] == role for r in self.restarts) >= MAX_RESTARTS:
            raise err
        self.stop_role(err.name, signal.SIGKILL)  # a silent one may be hung or stopped: SIGTERM could wait forever
        n = 1 + max(int(k.rsplit("-", 1)[1]) for k in [*self.procs, err.name, *(r["as"] for r in self.restarts)] if k.startswith(f"{role}-"))
        new = err.name if role == "router" else f"{role}-{n}"  # a router's name is its host's; its clients reconnect by themselves
        log.warning("%s; restarting it as %s", err, new)
        print(f"{err}; restarting it as {new} (the end of its log:)\n{err.log_tail}", flush=True)
        self.start_role(role, new)
        self.wait_alive([new], START_GRACE_S)
        self.restarts.append({"service": err.name, "role": role, "why": str(err), "as": new, "at_s": time.monotonic()})
        print(f"  {new} is live: the stack goes on", flush=True)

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
        self._heard.pop(name, None)
        stop_process(self.procs.pop(name), sig)

    def close(self) -> None:
        if self.node is not None and self.spec.clock == "sim":
            c = self.counters()
            if lapses := c.get("lockstep_left", 0) + c.get("lockstep_timeouts", 0):
                log.warning("lockstep: the sim went on without a service %d times (logs: %s); those episodes may not replay",
                            lapses, self.spec.log_dir)
        for name in sorted(self.procs, key=lambda n: (n.startswith(("router", "wire")), n.startswith("recorder"))):  # the recorder last
            self.stop_role(name)  # but before the routers (and the links) it hears the others through
        if self.node is not None:
            self.node.close()
            self.node = None
        if self.spec.hosts is not None:
            self.spec.hosts.down()
            self.spec.hosts = None
        if self.spec.pki is not None and self.spec.attach is None:
            shutil.rmtree(self.spec.pki, ignore_errors=True)  # the run's keys go with it
        self.spec.pki = None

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


def wait_port(port: int, timeout_s: float, proc: subprocess.Popen, host: str = "127.0.0.1", name: str = "sim") -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise RuntimeError(f"{name} exited with code {proc.returncode} during start-up")
        with socket.socket() as s:
            if s.connect_ex((host, port)) == 0:
                return
        time.sleep(0.1)
    raise TimeoutError(f"{name} did not listen on {host}:{port} within {timeout_s} s")


def raw_put(node: Node, key: str, payload: bytes) -> None:
    """Publish arbitrary bytes (tests use it to send malformed frames)."""
    node.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


__all__ = ["ROLES", "ResultWaiter", "ServiceDied", "Stack", "StackSpec", "add_stack_args", "exit_died", "port_free", "raw_put", "spec_args"]
