"""Hosts as data: a topology file names the hosts and the services on each; on Linux as root each host becomes a
network namespace on one bridge, with its own address and its own Zenoh router.

    python -m services.topology topologies/three-hosts.toml          # check a file and print its plan
    python -m services.topology --clean                              # remove what a killed run left behind

A topology file (TOML)::

    [hosts.simhost]
    services = ["sim"]                      # the sim and its PX4-compatible vehicle
    [hosts.compute]
    services = ["perception", "policy"]
    [hosts.companion]
    services = ["flight_control"]           # MAVLink crosses companion -> simhost as UDP
    # link = {delay_ms = 50, jitter_ms = 5, loss_pct = 10, bandwidth_mbit = 20}   # each way (services.wire)

A top-level ``tcp_congestion = "reno"`` sets the hosts' TCP congestion control (unset: this machine's default, which
namespaces inherit). It matters across a delayed link: BBR paces a burst at its bandwidth estimate, so with 50 ms
each way a 114 KB camera frame arrives ~10 ms after the delay (+60 ms, where Reno gives +52). A namespace may take
only what net.ipv4.tcp_allowed_congestion_control lists.

The hosts' addresses (``subnet``, default 10.213.0.0/24: .1, .2, ... in file order, or a host's ``address``; the
bridge .254, for the driver in the root namespace) live on that bridge alone, with no route beyond it, so nothing a run sends leaves
the machine. ``services.stack`` brings the hosts up, starts a router per host (services.router, linked to the
others by static endpoints) and each service as a client of its host's router, and takes everything down again,
namespaces included, on exit, Ctrl-C or an error.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import logging
import os
import re
import shutil
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from .common import stop_process
from .wire import Conditions, describe

log = logging.getLogger("aion.topology")
SERVICES = ("sim", "perception", "policy", "flight_control")
"""What a host may run (each exactly once across the hosts); the recorder, when asked for, runs in the root
namespace, a client of the sim host's router over the bridge."""
ROUTER_PORT = 7447
PREFIX = "aion"
"""Namespaces are <PREFIX><pid>-<host>; the bridge and veths <PREFIX>b<pid> and <PREFIX>v<pid>x<i>."""
HOST_NAME = re.compile(r"^[a-z][a-z0-9]{0,11}$")
TCP_CONGESTION = re.compile(r"^[a-z][a-z0-9_]{0,15}$")
ALLOWED_CONGESTION = Path("/proc/sys/net/ipv4/tcp_allowed_congestion_control")
LINK_KEYS = ("delay_ms", "jitter_ms", "loss_pct", "bandwidth_mbit")
"""A host's link conditions, each way, on every frame its link carries (services.wire)."""
LINK_MAX = {"delay_ms": 5000.0, "jitter_ms": 1000.0, "loss_pct": 50.0, "bandwidth_mbit": 100_000.0}


WIRE_START_S = 10.0
DEVICES_GONE_S = 10.0
Spawn = Callable[[str, list[str]], subprocess.Popen]
"""Starts a named helper process of the hosts (services.stack's, to log it and watch it)."""


def _spawn(name: str, argv: list[str]) -> subprocess.Popen:
    return subprocess.Popen(argv, start_new_session=True)


class TopologyError(ValueError):
    """A topology file that cannot be flown, or a machine that cannot make its hosts: one line, naming the field."""


@dataclass(frozen=True)
class Host:
    name: str
    services: tuple[str, ...]
    address: str
    link: tuple[tuple[str, float], ...] = ()
    """Its link's conditions (LINK_KEYS), non-zero ones only; () for a plain link."""

    @property
    def conditioned(self) -> bool:
        """Its link has conditions: a services.wire carries it instead of a veth pair."""
        return bool(self.link)

    def wire_args(self) -> list[str]:
        return [a for k, v in self.link for a in (f"--{k.replace('_', '-')}", f"{v:g}")]


@dataclass(frozen=True)
class Topology:
    hosts: tuple[Host, ...]
    subnet: ipaddress.IPv4Network
    source: str = ""
    tcp_congestion: str = ""
    """The hosts' TCP congestion control ('' : this machine's default)."""

    @property
    def bridge_address(self) -> str:
        return str(self.subnet.network_address + 254)

    def host_of(self, role: str) -> Host:
        return next(h for h in self.hosts if role in h.services)

    def router_endpoint(self, host: Host) -> str:
        return f"tls/{host.address}:{ROUTER_PORT}"

    def router_connects(self, host: Host) -> list[str]:
        """The routers this host's router connects to, one connection per pair of hosts: from the earlier host
        in the file to the later."""
        return [self.router_endpoint(other) for other in self.hosts[self.hosts.index(host) + 1:]]

    def describe(self) -> str:
        hosts = "; ".join(f"{h.name} {h.address} ({', '.join(h.services)})" for h in self.hosts)
        return hosts + (f"; TCP {self.tcp_congestion}" if self.tcp_congestion else "")


def load(path: Path) -> Topology:
    """The topology a file describes; TopologyError naming the field, the value and what is allowed."""
    try:
        data = tomllib.loads(path.read_text())
    except OSError as e:
        raise TopologyError(f"topology {str(path)!r}: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise TopologyError(f"topology {str(path)!r} is not TOML: {e}") from None
    if unknown := sorted(set(data) - {"hosts", "subnet", "link", "tcp_congestion"}):
        raise TopologyError(f"topology {path.name}: unknown table {unknown[0]!r}; valid: ['hosts', 'subnet', 'tcp_congestion']")
    tcp_congestion = data.get("tcp_congestion", "")
    if not isinstance(tcp_congestion, str) or (tcp_congestion and not TCP_CONGESTION.match(tcp_congestion)):
        raise TopologyError(f"tcp_congestion={tcp_congestion!r} must name a TCP congestion control, e.g. 'reno' or 'bbr'")
    try:
        subnet = ipaddress.IPv4Network(data.get("subnet", "10.213.0.0/24"))
    except ValueError as e:
        raise TopologyError(f"subnet={data.get('subnet')!r}: {e}; e.g. '10.213.0.0/24'") from None
    if subnet.prefixlen != 24 or not subnet.is_private:
        raise TopologyError(f"subnet={str(subnet)!r} must be a private /24 (the hosts' addresses live on the bridge alone)")
    if "link" in data:
        raise TopologyError("link: give link conditions per host, as hosts.<name>.link = {delay_ms = 50}")
    hosts_data = data.get("hosts")
    if not isinstance(hosts_data, dict) or not hosts_data:
        raise TopologyError(f"topology {path.name}: no [hosts.<name>] tables")
    if len(hosts_data) > 8:
        raise TopologyError(f"hosts: {len(hosts_data)} hosts; at most 8")
    hosts: list[Host] = []
    seen: dict[str, str] = {}
    for i, (name, h) in enumerate(hosts_data.items()):
        if not HOST_NAME.match(name):
            raise TopologyError(f"hosts.{name}: a host name is 1-12 lowercase letters and digits, starting with a letter")
        services = h.get("services") if isinstance(h, dict) else None
        if not isinstance(services, list) or not all(isinstance(s, str) for s in services):
            raise TopologyError(f"hosts.{name}.services must be a list of service names from {list(SERVICES)}")
        for s in services:
            if s not in SERVICES:
                raise TopologyError(f"hosts.{name}.services: {s!r} unknown; valid: {list(SERVICES)}")
            if s in seen:
                raise TopologyError(f"hosts.{name}.services: {s!r} is on {seen[s]} already; each service runs on one host")
            seen[s] = name
        if unknown_keys := sorted(set(h) - {"services", "link", "address"}):
            raise TopologyError(f"hosts.{name}.{unknown_keys[0]}: unknown; valid: ['services', 'link', 'address']")
        hosts.append(Host(name, tuple(services), _address(name, h.get("address"), subnet, i), _link(name, h.get("link", {}))))
    if len({h.address for h in hosts}) < len(hosts):
        raise TopologyError(f"hosts: two hosts share an address ({[h.address for h in hosts]}); give each its own")
    if missing := [s for s in SERVICES if s not in seen]:
        raise TopologyError(f"topology {path.name}: no host runs {missing[0]!r}; every one of {list(SERVICES)} must run somewhere")
    return Topology(tuple(hosts), subnet, str(path), tcp_congestion)


def _address(host: str, given: object, subnet: ipaddress.IPv4Network, i: int) -> str:
    """The host's address: ``address`` if the file gives one (a real machine's, docs/deploy.md), else the i-th of the subnet."""
    if given is None:
        return str(subnet.network_address + i + 1)
    try:
        address = ipaddress.IPv4Address(given if isinstance(given, str) else "")
    except ValueError:
        address = None
    if address is None or address not in subnet or address in (subnet.network_address, subnet.broadcast_address, subnet.network_address + 254):
        raise TopologyError(f"hosts.{host}.address={given!r} must be an IPv4 address in subnet {subnet} (not its network, "
                            f"broadcast or .254, the bridge's)")
    return str(address)


def _link(host: str, link: object) -> tuple[tuple[str, float], ...]:
    if not isinstance(link, dict):
        raise TopologyError(f"hosts.{host}.link must be a table, e.g. {{delay_ms = 50}}")
    out = []
    for k, v in link.items():
        if k not in LINK_KEYS:
            raise TopologyError(f"hosts.{host}.link.{k}: unknown; valid: {list(LINK_KEYS)}")
        if isinstance(v, bool) or not isinstance(v, int | float) or not 0 <= v <= LINK_MAX[k]:
            raise TopologyError(f"hosts.{host}.link.{k}={v!r} must be a number in [0, {LINK_MAX[k]:g}]")
        if v:
            out.append((k, float(v)))
    return tuple(out)


def can_make_hosts() -> str:
    """'' when network namespaces can be made here; otherwise why not, in one line."""
    if sys.platform != "linux":
        return f"--topology needs Linux network namespaces (this is {sys.platform}); leave it out for the loopback default"
    if os.geteuid() != 0:
        return "--topology needs root to make network namespaces; run as root, or leave it out for the loopback default"
    if shutil.which("ip") is None:
        return "--topology needs iproute2's 'ip' command; install it, or leave --topology out for the loopback default"
    return ""


def _ip(*args: str) -> None:
    r = subprocess.run(["ip", *args], capture_output=True, text=True)
    if r.returncode:
        raise TopologyError(f"ip {' '.join(args)}: {r.stderr.strip() or r.returncode}")


@dataclass
class Hosts:
    """The topology's hosts made real: one network namespace each, veth pairs into one bridge. A context manager."""

    topology: Topology
    tag: str = field(default_factory=lambda: str(os.getpid()))
    made: list[str] = field(default_factory=list)
    bridge: str = ""
    wires: dict[str, subprocess.Popen] = field(default_factory=dict)
    """services.wire per host whose link has conditions, by process name (wire-<i>)."""
    stats_dir: Path | None = None
    """Where each wire writes its counts (<stats_dir>/wire-<i>.json); None: not written."""

    def netns(self, host: Host) -> str:
        return f"{PREFIX}{self.tag}-{host.name}"

    def link(self, host: Host) -> str:
        """The root-namespace end of the host's veth (or wire): where its traffic to the bridge can be watched."""
        return f"{PREFIX}v{self.tag}x{self.topology.hosts.index(host)}"[:15]

    def exec_prefix(self, host: Host) -> list[str]:
        return ["ip", "netns", "exec", self.netns(host)]

    def up(self, spawn: Spawn | None = None) -> Hosts:
        """Make the hosts; ``spawn(name, argv)`` starts each wire (default: a plain child process)."""
        if why := can_make_hosts():
            raise TopologyError(why)
        t_end = time.monotonic() + DEVICES_GONE_S
        while (holder := self._subnet_holder()) and holder.startswith(PREFIX) and time.monotonic() < t_end:
            time.sleep(0.1)  # another set of hosts is still going down (the kernel lets devices go in the background)
        if holder:
            hint = " (hosts of another run, up or left behind)" if holder.startswith(PREFIX) else ""
            raise TopologyError(f"subnet={self.topology.subnet}: interface {holder} here already has an address in it{hint}; choose another subnet")
        if (cc := self.topology.tcp_congestion) and cc not in (allowed := ALLOWED_CONGESTION.read_text().split()):
            raise TopologyError(f"tcp_congestion={cc!r}: a network namespace here may use {allowed} "
                                f"(net.ipv4.tcp_allowed_congestion_control)")
        try:
            self.bridge = f"{PREFIX}b{self.tag}"[:15]
            _ip("link", "add", self.bridge, "type", "bridge")
            _ip("addr", "add", f"{self.topology.bridge_address}/24", "dev", self.bridge)
            _ip("link", "set", self.bridge, "up")
            for i, host in enumerate(self.topology.hosts):
                ns, outer, inner = self.netns(host), self.link(host), f"{PREFIX}p{self.tag}x{i}"[:15]
                _ip("netns", "add", ns)
                self.made.append(ns)
                if self.topology.tcp_congestion:
                    self._set_congestion(ns)
                if host.conditioned:
                    self._wire(i, host, outer, inner, spawn or _spawn)
                else:
                    _ip("link", "add", outer, "type", "veth", "peer", "name", inner)
                _ip("link", "set", inner, "netns", ns)
                _ip("-n", ns, "link", "set", inner, "name", "eth0")
                _ip("-n", ns, "addr", "add", f"{host.address}/24", "dev", "eth0")
                _ip("-n", ns, "link", "set", "eth0", "up")
                _ip("-n", ns, "link", "set", "lo", "up")
                _ip("link", "set", outer, "master", self.bridge)
                _ip("link", "set", outer, "up")
        except BaseException:
            self.down()
            raise
        log.info("hosts up: %s", self.topology.describe())
        return self

    def _set_congestion(self, ns: str) -> None:
        cc = self.topology.tcp_congestion
        r = subprocess.run(["ip", "netns", "exec", ns, "sh", "-c", f"echo {cc} > /proc/sys/net/ipv4/tcp_congestion_control"],
                           capture_output=True, text=True)
        if r.returncode:
            raise TopologyError(f"tcp_congestion={cc!r}: namespace {ns} refused it: {r.stderr.strip()}")

    def _wire(self, i: int, host: Host, outer: str, inner: str, spawn: Spawn) -> None:
        """Start the wire that makes and joins the host's two TAP ends; wait until both exist."""
        name = f"wire-{i + 1}"
        stats = ["--stats", str(self.stats_dir / f"{name}.json")] if self.stats_dir is not None else []
        proc = self.wires[name] = spawn(name, [sys.executable, "-m", "services.wire", "--outer", outer, "--inner", inner, "--seed", str(i),
                                               *host.wire_args(), *stats])
        t_end = time.monotonic() + WIRE_START_S
        while subprocess.run(["ip", "link", "show", inner], capture_output=True).returncode:
            if proc.poll() is not None or time.monotonic() > t_end:
                raise TopologyError(f"{name} (host {host.name}'s link) " + (f"exited with {proc.returncode}" if proc.poll() is not None
                                                                             else f"made no device in {WIRE_START_S:g} s"))
            time.sleep(0.05)

    def link_counts(self) -> dict[str, dict]:
        """Each conditioned host's wire counts per direction (what it carried and dropped), and each host's TCP
        segments retransmitted (the kernel's own count, /proc/net/snmp in its namespace); while the hosts are up."""
        out: dict[str, dict] = {}
        for i, host in enumerate(self.topology.hosts):
            snmp = subprocess.run([*self.exec_prefix(host), "cat", "/proc/net/snmp"], capture_output=True, text=True).stdout
            tcp = [line.split() for line in snmp.splitlines() if line.startswith("Tcp:")]
            entry: dict = {"tcp_retrans_segs": int(dict(zip(tcp[0], tcp[1], strict=True))["RetransSegs"]) if len(tcp) == 2 else None}
            stats = self.stats_dir / f"wire-{i + 1}.json" if self.stats_dir is not None else None
            if host.conditioned and stats is not None and stats.is_file():
                entry.update(json.loads(stats.read_text()))
            out[host.name] = entry
        return out

    def _subnet_holder(self) -> str:
        """The name of an interface of this namespace with an address in the subnet ('' none)."""
        listing = subprocess.run(["ip", "-o", "-4", "addr"], capture_output=True, text=True).stdout
        for name, address in re.findall(r"^\d+: (\S+)\s+inet (\d+\.\d+\.\d+\.\d+)", listing, flags=re.M):
            if ipaddress.IPv4Address(address) in self.topology.subnet:
                return name
        return ""

    def down(self) -> None:
        """Stop the wires, remove the namespaces (their veths go with them) and the bridge, and wait until the kernel
        has let the devices go (it tears a namespace down in the background), so that the same names can be made
        again at once; safe to call twice."""
        for proc in self.wires.values():
            stop_process(proc, timeout_s=5.0)
        self.wires.clear()
        for ns in self.made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        outers = [self.link(h) for h in self.topology.hosts] if self.made else []
        self.made.clear()
        if self.bridge:
            subprocess.run(["ip", "link", "del", self.bridge], capture_output=True)
            self.bridge = ""
        t_end = time.monotonic() + DEVICES_GONE_S
        while outers and time.monotonic() < t_end:
            present = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout
            if not any(re.search(rf"\d+: {o}[:@]", present) for o in outers):
                break
            time.sleep(0.05)

    def __enter__(self) -> Hosts:
        return self.up()

    def __exit__(self, *exc: object) -> None:
        self.down()


def link_lines(links: dict[str, dict]) -> list[str]:
    """Hosts.link_counts as one line per host: what its wire carried and dropped, its TCP retransmissions."""
    out = []
    for host, c in links.items():
        ways = [f"{d} {c[d]['frames']} frames, {c[d]['dropped']} dropped ({100 * c[d]['dropped'] / max(1, c[d]['frames']):.1f} %)"
                for d in ("out", "in") if d in c]
        cond = f" ({describe(Conditions(**c['conditions']))})" if "conditions" in c else " (plain veth)"
        out.append(f"link {host}{cond}: " + "; ".join([*ways, f"TCP segments retransmitted {c['tcp_retrans_segs']}"]))
    return out


def clean() -> list[str]:
    """Namespaces and bridges of runs whose process is gone (killed outright): removed; returns their names."""
    gone = []
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split()
    for name in listed:
        if (m := re.match(rf"^{PREFIX}(\d+)-[a-z0-9]+$", name)) and not Path(f"/proc/{m.group(1)}").exists():
            subprocess.run(["ip", "netns", "del", name], capture_output=True)
            gone.append(name)
    links = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout
    for m in re.finditer(rf"\d+: ({PREFIX}b(\d+))[:@]", links):
        if not Path(f"/proc/{m.group(2)}").exists():
            subprocess.run(["ip", "link", "del", m.group(1)], capture_output=True)
            gone.append(m.group(1))
    return gone


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.topology", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("file", type=Path, nargs="?", help="a topology file to check")
    ap.add_argument("--clean", action="store_true", help="remove namespaces and bridges left by runs that were killed")
    args = ap.parse_args(argv)
    if args.clean:
        if why := can_make_hosts():
            ap.error(why)
        print("\n".join(f"removed {n}" for n in clean()) or "nothing left behind")
        return 0
    if args.file is None:
        ap.error("give a topology file, or --clean")
    try:
        t = load(args.file)
    except TopologyError as e:
        ap.error(str(e))
    print(f"{args.file}: {t.describe()}; routers on port {ROUTER_PORT}, bridge {t.bridge_address}")
    print(can_make_hosts() or "this machine can make these hosts (root, ip netns)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
